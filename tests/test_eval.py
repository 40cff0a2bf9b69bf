"""riskmm eval / viz: every DESIGN §7 metric on a tiny set, the references, the sweep figure, and
the one-line exit 2 for missing, truncated, corrupt and foreign checkpoints (stand-in model of
tests/_standin.py; the real model's run is the demo test)."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import riskmm
from _standin import standin_factory
from _tiny_data import tiny_synth
from riskmm.cli import build_parser
from riskmm.cli.eval import run_cli
from riskmm.config import load_config
from riskmm.data import toy_batch
from riskmm.engine import evaluate, sweep, train
from riskmm.engine.evaluation import METRICS
from riskmm.errors import EXIT_BAD_INPUT
from riskmm.report.figures import plot_sweep, render
from riskmm.report.tables import markdown_table

HERE = Path(__file__).parent


class ToySource:
    """Toy batches (riskmm.data.toy_batch, the collate layout) as a sample source."""

    def __init__(self, cfg, n):
        self.cfg, self.n = cfg, n

    def __len__(self):
        return self.n

    def batch(self, indices):
        return toy_batch(self.cfg.data, batch_size=len(indices), seed=int(indices[0]))

    def batches(self, lists):
        for b in lists:
            yield self.batch(b)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_synth(tmp_path_factory)


@pytest.fixture(scope="module")
def checkpoint(data, tmp_path_factory):
    cfg = load_config("demo", ["train.steps_stage1=1", "train.steps_stage2=1"])
    run = tmp_path_factory.mktemp("run")
    train(cfg, run, data_dir=data, model_factory=standin_factory, progress=False)
    return run / "checkpoints" / "last.pt"


def test_eval_cli_writes_every_metric_and_the_references(data, checkpoint, tmp_path, capsys):
    out = tmp_path / "eval.json"
    args = build_parser().parse_args(
        [
            "eval",
            "--checkpoint",
            str(checkpoint),
            "--data",
            str(data),
            "--out",
            str(out),
            "--no-progress",
            "--batch-size",
            "4",
            "--set",
            "data.pos_noise_std=0.2",
        ]
    )
    assert run_cli(args, model_factory=standin_factory) == 0
    res = json.loads(out.read_text())
    assert res["meta"]["batch_size"] == 4
    assert list(res["metrics"]) == list(METRICS)
    assert all(isinstance(res["metrics"][k], float) for k in METRICS)
    assert res["metrics"]["bits_per_frame"] >= 0 and res["metrics"]["latency_ms"] > 0
    assert set(res["references"]) == {"constant_velocity", "gt_trajectory", "route_cv"}
    assert res["meta"]["frames"] == 6 and res["meta"]["overrides"] == ["data.pos_noise_std=0.2"]
    table = capsys.readouterr().out
    assert "| model |" in table and "| constant_velocity |" in table and "ap@0.5" in table


def test_evaluate_on_toy_batches_gives_the_expected_numbers():
    cfg = load_config("demo")
    model = standin_factory(cfg)
    res = evaluate(model, ToySource(cfg, 3), cfg)
    m, ref = res["metrics"], res["references"]
    # The stand-in refines the GT boxes by a few cm: every box is found at IoU 0.5.
    assert m["ap@0.3"] == pytest.approx(1.0) and m["ap@0.5"] == pytest.approx(1.0)
    # Toy egos drive straight at a constant 6 m/s: constant velocity is exact.
    assert ref["constant_velocity"]["ade"] == pytest.approx(0.0, abs=1e-6)
    # ... and so is route_cv: the toy routes are the straight line ahead
    assert ref["route_cv"]["ade"] == pytest.approx(0.0, abs=1e-5)
    assert ref["gt_trajectory"]["ade"] == 0.0
    # One-sample toy batches have three agents: two senders of 1024 bits each.
    assert m["bits_per_frame"] == pytest.approx(2 * 1024)
    assert res["meta"]["planning_scenarios"] == 3
    assert 0 <= m["cr"] <= 1 and 0 <= m["cr_gt"] <= 1


def test_sweep_and_its_figure(tmp_path):
    cfg = load_config("demo")
    model = standin_factory(cfg)
    res = sweep(
        {"a": model},
        lambda c: ToySource(c, 1),
        cfg,
        grid={"pos_noise_std": (0.5, 1.0), "delay_ms": (300.0,)},
    )
    assert set(res) == {"clean", "pos_noise_std", "delay_ms"}
    assert res["pos_noise_std"]["values"] == [0.5, 1.0] and len(res["pos_noise_std"]["a"]) == 2
    plot_sweep(res, tmp_path / "sweep.png")
    assert (tmp_path / "sweep.png").stat().st_size > 5000
    md = markdown_table({"a": res["clean"]["a"]})
    assert md.count("\n") == 2


def test_viz_writes_fig3_and_fig4(tmp_path):
    cfg = load_config("demo")
    paths = render(standin_factory(cfg), [toy_batch(cfg.data, batch_size=2)], cfg, tmp_path)
    assert len(paths) == 4 and all(os.path.getsize(p) > 10000 for p in paths)


def _bad_checkpoints(tmp, good: Path):
    raw = good.read_bytes()
    (tmp / "truncated.pt").write_bytes(raw[: len(raw) // 2])
    (tmp / "garbage.pt").write_bytes(b"not a checkpoint at all" * 10)
    torch.save({"state_dict": {"w": torch.zeros(2)}}, tmp / "foreign.pt")
    return {
        "missing": tmp / "missing.pt",
        "truncated": tmp / "truncated.pt",
        "garbage": tmp / "garbage.pt",
        "foreign": tmp / "foreign.pt",
    }


@pytest.mark.parametrize("kind", ["missing", "truncated", "garbage", "foreign"])
def test_bad_checkpoint_exits_2_with_one_line_naming_the_file(
    kind, data, checkpoint, tmp_path, capsys
):
    path = _bad_checkpoints(tmp_path, checkpoint)[kind]
    args = build_parser().parse_args(
        ["eval", "--checkpoint", str(path), "--data", str(data), "--no-progress"]
    )
    assert run_cli(args, model_factory=standin_factory) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and err[0].startswith("riskmm eval: error:")


def test_bad_checkpoint_from_the_shell_has_no_traceback(data, checkpoint, tmp_path):
    path = _bad_checkpoints(tmp_path, checkpoint)["truncated"]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(
            [str(Path(riskmm.__file__).resolve().parent.parent), os.environ.get("PYTHONPATH", "")]
        ),
    }
    p = subprocess.run(
        [sys.executable, "-m", "riskmm", "eval", "--checkpoint", str(path), "--data", str(data)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert str(path) in p.stderr


def test_eval_metrics_do_not_depend_on_the_batch_size(data):
    """The real (untrained) model on the tiny set: batches of 1, 4 and all 6 samples give the same
    metrics (padding of vehicles and boxes across samples changes nothing); latency aside."""
    from riskmm.data import V2XSampleDataset
    from riskmm.engine import SampleSource
    from riskmm.models import build_model

    cfg = load_config("demo")
    torch.manual_seed(0)
    model = build_model(cfg)
    src = SampleSource(V2XSampleDataset(data, "test", cfg.data), in_memory=True)
    runs = {bs: evaluate(model, src, cfg, n_boot=50, batch_size=bs) for bs in (1, 4, 6)}
    assert len(src) == 6 and runs[1]["meta"]["planning_scenarios"] > 0
    assert all(math.isfinite(runs[1]["metrics"][k]) for k in ("ade", "cr", "epa"))
    tol = dict(rel=1e-5, abs=1e-6, nan_ok=True)
    for bs in (4, 6):
        assert runs[bs]["meta"]["batch_size"] == bs
        for k, v in runs[1]["metrics"].items():
            if k != "latency_ms":
                assert runs[bs]["metrics"][k] == pytest.approx(v, **tol), k
        for k, (lo, hi) in runs[1]["ci95"].items():
            assert runs[bs]["ci95"][k] == pytest.approx([lo, hi], **tol), k


def test_eval_cli_json_of_the_real_model_has_every_key_its_intervals_and_the_risk_map(
    data, tmp_path
):
    """``riskmm eval`` of a (briefly trained) RiskMM checkpoint: the JSON keys of DESIGN §7, a
    95 % interval for each resampled metric that contains its value, the references with
    route_cv, and risk_lift / risk_entropy for a model with a risk map."""
    small = ["model.channels=8", "model.pfn_channels=8", "model.map_channels=8"]
    cfg = load_config("demo", [*small, "train.steps_stage1=1", "train.steps_stage2=1"])
    run = tmp_path / "run"
    train(cfg, run, data_dir=data, progress=False)
    out = tmp_path / "eval.json"
    args = build_parser().parse_args(
        ["eval", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--data", str(data)]
        + ["--out", str(out), "--no-progress", "--batch-size", "3"]
    )
    assert run_cli(args) == 0
    res = json.loads(out.read_text())
    assert set(res) >= {"metrics", "references", "ci95", "references_ci95", "meta"}
    assert list(res["metrics"])[: len(METRICS)] == list(METRICS)
    assert {"risk_lift", "risk_entropy"} <= set(res["metrics"])
    assert set(res["references"]) == {"constant_velocity", "gt_trajectory", "route_cv"}
    resampled = [k for k in res["metrics"] if k not in ("bits_per_frame", "latency_ms")]
    assert set(res["ci95"]) >= set(resampled) - {"cr_gt"}
    for k, (lo, hi) in res["ci95"].items():
        v = res["metrics"][k]
        if v is not None and lo is not None and hi is not None:
            assert lo - 1e-9 <= v <= hi + 1e-9, (k, lo, v, hi)
    for name, cis in res["references_ci95"].items():
        for k, (lo, hi) in cis.items():
            v = res["references"][name][k]
            if v is not None and lo is not None:
                assert lo - 1e-9 <= v <= hi + 1e-9, (name, k)
    assert res["meta"]["scenes"] >= 1 and res["meta"]["batch_size"] == 3


def test_a_shared_perception_gives_every_model_the_numbers_of_its_own_evaluation(data):
    """Two models with one frozen perception (their planners differ): evaluating the second
    with the perception dict the first filled (its perception outputs, decoded detection terms,
    occupancy terms, reference terms and conflict cells kept per batch) gives exactly the
    numbers of evaluating it alone; it decodes no detection and runs no perception."""
    from riskmm.data import V2XSampleDataset
    from riskmm.engine import SampleSource
    from riskmm.models import build_model

    cfg = load_config("demo")
    torch.manual_seed(0)
    first = build_model(cfg)
    torch.manual_seed(1)
    second = build_model(cfg)
    prefixes = tuple(f"{n}." for n in first.PERCEPTION)
    second.load_state_dict(
        {k: v for k, v in first.state_dict().items() if k.startswith(prefixes)}, strict=False
    )
    with torch.no_grad():  # a planner unlike the first's (an untrained one starts at zero cost)
        for name, p in second.named_parameters():
            if not name.startswith(prefixes):
                p.add_(0.3 * torch.randn_like(p))
    src = SampleSource(V2XSampleDataset(data, "test", cfg.data), in_memory=True)
    alone = evaluate(second, src, cfg, n_boot=20, batch_size=2)
    shared: dict = {}
    evaluate(first, src, cfg, n_boot=20, batch_size=2, perception=shared)
    calls = {"detect": 0, "perception": 0}
    for name in calls:
        fn = getattr(second, name)

        def counted(*a, _fn=fn, _name=name, **k):
            calls[_name] += 1
            return _fn(*a, **k)

        setattr(second, name, counted)
    again = evaluate(second, src, cfg, n_boot=20, batch_size=2, perception=shared)
    assert calls == {"detect": 0, "perception": 0}
    assert alone["meta"]["planning_scenarios"] > 0
    assert alone["metrics"]["ade"] != evaluate(first, src, cfg, n_boot=0)["metrics"]["ade"]
    exact = lambda d: json.dumps(d, sort_keys=True)  # noqa: E731 (NaN == NaN, bit for bit)
    alone["metrics"].pop("latency_ms"), again["metrics"].pop("latency_ms")
    for part in ("metrics", "references", "ci95", "references_ci95"):
        assert exact(again[part]) == exact(alone[part]), part
    for kind in ("metrics", "route_cv", "constant_velocity"):
        a, b = alone["ratio_tables"][kind], again["ratio_tables"][kind]
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(b[k], a[k], err_msg=f"{kind} {k}")
