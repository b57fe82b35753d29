"""experiments.bone_relief: its arguments checked before any work, and its table."""

from __future__ import annotations

import pytest

from experiments import bone_relief


@pytest.mark.parametrize("argv, needle", [(["--seeds", "a,b"], "--seeds"), (["--seeds", "-1"], "--seeds"),
                                          (["--frames", "0"], "--frames")])
def test_bad_arguments_get_one_line_and_exit_2(argv, needle, capsys, monkeypatch):
    monkeypatch.setattr(bone_relief, "measure", lambda *a: pytest.fail("work started before the check"))
    assert bone_relief.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err


def test_the_table_has_a_row_per_setting_and_the_real_recording():
    stats = {"bone_echo_fwhm_mm": 1.6, "surface_gray_p50": 159.0, "surface_to_tissue_db": 26.6}
    dp = [{"edge_error_mm_mean": 2.0, "edge_recall": 0.5, "edge_precision": 0.9}] * 2
    res = {"real": stats, "variants": {n: {"overrides": ov, "statistics": stats, "dp": dp}
                                       for n, ov in bone_relief.VARIANTS.items()}}
    md = bone_relief.markdown(res, [1, 2]).splitlines()
    assert len(md) == 3 + len(bone_relief.VARIANTS) and "seeds 1 / 2" in md[0]
    assert md[3].endswith("| 2.00 / 2.00 | 0.50 / 0.90 |")
