"""Two CPU processes (gloo): the result equals one process trained on the union of their batches,
and an exception on one process stops both (DESIGN §7; riskmm.engine.distributed).

The stand-in model of tests/_standin.py runs with ``RISKMM_STANDIN_EXACT=1``: float64 (a float32
sum over the 1e5 occupancy cells alone rounds differently between one batch of 4 and two of 2 by
~1e-4), no dropout, losses that are means of per-sample means (so the mean of two processes'
losses over b samples each is the loss over the 2b samples), and initial parameters shifted by the
rank (so replicas that missed the start-up broadcast differ).

On one host gloo also notices a peer that exited ("Connection closed by peer"), so the failure
test asserts how rank 0 ended: with the agreed error naming rank 1, which it raises at the next
meeting point whether or not the failed process is still alive (with nccl, or a failed process
that lingers, nothing else would stop it before the collective timeout)."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import riskmm
from _standin import standin_factory
from _tiny_data import tiny_synth
from riskmm.config import load_config
from riskmm.engine.loop import train
from riskmm.engine.source import epoch_batches

HERE = Path(__file__).parent
SCRIPT = str(HERE / "_riskmm_standin_cli.py")
RISKMM_ROOT = str(Path(riskmm.__file__).resolve().parent.parent)
# (gloo goes on loopback by riskmm's one-host rule: GLOO_SOCKET_IFNAME is left unset here)
ENV = {
    **{k: v for k, v in os.environ.items() if k != "GLOO_SOCKET_IFNAME"},
    "OMP_NUM_THREADS": "1",
    "PYTHONPATH": os.pathsep.join([RISKMM_ROOT, os.environ.get("PYTHONPATH", "")]),
}
TORCHRUN = [
    sys.executable,
    "-m",
    "torch.distributed.run",
    "--standalone",
    # One host: every connection on loopback, so the job never depends on the machine's host
    # name resolving (it does not in every sandbox; c10d then retries the store for minutes).
    "--local-addr=127.0.0.1",
    "--nproc_per_node=2",
]
STEPS = [
    "train.steps_stage1=3",
    "train.steps_stage2=3",
    "train.checkpoint_every=4",
    "train.num_threads=1",
]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_synth(tmp_path_factory)


def _log(run: Path) -> list[dict]:
    lines = (run / "log.jsonl").read_text().split("\n")[:-1]
    return [r for r in map(json.loads, filter(str.strip, lines)) if "loss" in r]


def _sets(batches):
    return [sorted(b) for b in batches]


def test_two_processes_equal_one_process_on_the_union_of_their_batches(data, tmp_path, monkeypatch):
    cfg_two = load_config("demo", [*STEPS, "train.batch_size=2"])
    cfg_one = load_config("demo", [*STEPS, "train.batch_size=4"])
    n = len(riskmm.engine.load_split(data, "train", cfg_one))
    # The premise: step j of one process with batch 2b sees exactly the samples that the two
    # processes see together at their step j with batch b (epoch_batches interleaves the ranks).
    for epoch in range(3):
        one = epoch_batches(n, 4, cfg_one.train.seed, epoch)
        r0, r1 = (epoch_batches(n, 2, cfg_two.train.seed, epoch, r, 2) for r in (0, 1))
        assert len(one) == len(r0) == len(r1)
        assert _sets(one) == _sets([a + b for a, b in zip(r0, r1, strict=True)])
        assert all(len(a) == len(b) for a, b in zip(r0, r1, strict=True))  # equal weights

    run2, prefix = tmp_path / "two", str(tmp_path / "params_rank")
    cmd = [*TORCHRUN, SCRIPT, "--save-params", prefix, "train", "--data", str(data)]
    cmd += ["--out", str(run2), "--set", *STEPS, "train.batch_size=2"]
    env = {**ENV, "RISKMM_STANDIN_EXACT": "1"}
    p = subprocess.run(cmd, env=env, timeout=300, capture_output=True, text=True)
    assert p.returncode == 0, (
        f"torchrun exit {p.returncode}:\n{p.stdout[-2000:]}\n{p.stderr[-6000:]}"
    )
    p0, p1 = (torch.load(f"{prefix}{r}.pt") for r in (0, 1))

    monkeypatch.setenv("RISKMM_STANDIN_EXACT", "1")
    monkeypatch.delenv("RANK", raising=False)
    run1 = tmp_path / "one"
    one = train(cfg_one, run1, data_dir=data, model_factory=standin_factory, progress=False)
    single = one.model.state_dict()

    # Rank 1's own initialisation differs from rank 0's: only the broadcast makes them one.
    monkeypatch.setenv("RANK", "1")
    torch.manual_seed(cfg_one.train.seed)
    shifted = standin_factory(cfg_one).state_dict()
    monkeypatch.setenv("RANK", "0")
    torch.manual_seed(cfg_one.train.seed)
    start = standin_factory(cfg_one).state_dict()
    assert not any(torch.equal(start[k], shifted[k]) for k in start)

    assert set(p0) == set(p1) == set(single)
    assert all(torch.equal(p0[k], p1[k]) for k in p0), "the replicas differ"
    for k in single:
        assert torch.allclose(p0[k], single[k], rtol=0, atol=1e-6), k
    assert not all(torch.equal(p0[k], start[k]) for k in start)  # it did train

    # Losses and the norm of the averaged gradient, step by step: a sum of the gradients instead
    # of their mean doubles grad_norm, which Adam's scale invariance would hide in the parameters.
    two_log, one_log = _log(run2), _log(run1)
    assert [r["step"] for r in two_log] == [r["step"] for r in one_log] == list(range(1, 7))
    for a, b in zip(two_log, one_log, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            if k.startswith("loss"):
                assert a[k] == pytest.approx(b[k], rel=1e-6, abs=1e-9), (a["step"], k)
        assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-6), a["step"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    "launcher, where", [("torchrun", "forward"), ("separate", "backward")], ids=str
)
def test_an_exception_on_one_process_stops_every_process(data, tmp_path, launcher, where):
    """Rank 1 raises in its 3rd training forward (or that step's backward); both processes must
    end on their own, non-zero, within a minute: rank 1 with its error, rank 0 with the agreed
    one naming rank 1 (not by a collective timeout, nor only because torchrun's agent stops the
    group: "separate" starts the two processes without an agent, as on two hosts)."""
    ends = str(tmp_path / "end_rank")
    args = [SCRIPT, "--exit-file", ends, "train", "--data", str(data), "--out", str(tmp_path)]
    args += ["--no-progress", "--set", *STEPS, "train.batch_size=2"]
    spec = "1:3" + (":backward" if where == "backward" else "")
    env = {**ENV, "RISKMM_STANDIN_FAIL": spec}
    t0 = time.time()
    if launcher == "torchrun":
        # A slower agent monitor leaves each process the time to record how it ended itself.
        cmd = [*TORCHRUN, "--monitor-interval=2", *args]
        procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)]
    else:
        port = _free_port()
        procs = []
        for rank in (0, 1):
            place = {"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": "2"}
            place.update(LOCAL_WORLD_SIZE="2", MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
            procs.append(
                subprocess.Popen(
                    [sys.executable, *args],
                    env={**env, **place},
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                )
            )
    outputs = []
    try:
        for p in procs:
            out, _ = p.communicate(timeout=max(1.0, 90 - (time.time() - t0)))
            outputs.append(out.decode(errors="replace"))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    elapsed = time.time() - t0
    tail = "\n".join(o[-3000:] for o in outputs)
    assert all(p.returncode != 0 for p in procs), tail
    assert elapsed < 60, f"{elapsed:.0f} s"
    end = {r: Path(f"{ends}{r}").read_text().strip() for r in (0, 1)}
    injected = "stand-in: injected failure on rank 1 at training forward 3"
    assert end[1].startswith(f"raised RuntimeError: {injected}"), end
    assert end[0].startswith("raised PeerFailure: process 1 of 2 failed: RuntimeError: "), end
    assert injected in end[0]


def test_averaged_gradients_keep_their_parameters_layout(tmp_path):
    """Issue 22: the backbone's channels_last weights must get channels_last gradients back from
    the all-reduce (the fused AdamW needs equal strides), and the values must be the mean of the
    two ranks' gradients."""
    out = str(tmp_path / "g")
    _two_ranks("_grad_layout.py", out)
    res = [json.loads(Path(f"{out}{r}.json").read_text()) for r in range(2)]
    assert res[0]["channels_last"], "the premise: the backbone has channels_last weights"
    assert res[0]["bad"] == [] and res[1]["bad"] == [], res[0]["bad"] or res[1]["bad"]
    avg = [torch.load(f"{out}{r}.pt") for r in range(2)]
    own = [torch.load(f"{out}{r}_own.pt") for r in range(2)]
    for name in avg[0]:
        want = (own[0][name] + own[1][name]) / 2
        torch.testing.assert_close(avg[0][name], want)
        torch.testing.assert_close(avg[1][name], want)


def test_validation_is_shared_by_both_processes_and_equals_one_process(data, tmp_path):
    """Issue 22: with train.eval_every every process evaluates its share of the validate batches
    (contiguous blocks) and all get the merged result, so no rank waits in a collective while
    rank 0 validates: the last validation record of a 2-process run equals one process's
    evaluation of the same final model at the same batch size."""
    from riskmm.engine import SampleSource, evaluate, load_checkpoint
    from riskmm.engine.checkpoint import load_weights

    root = tmp_path / "with_validate"
    root.mkdir()
    (root / "train").symlink_to(data / "train", target_is_directory=True)
    (root / "validate").symlink_to(data / "test", target_is_directory=True)
    run2 = tmp_path / "two"
    cmd = [*TORCHRUN, SCRIPT, "train", "--data", str(root), "--out", str(run2), "--no-progress"]
    cmd += ["--set", *STEPS, "train.eval_every=3", "train.batch_size=2"]
    env = {**ENV, "RISKMM_STANDIN_EXACT": "1"}
    p = subprocess.run(cmd, env=env, timeout=300, capture_output=True, text=True)
    assert p.returncode == 0, f"{p.stdout[-2000:]}\n{p.stderr[-4000:]}"
    lines = (run2 / "log.jsonl").read_text().splitlines()
    val = [r for r in map(json.loads, filter(str.strip, lines)) if "val_ade" in r]
    assert val and val[-1]["step"] == 6
    ck = load_checkpoint(run2 / "checkpoints" / "last.pt")
    cfg = load_config("demo", [*STEPS, "train.batch_size=2"])
    old = os.environ.get("RISKMM_STANDIN_EXACT")
    os.environ["RISKMM_STANDIN_EXACT"] = "1"
    try:
        model = standin_factory(cfg)
    finally:
        if old is None:
            os.environ.pop("RISKMM_STANDIN_EXACT")
    load_weights(model, ck["model"], "last.pt")
    from riskmm.data import V2XSampleDataset

    src = SampleSource(V2XSampleDataset(root, "validate", cfg.data, progress=False), in_memory=True)
    one = evaluate(model, src, cfg, n_boot=0, batch_size=2)["metrics"]
    for k in ("ade", "ap@0.5", "ap@0.7", "cr", "epa", "occupancy_auc"):
        want = one[k]
        got = val[-1][f"val_{k}"]
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12), k


def test_evaluation_is_split_over_the_processes_and_merged_exactly(tmp_path):
    """evaluate(dist=...): each of 2 processes builds and evaluates only its contiguous share of
    the batches, and both get the same metrics as one process evaluating them all."""
    out = str(tmp_path / "e")
    _two_ranks("_shared_eval.py", out)
    res = [json.loads(Path(f"{out}{r}.json").read_text()) for r in range(2)]
    assert res[0]["built"] == [[0], [1], [2]] and res[1]["built"] == [[3], [4], [5]]
    assert res[0]["metrics"] == res[1]["metrics"] and res[0]["scenes"] == 3

    import importlib

    sys.path.insert(0, str(HERE))
    shared = importlib.import_module("_shared_eval")
    from riskmm.engine.evaluation import evaluate

    cfg = load_config("demo")
    torch.manual_seed(0)
    model = standin_factory(cfg)
    one = evaluate(model, shared.Toy(cfg, 6), cfg, n_boot=0, batch_size=1)["metrics"]
    for k, v in res[0]["metrics"].items():
        if v is None or one[k] is None:
            assert v is None and one[k] is None, k
        else:
            assert v == pytest.approx(one[k], rel=1e-12, abs=1e-12), k


def test_a_failed_share_of_the_evaluation_stops_both_processes_naming_it(tmp_path):
    """A batch that raises on process 1 during evaluate(dist=...): both processes raise (process
    0 naming process 1 and the error), neither waits for the other's share in the gather."""
    out = str(tmp_path / "f")
    t0 = time.monotonic()
    _two_ranks("_shared_eval.py", out, {"RISKMM_EVAL_FAIL": "1"})
    assert time.monotonic() - t0 < 120
    res = [json.loads(Path(f"{out}{r}.json").read_text()) for r in range(2)]
    assert res[1]["error"] == "ValueError: toy: a broken sample"
    assert res[0]["error"] == "ValueError: process 1 of 2 failed: toy: a broken sample"


def _two_ranks(script: str, out: str, extra_env: dict | None = None) -> None:
    """Runs tests/<script> OUT as 2 gloo ranks on this host (no agent) and waits for both."""
    port = _free_port()
    env = {
        **ENV,
        **(extra_env or {}),
        "WORLD_SIZE": "2",
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(port),
    }
    procs = [
        subprocess.Popen(
            [sys.executable, str(HERE / script), out],
            env={**env, "RANK": str(r), "LOCAL_RANK": str(r), "LOCAL_WORLD_SIZE": "2"},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for r in range(2)
    ]
    for p in procs:
        text, _ = p.communicate(timeout=240)
        assert p.returncode == 0, text
