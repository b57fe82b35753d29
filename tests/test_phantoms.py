"""Phantoms built from real meshes: geometry, frames and landmarks."""

import numpy as np
import pytest
import trimesh

from lpguide.anatomy import free_cone
from lpguide.errors import InputError
from lpguide.geometry.raycast import MeshScene
from sim.phantom.library import build_phantom

pytestmark = pytest.mark.shared_data


def check_phantom(p, levels):
    """Shared checks: watertight labelled parts, frame orientation, targets reachable."""
    assert p.levels == levels
    for k, m in p.bones.items():
        assert m.is_watertight and m.volume > 0, k
    assert p.tissue.is_watertight and p.dural_sac.is_watertight
    bone = MeshScene(p.bones)
    # every bone lies inside the tissue block, below the skin
    verts = p.bone_mesh().vertices[::50]
    assert MeshScene(p.tissue).inside(verts).all()
    # spinous tips are posterior (+y) of the canal and ordered cranial -> caudal
    tips = np.array([p.landmarks.spinous_tips[k] for k in levels if k != "S1"])
    assert np.all(np.diff(tips[:, 2]) < 0)
    assert np.all(tips[:, 1] > p.landmarks.midline_points[:, 1].max())
    sac, skin = MeshScene(p.dural_sac), MeshScene(p.skin)
    assert not bone.inside(p.dural_sac.vertices).any()
    for name, t in p.landmarks.interspinous_targets.items():
        assert sac.inside(t[None])[0], f"{name} outside the dural sac"
        half, axis, _ = free_cone(bone, t, skin=skin)
        assert half > 3.0, f"{name}: no bone-free cone to the skin"
        # the cone's axis itself is a bone-free straight path that reaches the skin
        t_skin, _ = skin.first_hit(t[None], axis[None])
        t_bone, _ = bone.first_hit(t[None], axis[None])
        assert np.isfinite(t_skin[0]) and not t_bone[0] < t_skin[0]


def test_visible_human(visible_human):
    """Visible Human: six watertight parts in the LPS frame, mm, with reachable targets."""
    check_phantom(visible_human, ["L1", "L2", "L3", "L4", "L5", "S1"])
    ext = visible_human.bone_mesh().extents
    assert 150 < ext[2] < 350  # mm, not metres
    assert set(visible_human.landmarks.interspinous_targets) == {"L1/L2", "L2/L3", "L3/L4", "L4/L5", "L5/S1"}
    assert set(visible_human.landmarks.alignment_centres) == {"L1", "L2", "L3", "L4", "L5"}


def test_ssm_mean(ssm_mean):
    """SSM mean: four parts named L2-L5, targets between them."""
    check_phantom(ssm_mean, ["L2", "L3", "L4", "L5"])
    assert set(ssm_mean.landmarks.interspinous_targets) == {"L2/L3", "L3/L4", "L4/L5"}


def test_skin_depth_follows_parameter(visible_human):
    """The skin lies skin_depth_mm behind each spinous tip (15-30 mm habitus, configurable)."""
    deep = build_phantom("visible-human", overrides={"tissue": {"skin_depth_mm": 60.0}})
    for p, want in [(visible_human, 20.0), (deep, 60.0)]:
        skin = MeshScene(p.skin)
        tips = np.array(list(p.landmarks.spinous_tips.values()))
        t, _ = skin.first_hit(tips, np.array([0.0, 1.0, 0.0]))
        assert np.all(np.abs(t - want) < 4.0), t


def test_mesh_file_phantom(tmp_path, visible_human):
    """Any mesh file in the mri frame becomes a phantom, levels named cranial to caudal."""
    path = tmp_path / "spine.stl"
    visible_human.bone_mesh().export(path)
    p = build_phantom(str(path))
    assert p.levels == visible_human.levels
    np.testing.assert_allclose(p.landmarks.spinous_tips["L3"], visible_human.landmarks.spinous_tips["L3"], atol=1e-3)


def test_mesh_file_errors(tmp_path):
    """Missing, corrupt or open mesh files are rejected with the file named."""
    with pytest.raises(InputError, match="no such mesh file"):
        build_phantom(str(tmp_path / "missing.stl"))
    bad = tmp_path / "bad.stl"
    bad.write_bytes(b"solid x\n garbage \n")
    with pytest.raises(InputError, match="bad.stl"):
        build_phantom(str(bad))
    opened = trimesh.creation.icosphere(radius=20.0)
    opened.update_faces(np.arange(len(opened.faces)) > 10)
    path = tmp_path / "open.stl"
    opened.export(path)
    with pytest.raises(InputError, match="open.stl"):
        build_phantom(str(path))


def test_kyoto_default_targets(kyoto):
    """Default phantom: every interspinous target lies in the dural sac with a bone-free path to the skin."""
    check_phantom(kyoto, ["L1", "L2", "L3", "L4", "L5", "S1"])
    assert set(kyoto.landmarks.interspinous_targets) == {"L1/L2", "L2/L3", "L3/L4", "L4/L5", "L5/S1"}
    assert set(kyoto.landmarks.alignment_centres) == {"L1", "L2", "L3", "L4", "L5"}


def test_totalseg_ct():
    """A real patient's CT label map becomes a phantom with valid targets where its canal closes."""
    p = build_phantom("totalseg-ct")
    assert p.levels == ["L1", "L2", "L3", "L4", "L5", "S1"]
    assert len(p.landmarks.interspinous_targets) >= 3
    check_phantom(p, p.levels)


@pytest.mark.parametrize("seed", [1, 2])
def test_kyoto_seeded_variations_stay_valid(seed):
    """Seeded variation (size, curvature, scoliosis, spacing) still gives reachable targets in the sac."""
    p = build_phantom("kyoto-lp2a", seed=seed, overrides={"mesh": {"voxel_mm": 1.0}})
    check_phantom(p, ["L1", "L2", "L3", "L4", "L5", "S1"])
    assert len(p.landmarks.interspinous_targets) == 5


def test_kyoto_vertebrae_auto_falls_back_to_procedural_without_the_shared_data(tmp_path, monkeypatch, capsys):
    """``vertebrae: auto`` (the default) builds the real shapes when the shared data has them and
    says so in one line on stderr when it builds the procedural ones instead; an unknown choice
    is a one-line usage error."""
    from lpguide.errors import UsageError
    from sim.phantom.library import kyoto_vertebrae

    monkeypatch.setenv("LPGUIDE_SHARED_DATA", str(tmp_path / "nowhere"))
    assert kyoto_vertebrae("auto") == "procedural"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Visible Human vertebrae are not in" in err[0] and "procedural" in err[0]
    assert kyoto_vertebrae("procedural") == "procedural" and kyoto_vertebrae("visible-human") == "visible-human"
    (tmp_path / "data" / "lumbar-visible-human").mkdir(parents=True)
    monkeypatch.setenv("LPGUIDE_SHARED_DATA", str(tmp_path / "data"))
    assert kyoto_vertebrae("auto") == "visible-human" and capsys.readouterr().err == ""
    with pytest.raises(UsageError, match="vertebrae 'boxes' is not one of auto, procedural, visible-human"):
        kyoto_vertebrae("boxes")
