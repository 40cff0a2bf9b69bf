"""Float32 islands for mixed-precision training (``train.precision``; ``riskmm.engine.precision``).

Under ``torch.autocast`` (bf16 / fp16) the convolutions, linear layers and matmuls of the model
run in the low precision; the parts whose numbers need float32 run in a *float32 island*: a
function decorated with :func:`float32_island` sees every float16 / bfloat16 tensor of its
arguments (also inside dicts, lists and tuples) widened to float32 and runs with autocast off, so
its own matmuls and its outputs are float32 too (gradients flow back through the widening into the
low-precision graph). Outside autocast, with float32 / float64 inputs, the decorator changes
nothing: the same objects are passed on and no context is entered (fp32 training is bit for bit
what it was). A model cast wholesale to half (``model.half()``) is not a supported mode: an island
with parameters would then multiply float32 inputs with half weights; use autocast.

The islands (and why), listed in :data:`ISLANDS` for the record:

* ``warp.project_points_to_ego`` (an einsum, i.e. a bf16 matmul under autocast: bf16 has 8
  significant bits, ~0.25 m at 60 m, a sixth of a 1.6 m cell) and ``warp.warp_to_ego`` (the
  sampling grid of ``grid_sample`` in bf16 is off by up to ~0.2 cells).
* ``RiskMap.forward``: positions and their sinusoids (phases of tens of radians), the softmax over
  all H·W cells (W_r, supervised and interpreted), the geometry features.
* ``CostMap.forward`` and ``MPCPlanner.forward``: ``ops.mpc_solve`` takes float32 / float64 only,
  all of one dtype (a bf16 R next to a float32 Q is a TypeError), and Q = softplus(z) in bf16
  keeps ~3 significant digits of the weights the planner learns.
* ``CNNPlanner.forward``: crop positions, and the regressed poses (metres) themselves.
* ``DetectionHead.decode`` / ``PredictionHead.decode``: box centres and trajectories in metres,
  NMS on them (``ops.nms_bev`` takes float32 / float64 boxes).
* Every loss (``RiskMM.loss``, and each head's ``loss``, ``planning_loss``, ``collision_penalty``):
  sums over many terms, ``sqrt(x + 1e-18)`` (1e-18 is 0 in fp16), focal / BCE / dice.
"""

from __future__ import annotations

import contextlib
import functools

import torch

REDUCED = (torch.float16, torch.bfloat16)
_AUTOCAST_DEVICES = ("cpu", "cuda")

ISLANDS = (
    "riskmm.models.warp.project_points_to_ego",
    "riskmm.models.warp.warp_to_ego",
    "riskmm.models.risk_map.RiskMap.forward",
    "riskmm.models.cost_map.CostMap.forward",
    "riskmm.models.planner.MPCPlanner.forward",
    "riskmm.models.planner.planning_loss",
    "riskmm.models.planner.collision_penalty",
    "riskmm.models.baselines.CNNPlanner.forward",
    "riskmm.models.detection_head.DetectionHead.loss",
    "riskmm.models.detection_head.DetectionHead.decode",
    "riskmm.models.prediction_head.PredictionHead.loss",
    "riskmm.models.prediction_head.PredictionHead.decode",
    "riskmm.models.occupancy_head.OccupancyHead.loss",
    "riskmm.models.occupancy_head.FlowHead.loss",
    "riskmm.models.riskmm.RiskMM.loss",
)


def to_float32(x):
    """``x`` with every float16 / bfloat16 tensor widened to float32, through dicts, lists and
    tuples; anything else (other dtypes, non-tensors) as it is. A container none of whose items
    changed is returned itself (callers that update dicts in place keep working)."""
    if isinstance(x, torch.Tensor):
        return x.float() if x.dtype in REDUCED else x
    if isinstance(x, dict):
        new = {k: to_float32(v) for k, v in x.items()}
        return x if all(new[k] is x[k] for k in x) else new
    if isinstance(x, list | tuple):
        new = [to_float32(v) for v in x]
        if all(a is b for a, b in zip(new, x, strict=True)):
            return x
        return new if isinstance(x, list) else tuple(new)
    return x


def autocast_off() -> contextlib.AbstractContextManager:
    """A context with autocast disabled on every device where it is enabled now (a null context
    when it is enabled nowhere)."""
    active = [d for d in _AUTOCAST_DEVICES if torch.is_autocast_enabled(d)]
    if not active:
        return contextlib.nullcontext()
    stack = contextlib.ExitStack()
    for d in active:
        stack.enter_context(torch.autocast(d, enabled=False))
    return stack


def float32_island(fn):
    """Decorator: ``fn`` runs in float32 (module docstring)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with autocast_off():
            return fn(*to_float32(args), **to_float32(kwargs))

    return wrapper


__all__ = ["ISLANDS", "REDUCED", "autocast_off", "float32_island", "to_float32"]
