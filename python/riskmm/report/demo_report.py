"""The demo's report: which expected orderings held (paired bootstrap), and ``report.md``'s text.

A claim compares ``a = rows[A][metric]`` with ``scale · rows[B][metric] + const`` (B may be
absent: a constant alone). Its difference ``d = a − scale·b − const`` and the same difference on
every bootstrap resample (the same resampled test scenes for both rows, DESIGN §4) give the
interval of ``d``; the claim "held" only when that interval excludes 0 on the claimed side
(``d < 0`` for "lower", ``d > 0`` for "higher"), and is "not shown" otherwise (also when a value
or the resamples are missing or NaN). Nothing is dropped: every claim is listed with its numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from riskmm.metrics.bootstrap import ci95


@dataclass(frozen=True)
class Claim:
    """``rows[a][metric]  <  (or >)  scale · rows[b][metric] + const``."""

    a: str
    metric: str
    b: str | None
    lower: bool  # the claim is "a is lower"
    scale: float = 1.0
    const: float = 0.0

    @property
    def name(self) -> str:
        rel = "<" if self.lower else ">"
        if self.b is None:
            return f"{self.a} {self.metric} {rel} {self.const:g}"
        rhs = self.b if self.scale == 1 else f"{self.scale:g} x {self.b}"
        if self.const:
            rhs += f" + {self.const:g}"
        return f"{self.a} {self.metric} {rel} {rhs}"


#: The orderings the demo checks (issue 15's goals), in report order.
CLAIMS = (
    Claim("riskmm", "ade", "cnn_planner", lower=True),
    Claim("riskmm", "ade", "cnn_residual", lower=True),
    Claim("riskmm", "ade", "constant_velocity", lower=True, scale=0.75),
    Claim("riskmm_star", "cr", "riskmm", lower=True),
    Claim("riskmm", "ap@0.5", "ego_only", lower=False),
    Claim("riskmm", "epa", "ego_only", lower=False),
    Claim("riskmm", "risk_lift", None, lower=False, const=3.0),
    Claim("riskmm_uniform_map", "ade", "riskmm", lower=False, scale=1.1),
)


def decide(claim: Claim, rows: dict, boots: dict, n_scenes: int | None = None) -> dict:
    """``{"held": bool, "diff": d, "ci95": [lo, hi]}`` for one claim (module docstring). With
    fewer than 2 test scenes (``n_scenes``) every resample is the same split and the interval is
    a point: nothing is "held" then."""

    def value(row):
        v = rows.get(row, {}).get(claim.metric)
        return float("nan") if v is None else float(v)

    def resampled(row):
        v = boots.get(row, {}).get(claim.metric)
        return None if v is None else np.asarray(v, dtype=np.float64)

    a = value(claim.a)
    ba = resampled(claim.a)
    if claim.b is None:
        b, bb = 0.0, None if ba is None else np.zeros_like(ba)
    else:
        b, bb = value(claim.b), resampled(claim.b)
    d = a - claim.scale * b - claim.const
    if ba is None or bb is None or ba.shape != bb.shape:
        lo, hi = float("nan"), float("nan")
    else:
        lo, hi = ci95(ba - claim.scale * bb - claim.const)
    finite = bool(np.isfinite([d, lo, hi]).all())
    enough = n_scenes is None or n_scenes >= 2
    held = finite and enough and (hi < 0 if claim.lower else lo > 0)
    return {"held": bool(held), "diff": d if np.isfinite(d) else float("nan"), "ci95": [lo, hi]}


def expected_orderings(rows: dict, boots: dict, claims=CLAIMS, n_scenes: int | None = None) -> dict:
    """``{claim name: decide(...)}`` for every claim."""
    return {c.name: decide(c, rows, boots, n_scenes) for c in claims}


def _num(v, digits=3) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}"


def _ci_table(rep: dict, metrics) -> str:
    keys = [k for k in metrics if k not in ("bits_per_frame", "latency_ms")]
    lines = ["| method | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, vals in rep["ci95"].items():
        cells = []
        for k in keys:
            lo_hi = vals.get(k)
            cells.append("–" if lo_hi is None else f"[{_num(lo_hi[0])}, {_num(lo_hi[1])}]")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report_md(rep: dict, metrics, markdown_table) -> str:
    st = rep["settings"]
    rows = rep["rows"]
    all_metrics = [*metrics, "risk_lift", "risk_entropy"]
    lines = [
        "# riskmm demo report",
        "",
        f"{'Quick (CI) run' if st['quick'] else 'Full demo run'}: {st['synth']['scenes']} "
        f"synthetic scenes ({st['train_samples']} train / {st['test_samples']} test samples "
        f"from {st['test_scenes']} test scenes), {st['steps'][0]} stage-1 + {st['steps'][1]} "
        "stage-2 optimiser steps, shipped `demo` config"
        + (f" with {', '.join(st['overrides'])}" if st["overrides"] else "")
        + f". Total time {rep['timing_s']['total']:.0f} s.",
        "",
        "Switches of the `demo` config (the `paper` config keeps the paper's method: all off): "
        + ", ".join(f"`{k}={v}`" for k, v in st["levers"].items())
        + ".",
        "",
        "## Results on the held-out test split",
        "",
        markdown_table(rows, all_metrics),
        "",
        "Rows: `riskmm` (cooperative fusion, risk map, learned MPC), `riskmm_star` (RiskMM*: the "
        "same with the collision penalty, Table I), `ego_only` (the ego's LiDAR alone, "
        "`model.fusion=none`), `cnn_planner` (Table II: the plan regressed directly from F_p, "
        "no risk map, no MPC), `cnn_residual` (a CNN correcting the constant-velocity rollout), "
        "`constant_velocity` (the ego keeps its speed and heading) and `gt_trajectory` (the "
        "recorded human path; the paper quotes its CR as 0.142). The planner rows (riskmm, "
        "riskmm_star, cnn_planner, cnn_residual) share one frozen perception (riskmm's stage 1), "
        "so their AP / EPA are the same by construction (and their latency, the planning stage "
        "alone, is not reported). Every planner (MPC and CNNs alike) reads the route command, "
        "derived from the recorded future's end point as nuScenes planners do; constant "
        "velocity does not. AP and EPA: higher is better; ADE (m) "
        "and the collision rates: lower is better. `risk_lift`: the ego risk map's mass on the "
        "cells of the road users near its path relative to a uniform map (1 = uniform); "
        "`risk_entropy` (1 = uniform).",
        "",
        f"95 % intervals ({st['bootstrap_resamples']} bootstrap resamples of the "
        f"{st['test_scenes']} test scenes):",
        "",
        _ci_table(rep, all_metrics),
        "",
        "## Expected orderings (paired bootstrap of the difference)",
        "",
        "| claim | difference | 95 % interval | verdict |",
        "|---|---|---|---|",
    ]
    for k, v in rep["ordering"].items():
        verdict = "**held**" if v["held"] else "not shown"
        lines.append(
            f"| {k} | {_num(v['diff'])} | [{_num(v['ci95'][0])}, {_num(v['ci95'][1])}] "
            f"| {verdict} |"
        )
    ab = rep["ablation"]["uniform_risk_map"]
    lines += [
        "",
        "A claim holds only when the interval of its difference (same resampled scenes for both "
        "sides) excludes 0; otherwise it is *not shown* by this run, whatever the point values "
        "say."
        + (
            " This is a quick CI run (a handful of steps): its numbers only show that the "
            "pipeline runs end to end."
            if st["quick"]
            else ""
        ),
        "",
        f"Does the plan depend on the map? With the ego's learned risk map riskmm's ADE is "
        f"{_num(ab['ade_learned_map'])} m; with every risk map replaced by the uniform one it "
        f"is {_num(ab['ade'])} m (95 % interval [{_num(ab['ci95'][0])}, {_num(ab['ci95'][1])}]).",
    ]
    if rep.get("seeds"):
        lines += [
            "",
            "## Seeds",
            "",
            "Stage 2 retrained with other seeds (the same frozen perception; the seed sets the "
            "planning stage's initialisation and the batch order), test ADE / CR per seed; the "
            "table above is seed " + str(st["planner_seeds"][0]) + ":",
            "",
            "| row | " + " | ".join(f"seed {s}" for s in st["planner_seeds"]) + " |",
            "|---" * (len(st["planner_seeds"]) + 1) + "|",
        ]
        for name, per in rep["seeds"].items():
            cells = [
                f"{_num(per.get(str(s), {}).get('ade'))} / {_num(per.get(str(s), {}).get('cr'))}"
                for s in st["planner_seeds"]
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    f = rep["figures"]
    lines += [
        "",
        "## Training losses",
        "",
        f"![losses]({f['losses']})",
        "",
        "Total training loss per optimiser step (log scale); left stage 1 (scenario awareness: "
        "detection and prediction), right stage 2 (planning, with the perception frozen where "
        "the config says so), each counted from the stage's first step.",
        "",
        "## Interpretation: risk map and plan (paper Fig. 3)",
        "",
    ]
    lines += [f"![scene]({p})" for p in f["fig3"]]
    lines += [
        "",
        "Left: every agent's latest LiDAR sweep moved into the ego frame (one colour per agent; "
        "the ego sits at the origin heading +x), GT boxes in green, detections in red with their "
        "predicted 3 s futures in orange, the ego's planned path in blue against its recorded "
        "path (dashed). Right: the ego's risk map, the attention of its query over every BEV "
        "cell, with the conflict cells (road users whose paths come within 10 m of the ego's) "
        "outlined; the title gives this sample's risk_lift. A map about risk puts its mass "
        "inside the outlines, not on empty road.",
        "",
        "## Interpretation: learned MPC weights (paper Fig. 4)",
        "",
    ]
    lines += [f"![weights]({p})" for p in f["fig4"]]
    lines += [
        "",
        "The ego's cost map over the 7 MPC steps: the diagonal of Q over the states "
        "(s longitudinal position, v speed, l lateral offset, φ heading), R over the controls "
        "(a acceleration, δ steering, and their coupling), and the linear terms g and h. With "
        "the residual cost parametrisation g = −Q (x_cv + Δ): the MPC tracks the constant-"
        "velocity state shifted by the learned Δ, so g[s] less negative than −Q[s]·v0·t means "
        "the plan falls behind constant velocity (the planner brakes).",
        "",
        "## Robustness (paper Fig. 5)",
        "",
        f"![robustness]({f['robustness']})",
        "",
        f"AP@0.5, AP@0.7, EPA, ADE and CR of riskmm and ego_only on {st.get('sweep_samples')} "
        "test samples as one perturbation grows at a time (x = 0 is the clean data): Gaussian "
        "position noise and heading noise on the other agents' shared poses, and communication "
        "delay (the test scenes carry their raw 10 Hz frames, so each delay selects the frame "
        "sent that long ago). ego_only reads the ego's "
        "own LiDAR alone: pose noise cannot reach it, so on those axes its curve is its clean "
        "value (dashed); on the delay axis it is evaluated, since a delay changes which agents "
        "contribute labels. Where riskmm falls below ego_only, cooperation no longer pays.",
        "",
        "## Timing (s)",
        "",
        "| stage | seconds |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v:.1f} |" for k, v in rep["timing_s"].items()]
    return "\n".join(lines) + "\n"


__all__ = ["CLAIMS", "Claim", "decide", "expected_orderings", "report_md"]
