"""Model benchmark: parameters, stage-1 optimiser step time (forward + backward + AdamW), the share
of each stage in the step, and peak memory, for the shipped ``demo`` and ``paper`` configs.

The batch is ``riskmm.data.toy_batch`` with ``--agents`` agents (2 CAVs + infrastructure) and
about ``--points`` points per cloud (LiDAR-like: most on the ground, the rest on the boxes), every
history frame present, so every cloud runs through the backbone as in the synthetic demo data.

Stage shares come from module hooks: the forward time of each stage, and its backward time from
the moment the gradient reaches its output (a backward pre-hook) to the moment it reaches the
previous stage's output (the warp's backward is counted in ``fusion``). Peak memory is the
process's peak resident set (``resource.getrusage``), so run one config per process for a clean
figure (``--config``); without ``--config`` the script runs each in a subprocess.

Run: ``python benches/model.py`` (writes the "model" section of benches/RESULTS.md), or
``python benches/model.py --config demo --threads 2 --no-write`` for one number.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _results import machine, write_section  # noqa: E402
from riskmm.config import load_config  # noqa: E402
from riskmm.data import toy_batch  # noqa: E402
from riskmm.models import RiskMM  # noqa: E402

STAGES = (
    "pillars",
    "backbone",
    "temporal_fusion",
    "compression",
    "fusion",
    "map_encoder",
    "detection_head",
    "prediction_head",
)


class StageClock:
    """Forward and backward wall time per stage of one step, from module hooks (docstring)."""

    def __init__(self, model: torch.nn.Module):
        self.fwd: dict[str, float] = {}
        self.bwd_start: dict[str, float] = {}
        self._t0: dict[str, float] = {}
        for name in STAGES:
            mod = getattr(model, name, None)
            if mod is None:
                continue
            mod.register_forward_pre_hook(self._pre(name))
            mod.register_forward_hook(self._post(name))
            mod.register_full_backward_pre_hook(self._bwd(name))

    def _pre(self, name):
        def hook(mod, args):
            self._t0[name] = time.perf_counter()

        return hook

    def _post(self, name):
        def hook(mod, args, out):
            self.fwd[name] = self.fwd.get(name, 0.0) + time.perf_counter() - self._t0[name]

        return hook

    def _bwd(self, name):
        def hook(mod, grad_out):
            self.bwd_start.setdefault(name, time.perf_counter())

        return hook

    def reset(self):
        self.fwd.clear()
        self.bwd_start.clear()

    def backward_times(self, end: float) -> dict[str, float]:
        """Each stage's backward: from its start to the next stage (in backward order)'s start."""
        order = sorted(self.bwd_start.items(), key=lambda kv: kv[1])
        out = {}
        for i, (name, t) in enumerate(order):
            nxt = order[i + 1][1] if i + 1 < len(order) else end
            out[name] = nxt - t
        return out


def run_one(name: str, threads: int, repeat: int, agents: int, points: int) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = load_config(name)
    # ~points per cloud: 85% ground, the rest on 8 boxes (toy_batch puts both in every frame).
    batch = toy_batch(
        cfg.data,
        batch_size=2,
        agents=agents,
        boxes=8,
        points_per_box=int(points * 0.15 / 8),
        ground_points=int(points * 0.85),
    )
    n_clouds = int(batch["agent_hist_valid"][batch["agent_mask"]].sum())
    model = RiskMM(cfg.model, cfg.data)
    params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=0.01)
    clock = StageClock(model)
    has_loss = model.detection_head is not None

    def step():
        out = model(batch, stage=1)
        losses = model.loss(out, batch)
        total = losses["total"] if has_loss else out["features"].square().mean()
        opt.zero_grad(set_to_none=True)
        t_bwd = time.perf_counter()
        total.backward()
        t_end = time.perf_counter()
        opt.step()
        return t_bwd, t_end

    step()  # warm-up (allocator, oneDNN primitives)
    times, cpu, shares = [], [], []
    for _ in range(repeat):
        clock.reset()
        c0, t0 = time.process_time(), time.perf_counter()
        t_bwd, t_end = step()
        t1 = time.perf_counter()
        times.append(t1 - t0)
        cpu.append(time.process_time() - c0)
        bwd = clock.backward_times(t_end)
        shares.append(
            {s: clock.fwd.get(s, 0.0) + bwd.get(s, 0.0) for s in STAGES if s in clock.fwd}
            | {"optimizer": t1 - t_end}
        )
    med = statistics.median(times)
    mid = shares[times.index(sorted(times)[len(times) // 2])]
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "config": name,
        "threads": threads,
        "params": params,
        "clouds": n_clouds,
        "points": int(batch["points"].shape[0]),
        "step_median_s": med,
        "step_min_s": min(times),
        "cpu_median_s": statistics.median(cpu),
        "steps": len(times),
        "shares": {
            k: v / times[times.index(sorted(times)[len(times) // 2])] for k, v in mid.items()
        },
        "peak_rss_mib": peak_kib / 1024,
        "loss": "stage-1 total" if has_loss else "mean square of F_p (no heads in the package)",
        "load": os.getloadavg()[0],
    }


def _table(rows: list[dict]) -> str:
    lines = [
        "| config | threads | parameters | clouds (points) | step median (min) | CPU time per step "
        "| peak RSS |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['config']} | {r['threads']} | {r['params'] / 1e6:.2f} M | {r['clouds']} "
            f"({r['points'] / 1e3:.0f}k) | {r['step_median_s']:.2f} s ({r['step_min_s']:.2f} s, "
            f"{r['steps']} steps) | {r['cpu_median_s']:.2f} s | {r['peak_rss_mib']:.0f} MiB |"
        )
    lines.append("")
    lines.append("Share of the step per stage (forward + backward, the median step):")
    lines.append("")
    keys = [*STAGES, "optimizer"]
    lines.append("| config | " + " | ".join(keys) + " |")
    lines.append("|---|" + "---|" * len(keys))
    for r in rows:
        cells = [f"{100 * r['shares'].get(k, 0.0):.0f}%" for k in keys]
        lines.append(f"| {r['config']} ({r['threads']} thr) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", help="one config in this process (default: demo and paper)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--points", type=int, default=7000, help="points per cloud")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    if args.config:
        r = run_one(args.config, args.threads, args.repeat, args.agents, args.points)
        print(json.dumps(r) if args.json else _table([r]))
        return
    rows = []
    for name, repeat in (("demo", args.repeat), ("paper", 1)):
        cmd = [sys.executable, __file__, "--config", name, "--json", "--threads",
               str(args.threads), "--repeat", str(repeat), "--agents", str(args.agents),
               "--points", str(args.points)]  # fmt: skip
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        print(_table(rows[-1:]), flush=True)
    loads = ", ".join(f"{r['load']:.1f}" for r in rows)
    body = (
        "## model: RiskMM stage-1 step (forward + backward + AdamW), batch of 2\n\n"
        f"Machine: {machine()}; load average during the runs {loads} "
        f"(`python benches/model.py`). Batch: `toy_batch` with {args.agents} agents x history "
        f"frames, ~{args.points} points per cloud. Loss: {rows[0]['loss']}. Peak memory = peak "
        "RSS of the process (model, batch, activations and gradients).\n\n" + _table(rows)
    )
    if not args.no_write:
        write_section("model", body)


if __name__ == "__main__":
    main()
