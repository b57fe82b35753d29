"""The twin's truth sidecar (``DATASET/truth/``), read in one place: only scoring and the report's
true-edge drawing read it, never the pipeline."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lpguide.errors import InputError

__all__ = ["Truth", "find_truth", "read_truth", "truth_rows_on_image_grid"]


def truth_rows_on_image_grid(rows_sim: np.ndarray, sim_spacing: tuple[float, float],
                             image_spacing: tuple[float, float], width: int) -> np.ndarray:
    """Resample the simulator's per-line truth rows onto the cropped image's columns and rows."""
    su_s, sv_s = sim_spacing
    su, sv = image_spacing
    x = np.arange(width) * su / su_s  # fractional simulator line of each image column
    k0 = np.clip(np.floor(x).astype(int), 0, len(rows_sim) - 1)
    k1 = np.clip(k0 + 1, 0, len(rows_sim) - 1)
    f = x - np.floor(x)
    a, b = rows_sim[k0], rows_sim[k1]
    r = np.where(np.isfinite(a) & np.isfinite(b), (1 - f) * a + f * b, np.where(f < 0.5, a, b))
    return r * sv_s / sv


@dataclass
class Truth:
    """What the twin knows about a dataset, per frame (index = dataset row) and per run.

    Attributes
    ----------
    dataset : the dataset folder.
    frames : ``frames.npz``: ``world_T_mri``, ``mri_T_probetip``, ``world_T_probetip`` (N, 4, 4),
        ``bone_surface_px`` (N, lines) simulator rows, packed ``bone_mask`` / ``shadow_mask``,
        ``tags``, ``time_s``.
    meta : ``truth.json`` (seeds, motion, trajectory, ultrasound settings, B-mode spacing,
        ``posture`` when the procedure's spine is flexed against the MRI's: then ``bone.stl`` and
        ``landmarks.json`` beside it are the true spine in the frame of ``world_T_mri``).
    """

    dataset: Path
    frames: dict
    meta: dict = field(default_factory=dict)

    @property
    def sim_spacing(self) -> tuple[float, float]:
        """The simulator's B-mode pixel spacing (mm per line, per sample)."""
        return tuple(self.meta["bmode_pixel_spacing_mm"])

    def rows_on_image(self, i: int, image_spacing: tuple[float, float], width: int) -> np.ndarray:
        """The true bone surface row per column of the pipeline's image, for dataset row ``i``."""
        return truth_rows_on_image_grid(self.frames["bone_surface_px"][i], self.sim_spacing,
                                        image_spacing, width)

    def world_T_image(self, i: int, probetip_T_image: np.ndarray) -> np.ndarray:
        """The true pose of row ``i``'s image: the true probe pose @ the true calibration (the
        sidecar's, when the twin recorded a calibration with an error; else ``probetip_T_image``,
        the session's)."""
        true = self.meta.get("probetip_T_image")
        pTi = np.asarray(true, float) if true is not None else probetip_T_image
        return self.frames["world_T_probetip"][i] @ pTi

    def true_targets(self, mri_targets: dict, *, planned: bool = False) -> dict:
        """Where each interspinous target truly is, in the frame of ``world_T_mri``.

        ``planned=False``: the true interspinous point, what the needle should reach (the truth's
        own landmarks: ``truth/landmarks.json`` when the procedure's spine differs from the MRI's,
        a posture change; else the phantom's, ``truth/phantom/landmarks.json``; in a dataset older
        than those, the ``mri_targets`` given). ``planned=True``: the planned point (``mri_targets``,
        as the clinician marked it on the MRI, with its marking error) where the true anatomy
        carries it: after a posture change it moves with its level's true target, its planning
        error kept as an offset. What the display drew is judged against this (its own error);
        the planning error is the gap between the two (:meth:`planning_errors_mm`)."""
        flexed = self._landmarks("landmarks.json")
        phantom = self._landmarks("phantom", "landmarks.json")
        if planned:
            if flexed is None:
                return dict(mri_targets)
            base = phantom if phantom is not None else mri_targets
            return {k: flexed[k] + (np.asarray(v, float) - base[k]) if k in flexed and k in base else v
                    for k, v in mri_targets.items()}
        true = flexed if flexed is not None else phantom
        if true is None:
            return dict(mri_targets)
        return {k: true.get(k, v) for k, v in mri_targets.items()}

    def planning_errors_mm(self, mri_targets: dict) -> dict:
        """Per target, how far the planned point (``mri_targets``) lies from the true one in the
        MRI (mm; the landmarks' marking error; 0 where the truth has no landmarks of its own)."""
        phantom = self._landmarks("phantom", "landmarks.json")
        if phantom is None:
            return {k: 0.0 for k in mri_targets}
        return {k: float(np.linalg.norm(np.asarray(v, float) - phantom[k])) if k in phantom else 0.0
                for k, v in mri_targets.items()}

    def _landmarks(self, *parts: str) -> dict | None:
        path = self.dataset.joinpath("truth", *parts)
        if not path.is_file():
            return None
        from lpguide.landmarks import Landmarks

        return Landmarks.load(path).interspinous_targets

    @property
    def bone_mesh_path(self) -> Path:
        """The true bone surface as the probe meets it (STL, mri frame): the flexed spine's
        (``truth/bone.stl``) after a posture change, else the phantom's."""
        if (self.dataset / "truth" / "bone.stl").is_file():
            return self.dataset / "truth" / "bone.stl"
        return self.mri_bone_mesh_path

    @property
    def mri_bone_mesh_path(self) -> Path:
        """The true bone of the phantom the MRI shows (STL, mri frame): ``truth/phantom/bone.stl``
        (``phantom/bone.stl`` in datasets made before the truth left the planning folder)."""
        for p in (self.dataset / "truth" / "phantom" / "bone.stl", self.dataset / "phantom" / "bone.stl"):
            if p.is_file():
                return p
        raise InputError(self.dataset / "truth", "no true bone mesh (truth/phantom/bone.stl)")


def find_truth(dataset: str | Path) -> Truth | None:
    """The dataset's truth sidecar, or None (a real recording has none)."""
    folder = Path(dataset) / "truth"
    if not (folder / "frames.npz").is_file() or not (folder / "truth.json").is_file():
        return None
    with np.load(folder / "frames.npz") as z:
        frames = {k: z[k] for k in z.files}
    return Truth(Path(dataset), frames, json.loads((folder / "truth.json").read_text()))


def read_truth(dataset: str | Path) -> Truth:
    """The dataset's truth sidecar (:class:`InputError` when there is none)."""
    t = find_truth(dataset)
    if t is None:
        raise InputError(Path(dataset) / "truth", "no truth sidecar (only simulated datasets can be scored)")
    return t
