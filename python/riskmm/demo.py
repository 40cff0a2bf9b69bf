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
    from riskmm.engine import (
        METRICS,
        SampleSource,
        evaluate,
        load_split,
        setup_distributed,
        sweep,
        train,
    )
    from riskmm.errors import DataError
    from riskmm.models import build_model
    from riskmm.report.demo_report import ordering as expected_ordering
    from riskmm.report.demo_report import report_md
    from riskmm.report.figures import loss_figure, plot_sweep, render
    from riskmm.report.tables import json_safe, markdown_table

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
    loss_figure(runs, figures / "losses.png")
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

    ordering = expected_ordering(rows)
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
    (out / "report.md").write_text(report_md(report, METRICS, markdown_table))
    say(f"done in {timing['total']:.0f} s: {out / 'report.md'}")
    return report


from riskmm.cli.demo import add_parser, run_cli  # noqa: E402  (the command, re-exported)

__all__ = ["FULL", "QUICK", "add_parser", "run_cli", "run_demo"]
