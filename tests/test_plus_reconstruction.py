"""Real PLUS data: detected bone edges, mapped through PLUS's chain, fall on bright voxels of
PLUS's own reconstruction of the same sweep (``experiments/bench/plus.py``)."""

from __future__ import annotations

import numpy as np
import pytest

from lpguide.imaging.edges import DEFAULT_METHOD
from lpguide.paths import shared_data_dir

PLUS_DIR = shared_data_dir() / "plus-spine-us"
FRAMES = list(range(0, 21, 4))  # 6 of the 21 frames: ~3 s

needs_data = pytest.mark.skipif(not PLUS_DIR.is_dir(), reason=f"no PLUS data at {PLUS_DIR}")
pytestmark = [pytest.mark.shared_data, needs_data]

# Margins, measured on FRAMES with dp (2026-12-14): bright (Otsu) fraction 0.88, random 0.29
# (3.1x), 3 mm deeper 0.08 (11x), same-depth random 0.50 (+0.38), frame/volume r 0.987. With a
# chain shifted 3 mm sideways, 3 mm along the sweep, 3 mm in depth, with the rotation transposed
# or the frames' transforms reversed, the fraction is at most 0.54, at most 2.0x random, 2.3x
# deeper, +0.06 over same-depth, and r at most 0.91.
MIN_FRACTION = 0.70
MIN_X_RANDOM = 2.5
MIN_X_DEEPER = 5.0
MIN_OVER_SAME_DEPTH = 0.20
MIN_R = 0.95


@pytest.fixture(scope="module")
def bench():
    """The benchmark module (its functions are the measurement)."""
    pytest.importorskip("SimpleITK")
    import experiments.bench.plus as mod

    return mod


@pytest.fixture(scope="module")
def data(bench):
    """Frames, chain and reconstruction, read once."""
    return bench.load(PLUS_DIR)


@pytest.fixture(scope="module")
def brights(bench, data):
    return bench.bright_definitions(data.volume)


def _failures(res: dict, method: str) -> list[str]:
    """Which of the criteria a measurement misses (empty: all met)."""
    r = res["methods"][method]
    edge = r["edge"]["bright_fraction_otsu"]
    rnd = res["random"]["bright_fraction_otsu"]
    deep = r["deeper_3mm"]["bright_fraction_otsu"]
    same = r["same_depth"]["bright_fraction_otsu"]
    rr = res["frame_volume_agreement"]["pearson_r"]
    checks = {
        f"fraction {edge:.3f} >= {MIN_FRACTION}": edge >= MIN_FRACTION,
        f"fraction {edge:.3f} >= {MIN_X_RANDOM} x random {rnd:.3f}": edge >= MIN_X_RANDOM * rnd,
        f"fraction {edge:.3f} >= {MIN_X_DEEPER} x 3 mm deeper {deep:.3f}": edge >= MIN_X_DEEPER * deep,
        f"fraction {edge:.3f} >= same depth {same:.3f} + {MIN_OVER_SAME_DEPTH}":
            edge >= same + MIN_OVER_SAME_DEPTH,
        f"frame/volume r {rr:.3f} >= {MIN_R}": rr >= MIN_R,
    }
    return [k for k, ok in checks.items() if not ok]


def test_default_edges_fall_on_bright_voxels(bench, data, brights):
    """The default method's points are far more often on bright voxels than every baseline."""
    res = bench.evaluate(data, FRAMES, [DEFAULT_METHOD], seed=0, brights=brights)
    edge = res["methods"][DEFAULT_METHOD]["edge"]
    print({k: v for k, v in edge.items() if "otsu" in k or k.startswith("n_")},
          "random", res["random"]["bright_fraction_otsu"])
    assert edge["n_used"] > 100 * len(FRAMES)
    assert edge["n_outside_volume"] == 0  # the volume is these frames' bounding box
    assert _failures(res, DEFAULT_METHOD) == []


def _corrupted(T: np.ndarray, kind: str) -> np.ndarray:
    unit = T[:, :3, :3] / np.linalg.norm(T[:, :3, :3], axis=1, keepdims=True)
    out = T.copy()
    if kind == "transposed":
        out[:, :3, :3] = np.swapaxes(T[:, :3, :3], 1, 2)
    elif kind == "reversed":
        out = T[::-1].copy()
    else:
        out[:, :3, 3] += 3.0 * unit[:, :, {"u": 0, "v": 1, "normal": 2}[kind]]
    return out


@pytest.mark.parametrize("kind", ["transposed", "reversed", "u", "v", "normal"])
def test_wrong_chain_fails_the_criteria(bench, data, brights, kind):
    """A chain shifted 3 mm (along u, v or the sweep), transposed or mispaired misses them."""
    bad = _corrupted(data.ref_T_imagepx, kind)
    res = bench.evaluate(data, FRAMES, [DEFAULT_METHOD], seed=0, brights=brights,
                         ref_T_imagepx=bad)
    failed = _failures(res, DEFAULT_METHOD)
    assert any("x random" in f for f in failed), failed  # not only the frame/volume r
