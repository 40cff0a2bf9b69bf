"""``riskmm.train``: the names the training loop had before it moved to :mod:`riskmm.engine`
(kept so existing imports keep working; new code imports from ``riskmm.engine``)."""

from riskmm.cli.train import add_parser, run_cli
from riskmm.engine.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    build_model,
    config_with_overrides,
    load_checkpoint,
    model_from_checkpoint,
    resume_config,
    save_checkpoint,
)
from riskmm.engine.distributed import (
    Dist,
    average_gradients,
    broadcast_parameters,
    setup_distributed,
    to_device,
)
from riskmm.engine.loop import TrainResult, TrainState, cosine_lr, stage_plan, train, train_step
from riskmm.engine.runlog import RunLog, mpc_failure_count
from riskmm.engine.source import SampleSource, epoch_batches, load_split
from riskmm.errors import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_NON_FINITE,
    CheckpointError,
    Interrupted,
    NonFiniteLoss,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "EXIT_BAD_INPUT",
    "EXIT_INTERRUPTED",
    "EXIT_NON_FINITE",
    "CheckpointError",
    "Dist",
    "Interrupted",
    "NonFiniteLoss",
    "RunLog",
    "SampleSource",
    "TrainResult",
    "TrainState",
    "add_parser",
    "average_gradients",
    "broadcast_parameters",
    "build_model",
    "config_with_overrides",
    "cosine_lr",
    "epoch_batches",
    "load_checkpoint",
    "load_split",
    "model_from_checkpoint",
    "mpc_failure_count",
    "resume_config",
    "run_cli",
    "save_checkpoint",
    "setup_distributed",
    "stage_plan",
    "to_device",
    "train",
    "train_step",
]
