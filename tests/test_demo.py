"""``riskmm demo --quick`` end to end (marked ``demo``; runs in CI, a few minutes on 2 cores): the
report has every metric, its interval and every ordering for every row, and every figure; and the
ordering rule of the report, on numbers made up for it."""

import json
import math

import numpy as np
import pytest

from riskmm.engine.evaluation import METRICS
from riskmm.report.demo_report import CLAIMS, Claim, decide, expected_orderings

ROWS = (
    "riskmm",
    "riskmm_star",
    "ego_only",
    "cnn_planner",
    "cnn_residual",
    "route_cv",
    "constant_velocity",
    "gt_trajectory",
)
MODEL_ROWS = ("riskmm", "riskmm_star", "ego_only", "cnn_planner", "cnn_residual")


def _check_report(out, seeds):
    rep = json.loads((out / "report.json").read_text())
    assert tuple(rep["rows"]) == ROWS
    for name in MODEL_ROWS:
        assert set(METRICS) <= set(rep["rows"][name]), name
        assert set(rep["ci95"][name]) >= {"ap@0.5", "epa", "ade", "cr"}, name
        # the per-seed table: every planner row, every seed
        assert set(rep["seeds"][name]) == {str(s) for s in seeds}, name
        assert {"ade", "cr"} <= set(rep["seeds"][name][str(seeds[0])])
        # the row is the mean over its seeds
        mean = np.mean([rep["seeds"][name][str(s)]["ade"] for s in seeds])
        assert rep["rows"][name]["ade"] == pytest.approx(mean), name
    for name in ("riskmm", "riskmm_star"):  # rows with a risk map
        assert {"risk_lift", "risk_entropy"} <= set(rep["rows"][name])
        assert {"risk_lift", "risk_entropy"} <= set(rep["ci95"][name])
    assert "risk_lift" not in rep["rows"]["cnn_planner"]
    for name in ("constant_velocity", "route_cv"):
        assert {"ade", "cr"} <= set(rep["rows"][name])
        assert {"ade", "cr"} <= set(rep["ci95"][name])
    assert "cr" in rep["rows"]["gt_trajectory"]
    assert set(rep["ordering"]) == {c.name for c in CLAIMS}
    for k in (
        "riskmm ade < route_cv",
        "riskmm_mean_map ade > 1.1 x riskmm",
        "riskmm risk_lift > 2 x riskmm_mean_map",
        "riskmm ade < ego_only",
    ):
        assert k in rep["ordering"]
    for name in ("uniform_risk_map", "mean_map"):
        assert {"ade", "ade_learned_map", "ci95", "risk_lift"} <= set(rep["ablation"][name])
    assert set(rep["reference_maps"]) == {"mean_map", "gaussian"}
    for v in rep["reference_maps"].values():
        assert np.isfinite(v["risk_lift"])
    # the mean map's lift is the lift the ablation measured with that map in place
    assert rep["reference_maps"]["mean_map"]["risk_lift"] == pytest.approx(
        rep["ablation"]["mean_map"]["risk_lift"]
    )
    for v in rep["ordering"].values():
        assert set(v) == {"held", "diff", "ci95"} and isinstance(v["held"], bool)
    md = (out / "report.md").read_text()
    for metric in (*METRICS, "risk_lift"):
        assert metric in md
    for claim in rep["ordering"]:
        assert claim in md
    figs = rep["figures"]
    paths = [figs["losses"], figs["robustness"], *figs["fig3"], *figs["fig4"]]
    assert figs["fig3"] and figs["fig4"]
    for p in paths:
        assert (out / p).stat().st_size > 5000, p
        assert f"]({p})" in md
    cl = rep["closed_loop"]
    assert set(cl["policies"]) == {
        "expert",
        "route_cv",
        "constant_velocity",
        "riskmm",
        "riskmm_star",
        "ego_only",
        "cnn_residual",
    }
    for p in cl["policies"].values():
        assert {"collision", "progress", "score", "score_ci95"} <= set(p["aggregate"])
    assert {"riskmm collision < ego_only", "riskmm_star collision < riskmm"} <= set(cl["orderings"])
    assert (out / "closed_loop.json").is_file() and "## Closed loop" in md
    sw = rep["sweep"]
    assert set(sw["clean"]) == {"riskmm", "ego_only"}
    assert sw["pos_noise_std"]["copied"] == ["ego_only"] and sw["delay_ms"]["copied"] == []
    return rep


@pytest.mark.demo
def test_quick_demo_with_the_real_model(tmp_path):
    from riskmm.cli import main

    assert main(["demo", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    rep = _check_report(tmp_path, seeds=[0, 1])
    assert rep["settings"]["quick"] is True
    assert rep["settings"]["bootstrap_resamples"] == 50
    # one test scene: every resample is the same split, so no claim can be held
    assert rep["settings"]["test_scenes"] == 1
    assert not any(v["held"] for v in rep["ordering"].values())


# ---------------------------------------------------------------------------------------------
# the ordering rule


def _boots(value, spread, n=200, seed=0):
    return value + np.random.default_rng(seed).normal(0, spread, n)


def test_a_clear_difference_holds_and_a_noisy_one_is_not_shown():
    rows = {"riskmm": {"ade": 1.0}, "cnn_planner": {"ade": 1.5}}
    claim = Claim("riskmm", "ade", "cnn_planner", lower=True)
    # paired resamples: the difference is -0.5 +- 0.05 on every resample
    common = _boots(0.0, 0.3)
    boots = {
        "riskmm": {"ade": 1.0 + common + _boots(0, 0.02, seed=1)},
        "cnn_planner": {"ade": 1.5 + common},
    }
    d = decide(claim, rows, boots)
    assert d["held"] and d["diff"] == pytest.approx(-0.5) and d["ci95"][1] < 0
    # the same point values, independent noisy resamples: the interval straddles 0
    noisy = {"riskmm": {"ade": _boots(1.0, 0.5, seed=2)}, "cnn_planner": {"ade": _boots(1.5, 0.5)}}
    d = decide(claim, rows, noisy)
    assert not d["held"] and d["ci95"][0] < 0 < d["ci95"][1]


def test_scale_and_constant_claims():
    rows = {"riskmm": {"ade": 1.3, "risk_lift": 4.0}, "constant_velocity": {"ade": 1.9}}
    boots = {
        "riskmm": {"ade": _boots(1.3, 0.01), "risk_lift": _boots(4.0, 0.2)},
        "constant_velocity": {"ade": _boots(1.9, 0.01)},
    }
    c = Claim("riskmm", "ade", "constant_velocity", lower=True, scale=0.75)
    d = decide(c, rows, boots)
    assert d["diff"] == pytest.approx(1.3 - 0.75 * 1.9) and d["held"]
    c = Claim("riskmm", "risk_lift", None, lower=False, const=3.0)
    d = decide(c, rows, boots)
    assert d["diff"] == pytest.approx(1.0) and d["held"]
    assert c.name == "riskmm risk_lift > 3"
    assert Claim("riskmm_mean_map", "ade", "riskmm", False, 1.1).name == (
        "riskmm_mean_map ade > 1.1 x riskmm"
    )
    # the claim on the wrong side is not shown
    d = decide(Claim("riskmm", "risk_lift", None, lower=False, const=5.0), rows, boots)
    assert not d["held"] and d["ci95"][1] < 0


def test_nan_or_missing_resamples_are_not_shown():
    rows = {"riskmm": {"ade": float("nan")}, "cnn_planner": {"ade": 1.5}}
    boots = {"riskmm": {"ade": _boots(1.0, 0.01)}, "cnn_planner": {"ade": _boots(1.5, 0.01)}}
    d = decide(Claim("riskmm", "ade", "cnn_planner", lower=True), rows, boots)
    assert not d["held"] and math.isnan(d["diff"])
    rows["riskmm"]["ade"] = 1.0
    d = decide(Claim("riskmm", "ade", "cnn_planner", lower=True), rows, {"riskmm": {}})
    assert not d["held"] and all(math.isnan(v) for v in d["ci95"])
    boots["riskmm"]["ade"] = np.full(200, np.nan)
    d = decide(Claim("riskmm", "ade", "cnn_planner", lower=True), rows, boots)
    assert not d["held"]
    # a row that is absent altogether
    out = expected_orderings({"riskmm": {"ade": 1.0}}, {})
    assert set(out) == {c.name for c in CLAIMS} and not any(v["held"] for v in out.values())
