"""The engine: the training loop and what it shares with evaluation, each in its own small module.

* :mod:`riskmm.engine.loop`: :func:`train` (a plain loop over :func:`train_step` with one
  :class:`TrainState`), the stage plan and the learning-rate schedule;
* :mod:`riskmm.engine.source`: the samples of a split and the fixed data order;
* :mod:`riskmm.engine.distributed`: torchrun place, device moves, gradient averaging;
* :mod:`riskmm.engine.checkpoint`: atomic checkpoints, loading a model from one;
* :mod:`riskmm.engine.runlog`: ``log.jsonl`` + TensorBoard;
* :mod:`riskmm.engine.evaluation`: every metric of DESIGN §7 and the robustness sweep.

Evaluation imports checkpoint / source / distributed / runlog, never the loop.
"""

import importlib

# Names -> submodule, loaded on first use: ``import riskmm.engine.evaluation`` then does not import
# the training loop (evaluation needs checkpoint / source / distributed / runlog only).
_EXPORTS = {
    "checkpoint": (
        "CHECKPOINT_FORMAT",
        "CHECKPOINT_VERSION",
        "build_model",
        "config_with_overrides",
        "load_checkpoint",
        "model_from_checkpoint",
        "resume_config",
        "save_checkpoint",
    ),
    "distributed": (
        "Dist",
        "average_gradients",
        "broadcast_parameters",
        "setup_distributed",
        "to_device",
    ),
    "evaluation": ("METRICS", "SWEEP_GRID", "evaluate", "sweep"),
    "loop": ("TrainResult", "TrainState", "cosine_lr", "stage_plan", "train", "train_step"),
    "runlog": ("RunLog", "mpc_failure_count"),
    "source": ("SampleSource", "epoch_batches", "load_split"),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f"riskmm.engine.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'riskmm.engine' has no attribute {name!r}")


__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "METRICS",
    "SWEEP_GRID",
    "Dist",
    "RunLog",
    "SampleSource",
    "TrainResult",
    "TrainState",
    "average_gradients",
    "broadcast_parameters",
    "build_model",
    "config_with_overrides",
    "cosine_lr",
    "epoch_batches",
    "evaluate",
    "load_checkpoint",
    "load_split",
    "model_from_checkpoint",
    "mpc_failure_count",
    "resume_config",
    "save_checkpoint",
    "setup_distributed",
    "stage_plan",
    "sweep",
    "to_device",
    "train",
    "train_step",
]
