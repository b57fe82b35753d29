"""The MRI ground-truth path at full resolution, scored against the phantom's true bone mesh.

Phantom -> synthetic DICOM MR series (0.293 x 0.293 x 1.0 mm, Rician noise, bias field) ->
automatic bone threshold -> marching cubes -> mesh, compared with the true vertebra meshes.
About a minute on two cores. kyoto-lp2a's vertebrae are the Visible Human meshes (fitted to the
model), so this one phantom stands for the real shapes; the raw visible-human phantom's parts overlap
at the facets, which is the union's business, not the segmentation's.
"""

import pytest
import trimesh

from lpguide.geometry.surface_distance import surface_distances
from lpguide.mri.dicom_io import read_dicom_series
from lpguide.mri.segment import bone_surface_mesh
from sim.mri import synthesize_mri

pytestmark = [pytest.mark.slow, pytest.mark.shared_data]


def test_segmented_mri_matches_true_bone(tmp_path, kyoto):
    """Mean symmetric surface distance <= 0.3 mm and 95th percentile <= 1.0 mm at the default voxel size."""
    phantom = kyoto
    series = synthesize_mri(phantom, tmp_path / "mri", seed=1, progress=False)
    vol = read_dicom_series(series)
    assert tuple(round(s, 3) for s in vol.spacing) == (0.293, 0.293, 1.0)
    est = bone_surface_mesh(vol)
    # the union of the vertebrae: where two parts touch, no image can show the contact faces
    truth = trimesh.boolean.union(list(phantom.bones.values()), engine="manifold")
    d = surface_distances(est, truth)
    print(f"{phantom.name}: ASSD {d['assd_mm']:.3f} mm, p95 {d['p95_mm']:.3f} mm, max {d['hausdorff_mm']:.3f} mm")
    assert d["assd_mm"] <= 0.3
    assert d["p95_mm"] <= 1.0
