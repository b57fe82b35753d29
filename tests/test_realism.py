"""The realism statistics (sim/ultrasound/realism.py) on images whose answer is known, and on the
real PLUS recordings the twin is compared with (experiments/bench/realism.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from sim.ultrasound.realism import (
    GRID_MM,
    STATISTICS,
    SURFACE_STATISTICS,
    autocorrelation_half_width_mm,
    echo_fwhm_mm,
    frame_statistics,
    surface_to_grid,
    target_range,
    to_grid,
)


def test_to_grid_keeps_the_top_45_mm_in_square_pixels():
    fine = np.zeros((800, 400), np.uint8)  # 0.075 mm axial, 0.1 mm lateral: 60 x 40 mm
    g = to_grid(fine, (0.1, 0.075))
    assert g.shape == (300, 267)  # 45 mm / 0.15, 40 mm / 0.15
    coarse = np.full((300, 100), 7, np.uint8)  # 0.2 x 0.2 mm: 60 x 20 mm, interpolated up
    g = to_grid(coarse, (0.2, 0.2))
    assert g.shape == (300, 133) and np.allclose(g, 7)


@pytest.mark.parametrize("sigma_px", [(2.0, 4.0), (3.0, 1.5)])
def test_speckle_half_width_of_filtered_noise(sigma_px):
    """White noise smoothed by a Gaussian of sigma s has the autocorrelation of a Gaussian of
    sigma s * sqrt(2): its half-width at half maximum is s * sqrt(2) * sqrt(2 ln 2)."""
    rng = np.random.default_rng(3)
    patch = gaussian_filter(rng.standard_normal((600, 600)), sigma_px)
    for axis, s in enumerate(sigma_px):
        expect = s * np.sqrt(2.0) * np.sqrt(2.0 * np.log(2.0)) * GRID_MM
        assert autocorrelation_half_width_mm(patch, axis) == pytest.approx(expect, rel=0.08)
    assert np.isnan(autocorrelation_half_width_mm(np.ones((20, 20)), 0))


def test_echo_fwhm_of_a_gaussian_echo_over_a_floor():
    rows = np.arange(200, dtype=float)
    profile = 20.0 + 180.0 * np.exp(-0.5 * ((rows - 100.0) / 4.0) ** 2)
    assert echo_fwhm_mm(profile, 101) == pytest.approx(2.0 * np.sqrt(2.0 * np.log(2.0)) * 4.0 * GRID_MM, rel=0.02)
    # an echo that does not fall to half inside the window has no width
    assert np.isnan(echo_fwhm_mm(np.full(200, 50.0), 100))


def test_frame_statistics_of_a_bone_echo_over_a_shadow():
    """A flat bone echo at 20 mm over a shadow, speckle-free tissue falling 1 gray level per
    mm: the depth slope is -10 / 255 * 60 dB/cm, the echo is where it was put, the shadow darker
    than the tissue."""
    depth_mm = np.arange(300) * GRID_MM
    col = 120.0 - depth_mm  # 1 gray level per mm
    img = np.repeat(col[:, None], 200, axis=1)
    r = int(round(20.0 / GRID_MM))
    img[r - 3 : r + 4] = 240.0
    img[r + 4 :] = 5.0
    s = frame_statistics(img, 60.0)
    assert set(s) == set(STATISTICS)
    assert s["bone_columns_fraction"] > 0.9
    assert s["echo_to_tissue_db"] > 20.0 and s["shadow_to_tissue_db"] < -20.0
    assert 0.7 < s["bone_echo_fwhm_mm"] < 1.4  # 7 rows of 0.15 mm, smoothed edges
    flat = frame_statistics(np.repeat(col[:, None], 200, axis=1), 60.0)
    assert flat["depth_slope_db_per_cm"] == pytest.approx(-10.0 / 255.0 * 60.0, rel=1e-6)
    assert np.isnan(flat["bone_echo_fwhm_mm"]) and flat["bone_columns_fraction"] == 0.0


def test_the_surface_statistics_read_the_echo_at_the_known_surface_not_a_found_one():
    """The same echo at 20 mm: given its rows, its gray level and its height over the tissue in
    front of it are measured there, a surface put 5 mm too deep reads the shadow, none gives NaN."""
    depth_mm = np.arange(300) * GRID_MM
    img = np.repeat((120.0 - depth_mm)[:, None], 200, axis=1)
    r = int(round(20.0 / GRID_MM))
    img[r : r + 5] = 240.0
    img[r + 5 :] = 5.0
    at = frame_statistics(img, 60.0, surface=np.full(200, float(r)))
    assert at["surface_gray_p50"] == pytest.approx(240.0)
    tissue = np.mean(10.0 ** (((120.0 - depth_mm[r - 33 : r - 13]) / 255.0 - 1.0) * 3.0))  # 2-5 mm above
    expect = 20.0 * np.log10(10.0 ** ((240.0 / 255.0 - 1.0) * 3.0) / tissue)
    assert at["surface_to_tissue_db"] == pytest.approx(expect, rel=1e-6)
    deep = frame_statistics(img, 60.0, surface=np.full(200, r + 5.0 / GRID_MM))
    assert deep["surface_gray_p50"] == pytest.approx(5.0) and deep["surface_to_tissue_db"] < -20.0
    none = frame_statistics(img, 60.0)
    assert np.isnan(none["surface_gray_p50"]) and np.isnan(none["surface_to_tissue_db"])
    # half the columns annotated: the median is over those
    half = np.full(200, np.nan)
    half[:100] = r
    assert frame_statistics(img, 60.0, surface=half)["surface_gray_p50"] == pytest.approx(240.0)


def test_the_tissue_texture_is_the_spread_of_block_levels_in_front_of_the_bone():
    """Blocks of 1.5 mm whose levels are drawn with a 4 dB spread, over a depth trend (each
    depth's median is removed) and above a surface under which everything is black (the shadow:
    left out): the texture reads 4 dB."""
    from sim.ultrasound.realism import tissue_texture_db

    rng = np.random.default_rng(0)
    b = 10  # 1.5 mm in 0.15 mm pixels
    db = rng.normal(0.0, 4.0, (30, 40)) - np.arange(30)[:, None] * 1.5  # 30 x 40 blocks, 1.5 dB per block row
    env = np.kron(10.0 ** (db / 20.0), np.ones((b, b)))
    surface = np.full(env.shape[1], np.nan)
    surface[:200] = 200.0  # bone at 30 mm under the left half: the blocks ending at 28.5 mm and above count
    env[200:, :200] = 1e-6
    assert tissue_texture_db(env, surface) == pytest.approx(4.0, rel=0.1)
    assert tissue_texture_db(env, np.full(env.shape[1], np.nan)) > 10.0  # the shadow counted
    assert np.isnan(tissue_texture_db(env, np.full(env.shape[1], 5.0)))  # no tissue in front of it


def test_a_surface_moves_to_the_grid_with_its_image():
    """Rows at 0.1 mm lateral x 0.075 mm axial -> 0.15 mm grid pixels: a surface at 30 mm under
    the left half of a 40 mm wide image stays at 30 mm under the left half of the grid."""
    rows = np.full(400, np.nan)
    rows[:200] = 400.0  # 30 mm
    g = surface_to_grid(rows, (0.1, 0.075), 267)
    assert np.allclose(g[np.isfinite(g)], 200.0)  # 30 mm / 0.15
    assert np.isfinite(g[:133]).all() and np.isnan(g[134:]).all()


def test_target_range_moves_each_end_out_by_15_percent():
    assert target_range([2.0, 10.0]) == pytest.approx((1.7, 11.5))
    assert target_range([-23.0, -7.0]) == pytest.approx((-26.45, -5.95))


@pytest.mark.shared_data
def test_the_real_recordings_are_read_with_their_calibrated_spacing():
    from experiments.bench.realism import REAL_RECORDINGS, real_recording
    from sim.ultrasound.realism import recording_statistics

    spacing = {"SpinePhantomFreehand": (0.0854, 0.0790), "BoneUltrasound_L14": (0.0854, 0.0854)}
    for name in REAL_RECORDINGS:
        rec = real_recording(name)
        assert len(rec.frames) == 21 and np.allclose(rec.spacing_mm, spacing[name], atol=5e-4)
        assert rec.frames[0].min() >= 0 and (rec.frames[0] > 0).mean() > 0.9  # the B-mode region only
        stats = recording_statistics(rec.grid()[::5], rec.dynamic_range_db)
        assert all(np.isfinite(v) for k, v in stats.items() if k not in SURFACE_STATISTICS), stats
        # the annotation comes with it, moved into the cropped frame: bright where it says bone
        assert sum(sf is not None for sf in rec.surfaces) == (21 if name == "SpinePhantomFreehand" else 7)
        stats = rec.statistics()
        assert all(np.isfinite(v) for v in stats.values()), stats
        assert stats["surface_gray_p50"] > 120 and stats["surface_to_tissue_db"] > 15


def test_the_realism_table_says_where_each_twin_lies():
    from experiments.bench.realism import markdown_table, realism_table

    real = {"A": dict.fromkeys(STATISTICS, 10.0), "B": dict.fromkeys(STATISTICS, 20.0)}
    twin = dict.fromkeys(STATISTICS, 22.0)
    twin["gray_p50"] = 40.0
    twin["speckle_snr"] = float("nan")
    rows = {r["statistic"]: r for r in realism_table({"ideal": twin, "fit": dict.fromkeys(STATISTICS, 15.0)}, real)}
    assert rows["gray_p10"]["target"] == pytest.approx([8.5, 23.0]) and rows["gray_p10"]["inside"]["ideal"]
    assert not rows["gray_p50"]["inside"]["ideal"] and not rows["speckle_snr"]["inside"]["ideal"]
    assert all(r["inside"]["fit"] for r in rows.values())
    md = markdown_table(list(rows.values()))
    assert "| statistic | unit | twin, ideal | twin, fit | A | B | target |" in md
    assert "| `gray_p50` | 0-255 | **40.00** | 15.00 | 10.00 | 20.00 | 8.50 .. 23.00 |" in md
    assert md.count("\n") == len(STATISTICS) + 1


# -- appearances -----------------------------------------------------------------------------------

def test_the_fitted_appearance_is_valid_and_says_where_it_came_from():
    import json

    from sim.ultrasound import UltrasoundParams
    from sim.ultrasound.appearance import (
        APPEARANCE_DIR,
        BOUNDS,
        appearance_names,
        appearance_overrides,
    )

    assert appearance_names()[0] == "ideal" and "plus-fit" in appearance_names()
    assert appearance_overrides("ideal") == {}
    over = appearance_overrides("plus-fit")
    assert set(over) <= set(BOUNDS) and all(BOUNDS[k][0] <= v <= BOUNDS[k][1] for k, v in over.items())
    UltrasoundParams(**over)  # a valid scanner
    doc = json.loads((APPEARANCE_DIR / "plus-fit.json").read_text())
    assert doc["loss_after"] < doc["loss_before"] and doc["command"].startswith("python -m experiments.fit_appearance")
    assert set(doc["fitted_to"]) == {"SpinePhantomFreehand", "BoneUltrasound_L14"}
    # on the fit's own frames more statistics lie in the real range than before, and the loss
    # fell five-fold (which ones stay out is in the README)
    def inside(stats: dict) -> int:
        return sum(target_range([r[k] for r in doc["statistics_real"].values()])[0] <= stats[k]
                   <= target_range([r[k] for r in doc["statistics_real"].values()])[1] for k in stats)

    assert set(doc["statistics_after"]) <= set(STATISTICS)  # a file may predate a statistic
    assert inside(doc["statistics_after"]) > inside(doc["statistics_before"])
    assert doc["loss_after"] < 0.2 * doc["loss_before"]
    with pytest.raises(ValueError, match="unknown ultrasound appearance 'nope'"):
        appearance_overrides("nope")


def test_the_phantom_matched_appearance_says_what_it_was_fitted_on():
    """spine-phantom-fit: fitted to the real spine phantom alone, on kyoto-lp2a with its tips as
    shallow as the phantom's (10 mm), transverse frames like the recording; the fascia lines
    set off by hand (a gel phantom has none) and not fitted, the rough bone surface fitted; every
    statistic of today measured."""
    import json

    from sim.ultrasound import UltrasoundParams
    from sim.ultrasound.appearance import (
        APPEARANCE_DIR,
        BOUNDS,
        appearance_anatomy,
        appearance_overrides,
    )

    doc = json.loads((APPEARANCE_DIR / "spine-phantom-fit.json").read_text())
    assert set(doc["fitted_to"]) == {"SpinePhantomFreehand"}
    assert appearance_anatomy("spine-phantom-fit") == {"tissue": {"skin_depth_mm": 10.0}}
    assert appearance_anatomy("plus-fit") == {} and appearance_anatomy("ideal") == {}
    assert "transverse" in doc["twin_frames"] and "sagittal" not in doc["twin_frames"]
    assert doc["start_values"]["layer_reflection"] == 0.0 and "layer_reflection" not in doc["fitted"]
    assert appearance_overrides("spine-phantom-fit")["layer_reflection"] == 0.0
    assert set(doc["statistics_after"]) == set(STATISTICS)
    assert doc["loss_after"] < 0.6 * doc["loss_before"]  # 11.4 -> 3.1
    # the rough bone surface is fitted with the rest (its echo 2.0 mm thick on the real phantom)
    rough = {"bone_roughness_mm", "bone_echo_variation_db", "bone_diffuse_fraction"}
    assert rough <= set(doc["fitted"]) and appearance_overrides("spine-phantom-fit")["bone_roughness_mm"] > 0
    over = appearance_overrides("spine-phantom-fit")
    assert all(BOUNDS[k][0] <= v <= BOUNDS[k][1] for k, v in over.items())
    UltrasoundParams(**over)


def test_the_tissue_appearance_is_fitted_to_the_real_tissue_and_the_realistic_twin_uses_it():
    """tissue-fit: fitted to BoneUltrasound_L14 alone (real fascia and muscle over bone) on frames
    of that recording's anatomy (one rounded bone, sim.phantom.dome), every setting fitted, the
    fascia lines and the tissue's texture among them; measured on the spine with the recording's
    bone depth (22 mm); it is the appearance of scenarios/realistic.yaml and of the bench's
    realistic twin."""
    import json

    import yaml

    from experiments.bench.twin import realistic_overrides
    from lpguide.paths import REPO_ROOT
    from sim.ultrasound import UltrasoundParams
    from sim.ultrasound.appearance import (
        APPEARANCE_DIR,
        BOUNDS,
        appearance_anatomy,
        appearance_overrides,
    )

    doc = json.loads((APPEARANCE_DIR / "tissue-fit.json").read_text())
    assert set(doc["fitted_to"]) == {"BoneUltrasound_L14"} and set(doc["fitted"]) == set(BOUNDS)
    assert doc["twin_frames"].startswith("bone-dome") and "--dome" in doc["command"]
    assert appearance_anatomy("tissue-fit") == {"tissue": {"skin_depth_mm": 22.0}}
    assert set(doc["statistics_after"]) == set(STATISTICS)
    # the last of four fits (README): 3.0 -> 1.5, 11 of the 16 statistics within the recording's
    # value +-15 %
    assert doc["loss_after"] < 0.6 * doc["loss_before"] and doc["loss_before"] < 5.0
    real = doc["statistics_real"]["BoneUltrasound_L14"]
    inside = [k for k, v in doc["statistics_after"].items()
              if target_range([real[k]])[0] <= v <= target_range([real[k]])[1]]
    assert len(inside) >= 11, inside
    over = appearance_overrides("tissue-fit")
    assert over["layer_reflection"] > 0 and over["tissue_texture_db"] > 0  # real fascia and muscle
    assert all(BOUNDS[k][0] <= v <= BOUNDS[k][1] for k, v in over.items())
    UltrasoundParams(**over)
    realistic = yaml.safe_load((REPO_ROOT / "scenarios" / "realistic.yaml").read_text())
    assert realistic["ultrasound"]["appearance"] == "tissue-fit"
    assert {k: realistic_overrides()[k] for k in over} == over


def test_the_dome_is_the_tissue_recordings_anatomy():
    """sim.phantom.dome: one bone cylinder (radius 18 mm) with its top 22 mm under the skin, as in
    BoneUltrasound_L14; the probe across it sees an arc 2 x 18 mm wide at most, its top at 22 mm
    less the probe's 1 mm press, and moving the probe moves the arc."""
    from experiments.bench.edges import make_dome_frames
    from sim.phantom.dome import dome_phantom

    ph = dome_phantom()
    assert ph.tissue.is_watertight and ph.bones["L3"].is_watertight and ph.dural_sac.is_watertight
    frames, info = make_dome_frames(2, 3, "ideal")
    for f, i in zip(frames, info):
        rows, (su, sv) = f.bone_surface_px, f.pixel_spacing_mm
        assert float(np.nanmin(rows)) * sv == pytest.approx(21.0, abs=0.5)
        cols = np.flatnonzero(np.isfinite(rows))
        assert (cols[-1] - cols[0]) * su <= 36.5
        top_mm = (float(np.nanargmin(rows)) - (len(rows) - 1) / 2) * su  # from the image centre
        assert top_mm == pytest.approx(-i["lateral_offset_mm"], abs=0.6)
    with pytest.raises(ValueError, match="out of range"):
        dome_phantom(radius_mm=0.5)


def test_an_appearance_file_may_only_set_appearance_settings(tmp_path, monkeypatch):
    import sim.ultrasound.appearance as A

    monkeypatch.setattr(A, "APPEARANCE_DIR", tmp_path)
    (tmp_path / "odd.json").write_text('{"params": {"white_level_db": 40, "depth_in": 6}}')
    assert A.appearance_names() == ("ideal", "odd")
    with pytest.raises(ValueError, match=r"params \['depth_in'\] are not appearance settings"):
        A.appearance_overrides("odd")


def test_the_loss_is_zero_outside_nothing_and_the_fit_finds_a_known_optimum():
    from sim.ultrasound import UltrasoundParams
    from sim.ultrasound.appearance import appearance_loss, fit_appearance

    real = {"A": dict.fromkeys(STATISTICS, 10.0), "B": dict.fromkeys(STATISTICS, 20.0)}
    lo, hi = target_range([10.0, 20.0])
    mid, width = 0.5 * (lo + hi), hi - lo
    assert appearance_loss(dict.fromkeys(STATISTICS, mid), real) == pytest.approx(0.0)
    inside = appearance_loss(dict.fromkeys(STATISTICS, hi - 0.01), real)
    assert 0.0 < inside < 0.03 * len(STATISTICS)  # only the pull to the middle
    assert appearance_loss(dict.fromkeys(STATISTICS, hi + width), real) > len(STATISTICS)
    assert appearance_loss(dict.fromkeys(STATISTICS, float("nan")), real) == pytest.approx(len(STATISTICS))

    # statistics that sit at the middle when the white level is 50 dB, whatever else
    def statistics_of(p: UltrasoundParams) -> dict:
        return dict.fromkeys(STATISTICS, mid + (p.white_level_db - 50.0) * width / 10.0)

    fit = fit_appearance(statistics_of, UltrasoundParams(), real, max_evaluations=400)
    assert fit.params["white_level_db"] == pytest.approx(50.0, abs=0.1)
    assert fit.loss_after < 1e-3 < fit.loss_before


def test_a_scenario_picks_an_appearance():
    from lpguide.errors import UsageError
    from sim.scenario import validate
    from sim.session import ultrasound_params_from_scenario
    from sim.ultrasound.appearance import appearance_overrides

    s = validate({"ultrasound": {"appearance": "plus-fit"}}, "s.yaml")
    p = ultrasound_params_from_scenario(s, seed=0)
    assert all(getattr(p, k) == v for k, v in appearance_overrides("plus-fit").items())
    assert ultrasound_params_from_scenario(validate({}, "s.yaml"), seed=0).white_level_db == 34.0
    with pytest.raises(UsageError, match="ultrasound.appearance = 'x'"):
        validate({"ultrasound": {"appearance": "x"}}, "s.yaml")


def test_a_fit_of_some_settings_leaves_the_others_where_they_started():
    from sim.ultrasound import UltrasoundParams
    from sim.ultrasound.appearance import FITTED, fit_appearance

    real = {"A": dict.fromkeys(STATISTICS, 10.0), "B": dict.fromkeys(STATISTICS, 20.0)}
    lo, hi = target_range([10.0, 20.0])
    mid, width = 0.5 * (lo + hi), hi - lo

    def statistics_of(p: UltrasoundParams) -> dict:  # the middle at 50 dB white, 0.5 attenuation
        return dict.fromkeys(STATISTICS, mid + ((p.white_level_db - 50.0) / 10.0
                                                + (p.attenuation_db_cm_mhz - 0.5)) * width)

    base = UltrasoundParams(attenuation_db_cm_mhz=0.9)
    fit = fit_appearance(statistics_of, base, real, max_evaluations=300, keys=("white_level_db",))
    assert set(fit.params) == set(FITTED)
    assert fit.params["attenuation_db_cm_mhz"] == 0.9  # not fitted: as it started
    assert fit.params["white_level_db"] == pytest.approx(46.0, abs=0.1)  # what makes up for it
    assert all(fit.params[k] == pytest.approx(float(getattr(base, k))) for k in FITTED if k != "white_level_db")
    # random starts find the optimum Nelder-Mead alone may miss; they count in the evaluations
    many = fit_appearance(statistics_of, base, real, max_evaluations=300, starts=40)
    assert many.loss_after <= fit.loss_after + 1e-6 and many.evaluations <= 301
    with pytest.raises(ValueError, match="not appearance settings"):
        fit_appearance(statistics_of, base, real, keys=("depth_in",))


@pytest.mark.parametrize("args, says", [
    (["--fit", "depth_in"], "--fit 'depth_in': not appearance settings"),
    (["--set", "white_level_db=bright"], "--set 'white_level_db=bright': use KEY=NUMBER"),
    (["--set", "gain=3"], "--set 'gain=3': use KEY=NUMBER"),
    (["--orientations", "oblique"], "--orientations 'oblique': use horizontal and/or vertical"),
    (["--skin-depth", "500"], "--skin-depth 500.0: out of range 3-120 mm"),
    (["--start", "nope"], "--start 'nope': unknown"),
])
def test_the_fit_command_refuses_bad_arguments_in_one_line_and_writes_nothing(args, says, capsys,
                                                                             tmp_path, monkeypatch):
    import experiments.fit_appearance as F
    import sim.ultrasound.appearance as A

    monkeypatch.setattr(A, "APPEARANCE_DIR", tmp_path)
    monkeypatch.setattr(F, "time", None)  # nothing may start before the arguments are checked
    assert F.main(["--name", "x", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and "\n" not in err
    assert not list(tmp_path.iterdir())


def test_twin_frames_are_made_like_a_recording_on_its_appearances_anatomy():
    """The edges benches' frames at one gain and orientation (as a real recording was made), on
    the anatomy the appearance was fitted on: spine-phantom-fit's tips 10 mm under the skin, the
    ideal twin's 20 mm."""
    from experiments.bench.edges import make_frames

    how = {"gains": (60,), "orientations": ("horizontal",)}
    frames, info = make_frames(4, 1, False, "spine-phantom-fit", **how)
    assert {i["gain"] for i in info} == {60} and {i["orientation"] for i in info} == {"horizontal"}
    default, _ = make_frames(4, 1, False, "ideal", **how)

    def shallowest_mm(fr):
        return min(float(np.nanmin(f.bone_surface_px)) * f.pixel_spacing_mm[1] for f in fr)

    assert shallowest_mm(default) - shallowest_mm(frames) == pytest.approx(10.0, abs=1.5)


def test_the_histogram_picture_draws_every_curve():
    """docs/us_real_vs_sim.jpg's histograms: one curve and label per recording, however many
    (five colours had dropped the sixth and seventh twin silently)."""
    from experiments.bench.realism import draw_hist

    hists = [np.eye(256)[40 + 25 * k] * 100 + 1 for k in range(7)]
    img = draw_hist(hists, [f"r{k}" for k in range(7)], (2000, 220))
    colours = {tuple(int(c) for c in px) for px in img.reshape(-1, 3)}
    palette = [(80, 200, 255), (120, 255, 120), (255, 160, 60), (255, 90, 255), (90, 90, 255),
               (60, 255, 255), (210, 210, 210)]
    assert all(c in colours for c in palette)
