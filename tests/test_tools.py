"""The project's own scripts (issue 22): CI fails on a failed install, and the README's test
command is the one CI runs."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README_TEST = 'python3 -m pip install ".[test]" && python3 -m pytest'


def _ci_line() -> str:
    lines = [ln for ln in (ROOT / ".ci" / "run").read_text().splitlines() if README_TEST in ln]
    assert len(lines) == 1, "the README's test command must appear once in .ci/run"
    return lines[0]


def test_ci_runs_the_readmes_test_command():
    readme = (ROOT / "README.md").read_text()
    assert README_TEST in readme
    assert README_TEST in _ci_line()


@pytest.mark.parametrize("failing", ["pip", "pytest"])
def test_ci_stops_when_the_install_or_the_tests_fail(tmp_path, failing):
    """The CI line under `set -euo pipefail` (as .ci/run runs it), with a stand-in python3 whose
    `-m pip` (or `-m pytest`) fails: the script must stop with an error, never go on."""
    fake = tmp_path / "bin" / "python3"
    fake.parent.mkdir()
    fake.write_text(
        "#!/usr/bin/env bash\n"
        f'echo "$*" >> {tmp_path}/calls\n'
        f'if [[ "$2" == "{failing}" ]]; then exit 7; fi\n'
        "exit 0\n"
    )
    fake.chmod(0o755)
    script = f"set -euo pipefail\n{_ci_line()}\necho REACHED\n"
    env = {**os.environ, "PATH": f"{fake.parent}:{os.environ['PATH']}"}
    out = subprocess.run(["bash", "-c", script], env=env, capture_output=True, text=True)
    assert out.returncode != 0 and "REACHED" not in out.stdout
    calls = (tmp_path / "calls").read_text().splitlines()
    if failing == "pip":
        assert calls == ["-m pip install .[test]"], calls  # pytest never ran
    else:
        assert [c.split()[1] for c in calls] == ["pip", "pytest"]


def test_ci_goes_on_when_both_pass(tmp_path):
    fake = tmp_path / "bin" / "python3"
    fake.parent.mkdir()
    fake.write_text("#!/usr/bin/env bash\nexit 0\n")
    fake.chmod(0o755)
    script = f"set -euo pipefail\n{_ci_line()}\necho REACHED\n"
    env = {**os.environ, "PATH": f"{fake.parent}:{os.environ['PATH']}"}
    out = subprocess.run(["bash", "-c", script], env=env, capture_output=True, text=True)
    assert out.returncode == 0 and "REACHED" in out.stdout


def test_check_wheels_venv_sees_a_calling_venvs_packages(tmp_path):
    """tools/check_wheel.sh run from a virtual environment (the README's usual case): the venv it
    makes must see what the *calling* venv installed (torch, numpy there), not only the base
    interpreter's packages, and reach no index. A package installed only into a calling venv
    stands in for them."""
    import sys

    caller = tmp_path / "caller"
    subprocess.run(
        [sys.executable, "-m", "venv", "--without-pip", "--system-site-packages", str(caller)],
        check=True,
    )
    site = subprocess.run(
        [
            str(caller / "bin" / "python"),
            "-c",
            "import sysconfig; print(sysconfig.get_paths()['purelib'])",
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    (Path(site) / "riskmm_probe_only_in_caller.py").write_text("VALUE = 42\n")
    check = tmp_path / "check"
    script = f'source {ROOT / "tools" / "_venv.sh"}\nmake_check_venv "$1" "$2"\n'
    subprocess.run(
        ["bash", "-c", script, "-", str(caller / "bin" / "python"), str(check)], check=True
    )
    out = subprocess.run(
        [
            str(check / "bin" / "python"),
            "-I",
            "-c",
            "import riskmm_probe_only_in_caller as m, numpy; print(m.VALUE)",
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "42"
    text = (ROOT / "tools" / "check_wheel.sh").read_text()
    assert "PIP_NO_INDEX=1" in text and "--no-index" in text and "make_check_venv" in text


def test_the_loop_and_the_evaluation_read_in_one_screen():
    """Issue 22: no function of the training loop or the evaluation is longer than 80 lines
    (the loop and evaluation are split into named steps)."""
    import ast

    for rel in ("python/riskmm/engine/loop.py", "python/riskmm/engine/evaluation.py"):
        tree = ast.parse((ROOT / rel).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                body = node.body
                # the docstring does not count
                start = (
                    body[1].lineno
                    if len(body) > 1 and isinstance(body[0], ast.Expr)
                    else (body[0].lineno)
                )
                n = node.end_lineno - start + 1
                assert n <= 80, f"{rel}: {node.name} has {n} lines"
