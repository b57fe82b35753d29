"""Visualisation helpers (3-D scenes of meshes, clouds and probe poses) for reports and docs."""
