"""The run log: ``log.jsonl`` (one JSON object per optimiser step) and TensorBoard scalars under
``tb/`` (rank 0 only), and the one count of unsolved MPC problems that reaches it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch


def exists(v) -> bool:
    return v is not None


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


def mpc_failures(outputs: dict) -> torch.Tensor | None:
    """MPC problems of this forward that did not end optimal, as a 0-dim float32 tensor on the
    outputs' device (no host sync): ``outputs["mpc_failures"]`` if the model reports it, else
    the count of ``plan_status != 0``; None without a planner."""
    if "mpc_failures" in outputs:
        return torch.as_tensor(outputs["mpc_failures"], dtype=torch.float32).reshape(())
    if "plan_status" in outputs:
        return (outputs["plan_status"] != 0).sum().float()
    return None


def mpc_failure_count(outputs: dict) -> float | None:
    """:func:`mpc_failures` as a Python float (a host sync)."""
    n = mpc_failures(outputs)
    return None if n is None else float(n)


__all__ = ["RunLog", "mpc_failure_count", "mpc_failures"]
