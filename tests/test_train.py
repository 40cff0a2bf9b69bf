"""riskmm train: data order, schedule, SIGTERM / crash + resume = the uninterrupted run, exit 3 on
divergence with a loadable last.pt, validation with best.pt (train.eval_every), --init, and the
one-line exit 2 for checkpoints that cannot be resumed. (Two processes: tests/test_distributed.py.)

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
from _signals import default_signals
from _standin import standin_factory
from _tiny_data import tiny_synth
from riskmm.cli import build_parser
from riskmm.cli.train import run_cli
from riskmm.config import load_config
from riskmm.engine import load_checkpoint
from riskmm.engine.loop import cosine_lr, stage_plan
from riskmm.engine.source import epoch_batches
from riskmm.errors import EXIT_INTERRUPTED, EXIT_NON_FINITE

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


def _log(run: Path, *, val: bool = False) -> list[dict]:
    """The complete records of RUN/log.jsonl (a last line still being written is left out): the
    training records, or with ``val`` the validation ones."""
    path = run / "log.jsonl"
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.split("\n")[:-1]  # only lines that end in a newline are complete
    records = [json.loads(ln) for ln in lines if ln.strip()]
    return [r for r in records if ("loss" in r) != val]


def _wait_for_steps(run: Path, n: int, proc: subprocess.Popen, timeout: float = 240.0) -> None:
    """Polls until RUN/log.jsonl holds ``n`` complete training records (generous deadline)."""
    deadline = time.time() + timeout
    while len(_log(run)) < n:
        assert proc.poll() is None, f"the run ended (exit {proc.returncode}) before step {n}"
        assert time.time() < deadline, f"no {n} logged steps after {timeout:.0f} s"
        time.sleep(0.05)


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
    steps = ["train.steps_stage1=300", "train.steps_stage2=200"]
    cfg = load_config("demo", ["train.lr=1e-3", "train.lr_min_ratio=0.05", *steps])
    assert cosine_lr(0, 10, cfg) == pytest.approx(1e-3)
    assert cosine_lr(9, 10, cfg) == pytest.approx(5e-5)
    assert cosine_lr(5, 10, cfg) < cosine_lr(4, 10, cfg)
    # stage 2's own peak (train.lr_stage2), stage 1 unchanged
    two = load_config("demo", ["train.lr=1e-3", "train.lr_stage2=4e-3"])
    assert cosine_lr(0, 10, two, stage=2) == pytest.approx(4e-3)
    assert cosine_lr(9, 10, two, stage=2) == pytest.approx(4e-3 * two.train.lr_min_ratio)
    assert cosine_lr(0, 10, two, stage=1) == pytest.approx(1e-3)
    assert stage_plan(cfg, 4) == [(1, 300), (2, 200)]
    e2e = load_config("demo", ["train.end_to_end=true", "train.epochs_stage1=2", *steps])
    assert stage_plan(e2e, 4) == [(2, 8 + 200)]


@pytest.fixture(scope="module")
def uninterrupted(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("full")
    subprocess.run(_train_cmd(data, run), env=ENV, check=True, timeout=300)
    return run


def _stopped_run(data, run: Path, sig: int, *extra: str) -> tuple[subprocess.Popen, str]:
    """Starts a stand-in run whose 10th training forward waits for a release file, signals it
    there (9 steps logged, a checkpoint at steps 4 and 8), releases it and waits for its end.
    No timing window: the run cannot pass step 9 before the test has signalled it."""
    release = run.parent / f"{run.name}.release"
    proc = subprocess.Popen(
        [*CLI[:2], "--pause-at", "10", str(release), *_train_cmd(data, run, *extra)[2:]],
        env=ENV,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,  # whatever the runner ignores (tests/_signals.py)
    )
    try:
        _wait_for_steps(run, 9, proc)
        waiting = Path(f"{release}.waiting")
        deadline = time.time() + 120
        while not waiting.exists():  # inside step 10's forward, past the step's stop check
            assert proc.poll() is None and time.time() < deadline, "the run never paused"
            time.sleep(0.02)
        assert len(_log(run)) == 9
        proc.send_signal(sig)
        time.sleep(0.3)  # the handler runs while the forward still waits
        release.write_text("go")
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc, err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_stop_then_resume_logs_the_uninterrupted_losses_exactly(data, uninterrupted, tmp_path, sig):
    run = tmp_path / "run"
    proc, err = _stopped_run(data, run, sig)
    stopped_at = len(_log(run))
    if sig == signal.SIGTERM:
        # The signal came during step 10; the stop flag rides on step 11's all-reduce.
        assert proc.returncode == EXIT_INTERRUPTED, err
        assert "--resume" in err
        assert stopped_at == 11
        assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == stopped_at
    else:  # killed: the last checkpoint is older than the log, which resume cuts back
        assert proc.returncode == -signal.SIGKILL
        assert stopped_at == 9
        assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 8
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
    assert log[7]["lr"] == pytest.approx(4e-3)  # stage 2 restarts the cosine (lr_stage2)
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
            "train.lr_stage2=null",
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


# ---- validation and best.pt (train.eval_every, train.select_metric)

EVAL = ["--set", "train.eval_every=3"]  # evaluations at steps 3, 6, 7 (stage end), 9, 12, 14


@pytest.fixture(scope="module")
def data_val(data, tmp_path_factory):
    """The tiny set with a validate split (its test scenes)."""
    root = tmp_path_factory.mktemp("with_validate")
    (root / "train").symlink_to(data / "train", target_is_directory=True)
    (root / "validate").symlink_to(data / "test", target_is_directory=True)
    return root


def _expected_best(values: list, steps: list[int], lower: bool) -> tuple[float, int]:
    """The documented rule, written out independently: the first evaluation, then a strictly
    better finite value (NaN / None never)."""
    best = None
    for v, s in zip(values, steps, strict=True):
        ok = v is not None and math.isfinite(v)
        if best is None or (ok and (best[0] is None or (v < best[0] if lower else v > best[0]))):
            best = (v if ok else None, s)
    return best


def _no_timing(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("val_latency_ms", "best")} for r in records]


@pytest.fixture(scope="module")
def validated(data_val, tmp_path_factory):
    run = tmp_path_factory.mktemp("validated")
    subprocess.run(_train_cmd(data_val, run, *EVAL), env=ENV, check=True, timeout=300)
    return run


def test_validation_logs_metrics_keeps_best_pt_and_leaves_training_unchanged(
    validated, uninterrupted
):
    from riskmm.engine.evaluation import METRICS

    # Evaluation restores train mode, the frozen perception of stage 2 and every random stream:
    # the training records are the run without validation's, bit for bit.
    assert _log(validated) == _log(uninterrupted)
    val = _log(validated, val=True)
    assert [r["step"] for r in val] == [3, 6, 7, 9, 12, 14]
    assert [r["stage"] for r in val] == [1, 1, 1, 2, 2, 2]
    assert all({f"val_{m}" for m in METRICS} <= set(r) for r in val)
    value, step = _expected_best([r["val_ade"] for r in val], [r["step"] for r in val], True)
    assert [r["best"] for r in val].index(True) == 0
    best = load_checkpoint(validated / "checkpoints" / "best.pt")
    assert best["step"] == step and best["best"] == {"metric": "ade", "value": value, "step": step}
    assert load_checkpoint(validated / "checkpoints" / "last.pt")["best"] == best["best"]
    events = b"".join(p.read_bytes() for p in (validated / "tb").iterdir())
    assert b"val/ade" in events and b"val/ap@0.5" in events


def test_best_pt_is_not_the_last_checkpoint_when_validation_gets_worse(
    data_val, tmp_path, monkeypatch
):
    """A run whose validation ADE improves, then gets worse at the end (scripted: 3, 2, 1, 4 at
    steps 2, 4, 6, 8): best.pt must hold the model validated at step 6 (tensor for tensor),
    which is not the last one."""
    import riskmm.engine.evaluation as ev
    from riskmm.engine import train

    real = ev.evaluate
    script = iter([3.0, 2.0, 1.0, 4.0])
    seen = []  # the model's state at each validation

    def scripted(model, *args, **kwargs):
        seen.append({k: v.detach().clone() for k, v in model.state_dict().items()})
        out = real(model, *args, **kwargs)
        out["metrics"]["ade"] = next(script)
        return out

    monkeypatch.setattr(ev, "evaluate", scripted)
    cfg = load_config(
        "demo",
        [
            "train.steps_stage1=4",
            "train.steps_stage2=4",
            "train.batch_size=2",
            "train.checkpoint_every=100",
            "train.num_threads=1",
            "train.eval_every=2",
        ],
    )
    run = tmp_path / "validated"
    train(cfg, run, data_dir=data_val, model_factory=standin_factory, progress=False)
    best = load_checkpoint(run / "checkpoints" / "best.pt")
    last = load_checkpoint(run / "checkpoints" / "last.pt")
    assert len(seen) == 4 and best["step"] == 6 and last["step"] == 8
    assert best["best"] == {"metric": "ade", "value": 1.0, "step": 6}
    assert all(torch.equal(best["model"][k], seen[2][k]) for k in best["model"])
    assert all(torch.equal(last["model"][k], seen[3][k]) for k in last["model"])
    assert any(not torch.equal(best["model"][k], last["model"][k]) for k in best["model"])


def test_resume_restores_the_best_value(data_val, validated, uninterrupted, tmp_path):
    # ap@0.3 hardly moves on the tiny set: ties keep the earliest checkpoint, and a resume that
    # forgot the best value would take its first evaluation after the stop (step 12) instead.
    run = tmp_path / "run"
    sel = ["--set", "train.select_metric=ap@0.3"]
    proc, err = _stopped_run(data_val, run, signal.SIGTERM, *EVAL, *sel)
    assert proc.returncode == EXIT_INTERRUPTED, err
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 11
    cmd = [*CLI, "train", "--data", str(data_val), "--out", str(run), "--resume", "--no-progress"]
    subprocess.run(cmd, env=ENV, check=True, timeout=300)
    assert _log(run) == _log(uninterrupted)
    val, ref = _log(run, val=True), _log(validated, val=True)
    assert _no_timing(val) == _no_timing(ref)
    value, step = _expected_best([r["val_ap@0.3"] for r in ref], [r["step"] for r in ref], False)
    best = load_checkpoint(run / "checkpoints" / "best.pt")
    assert best["step"] == step and best["best"]["value"] == value
    assert load_checkpoint(run / "checkpoints" / "last.pt")["best"] == best["best"]
    assert [r["best"] for r in val] == [r["step"] == step for r in val]


def test_best_rule_ties_nan_and_directions():
    from riskmm.config import TrainConfig
    from riskmm.engine.loop import is_better

    nan = math.nan
    assert is_better(nan, None, "ade")  # the first evaluation always writes best.pt
    assert is_better(5.0, {"value": None}, "ade")  # a NaN best gives way to any finite value
    assert not is_better(nan, {"value": 1.0}, "ade")
    assert not is_better(1.0, {"value": 1.0}, "ade")  # a tie keeps the earlier checkpoint
    assert is_better(0.9, {"value": 1.0}, "ade") and not is_better(1.1, {"value": 1.0}, "ade")
    assert is_better(0.6, {"value": 0.5}, "ap@0.5") and not is_better(0.4, {"value": 0.5}, "epa")
    assert {k for k, d in TrainConfig.SELECT_DIRECTION.items() if d < 0} == {
        "ade",
        "cr",
        "box_collision_rate",
        "latency_ms",
        "bits_per_frame",
    }
    with pytest.raises(ValueError, match="select_metric"):
        load_config("demo", ["train.select_metric=cr_gt"])


def _cli(argv: list[str], capsys) -> tuple[int, list[str]]:
    from riskmm.cli import eval as eval_cli

    args = build_parser().parse_args(argv)
    handler = eval_cli.run_cli if argv[0] == "eval" else run_cli
    code = handler(args, model_factory=standin_factory)
    return code, capsys.readouterr().err.strip().splitlines()


def test_eval_every_without_a_validate_split_is_one_line_exit_2(data, tmp_path, capsys):
    argv = ["train", "--data", str(data), "--out", str(tmp_path / "run"), "--no-progress"]
    code, err = _cli([*argv, *STEPS, "--set", "train.eval_every=2"], capsys)
    assert code == 2 and len(err) == 1, err
    assert "validate" in err[0] and "eval_every" in err[0]


# ---- --init


def test_init_starts_a_fresh_run_from_the_checkpoints_weights(
    data, uninterrupted, tmp_path, capsys
):
    stage1 = uninterrupted / "checkpoints" / "stage1.pt"
    run = tmp_path / "run"
    argv = ["train", "--data", str(data), "--out", str(run), "--no-progress", *STEPS]
    argv += [
        "--init",
        str(stage1),
        "--set",
        "train.steps_stage1=0",
        "--set",
        "train.steps_stage2=2",
    ]
    code, err = _cli(argv, capsys)
    assert code == 0, err
    log = _log(run)
    assert [(r["step"], r["stage"]) for r in log] == [(1, 2), (2, 2)]
    assert log[0]["lr"] == pytest.approx(4e-3)  # a fresh schedule (the demo's lr_stage2)
    ck, ref = load_checkpoint(run / "checkpoints" / "last.pt"), load_checkpoint(stage1)
    # Stage 2 freezes the perception (demo config): it is stage1.pt's, tensor for tensor.
    perception = [k for k in ref["model"] if k.startswith(("encoder.", "occ."))]
    assert perception and all(torch.equal(ck["model"][k], ref["model"][k]) for k in perception)
    assert not torch.equal(ck["model"]["planner.weight"], ref["model"]["planner.weight"])
    assert {int(s["step"]) for s in ck["optimizer"]["state"].values()} == {2}  # fresh optimiser
    assert ck["step"] == 2


@pytest.mark.parametrize("case", ["missing", "foreign", "unfitting", "with_resume"])
def test_init_with_a_bad_checkpoint_is_one_line_exit_2(data, uninterrupted, tmp_path, case, capsys):
    ckpt = tmp_path / "init.pt"
    if case == "foreign":
        torch.save({"weights": torch.zeros(3)}, ckpt)
    elif case in ("unfitting", "with_resume"):
        raw = torch.load(uninterrupted / "checkpoints" / "stage1.pt", weights_only=True)
        raw["model"]["planner.weight"] = torch.zeros(5, 4)
        torch.save(raw, ckpt)
    argv = ["train", "--data", str(data), "--out", str(tmp_path / "run"), "--no-progress"]
    argv += [*STEPS, "--init", str(ckpt), *(["--resume"] if case == "with_resume" else [])]
    code, err = _cli(argv, capsys)
    assert code == 2 and len(err) == 1, err
    expected = {
        "missing": "no such checkpoint",
        "foreign": "not a riskmm checkpoint",
        "unfitting": "do not fit",
        "with_resume": "--resume",
    }[case]
    assert expected in err[0] and (case == "with_resume" or str(ckpt) in err[0]), err


# ---- checkpoints that cannot be resumed / evaluated, and one written on a GPU machine


def _edited_run(uninterrupted, tmp_path, edit) -> Path:
    """A RUN whose last.pt is the uninterrupted run's stage1.pt (step 7) changed by ``edit``."""
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    raw = torch.load(uninterrupted / "checkpoints" / "stage1.pt", weights_only=True)
    edit(raw)
    torch.save(raw, run / "checkpoints" / "last.pt")
    lines = (uninterrupted / "log.jsonl").read_text().splitlines(keepends=True)
    (run / "log.jsonl").write_text("".join(lines[:7]))
    return run


def _set_version(raw):
    raw["version"] = 99


def _reshape_weight(raw):
    raw["model"]["encoder.0.weight"] = torch.zeros(3, 7)


def _drop_weight(raw):
    del raw["model"]["occ.bias"]


def _two_processes(raw):
    raw["data_order"]["world"] = 2


@pytest.mark.parametrize(
    "edit, expected, commands",
    [
        (_set_version, "checkpoint version 99", ("train", "eval")),
        (_reshape_weight, "do not fit", ("train", "eval")),
        (_drop_weight, "do not fit", ("train", "eval")),
        (_two_processes, "written by 2 process(es), resumed with 1", ("train",)),
    ],
    ids=["version", "shape", "missing_tensor", "world_size"],
)
def test_a_checkpoint_that_does_not_fit_is_one_line_exit_2(
    data, uninterrupted, tmp_path, capsys, edit, expected, commands
):
    run = _edited_run(uninterrupted, tmp_path, edit)
    last = run / "checkpoints" / "last.pt"
    for command in commands:
        if command == "train":
            argv = ["train", "--data", str(data), "--out", str(run), "--resume", "--no-progress"]
        else:
            argv = ["eval", "--checkpoint", str(last), "--data", str(data), "--no-progress"]
            argv += ["--out", str(tmp_path / "eval.json")]
        code, err = _cli(argv, capsys)
        assert code == 2 and len(err) == 1, (command, err)
        assert err[0].startswith(f"riskmm {command}: error: {last}") and expected in err[0], err


def test_a_checkpoint_written_on_a_gpu_machine_resumes_on_the_cpu(
    data, uninterrupted, tmp_path, capsys
):
    def from_gpu(raw):
        # As torch.cuda.get_rng_state_all() writes it: one CPU ByteTensor per device.
        raw["rng"]["cuda"] = [torch.get_rng_state().clone(), torch.get_rng_state().clone()]

    run = _edited_run(uninterrupted, tmp_path, from_gpu)
    ck = load_checkpoint(run / "checkpoints" / "last.pt", map_location="cpu")
    assert len(ck["rng"]["cuda"]) == 2
    argv = ["train", "--data", str(data), "--out", str(run), "--resume", "--no-progress"]
    code, err = _cli(argv, capsys)
    assert code == 0, err
    full, resumed = _log(uninterrupted), _log(run)
    assert [r["step"] for r in resumed] == list(range(1, 15))
    assert [r["loss"] for r in resumed] == pytest.approx([r["loss"] for r in full], rel=1e-6)


# ---- the real model (riskmm.models.RiskMM, demo config) on the tiny set


REAL = [
    "train.steps_stage1=2",
    "train.steps_stage2=2",
    "train.batch_size=1",
    "train.checkpoint_every=100",
]


def test_real_model_sigterm_then_resume_equals_the_uninterrupted_run(data, tmp_path):
    from riskmm.engine import train
    from riskmm.errors import Interrupted
    from riskmm.models import build_model

    cfg = load_config("demo", REAL)
    full = tmp_path / "full"
    train(cfg, full, data_dir=data, progress=False)

    run = tmp_path / "run"

    def signalling_model(c):
        # SIGTERM to this process inside the 2nd training forward (no watcher thread, no window
        # a late poll could miss): the loop sees it at step 3 and stops after that step.
        model = build_model(c)
        calls = []

        def hook(module, args, kwargs):
            if module.training:
                calls.append(1)
                if len(calls) == 2:
                    os.kill(os.getpid(), signal.SIGTERM)

        model.register_forward_pre_hook(hook, with_kwargs=True)
        return model

    with pytest.raises(Interrupted):
        train(cfg, run, data_dir=data, progress=False, model_factory=signalling_model)
    stopped = load_checkpoint(run / "checkpoints" / "last.pt")["step"]
    assert stopped == 3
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
            "train.lr_stage2=null",
            "--set",
            "train.grad_clip=null",
            # the whole pipeline diverges (the demo config freezes a perception stage 1 trained)
            "--set",
            "train.freeze_perception=false",
        ]
    )
    assert run_cli(args) == EXIT_NON_FINITE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "non-finite" in err[0]
    from riskmm.engine.checkpoint import model_from_checkpoint

    model, _, ck = model_from_checkpoint(run / "checkpoints" / "last.pt")
    assert ck["step"] < 3


def test_the_feature_cache_filled_in_batches_equals_one_sample_per_forward(data):
    from riskmm.engine import load_split
    from riskmm.engine.loop import FeatureCache
    from riskmm.models import build_model

    small = ["model.channels=8", "model.pfn_channels=8", "model.map_channels=8"]
    cfg = load_config("demo", [*small, "train.in_memory=true", "train.num_workers=0"])
    torch.manual_seed(0)
    model = build_model(cfg)
    model.freeze_perception(True)
    src = load_split(data, "train", cfg)
    one, three = FeatureCache(), FeatureCache(batch_size=3)
    one.fill(model, src, torch.device("cpu"))
    three.fill(model, src, torch.device("cpu"))
    assert set(one.store) == set(three.store) and len(one.store) == len(src)
    batch = src.batch([0, len(src) - 1])
    a, b = one.features(model, batch), three.features(model, batch)
    assert set(a) == {"features", "occupancy_feature"}  # the demo's perception holds F_p'
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="batch_size"):
        FeatureCache(batch_size=0)
