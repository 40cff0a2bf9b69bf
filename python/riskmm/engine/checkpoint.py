"""Checkpoints: atomic writes, the format marker, loading a model from one (DESIGN §7).

A checkpoint is a dict loadable with ``torch.load(weights_only=True)``: ``format`` =
``"riskmm-checkpoint"``, ``version``, ``config`` (plain dict), ``model``, ``optimizer``,
``schedule``, ``data_order``, ``rng`` (torch, numpy, python, CUDA), ``step``, ``stage_index``,
``stage_step``. Every failure to read one is a :class:`riskmm.errors.CheckpointError` naming the
file. Evaluation and figures use this module without importing the training loop.
"""

from __future__ import annotations

import os
import random
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from riskmm.config import Config, apply_overrides
from riskmm.errors import CheckpointError

CHECKPOINT_FORMAT = "riskmm-checkpoint"
CHECKPOINT_VERSION = 1


def build_model(cfg: Config) -> nn.Module:
    """The model the config names (:func:`riskmm.models.build_model`)."""
    from riskmm.models import build_model as build

    return build(cfg)


def rng_state() -> dict:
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


def set_rng_state(state: dict) -> None:
    """Restores :func:`rng_state`'s states. A checkpoint written on a GPU machine also resumes on
    a machine without CUDA (its ``cuda`` states are then skipped; on fewer GPUs the extra ones
    are), and states that a ``map_location`` moved onto a GPU are taken back to the CPU."""
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state((n[0], np.array(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        for i, s in enumerate(state["cuda"][: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(s.cpu(), i)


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
    cfg = config_with_overrides(migrate_config(ckpt["config"]), overrides)
    model = model_factory(cfg).to(device)
    load_weights(model, ckpt["model"], path, "the model of its config")
    model.eval()
    return model, cfg, ckpt


def load_weights(
    model: nn.Module, state: dict, path: str | os.PathLike, what: str = "the model"
) -> None:
    """Loads the state dict ``state`` (from the checkpoint ``path``) into ``model``, every
    tensor: a missing, extra or differently shaped one is a :class:`CheckpointError` naming the
    file and the first such tensors (``what`` names the model in the message)."""
    name = os.fspath(path)
    if not isinstance(state, dict):
        raise CheckpointError(f"{name}: its 'model' entry is not a state dict")
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    extra = [k for k in state if k not in own]
    shapes = [
        f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
        for k in own
        if k in state and torch.is_tensor(state[k]) and state[k].shape != own[k].shape
    ]
    problems = []
    if missing:
        problems.append(f"missing {', '.join(missing[:3])}")
    if extra:
        problems.append(f"unexpected {', '.join(extra[:3])}")
    if shapes:
        problems.append(f"shape of {', '.join(shapes[:2])}")
    if not problems:
        try:
            model.load_state_dict(state)
        except (RuntimeError, KeyError, TypeError) as e:
            problems = [str(e).strip().splitlines()[0][:160] if str(e).strip() else repr(e)]
    if problems:
        raise CheckpointError(f"{name}: weights do not fit {what}: {'; '.join(problems)}")


def perception_fingerprint(model: nn.Module) -> tuple:
    """A fingerprint of a model's perception weights (:meth:`RiskMM.perception_modules`):
    caches of F_p are valid only for the perception that filled them."""
    prefixes = tuple(f"{n}." for n in getattr(model, "PERCEPTION", ()))
    acc = []
    for k, v in model.state_dict().items():
        if k.startswith(prefixes) and v.is_floating_point():
            acc.append((k, float(v.double().sum()), float(v.double().square().sum())))
    return tuple(acc)


def migrate_config(raw: dict) -> dict:
    """A checkpoint's config dict brought to this riskmm's meaning of its keys. Before the
    planner levers (no ``model.route_command`` key), ``model.planner = cnn`` was the CNN that
    corrects the constant-velocity rollout, today's ``cnn_residual``: such a checkpoint keeps
    planning what it was trained to plan."""
    model = raw.get("model") if isinstance(raw, dict) else None
    if isinstance(model, dict) and "route_command" not in model and model.get("planner") == "cnn":
        raw = {**raw, "model": {**model, "planner": "cnn_residual"}}
    return raw


def config_with_overrides(raw: dict, overrides: Sequence[str]) -> Config:
    """A :class:`Config` from a saved config dict with ``section.key=value`` overrides
    (:func:`riskmm.config.apply_overrides`)."""
    return apply_overrides(raw, overrides)


def resume_config(run_dir: str | os.PathLike, overrides: Sequence[str] = ()) -> Config:
    """The config of the run's ``last.pt`` with ``overrides`` applied."""
    ckpt = load_checkpoint(Path(run_dir) / "checkpoints" / "last.pt")
    return config_with_overrides(migrate_config(ckpt["config"]), overrides)


_rng_state, _set_rng_state = rng_state, set_rng_state  # the loop's names before the move

__all__ = [
    "perception_fingerprint",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "build_model",
    "config_with_overrides",
    "load_checkpoint",
    "load_weights",
    "model_from_checkpoint",
    "resume_config",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
]
