"""The package's layering rules (issue 14) and the failures a user can cause in the CLI."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import riskmm
from riskmm.config import load_config
from riskmm.data import toy_batch

RISKMM_ROOT = str(Path(riskmm.__file__).resolve().parent.parent)
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([RISKMM_ROOT, os.environ.get("PYTHONPATH", "")])}


def _modules_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", f"import sys\n{code}\nprint('\\n'.join(sorted(sys.modules)))"],
        capture_output=True,
        text=True,
        env=ENV,
        check=True,
    ).stdout
    return set(out.split())


def test_config_loads_neither_the_data_code_nor_the_extension_nor_torch():
    mods = _modules_after("import riskmm.config; riskmm.config.load_config('paper')")
    assert not {m for m in mods if m.startswith("riskmm.data")}
    assert "riskmm._core" not in mods and "torch" not in mods


def test_evaluation_imports_nothing_from_the_training_loop():
    mods = _modules_after("import riskmm.engine.evaluation, riskmm.report.figures")
    assert "riskmm.engine.loop" not in mods


def test_the_old_re_export_modules_are_gone():
    """Issue 22: riskmm.train / riskmm.evaluate / riskmm.viz re-exported names nobody outside
    used (0.1.0, unreleased); the CLI alone imports riskmm.cli, and riskmm.demo does not."""
    import importlib.util

    for name in ("riskmm.train", "riskmm.evaluate", "riskmm.viz"):
        assert importlib.util.find_spec(name) is None, name
    mods = _modules_after("import riskmm.demo")
    assert not {m for m in mods if m.startswith("riskmm.cli")}


def _model(overrides=()):
    from riskmm.models import RiskMM

    cfg = load_config("demo", ["model.channels=8", "model.pfn_channels=8", *overrides])
    torch.manual_seed(0)
    return RiskMM(cfg.model, cfg.data), cfg


def test_a_batch_built_for_another_grid_raises_a_value_error_naming_the_grid():
    model, cfg = _model()
    other = load_config("demo", ["data.bev_resolution=0.8", "data.voxel_size=[0.4, 0.4, 12]"])
    batch = toy_batch(other.data, batch_size=1, agents=2, boxes=2)
    with pytest.raises(ValueError, match=r"grid is 100 x 176 cells.*the model's grid is 50 x 88"):
        model(batch, stage=2)


@pytest.mark.parametrize("planner", ["mpc", "cnn", "modular"])
def test_every_planner_plans_the_configured_horizon(planner):
    model, cfg = _model(["data.future=4", f"model.planner={planner}"])
    batch = toy_batch(cfg.data, batch_size=2, agents=2, boxes=4, seed=3)
    model.train()
    out = model(batch, stage=2)
    n = int(batch["veh_mask"].sum())
    assert out["plan"].shape == (n, 4, 3)
    losses = model.loss(out, batch)
    assert torch.isfinite(losses["total"])
    losses["total"].backward()
    model.eval()
    with torch.no_grad():
        assert model(batch, stage=2)["plan"].shape == (n, 4, 3)


# ---------------------------------------------------------------------------------------------
# the CLI: one line and an exit code for every failure a user can cause


def _cli(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "riskmm", *args],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=timeout,
    )


@pytest.mark.parametrize(
    "args",
    [
        ["synth", "--out", "/proc/riskmm-test/x", "--scenes", "1"],
        ["demo", "--out", "/proc/riskmm-test/x", "--quick", "--no-progress"],
        ["demo", "--set", "model.fusoin=none", "--quick"],
        ["eval", "--checkpoint", "/nonexistent.pt", "--data", "/tmp"],
    ],
)
def test_bad_input_is_one_line_with_exit_code_2(args):
    r = _cli(*args)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"riskmm {args[0]}: error: "), r.stderr[-2000:]


@pytest.mark.parametrize(
    "override, says",
    [("train.feature_cache=false", "feature_cache"), ("train.seed=3", "train.seed")],
)
def test_a_demo_override_the_study_cannot_run_with_is_refused_at_once(tmp_path, override, says):
    r = _cli("demo", "--out", str(tmp_path / "d"), "--quick", "--set", override)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("riskmm demo: error: "), r.stderr[-2000:]
    assert says in lines[0] and not (tmp_path / "d" / "data").exists()


def test_set_takes_several_pairs_after_one_flag():
    from riskmm.cli import build_parser

    a = build_parser().parse_args(["demo", "--set", "a=1", "b=2", "--set", "c=3"])
    assert a.set == ["a=1", "b=2", "c=3"]


@pytest.mark.parametrize("ignored", [False, True], ids=["runner-default", "runner-ignores"])
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_during_synth_is_one_line_with_its_exit_code(tmp_path, sig, code, ignored):
    """Also when the test runner itself ignores the signal (a background job of a
    non-interactive shell ignores SIGINT): the child gets the default disposition back."""
    from _signals import default_signals

    old = signal.signal(sig, signal.SIG_IGN) if ignored else None
    try:
        proc = _synth_child(tmp_path, default_signals)
    finally:
        if ignored:
            signal.signal(sig, old)
    # Wait until the command runs (the data folder appears), then signal it.
    deadline = time.monotonic() + 120
    while not (tmp_path / "d").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err[-2000:]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("riskmm synth: "), err[-2000:]


def _synth_child(tmp_path, preexec):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "riskmm",
            "synth",
            "--out",
            str(tmp_path / "d"),
            "--scenes",
            "50",
            "--no-progress",
        ],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=ENV,
        preexec_fn=preexec,
    )


def test_the_worker_loader_gives_the_in_memory_batches_in_every_pass(tmp_path_factory):
    from _tiny_data import tiny_synth
    from riskmm.data import V2XSampleDataset
    from riskmm.engine.source import SampleSource

    root = tiny_synth(tmp_path_factory)
    cfg = load_config("demo")
    ds = V2XSampleDataset(root, "train", cfg.data)
    mem = SampleSource(ds, in_memory=True)
    workers = SampleSource(ds, in_memory=False, num_workers=2)
    n = len(ds)
    for lists in ([[0, 1], [2]], [[n - 1], [1, 0]]):  # two passes: the same workers serve both
        got = list(workers.batches(lists))
        want = [mem.batch(b) for b in lists]
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert g["index"] == w["index"]
            for k, v in w.items():
                if torch.is_tensor(v):
                    assert torch.equal(g[k], v), k
    assert workers._loader is not None and workers._loader.persistent_workers


@pytest.mark.parametrize("args", [["eval", "--device", "tpu"], ["eval", "--device", "cuda:7"]])
def test_a_bad_device_is_one_line_with_exit_code_2(args, tmp_path):
    r = _cli(*args, "--checkpoint", str(tmp_path / "x.pt"), "--data", str(tmp_path))
    if args[-1].startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("this machine has that GPU")
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("riskmm eval: error: --device: "), r.stderr


def test_a_pre_lever_cnn_checkpoint_keeps_its_residual_planner():
    from riskmm.engine.checkpoint import migrate_config

    old = {"model": {"planner": "cnn", "channels": 8}}
    assert migrate_config(old)["model"]["planner"] == "cnn_residual"
    new = {"model": {"planner": "cnn", "route_command": False}}
    assert migrate_config(new)["model"]["planner"] == "cnn"


def test_freezing_a_perception_that_never_trained_is_refused(tmp_path):
    from riskmm.engine import train

    cfg = load_config("demo", ["train.steps_stage1=0", "train.steps_stage2=1"])
    with pytest.raises(ValueError, match="freeze_perception: needs a trained perception"):
        train(cfg, tmp_path / "run", data=object(), progress=False)


def test_auto_workers_leave_a_small_machine_without_workers(monkeypatch):
    from riskmm.engine import source

    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    for cores, want in ((2, 0), (4, 0), (6, 4), (16, 8)):
        monkeypatch.setattr(source.os, "sched_getaffinity", lambda _pid, n=cores: set(range(n)))
        assert source.resolve_workers("auto") == want
    assert source.resolve_workers(3) == 3
    # torchrun: the node's cores are shared by its ranks (8 ranks on 64 cores: 6 workers each)
    for cores, ranks, want in ((64, 8, 6), (16, 8, 0), (16, 2, 6), (128, 8, 8)):
        monkeypatch.setattr(source.os, "sched_getaffinity", lambda _pid, n=cores: set(range(n)))
        monkeypatch.setenv("LOCAL_WORLD_SIZE", str(ranks))
        assert source.resolve_workers("auto") == want, (cores, ranks)
    assert load_config("paper").train.num_workers == "auto"
