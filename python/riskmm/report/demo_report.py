"""The demo's report: which expected orderings held, and the markdown text of ``report.md``."""

from __future__ import annotations

import numpy as np


def ordering(rows: dict) -> dict:
    def cmp(a, b, key, lower):
        va, vb = rows[a].get(key), rows[b].get(key)
        if va is None or vb is None or not (np.isfinite(va) and np.isfinite(vb)):
            return None
        return bool(va < vb) if lower else bool(va > vb)

    return {
        "riskmm ap@0.5 > ego_only": cmp("riskmm", "ego_only", "ap@0.5", False),
        "riskmm epa > ego_only": cmp("riskmm", "ego_only", "epa", False),
        "riskmm ade < cnn_planner": cmp("riskmm", "cnn_planner", "ade", True),
        "riskmm ade < constant_velocity": cmp("riskmm", "constant_velocity", "ade", True),
    }


def report_md(rep: dict, metrics, markdown_table) -> str:
    st = rep["settings"]
    held = rep["ordering"]
    lines = [
        "# riskmm demo report",
        "",
        f"{'Quick (CI) run' if st['quick'] else 'Full demo run'}: {st['synth']['scenes']} "
        f"synthetic scenes ({st['train_samples']} train / {st['test_samples']} test samples), "
        f"{st['steps'][0]} + {st['steps'][1]} optimiser steps per model, shipped `demo` config"
        + (f" with {', '.join(st['overrides'])}" if st["overrides"] else "")
        + f". Total time {rep['timing_s']['total']:.0f} s.",
        "",
        "## Results on the held-out test split",
        "",
        markdown_table(rep["rows"], metrics),
        "",
        "Rows: `riskmm` (cooperative fusion, risk map, learned MPC), `ego_only` (the same model "
        "fed by the ego's LiDAR alone, `model.fusion=none`), `cnn_planner` (the same perception "
        "with a CNN regressing the plan instead of risk map + MPC), `constant_velocity` (the ego "
        "keeps its current speed and heading) and `gt_trajectory` (the recorded human path; its "
        "CR is the reference the paper quotes as 0.142). AP and EPA: higher is better; ADE (m) "
        "and the collision rates: lower is better. `bits_per_frame` is what the ego receives per "
        "frame; `latency_ms` is forward + detection per scene on this machine.",
        "",
        "## Expected ordering",
        "",
    ]
    for k, v in held.items():
        mark = "held" if v else ("not shown" if v is None else "did NOT hold")
        lines.append(f"- {k}: **{mark}**")
    if not all(held.values()):
        lines += [
            "",
            "Not every expected ordering held in this run. "
            + (
                "This is a quick CI run (a handful of steps): its numbers only show that the "
                "pipeline runs end to end."
                if st["quick"]
                else "The CPU budget (minutes of training on a few synthetic scenes) is far "
                "below the paper's; the rows are reported as measured, none is hidden."
            ),
        ]
    f = rep["figures"]
    lines += [
        "",
        "## Training losses",
        "",
        f"![losses]({f['losses']})",
        "",
        "Total training loss per optimiser step (log scale) for the three models; left stage 1 "
        "(scenario awareness: detection and prediction only; cnn_planner shares riskmm's stage "
        "1), right stage 2 (the whole pipeline, planning loss included). A curve that "
        "still falls at the end means the budget, not the model, limits the table above.",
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
        "cell; bright cells are where the planner looks for conflicts (the paper's white "
        "regions). A useful map concentrates on road users near the planned path, not on empty "
        "road.",
        "",
        "## Interpretation: learned MPC weights (paper Fig. 4)",
        "",
    ]
    lines += [f"![weights]({p})" for p in f["fig4"]]
    lines += [
        "",
        "The ego's cost map over the 7 MPC steps: the diagonal of Q over the states "
        "(s longitudinal position, v speed, l lateral offset, φ heading), R over the controls "
        "(a acceleration, δ steering, and their coupling), and the linear terms g and h. As in "
        "the paper: a large negative g[v] that persists over the horizon pushes the ego to move "
        "on; a large Q[v] with g[v] near zero penalises speed, i.e. the planner brakes.",
        "",
        "## Robustness (paper Fig. 5)",
        "",
        f"![robustness]({f['robustness']})",
        "",
        f"AP@0.5, AP@0.7, EPA, ADE and CR of {' and '.join(rep['sweep']['clean'])} as one "
        "perturbation grows at a time (x = 0 is the clean data): Gaussian position noise and "
        "heading noise on the other agents' shared poses, and communication delay. The dashed "
        "line is ego_only on the clean data: it reads the ego's own LiDAR alone, which none of "
        "these perturbations touch, so its value holds at every x. Cooperative detection "
        "degrades as poses get noisier; where the solid curve falls below the dashed one, "
        "cooperation no longer pays at that noise level. Delay needs raw 10 Hz "
        "frames; the demo set holds key frames only, so every delay selects the previous key "
        "frame (0.5 s).",
        "",
        "## Timing (s)",
        "",
        "| stage | seconds |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v:.1f} |" for k, v in rep["timing_s"].items()]
    return "\n".join(lines) + "\n"


_ordering, _report_md = ordering, report_md

__all__ = ["ordering", "report_md"]
