"""Anatomical landmarks of a lumbar spine in the MRI frame (DICOM LPS, mm), and their JSON file.

The same structure serves the twin (which knows them exactly) and the pipeline (which reads them
beside the MRI, as a clinician's markup in 3D Slicer would be).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lpguide.errors import InputError
from lpguide.io_utils import atomic_write

LEVELS = ("T12", "L1", "L2", "L3", "L4", "L5", "S1")


def level_sort_key(label: str) -> int:
    """Cranial-to-caudal order of a vertebra label such as ``"L3"``."""
    return LEVELS.index(label) if label in LEVELS else len(LEVELS)


@dataclass
class Landmarks:
    """Landmarks in the ``mri`` frame, mm.

    Attributes
    ----------
    spinous_tips : dict label -> (3,) the most posterior point of each spinous process.
    alignment_centres : dict label -> (3,) centroid of the posterior, ultrasound-visible bone
        surface of the vertebra within the probe's 53 mm footprint (the thesis' initial-alignment
        points; the thesis captures L1-L4, every lumbar level present gets one).
    interspinous_targets : dict "L3/L4" -> (3,) midline points inside the dural sac between
        adjacent spinous processes, each with a bone-free straight path to the skin.
    midline_points : (N, 3) canal centre points, cranial to caudal (the midline axis).
    midline_direction : (3,) unit vector of the axis, pointing caudal.
    """

    spinous_tips: dict[str, np.ndarray] = field(default_factory=dict)
    alignment_centres: dict[str, np.ndarray] = field(default_factory=dict)
    interspinous_targets: dict[str, np.ndarray] = field(default_factory=dict)
    midline_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    midline_direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats, mm)."""

        def pts(d: dict[str, np.ndarray]) -> dict[str, list[float]]:
            return {k: [round(float(x), 4) for x in v] for k, v in d.items()}

        return {
            "frame": "mri",
            "units": "mm",
            "spinous_tips": pts(self.spinous_tips),
            "alignment_centres": pts(self.alignment_centres),
            "interspinous_targets": pts(self.interspinous_targets),
            "midline_points": np.round(np.asarray(self.midline_points, float), 4).tolist(),
            "midline_direction": [float(x) for x in self.midline_direction],
        }

    def save(self, path: str | Path) -> None:
        """Write the landmarks JSON file."""
        atomic_write(Path(path), json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> Landmarks:
        """Read a landmarks JSON file written by :meth:`save`."""
        path = Path(path)
        try:
            d = json.loads(path.read_text())
            arr = lambda m: {k: np.asarray(v, float).reshape(3) for k, v in m.items()}  # noqa: E731
            return cls(
                spinous_tips=arr(d["spinous_tips"]),
                alignment_centres=arr(d["alignment_centres"]),
                interspinous_targets=arr(d["interspinous_targets"]),
                midline_points=np.asarray(d["midline_points"], float).reshape(-1, 3),
                midline_direction=np.asarray(d["midline_direction"], float).reshape(3),
            )
        except FileNotFoundError:
            raise InputError(path, "no such landmarks file") from None
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise InputError(path, f"not a valid landmarks file ({err.__class__.__name__}: {err})") from None
