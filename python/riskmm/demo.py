"""``riskmm demo``: the whole study on synthetic scenes, one command (README's first command).

1. Synthesise a V2X set under ``DIR/data`` (small LiDARs, 16 beams × 512 azimuths, for speed;
   the test scenes also with their raw 10 Hz frames, so communication delay is real), or reuse
   it: ``DIR/data/.riskmm_demo.json`` records the synth options, and a set with the same options
   is kept between runs.
2. Build every train and test sample once, in memory (shared by all models).
3. Train, under ``DIR/runs/<name>`` (the shipped ``demo`` config; what it turns on is listed in
   the report):

   * ``riskmm``: stage 1 (scenario awareness), then stage 2 with that perception frozen
     (``train.freeze_perception``; F_p of every sample computed once);
   * ``ego_only`` (``model.fusion = none``: the ego's LiDAR alone): both stages likewise;
   * ``riskmm_star`` (RiskMM* of Table I: the collision penalty on), ``cnn_planner`` (Table II:
     direct regression of the plan from F_p, no risk map, no MPC) and ``cnn_residual`` (a CNN
     correcting the constant-velocity rollout, a stronger extra baseline): stage 2 only, on
     riskmm's frozen ``stage1.pt`` perception, so the planners are compared on one perception
     as in the paper's Table II; the planner rows also train with ``planner_seeds`` further
     seeds (the table's row is the first seed, the others are listed).
4. Evaluate all on the held-out ``test`` split with 95 % bootstrap intervals over the test
   scenes (:mod:`riskmm.engine.evaluation`), the constant-velocity and GT-trajectory references,
   riskmm with its risk map replaced by a uniform one (does the plan depend on the map?), and the
   robustness sweep (paper Fig. 5) of riskmm and ego_only.
5. Decide each expected ordering by a paired bootstrap of the difference (the same resampled
   scenes for both rows; :mod:`riskmm.report.demo_report`): "held" only when its interval
   excludes 0, else "not shown" with the numbers.
6. Write ``DIR/report.md``, ``DIR/report.json`` (``rows``, ``ci95``, ``ordering``, ``seeds``,
   ``ablation``, ``sweep``, ``timing_s``, ``settings``) and ``DIR/figures/*.png``.

``--quick`` (for CI, a few minutes on 2 cores) uses fewer, shorter scenes, a handful of steps, a
one-point sweep and 50 bootstrap resamples; its numbers only show that everything runs.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from riskmm.config import Config, load_config

MARKER = ".riskmm_demo.json"
#: name -> (config overrides, warm start from riskmm's stage1.pt and train stage 2 only)
VARIANTS = {
    "riskmm": ((), False),
    "ego_only": (("model.fusion=none",), False),
    "riskmm_star": (("model.collision_penalty=1.0",), True),
    "cnn_planner": (("model.planner=cnn",), True),
    "cnn_residual": (("model.planner=cnn_residual",), True),
}
PLANNER_ROWS = ("riskmm", "riskmm_star", "cnn_planner", "cnn_residual")


@dataclass(frozen=True)
class DemoSettings:
    """Sizes of one demo run (full or quick)."""

    scenes: int
    duration_s: float
    warmup_s: float
    beams: int
    azimuths: int
    split: tuple[float, float, float]
    raw_splits: tuple[str, ...]  # splits synthesised with their raw 10 Hz frames too
    overrides: tuple[str, ...]  # config overrides for all models
    sweep: dict  # data key -> values
    viz_samples: int
    eval_samples: int | None  # test samples evaluated (evenly spaced); None = all
    n_boot: int  # bootstrap resamples for the intervals
    planner_seeds: tuple[int, ...] = field(default=())  # extra seeds of the planner rows
    seed_rows: tuple[str, ...] = PLANNER_ROWS  # the rows trained with planner_seeds too
    sweep_every: int = 1  # the robustness sweep evaluates every n-th test sample


FULL = DemoSettings(
    # 10 scenes (7 for training) overfit the planner; 30 cost little more (synthesis ~2.5 s and
    # sample building ~0.6 s per scene).
    scenes=30,
    duration_s=10.0,
    warmup_s=5.0,
    beams=16,
    azimuths=512,
    split=(0.7, 0.0, 0.3),
    raw_splits=("test",),
    overrides=(
        "train.steps_stage1=300",
        "train.batch_size=2",
        "train.checkpoint_every=100",
    ),
    sweep={
        "pos_noise_std": (0.2, 0.6, 1.0),
        "heading_noise_std": (0.2, 0.6, 1.0),
        "delay_ms": (100.0, 300.0, 500.0),
    },
    viz_samples=2,
    eval_samples=None,
    n_boot=1000,
    # One more seed of stage 2 for riskmm and the two CNN planners (each ~1 minute here); the
    # budget (20 minutes in all) leaves no room for more.
    planner_seeds=(1,),
    seed_rows=("riskmm", "cnn_planner", "cnn_residual"),
    # 9 perturbed settings build their samples anew: every 2nd test sample (63) keeps the sweep
    # at ~3 minutes; its clean point is computed on the same 63.
    sweep_every=2,
)
QUICK = DemoSettings(
    scenes=3,
    duration_s=6.0,
    warmup_s=3.0,
    beams=16,
    azimuths=512,
    split=(0.67, 0.0, 0.33),
    raw_splits=("test",),
    overrides=(
        "train.steps_stage1=2",
        "train.steps_stage2=2",
        "train.batch_size=1",
        "train.checkpoint_every=100",
    ),
    sweep={"pos_noise_std": (1.0,), "heading_noise_std": (1.0,), "delay_ms": (500.0,)},
    viz_samples=1,
    eval_samples=3,
    n_boot=50,
    planner_seeds=(),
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
        "raw_splits": list(s.raw_splits),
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
    cfg = SynthConfig(
        duration_s=s.duration_s, warmup_s=s.warmup_s, split=s.split, raw_splits=s.raw_splits
    )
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
    from riskmm.engine import SampleSource, evaluate, load_split, setup_distributed, sweep, train
    from riskmm.engine.evaluation import METRICS
    from riskmm.engine.loop import FeatureCache
    from riskmm.errors import DataError
    from riskmm.models import build_model
    from riskmm.report.demo_report import expected_orderings, report_md
    from riskmm.report.figures import loss_figure, plot_sweep, render
    from riskmm.report.tables import json_safe, markdown_table

    model_factory = model_factory or build_model
    dist = setup_distributed()  # one process; the GPU when there is one, else the CPU
    s = QUICK if quick else FULL
    out = Path(out)
    figures = out / "figures"
    try:
        figures.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(e.errno, f"--out: cannot create {figures}: {e.strerror}") from None
    timing: dict[str, float] = {}
    t_all = time.perf_counter()

    def say(msg: str) -> None:
        if progress:
            print(f"[demo] {msg}", file=sys.stderr, flush=True)

    def config(extra=(), seed_=seed) -> Config:
        return load_config("demo", [*s.overrides, f"train.seed={seed_}", *overrides, *extra])

    t = time.perf_counter()
    made = ensure_data(out / "data", s, seed, progress)
    timing["synth"] = time.perf_counter() - t
    say(("synthesised" if made else "reusing") + f" {s.scenes} scenes under {out / 'data'}")

    base = config()
    torch.set_num_threads(base.train.num_threads or max(1, min(2, os.cpu_count() or 1)))
    t = time.perf_counter()
    try:
        train_src = load_split(out / "data", "train", base, progress=progress)
    except DataError as e:  # a cached set this riskmm cannot read: synthesise it again
        say(f"cached set unreadable ({str(e)[:80]}...): synthesising again")
        ensure_data(out / "data", s, seed, progress, force=True)
        train_src = load_split(out / "data", "train", base, progress=progress)
    bar = None if progress else False  # the index's progress bar, if it is built here
    test_ds = V2XSampleDataset(out / "data", "test", base.data, progress=bar)
    keep = list(range(len(test_ds)))
    if s.eval_samples is not None and len(keep) > s.eval_samples:
        keep = np.linspace(0, len(keep) - 1, s.eval_samples).round().astype(int).tolist()
    test_src = SampleSource(Subset(test_ds, keep), in_memory=True)
    timing["samples"] = time.perf_counter() - t
    say(f"{len(train_src)} train and {len(test_src)} test samples in memory")

    rows: dict[str, dict] = {}
    ci: dict[str, dict] = {}
    boots: dict[str, dict] = {}
    models, runs, results, seeds = {}, {}, {}, {}
    train_cache = FeatureCache()  # riskmm's frozen perception, shared by the planner rows
    test_perception: dict = {}  # likewise on the test split
    stage1 = None

    def train_one(name, extra, warm, seed_, run):
        cfg = config([*extra, *(["train.steps_stage1=0"] if warm else [])], seed_)
        if run.exists():
            shutil.rmtree(run)
        say(f"training {name} (seed {seed_}: {cfg.train.steps_stage1} + {cfg.train.steps_stage2})")
        shared = name != "ego_only" and cfg.train.freeze_perception
        res = train(
            cfg,
            run,
            data=train_src,
            dist=dist,
            model_factory=model_factory,
            progress=progress,
            init_state=stage1 if warm else None,
            feature_cache=train_cache if shared else None,
        )
        return cfg, res

    for name, (extra, warm) in VARIANTS.items():
        t = time.perf_counter()
        cfg, res = train_one(name, extra, warm, seed, out / "runs" / name)
        timing[f"train_{name}"] = time.perf_counter() - t
        if name == "riskmm":
            ck = torch.load(out / "runs" / name / "checkpoints" / "stage1.pt", weights_only=True)
            stage1 = ck["model"]
        t = time.perf_counter()
        frozen = cfg.train.freeze_perception
        shared = frozen and name in ("riskmm_star", "cnn_planner", "cnn_residual")
        r = evaluate(
            res.model,
            test_src,
            cfg,
            device=dist.device,
            progress=progress,
            desc=f"eval {name}",
            n_boot=s.n_boot,
            perception=test_perception if shared else None,
        )
        timing[f"eval_{name}"] = time.perf_counter() - t
        rows[name], ci[name], boots[name] = r["metrics"], r["ci95"], r["bootstrap"]["metrics"]
        results[name] = r
        models[name], runs[name] = res.model, out / "runs" / name
        if name in s.seed_rows and s.planner_seeds:
            seeds[name] = {str(seed): _seed_row(r["metrics"])}
            for extra_seed in s.planner_seeds:
                t = time.perf_counter()
                run = out / "runs" / f"{name}_seed{extra_seed}"
                # every seed of every planner row starts from the same frozen perception
                cfg_s, res_s = train_one(name, extra, True, extra_seed, run)
                r_s = evaluate(
                    res_s.model,
                    test_src,
                    cfg_s,
                    device=dist.device,
                    n_boot=0,
                    perception=test_perception if cfg_s.train.freeze_perception else None,
                )
                seeds[name][str(extra_seed)] = _seed_row(r_s["metrics"])
                timing[f"seeds_{name}"] = timing.get(f"seeds_{name}", 0.0) + (
                    time.perf_counter() - t
                )
    ref = results["riskmm"]
    rows["constant_velocity"] = ref["references"]["constant_velocity"]
    rows["gt_trajectory"] = ref["references"]["gt_trajectory"]
    ci["constant_velocity"] = ref["references_ci95"]["constant_velocity"]
    ci["gt_trajectory"] = ref["references_ci95"]["gt_trajectory"]
    boots["constant_velocity"] = ref["bootstrap"]["constant_velocity"]
    boots["gt_trajectory"] = ref["bootstrap"]["gt_trajectory"]

    # Does the plan depend on the map? riskmm with W_r replaced by the uniform map.
    t = time.perf_counter()
    uni = evaluate(
        models["riskmm"],
        test_src,
        base,
        device=dist.device,
        n_boot=s.n_boot,
        risk_override="uniform",
        perception=test_perception if base.train.freeze_perception else None,
    )
    timing["eval_uniform_map"] = time.perf_counter() - t
    uniform_row = {k: uni["metrics"][k] for k in ("ade", "cr", "risk_lift")}
    boots["riskmm_uniform_map"] = uni["bootstrap"]["metrics"]
    ablation = {
        "uniform_risk_map": {
            "ade": uni["metrics"]["ade"],
            "cr": uni["metrics"]["cr"],
            "risk_lift": uni["metrics"].get("risk_lift"),
            "ade_learned_map": rows["riskmm"]["ade"],
            "ci95": uni["ci95"]["ade"],
        }
    }

    # Figures: losses, Fig. 3 / Fig. 4 for a few test samples, robustness curves.
    figs: dict[str, str] = {}
    loss_figure({k: runs[k] for k in VARIANTS}, figures / "losses.png")
    figs["losses"] = "figures/losses.png"
    n_viz = min(s.viz_samples, len(test_src))
    picks = np.linspace(0, len(test_src) - 1, n_viz).round().astype(int).tolist()
    viz_paths = render(models["riskmm"], [test_src.batch([i]) for i in picks], base, figures)
    figs["fig3"] = [os.path.relpath(p, out) for p in viz_paths if "fig3_" in os.path.basename(p)]
    figs["fig4"] = [os.path.relpath(p, out) for p in viz_paths if "fig4_" in os.path.basename(p)]
    t = time.perf_counter()

    sweep_keep = keep[:: s.sweep_every]

    def make_source(c: Config) -> SampleSource:
        return SampleSource(
            Subset(V2XSampleDataset(out / "data", "test", c.data, progress=bar), sweep_keep),
            in_memory=False,
        )

    # ego_only encodes the ego's LiDAR alone: pose noise on the other agents never reaches it
    # (its rows on the noise axes are its clean row, exactly); a delay can change which agents'
    # labels make the GT, so it is evaluated on the delay axis.
    sw = sweep(
        {"riskmm": models["riskmm"], "ego_only": models["ego_only"]},
        make_source,
        base,
        grid=s.sweep,
        device=dist.device,
        only={"ego_only": ("delay_ms",)},
        clean={"riskmm": rows["riskmm"], "ego_only": rows["ego_only"]}
        if s.sweep_every == 1
        else None,
    )
    sw["samples"] = len(sweep_keep)
    timing["sweep"] = time.perf_counter() - t
    plot_sweep(sw, figures / "robustness.png")
    figs["robustness"] = "figures/robustness.png"
    timing["total"] = time.perf_counter() - t_all

    ordering = expected_orderings(
        {**rows, "riskmm_uniform_map": uniform_row}, boots, n_scenes=ref["meta"]["scenes"]
    )
    report = {
        "rows": rows,
        "ci95": ci,
        "ordering": ordering,
        "seeds": seeds,
        "ablation": ablation,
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
            "test_scenes": ref["meta"]["scenes"],
            "bootstrap_resamples": s.n_boot,
            "levers": _levers(base),
            "planner_seeds": [seed, *s.planner_seeds] if s.planner_seeds else [seed],
            "sweep_samples": len(sweep_keep),
        },
    }
    (out / "report.json").write_text(json.dumps(json_safe(report), indent=2))
    (out / "report.md").write_text(report_md(report, METRICS, markdown_table))
    say(f"done in {timing['total']:.0f} s: {out / 'report.md'}")
    return report


def _seed_row(m: dict) -> dict:
    return {k: m.get(k) for k in ("ade", "cr", "box_collision_rate", "risk_lift")}


def _levers(cfg: Config) -> dict:
    """The issue-15 switches of the config the demo trains with (the report lists them)."""
    m, t = cfg.model, cfg.train
    return {
        "model.route_command": m.route_command,
        "model.risk_feature": m.risk_feature,
        "model.risk_geometry": m.risk_geometry,
        "model.risk_supervision": m.risk_supervision,
        "model.cost_param": m.cost_param,
        "train.freeze_perception": t.freeze_perception,
        "train.steps_stage2": t.steps_stage2,
    }


from riskmm.cli.demo import add_parser, run_cli  # noqa: E402  (the command, re-exported)

__all__ = ["FULL", "QUICK", "add_parser", "run_cli", "run_demo"]
