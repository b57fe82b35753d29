"""The phantom data model: what every phantom (procedural, real meshes, any mesh file) provides.

Frame: ``mri`` = DICOM patient coordinates LPS, mm: +x toward the patient's left, +y posterior
(the spinous processes and the skin of the back are at large y), +z superior (head).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from lpguide.io_utils import to_jsonable
from lpguide.landmarks import Landmarks, level_sort_key


@dataclass
class Phantom:
    """A lumbar phantom in the ``mri`` frame (mm).

    Attributes
    ----------
    name : phantom name, e.g. ``"kyoto-lp2a"``.
    bones : vertebra label (``"L1"`` .. ``"L5"``, ``"S1"``) -> watertight triangle mesh.
    tissue : watertight soft-tissue block enclosing all bones; its posterior face is the skin.
    skin : the posterior skin surface (open mesh, a part of ``tissue``'s boundary).
    dural_sac : watertight dural sac (CSF) inside the spinal canal.
    landmarks : landmarks in the ``mri`` frame.
    params : the parameters that built it (JSON-serialisable), recorded with every output.
    """

    name: str
    bones: dict[str, trimesh.Trimesh]
    tissue: trimesh.Trimesh
    skin: trimesh.Trimesh
    dural_sac: trimesh.Trimesh
    landmarks: Landmarks
    params: dict = field(default_factory=dict)

    @property
    def levels(self) -> list[str]:
        """Vertebra labels, cranial to caudal."""
        return sorted(self.bones, key=level_sort_key)

    def bone_mesh(self) -> trimesh.Trimesh:
        """All vertebrae as one mesh (parts stay separate components)."""
        return trimesh.util.concatenate([self.bones[k] for k in self.levels])

    def bone_labels_per_face(self) -> np.ndarray:
        """For :meth:`bone_mesh`: index into :attr:`levels` of every face."""
        return np.concatenate(
            [np.full(len(self.bones[k].faces), i) for i, k in enumerate(self.levels)]
        )

    def save(self, out_dir: str | Path) -> None:
        """Write meshes (STL, mm, mri frame), landmarks.json and phantom.json into ``out_dir``."""
        out = Path(out_dir)
        (out / "bones").mkdir(parents=True, exist_ok=True)
        for k in self.levels:
            self.bones[k].export(out / "bones" / f"{k}.stl")
        self.bone_mesh().export(out / "bone.stl")
        self.tissue.export(out / "tissue.stl")
        self.skin.export(out / "skin.stl")
        self.dural_sac.export(out / "dural_sac.stl")
        self.landmarks.save(out / "landmarks.json")
        meta = {"name": self.name, "frame": "mri (DICOM LPS)", "units": "mm",
                "levels": self.levels, "params": self.params}
        (out / "phantom.json").write_text(json.dumps(meta, indent=2, default=to_jsonable) + "\n")

    # ----------------------------------------------------------------------------------------------
    # Exact copy for the cache (lpguide.cache): what save() writes is for users and rounds the
    # landmarks; this keeps every number as built.

    def save_exact(self, folder: str | Path) -> None:
        """Meshes, landmarks and params into ``folder``, bit for bit (:meth:`load_exact`)."""
        from lpguide.cache import save_arrays, save_meshes

        folder = Path(folder)
        save_meshes(folder / "meshes.npz", {**{f"bone:{k}": self.bones[k] for k in self.bones},
                                            "tissue": self.tissue, "skin": self.skin,
                                            "dural_sac": self.dural_sac})
        lm = self.landmarks
        arrays = {f"{group}/{k}": v for group in ("spinous_tips", "alignment_centres", "interspinous_targets")
                  for k, v in getattr(lm, group).items()}
        save_arrays(folder / "landmarks.npz", {**arrays, "midline_points": lm.midline_points,
                                               "midline_direction": lm.midline_direction})
        (folder / "phantom.json").write_text(json.dumps({"name": self.name, "params": self.params},
                                                        default=to_jsonable))

    @classmethod
    def load_exact(cls, folder: str | Path) -> Phantom:
        """The phantom :meth:`save_exact` wrote."""
        from lpguide.cache import load_arrays, load_meshes

        folder = Path(folder)
        meshes = load_meshes(folder / "meshes.npz")
        z = load_arrays(folder / "landmarks.npz")
        groups: dict[str, dict] = {"spinous_tips": {}, "alignment_centres": {}, "interspinous_targets": {}}
        for key, v in z.items():
            group, _, label = key.partition("/")
            if group in groups:
                groups[group][label] = v
        doc = json.loads((folder / "phantom.json").read_text())
        return cls(name=doc["name"], bones={k[5:]: m for k, m in meshes.items() if k.startswith("bone:")},
                   tissue=meshes["tissue"], skin=meshes["skin"], dural_sac=meshes["dural_sac"],
                   landmarks=Landmarks(**groups, midline_points=z["midline_points"],
                                       midline_direction=z["midline_direction"]),
                   params=doc["params"])
