"""The package's exception types and the CLI's exit codes, below everything that raises them.

This module imports nothing from the package (not the data code, not the compiled extension), so
``riskmm.config``, the ops and the Rust bindings can all raise these types.

* :class:`NonFiniteError` (a ``ValueError``): an input or a value inside the model is NaN or inf.
  The ops raise it for non-finite inputs (the Rust core's ``Error::NonFinite`` variant maps to it),
  and the training loop recognises a diverged network by this type, never by message text.
* :class:`DataError` (a ``ValueError``): a file of the data set cannot be read or does not match
  the V2XPnP-Seq format; the message names the file.
* :class:`CheckpointError` (a ``ValueError``): a missing, truncated, foreign or mismatched
  checkpoint; the message names the file.
* :class:`NonFiniteLoss` / :class:`Interrupted`: the training loop's two stops (exit codes
  :data:`EXIT_NON_FINITE` and :data:`EXIT_INTERRUPTED` / :data:`EXIT_CTRL_C`).
"""

from __future__ import annotations

import signal

EXIT_BAD_INPUT = 2  # a user-caused failure: bad argument, file, config key or checkpoint
EXIT_NON_FINITE = 3  # training diverged (a non-finite loss or value inside the model)
EXIT_CTRL_C = 128 + signal.SIGINT  # 130
EXIT_INTERRUPTED = 128 + signal.SIGTERM  # 143


class NonFiniteError(ValueError):
    """A tensor or value that must be finite contains NaN or inf (the message names it)."""


class DataError(ValueError):
    """A data file cannot be read or does not match the V2XPnP-Seq format (names the file)."""


class CheckpointError(ValueError):
    """A checkpoint is missing, truncated, foreign or does not fit (names the file)."""


class NonFiniteLoss(RuntimeError):
    """Training produced a non-finite loss or value; ``last.pt`` is the last good checkpoint."""


class Interrupted(RuntimeError):
    """Training stopped on SIGTERM / SIGINT after writing ``last.pt``.

    ``signum`` is the signal received; ``hint`` says how to continue (the command that can resume
    differs between ``riskmm train`` and ``riskmm demo``)."""

    def __init__(self, message: str, signum: int = signal.SIGTERM):
        super().__init__(message)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + int(self.signum)


__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_CTRL_C",
    "EXIT_INTERRUPTED",
    "EXIT_NON_FINITE",
    "CheckpointError",
    "DataError",
    "Interrupted",
    "NonFiniteError",
    "NonFiniteLoss",
]
