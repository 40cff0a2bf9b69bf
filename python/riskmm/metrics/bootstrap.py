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


def _draw_counts(rng: np.random.Generator, k: int, n: int) -> np.ndarray:
    """``[n, k]`` int: how often each of ``k`` items is drawn in each of ``n`` draws of ``k``
    with replacement."""
    idx = rng.integers(0, k, size=(n, k))
    return np.stack([np.bincount(row, minlength=k) for row in idx])


def resample_counts(n_scenes: int, n: int = N_BOOT, seed: int = 0) -> np.ndarray:
    """``[n, n_scenes]`` int: how often each scene is drawn in each resample."""
    return _draw_counts(np.random.default_rng(seed), n_scenes, n)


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


def resample_plan(
    n_scenes: int, n_seeds: int = 1, n: int = N_BOOT, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """``(scene_counts [n, n_scenes], seed_counts [n, n_seeds])``: how often each test scene and
    each training seed is drawn in each resample, scenes and seeds drawn together (DESIGN §4:
    "the resample draws seeds and scenes together"). The scene draws are
    :func:`resample_counts`'s for the same ``seed``; the seed draws come from their own generator
    (``[seed, 1]``), so adding seeds does not change which scenes a resample draws."""
    return resample_counts(n_scenes, n, seed), _draw_counts(
        np.random.default_rng([seed, 1]), n_seeds, n
    )


def ratio_table(scenes: Sequence[MetricAccumulator], keys: Sequence[str]) -> dict[str, np.ndarray]:
    """``{key: [n_scenes, 2]}``: each scene's (numerator, denominator) of the ratio metrics
    ``keys`` (:attr:`MetricAccumulator.RATIO_KEYS`)."""
    return {k: np.array([acc.ratio(k) for acc in scenes], np.float64).reshape(-1, 2) for k in keys}


def ratio_value(tables: Sequence[dict[str, np.ndarray]], key: str) -> float:
    """The point value of a ratio metric over seeds: the mean over the seeds' tables of (Σ
    numerators / Σ denominators) over all scenes (NaN where a seed has no data)."""
    vals = []
    for t in tables:
        num, den = t[key][:, 0].sum(), t[key][:, 1].sum()
        vals.append(num / den if den else float("nan"))
    return float(np.mean(vals)) if vals else float("nan")


def ratio_bootstrap(
    tables: Sequence[dict[str, np.ndarray]],
    keys: Sequence[str],
    scene_counts: np.ndarray,
    seed_counts: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """``{key: [n]}``: a ratio metric recomputed on every resample of scenes and seeds at once
    (vectorised; equal to merging the drawn scenes' accumulators and computing, seed by seed).

    ``tables``: one :func:`ratio_table` per training seed of the row (scenes in the same order
    for every row compared); a row with one table (a reference, no seeds) is the same on every
    seed draw. ``seed_counts [n, n_seeds]`` (:func:`resample_plan`): with several tables, the
    resample's value is the mean over the drawn seeds (with multiplicity) of each drawn seed's
    value on the drawn scenes; None: the plain mean over the tables."""
    sc = np.asarray(scene_counts, np.float64)
    if not tables:
        raise ValueError("tables: expected at least one ratio_table (one per seed)")
    for k in keys:
        sizes = {t[k].shape[0] for t in tables}
        if sizes != {sc.shape[-1]}:
            raise ValueError(
                f"tables: {k!r} has {sorted(sizes)} scenes, scene_counts draws {sc.shape[-1]}"
            )
    out = {}
    for k in keys:
        num = np.stack([t[k][:, 0] for t in tables], 1)  # [n_scenes, S]
        den = np.stack([t[k][:, 1] for t in tables], 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            v = (sc @ num) / (sc @ den)  # [n, S]
        if v.shape[1] == 1 or seed_counts is None:
            out[k] = v.mean(1) if v.shape[1] > 1 else v[:, 0]
            continue
        w = np.asarray(seed_counts, np.float64)
        if w.shape[1] != v.shape[1]:
            raise ValueError(
                f"seed_counts: {w.shape[1]} seeds drawn, the row has {v.shape[1]} tables"
            )
        with np.errstate(invalid="ignore"):
            out[k] = (v * w).sum(1) / w.sum(1)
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


__all__ = [
    "N_BOOT",
    "bootstrap",
    "ci95",
    "paired",
    "ratio_bootstrap",
    "ratio_table",
    "ratio_value",
    "resample_counts",
    "resample_plan",
]
