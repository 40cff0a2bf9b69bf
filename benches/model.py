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

STAGES = RiskMM.PERCEPTION  # pillars ... prediction_head, in forward order
# The heads' backward starts with the loss's; it is reported for both heads together.
TIMED_BACKWARD = STAGES[:6]
COLUMNS = (*STAGES[:6], "heads", "loss", "optimizer")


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
            if name in TIMED_BACKWARD:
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

    def backward_times(self, start: float, end: float) -> dict[str, float]:
        """Each stage's backward: from its start to the next stage (in backward order)'s start;
        ``heads`` from the start of the backward pass to the map encoder's (or fusion's)."""
        order = sorted([("heads", start), *self.bwd_start.items()], key=lambda kv: kv[1])
        out = {}
        for i, (name, t) in enumerate(order):
            nxt = order[i + 1][1] if i + 1 < len(order) else end
            out[name] = nxt - t
        return out


class MPCClock:
    """Wall time of ``ops.mpc_solve`` inside the planner, forward and backward: the forward call
    itself; the backward from the moment a gradient reaches the solver's outputs to the moment
    the last of its weight inputs (Q, R, g, h) has its gradient (tensor hooks)."""

    def __init__(self):
        import riskmm.models.planner as planner_module

        self.fwd = 0.0
        self.bwd_start: float | None = None
        self.bwd_end: float | None = None
        inner = planner_module.mpc_solve

        def timed(x0, q, r, g, h, *args, **kwargs):
            t0 = time.perf_counter()
            out = inner(x0, q, r, g, h, *args, **kwargs)
            self.fwd += time.perf_counter() - t0
            for t in out[:2]:
                if t.requires_grad:
                    t.register_hook(self._start)
            for t in (q, r, g, h):
                if t.requires_grad:
                    t.register_hook(self._end)
            return out

        planner_module.mpc_solve = timed

    def _start(self, grad):
        now = time.perf_counter()
        self.bwd_start = now if self.bwd_start is None else min(self.bwd_start, now)

    def _end(self, grad):
        now = time.perf_counter()
        self.bwd_end = now if self.bwd_end is None else max(self.bwd_end, now)

    def reset(self):
        self.fwd, self.bwd_start, self.bwd_end = 0.0, None, None

    def total(self) -> float:
        bwd = 0.0
        if self.bwd_start is not None and self.bwd_end is not None:
            bwd = max(self.bwd_end - self.bwd_start, 0.0)
        return self.fwd + bwd


def run_one(name: str, threads: int, repeat: int, agents: int, points: int, stage: int = 1) -> dict:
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
    mpc = MPCClock() if stage == 2 else None

    def step():
        out = model(batch, stage=stage)
        t_loss = time.perf_counter()
        total = model.loss(out, batch)["total"]
        opt.zero_grad(set_to_none=True)
        t_bwd = time.perf_counter()
        total.backward()
        t_end = time.perf_counter()
        opt.step()
        return t_loss, t_bwd, t_end

    step()  # warm-up (allocator, oneDNN primitives)
    times, cpu, shares, mpc_times = [], [], [], []
    for _ in range(repeat):
        clock.reset()
        if mpc is not None:
            mpc.reset()
        c0, t0 = time.process_time(), time.perf_counter()
        t_loss, t_bwd, t_end = step()
        t1 = time.perf_counter()
        times.append(t1 - t0)
        if mpc is not None:
            mpc_times.append(mpc.total())
        cpu.append(time.process_time() - c0)
        bwd = clock.backward_times(t_bwd, t_end)
        fwd = clock.fwd
        share = {s: fwd.get(s, 0.0) + bwd.get(s, 0.0) for s in TIMED_BACKWARD}
        share["heads"] = fwd["detection_head"] + fwd["prediction_head"] + bwd["heads"]
        share["loss"] = t_bwd - t_loss
        share["optimizer"] = t1 - t_end
        shares.append(share)
    med = statistics.median(times)
    mid = shares[times.index(sorted(times)[len(times) // 2])]
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    passive = os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE"
    mid_i = times.index(sorted(times)[len(times) // 2])
    return {
        "stage": stage,
        "vehicles": int(batch["veh_mask"].sum()),
        "mpc_median_s": statistics.median(mpc_times) if mpc_times else None,
        "mpc_share": mpc_times[mid_i] / times[mid_i] if mpc_times else None,
        "config": name,
        "threads": f"{threads} (OMP passive)" if passive else str(threads),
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
        "load": os.getloadavg()[0],
    }


def _stage2_table(rows: list[dict]) -> str:
    lines = [
        "| config | threads | vehicles (ΣV) | step median (min) | CPU time per step "
        "| MPC fwd + bwd (median) | MPC share of the median step | peak RSS |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['config']} | {r['threads']} | {r['vehicles']} | {r['step_median_s']:.2f} s "
            f"({r['step_min_s']:.2f} s, {r['steps']} steps) | {r['cpu_median_s']:.2f} s | "
            f"{1e3 * r['mpc_median_s']:.1f} ms | {100 * r['mpc_share']:.1f} % | "
            f"{r['peak_rss_mib']:.0f} MiB |"
        )
    return "\n".join(lines)


def _table(rows: list[dict]) -> str:
    if rows and rows[0].get("stage") == 2:
        return _stage2_table(rows)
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
    keys = list(COLUMNS)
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
    ap.add_argument("--stage", type=int, choices=(1, 2), default=1, help="with --config")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    if args.config:
        r = run_one(args.config, args.threads, args.repeat, args.agents, args.points, args.stage)
        print(json.dumps(r) if args.json else _table([r]))
        return
    rows, rows2 = [], []
    # The budget is for 2 threads; 1 thread's CPU time per step is the load-robust figure.
    # OMP_WAIT_POLICY=PASSIVE: idle OpenMP threads sleep instead of spinning (set before torch
    # loads OpenMP, so per process); on a loaded machine that is what keeps two threads useful.
    for stage, name, threads, repeat, passive in (
        (1, "demo", args.threads, args.repeat, False),
        (1, "demo", args.threads, args.repeat, True),
        (1, "demo", 1, args.repeat, False),
        (1, "paper", 1, 1, False),  # one step (a minute on a CPU); one thread: load-robust
        (2, "demo", args.threads, args.repeat, False),
        (2, "demo", args.threads, args.repeat, True),
        (2, "demo", 1, args.repeat, False),
    ):
        cmd = [sys.executable, __file__, "--config", name, "--json", "--threads",
               str(threads), "--repeat", str(repeat), "--agents", str(args.agents),
               "--points", str(args.points), "--stage", str(stage)]  # fmt: skip
        env = dict(os.environ)
        if passive:
            env["OMP_WAIT_POLICY"] = "PASSIVE"
        out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
        (rows if stage == 1 else rows2).append(json.loads(out.strip().splitlines()[-1]))
        print(_table((rows if stage == 1 else rows2)[-1:]), flush=True)
    loads = ", ".join(f"{r['load']:.1f}" for r in rows + rows2)
    body = (
        "## model: RiskMM stage-1 step (forward + backward + AdamW), batch of 2\n\n"
        f"Machine: {machine()}; load average during the runs {loads} "
        f"(`python benches/model.py`). Batch: `toy_batch` with {args.agents} agents x history "
        f"frames, ~{args.points} points per cloud; loss: the stage-1 total. Peak memory = peak "
        "RSS of the process (model, batch, activations and gradients).\n\n"
        "On a shared machine the two-thread wall time measures the other jobs more than the "
        "model: torch's two OpenMP threads wait for each other whenever one is descheduled. The "
        "one-thread CPU time per step is the load-robust figure; on a quiet machine two threads "
        "take about CPU / 1.6 (observed during the demo tuning: a 0.58 s CPU step ran in 0.37 s "
        "on two threads in a quiet moment). With `OMP_WAIT_POLICY=PASSIVE` (idle threads sleep "
        "instead of spinning) two threads stay useful under load: set it for training on a "
        "shared machine.\n\nBudget (issue 9): one stage-1 step of `demo` on a batch of 2 "
        "≤ 0.6 s median with two threads.\n\n" + _table(rows) + "\n\n"
        "### Stage 2: the whole pipeline (scenario awareness, occupancy and flow, risk map, cost "
        "map, MPC planner), forward + backward + AdamW, batch of 2\n\n"
        "Budget (issue 10): ≤ 0.9 s median on `demo`; the MPC must not dominate. The MPC time is "
        "`ops.mpc_solve`'s forward call plus its backward (from the gradient reaching its outputs "
        "to the last of Q, R, g, h receiving its gradient; tensor hooks).\n\n" + _table(rows2)
    )
    if not args.no_write:
        write_section("model", body)


if __name__ == "__main__":
    main()
