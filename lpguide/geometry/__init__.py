"""Geometry: rigid ``a_T_b`` transforms and frame graphs, ray casting against meshes, surface
distances. Pure functions on arrays; imports nothing else of lpguide."""
