"""95 % bootstrap intervals over test scenes, and paired comparisons of two rows (DESIGN §4).

A resample draws as many scenes as the split has, with replacement (whole scenes with all their
samples), from ``numpy.random.default_rng(seed)``; each metric is recomputed on it exactly as on
the split (:meth:`MetricAccumulator.merged` + ``compute``). ``ci95`` = the 2.5 / 97.5 %
quantiles over ``n`` resamples (default 1000, seed 0). Two rows evaluated on the same scenes and
resampled with the same seed see the same resamples, so :func:`paired` gives the interval of
their difference; an ordering "held" only when that interval excludes 0 (and no value is NaN).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from riskmm.metrics.accumulator import MetricAccumulator

N_BOOT = 1000


def resample_counts(n_scenes: int, n: int = N_BOOT, seed: int = 0) -> np.ndarray:
    """``[n, n_scenes]`` int: how often each scene is drawn in each resample."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n_scenes, size=(n, n_scenes))
    return np.stack([np.bincount(row, minlength=n_scenes) for row in idx])


def bootstrap(
    scenes: Sequence[MetricAccumulator],
    keys: Sequence[str],
    n: int = N_BOOT,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """``{key: [n]}``: each metric of ``keys`` recomputed on ``n`` resamples of ``scenes`` (one
    accumulator per scene). Metrics the accumulator lacks are NaN."""
    counts = resample_counts(len(scenes), n, seed)
    out = {k: np.full(n, np.nan) for k in keys}
    for i, row in enumerate(counts):
        m = MetricAccumulator.merged(scenes, row).compute()
        for k in keys:
            out[k][i] = m.get(k, np.nan)
    return out


def ci95(values: np.ndarray) -> list[float]:
    """``[lo, hi]``: the 2.5 / 97.5 % quantiles of the finite resampled values (NaN if none)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return [float("nan"), float("nan")]
    lo, hi = np.quantile(v, [0.025, 0.975])
    return [float(lo), float(hi)]


def paired(a: float, b: float, boot_a: np.ndarray, boot_b: np.ndarray, lower: bool) -> dict:
    """The claim "a is better than b" (lower is better with ``lower``) on one split: ``diff`` =
    a − b, its ``ci95`` from the paired resamples (``boot_a[i] − boot_b[i]``, the same scenes),
    and ``held``: True only when the interval excludes 0 on the claimed side; False ("not
    shown") when it excludes 0 on the other side or includes it, or when a value is NaN. The
    demo's claims (:mod:`riskmm.report.demo_report`) apply the same rule with scales and
    constants."""
    diff = float(a) - float(b)
    d = np.asarray(boot_a, dtype=np.float64) - np.asarray(boot_b, dtype=np.float64)
    lo, hi = ci95(d)
    finite = np.isfinite([a, b, lo, hi]).all()
    held = bool(finite and (hi < 0 if lower else lo > 0))
    return {"held": held, "diff": diff if np.isfinite(diff) else float("nan"), "ci95": [lo, hi]}


__all__ = ["N_BOOT", "bootstrap", "ci95", "paired", "resample_counts"]
