"""Tables and JSON of results: markdown tables of metric rows, NaN-safe JSON."""

from __future__ import annotations

import math
from collections.abc import Sequence

from riskmm.engine.evaluation import METRICS


def json_safe(v):
    """NaN / inf -> None (standard JSON), recursively."""
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v) >= 100 else f"{v:.4f}"
    return str(v)


def markdown_table(rows: dict[str, dict], metrics: Sequence[str] = METRICS) -> str:
    """A markdown table: one row per name, one column per metric (– where absent)."""
    lines = ["| method | " + " | ".join(metrics) + " |", "|---" * (len(metrics) + 1) + "|"]
    for name, vals in rows.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(vals.get(k)) for k in metrics) + " |")
    return "\n".join(lines)


def result_rows(name: str, result: dict) -> dict[str, dict]:
    """Table rows of one evaluation: the model and its two references."""
    return {name: result["metrics"], **result["references"]}


__all__ = ["json_safe", "markdown_table", "result_rows"]
