"""``riskmm demo``: the whole study on synthetic scenes, one call (the CLI's ``riskmm demo`` parses
its arguments and calls :func:`run_demo`; nothing here imports the CLI).

The protocol (DESIGN §8): three splits; everything that chooses reads validate (the demo itself
chooses nothing: its config and levers were chosen on validate, ``benches/planner_levers.py``);
test is read once, here, for the report.

1. Synthesise a V2X set under ``DIR/data`` (train / validate / test scenes; small LiDARs, 16
   beams × 512 azimuths; the test scenes also with their raw 10 Hz frames, for a real delay axis:
   no key-frame input depends on them), or reuse it: ``DIR/data/.riskmm_demo.json`` records the
   synth options.
2. Build every train and test sample once, in memory.
3. Two perceptions, stage 1 only (seed 0): riskmm's (cooperative fusion) and ego_only's (the
   ego's LiDAR alone).
4. Stage 2 of every planner row for every seed of ``seeds`` on the frozen perception of its
   row (F_p / F_p' of every train sample computed once and shared): ``riskmm``, ``riskmm_star``
   (the collision term on what CR counts), ``cnn_planner`` (Table II's direct regression),
   ``cnn_residual`` (a CNN correcting constant velocity) on riskmm's perception, ``ego_only`` on
   its own.
5. Evaluate every row and seed on test (perception outputs shared), with the references
   ``constant_velocity``, ``route_cv`` and ``gt_trajectory``; for riskmm, the risk-map reference
   maps (its mean ego map over the train split, a fixed Gaussian ahead) and the ablations with
   W_r replaced at test time by that mean map and by the uniform map.
6. 95 % intervals of every ratio metric (ADE, CR, EPA, risk_lift, …) from a bootstrap that draws
   test scenes and training seeds together (:func:`riskmm.metrics.bootstrap.ratio_bootstrap`);
   AP and the occupancy metrics (one perception per row, the same for every seed) from the
   bootstrap over scenes. Each expected ordering is decided by the paired interval of its
   difference (the same draws for both rows): "held" only when it excludes 0.
7. Latency (batch 1, the full model), the robustness sweep (paper Fig. 5), figures.
8. Closed loop (DESIGN §9): riskmm, riskmm_star, ego_only, cnn_residual (first seed), route_cv,
   constant_velocity and the expert drive ``closed_loop_scenes`` worlds of a held-out
   synthesis seed; collision, progress, score with intervals over episodes and the paired
   orderings (``DIR/closed_loop.json``).
9. ``DIR/report.md`` / ``report.json`` / ``figures/``.

``--quick`` (CI, a few minutes on 2 cores): a handful of scenes and steps, two seeds, 50
resamples; its numbers only show that everything runs.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from riskmm.config import Config, load_config

MARKER = ".riskmm_demo.json"
#: row -> (config overrides, the perception it plans on: its own stage 1 or riskmm's)
ROWS = {
    "riskmm": ((), "riskmm"),
    "riskmm_star": (("model.collision_penalty=0.3",), "riskmm"),  # chosen on validate
    "ego_only": (("model.fusion=none",), "ego_only"),
    "cnn_planner": (("model.planner=cnn",), "riskmm"),
    "cnn_residual": (("model.planner=cnn_residual",), "riskmm"),
}
PERCEPTIONS = {"riskmm": (), "ego_only": ("model.fusion=none",)}
REFERENCES = ("route_cv", "constant_velocity", "gt_trajectory")
PLANNER_KEYS = ("ade", "cr", "box_collision_rate", "risk_lift", "risk_entropy")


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
    seeds: tuple[int, ...] = (0, 1, 2)  # stage-2 seeds of every planner row
    sweep_every: int = 1  # the robustness sweep evaluates every n-th test sample
    latency_samples: int = 16  # test samples timed at batch 1 (the full model)
    closed_loop_scenes: int = 12  # closed-loop episodes per policy (held-out synthesis seed)
    closed_loop_horizon_s: float = 8.0


FULL = DemoSettings(
    # 60 scenes: 34 train, 8 validate, 18 test (synthesis ~2 s a scene).
    scenes=60,
    duration_s=10.0,
    warmup_s=5.0,
    beams=16,
    azimuths=512,
    split=(34 / 60, 8 / 60, 18 / 60),
    raw_splits=("test",),
    overrides=(
        "train.steps_stage1=300",
        "train.batch_size=2",
        "train.checkpoint_every=300",
    ),
    sweep={
        "pos_noise_std": (0.4, 1.0),
        "heading_noise_std": (0.4, 1.0),
        "delay_ms": (200.0, 500.0),
    },
    viz_samples=2,
    eval_samples=None,
    n_boot=1000,
    seeds=(0, 1, 2),
    # 6 perturbed settings build their samples anew: every 10th test sample keeps the sweep
    # under a minute; its clean point is computed on the same samples.
    sweep_every=10,
    # 12 held-out worlds of 4 s per policy (8 key frames each): under two minutes here.
    closed_loop_horizon_s=4.0,
    latency_samples=9,
)
QUICK = DemoSettings(
    scenes=4,
    duration_s=6.0,
    warmup_s=3.0,
    beams=16,
    azimuths=512,
    split=(0.5, 0.25, 0.25),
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
    seeds=(0, 1),
    latency_samples=2,
    closed_loop_scenes=2,
    closed_loop_horizon_s=1.5,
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
    workers = max(1, min(2, os.cpu_count() or 1))  # the files do not depend on it
    generate_dataset(root, s.scenes, seed, config=cfg, progress=progress, workers=workers)
    marker.write_text(json.dumps(opts))
    return True


class _Study:
    """One demo run's state: settings, sources, perceptions, trained models and results."""

    def __init__(self, out: Path, s: DemoSettings, seed: int, overrides, progress, factory):
        self.out, self.s, self.seed, self.overrides = out, s, seed, tuple(overrides)
        self.progress, self.factory = progress, factory
        self.timing: dict[str, float] = {}
        self.stage1: dict[str, dict] = {}  # perception -> stage1.pt's model state
        self.caches: dict = {}  # perception -> FeatureCache over the train split
        self.test_perception: dict[str, dict] = {}  # perception -> shared test outputs
        self.models: dict[str, dict] = {}  # row -> seed -> model
        self.results: dict[str, dict] = {}  # row -> seed -> evaluate() result
        self.ablations: dict[str, dict] = {}  # "mean_map" / "uniform" -> seed -> result
        self.mean_maps: dict = {}  # seed -> riskmm's mean ego map over the train split

    def say(self, msg: str) -> None:
        if self.progress:
            print(f"[demo] {msg}", file=sys.stderr, flush=True)

    def config(self, extra=(), seed: int | None = None) -> Config:
        s = self.seed if seed is None else seed
        return load_config("demo", [*self.s.overrides, *self.overrides, *extra, f"train.seed={s}"])

    @contextmanager
    def timed(self, key: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.timing[key] = self.timing.get(key, 0.0) + time.perf_counter() - t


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

    from riskmm.engine import setup_distributed
    from riskmm.models import build_model

    out = Path(out)
    figures = out / "figures"
    try:
        figures.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(e.errno, f"--out: cannot create {figures}: {e.strerror}") from None
    st = _Study(
        out, QUICK if quick else FULL, seed, overrides, progress, model_factory or build_model
    )
    _check_overrides(st)
    st.dist = setup_distributed()  # one process; the GPU when there is one, else the CPU
    t_all = time.perf_counter()
    with st.timed("synth"):
        made = ensure_data(out / "data", st.s, seed, progress)
    st.say(("synthesised" if made else "reusing") + f" {st.s.scenes} scenes under {out / 'data'}")
    base = st.config()
    torch.set_num_threads(base.train.num_threads or max(1, min(2, os.cpu_count() or 1)))
    with st.timed("samples"):
        _load_sources(st, base)
    for name in PERCEPTIONS:
        with st.timed(f"stage1_{name}"):
            _train_perception(st, name)
    for row in ROWS:
        for s in st.s.seeds:
            with st.timed(f"stage2_{row}"):
                _train_planner(st, row, s)
            with st.timed(f"eval_{row}"):
                _evaluate_row(st, row, s)
    with st.timed("latency"):
        latency = _latency(st)
    report = _assemble(st, base, latency)
    with st.timed("figures"):
        report["figures"] = _figures(st, base)
    with st.timed("sweep"):
        report["sweep"] = _sweep(st, base)
    from riskmm.report.figures import plot_sweep

    plot_sweep(report["sweep"], figures / "robustness.png")
    report["figures"]["robustness"] = "figures/robustness.png"
    with st.timed("closed_loop"):
        report["closed_loop"] = _closed_loop(st)
    st.timing["total"] = time.perf_counter() - t_all
    report["timing_s"] = st.timing
    _write(st, report)
    st.say(f"done in {st.timing['total']:.0f} s: {out / 'report.md'}")
    return report


# ---------------------------------------------------------------------------------------------
# the steps


def _load_sources(st: _Study, base: Config) -> None:
    from torch.utils.data import Subset

    from riskmm.data import V2XSampleDataset
    from riskmm.engine import SampleSource, load_split
    from riskmm.errors import DataError

    try:
        st.train_src = load_split(st.out / "data", "train", base, progress=st.progress)
    except DataError as e:  # a cached set this riskmm cannot read: synthesise it again
        st.say(f"cached set unreadable ({str(e)[:80]}...): synthesising again")
        ensure_data(st.out / "data", st.s, st.seed, st.progress, force=True)
        st.train_src = load_split(st.out / "data", "train", base, progress=st.progress)
    bar = None if st.progress else False
    test_ds = V2XSampleDataset(st.out / "data", "test", base.data, progress=bar)
    if len(test_ds) == 0:
        raise ValueError(f"{st.out / 'data'}: no samples in split 'test' (data.history too long?)")
    keep = list(range(len(test_ds)))
    if st.s.eval_samples is not None and len(keep) > st.s.eval_samples:
        keep = np.linspace(0, len(keep) - 1, st.s.eval_samples).round().astype(int).tolist()
    st.test_keep = keep
    st.test_src = SampleSource(Subset(test_ds, keep), in_memory=True)
    st.say(f"{len(st.train_src)} train and {len(st.test_src)} test samples in memory")


def _check_overrides(st: _Study) -> None:
    """What the study cannot run with, refused before any work (only --out exists)."""
    cfg = st.config()
    if not (cfg.train.freeze_perception and cfg.train.feature_cache):
        raise ValueError(
            "--set / overrides: the demo's planner rows share one frozen, cached perception "
            "(train.freeze_perception and train.feature_cache must stay true)"
        )
    if any(o.split("=", 1)[0].strip() == "train.seed" for o in st.overrides):
        raise ValueError(
            "--set / overrides: train.seed is set by the demo (stage-2 seeds "
            f"{', '.join(map(str, st.s.seeds))}); --seed sets the synthesis seed"
        )


def _train_perception(st: _Study, name: str) -> None:
    """Stage 1 of one perception (seed ``st.seed``); keeps its stage1.pt state."""
    import torch

    from riskmm.engine import train

    cfg = st.config([*PERCEPTIONS[name], "train.steps_stage2=0"])
    run = st.out / "runs" / f"{name}_stage1"
    if run.exists():
        shutil.rmtree(run)
    st.say(f"stage 1 of the {name} perception ({cfg.train.steps_stage1} steps)")
    train(cfg, run, data=st.train_src, dist=st.dist, model_factory=st.factory, progress=st.progress)
    ck = torch.load(run / "checkpoints" / "stage1.pt", weights_only=True)
    st.stage1[name] = ck["model"]


def _train_planner(st: _Study, row: str, seed: int) -> None:
    """Stage 2 of one row and seed, on its frozen perception (module docstring)."""
    from riskmm.engine import train
    from riskmm.engine.loop import FeatureCache

    extra, perception = ROWS[row]
    cfg = st.config([*extra, "train.steps_stage1=0"], seed)
    run = st.out / "runs" / f"{row}_seed{seed}"
    if run.exists():
        shutil.rmtree(run)
    st.say(f"stage 2 of {row}, seed {seed} ({cfg.train.steps_stage2} steps)")
    # F_p / F_p' of the train split, one sample per forward (exact, and on 2 CPU cores faster
    # per sample than batches of 8: 0.11 against 0.16-0.18 s for the demo's perception)
    cache = st.caches.setdefault(perception, FeatureCache())
    res = train(
        cfg,
        run,
        data=st.train_src,
        dist=st.dist,
        model_factory=st.factory,
        progress=st.progress,
        init_state=st.stage1[perception],
        feature_cache=cache if cfg.train.freeze_perception else None,
    )
    st.models.setdefault(row, {})[seed] = (res.model, cfg, run)


def _evaluate_row(st: _Study, row: str, seed: int) -> None:
    """The row's model of one seed on test; riskmm also with its reference maps and the
    ablations (W_r replaced by its mean train map, and by the uniform map)."""
    from riskmm.engine import evaluate
    from riskmm.engine.evaluation import gaussian_map, mean_ego_risk_map

    model, cfg, _ = st.models[row][seed]
    _, perception = ROWS[row]
    shared = st.test_perception.setdefault(perception, {})
    first = seed == st.s.seeds[0]
    # intervals of AP / occupancy (the perception's, the same for every seed): first seed only
    n_boot = st.s.n_boot if first and row in ("riskmm", "ego_only") else 0
    # batches of 1: the shared perception is computed once per sample, faster per sample on 2
    # CPU cores than batches of 8, and every row reads the same per-sample outputs
    kw = dict(device=st.dist.device, batch_size=1, perception=shared)
    ref_maps = {}
    if row == "riskmm":
        cache = st.caches.get(perception)
        mm = mean_ego_risk_map(model, st.train_src, device=st.dist.device, features=cache)
        st.mean_maps[seed] = mm
        ref_maps = {"mean_map": mm, "gaussian": gaussian_map(cfg.data.bev_grid())}
    r = evaluate(
        model,
        st.test_src,
        cfg,
        n_boot=n_boot,
        reference_maps=ref_maps,
        desc=f"eval {row} seed {seed}",
        **kw,
    )
    st.results.setdefault(row, {})[seed] = r
    if row == "riskmm":
        ablations = [("mean_map", st.mean_maps[seed])]
        if first:  # the uniform map, reported beside it: the first seed only (no claim reads it)
            ablations.append(("uniform", "uniform"))
        for name, override in ablations:
            a = evaluate(model, st.test_src, cfg, n_boot=0, risk_override=override, **kw)
            st.ablations.setdefault(name, {})[seed] = a


def _latency(st: _Study) -> dict[str, float]:
    """ms per frame of each row's full model (perception + planning) at batch 1, first seed, on
    the first ``latency_samples`` test samples (the first one a warm-up)."""
    import torch

    from riskmm.engine.distributed import to_device

    out = {}
    n = min(st.s.latency_samples, len(st.test_src))
    for row in ROWS:
        model, _, _ = st.models[row][st.s.seeds[0]]
        model.eval()
        times = []
        with torch.no_grad():
            for i in range(n):
                batch = to_device(st.test_src.batch([i]), st.dist.device)
                t0 = time.perf_counter()
                model.detect(model(batch, stage=2))
                if st.dist.device.type == "cuda":
                    torch.cuda.synchronize(st.dist.device)
                times.append(1000.0 * (time.perf_counter() - t0))
        out[row] = float(np.mean(times[1:] if len(times) > 1 else times))
    return out


def _assemble(st: _Study, base: Config, latency: dict) -> dict:
    """Rows, intervals, per-seed tables, ablations, reference maps and the orderings."""
    from riskmm.engine.evaluation import METRICS
    from riskmm.metrics.accumulator import MetricAccumulator
    from riskmm.metrics.bootstrap import ci95, ratio_bootstrap, ratio_value, resample_plan
    from riskmm.report.demo_report import ACC_KEY, expected_orderings

    seeds = list(st.s.seeds)
    first = seeds[0]
    ref = st.results["riskmm"][first]
    n_scenes = ref["meta"]["scenes"]
    scene_c, seed_c = resample_plan(n_scenes, len(seeds), st.s.n_boot, 0)
    rk = MetricAccumulator.RATIO_KEYS

    def tables(results_by_seed):
        return [results_by_seed[s]["ratio_tables"]["metrics"] for s in seeds]

    rows, ci, boots, per_seed = {}, {}, {}, {}

    def add_row(name, tabs, base_metrics, scene_boot=None, scene_ci=None):
        row = dict(base_metrics)
        boot = {}
        if st.s.n_boot:
            b = ratio_bootstrap(tabs, rk, scene_c, seed_c)
        for metric, acc_key in ACC_KEY.items():
            if acc_key not in rk or metric not in row:
                continue
            row[metric] = ratio_value(tabs, acc_key)
            if st.s.n_boot:
                boot[metric] = b[acc_key]
        if scene_boot:  # AP / occupancy: the bootstrap over scenes of the first seed
            for k, v in scene_boot.items():
                boot.setdefault(k, v)
        rows[name], boots[name] = row, boot
        c = {k: ci95(v) for k, v in boot.items() if k in row}
        for k, v in (scene_ci or {}).items():
            c.setdefault(k, v)
        ci[name] = c

    for row in ROWS:
        res = st.results[row]
        r0 = res[first]
        scene_boot = r0.get("bootstrap", {}).get("metrics")
        scene_ci = r0.get("ci95")
        if scene_boot is None:  # the shared perception's (riskmm's) intervals of AP / EPA / occ.
            own = st.results[ROWS[row][1]][first]
            scene_boot = {
                k: v
                for k, v in own.get("bootstrap", {}).get("metrics", {}).items()
                if k not in PLANNER_KEYS
            }
            scene_ci = {k: v for k, v in own.get("ci95", {}).items() if k not in PLANNER_KEYS}
        metrics = dict(r0["metrics"])
        metrics["latency_ms"] = latency.get(row, float("nan"))
        add_row(row, tables(res), metrics, scene_boot, scene_ci)
        per_seed[row] = {
            str(s): {k: res[s]["metrics"].get(k) for k in PLANNER_KEYS if k in res[s]["metrics"]}
            for s in seeds
        }
    for name in REFERENCES:  # no seeds: the first seed's run carries them
        if name == "gt_trajectory":
            rows[name] = dict(ref["references"][name])
            gt = ref.get("bootstrap", {}).get("gt_trajectory", {})
            boots[name] = dict(gt)
            ci[name] = {k: ci95(v) for k, v in gt.items()}
            continue
        add_row(name, [ref["ratio_tables"][name]], ref["references"][name])
    # ablations of riskmm (every seed): W_r replaced by its mean train map / the uniform map
    ablation_rows = {}
    for name, key in (("mean_map", "riskmm_mean_map"), ("uniform", "riskmm_uniform_map")):
        res = st.ablations[name]
        m = {k: res[first]["metrics"].get(k) for k in PLANNER_KEYS}
        add_row(key, [res[s]["ratio_tables"]["metrics"] for s in seeds if s in res], m)
        ablation_rows[key] = rows.pop(key)
    ablation = {
        "mean_map": {
            **{k: ablation_rows["riskmm_mean_map"].get(k) for k in ("ade", "cr", "risk_lift")},
            "ade_learned_map": rows["riskmm"]["ade"],
            "ci95": ci.pop("riskmm_mean_map")["ade"],
        },
        "uniform_risk_map": {  # the first seed only (beside riskmm's own first seed)
            **{k: ablation_rows["riskmm_uniform_map"].get(k) for k in ("ade", "cr", "risk_lift")},
            "ade_learned_map": st.results["riskmm"][first]["metrics"]["ade"],
            "ci95": ci.pop("riskmm_uniform_map")["ade"],
            "seeds": [first],
        },
    }
    reference_maps = {}
    for name in ("mean_map", "gaussian"):
        tabs = [st.results["riskmm"][s]["ratio_tables"]["reference_maps"][name] for s in seeds]
        v = ratio_value(tabs, "risk_lift")
        entry = {"risk_lift": v}
        if st.s.n_boot:
            b = ratio_bootstrap(tabs, ("risk_lift",), scene_c, seed_c)["risk_lift"]
            boots[f"{name}_reference"] = {"risk_lift": b}
            entry["ci95"] = ci95(b)
        reference_maps[name] = entry
    claim_rows = {**rows, **ablation_rows}
    ordering = expected_orderings(claim_rows, boots, n_scenes=n_scenes)
    return {
        "rows": rows,
        "ci95": ci,
        "ordering": ordering,
        "seeds": per_seed,
        "ablation": ablation,
        "reference_maps": reference_maps,
        "settings": {
            "quick": st.s is QUICK,
            "synth": synth_options(st.s, st.seed),
            "overrides": [*st.s.overrides, *st.overrides],
            "steps": [base.train.steps_stage1, base.train.steps_stage2],
            "train_samples": len(st.train_src),
            "test_samples": len(st.test_src),
            "test_scenes": n_scenes,
            "bootstrap_resamples": st.s.n_boot,
            "bootstrap_unit": "test scenes and stage-2 seeds, drawn together",
            "levers": _levers(base),
            "planner_seeds": seeds,
            "sweep_samples": len(st.test_keep[:: st.s.sweep_every]),
            "metrics": list(METRICS),
        },
    }


def _figures(st: _Study, base: Config) -> dict:
    from riskmm.report.figures import loss_figure, render

    figures = st.out / "figures"
    first = st.s.seeds[0]
    runs = {
        "riskmm (stage 1)": st.out / "runs" / "riskmm_stage1",
        "ego_only (stage 1)": st.out / "runs" / "ego_only_stage1",
        **{row: st.models[row][first][2] for row in ROWS},
    }
    loss_figure(runs, figures / "losses.png")
    figs: dict = {"losses": "figures/losses.png"}
    model = st.models["riskmm"][first][0]
    n_viz = min(st.s.viz_samples, len(st.test_src))
    picks = np.linspace(0, len(st.test_src) - 1, n_viz).round().astype(int).tolist()
    paths = render(model, [st.test_src.batch([i]) for i in picks], base, figures)
    figs["fig3"] = [os.path.relpath(p, st.out) for p in paths if "fig3_" in os.path.basename(p)]
    figs["fig4"] = [os.path.relpath(p, st.out) for p in paths if "fig4_" in os.path.basename(p)]
    return figs


def _sweep(st: _Study, base: Config) -> dict:
    """The robustness sweep of riskmm and ego_only (first seed) on every ``sweep_every``-th test
    sample (paper Fig. 5)."""
    from torch.utils.data import Subset

    from riskmm.data import V2XSampleDataset
    from riskmm.engine import SampleSource, sweep

    keep = st.test_keep[:: st.s.sweep_every]
    bar = None if st.progress else False

    def make_source(c: Config) -> SampleSource:
        ds = V2XSampleDataset(st.out / "data", "test", c.data, progress=bar)
        return SampleSource(Subset(ds, keep), in_memory=False)

    first = st.s.seeds[0]
    # ego_only encodes the ego's LiDAR alone: pose noise on the other agents never reaches it
    # (its rows on the noise axes are its clean row, exactly); a delay can change which agents'
    # labels make the GT, so it is evaluated on the delay axis.
    sw = sweep(
        {"riskmm": st.models["riskmm"][first][0], "ego_only": st.models["ego_only"][first][0]},
        make_source,
        base,
        grid=st.s.sweep,
        device=st.dist.device,
        only={"ego_only": ("delay_ms",)},
        batch_size=1,
    )
    sw["samples"] = len(keep)
    return sw


#: The closed-loop section (issue 21): rows, and the learned ones' first seed.
CLOSED_LOOP_ROWS = ("riskmm", "riskmm_star", "ego_only", "cnn_residual")
CLOSED_LOOP_RULES = ("route_cv", "constant_velocity")


def _closed_loop(st: _Study) -> dict:
    """Every closed-loop row on ``closed_loop_scenes`` worlds of a synthesis seed no training
    scene used (``st.seed + 1000``), ``closed_loop_horizon_s`` each (DESIGN §9); the first
    episode of riskmm animated."""
    from riskmm.drive import Driver, DriverPolicy, RulePolicy
    from riskmm.drive.closed_loop import (
        CLOSED_LOOP_CLAIMS,
        animate,
        closed_loop_report,
        episode_scenes,
        run_policies,
        synth_for_drive,
    )
    from riskmm.report.tables import json_safe

    first = st.s.seeds[0]
    policies: dict = {"expert": "expert"}
    for name in CLOSED_LOOP_RULES:
        policies[name] = RulePolicy(name)
    for row in CLOSED_LOOP_ROWS:
        model, cfg, _ = st.models[row][first]
        policies[row] = DriverPolicy(Driver(model, cfg, st.dist.device))
    synth = synth_for_drive(st.s.beams, st.s.azimuths, st.s.warmup_s)
    scenes = episode_scenes(st.s.closed_loop_scenes, st.seed + 1000)
    st.say(f"closed loop: {len(scenes)} episodes of {st.s.closed_loop_horizon_s:g} s per policy")
    eps = run_policies(
        scenes,
        policies,
        synth,
        st.s.closed_loop_horizon_s,
        progress=st.progress,
        keep_frames=lambda name, i: name == "riskmm" and i == 0,
    )
    settings = {
        "scenes": len(scenes),
        "seed": st.seed + 1000,
        "horizon_s": st.s.closed_loop_horizon_s,
        "stage2_seed": first,
    }
    rep = closed_loop_report(eps, settings, CLOSED_LOOP_CLAIMS)
    (st.out / "closed_loop.json").write_text(json.dumps(json_safe(rep), indent=2))
    ep = eps["riskmm"][0]
    if ep.frames:
        animate(
            ep, st.out / "figures" / "closed_loop_riskmm.gif", st.models["riskmm"][first][0].grid
        )
        rep["gif"] = "figures/closed_loop_riskmm.gif"
    return rep


def _write(st: _Study, report: dict) -> None:
    from riskmm.engine.evaluation import METRICS
    from riskmm.report.demo_report import report_md
    from riskmm.report.tables import json_safe, markdown_table

    (st.out / "report.json").write_text(json.dumps(json_safe(report), indent=2))
    (st.out / "report.md").write_text(report_md(report, METRICS, markdown_table))


def _levers(cfg: Config) -> dict:
    """The switches beyond the paper of the config the demo trains with (the report lists
    them; the `paper` config keeps them all off)."""
    m, t = cfg.model, cfg.train
    return {
        "model.route_command": m.route_command,
        "model.plan_frame": m.plan_frame,
        "model.risk_feature": m.risk_feature,
        "model.risk_geometry": m.risk_geometry,
        "model.risk_supervision": m.risk_supervision,
        "model.cost_param": m.cost_param,
        "model.occupancy_stage": m.occupancy_stage,
        "train.freeze_perception": t.freeze_perception,
        "train.steps_stage2": t.steps_stage2,
    }


__all__ = ["FULL", "QUICK", "ROWS", "DemoSettings", "ensure_data", "run_demo"]
