"""``riskmm eval``: every metric of DESIGN §7 on one split, and the robustness sweep (paper Fig. 5).

Per test sample (one scene at a time, so ``latency_ms`` is per scene) the model runs stage 2
under ``torch.no_grad``; ``model.detect`` gives boxes, scores and predicted futures. What goes
into :class:`riskmm.metrics.MetricAccumulator`:

* detection (``ap@0.3/0.5/0.7``): predicted ``boxes [K, 7]`` → (x, y, l, w, yaw) against the
  sample's GT boxes (all classes), BEV rotated IoU;
* prediction (``epa``): detections above ``model.score_threshold`` with their ``future [K, 6, 2]``
  against the GT futures (``gt_future_valid``);
* occupancy (``occupancy_auc``, ``soft_iou``): ``sigmoid(outputs["occupancy"])`` against the
  occupancy target, probabilities rounded to 1e-4 (bounds the AUC table; changes the AUC only by
  the ties this creates);
* planning (``ade``, ``cr``, ``box_collision_rate``, ``cr_gt``): the ego's row of
  ``outputs["plan"]`` (ego first among each sample's vehicles; its own frame is the ego frame)
  with the current pose prepended, against the GT ego future; the other road users for CR are all
  GT boxes with their GT futures (ego frame). ``cr_gt`` is the CR of the GT ego trajectory (the
  human reference), same code. Samples whose ego future is not fully valid are left out of
  planning;
* ``bits_per_frame``: ``outputs["bits"] [B, A]`` summed over the non-ego agents (what the ego
  receives), mean over frames; 0 when the model shares nothing (no ``bits``, or ``model.fusion =
  none``, whose fusion reads the ego alone, so the others need not send);
* ``latency_ms``: wall time of forward + detect per scene (mean, the first scene excluded as
  warm-up when there are more).

References, computed in the same pass with the same accumulator code: ``constant_velocity``
(each vehicle keeps its current speed and heading, i.e. the ego drives straight on at
``veh_speed``: ADE, CR, box-collision rate) and ``gt_trajectory`` (CR and box-collision rate of
the GT ego future).

JSON: ``{"metrics": {...}, "references": {"constant_velocity": {...}, "gt_trajectory": {...}},
"meta": {...}}``, where ``metrics`` holds the twelve DESIGN §7 keys; a metric with no data (e.g.
no GT box in the split) is ``null``.

Sweep (``--sweep``): the paper's grid, one setting changed at a time from the clean data: position
noise ``data.pos_noise_std`` 0.2 … 1.0 m, heading noise ``data.heading_noise_std`` 0.2 … 1.0°,
delay ``data.delay_ms`` 100 … 500 ms (the delay needs the raw 10 Hz frames: ``riskmm synth
--raw-frames``; on key frames alone every delay selects the previous key frame). Writes the
sweep JSON and a figure of AP@0.5, AP@0.7, EPA, ADE and CR against each perturbation.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
import torch
from torch import nn

from riskmm.config import Config
from riskmm.train import (
    EXIT_BAD_INPUT,
    CheckpointError,
    SampleSource,
    build_model,
    model_from_checkpoint,
    mpc_failure_count,
    to_device,
)

#: The metrics of DESIGN §7, in table order.
METRICS = (
    "ap@0.3",
    "ap@0.5",
    "ap@0.7",
    "epa",
    "occupancy_auc",
    "soft_iou",
    "ade",
    "cr",
    "box_collision_rate",
    "cr_gt",
    "bits_per_frame",
    "latency_ms",
)

#: The paper's robustness grid (Fig. 5): data config key -> values.
SWEEP_GRID = {
    "pos_noise_std": (0.2, 0.4, 0.6, 0.8, 1.0),
    "heading_noise_std": (0.2, 0.4, 0.6, 0.8, 1.0),
    "delay_ms": (100.0, 200.0, 300.0, 400.0, 500.0),
}
SWEEP_LABELS = {
    "pos_noise_std": "position noise std (m)",
    "heading_noise_std": "heading noise std (deg)",
    "delay_ms": "communication delay (ms)",
}
SWEEP_METRICS = ("ap@0.5", "ap@0.7", "epa", "ade", "cr")

_BOX5 = [0, 1, 3, 4, 6]  # (x, y, z, l, w, h, yaw) -> (x, y, l, w, yaw)
_DT = 0.5


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy() if torch.is_tensor(t) else np.asarray(t)


def _ego_rows(batch: dict) -> list[int]:
    """Row of each sample's ego in the ``[ΣV, ...]`` planner outputs (ego first per sample)."""
    counts = batch["veh_mask"].sum(1).tolist()
    rows, off = [], 0
    for b, n in enumerate(counts):
        mask = batch["veh_mask"][b]
        ego = torch.nonzero(batch["veh_is_ego"][b][mask]).flatten()
        rows.append(off + (int(ego[0]) if len(ego) else 0))
        off += int(n)
    return rows


def _gt_agents(batch: dict, b: int):
    """All GT road users of sample b as TTC inputs: poses ``[N, 7, 3]`` (now + 6 future steps,
    ego frame), sizes ``[N, 2]``, validity ``[N, 7]``."""
    m = _np(batch["gt_mask"][b]).astype(bool)
    boxes = _np(batch["gt_boxes"][b])[m]
    fut = _np(batch["gt_future"][b])[m]
    fut_yaw = _np(batch["gt_future_yaw"][b])[m]
    valid = _np(batch["gt_future_valid"][b])[m].astype(bool)
    now = boxes[:, [0, 1, 6]][:, None]
    future = np.concatenate([fut, fut_yaw[..., None]], -1)
    poses = np.concatenate([now, future], 1).astype(np.float64)
    valid = np.concatenate([np.ones((len(boxes), 1), bool), valid], 1)
    poses[~valid] = 0.0  # invalid steps may hold padding; they are masked anyway
    return poses, boxes[:, 3:5].astype(np.float64), valid


def _new_accumulator(cfg: Config):
    from riskmm.metrics import MetricAccumulator

    return MetricAccumulator(epa_score_threshold=cfg.model.score_threshold, dt=_DT)


@torch.no_grad()
def evaluate(
    model: nn.Module,
    source: SampleSource,
    cfg: Config,
    *,
    device: torch.device | str = "cpu",
    progress: bool = False,
    desc: str = "eval",
) -> dict:
    """Every metric (module docstring) of ``model`` on the samples of ``source``."""
    from tqdm import tqdm

    device = torch.device(device)
    model.eval()
    acc = _new_accumulator(cfg)
    cv = _new_accumulator(cfg)
    bits, latency = [], []
    mpc_failures = 0.0
    for i in tqdm(range(len(source)), desc=desc, unit="scene", disable=not progress):
        batch = to_device(source.batch([i]), device)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        outputs = model(batch, stage=2)
        dets = model.detect(outputs)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        latency.append(1000.0 * (time.perf_counter() - t0))
        failures = mpc_failure_count(outputs)
        mpc_failures += failures or 0.0

        for b, det in enumerate(dets):
            m = _np(batch["gt_mask"][b]).astype(bool)
            gt = _np(batch["gt_boxes"][b])[m]
            pb, ps = _np(det["boxes"]).astype(np.float64), _np(det["scores"]).astype(np.float64)
            acc.add_detection(pb[:, _BOX5], ps, gt[:, _BOX5].astype(np.float64))
            fut = _np(det["future"]).astype(np.float64).reshape(len(pb), cfg.data.future, 2)
            acc.add_prediction(
                pb[:, :2],
                fut,
                gt[:, :2],
                _np(batch["gt_future"][b])[m],
                _np(batch["gt_future_valid"][b])[m].astype(bool),
                pred_scores=ps,
            )
        occ = torch.sigmoid(outputs["occupancy"].float())
        acc.add_occupancy(np.round(_np(occ), 4), _np(batch["occupancy"]))

        plan = _np(outputs["plan"]).astype(np.float64)
        for b, row in enumerate(_ego_rows(batch)):
            ego_v = int(torch.nonzero(batch["veh_is_ego"][b]).flatten()[0])
            if not bool(batch["veh_future_valid"][b, ego_v].all()):
                continue
            zero = np.zeros((1, 1, 3))
            planned = np.concatenate([zero, plan[row][None]], 1)
            gt_plan = np.concatenate([zero, _np(batch["veh_future"][b, ego_v])[None]], 1)
            speed = float(batch["veh_speed"][b, ego_v])
            const = np.zeros((1, 7, 3))
            const[0, :, 0] = speed * _DT * np.arange(7)
            size = _np(batch["veh_size"][b, ego_v])[None].astype(np.float64)
            agents, agent_size, valid = _gt_agents(batch, b)
            inputs = (size, agents[None], agent_size[None], valid[None])
            acc.add_planning(planned, gt_plan, *inputs)
            cv.add_planning(const, gt_plan, *inputs)

        if "bits" in outputs and cfg.model.fusion != "none":
            bt = _np(outputs["bits"]).astype(np.float64)
            am = _np(batch["agent_mask"]).astype(bool) if "agent_mask" in batch else None
            for b in range(bt.shape[0]):
                row = bt[b] if am is None else bt[b][am[b][: bt.shape[1]]]
                bits.append(float(row[1:].sum()))
        else:
            bits.extend([0.0] * len(dets))

    m = acc.compute()
    c = cv.compute()
    lat = latency[1:] if len(latency) > 1 else latency
    metrics = {
        "ap@0.3": m["ap@0.3"],
        "ap@0.5": m["ap@0.5"],
        "ap@0.7": m["ap@0.7"],
        "epa": m["epa"],
        "occupancy_auc": m["occupancy_auc"],
        "soft_iou": m["soft_iou"],
        "ade": m["ade"],
        "cr": m["cr"],
        "box_collision_rate": m["box_cr"],
        "cr_gt": m["cr_gt"],
        "bits_per_frame": float(np.mean(bits)) if bits else float("nan"),
        "latency_ms": float(np.mean(lat)) if lat else float("nan"),
    }
    return {
        "metrics": metrics,
        "references": {
            "constant_velocity": {
                "ade": c["ade"],
                "cr": c["cr"],
                "box_collision_rate": c["box_cr"],
            },
            "gt_trajectory": {"ade": 0.0, "cr": m["cr_gt"], "box_collision_rate": m["box_cr_gt"]},
        },
        "meta": {
            "frames": int(m["frames_detection"]),
            "planning_scenarios": int(m["scenarios_planning"]),
            "mpc_failures": mpc_failures,
            "device": str(device),
        },
    }


def json_safe(v):
    """NaN / inf -> None (standard JSON), recursively."""
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v) >= 100 else f"{v:.4f}"
    return str(v)


def markdown_table(rows: dict[str, dict], metrics: Sequence[str] = METRICS) -> str:
    """A markdown table: one row per name, one column per metric (– where absent)."""
    lines = ["| method | " + " | ".join(metrics) + " |", "|---" * (len(metrics) + 1) + "|"]
    for name, vals in rows.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(vals.get(k)) for k in metrics) + " |")
    return "\n".join(lines)


def result_rows(name: str, result: dict) -> dict[str, dict]:
    """Table rows of one evaluation: the model and its two references."""
    return {name: result["metrics"], **result["references"]}


# --------------------------------------------------------------------------------------------
# Robustness sweep


def sweep(
    models: dict[str, nn.Module],
    make_source: Callable[[Config], SampleSource],
    cfg: Config,
    *,
    grid: dict[str, Sequence[float]] = SWEEP_GRID,
    device: torch.device | str = "cpu",
    progress: bool = False,
) -> dict:
    """Evaluates every model at the clean setting and at each grid point (one data key changed
    at a time). ``make_source(data_cfg_config)`` builds the samples of a setting.

    Returns ``{"clean": {name: metrics}, "<key>": {"values": [...], name: [metrics, ...]}}``."""
    clean_src = make_source(cfg)
    out: dict = {
        "clean": {
            n: evaluate(m, clean_src, cfg, device=device)["metrics"] for n, m in models.items()
        }
    }
    del clean_src
    for key, values in grid.items():
        entry: dict = {"values": [float(v) for v in values]}
        for n in models:
            entry[n] = []
        for v in values:
            c = replace(cfg, data=replace(cfg.data, **{key: float(v)}))
            src = make_source(c)
            for n, m in models.items():
                r = evaluate(m, src, c, device=device, progress=progress, desc=f"{key}={v:g}")
                entry[n].append(r["metrics"])
        out[key] = entry
    return out


def plot_sweep(
    result: dict,
    path: str | os.PathLike,
    metrics: Sequence[str] = SWEEP_METRICS,
    references: dict[str, dict] | None = None,
):
    """Robustness curves (paper Fig. 5): one row per perturbation, one column per metric, one
    line per model; x = 0 is the clean setting. ``references`` (name -> metrics) are drawn as
    dashed horizontal lines (models the perturbations cannot affect, e.g. ego-only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in result if k != "clean"]
    names = list(result["clean"])
    fig, axes = plt.subplots(
        len(keys), len(metrics), figsize=(3.0 * len(metrics), 2.4 * len(keys)), squeeze=False
    )
    for i, key in enumerate(keys):
        xs = [0.0, *result[key]["values"]]
        for j, metric in enumerate(metrics):
            ax = axes[i][j]
            for n in names:
                ys = [result["clean"][n].get(metric), *(r.get(metric) for r in result[key][n])]
                ys = [np.nan if y is None else y for y in ys]
                ax.plot(xs, ys, marker="o", ms=3, label=n)
            for n, vals in (references or {}).items():
                y = vals.get(metric)
                if y is not None and math.isfinite(y):
                    ax.axhline(y, ls="--", lw=1, color="gray", label=f"{n} (clean)")
            # Nearly flat curves: a readable band around them instead of a 1e-8 offset axis.
            ys_all = [v for line in ax.get_lines() for v in line.get_ydata() if math.isfinite(v)]
            if ys_all:
                lo, hi = min(ys_all), max(ys_all)
                mid = 0.5 * (lo + hi)
                if hi - lo < 0.02 * abs(mid) + 1e-6:
                    pad = max(0.05 * abs(mid), 0.01)
                    ax.set_ylim(mid - pad, mid + pad)
            ax.ticklabel_format(axis="y", useOffset=False)
            ax.set_xlabel(SWEEP_LABELS.get(key, key), fontsize=8)
            ax.set_title(metric, fontsize=9)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# CLI


def add_parser(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate a checkpoint: every metric (AP, EPA, occupancy, ADE, CR, bits, latency)",
        description="Evaluates CKPT on DIR/SPLIT, prints a markdown table (with the constant-"
        "velocity and GT-trajectory references) and writes JSON. --sweep adds the paper's "
        "robustness grid (position / heading noise, delay) and its figure. A missing, truncated "
        "or foreign checkpoint exits 2.",
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT")
    p.add_argument("--data", required=True, metavar="DIR")
    p.add_argument("--split", default="test")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. data.pos_noise_std=0.4 (repeatable)",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="F.json",
        help="JSON output (default: eval.json next to the checkpoint's run)",
    )
    p.add_argument(
        "--sweep",
        action="store_true",
        help="also run the robustness grid; writes F.sweep.json and F.sweep.png",
    )
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda if present)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=run_cli)


def run_cli(args, model_factory: Callable[[Config], nn.Module] = build_model) -> int:
    from riskmm.data import V2XSampleDataset

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    try:
        model, cfg, ckpt = model_from_checkpoint(
            args.checkpoint, args.set, device=device, model_factory=model_factory
        )
    except (CheckpointError, ValueError) as e:
        print(f"riskmm eval: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return EXIT_BAD_INPUT

    def make_source(c: Config) -> SampleSource:
        return SampleSource(V2XSampleDataset(args.data, args.split, c.data), in_memory=False)

    try:
        source = make_source(cfg)
        if len(source) == 0:
            raise ValueError(f"{args.data}: no samples in split {args.split!r}")
    except (ValueError, FileNotFoundError) as e:
        print(f"riskmm eval: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return EXIT_BAD_INPUT
    result = evaluate(model, source, cfg, device=device, progress=not args.no_progress)
    result["meta"].update(
        checkpoint=os.fspath(args.checkpoint),
        split=args.split,
        step=ckpt["step"],
        overrides=list(args.set),
    )
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.checkpoint)), "eval.json")
    with open(out, "w") as f:
        json.dump(json_safe(result), f, indent=2)
    print(markdown_table(result_rows("model", result)))
    print(f"\nwrote {out}")
    if args.sweep:
        res = sweep(
            {"model": model}, make_source, cfg, device=device, progress=not args.no_progress
        )
        stem = out[: -len(".json")] if out.endswith(".json") else out
        with open(stem + ".sweep.json", "w") as f:
            json.dump(json_safe(res), f, indent=2)
        plot_sweep(res, stem + ".sweep.png")
        print(f"wrote {stem}.sweep.json and {stem}.sweep.png")
    return 0


__all__ = [
    "METRICS",
    "SWEEP_GRID",
    "evaluate",
    "json_safe",
    "markdown_table",
    "plot_sweep",
    "result_rows",
    "sweep",
]
