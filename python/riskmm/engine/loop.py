"""The two-stage training loop (paper Sec. IV, Implementation Details; DESIGN §7).

One plain loop, read top to bottom in :func:`train`: per optimiser step, set the learning rate,
take the next batch of the fixed data order and call :func:`train_step` (``outputs = model(batch,
stage)``, ``losses = model.loss(outputs, batch)``, check that the loss is finite, backward,
average the gradients over the processes, clip, step), then log and checkpoint. Where the run
stands between steps is one :class:`TrainState`. Checkpoint I/O, distributed helpers, the data
order and the run log are their own modules (``riskmm.engine.checkpoint`` / ``distributed`` /
``source`` / ``runlog``).

Stages: stage 1 trains scenario awareness alone (``model(batch, stage=1)``: detection and
prediction heads), stage 2 the whole pipeline. ``train.end_to_end`` skips stage 1 and trains
stage 2 for ``steps_stage1 + steps_stage2`` steps (the same optimiser budget as the two-stage run,
the paper's Table III baseline). ``train.epochs_stage*`` replace the step counts with ``epochs ×
batches per epoch``.

Optimiser and schedule: each stage is its own AdamW run (``train.lr``, ``train.weight_decay``;
torch's fused kernel on CUDA) with its own schedule: linear warm-up over ``train.warmup_steps``,
then cosine annealing from ``lr`` to ``lr_min_ratio × lr`` at the stage's last step. The
optimiser is rebuilt at the start of stage 2 (stage 1's moments belong to a different
objective).

Data order: epoch ``e`` visits ``numpy.random.default_rng([seed, e]).permutation(n)``, split over
the processes like ``DistributedSampler`` (padded by wrapping to a multiple of the world size,
process ``r`` takes every ``world``-th index from ``r``), in batches of ``train.batch_size`` (the
last one may be smaller). The order continues across the stage boundary. ``(epoch, batch)`` is
saved in every checkpoint, so a resumed run sees the same batches.

Files under RUN (rank 0 writes them): ``config.yaml``; ``log.jsonl`` (one JSON object per
optimiser step: ``step`` counting from 1 across both stages, ``stage``, ``lr``, ``loss`` (the
total), ``loss_<term>`` per term, ``grad_norm``, and ``mpc_failures`` when the model reports
them); TensorBoard scalars under ``tb/``; ``checkpoints/last.pt`` every ``train.checkpoint_every``
steps, at each stage end and on SIGTERM, plus ``checkpoints/stage1.pt`` / ``stage2.pt`` at the
stage ends (and ``checkpoints/best.pt``, below). Checkpoints are written atomically (temporary
file, fsync, rename, fsync of the folder) and hold the model, optimiser, schedule, data order and
RNG states (torch, numpy, python, CUDA), all loadable with ``torch.load(weights_only=True)``. A
fresh run also writes ``last.pt`` at step 0, so a run that diverges early still leaves a
loadable, finite checkpoint.

Validation (``train.eval_every`` = N > 0; off by default): every N optimiser steps and at each
stage end the ``validate`` split (loaded once at the start like the train split; missing or
empty: a ``ValueError`` naming it) is evaluated with :func:`riskmm.engine.evaluation.evaluate`
(no intervals), the model in eval mode; under torchrun every process evaluates its share of the
batches and all get the merged result (no process waits in a collective while another validates;
the collectives' timeout is ``train.dist_timeout_s``), rank 0 writes; train mode, the frozen
perception and every random stream are restored afterwards, so the training records are those of
a run without validation. log.jsonl
gets a record ``{"step", "stage", "val_<metric>": ..., "best"}`` (a metric without a finite value
is null; training records are the ones with ``loss``), TensorBoard ``val/<metric>``.
``checkpoints/best.pt`` (a full checkpoint of that step) is kept by ``train.select_metric``
(default ``ade``), in the direction of ``TrainConfig.SELECT_DIRECTION`` (lower is better for
``ade``, ``cr``, ``box_collision_rate``, ``latency_ms``, ``bits_per_frame``; higher for ``ap@*``,
``epa``, ``occupancy_auc``, ``soft_iou``, ``risk_lift``): the first evaluation always writes it
(even with a NaN value, so a best.pt exists after it); later only a strictly better finite value
replaces it (a tie keeps the earlier checkpoint, a NaN never replaces; a NaN best gives way to
any finite value) (:func:`is_better`). Every checkpoint stores ``best`` = ``{"metric", "value"
(None for NaN), "step"}``, and a resume restores it (a resume with another ``select_metric``
starts a new selection). A fresh run removes a ``best.pt`` left in RUN by an earlier run.

Warm start (``riskmm train --init CKPT``, ``train(init_checkpoint=...)``): a fresh run (step 0,
fresh optimiser and schedule, the config given, not CKPT's) whose model starts from CKPT's
weights, which must fit that model tensor for tensor; a missing, foreign or unfitting CKPT is a
:class:`riskmm.errors.CheckpointError` naming it (exit 2). Not with ``--resume``.

Resume (``--resume``): loads ``checkpoints/last.pt`` and its config (``--set`` overrides still
apply, e.g. to extend ``train.steps_stage2``), cuts ``log.jsonl`` back to the checkpoint's step
and purges later TensorBoard events, then continues: on the CPU the logged losses equal those of
an uninterrupted run exactly.

Stops: a non-finite loss or gradient norm (or non-finite parameters after a step, or an op that
refuses NaN / inf inputs inside the model, e.g. the MPC's cost weights) ends training
with :class:`NonFiniteLoss` (the CLI prints one line and exits 3); ``last.pt`` is not overwritten,
so it stays the last good one. SIGTERM (and SIGINT) finish the current step, write ``last.pt`` and
end with :class:`Interrupted` (the CLI exits 143). Under torchrun the stop decision is agreed by
all processes (it rides on the per-step loss all-reduce), so no process waits on a dead peer; and
an exception on one process (in the forward, the backward, data loading, validation or rank 0's
checkpoint writing, start-up) is taken to the next meeting point, where every process raises
(:mod:`riskmm.engine.distributed`: after start-up, after each forward, inside the gradient
all-reduce, after the last step). A checkpoint written by another number of processes is refused
on resume (the data order would change).

Distributed (``torchrun --nproc_per_node=N -m riskmm train ...``): torch.distributed with gloo on
the CPU and nccl on GPUs. Every process builds the same model from the same seed (parameters are
also broadcast from rank 0), takes its share of each epoch, and after backward the gradients are
averaged with one all-reduce of their concatenation (a parameter without a gradient on every
process keeps none, as in single-process training), so the replicas stay identical.

Determinism: seeds fix the initialisation, dropout and data order; on the CPU the loop also runs
with ``torch.use_deterministic_algorithms(True, warn_only=True)`` (restored afterwards), without
which accumulating index ops sum in a thread-dependent order and two runs drift apart by an ulp.
Exact resume holds for single-process CPU runs; under torchrun only rank 0's RNG state is saved.

Samples: with ``train.in_memory`` every sample is built once and batches are collated from the
list (no DataLoader workers: on 2 cores, 2 torch threads plus workers collapse throughput);
otherwise a DataLoader with ``train.num_workers`` workers builds them per batch, in the same order.
"""

from __future__ import annotations

import contextlib
import json
import math
import random
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from riskmm.config import Config, TrainConfig
from riskmm.engine.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    build_model,
    load_checkpoint,
    load_weights,
    perception_fingerprint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from riskmm.engine.distributed import (
    Dist,
    agree_on_failure,
    agreed,
    all_reduce_sum,
    average_gradients,
    broadcast_parameters,
    mark_agreed,
    raise_agreed,
    share_failure,
    to_device,
)
from riskmm.engine.precision import (
    GradScalerLike,
    autocast_context,
    check_precision,
    enable_tf32,
    restore_tf32,
)
from riskmm.engine.runlog import RunLog, mpc_failures
from riskmm.engine.source import SampleSource, epoch_batches, load_split
from riskmm.errors import CheckpointError, Interrupted, NonFiniteError, NonFiniteLoss


def exists(v) -> bool:
    return v is not None


def stage_plan(cfg: Config, batches_per_epoch: int) -> list[tuple[int, int]]:
    """``[(stage, optimiser steps), ...]``: stage 1 then 2, or stage 2 alone (end_to_end)."""
    tc = cfg.train
    n1 = tc.epochs_stage1 * batches_per_epoch if exists(tc.epochs_stage1) else tc.steps_stage1
    n2 = tc.epochs_stage2 * batches_per_epoch if exists(tc.epochs_stage2) else tc.steps_stage2
    if tc.end_to_end:
        return [(2, n1 + n2)]
    return [(1, n1), (2, n2)]


def cosine_lr(stage_step: int, stage_steps: int, cfg: Config, stage: int = 1) -> float:
    """Learning rate of the ``stage_step``-th step (0-based) of a stage of ``stage_steps``:
    linear warm-up, then cosine from the stage's peak (``train.lr``; in stage 2
    ``train.lr_stage2`` where set) down to ``lr_min_ratio`` × that at the last step."""
    tc = cfg.train
    peak = tc.lr_stage2 if stage == 2 and exists(tc.lr_stage2) else tc.lr
    lr_min = peak * tc.lr_min_ratio
    if stage_step < tc.warmup_steps:
        return peak * (stage_step + 1) / (tc.warmup_steps + 1)
    span = max(stage_steps - 1 - tc.warmup_steps, 1)
    progress = min(max(stage_step - tc.warmup_steps, 0) / span, 1.0)
    return lr_min + 0.5 * (peak - lr_min) * (1.0 + math.cos(math.pi * progress))


def _one_line(terms: dict[str, float]) -> str:
    bad = [f"{k}={v}" for k, v in terms.items() if not math.isfinite(v)]
    return ", ".join(bad[:6])


@dataclass
class TrainResult:
    model: nn.Module
    config: Config
    step: int
    run_dir: Path


#: Sample keys a stage-2 step on cached features never reads (the perception's inputs), left out
#: of its batches; with the occupancy heads in the frozen perception (``model.occupancy_stage =
#: 1``) also their targets (``CACHED_DROP_OCCUPANCY``).
CACHED_DROP = ("points", "point_cloud", "map_polylines", "map_polyline_mask", "map_cell_index")
CACHED_DROP_OCCUPANCY = ("occupancy", "flow")


class FeatureCache:
    """F_p of each training sample under a frozen perception, computed once (``train.
    feature_cache``), ``batch_size`` samples per forward in the source's order (:meth:`fill`;
    1 by default, so a sample's F_p never depends on the batch it came in or on where a resumed
    run restarts; frozen modules run in eval mode, so it is exact; more is faster and equal up to
    the rounding of batched convolutions). Keyed by the sample's dataset ``index``;
    refuses a model whose perception differs from the one that filled it."""

    def __init__(self, batch_size: int = 1):
        self.store: dict = {}
        self.fingerprint: tuple | None = None
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size: must be an int >= 1, got {batch_size!r}")
        self.batch_size = batch_size  # samples per forward of :meth:`fill`

    def fill(self, model: nn.Module, source, device, progress: bool = False) -> None:
        """Computes F_p of every sample of ``source`` not cached yet, ``batch_size`` samples per
        forward in the source's order (1, the default: a sample's F_p never depends on its
        neighbours; more: faster, equal up to the rounding of batched convolutions)."""
        fp = perception_fingerprint(model)
        if self.fingerprint is None:
            self.fingerprint = fp
        elif fp != self.fingerprint:
            raise ValueError(
                "feature_cache: filled under another perception (a cache may only be shared by "
                "runs that freeze the same stage-1 weights)"
            )
        from tqdm import tqdm

        n, bs = len(source), self.batch_size
        with torch.no_grad():
            for start in tqdm(range(0, n, bs), desc="F_p cache", disable=not progress):
                b = to_device(source.batch(list(range(start, min(start + bs, n)))), device)
                if all(k in self.store for k in b["index"]):
                    continue
                entry = self._entry(model, b)
                for j, k in enumerate(b["index"]):
                    if k not in self.store:
                        self.store[k] = (
                            {name: t[j].clone() for name, t in entry.items()}
                            if isinstance(entry, dict)
                            else entry[j].clone()
                        )

    @staticmethod
    def _entry(model: nn.Module, batch: dict):
        """A batch's tensors to cache (``[B, ...]``): F_p, and F_p' when the perception includes
        the occupancy head (``model.occupancy_stage = 1``)."""
        if getattr(getattr(model, "config", None), "occupancy_stage", 2) == 1:
            p = model.perception(batch)
            return {
                "features": p["features"].detach(),
                "occupancy_feature": p["occupancy_feature"].detach(),
            }
        return model.scene_feature(batch)["features"].detach()

    def features(self, model: nn.Module, batch: dict) -> torch.Tensor | dict:
        """The batch's cached F_p ``[B, C, H, W]`` (or a dict of F_p and F_p', as stored)."""
        keys = list(batch["index"])
        missing = [k for k in keys if k not in self.store]
        if missing:
            raise KeyError(f"feature_cache: sample {missing[0]} was never cached (fill first)")
        first = self.store[keys[0]]
        if isinstance(first, dict):
            return {n: torch.stack([self.store[k][n] for k in keys]) for n in first}
        return torch.stack([self.store[k] for k in keys])


@dataclass
class TrainState:
    """Where a run stands between two optimiser steps (all of it goes into a checkpoint)."""

    model: nn.Module
    optimizer: torch.optim.Optimizer
    plan: list[tuple[int, int]]  # [(stage, steps), ...]
    step: int = 0  # optimiser steps done, across the stages
    stage_idx: int = 0  # index into plan
    stage_step: int = 0  # steps done in the current stage
    epoch: int = 0  # data order: epoch and batch cursor within it
    cursor: int = 0
    params: list[nn.Parameter] = field(default_factory=list)
    frozen: bool = False  # perception frozen (stage 2 with train.freeze_perception)
    cache: FeatureCache | None = None  # F_p per sample under the frozen perception
    best: dict | None = None  # best.pt's {"metric", "value", "step"} (train.eval_every)
    scaler: GradScalerLike | None = None  # loss scaling (train.precision=fp16), else a no-op

    @property
    def stage(self) -> int:
        return self.plan[min(self.stage_idx, len(self.plan) - 1)][0]

    def payload(self, cfg: Config, world: int) -> dict:
        """The checkpoint of this state (DESIGN §7)."""
        tc = cfg.train
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": cfg.to_dict(),
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "schedule": {
                "kind": "cosine",
                "stage": self.stage,
                "stage_step": self.stage_step,
                "stage_steps": self.plan[min(self.stage_idx, len(self.plan) - 1)][1],
                "lr": tc.lr,
                "lr_min_ratio": tc.lr_min_ratio,
                "warmup_steps": tc.warmup_steps,
            },
            "data_order": {
                "epoch": self.epoch,
                "batch": self.cursor,
                "seed": tc.seed,
                "world": world,
            },
            "rng": rng_state(),
            "scaler": self.scaler.state_dict() if exists(self.scaler) else {},
            "step": self.step,
            "stage_index": self.stage_idx,
            "stage_step": self.stage_step,
            "best": dict(self.best) if exists(self.best) else None,
        }


def train_step(
    state: TrainState, batch: dict, stage: int, cfg: Config, dist: Dist, stop_flag: bool
) -> tuple[dict, bool]:
    """One optimiser step on ``batch``: forward, loss, backward, gradient average, clip, then
    one host read of the losses and the gradient norm (their finiteness checks), step. Returns
    ``(record, stopping)``: the log record (without ``step`` / ``lr``) and whether any process
    asked to stop (the flag rides on the loss all-reduce).

    Raises :class:`NonFiniteLoss` on a non-finite loss, gradient norm, or an op inside the model
    that refused a non-finite value (:class:`riskmm.errors.NonFiniteError`). Under torchrun an
    exception in one process's forward or backward is raised on every process (the others get
    its first line; :func:`riskmm.engine.distributed.raise_agreed`)."""
    model, optimizer, params, tc = state.model, state.optimizer, state.params, cfg.train
    at = f"step {state.step + 1} (stage {stage})"
    failure = None
    scaler = state.scaler if exists(state.scaler) else GradScalerLike("fp32", dist.device)
    try:
        with autocast_context(tc.precision, dist.device):  # forward + loss (fp32: no context)
            if exists(state.cache) and stage == 2:
                outputs = model(batch, stage=stage, features=state.cache.features(model, batch))
            else:
                outputs = model(batch, stage=stage)
            losses = model.loss(outputs, batch)
    except Exception as e:
        failure = _stop_for(e, at)
    # Meeting point: an exception on any process stops every process here (the others would
    # otherwise wait in the loss all-reduce for ever); alone it is just raised.
    agree_on_failure(dist, failure)
    names = ["total", *sorted(k for k in losses if k != "total")]
    failures = mpc_failures(outputs)
    report = torch.stack([losses[k].detach().float().reshape(()) for k in names])
    extra = [
        failures.to(report) if exists(failures) else report.new_zeros(()),
        report.new_tensor(float(stop_flag)),
    ]
    # One all-reduce (losses, MPC failures, stop flag), read on the host only after backward is
    # queued, with the gradient norm (below): the step's one read of its numbers (under torchrun
    # the agreement above and the gradient flags add one each; fp16's scaler its own).
    report = all_reduce_sum(torch.cat([report, torch.stack(extra)]), dist)

    def loss_terms(values: list[float]) -> dict[str, float]:
        terms = {k: v / dist.world for k, v in zip(names, values[: len(names)], strict=True)}
        if not all(math.isfinite(v) for v in terms.values()):
            raise mark_agreed(NonFiniteLoss(f"non-finite loss at {at}: {_one_line(terms)}"))
        return terms

    optimizer.zero_grad(set_to_none=True)
    try:
        scaler.scale(losses["total"]).backward()
    except Exception as e:
        failure = _stop_for(e, at)
    if average_gradients(params, dist, failed=exists(failure)):  # a failure flag rides on it
        loss_terms(report.tolist())  # a non-finite loss is the cause to report, as before
        raise_agreed(dist, failure)
    scaler.unscale_(optimizer)  # before the clip and the norm (averaging is linear: same flags)
    grads = [p.grad for p in params if exists(p.grad)]
    if exists(tc.grad_clip):
        norm = torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
    elif grads:
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    else:
        norm = report.new_zeros(())
    # The host read of the step: losses, failures, stop flag and gradient norm in one copy (in
    # float64: the norm keeps its precision, the float32 losses convert exactly).
    values = torch.cat([report.double(), norm.detach().reshape(1).double()]).tolist()
    terms = loss_terms(values)
    grad_norm = values[-1]
    if not math.isfinite(grad_norm) and not scaler.enabled:  # an fp16 overflow is skipped
        raise mark_agreed(
            NonFiniteLoss(f"non-finite gradient norm at {at}, loss {terms['total']:.4g}")
        )
    scaler.step(optimizer)  # = optimizer.step(), or skipped after an fp16 overflow
    scaler.update()

    record = {"stage": stage, "loss": terms["total"]}
    record.update({f"loss_{k}": v for k, v in terms.items() if k != "total"})
    record["grad_norm"] = grad_norm if math.isfinite(grad_norm) else None
    if scaler.enabled:
        record["loss_scale"] = scaler.get_scale()
    if exists(failures):
        record["mpc_failures"] = values[len(names)]
    record["_terms"] = terms
    return record, values[len(names) + 1] > 0


# ---- validation and best.pt (train.eval_every, train.select_metric)


def is_better(value: float, best: dict | None, metric: str) -> bool:
    """Whether an evaluation with ``value`` of ``metric`` replaces ``best`` (best.pt's entry):
    the first evaluation always does (even with a NaN value, so that best.pt exists after it);
    after that only a strictly better finite value (ties keep the earlier checkpoint) in the
    direction of ``TrainConfig.SELECT_DIRECTION`` does, and a NaN value never does (a NaN best
    is replaced by any finite value)."""
    if best is None:
        return True
    if not math.isfinite(value):
        return False
    old = best["value"]
    if old is None or not math.isfinite(old):
        return True
    return value * TrainConfig.SELECT_DIRECTION[metric] > old * TrainConfig.SELECT_DIRECTION[metric]


def _validate_split(data_dir, cfg: Config, progress: bool) -> SampleSource:
    """The ``validate`` split ``train.eval_every`` evaluates (loaded like the train split)."""
    if data_dir is None:
        raise ValueError("train.eval_every: give val_data or data_dir (its validate split)")
    saved = rng_state()  # building samples must not move the training's random streams
    try:
        return load_split(data_dir, "validate", cfg, progress=progress)
    except ValueError as e:
        raise ValueError(
            f"train.eval_every={cfg.train.eval_every} evaluates the 'validate' split: "
            f"{str(e).strip().splitlines()[0]}"
        ) from None
    finally:
        set_rng_state(saved)


def _number(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def validate(
    state: TrainState, val_data: SampleSource, cfg: Config, dist: Dist, log: RunLog, stage: int
) -> bool:
    """Evaluates ``val_data`` (:func:`riskmm.engine.evaluation.evaluate`, no intervals) with the
    model in eval mode, then restores train mode (and the frozen perception) and every random
    stream (training continues as without validation); logs ``{"step", "stage", "val_<metric>"
    ..., "best"}`` to log.jsonl (a non-finite metric as null) and ``val/<metric>`` to
    TensorBoard; updates ``state.best`` (:func:`is_better`). Returns whether this evaluation is
    the new best (the caller writes best.pt)."""
    from riskmm.engine.evaluation import evaluate

    model, metric = state.model, cfg.train.select_metric
    saved = rng_state()
    try:
        result = evaluate(
            model,
            val_data,
            cfg,
            device=dist.device,
            n_boot=0,
            desc="validate",
            batch_size=cfg.train.batch_size,  # faster; the metrics move only by float rounding
            dist=dist,  # under torchrun every process evaluates its share
        )
    finally:
        set_rng_state(saved)
        model.train()
        if state.frozen:
            model.freeze_perception(True)
    metrics = {k: _number(v) for k, v in result["metrics"].items()}
    if metric not in metrics:
        raise ValueError(
            f"train.select_metric={metric}: this model's evaluation has no such metric "
            f"(it has {', '.join(metrics)})"
        )
    better = is_better(metrics[metric], state.best, metric)
    if better:
        value = metrics[metric]
        state.best = {
            "metric": metric,
            "value": value if math.isfinite(value) else None,
            "step": state.step,
        }
    if log.enabled:
        record = {"step": state.step, "stage": stage}
        record.update({f"val_{k}": v if math.isfinite(v) else None for k, v in metrics.items()})
        record["best"] = better
        log.file.write(json.dumps(record) + "\n")
        log.file.flush()
        if exists(log.tb):
            for k, v in metrics.items():
                if math.isfinite(v):
                    log.tb.add_scalar(f"val/{k}", v, state.step)
    return better


def _stop_for(error: Exception, at: str) -> Exception:
    """The exception a failed forward / backward stops with: a diverged network hands NaN / inf
    to an op that checks its inputs (the MPC refuses a non-finite Q), the same stop as a
    non-finite loss; any other error is itself."""
    if isinstance(error, NonFiniteError):
        return NonFiniteLoss(
            f"non-finite values inside the model at {at}: {str(error).splitlines()[0][:120]}"
        )
    return error


def load_init_state(model: nn.Module, init_state: dict) -> list[str]:
    """Loads the perception of ``init_state`` (another run's model state, e.g. a ``stage1.pt``'s
    ``model``) into ``model``: every perception tensor (:meth:`RiskMM.perception_modules`) must be
    there with its shape, and is loaded; the planning stage (occupancy / flow heads, risk map,
    cost map, planner) keeps the run's own seeded initialisation, so variants and seeds that share
    one perception differ in their planners (a stage-1 checkpoint holds only the untrained
    initialisation of those anyway). A model that names no perception (no ``PERCEPTION``) loads
    every tensor whose name and shape match. Returns the loaded names.

    Raises ValueError naming the tensor when a perception tensor is missing or has another shape:
    a warm start that silently kept part of the perception random would not compare planners on
    one perception."""
    own = model.state_dict()
    prefixes = tuple(f"{n}." for n in getattr(model, "PERCEPTION", ()))
    for k in own:
        if not k.startswith(prefixes):
            continue
        if k not in init_state:
            raise ValueError(f"init_state: lacks the perception tensor {k}")
        if own[k].shape != init_state[k].shape:
            raise ValueError(
                f"init_state: {k} has shape {tuple(init_state[k].shape)}, the model's is "
                f"{tuple(own[k].shape)}"
            )
    fit = {
        k: v
        for k, v in init_state.items()
        if k in own and own[k].shape == v.shape and (not prefixes or k.startswith(prefixes))
    }
    model.load_state_dict(fit, strict=False)
    return sorted(fit)


def train(
    cfg: Config,
    run_dir,
    *,
    data: SampleSource | None = None,
    data_dir=None,
    resume: bool = False,
    model_factory: Callable[[Config], nn.Module] = build_model,
    progress: bool = True,
    dist: Dist | None = None,
    handle_signals: bool = True,
    init_state: dict | None = None,
    init_checkpoint=None,
    val_data: SampleSource | None = None,
    feature_cache: FeatureCache | None = None,
) -> TrainResult:
    """Trains per the module docstring and returns the trained model.

    Args:
        cfg: the configuration (on ``resume`` the checkpoint's, see
            :func:`riskmm.engine.checkpoint.resume_config`).
        run_dir: RUN (created).
        data: the training samples; or ``data_dir``, whose ``train`` split is loaded.
        resume: continue from ``RUN/checkpoints/last.pt``.
        model_factory: builds the model from the config (:func:`riskmm.models.build_model`).
        dist: the torchrun place of this process (``setup_distributed``; default: alone).
        init_state: a fresh run starts from these weights where names and shapes match the
            model (e.g. another variant's ``stage1.pt`` model state, to share its scenario
            awareness); the others keep their initialisation (:func:`load_init_state`).
        init_checkpoint: a fresh run starts from this checkpoint's model weights, which must
            fit the model of ``cfg`` tensor for tensor (``riskmm train --init``; a fresh
            optimiser and schedule, step 0). A :class:`CheckpointError` otherwise; not with
            ``resume``.
        val_data: the samples ``train.eval_every`` evaluates (default: ``data_dir``'s
            ``validate`` split; rank 0 only).
        feature_cache: with ``train.freeze_perception`` and ``train.feature_cache``, the F_p
            cache to use in stage 2 (shared between runs that freeze the same perception on the
            same samples, e.g. planner variants warm-started from one ``stage1.pt``); default a
            new one.

    Raises:
        NonFiniteLoss, Interrupted: see the module docstring. Under torchrun an exception on
        one process is raised on every process (:mod:`riskmm.engine.distributed`).
    """
    dist = dist or Dist()
    if exists(cfg.train.num_threads):
        torch.set_num_threads(cfg.train.num_threads)

    # ---- determinism: on the CPU some accumulating index ops (scatter / index_put with
    # accumulate) otherwise sum in a thread-dependent order, and runs drift by an ulp per step.
    was_deterministic = torch.are_deterministic_algorithms_enabled()
    was_warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    if dist.device.type == "cpu":
        torch.use_deterministic_algorithms(True, warn_only=True)
    tf32 = enable_tf32(cfg.train.tf32, dist.device)
    try:
        return _train(
            cfg,
            Path(run_dir),
            dist,
            data=data,
            data_dir=data_dir,
            resume=resume,
            model_factory=model_factory,
            progress=progress,
            handle_signals=handle_signals,
            init_state=init_state,
            init_checkpoint=init_checkpoint,
            val_data=val_data,
            feature_cache=feature_cache,
        )
    except Exception as e:
        share_failure(e, dist)  # an error of this process alone: every process stops with it
        raise
    finally:
        torch.use_deterministic_algorithms(was_deterministic, warn_only=was_warn_only)
        restore_tf32(tf32)


def _train(
    cfg: Config,
    run_dir: Path,
    dist: Dist,
    *,
    data,
    data_dir,
    resume,
    model_factory,
    progress,
    handle_signals,
    init_state,
    init_checkpoint,
    val_data,
    feature_cache,
) -> TrainResult:
    """:func:`train` after its determinism switch, in named steps (the class below); every
    process meets the others at start-up, after each forward, in each gradient all-reduce and at
    the end (the meeting points of :mod:`riskmm.engine.distributed`)."""
    run = _Run(cfg, run_dir, dist, progress, feature_cache)
    run.check_arguments(resume, init_state, init_checkpoint)
    ckpt = load_checkpoint(run.ckpt_dir / "last.pt") if resume else None
    model = run.build_model(model_factory, ckpt, init_checkpoint, init_state)
    run.load_data(data, data_dir, val_data)
    run.make_state(model, ckpt)
    agree_on_failure(dist)  # start-up meeting point: every process set up, or all stop here
    broadcast_parameters(model, dist)
    run.open_log(ckpt)
    try:
        with _stop_on_signals(handle_signals) as stop:
            run.start(fresh=ckpt is None)
            while not run.done():
                run.step(stop)
            agree_on_failure(dist)  # end meeting point: no process failed after its last step
    except NonFiniteLoss as e:
        stop_error = NonFiniteLoss(
            f"{e}; {run.ckpt_dir / 'last.pt'} is the last good checkpoint (step {run.last_good})"
        )
        raise (mark_agreed(stop_error) if agreed(e) else stop_error) from None
    finally:
        run.close()
    run.report()
    return TrainResult(model=model, config=cfg, step=run.state.step, run_dir=run_dir)


@contextlib.contextmanager
def _stop_on_signals(enabled: bool):
    """``{"signal": signum}`` set by SIGTERM / SIGINT while the block runs (the loop finishes its
    step, checkpoints and stops); the handlers before are put back afterwards."""
    stop = {"signal": 0}
    old = {}

    def on_signal(signum, frame):
        stop["signal"] = signum

    try:
        if enabled:
            for sig in (signal.SIGTERM, signal.SIGINT):
                old[sig] = signal.signal(sig, on_signal)
        yield stop
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


class _Run:
    """One training run's steps (what :func:`_train` calls, in order)."""

    def __init__(self, cfg: Config, run_dir: Path, dist: Dist, progress: bool, feature_cache):
        self.cfg, self.tc, self.dist = cfg, cfg.train, dist
        self.run_dir, self.ckpt_dir = run_dir, run_dir / "checkpoints"
        self.progress, self.feature_cache = progress, feature_cache
        self.bar = self.log = None
        self.last_good = 0

    def check_arguments(self, resume, init_state, init_checkpoint) -> None:
        tc = self.tc
        check_precision(tc.precision, self.dist.device)  # fp16 on the CPU: naming the key
        if tc.freeze_perception:
            n1 = 0 if tc.end_to_end else (tc.epochs_stage1 or tc.steps_stage1)
            if not (n1 or resume or exists(init_state) or exists(init_checkpoint)):
                raise ValueError(
                    "train.freeze_perception: needs a trained perception (stage-1 steps, --init, "
                    "--resume or a warm start); without one stage 2 would plan on random features"
                )
        if resume and exists(init_checkpoint):
            raise ValueError(
                "--init starts a fresh run from a checkpoint's weights: not with --resume"
            )

    def build_model(self, model_factory, ckpt, init_checkpoint, init_state) -> nn.Module:
        """Seeds, then the model: from the resumed checkpoint, an --init checkpoint, a warm
        start's perception, or fresh."""
        torch.manual_seed(self.tc.seed)
        np.random.seed(self.tc.seed)
        random.seed(self.tc.seed)
        model = model_factory(self.cfg).to(self.dist.device)
        if exists(ckpt):
            load_weights(model, ckpt["model"], self.ckpt_dir / "last.pt", "the model of its config")
        elif exists(init_checkpoint):
            init = load_checkpoint(init_checkpoint)
            load_weights(model, init["model"], init_checkpoint, "the model of this run's config")
        elif exists(init_state):
            load_init_state(model, init_state)
        return model

    def load_data(self, data, data_dir, val_data) -> None:
        """The train split and (with ``train.eval_every``) the validate split, on every
        process (each evaluates its share of it)."""
        if data is None:
            if data_dir is None:
                raise ValueError("train: give data or data_dir")
            main_progress = self.progress and self.dist.main
            data = load_split(data_dir, "train", self.cfg, progress=main_progress)
        if self.tc.eval_every and val_data is None:
            val_data = _validate_split(data_dir, self.cfg, self.progress and self.dist.main)
        self.data, self.val_data = data, val_data

    def make_state(self, model: nn.Module, ckpt: dict | None) -> None:
        """The :class:`TrainState` of step 0, or of the resumed checkpoint."""
        tc, dist = self.tc, self.dist
        n_batches = len(epoch_batches(len(self.data), tc.batch_size, tc.seed, 0, 0, dist.world))
        plan = stage_plan(self.cfg, n_batches)
        if exists(ckpt) and ckpt["data_order"]["world"] != dist.world:
            raise CheckpointError(
                f"{self.ckpt_dir / 'last.pt'}: written by {ckpt['data_order']['world']} "
                f"process(es), resumed with {dist.world}: the data order would change (resume "
                "with the same --nproc_per_node)"
            )
        params = [p for p in model.parameters() if p.requires_grad]
        self.params = params
        self.state = state = TrainState(
            model=model,
            optimizer=self.make_optimizer(),
            plan=plan,
            params=params,
            scaler=GradScalerLike(tc.precision, dist.device),
        )
        if exists(ckpt):
            _restore(state, ckpt, self.ckpt_dir / "last.pt", tc.select_metric)
        self.last_good = state.step

    def make_optimizer(self) -> torch.optim.Optimizer:
        # On CUDA the fused kernel: one launch for all parameters and no host read of the step
        # counts. On the CPU torch's default implementation (the numbers of every CPU run).
        fused = True if self.dist.device.type == "cuda" else None
        tc = self.tc
        return torch.optim.AdamW(self.params, lr=tc.lr, weight_decay=tc.weight_decay, fused=fused)

    def open_log(self, ckpt: dict | None) -> None:
        if self.dist.main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self.cfg.save(self.run_dir / "config.yaml")
        resume_step = ckpt["step"] if exists(ckpt) else None
        self.log = RunLog(self.run_dir, enabled=self.dist.main, resume_step=resume_step)

    def save(self, *names: str) -> None:
        if not self.dist.main:
            return
        payload = self.state.payload(self.cfg, self.dist.world)
        for name in names:
            save_checkpoint(self.ckpt_dir / name, payload)

    def start(self, fresh: bool) -> None:
        """Step 0's checkpoint (a good one exists even if the first steps diverge), the
        progress bar, train mode and the data order from the state's cursor."""
        from tqdm import tqdm

        if fresh:
            self.save("last.pt")
            if self.dist.main:  # a best.pt of an earlier run in RUN is not this run's
                (self.ckpt_dir / "best.pt").unlink(missing_ok=True)
        st = self.state
        self.bar = tqdm(
            total=sum(n for _, n in st.plan),
            initial=st.step,
            desc="train",
            unit="step",
            disable=not (self.progress and self.dist.main),
        )
        st.model.train()
        self.batches = self._epoch(st.epoch)
        self.batch_iter = self.data.batches(self.batches[st.cursor :])
        self.t_start = time.perf_counter()

    def _epoch(self, epoch: int) -> list[list[int]]:
        tc, d = self.tc, self.dist
        return epoch_batches(len(self.data), tc.batch_size, tc.seed, epoch, d.rank, d.world)

    def done(self) -> bool:
        """Moves past finished stages (a fresh optimiser for each); whether all are done."""
        st = self.state
        while st.stage_idx < len(st.plan) and st.stage_step >= st.plan[st.stage_idx][1]:
            st.stage_idx, st.stage_step = st.stage_idx + 1, 0
            st.optimizer = self.make_optimizer()
        return st.stage_idx >= len(st.plan)

    def next_batch(self) -> dict:
        """The next batch of the fixed data order (a new epoch when this one is done)."""
        st = self.state
        if st.cursor >= len(self.batches):
            st.epoch, st.cursor = st.epoch + 1, 0
            self.batches = self._epoch(st.epoch)
            self.batch_iter = self._iter(self.batches)
        st.cursor += 1
        return to_device(next(self.batch_iter), self.dist.device)

    def _iter(self, lists):
        """The batches of ``lists``; while a frozen perception's features are cached, without
        the keys the step then never reads (``CACHED_DROP``: LiDAR, map; and the occupancy
        targets when those heads are frozen too)."""
        st = self.state
        if exists(st.cache) and hasattr(self.data, "samples"):
            drop = CACHED_DROP
            if getattr(getattr(st.model, "config", None), "occupancy_stage", 2) == 1:
                drop = drop + CACHED_DROP_OCCUPANCY
            return self.data.batches(lists, drop=drop)
        return self.data.batches(lists)

    def set_frozen(self, stage: int) -> None:
        """Freezes the perception in stage 2 with ``train.freeze_perception`` (and fills the
        F_p cache with ``train.feature_cache``)."""
        st, tc = self.state, self.tc
        frozen = stage == 2 and tc.freeze_perception
        if frozen == st.frozen:
            return
        if not hasattr(st.model, "freeze_perception"):
            raise ValueError("train.freeze_perception: this model has no perception to freeze")
        st.model.freeze_perception(frozen)
        st.frozen, st.cache = frozen, None
        if frozen and tc.feature_cache:
            fc = self.feature_cache
            st.cache = fc if exists(fc) else FeatureCache()
            st.cache.fill(st.model, self.data, self.dist.device, self.progress and self.dist.main)
            # the rest of this epoch's batches without what the cached step never reads
            self.batch_iter = self._iter(self.batches[st.cursor :])

    def step(self, stop: dict) -> None:
        """One optimiser step: learning rate, batch, :func:`train_step`, log, then validation
        and checkpoints where they fall."""
        st = self.state
        stage, stage_steps = st.plan[st.stage_idx]
        lr = cosine_lr(st.stage_step, stage_steps, self.cfg, stage)
        for group in st.optimizer.param_groups:
            group["lr"] = lr
        batch = self.next_batch()
        self.set_frozen(stage)
        record, stopping = train_step(st, batch, stage, self.cfg, self.dist, stop["signal"] != 0)
        st.step += 1
        st.stage_step += 1
        terms = record.pop("_terms")
        self.log.write({"step": st.step, "stage": stage, "lr": lr, **record})
        self.bar.update(1)
        if self.dist.main and self.progress:
            shown = {k: f"{v:.3g}" for k, v in list(terms.items())[:5]}
            self.bar.set_postfix(stage=stage, lr=f"{lr:.2e}", **shown)
        self.after_step(stage, st.stage_step >= stage_steps, stopping, stop)

    def after_step(self, stage: int, stage_end: bool, stopping: bool, stop: dict) -> None:
        """Validation (every process its share; best.pt), checkpoints, and the stop."""
        st, tc = self.state, self.tc
        validating = tc.eval_every > 0 and (st.step % tc.eval_every == 0 or stage_end)
        checkpointing = st.step % tc.checkpoint_every == 0 or stage_end or stopping
        if (validating or checkpointing) and not all(
            bool(torch.isfinite(p).all()) for p in self.params
        ):  # every process checks its (identical) parameters: an agreed stop
            raise mark_agreed(
                NonFiniteLoss(f"non-finite parameters after step {st.step} (stage {stage})")
            )
        if validating and validate(st, self.val_data, self.cfg, self.dist, self.log, stage):
            self.save("best.pt")
        if checkpointing:
            self.save("last.pt", *([f"stage{stage}.pt"] if stage_end else []))
            self.last_good = st.step
        if stopping:
            raise mark_agreed(
                Interrupted(
                    f"stopped by signal at step {st.step}; {self.ckpt_dir / 'last.pt'} holds it",
                    signum=stop["signal"] or signal.SIGTERM,
                )
            )

    def close(self) -> None:
        st = getattr(self, "state", None)
        if exists(st) and st.frozen:
            st.model.freeze_perception(False)
        if exists(self.bar):
            self.bar.close()
        if exists(self.log):
            self.log.close()

    def report(self) -> None:
        if self.dist.main and self.progress:
            total = sum(n for _, n in self.state.plan)
            dt = time.perf_counter() - self.t_start
            print(
                f"trained {total} steps in {dt:.0f} s; checkpoints in {self.ckpt_dir}",
                file=sys.stderr,
            )


def _restore(state: TrainState, ckpt: dict, path: Path, select_metric: str) -> None:
    """A resumed run's state from its checkpoint: step, stage, data order, optimiser (of an
    unfinished stage), RNG streams, and best.pt's entry (a changed select_metric starts a new
    selection)."""
    state.scaler.load_state_dict(ckpt.get("scaler") or {})
    state.step, state.stage_idx = ckpt["step"], ckpt["stage_index"]
    state.stage_step = ckpt["stage_step"]
    state.epoch, state.cursor = ckpt["data_order"]["epoch"], ckpt["data_order"]["batch"]
    plan = state.plan
    if state.stage_idx < len(plan) and state.stage_step < plan[state.stage_idx][1]:
        try:
            state.optimizer.load_state_dict(ckpt["optimizer"])
        except (ValueError, KeyError, RuntimeError) as e:
            text = str(e).strip()
            raise CheckpointError(
                f"{path}: optimiser state does not fit the model: "
                f"{text.splitlines()[0][:160] if text else repr(e)}"
            ) from None
    set_rng_state(ckpt["rng"])
    best = ckpt.get("best")
    state.best = best if exists(best) and best.get("metric") == select_metric else None


__all__ = [
    "FeatureCache",
    "TrainResult",
    "TrainState",
    "cosine_lr",
    "is_better",
    "load_init_state",
    "stage_plan",
    "train",
    "train_step",
    "validate",
]
