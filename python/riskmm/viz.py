"""``riskmm viz``: the paper's interpretation figures from a checkpoint (Figs. 3 and 4).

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

import math
import os
import sys
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

from riskmm.config import Config
from riskmm.train import (
    EXIT_BAD_INPUT,
    CheckpointError,
    build_model,
    model_from_checkpoint,
    to_device,
)

STATE_NAMES = ("s", "v", "l", "φ")
CONTROL_NAMES = ("a", "δ")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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
    batch: dict, b: int, det: dict, interp: dict, cfg: Config, path: str | os.PathLike
) -> None:
    """Fig. 3-style panels for sample ``b`` (module docstring), written to ``path``."""
    plt = _plt()
    x0, y0, x1, y1 = cfg.data.eval_range
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.9))
    plan, gt_path = _ego_paths(batch, b, interp)
    m = _np(batch["gt_mask"][b]).astype(bool)
    gt_boxes = _np(batch["gt_boxes"][b])[m][:, [0, 1, 3, 4, 6]]
    scores = _np(det["scores"])
    keep = scores > cfg.model.score_threshold
    boxes = _np(det["boxes"])[keep][:, [0, 1, 3, 4, 6]]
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
    for box in gt_boxes:
        c = _box_corners(box)
        ax.plot(c[:, 0], c[:, 1], color="cyan", lw=0.5, alpha=0.7)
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
    fig.suptitle(f"{batch['scenario'][b]} t={batch['timestamp'][b]}", fontsize=9)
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
    for batch in batches:
        on_device = to_device(batch, device)
        dets = model.detect(model(on_device, stage=2))
        interps = model.interpret(on_device)
        for b, (det, it) in enumerate(zip(dets, interps, strict=True)):
            tag = f"{prefix}{batch['scenario'][b]}_{batch['timestamp'][b]}"
            p3 = os.path.join(out_dir, f"fig3_{tag}.png")
            p4 = os.path.join(out_dir, f"fig4_{tag}.png")
            scene_figure(batch, b, det, it, cfg, p3)
            cost_figure(it, p4, title=f"learned MPC weights of the ego, {tag}")
            paths += [p3, p4]
    return paths


def add_parser(sub) -> None:
    p = sub.add_parser(
        "viz",
        help="draw the paper's interpretation figures (risk map, plan; learned MPC weights)",
        description="For the chosen samples of DIR/SPLIT writes fig3_<scene>_<t>.png (LiDAR of "
        "all agents, GT and detected boxes, predicted futures, the ego's risk map, planned vs GT "
        "path) and fig4_<scene>_<t>.png (the ego's learned Q, R, g, h over the horizon).",
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT")
    p.add_argument("--data", required=True, metavar="DIR")
    p.add_argument("--split", default="test")
    p.add_argument("--index", type=int, nargs="+", default=[0], help="sample indices")
    p.add_argument("--out", default="figures", metavar="DIR")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(handler=run_cli)


def run_cli(args, model_factory: Callable[[Config], nn.Module] = build_model) -> int:
    from riskmm.data import V2XSampleDataset, collate

    try:
        model, cfg, _ = model_from_checkpoint(
            args.checkpoint, args.set, model_factory=model_factory
        )
        ds = V2XSampleDataset(args.data, args.split, cfg.data)
        bad = [i for i in args.index if not 0 <= i < len(ds)]
        if bad:
            raise ValueError(f"--index: {bad[0]} out of range for {len(ds)} samples")
    except (CheckpointError, ValueError, FileNotFoundError) as e:
        print(f"riskmm viz: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return EXIT_BAD_INPUT
    paths = render(model, [collate([ds[i]]) for i in args.index], cfg, args.out)
    for p in paths:
        print(p)
    return 0


__all__ = ["agent_clouds", "cost_figure", "render", "scene_figure"]
