"""``riskmm demo``: the whole study on synthetic scenes, one command (README's first command).

1. Synthesise a V2X set under ``DIR/data`` (small LiDARs, 16 beams × 512 azimuths, for speed),
   or reuse it: ``DIR/data/.riskmm_demo.json`` records the synth options, and a set with the same
   options is kept between runs.
2. Build every train and test sample once, in memory (shared by the three models).
3. Train ``riskmm`` (stage 1 then stage 2, the shipped ``demo`` config), ``ego_only``
   (``model.fusion = none``: the ego's LiDAR alone; both stages) and ``cnn_planner``
   (``model.planner = cnn``: no risk map, no MPC) with the same steps and data order, under
   ``DIR/runs/<name>``. The CNN planner's stage 1 would train the same perception on the same
   objective as riskmm's, so it starts stage 2 from riskmm's ``stage1.pt`` instead (the
   comparison then isolates the planner, and the demo saves a stage).
4. Evaluate all on the held-out ``test`` split, with the constant-velocity and GT-trajectory
   references (:mod:`riskmm.evaluate`), and the robustness sweep of ``riskmm`` and ``ego_only``.
5. Write ``DIR/report.md`` (the table, the figures inline, how to read each), ``DIR/report.json``
   = ``{"rows": {name: {metric: value}}, "ordering": ..., "timing_s": ..., "settings": ...}``
   and ``DIR/figures/*.png``.

``--quick`` (for CI, ≤ 3 minutes on 2 cores) uses fewer, shorter scenes, a handful of steps and a
one-point sweep; its numbers only show that everything runs. The report states whether the
expected ordering (riskmm beats ego_only on AP@0.5 and EPA; riskmm's ADE beats cnn_planner and
constant velocity) held in this run; rows are never dropped.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from riskmm.config import Config, load_config

MARKER = ".riskmm_demo.json"
VARIANTS = {
    "riskmm": [],
    "ego_only": ["model.fusion=none"],
    "cnn_planner": ["model.planner=cnn"],
}


@dataclass(frozen=True)
class DemoSettings:
    """Sizes of one demo run (full or quick)."""

    scenes: int
    duration_s: float
    warmup_s: float
    beams: int
    azimuths: int
    split: tuple[float, float, float]
    overrides: tuple[str, ...]  # config overrides for all three models
    sweep: dict  # data key -> values
    sweep_models: tuple[str, ...]
    viz_samples: int
    eval_samples: int | None  # test samples evaluated (evenly spaced); None = all


FULL = DemoSettings(
    # 10 scenes (7 for training) overfit: riskmm's planner beat constant velocity on the train
    # split (ADE 1.18 vs 1.99 m) but not on the test split (3.05 vs 2.59 m). More scenes cost
    # little here (synthesis ~2.5 s and sample building ~0.6 s per scene; the steps are fixed).
    scenes=30,
    duration_s=10.0,
    warmup_s=5.0,
    beams=16,
    azimuths=512,
    split=(0.7, 0.0, 0.3),
    # Steps: with the prediction loss as a distance (m), 300 stage-1 steps of batch 2 took 394 s
    # here (1.3 s a step, machine loaded by other jobs; ~0.6-0.8 s quiet) and reached AP@0.5 0.12 /
    # AP@0.3 0.25 on the test split; 120 + 120 steps of batch 1 under the old squared prediction
    # loss had left AP at 0. 300 + 200 steps per model is what ~20 minutes allow on a quiet
    # 2-core machine (cnn_planner reuses riskmm's stage 1); a loaded one takes longer.
    overrides=(
        "train.steps_stage1=300",
        "train.steps_stage2=200",
        "train.batch_size=2",
        "train.checkpoint_every=100",
    ),
    sweep={"pos_noise_std": (1.0,), "heading_noise_std": (1.0,), "delay_ms": (500.0,)},
    sweep_models=("riskmm",),
    viz_samples=2,
    # The whole test split (126 samples from 9 scenes): 24 evenly spaced samples cost ~2 minutes
    # less but left AP differences of a few hundredths between the rows inside the noise.
    eval_samples=None,
)
QUICK = DemoSettings(
    scenes=3,
    duration_s=6.0,
    warmup_s=3.0,
    beams=16,
    azimuths=512,
    split=(0.67, 0.0, 0.33),
    overrides=(
        "train.steps_stage1=2",
        "train.steps_stage2=2",
        "train.batch_size=1",
        "train.checkpoint_every=100",
    ),
    sweep={"pos_noise_std": (1.0,), "heading_noise_std": (1.0,), "delay_ms": (500.0,)},
    sweep_models=("riskmm",),
    viz_samples=1,
    eval_samples=3,
)


def synth_options(s: DemoSettings, seed: int) -> dict:
    import riskmm

    return {
        "riskmm": riskmm.__version__,  # a new version may write another format
        "scenes": s.scenes,
        "seed": seed,
        "duration_s": s.duration_s,
        "warmup_s": s.warmup_s,
        "beams": s.beams,
        "azimuths": s.azimuths,
        "split": list(s.split),
    }


def ensure_data(
    root: Path, s: DemoSettings, seed: int, progress: bool, force: bool = False
) -> bool:
    """Synthesises the set under ``root`` unless the marker shows the same options (or
    ``force``); returns whether it was (re)generated."""
    from dataclasses import replace

    from riskmm.data.synth import SynthConfig, generate_dataset

    opts = synth_options(s, seed)
    marker = root / MARKER
    if marker.is_file() and not force:
        try:
            if json.loads(marker.read_text()) == opts:
                return False
        except json.JSONDecodeError:
            pass
    if root.exists():
        shutil.rmtree(root)  # ours (DIR/data is the demo's own cache folder)
    cfg = SynthConfig(duration_s=s.duration_s, warmup_s=s.warmup_s, split=s.split)
    cfg = replace(
        cfg,
        cav_lidar=replace(cfg.cav_lidar, beams=s.beams, azimuths=s.azimuths),
        infra_lidar=replace(cfg.infra_lidar, beams=s.beams, azimuths=s.azimuths),
    )
    generate_dataset(root, s.scenes, seed, config=cfg, progress=progress)
    marker.write_text(json.dumps(opts))
    return True


def _loss_figure(runs: dict[str, Path], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3))
    for name, run in runs.items():
        recs = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines() if ln]
        for ax, stage in zip(axes, (1, 2), strict=True):
            r = [x for x in recs if x["stage"] == stage]
            if r:
                ax.plot([x["step"] for x in r], [x["loss"] for x in r], label=name, lw=1)
    for ax, stage in zip(axes, (1, 2), strict=True):
        ax.set_title(f"stage {stage}: total training loss", fontsize=9)
        ax.set_xlabel("optimiser step", fontsize=8)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _ordering(rows: dict) -> dict:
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


def run_demo(
    out: str | os.PathLike = "runs/demo",
    *,
    quick: bool = False,
    seed: int = 0,
    overrides: tuple[str, ...] = (),
    progress: bool = True,
    model_factory=None,
) -> dict:
    """Runs the demo (module docstring); returns the report dict (also written)."""
    import torch
    from torch.utils.data import Subset

    from riskmm.data import V2XSampleDataset
    from riskmm.data.vector_map import DataError
    from riskmm.evaluate import METRICS, evaluate, json_safe, markdown_table, plot_sweep, sweep
    from riskmm.train import SampleSource, build_model, load_split, setup_distributed, train
    from riskmm.viz import render

    model_factory = model_factory or build_model
    dist = setup_distributed()  # one process; the GPU when there is one, else the CPU
    s = QUICK if quick else FULL
    out = Path(out)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    timing: dict[str, float] = {}
    t_all = time.perf_counter()

    def say(msg: str) -> None:
        if progress:
            print(f"[demo] {msg}", file=sys.stderr, flush=True)

    t = time.perf_counter()
    made = ensure_data(out / "data", s, seed, progress)
    timing["synth"] = time.perf_counter() - t
    say(("synthesised" if made else "reusing") + f" {s.scenes} scenes under {out / 'data'}")

    base = load_config("demo", [*s.overrides, f"train.seed={seed}", *overrides])
    torch.set_num_threads(base.train.num_threads or max(1, min(2, os.cpu_count() or 1)))
    t = time.perf_counter()
    try:
        train_src = load_split(out / "data", "train", base, progress=progress)
    except DataError as e:  # a cached set this riskmm cannot read: synthesise it again
        say(f"cached set unreadable ({str(e)[:80]}...): synthesising again")
        ensure_data(out / "data", s, seed, progress, force=True)
        train_src = load_split(out / "data", "train", base, progress=progress)
    test_ds = V2XSampleDataset(out / "data", "test", base.data)
    keep = list(range(len(test_ds)))
    if s.eval_samples is not None and len(keep) > s.eval_samples:
        keep = np.linspace(0, len(keep) - 1, s.eval_samples).round().astype(int).tolist()
    test_src = SampleSource(Subset(test_ds, keep), in_memory=True)
    timing["samples"] = time.perf_counter() - t
    say(f"{len(train_src)} train and {len(test_src)} test samples in memory")

    rows: dict[str, dict] = {}
    models, runs, results = {}, {}, {}
    for name, extra in VARIANTS.items():
        cfg = load_config("demo", [*s.overrides, f"train.seed={seed}", *overrides, *extra])
        run = out / "runs" / name
        if run.exists():
            shutil.rmtree(run)
        init = None
        if name == "cnn_planner":
            # Same perception and stage-1 objective as riskmm: start stage 2 from its stage 1.
            cfg = load_config(
                "demo",
                [*s.overrides, f"train.seed={seed}", *overrides, *extra, "train.steps_stage1=0"],
            )
            init = torch.load(runs["riskmm"] / "checkpoints" / "stage1.pt", weights_only=True)
            init = init["model"]
        say(f"training {name} ({cfg.train.steps_stage1} + {cfg.train.steps_stage2} steps)")
        t = time.perf_counter()
        res = train(
            cfg,
            run,
            data=train_src,
            dist=dist,
            model_factory=model_factory,
            progress=progress,
            init_state=init,
        )
        timing[f"train_{name}"] = time.perf_counter() - t
        t = time.perf_counter()
        r = evaluate(
            res.model, test_src, cfg, device=dist.device, progress=progress, desc=f"eval {name}"
        )
        timing[f"eval_{name}"] = time.perf_counter() - t
        rows[name] = r["metrics"]
        results[name] = r
        models[name], runs[name] = res.model, run
    rows["constant_velocity"] = results["riskmm"]["references"]["constant_velocity"]
    rows["gt_trajectory"] = results["riskmm"]["references"]["gt_trajectory"]

    # Figures: losses, Fig. 3 / Fig. 4 for a few test samples, robustness curves.
    figs: dict[str, str] = {}
    _loss_figure(runs, figures / "losses.png")
    figs["losses"] = "figures/losses.png"
    n_viz = min(s.viz_samples, len(test_src))
    picks = np.linspace(0, len(test_src) - 1, n_viz).round().astype(int).tolist()
    viz_paths = render(models["riskmm"], [test_src.batch([i]) for i in picks], base, figures)
    figs["fig3"] = [os.path.relpath(p, out) for p in viz_paths if "fig3_" in os.path.basename(p)]
    figs["fig4"] = [os.path.relpath(p, out) for p in viz_paths if "fig4_" in os.path.basename(p)]
    t = time.perf_counter()

    def make_source(c: Config) -> SampleSource:
        return SampleSource(
            Subset(V2XSampleDataset(out / "data", "test", c.data), keep), in_memory=False
        )

    sw = sweep(
        {k: models[k] for k in s.sweep_models}, make_source, base, grid=s.sweep, device=dist.device
    )
    timing["sweep"] = time.perf_counter() - t
    # ego_only reads the ego alone, whose pose is never perturbed: its clean row is its curve.
    plot_sweep(sw, figures / "robustness.png", references={"ego_only": rows["ego_only"]})
    figs["robustness"] = "figures/robustness.png"
    timing["total"] = time.perf_counter() - t_all

    ordering = _ordering(rows)
    report = {
        "rows": rows,
        "ordering": ordering,
        "timing_s": timing,
        "figures": figs,
        "sweep": sw,
        "settings": {
            "quick": quick,
            "synth": synth_options(s, seed),
            "overrides": [*s.overrides, *overrides],
            "steps": [base.train.steps_stage1, base.train.steps_stage2],
            "train_samples": len(train_src),
            "test_samples": len(test_src),
        },
    }
    (out / "report.json").write_text(json.dumps(json_safe(report), indent=2))
    (out / "report.md").write_text(_report_md(report, METRICS, markdown_table))
    say(f"done in {timing['total']:.0f} s: {out / 'report.md'}")
    return report


def _report_md(rep: dict, metrics, markdown_table) -> str:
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


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="synthesise scenes, train riskmm and two baselines, evaluate, write a report",
        description="Synthesises a V2X set (cached under DIR/data), trains riskmm, ego_only and "
        "cnn_planner, evaluates them with the constant-velocity and GT-trajectory references on "
        "the test split and writes DIR/report.md, DIR/report.json and DIR/figures/. About 20 "
        "minutes on 2 CPU cores; --quick about 3.",
    )
    p.add_argument("--out", default="runs/demo", metavar="DIR")
    p.add_argument("--quick", action="store_true", help="a small CI-sized run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override for all three models (repeatable)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=run_cli)


def run_cli(args, model_factory=None) -> int:
    try:
        load_config("demo", args.set)
    except ValueError as e:
        print(f"riskmm demo: error: {e}", file=sys.stderr)
        return 2
    rep = run_demo(
        args.out,
        quick=args.quick,
        seed=args.seed,
        overrides=tuple(args.set),
        progress=not args.no_progress,
        model_factory=model_factory,
    )
    from riskmm.evaluate import METRICS, markdown_table

    print(markdown_table(rep["rows"], METRICS))
    print(f"\nreport: {Path(args.out) / 'report.md'}")
    return 0


__all__ = ["FULL", "QUICK", "run_demo"]
