"""``riskmm train``: the two-stage training loop (paper Sec. IV, Implementation Details; DESIGN §7).

One plain loop, read top to bottom in :func:`train`: per optimiser step, set the learning rate,
take the next batch of the fixed data order, ``outputs = model(batch, stage)``, ``losses =
model.loss(outputs, batch)``, check that the loss is finite, backward, average the gradients over
the processes, clip, step, log, checkpoint.

Stages: stage 1 trains scenario awareness alone (``model(batch, stage=1)``: detection and
prediction heads), stage 2 the whole pipeline. ``train.end_to_end`` skips stage 1 and trains
stage 2 for ``steps_stage1 + steps_stage2`` steps (the same optimiser budget as the two-stage run,
the paper's Table III baseline). ``train.epochs_stage*`` replace the step counts with ``epochs ×
batches per epoch``.

Optimiser and schedule: each stage is its own AdamW run (``train.lr``, ``train.weight_decay``) with
its own schedule: linear warm-up over ``train.warmup_steps``, then cosine annealing from ``lr`` to
``lr_min_ratio × lr`` at the stage's last step. The optimiser is rebuilt at the start of stage 2
(stage 1's moments belong to a different objective).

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
stage ends. Checkpoints are written atomically (temporary file, fsync, rename, fsync of the
folder) and hold the model, optimiser, schedule, data order and RNG states (torch, numpy, python,
CUDA), all loadable with ``torch.load(weights_only=True)``. A fresh run also writes ``last.pt`` at
step 0, so a run that diverges early still leaves a loadable, finite checkpoint.

Resume (``--resume``): loads ``checkpoints/last.pt`` and its config (``--set`` overrides still
apply, e.g. to extend ``train.steps_stage2``), cuts ``log.jsonl`` back to the checkpoint's step
and purges later TensorBoard events, then continues: on the CPU the logged losses equal those of
an uninterrupted run exactly.

Stops: a non-finite loss or gradient norm (or non-finite parameters after a step, or an op that
refuses NaN / inf inputs inside the model, e.g. the MPC's cost weights) ends training
with :class:`NonFiniteLoss` (the CLI prints one line and exits 3); ``last.pt`` is not overwritten,
so it stays the last good one. SIGTERM (and SIGINT) finish the current step, write ``last.pt`` and
end with :class:`Interrupted` (the CLI exits 143). Under torchrun the stop decision is agreed by
all processes (it rides on the per-step loss all-reduce), so no process waits on a dead peer.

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

import json
import math
import os
import random
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from riskmm.config import Config, config_from_dict, load_config

CHECKPOINT_FORMAT = "riskmm-checkpoint"
CHECKPOINT_VERSION = 1
EXIT_BAD_INPUT = 2
EXIT_NON_FINITE = 3
EXIT_INTERRUPTED = 128 + signal.SIGTERM


class NonFiniteLoss(RuntimeError):
    """Training stopped on a non-finite loss, gradient or parameter; the message is one line."""


class Interrupted(RuntimeError):
    """Training stopped on SIGTERM / SIGINT after writing ``last.pt``."""


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated or not a riskmm checkpoint; names the file."""


def exists(v) -> bool:
    return v is not None


# --------------------------------------------------------------------------------------------
# Samples and data order


class SampleSource:
    """The samples of one split: ``len(source)`` samples, ``source.batch(indices)`` a collated
    batch of those samples (ordered as given), ``source.batches(lists)`` an iterator over several.

    ``in_memory=True`` builds every sample once (with a progress bar) and collates from the list;
    otherwise each batch is built when asked, by a DataLoader with ``num_workers`` workers when
    iterating with :meth:`batches`."""

    def __init__(self, dataset, *, in_memory: bool, num_workers: int = 0, progress: bool = False):
        from riskmm.data import collate

        self.dataset = dataset
        self.collate = collate
        self.num_workers = num_workers
        self.samples: list[dict] | None = None
        if in_memory:
            from tqdm import tqdm

            self.samples = [
                dataset[i]
                for i in tqdm(
                    range(len(dataset)),
                    desc="building samples",
                    unit="sample",
                    disable=not progress,
                )
            ]

    def __len__(self) -> int:
        return len(self.samples) if exists(self.samples) else len(self.dataset)

    def batch(self, indices: Sequence[int]) -> dict:
        if exists(self.samples):
            return self.collate([self.samples[i] for i in indices])
        return self.collate([self.dataset[i] for i in indices])

    def batches(self, lists: Sequence[Sequence[int]]) -> Iterator[dict]:
        if exists(self.samples) or self.num_workers == 0:
            for indices in lists:
                yield self.batch(indices)
            return
        from torch.utils.data import DataLoader

        loader = DataLoader(
            self.dataset,
            batch_sampler=[list(map(int, b)) for b in lists],
            collate_fn=self.collate,
            num_workers=self.num_workers,
        )
        yield from loader


def load_split(
    root: str | os.PathLike, split: str, cfg: Config, *, progress: bool = False
) -> SampleSource:
    """The samples of ``split`` under ``root`` (V2XPnP-Seq layout) for ``cfg.data``."""
    from riskmm.data import V2XSampleDataset

    dataset = V2XSampleDataset(root, split, cfg.data)
    if len(dataset) == 0:
        raise ValueError(f"{os.fspath(root)}: no samples in split {split!r}")
    return SampleSource(
        dataset,
        in_memory=cfg.train.in_memory,
        num_workers=cfg.train.num_workers,
        progress=progress,
    )


def epoch_batches(
    n: int, batch_size: int, seed: int, epoch: int, rank: int = 0, world: int = 1
) -> list[list[int]]:
    """The batches (lists of sample indices) process ``rank`` of ``world`` visits in ``epoch``
    (module docstring: a seeded permutation, split as ``DistributedSampler`` does)."""
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    total = math.ceil(n / world) * world
    if total > n:
        perm = np.concatenate([perm, np.resize(perm, total - n)])
    mine = perm[rank::world].tolist()
    return [mine[i : i + batch_size] for i in range(0, len(mine), batch_size)]


def stage_plan(cfg: Config, batches_per_epoch: int) -> list[tuple[int, int]]:
    """``[(stage, optimiser steps), ...]``: stage 1 then 2, or stage 2 alone (end_to_end)."""
    tc = cfg.train
    n1 = tc.epochs_stage1 * batches_per_epoch if exists(tc.epochs_stage1) else tc.steps_stage1
    n2 = tc.epochs_stage2 * batches_per_epoch if exists(tc.epochs_stage2) else tc.steps_stage2
    if tc.end_to_end:
        return [(2, n1 + n2)]
    return [(1, n1), (2, n2)]


def cosine_lr(stage_step: int, stage_steps: int, cfg: Config) -> float:
    """Learning rate of the ``stage_step``-th step (0-based) of a stage of ``stage_steps``:
    linear warm-up, then cosine from ``lr`` down to ``lr_min_ratio × lr`` at the last step."""
    tc = cfg.train
    lr_min = tc.lr * tc.lr_min_ratio
    if stage_step < tc.warmup_steps:
        return tc.lr * (stage_step + 1) / (tc.warmup_steps + 1)
    span = max(stage_steps - 1 - tc.warmup_steps, 1)
    progress = min(max(stage_step - tc.warmup_steps, 0) / span, 1.0)
    return lr_min + 0.5 * (tc.lr - lr_min) * (1.0 + math.cos(math.pi * progress))


# --------------------------------------------------------------------------------------------
# Model, device, distributed


def build_model(cfg: Config) -> nn.Module:
    """The model the config names: :class:`riskmm.models.RiskMM` (``model.fusion`` and
    ``model.planner`` pick the variants)."""
    from riskmm.models import RiskMM

    return RiskMM(cfg.model, cfg.data)


@dataclass
class Dist:
    """This process's place in a torchrun job (rank 0 of 1 when not distributed)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def _gloo_on_loopback_for_one_host(world: int) -> None:
    """A gloo job whose processes all run on this host (``LOCAL_WORLD_SIZE == WORLD_SIZE``, as
    under ``torchrun --standalone``) talks over the loopback interface unless the user chose one
    with ``GLOO_SOCKET_IFNAME``: gloo otherwise binds to what the host name resolves to, which in
    some containers is an address other processes cannot reach."""
    if "GLOO_SOCKET_IFNAME" in os.environ or int(os.environ.get("LOCAL_WORLD_SIZE", "0")) != world:
        return
    import socket

    try:
        names = [name for _, name in socket.if_nameindex()]
    except OSError:
        return
    loop = next((n for n in names if n in ("lo", "lo0")), None)
    if loop is not None:
        os.environ["GLOO_SOCKET_IFNAME"] = loop


def setup_distributed(device: str | None = None) -> Dist:
    """Joins the torchrun job given by ``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK`` (gloo on the
    CPU, nccl on GPUs), or returns a single-process :class:`Dist`."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    want_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if want_cuda:
        dev = torch.device("cuda", local) if device in (None, "cuda") else torch.device(device)
    else:
        dev = torch.device("cpu")
    if world > 1:
        import torch.distributed as td

        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        if not td.is_initialized():
            if dev.type == "cpu":
                _gloo_on_loopback_for_one_host(world)
            td.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Dist(rank, world, local, dev)


def to_device(batch: dict, device: torch.device) -> dict:
    if device.type == "cpu":
        return batch
    return {
        k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()
    }


def _all_reduce_sum(t: torch.Tensor, dist: Dist) -> torch.Tensor:
    if dist.active:
        import torch.distributed as td

        td.all_reduce(t, op=td.ReduceOp.SUM)
    return t


def average_gradients(params: Sequence[nn.Parameter], dist: Dist) -> None:
    """Averages ``.grad`` over the processes with one all-reduce of their concatenation; a
    parameter that has no gradient on any process keeps ``grad = None``."""
    if not dist.active:
        return
    flat = [p.grad.reshape(-1) if exists(p.grad) else p.new_zeros(p.numel()) for p in params]
    has = torch.tensor([exists(p.grad) for p in params], dtype=flat[0].dtype, device=flat[0].device)
    buf = _all_reduce_sum(torch.cat([*flat, has]), dist)
    seen = buf[-len(params) :]
    offset = 0
    for i, p in enumerate(params):
        n = p.numel()
        if seen[i] > 0:
            p.grad = (buf[offset : offset + n] / dist.world).view_as(p).clone()
        offset += n


def broadcast_parameters(model: nn.Module, dist: Dist) -> None:
    if dist.active:
        import torch.distributed as td

        for t in [*model.parameters(), *model.buffers()]:
            td.broadcast(t.data, 0)


# --------------------------------------------------------------------------------------------
# Checkpoints


def _rng_state() -> dict:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [
            np_state[0],
            np_state[1].tolist(),
            int(np_state[2]),
            int(np_state[3]),
            float(np_state[4]),
        ],
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n[0], np.array(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | os.PathLike, payload: dict) -> None:
    """Writes ``payload`` to ``path`` atomically: a temporary file in the same folder, fsync,
    rename over ``path``, fsync of the folder. A crash leaves the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """A riskmm checkpoint, or :class:`CheckpointError` naming the file (missing, truncated or
    corrupt, or a file that is not a riskmm checkpoint)."""
    name = os.fspath(path)
    if not os.path.isfile(name):
        raise CheckpointError(f"{name}: no such checkpoint file")
    try:
        ckpt = torch.load(name, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises several types for a damaged zip / pickle
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(
            f"{name}: cannot be read as a checkpoint (truncated or corrupt?): {first[:160]}"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{name}: not a riskmm checkpoint (no '{CHECKPOINT_FORMAT}' marker)")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{name}: checkpoint version {ckpt.get('version')!r}, this riskmm reads "
            f"{CHECKPOINT_VERSION}"
        )
    for key in ("config", "model", "step"):
        if key not in ckpt:
            raise CheckpointError(f"{name}: checkpoint lacks {key!r}")
    return ckpt


def model_from_checkpoint(
    path: str | os.PathLike,
    overrides: Sequence[str] = (),
    *,
    device: torch.device | str = "cpu",
    model_factory: Callable[[Config], nn.Module] = build_model,
) -> tuple[nn.Module, Config, dict]:
    """``(model in eval mode, config, checkpoint)``: the checkpoint's config with ``overrides``
    applied (e.g. ``data.pos_noise_std=0.4``), its weights loaded. A state dict that does not fit
    the model is a :class:`CheckpointError` too."""
    ckpt = load_checkpoint(path, map_location=device)
    cfg = config_with_overrides(ckpt["config"], overrides)
    model = model_factory(cfg).to(device)
    try:
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, KeyError) as e:
        first = str(e).strip().splitlines()[0]
        raise CheckpointError(
            f"{os.fspath(path)}: weights do not fit the model of its config: {first[:160]}"
        ) from None
    model.eval()
    return model, cfg, ckpt


def config_with_overrides(raw: dict, overrides: Sequence[str]) -> Config:
    """A :class:`Config` from a saved config dict with ``section.key=value`` overrides."""
    import yaml

    base = config_from_dict(raw)
    if not overrides:
        return base
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        yaml.safe_dump(base.to_dict(), f)
    try:
        return load_config(f.name, list(overrides))
    finally:
        os.unlink(f.name)


# --------------------------------------------------------------------------------------------
# Logging


class RunLog:
    """``log.jsonl`` and TensorBoard scalars of a run (rank 0 only; other ranks get a no-op)."""

    def __init__(self, run_dir: Path, *, enabled: bool, resume_step: int | None):
        self.enabled = enabled
        self.file = None
        self.tb = None
        if not enabled:
            return
        path = run_dir / "log.jsonl"
        if exists(resume_step) and path.exists():
            # Keep the steps the checkpoint has seen, drop those after it (they are redone).
            lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
            kept = [ln for ln in lines if json.loads(ln)["step"] <= resume_step]
            path.write_text("".join(ln + "\n" for ln in kept))
        elif path.exists():
            path.unlink()
        self.file = open(path, "a")
        try:
            from torch.utils.tensorboard import SummaryWriter

            purge = resume_step + 1 if exists(resume_step) else None
            self.tb = SummaryWriter(os.fspath(run_dir / "tb"), purge_step=purge)
        except ImportError:  # tensorboard is a dependency; keep training without it if absent
            self.tb = None

    def write(self, record: dict) -> None:
        if not self.enabled:
            return
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if exists(self.tb):
            for k, v in record.items():
                if k != "step" and isinstance(v, int | float):
                    self.tb.add_scalar(f"train/{k}", v, record["step"])

    def close(self) -> None:
        if exists(self.file):
            self.file.close()
        if exists(self.tb):
            self.tb.close()


def mpc_failure_count(outputs: dict) -> float | None:
    """MPC problems of this forward that did not end optimal: ``outputs["mpc_failures"]`` if the
    model reports it, else the count of ``plan_status != 0``; None without a planner."""
    if "mpc_failures" in outputs:
        return float(outputs["mpc_failures"])
    if "plan_status" in outputs:
        return float((outputs["plan_status"] != 0).sum())
    return None


def _one_line(terms: dict[str, float]) -> str:
    bad = [f"{k}={v}" for k, v in terms.items() if not math.isfinite(v)]
    return ", ".join(bad[:6])


# --------------------------------------------------------------------------------------------
# The loop


@dataclass
class TrainResult:
    model: nn.Module
    config: Config
    step: int
    run_dir: Path


def train(
    cfg: Config,
    run_dir: str | os.PathLike,
    *,
    data: SampleSource | None = None,
    data_dir: str | os.PathLike | None = None,
    resume: bool = False,
    model_factory: Callable[[Config], nn.Module] = build_model,
    progress: bool = True,
    dist: Dist | None = None,
    handle_signals: bool = True,
    init_state: dict | None = None,
) -> TrainResult:
    """Trains per the module docstring and returns the trained model.

    Args:
        cfg: the configuration (on ``resume`` the checkpoint's, see :func:`resume_config`).
        run_dir: RUN (created).
        data: the training samples; or ``data_dir``, whose ``train`` split is loaded.
        resume: continue from ``RUN/checkpoints/last.pt``.
        model_factory: builds the model from the config (:func:`build_model`).
        dist: the torchrun place of this process (:func:`setup_distributed`; default: alone).
        init_state: a fresh run starts from these weights where names and shapes match the
            model (e.g. another variant's ``stage1.pt`` model state, to share its scenario
            awareness); the others keep their initialisation.

    Raises:
        NonFiniteLoss, Interrupted: see the module docstring.
    """
    dist = dist or Dist()
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "checkpoints"
    tc = cfg.train
    if exists(tc.num_threads):
        torch.set_num_threads(tc.num_threads)

    # ---- determinism: on the CPU some accumulating index ops (scatter / index_put with
    # accumulate) otherwise sum in a thread-dependent order, and runs drift by an ulp per step.
    was_deterministic = torch.are_deterministic_algorithms_enabled()
    was_warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    if dist.device.type == "cpu":
        torch.use_deterministic_algorithms(True, warn_only=True)

    # ---- resume point, seeds, model
    ckpt = load_checkpoint(ckpt_dir / "last.pt") if resume else None
    torch.manual_seed(tc.seed)
    np.random.seed(tc.seed)
    random.seed(tc.seed)
    model = model_factory(cfg).to(dist.device)
    if exists(ckpt):
        model.load_state_dict(ckpt["model"])
    elif exists(init_state):
        own = model.state_dict()
        fit = {k: v for k, v in init_state.items() if k in own and own[k].shape == v.shape}
        model.load_state_dict(fit, strict=False)
    broadcast_parameters(model, dist)
    params = [p for p in model.parameters() if p.requires_grad]

    if data is None:
        if data_dir is None:
            raise ValueError("train: give data or data_dir")
        data = load_split(data_dir, "train", cfg, progress=progress and dist.main)
    batches_per_epoch = len(epoch_batches(len(data), tc.batch_size, tc.seed, 0, 0, dist.world))
    plan = stage_plan(cfg, batches_per_epoch)
    total_steps = sum(n for _, n in plan)

    if dist.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        cfg.save(run_dir / "config.yaml")
    log = RunLog(run_dir, enabled=dist.main, resume_step=ckpt["step"] if exists(ckpt) else None)

    # ---- where we are: global step, stage index, step within the stage, data cursor
    step, stage_idx, stage_step = 0, 0, 0
    epoch, cursor = 0, 0
    if exists(ckpt):
        if ckpt["data_order"]["world"] != dist.world:
            raise ValueError(
                f"{ckpt_dir / 'last.pt'}: written by {ckpt['data_order']['world']} process(es), "
                f"resumed with {dist.world}: the data order would change (resume with the same "
                "--nproc_per_node)"
            )
        step, stage_idx, stage_step = ckpt["step"], ckpt["stage_index"], ckpt["stage_step"]
        epoch, cursor = ckpt["data_order"]["epoch"], ckpt["data_order"]["batch"]

    def make_optimizer():
        return torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)

    optimizer = make_optimizer()
    if exists(ckpt) and stage_idx < len(plan) and stage_step < plan[stage_idx][1]:
        optimizer.load_state_dict(ckpt["optimizer"])
    if exists(ckpt):
        _set_rng_state(ckpt["rng"])

    def checkpoint_payload() -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": cfg.to_dict(),
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "schedule": {
                "kind": "cosine",
                "stage": plan[min(stage_idx, len(plan) - 1)][0],
                "stage_step": stage_step,
                "stage_steps": plan[min(stage_idx, len(plan) - 1)][1],
                "lr": tc.lr,
                "lr_min_ratio": tc.lr_min_ratio,
                "warmup_steps": tc.warmup_steps,
            },
            "data_order": {"epoch": epoch, "batch": cursor, "seed": tc.seed, "world": dist.world},
            "rng": _rng_state(),
            "step": step,
            "stage_index": stage_idx,
            "stage_step": stage_step,
        }

    def save(*names: str) -> None:
        if not dist.main:
            return
        payload = checkpoint_payload()
        for name in names:
            save_checkpoint(ckpt_dir / name, payload)

    # ---- signals: finish the step, checkpoint, stop
    stop = {"signal": 0}
    old_handlers = {}
    if handle_signals:

        def on_signal(signum, frame):
            stop["signal"] = signum

        for sig in (signal.SIGTERM, signal.SIGINT):
            old_handlers[sig] = signal.signal(sig, on_signal)

    if not exists(ckpt):
        save("last.pt")  # step 0: a good checkpoint exists even if the first steps diverge
    last_good = step

    from tqdm import tqdm

    bar = tqdm(
        total=total_steps,
        initial=step,
        desc="train",
        unit="step",
        disable=not (progress and dist.main),
    )
    model.train()
    batches = epoch_batches(len(data), tc.batch_size, tc.seed, epoch, dist.rank, dist.world)
    batch_iter = data.batches(batches[cursor:])
    t_start = time.perf_counter()
    try:
        while stage_idx < len(plan):
            stage, stage_steps = plan[stage_idx]
            if stage_step >= stage_steps:  # stage done (also: resumed at its end)
                stage_idx, stage_step = stage_idx + 1, 0
                optimizer = make_optimizer()
                continue

            # learning rate of this step
            lr = cosine_lr(stage_step, stage_steps, cfg)
            for group in optimizer.param_groups:
                group["lr"] = lr

            # next batch of the fixed order
            if cursor >= len(batches):
                epoch, cursor = epoch + 1, 0
                batches = epoch_batches(
                    len(data), tc.batch_size, tc.seed, epoch, dist.rank, dist.world
                )
                batch_iter = data.batches(batches)
            batch = to_device(next(batch_iter), dist.device)
            cursor += 1

            # forward, loss
            try:
                outputs = model(batch, stage=stage)
                losses = model.loss(outputs, batch)
            except ValueError as e:
                # A diverged network hands NaN / inf to an op that checks its inputs (the MPC
                # refuses a non-finite Q): that is the same stop as a non-finite loss.
                if "NaN or inf" not in str(e):
                    raise
                raise NonFiniteLoss(
                    f"non-finite values inside the model at step {step + 1} (stage {stage}): "
                    f"{str(e).splitlines()[0][:120]}"
                ) from None
            names = ["total", *sorted(k for k in losses if k != "total")]
            mpc_failures = mpc_failure_count(outputs)
            report = torch.stack([losses[k].detach().float().reshape(()) for k in names])
            extra = [
                float(mpc_failures) if exists(mpc_failures) else 0.0,
                float(stop["signal"] != 0),
            ]
            report = torch.cat([report, report.new_tensor(extra)])
            report = _all_reduce_sum(report, dist)  # one all-reduce: losses, failures, stop flag
            terms = {
                k: float(v) / dist.world
                for k, v in zip(names, report[: len(names)].tolist(), strict=True)
            }
            if not all(math.isfinite(v) for v in terms.values()):
                raise NonFiniteLoss(
                    f"non-finite loss at step {step + 1} (stage {stage}): {_one_line(terms)}"
                )

            # backward, gradient average, clip, step
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            average_gradients(params, dist)
            grads = [p.grad for p in params if exists(p.grad)]
            if exists(tc.grad_clip):
                grad_norm = float(torch.nn.utils.clip_grad_norm_(params, tc.grad_clip))
            else:
                grad_norm = (
                    float(
                        torch.linalg.vector_norm(
                            torch.stack([torch.linalg.vector_norm(g) for g in grads])
                        )
                    )
                    if grads
                    else 0.0
                )
            if not math.isfinite(grad_norm):
                raise NonFiniteLoss(
                    f"non-finite gradient norm at step {step + 1} (stage {stage}), loss "
                    f"{terms['total']:.4g}"
                )
            optimizer.step()
            step += 1
            stage_step += 1

            # log
            record = {"step": step, "stage": stage, "lr": lr, "loss": terms["total"]}
            record.update({f"loss_{k}": v for k, v in terms.items() if k != "total"})
            record["grad_norm"] = grad_norm
            if exists(mpc_failures):
                record["mpc_failures"] = report[len(names)].item()
            log.write(record)
            bar.update(1)
            if dist.main and progress:
                shown = {k: f"{v:.3g}" for k, v in list(terms.items())[:5]}
                bar.set_postfix(stage=stage, lr=f"{lr:.2e}", **shown)

            # checkpoint
            stopping = report[-1].item() > 0
            stage_end = stage_step >= stage_steps
            if step % tc.checkpoint_every == 0 or stage_end or stopping:
                if not all(bool(torch.isfinite(p).all()) for p in params):
                    raise NonFiniteLoss(f"non-finite parameters after step {step} (stage {stage})")
                save("last.pt", *([f"stage{stage}.pt"] if stage_end else []))
                last_good = step
            if stopping:
                raise Interrupted(
                    f"stopped by signal at step {step}; resume with --resume "
                    f"({ckpt_dir / 'last.pt'})"
                )
    except NonFiniteLoss as e:
        raise NonFiniteLoss(
            f"{e}; {ckpt_dir / 'last.pt'} is the last good checkpoint (step {last_good})"
        ) from None
    finally:
        bar.close()
        log.close()
        torch.use_deterministic_algorithms(was_deterministic, warn_only=was_warn_only)
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    if dist.main and progress:
        dt = time.perf_counter() - t_start
        print(
            f"trained {total_steps} steps in {dt:.0f} s; checkpoints in {ckpt_dir}", file=sys.stderr
        )
    return TrainResult(model=model, config=cfg, step=step, run_dir=run_dir)


def resume_config(run_dir: str | os.PathLike, overrides: Sequence[str] = ()) -> Config:
    """The config of the run's ``last.pt`` with ``overrides`` applied."""
    ckpt = load_checkpoint(Path(run_dir) / "checkpoints" / "last.pt")
    return config_with_overrides(ckpt["config"], overrides)


# --------------------------------------------------------------------------------------------
# CLI


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train RiskMM (stage 1 then stage 2) on a V2XPnP-Seq-layout data set",
        description="Trains stage 1 (scenario awareness) then stage 2 (the whole pipeline), or "
        "end to end (train.end_to_end), on DIR/train. Writes RUN/config.yaml, RUN/log.jsonl, "
        "RUN/tb/ and RUN/checkpoints/{last,stage1,stage2}.pt. Exit codes: 2 bad input, 3 "
        "non-finite loss (last.pt stays the last good checkpoint), 143 stopped by SIGTERM "
        "(continue with --resume). Multi-GPU / multi-process: torchrun --nproc_per_node=N -m "
        "riskmm train ...",
    )
    p.add_argument("--config", default="demo", help="shipped config name (demo, paper) or YAML")
    p.add_argument("--data", required=True, metavar="DIR", help="data set root")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. train.lr=1e-3 (repeatable)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue RUN from checkpoints/last.pt (its config; --set still applies)",
    )
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if present)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(handler=run_cli)


def run_cli(args, model_factory: Callable[[Config], nn.Module] = build_model) -> int:
    """The ``riskmm train`` command (``model_factory`` lets tests train a small model)."""
    try:
        if args.resume:
            cfg = resume_config(args.out, args.set)
        else:
            cfg = load_config(args.config, args.set)
    except (ValueError, CheckpointError) as e:
        print(f"riskmm train: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    dist = setup_distributed(args.device)
    try:
        train(
            cfg,
            args.out,
            data_dir=args.data,
            resume=args.resume,
            model_factory=model_factory,
            progress=not args.no_progress,
            dist=dist,
        )
    except NonFiniteLoss as e:
        if dist.main:
            print(f"riskmm train: stopped: {e}", file=sys.stderr)
        return EXIT_NON_FINITE
    except Interrupted as e:
        if dist.main:
            print(f"riskmm train: {e}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (ValueError, CheckpointError, FileNotFoundError) as e:
        print(f"riskmm train: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        if dist.active:
            import torch.distributed as td

            if td.is_initialized():
                td.destroy_process_group()
    return 0


__all__ = [
    "CheckpointError",
    "Dist",
    "Interrupted",
    "NonFiniteLoss",
    "SampleSource",
    "TrainResult",
    "build_model",
    "cosine_lr",
    "epoch_batches",
    "load_checkpoint",
    "load_split",
    "model_from_checkpoint",
    "save_checkpoint",
    "setup_distributed",
    "stage_plan",
    "train",
]
