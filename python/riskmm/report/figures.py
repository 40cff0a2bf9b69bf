"""The figures: the paper's interpretation figures (Figs. 3 and 4), the robustness curves (Fig. 5)
and the training losses; one matplotlib setup (:func:`pyplot`).

* :func:`scene_figure` (Fig. 3): left, the scene in the ego frame at t — the LiDAR of every agent
  (latest frame, each agent's cloud moved to the ego frame with ``agent_to_ego``, one colour per
  agent), GT boxes (green), detections above ``model.score_threshold`` (red) with their predicted
  futures, and the ego's planned path (blue) against its GT future (black, dashed); right, the
  ego's risk map (its attention over the BEV cells, ``interpret``'s ``risk_map[0]``) as a heat
  overlay with the same paths.
* :func:`cost_figure` (Fig. 4): the learned MPC weights of one vehicle over the horizon: the
  diagonal of Q (states s, v, l, φ), R (a, δ and the off-diagonal), g (linear state term) and h
  (linear control term).

Inputs: a batch in :func:`riskmm.data.collate`'s layout (``points`` / ``point_cloud`` /
``agent_to_ego [B, A, 4, 4]``), ``model.detect(outputs)`` and ``model.interpret(batch)`` (per
sample numpy ``risk_map [V, H, W]``, ``Q [V, T, 4]``, ``R [V, T, 2, 2]``, ``g [V, T, 4]``,
``h [V, T, 2]``, ``plan [V, 6, 3]``, ``veh_ids [V]``; the ego is vehicle 0).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from riskmm.config import Config
from riskmm.engine.distributed import to_device
from riskmm.engine.evaluation import SWEEP_LABELS, SWEEP_METRICS
from riskmm.frames import box7_to_5

STATE_NAMES = ("s", "v", "l", "φ")
CONTROL_NAMES = ("a", "δ")


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend (the one matplotlib setup of the package:
    figures are written to files, never shown, so no display is needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


_plt = pyplot


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy() if torch.is_tensor(t) else np.asarray(t)


def _box_corners(box) -> np.ndarray:
    """``[5, 2]`` closed outline of a box (x, y, l, w, yaw)."""
    x, y, length, width, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    dx = np.array([1, 1, -1, -1, 1]) * length / 2
    dy = np.array([1, -1, -1, 1, 1]) * width / 2
    return np.stack([x + c * dx - s * dy, y + s * dx + c * dy], 1)


def agent_clouds(batch: dict, b: int) -> list[np.ndarray]:
    """The latest cloud of each agent of sample b, in the ego frame: list of ``[N, 3]``."""
    if "points" not in batch:
        return []
    a_n = batch["agent_to_ego"].shape[1]
    th = batch["agent_hist_valid"].shape[2]
    pts = _np(batch["points"])
    cloud = _np(batch["point_cloud"])
    out = []
    for a in range(a_n):
        if not bool(batch["agent_mask"][b, a]):
            continue
        p = pts[cloud == (b * a_n + a) * th][:, :3]
        t = _np(batch["agent_to_ego"][b, a]).astype(np.float64)
        out.append(p @ t[:3, :3].T + t[:3, 3])
    return out


def _ego_paths(batch: dict, b: int, interp: dict):
    ego_v = int(torch.nonzero(batch["veh_is_ego"][b]).flatten()[0])
    gt = np.concatenate([np.zeros((1, 2)), _np(batch["veh_future"][b, ego_v])[:, :2]])
    plan = np.concatenate([np.zeros((1, 2)), np.asarray(interp["plan"])[0, :, :2]])
    return plan, gt


def scene_figure(
    batch: dict,
    b: int,
    det: dict,
    interp: dict,
    cfg: Config,
    path: str | os.PathLike,
    conflict: np.ndarray | None = None,
    lift: float | None = None,
) -> None:
    """Fig. 3-style panels for sample ``b`` (module docstring), written to ``path``.
    ``conflict [H, W]`` bool: the ego's conflict cells (``riskmm.metrics.risk``), outlined on the
    risk map; ``lift``: the map's risk_lift on them, in the title."""
    plt = _plt()
    x0, y0, x1, y1 = cfg.data.eval_range
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.9))
    plan, gt_path = _ego_paths(batch, b, interp)
    m = _np(batch["gt_mask"][b]).astype(bool)
    gt_boxes = box7_to_5(_np(batch["gt_boxes"][b])[m])
    scores = _np(det["scores"])
    keep = scores > cfg.model.score_threshold
    boxes = box7_to_5(_np(det["boxes"])[keep])
    futures = _np(det["future"])[keep].reshape(len(boxes), cfg.data.future, 2)

    ax = axes[0]
    colours = plt.cm.tab10.colors
    for i, pts in enumerate(agent_clouds(batch, b)):
        inside = (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
        p = pts[inside]
        if len(p) > 20000:
            p = p[:: len(p) // 20000 + 1]
        ax.scatter(
            p[:, 0],
            p[:, 1],
            s=0.2,
            color=colours[i % 10],
            alpha=0.5,
            label=f"agent {i} LiDAR",
            rasterized=True,
        )
    for i, box in enumerate(gt_boxes):
        c = _box_corners(box)
        ax.plot(c[:, 0], c[:, 1], color="green", lw=0.8, label="GT box" if i == 0 else None)
    for i, (box, fut) in enumerate(zip(boxes, futures, strict=True)):
        c = _box_corners(box)
        ax.plot(c[:, 0], c[:, 1], color="red", lw=0.8, label="detection" if i == 0 else None)
        tr = np.concatenate([box[None, :2], fut])
        ax.plot(
            tr[:, 0], tr[:, 1], color="orange", lw=0.8, label="predicted future" if i == 0 else None
        )
    ax.plot(gt_path[:, 0], gt_path[:, 1], "k--", lw=1.4, label="GT ego path")
    ax.plot(plan[:, 0], plan[:, 1], color="blue", lw=1.6, marker="o", ms=2, label="planned")
    ax.set_title("LiDAR of all agents, boxes, predictions, plan", fontsize=9)

    ax = axes[1]
    risk = np.asarray(interp["risk_map"])[0]
    im = ax.imshow(
        risk,
        origin="lower",
        extent=(x0, x1, y0, y1),
        cmap="inferno",
        interpolation="nearest",
        aspect="equal",
    )
    fig.colorbar(im, ax=ax, fraction=0.025, pad=0.01, label="attention weight")
    if conflict is not None and conflict.any():
        xs = np.linspace(x0, x1, conflict.shape[1] + 1)
        ys = np.linspace(y0, y1, conflict.shape[0] + 1)
        xc, yc = 0.5 * (xs[1:] + xs[:-1]), 0.5 * (ys[1:] + ys[:-1])
        ax.contour(xc, yc, conflict.astype(float), levels=[0.5], colors="cyan", linewidths=0.9)
        ax.plot([], [], color="cyan", lw=0.9, label="conflict cells")
    for box in gt_boxes:
        c = _box_corners(box)
        ax.plot(c[:, 0], c[:, 1], color="silver", lw=0.5, alpha=0.7)
    ax.plot(gt_path[:, 0], gt_path[:, 1], "w--", lw=1.4, label="GT ego path")
    ax.plot(plan[:, 0], plan[:, 1], color="lime", lw=1.6, marker="o", ms=2, label="planned")
    ax.set_title("ego risk map (attention over the BEV)", fontsize=9)
    for ax in axes:
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
        ax.tick_params(labelsize=7)
    legend = axes[0].legend(fontsize=6, loc="upper left", ncol=2)
    for handle in legend.legend_handles:  # the LiDAR dots are tiny; show them legibly
        if hasattr(handle, "set_sizes"):
            handle.set_sizes([12])
    axes[1].legend(fontsize=6, loc="upper left")
    title = f"{batch['scenario'][b]} t={batch['timestamp'][b]}"
    if lift is not None and math.isfinite(lift):
        title += f"   risk_lift = {lift:.2f} (uniform map = 1)"
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def cost_figure(interp: dict, path: str | os.PathLike, vehicle: int = 0, title: str = "") -> None:
    """Fig. 4-style plots of one vehicle's learned Q, R, g, h over the horizon."""
    plt = _plt()
    q = np.asarray(interp["Q"])[vehicle]  # [T, 4] diagonal
    r = np.asarray(interp["R"])[vehicle]  # [T, 2, 2]
    g = np.asarray(interp["g"])[vehicle]  # [T, 4]
    h = np.asarray(interp["h"])[vehicle]  # [T, 2]
    k = np.arange(q.shape[0])
    fig, axes = plt.subplots(1, 4, figsize=(13, 2.8))
    for i, n in enumerate(STATE_NAMES):
        axes[0].plot(k, q[:, i], marker="o", ms=3, label=f"Q[{n}]")
        axes[2].plot(k, g[:, i], marker="o", ms=3, label=f"g[{n}]")
    for i, n in enumerate(CONTROL_NAMES):
        axes[1].plot(k, r[:, i, i], marker="o", ms=3, label=f"R[{n}]")
        axes[3].plot(k, h[:, i], marker="o", ms=3, label=f"h[{n}]")
    axes[1].plot(k, r[:, 0, 1], marker="o", ms=3, ls=":", label="R[a,δ]")
    for ax, name in zip(axes, ("Q (diagonal)", "R", "g", "h"), strict=True):
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("step k", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    vid = np.asarray(interp.get("veh_ids", [vehicle]))
    fig.suptitle(title or f"learned MPC weights, vehicle {int(vid[vehicle])}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@torch.no_grad()
def render(
    model: nn.Module,
    batches: Sequence[dict],
    cfg: Config,
    out_dir: str | os.PathLike,
    prefix: str = "",
) -> list[str]:
    """Fig. 3 and Fig. 4 files for every sample of ``batches`` under ``out_dir``; their paths."""
    os.makedirs(out_dir, exist_ok=True)
    model.eval()
    paths = []
    device = next(model.parameters()).device
    risk_map = getattr(model, "risk_map", None)
    for batch in batches:
        on_device = to_device(batch, device)
        dets = model.detect(model(on_device, stage=2))
        interps = model.interpret(on_device)
        cells = lifts = None
        if risk_map is not None:
            from riskmm.batch import ego_rows
            from riskmm.metrics import risk as risk_metrics

            rows = ego_rows(on_device)
            cells = risk_metrics.batch_conflict_cells(on_device, risk_map.centres, risk_map.grid)[
                rows
            ]
            ego_maps = torch.stack(
                [torch.as_tensor(it["risk_map"][0]).reshape(-1) for it in interps]
            ).to(cells.device)
            lifts = risk_metrics.lift(ego_maps, cells).tolist()
            cells = cells.reshape(-1, *risk_map.grid.shape).cpu().numpy()
        for b, (det, it) in enumerate(zip(dets, interps, strict=True)):
            tag = f"{prefix}{batch['scenario'][b]}_{batch['timestamp'][b]}"
            p3 = os.path.join(out_dir, f"fig3_{tag}.png")
            p4 = os.path.join(out_dir, f"fig4_{tag}.png")
            scene_figure(
                batch,
                b,
                det,
                it,
                cfg,
                p3,
                conflict=None if cells is None else cells[b],
                lift=None if lifts is None else lifts[b],
            )
            cost_figure(it, p4, title=f"learned MPC weights of the ego, {tag}")
            paths += [p3, p4]
    return paths


def plot_sweep(
    result: dict,
    path: str | os.PathLike,
    metrics: Sequence[str] = SWEEP_METRICS,
    references: dict[str, dict] | None = None,
):
    """Robustness curves (paper Fig. 5): one row per perturbation, one column per metric, one
    line per model; x = 0 is the clean setting. ``references`` (name -> metrics) are drawn as
    dashed horizontal lines (models the perturbations cannot affect, e.g. ego-only)."""
    plt = pyplot()
    keys = [k for k in result if isinstance(result[k], dict) and k != "clean"]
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
                copied = n in result[key].get("copied", ())
                label = f"{n} (unaffected: clean)" if copied else n
                ax.plot(
                    xs,
                    ys,
                    marker="" if copied else "o",
                    ms=3,
                    ls="--" if copied else "-",
                    label=label,
                )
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


def loss_figure(runs: dict[str, Path], path: Path) -> None:
    """Total training loss per optimiser step of each run, stage 1 and stage 2 side by side; the
    x axis counts the steps within each stage (a run that starts at stage 2 lines up with one
    that trained stage 1 first)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3))
    for name, run in runs.items():
        recs = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines() if ln]
        for ax, stage in zip(axes, (1, 2), strict=True):
            r = [x for x in recs if x.get("stage") == stage and "loss" in x]
            if r:
                ax.plot(range(1, len(r) + 1), [x["loss"] for x in r], label=name, lw=1)
    for ax, stage in zip(axes, (1, 2), strict=True):
        ax.set_title(f"stage {stage}: total training loss", fontsize=9)
        ax.set_xlabel(f"optimiser step within stage {stage}", fontsize=8)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = [
    "agent_clouds",
    "cost_figure",
    "loss_figure",
    "plot_sweep",
    "pyplot",
    "render",
    "scene_figure",
]
