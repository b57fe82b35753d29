"""Phantoms: the anatomy the twin images (bone, skin, soft tissue, dural sac) in the MRI frame."""

from sim.phantom.model import Phantom

__all__ = ["Phantom"]
