"""What the report's sections share: the run's files, loaded once (lazily where costly)."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lpguide.dataset import Dataset
from lpguide.geometry.mesh_io import load_mesh
from lpguide.session import bmode_image, session_calibration, session_layout

#: At most this many dynamic frames in the montage.
MONTAGE_FRAMES = 8
#: At most this many points of each cloud in the 3-D views.
MAX_CLOUD_POINTS = 4000
MAX_BONE_POINTS = 12000

#: The thesis' results (mean IoU of the US and MRI bone masks over the dynamic frames).
THESIS = {"iou_before_mean": 0.7215, "iou_after_mean": 0.8535}

#: The project's targets: key -> (comparison, bound).
TARGETS: dict[str, tuple[str, float]] = {
    "tre_mm_median": ("<=", 1.5),
    "tre_mm_p95": ("<=", 3.0),
    "edge_error_mm_mean": ("<=", 0.5),
    "edge_recall": (">=", 0.9),
    "overlay_dice_mean": (">=", 0.9),
    "frame_ms_p95": ("<=", 20.0),
    "unsafe_frames_shown": ("<=", 0),
    "recommended_paths_through_bone": ("<=", 0),
    "guidance_availability": (">=", 0.85),
    "predicted_error_calibration": (">=", 0.9),
    "predicted_error_calibration_levels": (">=", 0.9),
}

# BGR colours of the drawings
RED, YELLOW, GREEN, CYAN = (40, 40, 230), (0, 220, 255), (60, 200, 60), (230, 200, 0)


class Skip(Exception):
    """A section cannot be drawn because an optional input is missing; the message says which."""


@dataclass
class RunData:
    """What the sections share, loaded once (and lazily where it is costly)."""

    dataset: Path
    results: Path
    mri_dir: Path
    metrics: dict
    ds: Dataset | None = None
    est: dict | None = None
    reg: dict | None = None
    base: Path | None = None  # paths are shown relative to this folder (the report's)
    per_frame: dict | None = None  # per-frame scores of :func:`lpguide.evaluation.score_run`
    given_bone_mesh: Any = None  # the results' mri_bone.stl, when scoring read it already
    _cache: dict = field(default_factory=dict)

    def shown(self, p: Path) -> str:
        """``p`` as the report names it: relative to the report's folder when it has one."""
        return os.path.relpath(p, self.base) if self.base is not None else str(p)

    def cached(self, key: str, make: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    @property
    def calib(self):
        return self.cached("calib", lambda: session_calibration(self.need_ds()))

    def need_ds(self) -> Dataset:
        if self.ds is None:
            raise Skip(f"no readable dataset at {self.dataset}")
        return self.ds

    def need_est(self) -> dict:
        if self.est is None:
            raise Skip(f"no {self.results / 'estimates.npz'} (the pipeline's per-frame estimates)")
        return self.est

    def need_reg(self) -> dict:
        if self.reg is None:
            raise Skip(f"no {self.results / 'registration.json'}")
        return self.reg

    def image(self, i: int) -> np.ndarray:
        layout = self.cached("layout", lambda: session_layout(self.need_ds()))
        return bmode_image(self.need_ds(), i, layout)

    def bone_mesh(self):
        def load():
            if self.given_bone_mesh is not None:
                return self.given_bone_mesh

            path = self.results / "mri_bone.stl"
            if not path.is_file():
                raise Skip(f"no {path} (the MRI bone surface)")
            return load_mesh(path)

        return self.cached("bone_mesh", load)

    def bone_scene(self):
        from lpguide.geometry.raycast import MeshScene

        return self.cached("bone_scene", lambda: MeshScene.shared(self.bone_mesh()))

    def truth(self):
        """The truth sidecar (:class:`lpguide.evaluation.Truth`), or None (a real recording)."""
        from lpguide.evaluation import find_truth

        return self.cached("truth", lambda: find_truth(self.dataset))

    def truth_rows(self, i: int) -> np.ndarray | None:
        """The true bone surface row per image column of dataset row ``i`` (None without truth)."""
        t = self.truth()
        if t is None:
            return None
        return t.rows_on_image(i, self.calib.pixel_spacing_mm, self.calib.image_size_px[0])

    def volume(self):
        def load():
            from lpguide.mri.dicom_io import read_dicom_series

            series = self.mri_dir / "mri" if (self.mri_dir / "mri").is_dir() else self.mri_dir
            if not series.is_dir():
                raise Skip(f"no MRI series at {series}")
            vol = read_dicom_series(series)
            sample = vol.array[::2, ::4, ::4]
            lo, hi = np.percentile(sample, [1.0, 99.5])
            return vol, float(lo), float(max(hi, lo + 1e-6))

        return self.cached("volume", load)

    def montage_frames(self) -> list[int]:
        """Positions j (into the dynamic frames) of the frames shown, evenly spread, unoccluded."""

        def pick():
            est, ds = self.need_est(), self.need_ds()
            dyn = est["dynamic_rows"]
            ok = [j for j, i in enumerate(dyn) if not ds.occluded[i].any()
                  and np.isfinite(est["world_T_mri_after"][j]).all()]
            if not ok:
                raise Skip("no dynamic frame with a tracked pose")
            k = min(MONTAGE_FRAMES, len(ok))
            return [ok[int(round(x))] for x in np.linspace(0, len(ok) - 1, k)]

        return self.cached("montage_frames", pick)

    def iou(self) -> dict[str, np.ndarray]:
        """Per-frame IoU: as scoring computed it (``per_frame``), or computed here once."""
        from lpguide.evaluation import iou_per_frame

        def compute():
            if self.per_frame and "iou_before" in self.per_frame:
                return self.per_frame
            self.need_est()
            self.need_reg()
            return iou_per_frame(self.dataset, self.results, bone=self.bone_scene())

        return self.cached("iou", compute)

    def safety(self) -> dict[str, np.ndarray]:
        """Per-frame safety scores: as scoring computed them (``per_frame``), or scored here."""

        def compute():
            if self.per_frame and "safety_shown" in self.per_frame:
                return self.per_frame
            if self.truth() is None:
                raise Skip("no truth sidecar: the safety of a real recording cannot be measured")
            from lpguide.evaluation import score_run

            return score_run(self.dataset, self.results, self.mri_dir).per_frame

        return self.cached("safety", compute)
