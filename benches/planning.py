"""Risk + planning benchmark: forward + backward time of the stage-2 risk/planning part (risk map,
cost map, MPC planner, planning loss) on demo-sized inputs, and the MPC's share of it.

    PYTHONPATH=python python benches/planning.py [--quick] [--write]

Inputs: the demo config's grid (50 x 88 cells at 1.6 m), C = 32, batch 2, ΣV planned vehicles
(10 and 20), a random occupancy feature F_p' that needs gradients (as it would upstream), float32,
2 threads. Rows (medians): the whole part (risk map -> cost map -> planner -> planning MSE,
backward to F_p'), the risk map alone (forward + backward of F_r and W_r), the MPC alone (the
MPCPlanner on a fixed cost that needs gradients: mpc_solve forward + analytic adjoint + the
wrapper), and the whole part with the RiskMM* collision penalty. The MPC's share is MPC / whole.
``--write`` replaces the "planning" section of benches/RESULTS.md.
"""

from __future__ import annotations

import os

os.environ.setdefault("RAYON_NUM_THREADS", "2")  # before riskmm._core starts its thread pool

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _results import machine, write_section  # noqa: E402
from riskmm.config import load_config  # noqa: E402
from riskmm.data import toy_batch  # noqa: E402
from riskmm.models.cost_map import CostMap  # noqa: E402
from riskmm.models.planner import MPCPlanner, planning_loss  # noqa: E402
from riskmm.models.risk_map import RiskMap  # noqa: E402

THREADS = int(os.environ.get("BENCH_THREADS", "2"))


def timings(fn, repeat: int, warmup: int = 2) -> tuple[float, float]:
    """(median, min) wall time of ``fn()`` in seconds (the min: the machine is shared)."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts)


def run(n_veh: int, repeat: int) -> dict[str, tuple[float, float]]:
    cfg = load_config("demo", ["model.collision_penalty=1.0"])
    grid = cfg.data.bev_grid()
    c = cfg.model.channels
    # toy_batch plans 1 + boxes // 2 vehicles per sample.
    batch = toy_batch(cfg.data, batch_size=2, boxes=2 * (n_veh // 2 - 1), seed=0)
    m = batch["veh_mask"]
    assert int(m.sum()) == n_veh
    torch.manual_seed(0)
    rm = RiskMap(c, cfg.model.risk_heads, grid)
    cm = CostMap(c, 7, cfg.model.cost_hidden, cfg.model.r_floor, cfg.model.q_floor)
    pl = MPCPlanner(cfg.model)
    feat = torch.randn(2, c, *grid.shape, requires_grad=True)
    xy, speed, size = batch["veh_pose"][..., :2], batch["veh_speed"][m], batch["veh_size"][m]

    def whole(collision: bool = False):
        f_r, w_r = rm(feat, xy, m)
        out = pl(cm(f_r), speed, size)
        terms = planning_loss(out["plan"], batch, cfg.model if collision else None)
        sum(terms.values()).backward()

    def risk_only():
        f_r, w_r = rm(feat, xy, m)
        (f_r.square().sum() + w_r.square().sum()).backward()

    with torch.no_grad():
        fixed = {k: v.detach() for k, v in cm(rm(feat, xy, m)[0]).items()}

    def mpc_only():
        cost = {k: v.clone().requires_grad_() for k, v in fixed.items()}
        out = pl(cost, speed, size)
        out["plan"].square().sum().backward()

    return {
        "whole": timings(whole, repeat),
        "risk_map": timings(risk_only, repeat),
        "mpc": timings(mpc_only, repeat),
        "whole_collision": timings(lambda: whole(True), repeat),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(THREADS)
    repeat = 5 if args.quick else 31
    lines = [
        "## planning: risk map + cost map + MPC planner, forward + backward (demo sizes)",
        "",
        f"Machine: {machine()}. `PYTHONPATH=python python benches/planning.py`; medians of "
        f"{repeat} runs (min in brackets: the machine is shared); C = 32, 50 x 88 grid, "
        "batch 2, float32.",
        "",
        "| ΣV | whole (ms) | risk map (ms) | MPC (ms) | MPC share | whole + RiskMM* penalty (ms) |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    ms = lambda t: f"{1e3 * t[0]:.1f} ({1e3 * t[1]:.1f})"  # noqa: E731
    for n in (10, 20):
        r = run(n, repeat)
        share = r["mpc"][0] / r["whole"][0], r["mpc"][1] / r["whole"][1]
        lines.append(
            f"| {n} | {ms(r['whole'])} | {ms(r['risk_map'])} | {ms(r['mpc'])} | "
            f"{100 * share[0]:.1f} % ({100 * share[1]:.1f} %) | {ms(r['whole_collision'])} |"
        )
    body = "\n".join(lines)
    print(body)
    if args.write:
        write_section("planning", body)


if __name__ == "__main__":
    main()
