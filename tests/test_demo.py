"""``riskmm demo --quick`` end to end (marked ``demo``; runs in CI, ≤ 3 minutes on 2 cores): the
report has every metric for every row and every figure."""

import json

import pytest

from riskmm.evaluate import METRICS

ROWS = ("riskmm", "ego_only", "cnn_planner", "constant_velocity", "gt_trajectory")


def _check_report(out):
    rep = json.loads((out / "report.json").read_text())
    assert tuple(rep["rows"]) == ROWS
    for name in ("riskmm", "ego_only", "cnn_planner"):
        assert set(rep["rows"][name]) == set(METRICS), name
    assert {"ade", "cr"} <= set(rep["rows"]["constant_velocity"])
    assert "cr" in rep["rows"]["gt_trajectory"]
    md = (out / "report.md").read_text()
    for metric in METRICS:
        assert metric in md
    figs = rep["figures"]
    paths = [figs["losses"], figs["robustness"], *figs["fig3"], *figs["fig4"]]
    assert figs["fig3"] and figs["fig4"]
    for p in paths:
        assert (out / p).stat().st_size > 5000, p
        assert f"]({p})" in md
    assert set(rep["ordering"]) == {
        "riskmm ap@0.5 > ego_only",
        "riskmm epa > ego_only",
        "riskmm ade < cnn_planner",
        "riskmm ade < constant_velocity",
    }
    return rep


def _model_complete() -> bool:
    try:
        from riskmm.config import load_config
        from riskmm.models import RiskMM
    except ImportError:
        return False
    cfg = load_config("demo")
    m = RiskMM(cfg.model, cfg.data)
    parts = ("detection_head", "prediction_head", "occupancy_head", "risk_map", "planner")
    return all(getattr(m, p, None) is not None for p in parts)


@pytest.mark.demo
@pytest.mark.skipif(not _model_complete(), reason="riskmm.models has not got all its stages yet")
def test_quick_demo_with_the_real_model(tmp_path):
    from riskmm.cli import main

    assert main(["demo", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    rep = _check_report(tmp_path)
    assert rep["settings"]["quick"] is True
    assert rep["timing_s"]["total"] < 180
