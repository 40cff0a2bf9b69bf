"""riskmm train: data order, schedule, SIGTERM / crash + resume = the uninterrupted run, exit 3 on
divergence with a loadable last.pt, and two-process (gloo) training with identical replicas.

The loop is exercised with the small stand-in model of tests/_standin.py (same interface as
riskmm.models.RiskMM) on a tiny synthetic set, through the real CLI code paths."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import riskmm
from _standin import standin_factory
from _tiny_data import tiny_synth
from riskmm.cli import build_parser
from riskmm.config import load_config
from riskmm.train import (
    EXIT_INTERRUPTED,
    EXIT_NON_FINITE,
    cosine_lr,
    epoch_batches,
    load_checkpoint,
    run_cli,
    stage_plan,
)

HERE = Path(__file__).parent
RISKMM_ROOT = str(Path(riskmm.__file__).resolve().parent.parent)
CLI = [sys.executable, str(HERE / "_riskmm_standin_cli.py")]
ENV = {
    **os.environ,
    "OMP_NUM_THREADS": "1",
    # Subprocesses import the riskmm this process imported (installed, or the checkout's python/
    # with its in-place extension), never a checkout without the compiled extension.
    "PYTHONPATH": os.pathsep.join([RISKMM_ROOT, os.environ.get("PYTHONPATH", "")]),
}
STEPS = [
    "--set",
    "train.steps_stage1=7",
    "--set",
    "train.steps_stage2=7",
    "--set",
    "train.batch_size=2",
    "--set",
    "train.checkpoint_every=4",
    "--set",
    "train.num_threads=1",
]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_synth(tmp_path_factory)


def _log(run: Path) -> list[dict]:
    return [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines() if ln]


def _train_cmd(data, run, *extra):
    return [
        *CLI,
        "train",
        "--config",
        "demo",
        "--data",
        str(data),
        "--out",
        str(run),
        "--no-progress",
        *STEPS,
        *extra,
    ]


def test_epoch_batches_cover_every_sample_once_and_split_like_distributed_sampler():
    one = epoch_batches(7, 2, seed=3, epoch=0)
    assert sorted(i for b in one for i in b) == list(range(7))
    assert [len(b) for b in one] == [2, 2, 2, 1]
    assert one == epoch_batches(7, 2, seed=3, epoch=0)
    assert one != epoch_batches(7, 2, seed=3, epoch=1)
    r0, r1 = (epoch_batches(7, 2, 3, 0, rank, 2) for rank in (0, 1))
    flat0, flat1 = [i for b in r0 for i in b], [i for b in r1 for i in b]
    assert len(flat0) == len(flat1) == 4  # padded to 8 by wrapping
    assert set(flat0) | set(flat1) == set(range(7))


def test_cosine_schedule_and_stage_plan():
    cfg = load_config("demo", ["train.lr=1e-3", "train.lr_min_ratio=0.05"])
    assert cosine_lr(0, 10, cfg) == pytest.approx(1e-3)
    assert cosine_lr(9, 10, cfg) == pytest.approx(5e-5)
    assert cosine_lr(5, 10, cfg) < cosine_lr(4, 10, cfg)
    assert stage_plan(cfg, 4) == [(1, 300), (2, 300)]
    e2e = load_config("demo", ["train.end_to_end=true", "train.epochs_stage1=2"])
    assert stage_plan(e2e, 4) == [(2, 8 + 300)]


@pytest.fixture(scope="module")
def uninterrupted(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("full")
    subprocess.run(_train_cmd(data, run), env=ENV, check=True, timeout=300)
    return run


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_stop_then_resume_logs_the_uninterrupted_losses_exactly(data, uninterrupted, tmp_path, sig):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [*CLI[:2], "--slow", "0.15", *_train_cmd(data, run)[2:]],
        env=ENV,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline:  # stop it in stage 2, after a checkpoint (step 4, 8)
        if (run / "log.jsonl").exists() and len(_log(run)) >= 9:
            break
        time.sleep(0.05)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    stopped_at = len(_log(run))
    assert stopped_at < 14, "the run ended before it was stopped"
    if sig == signal.SIGTERM:
        assert proc.returncode == EXIT_INTERRUPTED
        assert "--resume" in err
        assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == stopped_at
    else:  # killed: the last checkpoint is older than the log, which resume cuts back
        assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] in (4, 8)
    subprocess.run(
        [*CLI, "train", "--data", str(data), "--out", str(run), "--resume", "--no-progress"],
        env=ENV,
        check=True,
        timeout=300,
    )
    full, resumed = _log(uninterrupted), _log(run)
    assert [r["step"] for r in resumed] == list(range(1, 15))
    assert resumed == full  # every logged number, bit for bit
    a = load_checkpoint(uninterrupted / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(run / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_log_and_checkpoint_contents(uninterrupted):
    log = _log(uninterrupted)
    assert [r["stage"] for r in log] == [1] * 7 + [2] * 7
    assert {"step", "stage", "lr", "loss", "loss_det", "loss_occ_bce"} <= set(log[0])
    assert "loss_plan" in log[-1] and "mpc_failures" in log[-1]
    assert log[0]["lr"] == pytest.approx(2e-3) and log[6]["lr"] == pytest.approx(1e-4)
    assert log[7]["lr"] == pytest.approx(2e-3)  # stage 2 restarts the cosine
    ck = uninterrupted / "checkpoints"
    assert {p.name for p in ck.iterdir()} == {"last.pt", "stage1.pt", "stage2.pt"}
    s1 = load_checkpoint(ck / "stage1.pt")
    assert s1["step"] == 7 and {"optimizer", "rng", "data_order", "schedule"} <= set(s1)
    assert (uninterrupted / "config.yaml").exists()
    assert any(p.name.startswith("events.") for p in (uninterrupted / "tb").iterdir())


def test_diverging_run_exits_3_with_one_line_and_keeps_a_loadable_last_checkpoint(
    data, tmp_path, capsys
):
    run = tmp_path / "run"
    args = build_parser().parse_args(
        [
            "train",
            "--data",
            str(data),
            "--out",
            str(run),
            "--no-progress",
            *STEPS,
            "--set",
            "train.lr=1e30",
            "--set",
            "train.grad_clip=null",
        ]
    )
    assert run_cli(args, model_factory=standin_factory) == EXIT_NON_FINITE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("riskmm train: stopped: non-finite")
    assert "last.pt" in err[0]
    ck = load_checkpoint(run / "checkpoints" / "last.pt")
    assert all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())
    assert len(_log(run)) < 14


def test_two_process_gloo_training_keeps_the_replicas_identical(data, tmp_path):
    run = tmp_path / "run"
    prefix = str(tmp_path / "params_rank")
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        # One host: every connection on loopback, so the job never depends on the machine's host
        # name resolving (it does not in every sandbox; c10d then retries the store for minutes).
        "--local-addr=127.0.0.1",
        "--nproc_per_node=2",
        str(HERE / "_riskmm_standin_cli.py"),
        "--save-params",
        prefix,
        "train",
        "--data",
        str(data),
        "--out",
        str(run),
        *STEPS,
        "--set",
        "train.steps_stage1=3",
        "--set",
        "train.steps_stage2=3",
    ]
    # (gloo itself goes on loopback by riskmm.train's one-host rule: GLOO_SOCKET_IFNAME unset here)
    env = {k: v for k, v in ENV.items() if k != "GLOO_SOCKET_IFNAME"}
    p = subprocess.run(cmd, env=env, timeout=300, capture_output=True, text=True)
    tail = f"{p.stdout[-2000:]}\n{p.stderr[-6000:]}"
    assert p.returncode == 0, f"torchrun exit {p.returncode}:\n{tail}"
    p0, p1 = (torch.load(f"{prefix}{r}.pt") for r in (0, 1))
    assert all(torch.equal(p0[k], p1[k]) for k in p0)
    cfg = load_config("demo")
    torch.manual_seed(cfg.train.seed)  # the initial parameters, as train() makes them
    start = standin_factory(cfg)
    assert set(start.state_dict()) == set(p0)
    assert not all(torch.equal(p0[k], v) for k, v in start.state_dict().items())
    log = _log(run)
    assert [r["step"] for r in log] == list(range(1, 7))
    assert all(math.isfinite(r["loss"]) for r in log)


# ---- the real model (riskmm.models.RiskMM, demo config) on the tiny set


REAL = [
    "train.steps_stage1=2",
    "train.steps_stage2=2",
    "train.batch_size=1",
    "train.checkpoint_every=100",
]


def test_real_model_sigterm_then_resume_equals_the_uninterrupted_run(data, tmp_path):
    import threading

    from riskmm.train import Interrupted, train

    cfg = load_config("demo", REAL)
    full = tmp_path / "full"
    train(cfg, full, data_dir=data, progress=False)

    run = tmp_path / "run"

    def stop_after_two_steps():
        while not ((run / "log.jsonl").exists() and len(_log(run)) >= 2):
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGTERM)

    watcher = threading.Thread(target=stop_after_two_steps, daemon=True)
    watcher.start()
    with pytest.raises(Interrupted):
        train(cfg, run, data_dir=data, progress=False)
    watcher.join(timeout=10)
    stopped = load_checkpoint(run / "checkpoints" / "last.pt")["step"]
    assert 2 <= stopped < 4
    train(cfg, run, data_dir=data, resume=True, progress=False)
    assert _log(run) == _log(full)
    assert {r["stage"] for r in _log(full)} == {1, 2} and "loss_plan" in _log(full)[-1]
    a = load_checkpoint(full / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(run / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_real_model_divergence_in_stage_2_exits_3(data, tmp_path, capsys):
    # Stage 2 only: the diverged cost map reaches the MPC, which refuses NaN / inf weights.
    run = tmp_path / "run"
    args = build_parser().parse_args(
        [
            "train",
            "--data",
            str(data),
            "--out",
            str(run),
            "--no-progress",
            "--set",
            "train.steps_stage1=0",
            "--set",
            "train.steps_stage2=3",
            "--set",
            "train.batch_size=1",
            "--set",
            "train.lr=1e30",
            "--set",
            "train.grad_clip=null",
        ]
    )
    assert run_cli(args) == EXIT_NON_FINITE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "non-finite" in err[0]
    from riskmm.train import model_from_checkpoint

    model, _, ck = model_from_checkpoint(run / "checkpoints" / "last.pt")
    assert ck["step"] < 3
