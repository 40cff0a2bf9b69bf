"""Mixed-precision training (``train.precision``: ``"fp32"`` default, ``"bf16"``, ``"fp16"``).

* :func:`autocast_context` ``(precision, device)``: what wraps forward + loss. ``fp32``: a null
  context (every number as without it, bit for bit). ``bf16``: ``torch.autocast(device_type,
  dtype=torch.bfloat16)`` on the CPU or CUDA (CUDA needs a GPU with bf16: compute capability
  8.0+). ``fp16``: CUDA only; on the CPU a ValueError naming ``train.precision`` (CPU autocast
  in float16 is slow and patchy, and there is no loss scaling there: use ``bf16``).
* :class:`GradScalerLike` ``(precision, device)``: ``torch.amp.GradScaler("cuda")`` for fp16
  (loss scaling against fp16's gradient underflow), otherwise an object with the same
  ``scale(loss)`` / ``unscale_(optimizer)`` / ``step(optimizer)`` / ``update()`` /
  ``state_dict()`` / ``load_state_dict()`` that does nothing (``scale`` returns the loss itself,
  ``step`` calls ``optimizer.step()``), so the loop has one code path. With fp16 a step whose
  gradients hold inf / NaN is skipped by ``step`` and the scale backs off: such a step is not a
  divergence.
* :func:`enable_tf32` ``(enabled, device)`` (``train.tf32``, on by default): on CUDA float32
  matmuls and convolutions may use TF32 (``torch.backends.cuda.matmul.allow_tf32``,
  ``torch.backends.cudnn.allow_tf32``, ``torch.set_float32_matmul_precision("high")``), whatever
  the precision (an fp32 run on an H100 gets TF32 too, as its users expect): float32 islands'
  matmuls then run at TF32's 10-bit mantissa, still 3 bits more than bf16. ``train.tf32=false``
  leaves torch's defaults (TF32 convolutions, IEEE matmuls); the CPU is never touched. Returns
  the previous settings for :func:`restore_tf32`.
  The MPC (``ops.mpc_solve``) computes in float64 on every backend, so TF32 never reaches it.

Where numerics need float32 under autocast, the model computes in float32 islands
(:mod:`riskmm.models.islands`: the point projection and warp, risk map, cost map and MPC, box and
trajectory decoding, every loss).

Measured on the CPU (``tests/test_precision.py``: demo model at 8 channels on a toy batch, three
AdamW steps per stage at lr 2e-4 from one initialisation): every bf16 loss term within 2.1 % of
fp32, the total within 0.12 % (the test's tolerances and the figures are in its docstring). CPU
bf16 is no speed-up without AMX / AVX512-BF16: that step ran ~5x slower than fp32 here.
"""

from __future__ import annotations

import contextlib

import torch

from riskmm.config import TrainConfig

PRECISIONS = TrainConfig.PRECISIONS
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def _device_type(device) -> str:
    return torch.device(device).type


def check_precision(precision: str, device) -> None:
    """Raises ValueError naming ``train.precision`` when ``precision`` is unknown or not
    available on ``device`` (module docstring)."""
    if precision not in PRECISIONS:
        raise ValueError(
            f"train.precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}"
        )
    kind = _device_type(device)
    if precision == "fp32":
        return
    if kind not in ("cpu", "cuda"):
        raise ValueError(
            f"train.precision={precision}: autocast on the CPU or CUDA only, not {kind}"
        )
    if precision == "fp16" and kind == "cpu":
        raise ValueError(
            "train.precision=fp16 needs a CUDA device (no loss scaling on the CPU): use "
            "train.precision=bf16 there"
        )
    if precision == "bf16" and kind == "cuda" and not torch.cuda.is_bf16_supported():
        raise ValueError(
            "train.precision=bf16: this GPU has no bfloat16 (compute capability 8.0+): use "
            "train.precision=fp16"
        )


def autocast_dtype(precision: str) -> torch.dtype | None:
    """The autocast dtype of ``precision`` (None for fp32)."""
    if precision not in PRECISIONS:
        raise ValueError(
            f"train.precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}"
        )
    return _DTYPES.get(precision)


def autocast_context(precision: str, device) -> contextlib.AbstractContextManager:
    """The context forward + loss run in (module docstring)."""
    check_precision(precision, device)
    dtype = autocast_dtype(precision)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(_device_type(device), dtype=dtype)


class GradScalerLike:
    """Loss scaling for fp16 on CUDA, a no-op otherwise (module docstring)."""

    def __init__(self, precision: str, device):
        check_precision(precision, device)
        self.enabled = precision == "fp16"
        self._scaler = torch.amp.GradScaler(_device_type(device)) if self.enabled else None

    def scale(self, loss: torch.Tensor) -> torch.Tensor:
        return self._scaler.scale(loss) if self.enabled else loss

    def unscale_(self, optimizer: torch.optim.Optimizer) -> None:
        if self.enabled:
            self._scaler.unscale_(optimizer)

    def step(self, optimizer: torch.optim.Optimizer):
        """``optimizer.step()``; with fp16 skipped when the unscaled gradients hold inf / NaN."""
        if self.enabled:
            return self._scaler.step(optimizer)
        return optimizer.step()

    def update(self) -> None:
        if self.enabled:
            self._scaler.update()

    def get_scale(self) -> float:
        """The current loss scale (1.0 without scaling)."""
        return float(self._scaler.get_scale()) if self.enabled else 1.0

    def state_dict(self) -> dict:
        return self._scaler.state_dict() if self.enabled else {}

    def load_state_dict(self, state: dict) -> None:
        if self.enabled and state:
            self._scaler.load_state_dict(state)


_TF32_KEYS = ("matmul", "cudnn", "precision")


def tf32_state() -> dict:
    """The current TF32 settings (what :func:`restore_tf32` takes)."""
    return {
        "matmul": torch.backends.cuda.matmul.allow_tf32,
        "cudnn": torch.backends.cudnn.allow_tf32,
        "precision": torch.get_float32_matmul_precision(),
    }


def enable_tf32(enabled: bool, device) -> dict:
    """Lets float32 matmuls / convolutions use TF32 on CUDA when ``enabled`` (``train.tf32``,
    whatever ``train.precision``: module docstring). Returns the settings before
    (:func:`restore_tf32`); changes nothing when not enabled or off CUDA."""
    if not isinstance(enabled, bool):
        raise TypeError(f"enabled: expected a bool (train.tf32), got {enabled!r}")
    before = tf32_state()
    if enabled and _device_type(device) == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        torch.set_float32_matmul_precision("high")
    return before


def restore_tf32(state: dict) -> None:
    """Puts back the settings :func:`enable_tf32` / :func:`tf32_state` returned."""
    if set(state) != set(_TF32_KEYS):
        raise ValueError(f"state: expected the keys {_TF32_KEYS}, got {sorted(state)}")
    torch.set_float32_matmul_precision(state["precision"])  # first: it also sets matmul's flag
    torch.backends.cuda.matmul.allow_tf32 = state["matmul"]
    torch.backends.cudnn.allow_tf32 = state["cudnn"]


__all__ = [
    "PRECISIONS",
    "GradScalerLike",
    "autocast_context",
    "autocast_dtype",
    "check_precision",
    "enable_tf32",
    "restore_tf32",
    "tf32_state",
]
