"""Argument checks of ``mpc_solve`` (package docstring, "Validation"): types, dtypes, devices,
shapes, ``dt``, ``max_iter`` and the bounds, each failure naming the argument as the user passed it.

The Rust path leaves the value checks of the seven problem tensors (finiteness, ``wheelbase > 0``)
to the core, which makes them in one pass with the same messages; the twin's path makes them here.
Non-finite values are :class:`riskmm.errors.NonFiniteError` (a ``ValueError``) on both paths."""

from __future__ import annotations

import numbers

import torch

from riskmm.ops._checks import as_tensor, check_finite

MAX_DT = 1e4
MAX_MAX_ITER = 1_000_000

# The problem tensors, in the order the solvers take them, with their documented shapes.
SHAPES = {
    "x0": "[B, 4]",
    "Q": "[B, T, 4, 4]",
    "R": "[B, T, 2, 2]",
    "g": "[B, T, 4]",
    "h": "[B, T, 2]",
    "v_ref": "[B, T]",
    "wheelbase": "[B]",
}


def shape_of(name: str, b: int, t: int) -> tuple[int, ...]:
    """The shape problem tensor ``name`` must have for batch ``b`` and horizon ``t``."""
    return {
        "x0": (b, 4),
        "Q": (b, t, 4, 4),
        "R": (b, t, 2, 2),
        "g": (b, t, 4),
        "h": (b, t, 2),
        "v_ref": (b, t),
        "wheelbase": (b,),
    }[name]


def check_inputs(tensors: dict[str, object], *, values: bool = True) -> dict[str, torch.Tensor]:
    """Types, devices and shapes; with ``values`` also finiteness and wheelbase > 0 (the Rust
    core checks those itself in one pass, naming the argument the same way)."""
    ts = {k: as_tensor(v, k) for k, v in tensors.items()}
    dtype = ts["x0"].dtype
    for k, t in ts.items():
        if not t.dtype.is_floating_point or t.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"{k}: expected dtype float32 or float64, got {t.dtype}")
        if t.dtype != dtype:
            raise TypeError(f"{k}: dtype {t.dtype} differs from x0's {dtype} (mixed dtypes)")
        if t.device != ts["x0"].device:
            raise ValueError(f"{k}: is on {t.device}, x0 on {ts['x0'].device}")
    if ts["x0"].dim() != 2 or ts["x0"].shape[1] != 4:
        raise ValueError(f"x0: expected shape [B, 4], got {tuple(ts['x0'].shape)}")
    if ts["Q"].dim() != 4:
        raise ValueError(f"Q: expected shape [B, T, 4, 4], got {tuple(ts['Q'].shape)}")
    b, t = ts["x0"].shape[0], ts["Q"].shape[1]
    check_batch(ts)
    for k, v in ts.items():
        want = shape_of(k, b, t)
        if tuple(v.shape) != want:
            raise ValueError(
                f"{k}: expected shape {SHAPES[k]} = {list(want)} (B = {b} from x0, T = {t} from "
                f"Q), got {tuple(v.shape)}"
            )
    if t < 2:
        raise ValueError(f"Q: horizon T must be >= 2, got T = {t}")
    if not values:
        return ts
    for k, v in ts.items():
        check_finite(v, k)
    if bool((ts["wheelbase"] <= 0).any()):
        raise ValueError("wheelbase: every wheelbase must be > 0 (metres)")
    return ts


def check_dt(dt) -> float:
    """``dt`` as a float: a real number or a 0-d float tensor (TypeError otherwise), in
    ``(0, MAX_DT]`` seconds (ValueError otherwise; checked here, so both backends agree)."""
    if isinstance(dt, torch.Tensor):
        if dt.dim() != 0 or not dt.dtype.is_floating_point:
            raise TypeError(f"dt: expected a number or a 0-d float tensor, got {dt!r}")
        dt = float(dt)
    elif isinstance(dt, bool) or not isinstance(dt, numbers.Real):
        raise TypeError(f"dt: expected a number, got {type(dt).__name__}")
    dt = float(dt)
    if not 0 < dt <= MAX_DT:
        raise ValueError(f"dt: must be a finite number in (0, {MAX_DT:g}] seconds, got {dt!r}")
    return dt


def check_max_iter(max_iter) -> int:
    """``max_iter`` as an int in ``[1, MAX_MAX_ITER]`` (TypeError for a non-int, ValueError out of
    range)."""
    if isinstance(max_iter, bool) or not isinstance(max_iter, numbers.Integral):
        raise TypeError(f"max_iter: must be an int, got {type(max_iter).__name__}")
    if not 1 <= max_iter <= MAX_MAX_ITER:
        raise ValueError(f"max_iter: must be an int in [1, {MAX_MAX_ITER}], got {max_iter!r}")
    return int(max_iter)


def check_batch(ts: dict[str, torch.Tensor]) -> None:
    """A batch-size mismatch names the disagreeing argument and the sizes of both sides."""
    sizes = {k: int(v.shape[0]) for k, v in ts.items() if v.dim() >= 1}
    if len(set(sizes.values())) <= 1:
        return
    counts: dict[int, int] = {}
    for n in sizes.values():
        counts[n] = counts.get(n, 0) + 1
    # Majority size (ties go to x0's).
    major = max(counts, key=lambda n: (counts[n], n == sizes["x0"]))
    odd = [k for k, n in sizes.items() if n != major]
    if "x0" in odd:
        others = ", ".join(k for k, n in sizes.items() if n == major)
        raise ValueError(
            f"x0: batch size mismatch: x0 has B={sizes['x0']} but {others} have B={major}"
        )
    k = odd[0]
    raise ValueError(
        f"{k}: batch size mismatch: x0 has B={sizes['x0']} but {k} has B={sizes[k]} "
        f"(dim 0 of {k} {SHAPES[k]})"
    )


def check_bounds(v_max, u_min, u_max, b: int, t: int, ref: torch.Tensor):
    """Broadcasts the bounds to ``v_max [B]``, ``u_min / u_max [B, T, 2]`` (or None)."""

    def conv(x, name, shape):
        if x is None:
            return None
        if isinstance(x, bool):
            raise TypeError(f"{name}: expected a number or float tensor, got a bool")
        if isinstance(x, numbers.Real):
            x = torch.tensor(float(x), dtype=ref.dtype, device=ref.device)
        elif isinstance(x, torch.Tensor):
            if not x.dtype.is_floating_point:
                raise TypeError(f"{name}: expected a float tensor, got {x.dtype}")
            x = x.to(device=ref.device, dtype=ref.dtype)
        else:
            try:
                is_bool = torch.as_tensor(x).dtype == torch.bool
                x = torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
            except (TypeError, ValueError, RuntimeError) as e:
                raise TypeError(f"{name}: expected a number or tensor, got {type(x)}") from e
            if is_bool:
                raise TypeError(f"{name}: expected numbers, got bools")
        check_finite(x, name)
        try:
            return torch.broadcast_to(x.detach(), shape).contiguous()
        except RuntimeError as e:
            raise ValueError(
                f"{name}: shape {tuple(x.shape)} does not broadcast to {list(shape)}"
            ) from e

    vm = conv(v_max, "v_max", (b,))
    lo = conv(u_min, "u_min", (b, t, 2))
    hi = conv(u_max, "u_max", (b, t, 2))
    if vm is not None and bool((vm <= 0).any()):
        raise ValueError("v_max: must be > 0 (m/s)")
    if lo is not None and hi is not None and bool((lo > hi).any()):
        raise ValueError("u_min: must be <= u_max everywhere")
    return vm, lo, hi
