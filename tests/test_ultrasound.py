"""The B-mode simulator: determinism, speckle fixed in the phantom, truth, shadow, display, screen."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lpguide.errors import LpguideError
from lpguide.geometry.raycast import MeshScene
from lpguide.hardware.screen_layout import LOGIQ_E9, crop_bmode
from sim.ultrasound import UltrasoundParams, UltrasoundSimulator, probe_pose_over
from sim.ultrasound.screen import compose_screen


@pytest.fixture(scope="module")
def coarse(kyoto_coarse):
    return kyoto_coarse


@pytest.fixture(scope="module")
def sim(coarse):
    return UltrasoundSimulator(coarse, UltrasoundParams(seed=7))


@pytest.fixture(scope="module")
def pose(coarse):
    return probe_pose_over(coarse, "L3", "horizontal")


def _shift(T: np.ndarray, dx_mm: float) -> np.ndarray:
    """Move the probe along its own lateral axis (probetip x)."""
    S = T.copy()
    S[:3, 3] += dx_mm * T[:3, 0]
    return S


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a.astype(float) - a.mean()
    b = b.astype(float) - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_deterministic(coarse, sim, pose):
    f1 = sim.simulate(pose)
    f2 = sim.simulate(pose)
    f3 = UltrasoundSimulator(coarse, UltrasoundParams(seed=7)).simulate(pose)
    assert f1.bmode.shape == (1000, 256) and f1.bmode.dtype == np.uint8
    assert np.array_equal(f1.bmode, f2.bmode) and np.array_equal(f1.bmode, f3.bmode)
    other = UltrasoundSimulator(coarse, UltrasoundParams(seed=8)).simulate(pose)
    assert not np.array_equal(f1.bmode, other.bmode)


def test_speckle_fixed_in_phantom(sim, pose):
    # a tissue patch above the bone, away from the skin: rows 3-12 mm, columns clear of the spine
    f0 = sim.simulate(pose)
    sv = f0.pixel_spacing_mm[1]
    rows = slice(int(3 / sv), int(12 / sv))
    cols = slice(20, 100)
    assert np.all(np.isnan(f0.bone_surface_px[cols]) | (f0.bone_surface_px[cols] > 14 / sv))
    near = sim.simulate(_shift(pose, 0.1))
    far = sim.simulate(_shift(pose, 5.0))
    # same tissue when the probe returns; in image coordinates after a 0.1 mm shift, and 5 mm
    c_near = _ncc(f0.bmode[rows, cols], near.bmode[rows, cols])
    c_far = _ncc(f0.bmode[rows, cols], far.bmode[rows, cols])
    assert c_near > 0.9, c_near
    assert abs(c_far) < 0.2, c_far
    # the 5 mm shifted frame, shifted back by its columns, sees the same speckle again
    k = int(round(5.0 / f0.pixel_spacing_mm[0]))
    c_back = _ncc(f0.bmode[rows, 20 + k : 100 + k], far.bmode[rows, 20:100])
    assert c_back > 0.8, c_back


def test_speckle_is_rayleigh(sim, pose):
    """Undoing the log compression, a tissue patch has the Rayleigh envelope's SNR 1.91."""
    from sim.ultrasound.realism import speckle_snr

    f = sim.simulate(pose)
    sv = f.pixel_spacing_mm[1]
    patch = f.bmode[int(16 / sv) : int(22 / sv), 20:90]
    assert np.all(np.isnan(f.bone_surface_px[20:90]) | (f.bone_surface_px[20:90] > 25 / sv))
    snr = speckle_snr(patch, sim.params.dynamic_range_db)["snr_linear"]
    assert 1.7 < snr < 2.1, snr


def test_truth_matches_direct_ray_cast(coarse, sim, pose):
    f = sim.simulate(pose)
    p = sim.params
    su, sv = f.pixel_spacing_mm
    x = np.arange(p.lines) * su - p.field_width_mm / 2
    origins = (pose[:3, :3] @ np.stack([x, np.zeros_like(x), np.zeros_like(x)])).T + pose[:3, 3]
    t, _ = MeshScene(coarse.bones).first_hit(origins, np.broadcast_to(pose[:3, 1], origins.shape))
    expect = np.where(t < p.depth_mm, t / sv, np.nan)
    assert np.array_equal(np.isnan(expect), np.isnan(f.bone_surface_px))
    assert np.isfinite(expect).sum() > 20
    assert np.nanmax(np.abs(expect - f.bone_surface_px)) <= 1.0
    # mask starts at the surface and lies inside the shadow
    cols = np.flatnonzero(np.isfinite(f.bone_surface_px))
    first = np.argmax(f.bone_mask[:, cols], axis=0)
    assert np.all(np.abs(first - np.ceil(f.bone_surface_px[cols])) <= 1)
    assert not np.any(f.bone_mask & ~f.shadow_mask)
    assert np.allclose(f.bone_surface_uv[:, 1], f.bone_surface_px[cols])


def test_shadow_dark_but_not_zero(sim, pose):
    f = sim.simulate(pose)
    sv = f.pixel_spacing_mm[1]
    cols = np.flatnonzero(np.isfinite(f.bone_surface_px))
    top = np.nanmin(f.bone_surface_px)
    # the spinous tip: lines whose bone surface is within 3 mm of the shallowest
    tip = cols[f.bone_surface_px[cols] < top + 3 / sv]
    below, above = [], []
    for c in tip:
        v = int(np.ceil(f.bone_surface_px[c]))
        below.append(f.bmode[v + int(1 / sv) : v + int(6 / sv), c])
        above.append(f.bmode[int(3 / sv) : v - int(2 / sv), c])
    below, above = np.concatenate(below).astype(float), np.concatenate(above).astype(float)
    assert below.mean() < 0.25 * above.mean(), (below.mean(), above.mean())
    assert below.mean() > 0.0
    # the bone echo itself is bright
    peak = [f.bmode[int(f.bone_surface_px[c]) - 3 : int(f.bone_surface_px[c]) + 4, c].max() for c in tip]
    assert np.median(peak) > 200


def test_gain_monotone_and_depth_spacing(sim, pose):
    means = [sim.replace(gain=g).simulate(pose).bmode.mean() for g in (30, 60, 90)]
    assert means[0] < means[1] < means[2]
    spacing = [sim.replace(depth_in=d).simulate(pose).pixel_spacing_mm[1] for d in (4, 5, 6)]
    assert spacing[0] < spacing[1] < spacing[2]
    assert np.isclose(spacing[1], 127.0 / 1000)
    cal = sim.calibration
    assert cal.image_size_px == (256, 1000) and np.allclose(cal.pixel_spacing_mm, sim.params.pixel_spacing_mm)


@pytest.mark.parametrize("depth_in", [4, 5, 6])
def test_screen_round_trip(sim, pose, depth_in):
    f = sim.replace(depth_in=depth_in).simulate(pose)
    screen = compose_screen(f.bmode, depth_in=depth_in, gain=60, frequency_mhz=6.0)
    assert screen.shape == (1080, 1920, 3) and screen.dtype == np.uint8
    layout = LOGIQ_E9[depth_in]
    crop = crop_bmode(screen, layout)
    x, y, w, h = layout.image_rect_px
    assert crop.shape == (h, w)
    assert np.array_equal(crop, cv2.resize(f.bmode, (w, h), interpolation=cv2.INTER_LINEAR))
    back = cv2.resize(crop, f.bmode.shape[::-1], interpolation=cv2.INTER_AREA)
    blur = cv2.GaussianBlur(f.bmode, (0, 0), 2.0)
    assert np.abs(cv2.GaussianBlur(back, (0, 0), 2.0).astype(float) - blur).mean() < 8.0
    sx, sy = layout.scale_mm_per_px
    assert abs(sx - sy) / sy < 0.01  # square screen pixels


def test_screen_console_is_drawn_once_and_never_shared():
    """The console around the image is drawn once per setting and copied: a screen written to
    does not change the next one, two images differ only inside the image rectangle, and other
    settings draw other readouts."""
    rng = np.random.default_rng(0)
    a_img, b_img = (rng.integers(0, 256, (1000, 256), dtype=np.uint8) for _ in range(2))
    a = compose_screen(a_img, depth_in=5, gain=60)
    a[:] = 7  # the caller owns its screen
    b = compose_screen(b_img, depth_in=5, gain=60)
    again = compose_screen(a_img, depth_in=5, gain=60)
    assert b.flags.writeable and not np.shares_memory(b, again)
    x, y, w, h = LOGIQ_E9[5].image_rect_px
    outside = np.ones(b.shape[:2], bool)
    outside[y : y + h, x : x + w] = False
    assert np.array_equal(b[outside], again[outside]) and not np.array_equal(b, again)
    assert (again[outside] != 7).any()
    other = compose_screen(a_img, depth_in=5, gain=40)
    assert not np.array_equal(other[outside], again[outside])  # the gain readout


@pytest.mark.parametrize(
    ("key", "value"),
    [("depth_in", 7), ("frequency_mhz", 10.0), ("gain", 120), ("lines", 0), ("tgc_db", [0.0] * 7),
     ("elevation_rays", 0), ("noise_floor_db", float("nan")), ("samples", 100.5)],
)
def test_invalid_params_name_the_key(key, value):
    with pytest.raises((ValueError, LpguideError), match=key):
        UltrasoundParams(**{key: value})
    with pytest.raises(LpguideError, match="bogus"):
        UltrasoundParams.from_dict({"bogus": 1})


def test_speed_of_sound_moves_the_echoes_not_the_truth(sim, pose):
    """The scanner shows every echo as if sound went at 1540 m/s. Tissue at 1440 m/s puts the
    bone echo deeper by its depth x (1540 / 1440 - 1); 10 mm of fat at 1450 m/s over tissue at
    1580 m/s by 10 x (1540 / 1450 - 1) + (d - 10) x (1540 / 1580 - 1). The truth (where the bone
    is) does not move."""
    from lpguide.imaging.edges import detect_edges

    base = sim.simulate(pose)
    sv = base.pixel_spacing_mm[1]
    d = float(np.nanmedian(base.bone_surface_px)) * sv  # the bone's depth below the face, mm
    assert d > 15.0

    def shift(**speeds) -> float:
        f = sim.replace(**speeds).simulate(pose)
        assert np.array_equal(f.bone_surface_px, base.bone_surface_px, equal_nan=True)
        rows = detect_edges(f.bmode, f.pixel_spacing_mm).rows
        return float(np.nanmedian(rows - base.bone_surface_px)) * sv

    assert abs(shift()) < 0.1
    assert shift(tissue_sound_speed_m_s=1440.0) == pytest.approx(d * (1540 / 1440 - 1), abs=0.35)
    layered = 10 * (1540 / 1450 - 1) + (d - 10) * (1540 / 1580 - 1)
    assert shift(tissue_sound_speed_m_s=1580.0, fat_sound_speed_m_s=1450.0,
                 fat_thickness_mm=10.0) == pytest.approx(layered, abs=0.35)
    # a speed equal to the scanner's changes nothing at all
    same = sim.replace(tissue_sound_speed_m_s=1540.0, fat_thickness_mm=10.0).simulate(pose)
    assert np.array_equal(same.bmode, base.bmode)


def test_tissue_texture_breaks_rayleigh_keeps_the_mean_and_stays_in_the_phantom(sim, pose):
    """Tissue structure (``tissue_texture_db``): the envelope's SNR drops below Rayleigh's 1.91
    (bright clusters and dark gaps), the mean power stays, the truth does not move, and the
    structure is fixed in the phantom like the speckle (the same tissue when the probe returns)."""
    from sim.ultrasound.realism import speckle_snr

    plain = sim.simulate(pose)
    tex = sim.replace(tissue_texture_db=6.0, tissue_texture_mm=1.0, tissue_texture_anisotropy=3.0)
    f = tex.simulate(pose)
    sv = f.pixel_spacing_mm[1]
    rows, cols = slice(int(16 / sv), int(22 / sv)), slice(20, 90)
    snr = speckle_snr(f.bmode[rows, cols], sim.params.dynamic_range_db)["snr_linear"]
    assert snr < 1.6, snr
    # the mean power over all the tissue above the bone (6-40 mm down, 3 mm clear of the bone): a
    # 6 x 14 mm window holds only about 30 of the texture's log-normal cells, whose mean power
    # misses its expectation by up to 3.4 dB; over the whole tissue 0.0-0.9 dB (3 seeds, 2 views)
    r = np.arange(f.bmode.shape[0])[:, None]
    tissue = (r >= int(6 / sv)) & (r < int(40 / sv)) & (r < np.nan_to_num(f.bone_surface_px, nan=1e9) - int(3 / sv))
    lin = lambda b: np.mean(10 ** (b[tissue].astype(float) / 255 * sim.params.dynamic_range_db / 10))  # noqa: E731
    assert abs(10 * np.log10(lin(f.bmode) / lin(plain.bmode))) < 1.5  # mean power kept, dB
    assert np.array_equal(f.bone_surface_px, plain.bone_surface_px, equal_nan=True)
    far = tex.simulate(_shift(pose, 5.0))
    k = int(round(5.0 / f.pixel_spacing_mm[0]))
    assert _ncc(f.bmode[rows, 20 + k : 100 + k], far.bmode[rows, 20:100]) > 0.8
    assert np.array_equal(tex.simulate(pose).bmode, f.bmode)


def test_the_subcutaneous_band_changes_the_level_under_the_skin_only(sim, pose):
    plain = sim.simulate(pose)
    band = sim.replace(subcutaneous_mm=6.0, subcutaneous_echogenicity_db=10.0).simulate(pose)
    sv = plain.pixel_spacing_mm[1]
    skin = int(np.median(np.argmax(plain.bmode[:, 20:90] > 0, axis=0)))  # first non-black row
    inside = slice(skin + int(3.0 / sv), skin + int(6.0 / sv))
    below = slice(skin + int(10.0 / sv), skin + int(14.0 / sv))
    dr = sim.params.dynamic_range_db
    gain_db = lambda s: (band.bmode[s, 20:90].astype(float).mean() - plain.bmode[s, 20:90].astype(float).mean()) / 255 * dr  # noqa: E731
    assert 7.0 < gain_db(inside) < 13.0, gain_db(inside)
    assert abs(gain_db(below)) < 1.0, gain_db(below)


def test_the_real_part_alone_is_the_full_fields_real_part():
    from sim.ultrasound.speckle import ScattererField

    f = ScattererField(3, 0.5, 32, smoothing_mm=1.0)
    args = (np.array([1.0, 2.0, 3.0]), np.array([0.2, 0.0, 0.05]), np.array([0.0, 0.13, 0.0]), (40, 30))
    re, im = f.sample_plane(*args)
    (only,) = f.sample_plane(*args, real_only=True)
    assert np.array_equal(only, re) and not np.array_equal(re, im)


def test_the_compiled_add_at_is_numpys():
    """``_add_at`` (the specular echoes splatted into the IQ plane): ``numpy.add.at``'s sums
    exactly, repeated indices included."""
    from sim.ultrasound.simulator import _add_at

    rng = np.random.default_rng(3)
    for n in (0, 1, 5000):
        a = rng.standard_normal(700).astype(np.float32)
        b = a.copy()
        idx, v = rng.integers(0, 700, n), rng.standard_normal(n).astype(np.float32)
        np.add.at(a, idx, v)
        _add_at(b, idx, v)
        assert np.array_equal(a, b)


def test_the_compiled_plane_sampling_is_the_numpy_reference_bit_for_bit():
    """``sample_plane`` (compiled maps and blend) against ``_sample_lattice`` on the plane's
    points (numpy): the same float32 values exactly, on planes of every orientation, scale and
    size, far from the lattice's origin and across its period."""
    from sim.ultrasound.speckle import ScattererField

    rng = np.random.default_rng(7)
    for cells, spacing in ((64, 0.15), (17, 0.4)):
        f = ScattererField(11, spacing, cells, smoothing_mm=0.2)
        for _ in range(12):
            R = np.linalg.qr(rng.standard_normal((3, 3)))[0]
            o = rng.uniform(-300.0, 300.0, 3)
            du, dv = R[:, 0] * rng.uniform(0.03, 0.6), R[:, 1] * rng.uniform(0.03, 0.6)
            shape = (int(rng.integers(1, 700)), int(rng.integers(1, 200)))
            got = f.sample_plane(o, du, dv, shape)
            ref = f._sample_lattice(*f.plane_coords(o, du, dv, shape))
            assert all(g.shape == shape and g.dtype == np.float32 for g in got)
            assert all(np.array_equal(g, r) for g, r in zip(got, ref))


@pytest.mark.parametrize("changes", [
    {},  # skin band, fascia layers
    {"subcutaneous_mm": 12.0, "subcutaneous_echogenicity_db": 20.0, "fat_thickness_mm": 15.0,
     "fat_sound_speed_m_s": 1450.0, "tissue_sound_speed_m_s": 1580.0, "elevation_rays": 4},
])
def test_the_compiled_profiles_are_the_numpy_reference(sim, coarse, changes):
    """``_walk_profiles`` (a pass down the rows, the level carried by a constant factor between
    events) against the dense cumulative sums of ``_profiles_numpy``: the diffuse level of every
    sample and the log level at every query, in both orientations and with every band on (an
    even number of elevation rays adds a zero-weight central ray)."""
    s = sim.replace(**changes)
    for level, orientation in (("L3", "horizontal"), ("L4", "vertical")):
        hits, beam = s._cast(probe_pose_over(coarse, level, orientation))
        cr = s._crossings(*hits, beam)
        diffuse, levels = s._profiles(cr)
        ref_diffuse, ref_levels = s._profiles_numpy(cr)
        assert diffuse.shape == (s.params.samples, s.params.lines) and levels.shape == (len(ref_levels),)
        assert len(levels) > cr.n or s.params.layer_reflection == 0
        np.testing.assert_allclose(diffuse, ref_diffuse, rtol=1e-5, atol=1e-30)
        np.testing.assert_allclose(levels, ref_levels, rtol=1e-9, atol=1e-9)
        assert np.all(diffuse >= 0) and diffuse.max() > 0


def test_a_smooth_field_sampled_coarsely_and_interpolated_matches_the_full_sampling():
    """``sample_smooth_plane`` (the tissue texture's look-up): within 1.5 % RMS of the full
    sampling at half a lattice cell per step, aligned (a shifted grid would be far off), and
    the full sampling itself where the grid is already coarse."""
    from sim.ultrasound.speckle import ScattererField

    tex = ScattererField(5, 1.4, 32, smoothing_mm=2.8)
    o, du, dv = np.array([3.0, -7.0, 11.0]), np.array([0.2, 0.0, 0.03]), np.array([0.01, 0.6, 0.0])
    (full,) = tex.sample_plane(o, du, dv, (300, 128), real_only=True)
    smooth = tex.sample_smooth_plane(o, du, dv, (300, 128), max_step_cells=0.5)
    assert smooth.shape == full.shape and smooth.dtype == np.float32
    assert np.sqrt(np.mean((smooth - full) ** 2)) < 0.015 * full.std()
    (shifted,) = tex.sample_plane(o + 0.5 * du, du, dv, (300, 128), real_only=True)
    assert np.sqrt(np.mean((shifted - full) ** 2)) > 3 * np.sqrt(np.mean((smooth - full) ** 2))
    assert np.array_equal(tex.sample_smooth_plane(o, du * 10, dv, (300, 128)),
                          tex.sample_plane(o, du * 10, dv, (300, 128), real_only=True)[0])


def _echo_rows(f, half: int = 25) -> tuple[np.ndarray, np.ndarray]:
    """Per column with bone: the row offset (px) of the brightest pixel within ``half`` rows of
    the true surface, and its gray level."""
    off, gray = [], []
    for u in np.flatnonzero(np.isfinite(f.bone_surface_px)):
        v = f.bone_surface_px[u]
        lo = max(0, int(round(v)) - half)
        col = f.bmode[lo : int(round(v)) + half, u].astype(float)
        off.append(lo + int(np.argmax(col)) - v)
        gray.append(col.max())
    return np.array(off), np.array(gray)


def test_the_bone_relief_moves_the_echo_and_leaves_the_truth_on_the_mesh(sim, pose):
    """``bone_roughness_mm``: the echo scatters about the true surface (its offset's spread
    grows), the truth rows and masks stay the mesh's, the relief is fixed in the phantom (the
    same pose gives the same frame), and with the relief off a change of its length changes
    nothing."""
    plain = sim.simulate(pose)
    rough_sim = sim.replace(bone_roughness_mm=0.4)
    rough = rough_sim.simulate(pose)
    assert np.array_equal(rough.bone_surface_px, plain.bone_surface_px, equal_nan=True)
    assert np.array_equal(rough.bone_mask, plain.bone_mask) and np.array_equal(rough.shadow_mask, plain.shadow_mask)
    assert not np.array_equal(rough.bmode, plain.bmode)
    sv = sim.params.pixel_spacing_mm[1]
    spread = {k: float(np.std(_echo_rows(f)[0]) * sv) for k, f in (("plain", plain), ("rough", rough))}
    assert spread["rough"] > spread["plain"] + 0.1, spread
    assert np.array_equal(rough_sim.simulate(pose).bmode, rough.bmode)
    assert np.array_equal(sim.replace(bone_roughness_corr_mm=3.0).simulate(pose).bmode, plain.bmode)


def test_the_bone_echo_varies_along_a_rough_surface_and_a_diffuse_share_lights_the_flanks(sim, pose):
    """``bone_echo_variation_db`` spreads the echo's brightness along the surface: each bone
    entry's amplitude factor has that standard deviation in dB and mean power 1, and the echo's
    gray spreads; ``bone_diffuse_fraction`` raises the echo of the oblique parts (cos(theta) >
    cos(theta)**3), so the mean echo gray rises."""
    var = sim.replace(bone_echo_variation_db=8.0)
    hits, beam = var._cast(pose)
    cr = var._crossings(*hits, beam, T=pose)
    entry = (cr.med_after == 3) & (cr.med_before != 3)
    g = cr.bone_gain[entry]
    assert entry.sum() > 100 and np.all(cr.bone_gain[~entry] == 1.0)
    assert 5.0 < np.std(20 * np.log10(g)) < 11.0 and 0.6 < np.mean(g**2) < 1.6
    _, g0 = _echo_rows(sim.simulate(pose))
    _, g8 = _echo_rows(var.simulate(pose))
    _, gd = _echo_rows(sim.replace(bone_diffuse_fraction=0.6).simulate(pose))
    assert np.std(g8) > np.std(g0) + 3.0, (np.std(g0), np.std(g8))
    assert np.mean(gd) > np.mean(g0) + 2.0, (np.mean(g0), np.mean(gd))
