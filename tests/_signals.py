"""For the tests that signal a child process: the child starts with SIGINT and SIGTERM at their
default dispositions, whatever the test runner's (a background job of a non-interactive shell
runs with SIGINT ignored, and a child inherits an ignored signal, which then never reaches the
CLI's handler)."""

import signal


def default_signals() -> None:
    """A ``preexec_fn``: SIGINT / SIGTERM back to their defaults in the child."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
