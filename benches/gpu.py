"""GPU benchmark: the training loop's own ``train_step`` of the ``paper`` model on a CUDA device
under fp32 / bf16 / fp16 at batch 2 and 8 on clouds of real size, split by stage, with peak
memory and host synchronisations per step; the sample loader's rate with 8 workers and pinned
memory over 30+ batches of a synthetic set with real-size LiDARs; and the planner's MPC both
ways (the torch twin on the GPU against the round trip through the Rust solver on the host) at
20 / 50 / 100 vehicles, T = 7, to settle ``mpc_solve``'s ``backend="auto"``
(``riskmm.ops.mpc.AUTO_DEVICE_BACKEND``).

    PYTHONPATH=python python benches/gpu.py                 # writes the "gpu" section
    PYTHONPATH=python python benches/gpu.py --no-write      # prints the markdown only
    PYTHONPATH=python python benches/gpu.py --device cpu    # dry run: demo config, tiny sizes

Without CUDA (and without ``--device cpu``) it prints that no GPU is available and exits 0. The
``--device cpu`` dry run runs the same code on the CPU with the ``demo`` config, small clouds,
fp32 / bf16 at batch 1 and 2, 2 workers over a few batches and the MPC at 20 / 50 (to prove the
script works where there is no GPU); it never writes RESULTS.md.

The step: ``riskmm.engine.loop.train_step`` itself (autocast for the precision, the loss,
backward, the gradient clip, the fp16 loss scaler, AdamW fused on CUDA, the step's one host
read) on a ``TrainState`` built as the loop builds it; the batch (``riskmm.data.toy_batch``: 4
agents × ``data.history`` frames, ~``--points`` points per cloud, LiDAR-like: 64 beams × 2048
azimuths is ~130k) is built on the host and copied to the device each step (``data``). Stage
times come from ``torch.cuda.Event`` pairs recorded in module forward hooks (on the CPU:
``time.perf_counter``); medians over ``--steps`` steps after ``--warmup``. Groups: ``pillars``;
``backbone``; ``fusion`` = temporal fusion + compression + warp + multi-agent fusion; ``map``;
``heads`` = detection, prediction, occupancy and flow heads; ``risk + cost``; ``MPC`` (the
planner module); ``targets`` (``detection_head.targets``, inside the loss); ``step`` = the whole
``train_step``. Host syncs: one more step under ``torch.cuda.set_sync_debug_mode("warn")``,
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
COLUMNS = ("data", *(g[0] for g in GROUPS), "targets", "step")
MPC_SIZES, MPC_T, MPH = (20, 50, 100), 7, 0.44704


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
        self.clock, self.model = clock, model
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
        for name in ("data", "targets", "step"):
            out[name] = self.span(name, name)
        for name, first, last in GROUPS:
            out[name] = self.span(first, last)
        return {k: v for k, v in out.items() if v is not None}


def make_batch(cfg, points: int, batch_size: int) -> dict:
    # ~points per cloud: `points` on the ground, 15 % more on 8 boxes (LiDAR-like).
    return toy_batch(
        cfg.data,
        batch_size=batch_size,
        agents=4,
        boxes=8,
        points_per_box=max(1, int(points * 0.15 / 8)),
        ground_points=points,
    )


def train_step_fn(cfg, device, host_batch, marks: StageMarks):
    """The loop's ``train_step`` on a state built as ``riskmm.engine.loop`` builds it."""
    from riskmm.engine.distributed import Dist
    from riskmm.engine.loop import TrainState, train_step
    from riskmm.engine.precision import GradScalerLike

    model = marks.model
    params = [p for p in model.parameters() if p.requires_grad]
    fused = True if device.type == "cuda" else None
    opt = torch.optim.AdamW(
        params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay, fused=fused
    )
    state = TrainState(
        model=model,
        optimizer=opt,
        plan=[(2, 10**9)],
        params=params,
        scaler=GradScalerLike(cfg.train.precision, device),
    )
    dist = Dist(device=device)
    model.train()

    def step():
        marks.add("step:start")
        marks.add("data:start")
        batch = to_device(host_batch, device)
        marks.add("data:end")
        train_step(state, batch, 2, cfg, dist, False)
        state.step += 1
        marks.add("step:end")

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


def model_step(
    cfg_name: str,
    device: torch.device,
    points: int,
    steps: int,
    warmup: int,
    precision: str,
    batch_size: int,
) -> dict:
    from riskmm.engine.precision import enable_tf32, restore_tf32

    torch.manual_seed(0)
    cfg = load_config(cfg_name, [f"train.precision={precision}"])
    host_batch = make_batch(cfg, points, batch_size)
    if device.type == "cuda":
        host_batch = {k: v.pin_memory() if torch.is_tensor(v) else v for k, v in host_batch.items()}
    n_clouds = int(host_batch["agent_hist_valid"][host_batch["agent_mask"]].sum())
    model = build_model(cfg).to(device)
    clock = Clock(device)
    marks = StageMarks(model, clock)
    tf32 = enable_tf32(cfg.train.tf32, device)
    try:
        step = train_step_fn(cfg, device, host_batch, marks)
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
        n_syncs, sync_sites = count_syncs(step, device)
    finally:
        restore_tf32(tf32)
    med = {k: statistics.median(r[k] for r in rows if k in r) for k in COLUMNS if k in rows[0]}
    return {
        "config": cfg_name,
        "precision": precision,
        "batch": batch_size,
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


def loader_rate(
    cfg_name: str, workers: int, beams: int, azimuths: int, scenes: int, batches: int
) -> tuple[float | None, str]:
    """Samples/s of ``make_loader`` (``workers`` workers, pinned memory, persistent workers)
    over ``batches`` batches of 2 (passes repeated as needed) of a synthetic set with real-size
    LiDARs (``beams`` × ``azimuths``, 4 agents), after the first batch; ``(None, note)`` if it
    cannot be made."""
    try:
        from riskmm.data import V2XSampleDataset
        from riskmm.data.synth import SynthConfig, generate_dataset

        syn = SynthConfig(duration_s=8.0, warmup_s=2.0, split=(1.0, 0.0, 0.0))
        syn = replace(
            syn,
            cav_lidar=replace(syn.cav_lidar, beams=beams, azimuths=azimuths),
            infra_lidar=replace(syn.infra_lidar, beams=beams, azimuths=azimuths),
        )
        cfg = load_config(cfg_name)
        with tempfile.TemporaryDirectory(prefix="riskmm_bench_gpu_") as tmp:
            t0 = time.perf_counter()
            generate_dataset(tmp, scenes, 0, config=syn, progress=False, overwrite=True)
            t_gen = time.perf_counter() - t0
            ds = V2XSampleDataset(tmp, "train", cfg.data, progress=False)
            if len(ds) == 0:
                return None, "the synthetic set has no samples for this config; skipped"
            loader = make_loader(
                ds, batch_size=2, num_workers=workers, pin_memory=torch.cuda.is_available()
            )
            it = iter(loader)
            next(it)  # workers started, map loaded: not timed
            n, seen, t0 = 0, 0, time.perf_counter()
            while seen < batches:
                for b in it:
                    n += int(b["agent_mask"].shape[0])
                    seen += 1
                    if seen >= batches:
                        break
                it = iter(loader)
            rate = n / max(time.perf_counter() - t0, 1e-9)
            pts = len(ds[0]["points"])
        note = (
            f"`riskmm.data.synth.generate_dataset`: {scenes} scenes of 8 s, {beams} beams × "
            f"{azimuths} azimuths (written in {t_gen:.0f} s; {pts / 1e3:.0f}k points in a sample "
            f"after the crop), {len(ds)} train samples, batch 2, {workers} workers, pinned "
            f"memory, {batches} batches after the first"
        )
        return rate, note
    except Exception as e:  # noqa: BLE001 - a benchmark side measurement: report, not fail
        return None, f"skipped ({type(e).__name__}: {e})"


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


def mpc_compare(
    device: torch.device, b: int, repeat: int = 20
) -> list[tuple[str, float, float, float]]:
    """Per case: (case, twin ms, Rust ms, max rel diff) for one forward + backward call of ``b``
    problems, T = 7, on ``device``: ``backend="torch"`` (the twin on the device) against
    ``backend="rust"`` (on CUDA the round trip through the host), wall time with the device
    synchronised after each call; median of ``repeat`` after two warm-up calls."""
    prob, w, cases = mpc_problems(b, MPC_T, device)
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
        rows.append((f"B = {b}, {case}", res["torch"][0], res["rust"][0], diff))
        print(
            f"MPC B={b} T={MPC_T} {case}: twin {res['torch'][0]:.2f} ms, "
            f"rust{' round trip' if device.type == 'cuda' else ''} {res['rust'][0]:.2f} ms, "
            f"max rel diff {diff:.1e}",
            file=sys.stderr,
        )
    return rows


def verdict(rows) -> str:
    """What the MPC measurement says about ``AUTO_DEVICE_BACKEND`` (decided on the planner's
    own call, the "planner bounds" case, at the largest size measured)."""
    planner = [r for r in rows if "planner" in r[0]]
    case, twin, rust, _ = planner[-1]
    faster = "rust" if rust <= twin else "torch"
    ok = "confirms" if faster == AUTO_DEVICE_BACKEND else "CONTRADICTS"
    return (
        f"On the planner's call ({case}) the {'round trip' if faster == 'rust' else 'twin'} is "
        f"faster ({min(twin, rust):.2f} ms against {max(twin, rust):.2f} ms): this {ok} "
        f"`riskmm.ops.mpc.AUTO_DEVICE_BACKEND = {AUTO_DEVICE_BACKEND!r}`"
        + ("." if ok == "confirms" else f"; set it to {faster!r} (ops/mpc/solve.py).")
    )


def report(device, steps_res, rate, loader_note, mpc_rows, args) -> str:
    cuda = device.type == "cuda"
    name = torch.cuda.get_device_name(device) if cuda else "CPU (dry run)"
    on = "the GPU" if cuda else "the CPU"
    r0 = steps_res[0]
    lines = [
        "## gpu: the loop's train_step of the paper model on a GPU, the loader, the MPC both ways",
        "",
        f"Command: `PYTHONPATH=python python benches/gpu.py{' --device cpu' if not cuda else ''}`"
        f" ({args.steps} steps after {args.warmup} warm-up). Device: {name}; host: {machine()}.",
        "",
        f"`riskmm.engine.loop.train_step` (stage 2, perception not frozen) of the "
        f"`{r0['config']}` config ({r0['params'] / 1e6:.2f} M parameters) on `toy_batch` "
        f"batches of 4 agents × every history frame, ~{max(args.points // 1000, 1)}k points per "
        f"cloud{' (the size of a 64-beam × 2048-azimuth sweep)' if cuda else ''}, built on the "
        "host and copied each step "
        f"(`data`, pinned memory). Stage times: {'CUDA events' if cuda else 'perf_counter'} in "
        "module hooks, ms, medians (the columns need not add up to the step); `step` is the "
        "whole train_step including backward, clip, scaler and AdamW (fused on CUDA). "
        f"`MPC` = the planner (`mpc_solve`, backend `auto` = {AUTO_DEVICE_BACKEND!r} on CUDA).",
        "",
        "| precision | batch | points | " + " | ".join(COLUMNS) + " | peak GiB | syncs |",
        "|" + "---|" * (len(COLUMNS) + 5),
    ]
    for r in steps_res:
        med = r["median_ms"]
        peak = f"{r['peak_bytes'] / 2**30:.2f}" if r["peak_bytes"] is not None else "–"
        syncs = "–" if r["syncs"] is None else str(r["syncs"])
        cells = " | ".join(f"{med[k]:.1f}" if k in med else "—" for k in COLUMNS)
        lines.append(
            f"| {r['precision']} | {r['batch']} | {r['points'] / 1e6:.2f} M | {cells} | {peak} "
            f"| {syncs} |"
        )
    sites = [r for r in steps_res if r["syncs"] is not None]
    if sites:
        top = ", ".join(f"`{s}` ×{n}" for s, n in sites[0]["sync_sites"])
        lines += [
            "",
            f"Most frequent sync sites ({sites[0]['precision']}, batch "
            f"{sites[0]['batch']}): {top or 'none'}.",
        ]
    lines += [
        "",
        "Loader: "
        + (f"{rate:.1f} samples/s ({loader_note})." if rate is not None else f"{loader_note}."),
        "",
        f"MPC, T = {MPC_T}, float32, one forward + backward (gradients for all seven inputs), "
        f'wall ms with the device synchronised, median of 20: `backend="torch"` (the twin on '
        f'{on}) against `backend="rust"` (on CUDA the round trip: inputs to the host in one '
        "copy, Rust solve, X and U back; the backward likewise).",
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
        help="cpu: dry run of the same code with the demo config and small sizes (no write)",
    )
    ap.add_argument("--points", type=int, default=None, help="points per cloud")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--out-md", default=None, help="also write the markdown to this file")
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
        args.points = 1500 if dry else 120_000
    t0 = time.perf_counter()
    grid = (
        [("fp32", 1), ("bf16", 2)]
        if dry
        else [(p, b) for p in ("fp32", "bf16", "fp16") for b in (2, 8)]
    )
    steps_res = []
    for precision, b in grid:
        r = model_step(cfg_name, device, args.points, args.steps, args.warmup, precision, b)
        steps_res.append(r)
        print(f"train_step {precision} batch {b}: {r['median_ms']}", file=sys.stderr)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    loader = (2, 8, 512, 2, 6) if dry else (8, 64, 2048, 4, 30)
    rate, loader_note = loader_rate(cfg_name, *loader)
    print(f"loader: {rate} ({loader_note})", file=sys.stderr)
    mpc_rows = []
    for b in MPC_SIZES[:2] if dry else MPC_SIZES:
        mpc_rows += mpc_compare(device, b)
    body = report(device, steps_res, rate, loader_note, mpc_rows, args)
    print(body)
    print(f"total {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if args.out_md:
        Path(args.out_md).write_text(body + "\n")
    if dry:
        print("(--device cpu is a dry run: RESULTS.md not written)", file=sys.stderr)
    elif not args.no_write:
        write_section("gpu", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
