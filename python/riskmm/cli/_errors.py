"""The CLI's one error printer: every failure a user can cause ends in one line on stderr,
``riskmm <command>: ...``, and an exit code (DESIGN §7):

==== =====================================================================================
2    bad input: an argument, config key, data file, checkpoint or an ``--out`` that cannot be
     written (:class:`ValueError` and its subclasses, :class:`OSError`)
3    training diverged (:class:`riskmm.errors.NonFiniteLoss`)
130  Ctrl-C (SIGINT); during training after ``last.pt`` was written
143  SIGTERM; likewise
==== =====================================================================================

Set ``RISKMM_TRACEBACK=1`` to get the traceback instead (for bug reports).
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable

from riskmm.errors import (
    EXIT_BAD_INPUT,
    EXIT_CTRL_C,
    EXIT_INTERRUPTED,
    EXIT_NON_FINITE,
    Interrupted,
    NonFiniteLoss,
)


class Terminated(BaseException):
    """SIGTERM outside the training loop (which handles it itself); see :func:`on_sigterm`."""


def _raise_terminated(signum, frame):
    raise Terminated()


def on_sigterm() -> None:
    """SIGTERM raises :class:`Terminated` in the main thread (exit 143 with one line) instead of
    killing the process silently; the training loop installs its own graceful handler."""
    try:
        signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread: keep the default
        pass


def add_overrides(parser, example: str = "train.lr=1e-3") -> None:
    """The ``--set KEY=VALUE …`` option every command shares: several pairs after one ``--set``
    and repeated ``--set`` flags both work (DESIGN §7)."""
    parser.add_argument(
        "--set",
        action="extend",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help=f"config override, e.g. {example} (several after one --set, or repeat --set)",
    )


def say(command: str, message: str) -> None:
    """One line on stderr, only from rank 0 of a torchrun job."""
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"riskmm {command}: {message}", file=sys.stderr, flush=True)


def first_line(e: BaseException) -> str:
    text = str(e).strip()
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        text = f"{os.fspath(e.filename)}: {e.strerror}"
    return (text.splitlines()[0] if text else type(e).__name__)[:300]


def fail(command: str, message: str, code: int = EXIT_BAD_INPUT) -> int:
    say(command, f"error: {message}")
    return code


def guarded(command: str, fn: Callable[[], int], *, resume_hint: str = "") -> int:
    """Runs ``fn`` and maps every user-caused failure to one line and its exit code (module
    docstring). ``resume_hint`` says how to continue after an interruption."""
    if os.environ.get("RISKMM_TRACEBACK"):
        return int(fn() or 0)
    hint = f"; {resume_hint}" if resume_hint else ""
    try:
        return int(fn() or 0)
    except NonFiniteLoss as e:
        say(command, f"stopped: {e}")
        return EXIT_NON_FINITE
    except Interrupted as e:
        say(command, f"{e}{hint}")
        return e.exit_code
    except KeyboardInterrupt:
        say(command, f"interrupted (Ctrl-C){hint}")
        return EXIT_CTRL_C
    except Terminated:
        say(command, f"terminated (SIGTERM){hint}")
        return EXIT_INTERRUPTED
    except (ValueError, OSError) as e:
        return fail(command, first_line(e))


__all__ = ["Terminated", "add_overrides", "fail", "first_line", "guarded", "on_sigterm", "say"]
