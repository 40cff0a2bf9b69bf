"""Planner benchmark: forward + backward time per problem of ``riskmm.ops.mpc_solve`` against the
dense KKT solved by ``torch.linalg.solve``, the same KKT by ``torch.linalg.lstsq`` (the paper's
method) and mpc.pytorch's LQR (PyPI ``mpc``), on the same problems (T = 7, float32, 2 threads).

    PYTHONPATH=python python benches/mpc.py [--quick]

Writes the "mpc" section of benches/RESULTS.md. Every method solves the same unconstrained
problem and is checked against riskmm before it is timed; the loss is a fixed random linear
function of (X, U) and the backward pass produces gradients for x0, Q, R, g, h, v_ref, wheelbase.
The bounded riskmm row uses bounds that bind on every problem (no dense comparator handles them).

It also writes the "mpc_backends" section: at the planner's size (B = 100, T = 7) the Rust path
(``backend="rust"``) against the torch twin (``backend="torch"``) on the CPU, forward + backward,
side by side (``--backends`` runs that section alone; benches/gpu.py has the same pair on a GPU).
"""

from __future__ import annotations

import os

os.environ.setdefault("RAYON_NUM_THREADS", "2")  # before riskmm._core starts its thread pool

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _results import machine, write_section  # noqa: E402
from riskmm.ops import mpc_solve  # noqa: E402

# This file is itself called mpc.py: keep its folder off the path so `import mpc` finds the
# mpc.pytorch package.
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != HERE]

THREADS = 2
T = 7
DT = 0.5


def problems(b: int, seed: int = 0):
    """Shaped like the model's: diagonal Q ⪰ 0 and R ≻ 0, x0 = [0, v0, 0, 0], float32."""
    gen = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, generator=gen)  # noqa: E731
    v0 = 2 + 10 * rand(b)
    x0 = torch.stack([torch.zeros(b), v0, torch.zeros(b), torch.zeros(b)], 1)
    q = torch.diag_embed(0.01 + rand(b, T, 4))
    r = torch.diag_embed(0.1 + rand(b, T, 2))
    g, h = 4 * rand(b, T, 4) - 2, 4 * rand(b, T, 2) - 2
    v = v0[:, None].expand(b, T).contiguous()
    wb = 2.5 + rand(b)
    w = (rand(b, T, 4) - 0.5, rand(b, T, 2) - 0.5)
    return (x0, q, r, g, h, v, wb), w


def bounds(prob):
    return dict(v_max=prob[0][:, 1] + 0.5, u_min=[-1.0, -0.3], u_max=[0.6, 0.3])


def leaves(prob):
    """The inputs as leaves needing gradients, made once per batch size (gradients are reset
    before each call, so the timed work is the solve and its backward pass only)."""
    ins = [a.detach().clone().requires_grad_() for a in prob]
    return ins


def fresh(ins):
    for a in ins:
        a.grad = None
    return ins


def dynamics(v, wb):
    """A [B, T-1, 4, 4], B [B, T-1, 4, 2] from v_ref and wheelbase (differentiable)."""
    b = v.shape[0]
    vk = v[:, : T - 1]
    a = torch.eye(4).repeat(b, T - 1, 1, 1)
    a[:, :, 0, 1] = DT
    a[:, :, 2, 3] = DT * vk
    bm = torch.zeros(b, T - 1, 4, 2)
    bm[:, :, 1, 0] = DT
    bm[:, :, 3, 1] = DT * vk / wb[:, None]
    return a, bm


def dense_kkt(ins):
    """The full KKT system of the planner QP, [B, 10T, 10T] (z = [X, U], multipliers)."""
    x0, q, r, g, h, v, wb = ins
    b = x0.shape[0]
    nz, nc = 6 * T, 4 * T
    k = torch.zeros(b, nz + nc, nz + nc)
    a, bm = dynamics(v, wb)
    for s in range(T):
        k[:, 4 * s : 4 * s + 4, 4 * s : 4 * s + 4] = 0.5 * (q[:, s] + q[:, s].transpose(-1, -2))
        ui = 4 * T + 2 * s
        k[:, ui : ui + 2, ui : ui + 2] = 0.5 * (r[:, s] + r[:, s].transpose(-1, -2))
    j = torch.zeros(b, nc, nz)
    j[:, 0:4, 0:4] = torch.eye(4)
    for s in range(T - 1):
        rows = slice(4 * (s + 1), 4 * (s + 2))
        j[:, rows, 4 * (s + 1) : 4 * (s + 2)] = -torch.eye(4)
        j[:, rows, 4 * s : 4 * s + 4] = a[:, s]
        j[:, rows, 4 * T + 2 * s : 4 * T + 2 * s + 2] = bm[:, s]
    k[:, nz:, :nz] = j
    k[:, :nz, nz:] = j.transpose(-1, -2)
    rhs = torch.cat([-g.reshape(b, -1), -h.reshape(b, -1), x0, torch.zeros(b, nc - 4)], 1)
    return k, rhs


def split(z):
    b = z.shape[0]
    return z[:, : 4 * T].reshape(b, T, 4), z[:, 4 * T : 6 * T].reshape(b, T, 2)


def run_riskmm(prob, w, **kw):
    ins = fresh(prob)
    x, u = mpc_solve(*ins, dt=DT, **kw)
    ((x * w[0]).sum() + (u * w[1]).sum()).backward()
    return x.detach(), u.detach()


def run_riskmm_forward(prob, w, **kw):
    with torch.no_grad():
        return mpc_solve(*[a.detach() for a in prob], dt=DT, **kw)


def run_solve(prob, w):
    ins = fresh(prob)
    k, rhs = dense_kkt(ins)
    x, u = split(torch.linalg.solve(k, rhs))
    ((x * w[0]).sum() + (u * w[1]).sum()).backward()
    return x.detach(), u.detach()


def run_lstsq(prob, w):
    ins = fresh(prob)
    k, rhs = dense_kkt(ins)
    x, u = split(torch.linalg.lstsq(k, rhs.unsqueeze(-1)).solution.squeeze(-1))
    ((x * w[0]).sum() + (u * w[1]).sum()).backward()
    return x.detach(), u.detach()


def mpc_pytorch_runner():
    try:
        from mpc.mpc import GradMethods, LinDx, QuadCost

        from mpc import mpc as mpc_lib
    except Exception as e:  # noqa: BLE001 - any import failure means "not available"
        print(f"mpc.pytorch not usable ({type(e).__name__}: {e}); skipping it", file=sys.stderr)
        return None

    def run(prob, w):
        ins = fresh(prob)
        x0, q, r, g, h, v, wb = ins
        b = x0.shape[0]
        c_mat = torch.zeros(b, T, 6, 6)
        c_mat[:, :, :4, :4] = 0.5 * (q + q.transpose(-1, -2))
        c_mat[:, :, 4:, 4:] = 0.5 * (r + r.transpose(-1, -2))
        c_vec = torch.cat([g, h], -1)
        a, bm = dynamics(v, wb)
        f = torch.cat([a, bm], -1)  # [B, T-1, 4, 6]
        ctrl = mpc_lib.MPC(
            n_state=4,
            n_ctrl=2,
            T=T,
            lqr_iter=1,
            backprop=True,
            exit_unconverged=False,
            detach_unconverged=False,
            verbose=-1,
            n_batch=b,
            grad_method=GradMethods.ANALYTIC,
        )
        x, u, _ = ctrl(
            x0, QuadCost(c_mat.transpose(0, 1), c_vec.transpose(0, 1)), LinDx(f.transpose(0, 1))
        )
        x, u = x.transpose(0, 1), u.transpose(0, 1)
        ((x * w[0]).sum() + (u * w[1]).sum()).backward()
        return x.detach(), u.detach()

    return run


def timed(fn, budget_s: float):
    """Runs fn() once (warm-up, and its result is returned for the accuracy check), then repeats
    it as often as the time budget allows (at least once more unless the first call alone took
    longer than the budget). Returns (result, median wall s, median CPU s)."""
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    walls, cpus = [time.perf_counter() - w0], [time.process_time() - c0]
    repeat = min(15, int(budget_s / max(walls[0], 1e-6)))
    if repeat >= 1:
        walls, cpus = [], []
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return out, statistics.median(walls), statistics.median(cpus)


def backends_section(repeat: int = 15) -> None:
    """The "mpc_backends" section: Rust vs the twin at B = 100, T = 7 on the CPU (float32 as the
    model), unconstrained and with bounds that bind on every problem; median of ``repeat`` calls
    after one warm-up, each one forward + backward of the same fixed linear loss."""
    b = 100
    raw, w = problems(b, seed=100)
    prob = leaves(raw)
    cases = {"unconstrained": {}, "bounded (binding)": bounds(raw)}
    rows = []
    for case, kw in cases.items():
        res = {}
        for backend in ("rust", "torch"):
            fn = lambda kw=kw, be=backend: run_riskmm(prob, w, backend=be, **kw)  # noqa: E731
            x, u = fn()
            walls, cpus = [], []
            for _ in range(repeat):
                c0, w0 = time.process_time(), time.perf_counter()
                fn()
                walls.append(time.perf_counter() - w0)
                cpus.append(time.process_time() - c0)
            grads = [a.grad.clone() for a in prob]
            res[backend] = (statistics.median(walls), statistics.median(cpus), x, u, grads)
        ref, twin = res["rust"], res["torch"]
        diff = max(
            float((a - c).abs().max() / c.abs().max().clamp(min=1e-30))
            for a, c in zip([twin[2], twin[3], *twin[4]], [ref[2], ref[3], *ref[4]], strict=True)
        )
        rows.append((case, ref[0], ref[1], twin[0], twin[1], diff))
        print(
            f"B={b} {case:18s} rust {ref[0] * 1e3:8.3f} ms, torch twin {twin[0] * 1e3:8.3f} ms "
            f"({twin[0] / ref[0]:.0f}x), max rel diff {diff:.1e}",
            file=sys.stderr,
        )
    lines = [
        "## mpc_backends: Rust vs the torch twin at the planner's size (CPU)",
        "",
        "Command: `PYTHONPATH=python python benches/mpc.py --backends` (also part of the full run)",
        "",
        f"Machine: {machine()}.",
        "",
        f"B = {b} problems, T = {T}, float32, one call = forward + backward of a fixed linear loss "
        f"(gradients for all seven inputs); median of {repeat} calls after one warm-up, ms per "
        "call, wall (process CPU time). The bounds are those of the mpc section (they bind on "
        "every problem). `rel diff` = max relative difference of X, U and every gradient, twin "
        "against Rust. On a GPU the same pair is in the gpu section (benches/gpu.py), which "
        "decides `ops.mpc.AUTO_DEVICE_BACKEND`.",
        "",
        "| problems | rust ms | torch twin ms | twin / rust | rel diff |",
        "|---|---|---|---|---|",
    ]
    for case, rw, rc, tw, tc, diff in rows:
        lines.append(
            f"| {case} | {rw * 1e3:.3f} ({rc * 1e3:.3f}) | {tw * 1e3:.2f} ({tc * 1e3:.2f}) | "
            f"{tw / rw:.0f}× | {diff:.0e} |"
        )
    write_section("mpc_backends", "\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="B = 256 and 1024 only, short budgets")
    ap.add_argument(
        "--backends", action="store_true", help="only the mpc_backends section (B = 100)"
    )
    args = ap.parse_args()
    torch.set_num_threads(THREADS)
    if args.backends:
        backends_section()
        return
    sizes = [256, 1024] if args.quick else [256, 1024, 4096]
    budget = 0.5 if args.quick else 2.0
    mpct = mpc_pytorch_runner()
    rows = []
    for b in sizes:
        raw, w = problems(b, seed=b)
        prob = leaves(raw)
        bnd = bounds(raw)
        x_ref, u_ref = run_riskmm(prob, w)
        methods = {
            "riskmm forward": (run_riskmm_forward, {}),
            "riskmm": (run_riskmm, {}),
            "riskmm bounded": (run_riskmm, bnd),
            "torch.linalg.solve (dense KKT)": (run_solve, {}),
            "torch.linalg.lstsq (dense KKT, paper)": (run_lstsq, {}),
        }
        if mpct is not None:
            methods["mpc.pytorch LQR"] = (mpct, {})
        res = {}
        for name, (run, kw) in methods.items():
            fn = lambda run=run, kw=kw, p=prob, w=w: run(p, w, **kw)  # noqa: E731
            (x, u), wall, cpu = timed(fn, budget)
            err = float("nan")
            if name not in ("riskmm forward", "riskmm bounded"):
                err = max(
                    float((x - x_ref).abs().max() / x_ref.abs().max()),
                    float((u - u_ref).abs().max() / u_ref.abs().max()),
                )
            res[name] = (wall / b * 1e6, cpu / b * 1e6, err)
            print(
                f"B={b:5d} {name:40s} {wall / b * 1e6:9.2f} us/problem wall, "
                f"{cpu / b * 1e6:9.2f} us CPU, rel diff vs riskmm {err:.1e}",
                file=sys.stderr,
            )
        rows.append((b, res))

    base = "torch.linalg.solve (dense KKT)"
    lines = [
        "## mpc: planner forward + backward (T = 7, float32, 2 threads)",
        "",
        "Command: `PYTHONPATH=python python benches/mpc.py`" + (" --quick" if args.quick else ""),
        "",
        f"Machine: {machine()}.",
        "",
        "Per-problem time in µs (wall; CPU time of the process in parentheses, which shows how "
        "much of the 2 threads the run really got on a shared machine). × = speed-up of riskmm "
        "(unconstrained, forward + backward) over the method. `rel diff` = max relative "
        "difference of X, U from riskmm's. The bounded row uses |v| ≤ v0 + 0.5 m/s, "
        "a ∈ [−1, 0.6], δ ∈ [−0.3, 0.3], which bind on every problem (≈ 11 of 14 controls at a "
        "bound).",
        "",
        "| B | method | µs / problem (CPU) | × | rel diff |",
        "|---|---|---|---|---|",
    ]
    for b, res in rows:
        ours = res["riskmm"][0]
        for name, (wall, cpu, err) in res.items():
            ratio = "" if name.startswith("riskmm") else f"{wall / ours:.0f}×"
            e = "" if err != err else f"{err:.0e}"
            lines.append(f"| {b} | {name} | {wall:.2f} ({cpu:.2f}) | {ratio} | {e} |")
    last_b, last = rows[-1]
    ours, bounded = last["riskmm"][0], last["riskmm bounded"][0]
    ratio = last[base][0] / ours
    lines += [
        "",
        f"Goal at B = 4096: ≤ 2 µs unconstrained (≥ 35× torch.linalg.solve), ≤ 10 µs bounded. "
        f"This run, B = {last_b}: {ours:.2f} µs ({ratio:.0f}× torch.linalg.solve), bounded "
        f"{bounded:.2f} µs.",
    ]
    if mpct is None:
        lines.append("mpc.pytorch was not importable with this torch; its row is missing.")
    write_section("mpc", "\n".join(lines))
    backends_section()


if __name__ == "__main__":
    main()
