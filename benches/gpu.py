"""GPU benchmark: one stage-2 optimiser step of the ``paper`` model on a CUDA device, split by
stage, with peak memory, host synchronisations per step, the sample loader's rate, and the
planner's MPC both ways (the torch twin on the GPU against the round trip through the Rust solver
on the host) at the planner's size, B = 100 problems, T = 7, to settle ``mpc_solve``'s
``backend="auto"`` (``riskmm.ops.mpc.AUTO_DEVICE_BACKEND``).

    PYTHONPATH=python python benches/gpu.py                 # writes the "gpu" section
    PYTHONPATH=python python benches/gpu.py --device cpu    # dry run: demo config, tiny batch

Without CUDA it prints that no GPU is available and exits 0 (nothing measured or written). The
``--device cpu`` dry run runs the same code on the CPU with the ``demo`` config and a small batch
(to prove the script works where there is no GPU); it never writes RESULTS.md.

The step: ``riskmm.data.toy_batch`` (2 samples, 4 / 3 agents, every history frame, ~``--points``
ground points per cloud plus points on 8 boxes: LiDAR-like), built on the host and copied to the
device each step (``data``, as training does), ``model(batch, stage=2)``, ``model.loss``,
``backward``, AdamW. Stage times come from ``torch.cuda.Event`` pairs recorded in module forward
hooks (on the CPU: ``time.perf_counter``), so each is the device timeline from the first kernel
the stage queued to its last, including any time the device waited for the host to launch
work; medians over ``--steps`` steps after ``--warmup``. Groups: ``pillars``; ``backbone``;
``fusion`` = temporal fusion + compression + warp + multi-agent fusion; ``map`` (the map
encoder); ``heads`` = detection, prediction, occupancy and flow heads; ``risk + cost`` (risk map,
cost map); ``MPC`` (the planner module, around ``ops.mpc_solve``); ``targets``
(``detection_head.targets``, inside the loss); ``loss`` (the rest of it); ``backward``;
``optimizer``. Host syncs: one more step under ``torch.cuda.set_sync_debug_mode("warn")``,
counting its warnings (and where they come from).
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import sys
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _results import machine, write_section  # noqa: E402
from riskmm.config import load_config  # noqa: E402
from riskmm.data import make_loader, toy_batch  # noqa: E402
from riskmm.engine.distributed import to_device  # noqa: E402
from riskmm.models import build_model  # noqa: E402
from riskmm.ops import mpc_solve  # noqa: E402
from riskmm.ops.mpc import AUTO_DEVICE_BACKEND  # noqa: E402

# Stage groups: (name, first module, last module): the span from the first's forward pre-hook to
# the last's forward hook (a module run twice in a step counts every run).
GROUPS = (
    ("pillars", "pillars", "pillars"),
    ("backbone", "backbone", "backbone"),
    ("fusion", "temporal_fusion", "fusion"),
    ("map", "map_encoder", "map_encoder"),
    ("heads", "detection_head", "flow_head"),
    ("risk + cost", "risk_map", "cost_map"),
    ("MPC", "planner", "planner"),
)
COLUMNS = (
    "data",
    *(g[0] for g in GROUPS),
    "targets",
    "loss",
    "backward",
    "optimizer",
    "step",
)
MPC_B, MPC_T, MPH = 100, 7, 0.44704


class Clock:
    """Time stamps on the device's timeline (CUDA events) or the host's (perf_counter)."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"

    def mark(self):
        if self.cuda:
            e = torch.cuda.Event(enable_timing=True)
            e.record()
            return e
        return time.perf_counter()

    def ms(self, a, b) -> float:
        return a.elapsed_time(b) if self.cuda else 1e3 * (b - a)

    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()


class StageMarks:
    """Start / end marks per module (forward hooks) and per named span of the step."""

    def __init__(self, model: torch.nn.Module, clock: Clock):
        self.clock = clock
        self.marks: dict[str, list] = collections.defaultdict(list)
        names = {m for g in GROUPS for m in g[1:]}
        for name in names:
            mod = getattr(model, name, None)
            if mod is None:
                continue
            mod.register_forward_pre_hook(lambda m, a, n=name: self.add(n + ":start"))
            mod.register_forward_hook(lambda m, a, o, n=name: self.add(n + ":end"))
        head = model.detection_head
        targets = head.targets

        def timed_targets(*args, **kwargs):
            self.add("targets:start")
            out = targets(*args, **kwargs)
            self.add("targets:end")
            return out

        head.targets = timed_targets

    def add(self, key: str) -> None:
        self.marks[key].append(self.clock.mark())

    def reset(self) -> None:
        self.marks.clear()

    def span(self, first: str, last: str) -> float | None:
        """ms from the first start of ``first`` to the last end of ``last`` (None if absent)."""
        s, e = self.marks.get(first + ":start"), self.marks.get(last + ":end")
        if not s or not e:
            return None
        return self.clock.ms(s[0], e[-1])

    def times(self) -> dict[str, float]:
        """Per column of :data:`COLUMNS`, ms of this step (call after ``clock.sync()``)."""
        out = {}
        for name in ("data", "targets", "loss", "backward", "optimizer", "step"):
            out[name] = self.span(name, name)
        for name, first, last in GROUPS:
            out[name] = self.span(first, last)
        if out["loss"] is not None and out["targets"] is not None:
            out["loss"] -= out["targets"]
        return {k: v for k, v in out.items() if v is not None}


def make_batch(cfg, points: int) -> dict:
    # ~points per cloud: `points` on the ground, 15 % more on 8 boxes (LiDAR-like).
    return toy_batch(
        cfg.data,
        batch_size=2,
        agents=4,
        boxes=8,
        points_per_box=max(1, int(points * 0.15 / 8)),
        ground_points=points,
    )


def step_fn(model, opt, host_batch, device, marks: StageMarks):
    def step():
        marks.add("step:start")
        marks.add("data:start")
        batch = to_device(host_batch, device)
        marks.add("data:end")
        out = model(batch, stage=2)
        marks.add("loss:start")
        total = model.loss(out, batch)["total"]
        marks.add("loss:end")
        opt.zero_grad(set_to_none=True)
        marks.add("backward:start")
        total.backward()
        marks.add("backward:end")
        marks.add("optimizer:start")
        opt.step()
        marks.add("optimizer:end")
        marks.add("step:end")
        return out

    return step


def count_syncs(step, device: torch.device) -> tuple[int | None, list[tuple[str, int]]]:
    """Host synchronisations of one step (CUDA's sync debug mode) and the top call sites."""
    if device.type != "cuda":
        return None, []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            step()
            torch.cuda.synchronize()
        finally:
            torch.cuda.set_sync_debug_mode(0)
    syncs = [w for w in caught if "synchroniz" in str(w.message)]
    where = collections.Counter(
        f"{os.path.relpath(w.filename, Path(__file__).parents[1])}:{w.lineno}" for w in syncs
    )
    return len(syncs), where.most_common(6)


def model_step(cfg_name: str, device: torch.device, points: int, steps: int, warmup: int) -> dict:
    torch.manual_seed(0)
    cfg = load_config(cfg_name)
    host_batch = make_batch(cfg, points)
    n_clouds = int(host_batch["agent_hist_valid"][host_batch["agent_mask"]].sum())
    model = build_model(cfg).to(device)
    fused = True if device.type == "cuda" else None  # as riskmm.engine.loop builds it
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=0.01, fused=fused)
    clock = Clock(device)
    marks = StageMarks(model, clock)
    step = step_fn(model, opt, host_batch, device, marks)
    for _ in range(warmup):
        step()
    clock.sync()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    rows = []
    for _ in range(steps):
        marks.reset()
        step()
        clock.sync()
        rows.append(marks.times())
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None
    med = {k: statistics.median(r[k] for r in rows if k in r) for k in COLUMNS if k in rows[0]}
    n_syncs, sync_sites = count_syncs(step, device)
    return {
        "config": cfg_name,
        "clouds": n_clouds,
        "points": int(host_batch["points"].shape[0]),
        "vehicles": int(host_batch["veh_mask"].sum()),
        "params": sum(p.numel() for p in model.parameters()),
        "median_ms": med,
        "steps": steps,
        "peak_bytes": peak,
        "syncs": n_syncs,
        "sync_sites": sync_sites,
    }


def loader_rate(cfg_name: str, workers: tuple[int, ...]) -> tuple[dict[int, float], str]:
    """Samples/s of ``make_loader`` over a small synthetic set (2 short scenes, 16-beam LiDARs),
    one pass per worker count after the first batch; ``({}, note)`` if it cannot be made."""
    try:
        from riskmm.data import V2XSampleDataset
        from riskmm.data.synth import SynthConfig, generate_dataset

        syn = SynthConfig(duration_s=6.0, warmup_s=2.0, split=(1.0, 0.0, 0.0))
        syn = replace(
            syn,
            cav_lidar=replace(syn.cav_lidar, beams=16, azimuths=512),
            infra_lidar=replace(syn.infra_lidar, beams=16, azimuths=512),
        )
        cfg = load_config(cfg_name)
        rates = {}
        with tempfile.TemporaryDirectory(prefix="riskmm_bench_gpu_") as tmp:
            t0 = time.perf_counter()
            generate_dataset(tmp, 2, 0, config=syn, progress=False, overwrite=True)
            t_gen = time.perf_counter() - t0
            ds = V2XSampleDataset(tmp, "train", cfg.data)
            if len(ds) == 0:
                return {}, "the synthetic set has no samples for this config; skipped"
            for w in workers:
                loader = make_loader(ds, batch_size=2, num_workers=w)
                it = iter(loader)
                next(it)  # workers started, map loaded: not timed
                n, t0 = 0, time.perf_counter()
                for b in it:
                    n += int(b["agent_mask"].shape[0])
                rates[w] = n / max(time.perf_counter() - t0, 1e-9) if n else float("nan")
                del it, loader
        note = (
            f"`riskmm.data.synth.generate_dataset`: 2 scenes of 6 s, 16-beam LiDARs "
            f"(written in {t_gen:.1f} s), {len(ds)} train samples, batch 2, one pass after the "
            "first batch"
        )
        return rates, note
    except Exception as e:  # noqa: BLE001 - a benchmark side measurement: report, not fail
        return {}, f"skipped ({type(e).__name__}: {e})"


def mpc_problems(b: int, t: int, device: torch.device, seed: int = 0):
    """Shaped like the model's (as benches/mpc.py): x0 = [0, v0, 0, 0], diagonal Q ⪰ 0, R ≻ 0,
    v_ref = v0, float32, on ``device``; the incoming gradients of a fixed linear loss."""
    gen = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, generator=gen)  # noqa: E731
    v0 = 2 + 10 * rand(b)
    z = torch.zeros(b)
    x0 = torch.stack([z, v0, z, z], 1)
    q = torch.diag_embed(0.01 + rand(b, t, 4))
    r = torch.diag_embed(0.1 + rand(b, t, 2))
    g, h = 4 * rand(b, t, 4) - 2, 4 * rand(b, t, 2) - 2
    v = v0[:, None].expand(b, t).contiguous()
    wb = 2.5 + rand(b)
    w = (rand(b, t, 4) - 0.5, rand(b, t, 2) - 0.5)
    prob = [a.to(device) for a in (x0, q, r, g, h, v, wb)]
    cases = {
        "no bounds": {},
        # The planner's call: v_max = 80 mph, which these problems never reach.
        "planner bounds (v_max = 80 mph, inactive)": {"v_max": 80 * MPH},
        "binding bounds": dict(v_max=prob[0][:, 1] + 0.5, u_min=[-1.0, -0.3], u_max=[0.6, 0.3]),
    }
    return prob, [a.to(device) for a in w], cases


def mpc_compare(device: torch.device, repeat: int = 20) -> list[tuple[str, float, float, float]]:
    """Per case: (case, twin ms, Rust ms, max rel diff) for one forward + backward call at
    B = 100, T = 7 on ``device``: ``backend="torch"`` (the twin on the device) against
    ``backend="rust"`` (on CUDA the round trip through the host), wall time with the device
    synchronised after each call; median of ``repeat`` after two warm-up calls."""
    prob, w, cases = mpc_problems(MPC_B, MPC_T, device)
    leaves = [a.detach().clone().requires_grad_() for a in prob]

    def call(backend, kw):
        for a in leaves:
            a.grad = None
        x, u = mpc_solve(*leaves, dt=0.5, backend=backend, **kw)
        ((x * w[0]).sum() + (u * w[1]).sum()).backward()
        return [x.detach(), u.detach(), *(a.grad for a in leaves)]

    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    rows = []
    for case, kw in cases.items():
        res = {}
        for backend in ("torch", "rust"):
            for _ in range(2):
                out = call(backend, kw)
            sync()
            times = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                call(backend, kw)
                sync()
                times.append(1e3 * (time.perf_counter() - t0))
            res[backend] = (statistics.median(times), out)
        diff = max(
            float((a - c).abs().max() / c.abs().max().clamp(min=1e-30))
            for a, c in zip(res["torch"][1], res["rust"][1], strict=True)
        )
        rows.append((case, res["torch"][0], res["rust"][0], diff))
        print(
            f"MPC B={MPC_B} T={MPC_T} {case}: twin {res['torch'][0]:.2f} ms, "
            f"rust{' round trip' if device.type == 'cuda' else ''} {res['rust'][0]:.2f} ms, "
            f"max rel diff {diff:.1e}",
            file=sys.stderr,
        )
    return rows


def verdict(rows) -> str:
    """What the MPC measurement says about ``AUTO_DEVICE_BACKEND`` (decided on the planner's
    own call, the "planner bounds" case)."""
    case, twin, rust, _ = next(r for r in rows if r[0].startswith("planner"))
    faster = "rust" if rust <= twin else "torch"
    ok = "confirms" if faster == AUTO_DEVICE_BACKEND else "CONTRADICTS"
    return (
        f"On the planner's call ({case}) the {'round trip' if faster == 'rust' else 'twin'} is "
        f"faster ({min(twin, rust):.2f} ms against {max(twin, rust):.2f} ms): this {ok} "
        f"`riskmm.ops.mpc.AUTO_DEVICE_BACKEND = {AUTO_DEVICE_BACKEND!r}`"
        + ("." if ok == "confirms" else f"; set it to {faster!r} (ops/mpc/solve.py).")
    )


def report(device, res, rates, loader_note, mpc_rows, args) -> str:
    cuda = device.type == "cuda"
    name = torch.cuda.get_device_name(device) if cuda else "CPU (dry run)"
    on = "the GPU" if cuda else "the CPU"
    med = res["median_ms"]
    lines = [
        "## gpu: paper model, one stage-2 optimiser step on a GPU; the MPC both ways",
        "",
        f"Command: `PYTHONPATH=python python benches/gpu.py` ({args.steps} steps after "
        f"{args.warmup} warm-up). Device: {name}; host: {machine()}.",
        "",
        f"Batch: `toy_batch` of 2 samples (4 and 3 agents), {res['clouds']} clouds, "
        f"{res['points'] / 1e6:.2f} M points (~{args.points // 1000}k ground points per cloud "
        f"plus box points), {res['vehicles']} planned vehicles; `{res['config']}` config, "
        f"{res['params'] / 1e6:.2f} M parameters. Stage times: "
        f"{'CUDA events' if cuda else 'perf_counter'} in module hooks, ms, "
        "median per column over the steps (so the columns need not add up to the step); "
        "`data` = the host→device copy of the batch; `fusion` = temporal fusion + compression + "
        "warp + fusion; `heads` = detection, prediction, occupancy, flow; `MPC` = the planner "
        f"(`mpc_solve`, backend `auto` = {AUTO_DEVICE_BACKEND!r} on CUDA); `loss` excludes "
        "`targets`.",
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
        "| " + " | ".join(f"{med[k]:.1f}" if k in med else "—" for k in COLUMNS) + " |",
        "",
    ]
    peak = res["peak_bytes"]
    lines.append(
        "Peak memory (`torch.cuda.max_memory_allocated`, the timed steps): "
        + (f"{peak / 2**30:.2f} GiB." if peak is not None else "n/a.")
    )
    if res["syncs"] is not None:
        sites = ", ".join(f"`{s}` ×{n}" for s, n in res["sync_sites"])
        lines.append(
            f"Host synchronisations per step (`torch.cuda.set_sync_debug_mode('warn')`): "
            f"{res['syncs']}; most frequent call sites: {sites or 'none'}."
        )
    if rates:
        r = ", ".join(f"{w} worker(s): {v:.1f} samples/s" for w, v in rates.items())
        lines.append(f"Loader (`make_loader`, {res['config']} samples): {r} ({loader_note}).")
    else:
        lines.append(f"Loader: {loader_note}.")
    lines += [
        "",
        f"MPC at the planner's size, B = {MPC_B}, T = {MPC_T}, float32, one forward + backward "
        "(gradients for all seven inputs), wall ms with the device synchronised, median of 20: "
        f'`backend="torch"` (the twin on {on}) against `backend="rust"` (on CUDA the round '
        "trip: inputs to the host in one copy, Rust solve, X and U back; the backward likewise).",
        "",
        f"| problems | twin on {on} | {'Rust round trip' if cuda else 'Rust'} | twin / Rust "
        "| rel diff |",
        "|---|---|---|---|---|",
    ]
    for case, twin, rust, diff in mpc_rows:
        lines.append(f"| {case} | {twin:.2f} | {rust:.2f} | {twin / rust:.1f}× | {diff:.0e} |")
    dry = "" if cuda else " (CPU dry run: not a GPU measurement)"
    lines += ["", verdict(mpc_rows) + dry]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--device",
        choices=("cuda", "cpu"),
        default="cuda",
        help="cpu: dry run of the same code with the demo config and a small batch (no write)",
    )
    ap.add_argument("--points", type=int, default=None, help="ground points per cloud")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        print("benches/gpu.py: no GPU is available (torch.cuda.is_available() is False); nothing")
        print("measured, nothing written. `--device cpu` dry-runs the same code on the CPU.")
        return 0
    device = torch.device(args.device)
    dry = device.type == "cpu"
    cfg_name = "demo" if dry else "paper"
    if args.points is None:
        args.points = 2000 if dry else 100_000
    t0 = time.perf_counter()
    res = model_step(cfg_name, device, args.points, args.steps, args.warmup)
    print(f"model step: {res['median_ms']} (in {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    rates, loader_note = loader_rate(cfg_name, (0, 2) if dry else (0, 4))
    print(f"loader: {rates} ({loader_note})", file=sys.stderr)
    mpc_rows = mpc_compare(device)
    body = report(device, res, rates, loader_note, mpc_rows, args)
    print(body)
    print(f"total {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if dry:
        print("(--device cpu is a dry run: RESULTS.md not written)", file=sys.stderr)
    elif not args.no_write:
        write_section("gpu", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
