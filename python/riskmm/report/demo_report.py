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


#: The orderings the demo checks (issue 20's goals), in report order. Key form (DESIGN §7):
#: "<row> <metric> <|> [<k> x ]<row>".
CLAIMS = (
    Claim("riskmm", "ade", "cnn_planner", lower=True),
    Claim("riskmm", "ade", "cnn_residual", lower=True),
    Claim("riskmm", "ade", "ego_only", lower=True),
    Claim("riskmm", "ade", "route_cv", lower=True),
    Claim("riskmm", "ade", "constant_velocity", lower=True),
    Claim("riskmm_mean_map", "ade", "riskmm", lower=False),
    Claim("riskmm_mean_map", "ade", "riskmm", lower=False, scale=1.1),
    Claim("riskmm", "risk_lift", "riskmm_mean_map", lower=False, scale=2.0),
    Claim("riskmm_star", "cr", "riskmm", lower=True),
    Claim("riskmm_star", "ade", "riskmm", lower=True, scale=1.05),
    Claim("riskmm", "ap@0.5", "ego_only", lower=False),
    Claim("riskmm", "epa", "ego_only", lower=False),
)
#: report metric name -> the accumulator's ratio key (riskmm.metrics.MetricAccumulator.ratio):
#: the metrics whose intervals come from the bootstrap over scenes and seeds together.
ACC_KEY = {
    "ade": "ade",
    "cr": "cr",
    "box_collision_rate": "box_cr",
    "cr_gt": "cr_gt",
    "epa": "epa",
    "risk_lift": "risk_lift",
    "risk_entropy": "risk_entropy",
}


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


def _seed_table(rep: dict) -> list[str]:
    seeds = rep["settings"]["planner_seeds"]
    lines = [
        "| row | " + " | ".join(f"seed {s}: ADE / CR" for s in seeds) + " |",
        "|---" * (len(seeds) + 1) + "|",
    ]
    for name, per in rep["seeds"].items():
        cells = [
            f"{_num(per.get(str(s), {}).get('ade'))} / {_num(per.get(str(s), {}).get('cr'))}"
            for s in seeds
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _orderings(ordering: dict) -> list[str]:
    lines = ["| claim | difference | 95 % interval | verdict |", "|---|---|---|---|"]
    for k, v in ordering.items():
        verdict = "**held**" if v["held"] else "not shown"
        lines.append(
            f"| {k} | {_num(v['diff'])} | [{_num(v['ci95'][0])}, {_num(v['ci95'][1])}] "
            f"| {verdict} |"
        )
    return lines


def report_md(rep: dict, metrics, markdown_table) -> str:
    st = rep["settings"]
    rows = rep["rows"]
    all_metrics = [*metrics, "risk_lift", "risk_entropy"]
    sy = st["synth"]
    n_scn = sy["scenes"]
    split = sy["split"]
    n_val = int(round(split[1] / sum(split) * n_scn))
    n_test = st["test_scenes"]
    seeds = st["planner_seeds"]
    ab, refm = rep["ablation"], rep["reference_maps"]
    lines = [
        "# riskmm demo report",
        "",
        f"{'Quick (CI) run' if st['quick'] else 'Full demo run'}: {n_scn} synthetic scenes "
        f"({n_scn - n_val - n_test} train, {n_val} validate, {n_test} test; "
        f"{st['train_samples']} train / {st['test_samples']} test samples), "
        f"{st['steps'][0]} stage-1 + {st['steps'][1]} stage-2 optimiser steps, stage 2 of every "
        f"planner row trained with seeds {', '.join(map(str, seeds))} on one frozen perception, "
        "shipped `demo` config"
        + (f" with {', '.join(st['overrides'])}" if st["overrides"] else "")
        + f". Total time {rep['timing_s']['total']:.0f} s.",
        "",
        "The protocol: three splits; every choice behind this run (the `demo` config, its "
        "levers) was made on the validate split (`benches/planner_levers.py`); the test split "
        "is read once, here. Rows with seeds report the mean over seeds; every interval of a "
        "ratio metric (ADE, CR, EPA, risk_lift, …) comes from "
        f"{st['bootstrap_resamples']} bootstrap resamples drawing the {n_test} test scenes and "
        f"the {len(seeds)} stage-2 seeds together; AP and the occupancy metrics (one perception "
        "per row, the same for every seed) from resampling the scenes.",
        "",
        "Switches of the `demo` config beyond the paper (the `paper` config keeps them all "
        "off): " + ", ".join(f"`{k}={v}`" for k, v in st["levers"].items()) + ".",
        "",
        "## Results on the held-out test split",
        "",
        markdown_table(rows, all_metrics),
        "",
        "Rows: `riskmm` (cooperative fusion, risk map, learned MPC), `riskmm_star` (RiskMM*: the "
        "same with the collision term on what CR counts), `ego_only` (the ego's LiDAR alone, "
        "`model.fusion=none`, its own perception), `cnn_planner` (Table II: the plan regressed "
        "directly from F_p, no risk map, no MPC), `cnn_residual` (a CNN correcting the "
        "constant-velocity rollout); references without learning: `route_cv` (the ego keeps its "
        "current speed along the centre line of the lane its route command selects), "
        "`constant_velocity` (it keeps its speed and heading) and `gt_trajectory` (the recorded "
        "path; the paper quotes its CR as 0.142). riskmm, riskmm_star and the two CNNs plan on "
        "riskmm's frozen perception, so their AP / EPA / occupancy are the same by construction. "
        "Every planner reads the route command (left / straight / right from the heading change "
        "over the next 40 m of the vehicle's recorded path: where it goes, never when). "
        "`latency_ms`: the full model at batch 1 (perception and planning). AP, EPA: higher is "
        "better; ADE (m) and the collision rates: lower is better. `risk_lift`: the ego risk "
        "map's mass on the cells of the road users near its path relative to a uniform map.",
        "",
        "95 % intervals:",
        "",
        _ci_table(rep, all_metrics),
        "",
        "## Expected orderings (paired bootstrap of the difference)",
        "",
        *_orderings(rep["ordering"]),
        "",
        "A claim holds only when the interval of its difference (the same resampled scenes and "
        "seeds for both sides) excludes 0; otherwise it is *not shown* by this run, whatever "
        "the point values say."
        + (
            " This is a quick CI run (a handful of steps): its numbers only show that the "
            "pipeline runs end to end."
            if st["quick"]
            else ""
        ),
        "",
        "## Does the plan read the scene through the risk map?",
        "",
        "| map | risk_lift | riskmm ADE with it (m) | 95 % interval of that ADE |",
        "|---|---|---|---|",
        f"| learned | {_num(rows['riskmm'].get('risk_lift'), 2)} | "
        f"{_num(rows['riskmm']['ade'])} | "
        f"[{_num(rep['ci95']['riskmm']['ade'][0])}, {_num(rep['ci95']['riskmm']['ade'][1])}] |",
        f"| mean learned ego map over the train split | {_num(refm['mean_map']['risk_lift'], 2)} "
        f"| {_num(ab['mean_map']['ade'])} | [{_num(ab['mean_map']['ci95'][0])}, "
        f"{_num(ab['mean_map']['ci95'][1])}] |",
        f"| uniform (first seed; riskmm's first seed: "
        f"{_num(ab['uniform_risk_map']['ade_learned_map'])} m) | 1 | "
        f"{_num(ab['uniform_risk_map']['ade'])} | "
        f"[{_num(ab['uniform_risk_map']['ci95'][0])}, "
        f"{_num(ab['uniform_risk_map']['ci95'][1])}] |",
        f"| fixed Gaussian 12 m ahead (σ 12 m) | {_num(refm['gaussian']['risk_lift'], 2)} "
        "| – | – |",
        "",
        "The mean map is the best map that ignores the scene (one fixed map, where the learned "
        "maps usually look); with W_r replaced by it at test time (carried to each vehicle's "
        "pose) the plan keeps everything but what the map says about this scene. The learned "
        "map's risk_lift is worth what it adds over the mean map's and the Gaussian's.",
        "",
        "## Seeds",
        "",
        "Stage 2 of every planner row per seed (the same frozen perception; the seed sets the "
        "planning stage's initialisation and the batch order), test ADE / CR:",
        "",
        *_seed_table(rep),
    ]
    f = rep["figures"]
    lines += [
        "",
        "## Training losses",
        "",
        f"![losses]({f['losses']})",
        "",
        "Total training loss per optimiser step (log scale): the two stage-1 perceptions "
        "(scenario awareness, and with `model.occupancy_stage=1` occupancy and flow), then stage "
        "2 of every row's first seed on its frozen perception (the planning stage alone).",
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
        "(with `model.plan_frame=route`: s the distance along the lane route, v the speed, l the "
        "offset from the route's centre line, φ the heading relative to it), R over the controls "
        "(a acceleration, δ steering, and their coupling), and the linear terms g and h. With "
        "the residual cost parametrisation g = −Q (x_cv + Δ): the MPC tracks the route-following "
        "constant-speed state shifted by the learned Δ, so g[s] less negative than −Q[s]·v0·t "
        "means the plan falls behind keeping the speed (the planner brakes).",
        "",
        "## Robustness (paper Fig. 5)",
        "",
        f"![robustness]({f['robustness']})",
        "",
        f"AP@0.5, AP@0.7, EPA, ADE and CR of riskmm and ego_only (first seed) on "
        f"{st.get('sweep_samples')} test samples as one perturbation grows at a time (x = 0 is "
        "the clean data): Gaussian position noise and heading noise on the other agents' shared "
        "poses, and communication delay (the test scenes carry their raw 10 Hz frames, so each "
        "delay selects the frame sent that long ago). ego_only reads the ego's own LiDAR alone: "
        "pose noise cannot reach it, so on those axes its curve is its clean value (dashed); on "
        "the delay axis it is evaluated, since a delay changes which agents contribute labels.",
        "",
    ]
    cl = rep.get("closed_loop")
    if cl:
        from riskmm.drive.closed_loop import closed_loop_table

        cs = cl["settings"]
        lines += [
            "## Closed loop (DESIGN §9)",
            "",
            f"Each policy drives the ego (CAV 1) in {cs['scenes']} synthesised worlds of a "
            f"synthesis seed no training scene used ({cs['seed']}), {cs['horizon_s']:g} s each "
            "(or until a collision or leaving the road): the ego moves by the kinematic bicycle "
            "model, tracking its plan (replanned at 2 Hz) at 10 Hz; every other road user moves "
            "by the generator's rules and reacts to it; LiDAR is ray-cast from the true poses at "
            "every key frame. The learned rows are their first stage-2 seed; `expert` is the "
            "generator's own driver (the recorded log). Means over episodes, 95 % bootstrap "
            "intervals over episodes; `progress` is along the ego's route relative to the "
            "expert's, `score` = (1 − at-fault collision)(1 − drivable)(5·progress + 5·ttc_ok + "
            "2·comfort)/12 (NAVSIM's PDMS form).",
            "",
            closed_loop_table(cl),
            "",
            *_orderings(cl.get("orderings", {})),
        ]
        if cl.get("gif"):
            lines += ["", f"![closed loop]({cl['gif']})"]
        lines += [""]
    lines += [
        "## Timing (s)",
        "",
        "| stage | seconds |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v:.1f} |" for k, v in rep["timing_s"].items()]
    return "\n".join(lines) + "\n"


__all__ = ["ACC_KEY", "CLAIMS", "Claim", "decide", "expected_orderings", "report_md"]
