"""The ``riskmm`` command line: one entry point (:func:`main`), one module per command
(``synth``, ``train``, ``eval``, ``viz``, ``demo``, ``drive``), one error printer
(:mod:`riskmm.cli._errors`: every user-caused failure is one line with exit code 2, 3, 130 or
143)."""

from __future__ import annotations

import argparse
import os
import sys

# Before torch is imported: OpenMP threads that busy-wait between parallel regions starve the Rust
# ops' rayon threads on a small machine (a demo step went from 1.2 s to 6.1 s on 2 busy cores).
# The user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import riskmm  # noqa: E402
from riskmm.cli._errors import guarded, on_sigterm  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="riskmm",
        description="RiskMM: cooperative end-to-end driving with a risk map as middleware and "
        "a learned differentiable MPC planner.",
    )
    parser.add_argument("--version", action="version", version=f"riskmm {riskmm.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    from riskmm.cli import demo, drive, eval, synth, train, viz

    synth.add_parser(sub)
    train.add_parser(sub)
    eval.add_parser(sub)
    viz.add_parser(sub)
    demo.add_parser(sub)
    drive.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 0
    on_sigterm()
    return int(guarded(args.command, lambda: handler(args)))


if __name__ == "__main__":
    sys.exit(main())
