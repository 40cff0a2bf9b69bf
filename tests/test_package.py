"""Packaging: the typed stub matches the compiled module, the CLI answers, py.typed ships."""

from __future__ import annotations

import ast
import inspect
import subprocess
import sys
from pathlib import Path

import riskmm
from riskmm import _core, cli

PKG = Path(riskmm.__file__).parent


def _params(node: ast.FunctionDef) -> list[str]:
    return [a.arg for a in node.args.posonlyargs + node.args.args + node.args.kwonlyargs]


def _stub_body() -> list[ast.stmt]:
    return ast.parse((PKG / "_core.pyi").read_text()).body


def _stub_functions() -> dict[str, list[str]]:
    return {node.name: _params(node) for node in _stub_body() if isinstance(node, ast.FunctionDef)}


def _stub_classes() -> dict[str, dict[str, list[str]]]:
    return {
        node.name: {
            f.name: _params(f)
            for f in node.body
            if isinstance(f, ast.FunctionDef) and not f.name.startswith("_")
        }
        for node in _stub_body()
        if isinstance(node, ast.ClassDef)
    }


def test_stub_lists_exactly_the_compiled_functions_with_their_parameters():
    compiled = {
        name: list(inspect.signature(obj).parameters)
        for name, obj in vars(_core).items()
        if callable(obj) and not isinstance(obj, type) and not name.startswith("_")
    }
    assert _stub_functions() == compiled


def test_stub_lists_exactly_the_compiled_classes_with_their_methods():
    compiled = {
        name: {
            m: list(inspect.signature(getattr(cls, m)).parameters)
            for m in vars(cls)
            if not m.startswith("_") and callable(getattr(cls, m))
        }
        for name, cls in vars(_core).items()
        if isinstance(cls, type) and not name.startswith("_")
    }
    assert _stub_classes() == compiled


def test_py_typed_ships():
    assert (PKG / "py.typed").exists()


def test_version_is_the_crate_version():
    assert riskmm.__version__ == _core.__version__
    assert riskmm.__version__.count(".") == 2


def test_cli_version_and_help(capsys):
    try:
        cli.main(["--version"])
    except SystemExit as e:
        assert e.code == 0
    assert capsys.readouterr().out.strip() == f"riskmm {riskmm.__version__}"
    assert cli.main([]) == 0
    assert "usage: riskmm" in capsys.readouterr().out


def test_cli_runs_as_a_module():
    out = subprocess.run(
        [sys.executable, "-m", "riskmm.cli", "--help"], capture_output=True, text=True, check=True
    )
    assert "usage: riskmm" in out.stdout


def test_rust_ops_work_in_a_forked_child():
    """torch's DataLoader forks its workers; rayon's global pool would hang there."""
    import os
    import signal
    import time

    import numpy as np
    import torch

    from riskmm import ops

    pts = torch.rand(50_000, 4) * 10
    kw = dict(voxel_size=(0.5, 0.5, 10.0), pc_range=(0, 0, 0, 10, 10, 10))
    parent = ops.voxelize_batch([pts, pts], **kw)  # the pool exists before the fork
    pid = os.fork()
    if pid == 0:  # child: same op, must finish and agree
        ok = False
        try:
            torch.set_num_threads(
                1
            )  # as DataLoader workers do (torch's OpenMP pool is not fork-safe)
            child = ops.voxelize_batch([pts, pts], **kw)
            ok = all(
                np.array_equal(a.numpy(), b.numpy()) for a, b in zip(parent, child, strict=True)
            )
        finally:
            os._exit(0 if ok else 1)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            assert os.waitstatus_to_exitcode(status) == 0
            return
        time.sleep(0.05)
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    raise AssertionError("a Rust op hung in a forked child")
