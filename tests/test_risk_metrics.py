"""risk_lift / risk_entropy against a brute-force loop, the bootstrap intervals against a direct
recomputation, and the paired ordering rule (issue 15)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from riskmm.grid import BevGrid
from riskmm.metrics import MetricAccumulator
from riskmm.metrics import risk as R
from riskmm.metrics.bootstrap import (
    bootstrap,
    ci95,
    paired,
    ratio_bootstrap,
    ratio_table,
    ratio_value,
    resample_counts,
    resample_plan,
)

# ---------------------------------------------------------------------------------------------
# conflict cells, lift, entropy


def _brute_conflict(path, pv, agents, av, centres):
    """DESIGN §4 word for word, one vehicle, plain Python loops."""
    n_a, k = agents.shape[:2]
    out = np.zeros(len(centres), bool)
    for a in range(n_a):
        if not av[a, 0]:
            continue
        if math.dist(agents[a, 0], path[0]) < R.SELF_RADIUS:
            continue
        near = False
        for i in range(k):
            for j in range(path.shape[0]):
                if av[a, i] and pv[j] and math.dist(agents[a, i], path[j]) <= R.CONFLICT_RANGE:
                    near = True
        if not near:
            continue
        for c, cen in enumerate(centres):
            for i in range(k):
                if av[a, i] and math.dist(cen, agents[a, i]) <= R.CELL_RADIUS:
                    out[c] = True
    return out


@given(st.integers(0, 10_000))
def test_conflict_cells_equal_a_brute_force_loop(seed):
    rng = np.random.default_rng(seed)
    n, n_a, k = 2, 4, 4
    path = np.cumsum(rng.normal(0, 3, (n, k, 2)), 1)
    pv = rng.random((n, k)) < 0.8
    pv[:, 0] = True
    agents = rng.normal(0, 12, (n, n_a, 1, 2)) + np.cumsum(rng.normal(0, 2, (n, n_a, k, 2)), 2)
    agents[0, 0, 0] = path[0, 0] + 0.3  # vehicle 0 itself is among the agents
    av = rng.random((n, n_a, k)) < 0.8
    xs, ys = np.meshgrid(np.arange(-20, 20, 1.6) + 0.8, np.arange(-12, 12, 1.6) + 0.8)
    centres = np.stack([xs.ravel(), ys.ravel()], -1)
    args = (torch.tensor(path), torch.tensor(pv), torch.tensor(agents), torch.tensor(av))
    got = R.conflict_cells(*args, torch.tensor(centres)).numpy()
    # the windowed form (only the cells around each position), on the same regular grid; agents
    # off the grid are in the random draw too
    grid = BevGrid(-20.0, -12.0, 20.0, 12.0, 1.6)
    assert grid.shape == xs.shape
    windowed = R.conflict_cells(*args, torch.tensor(centres), grid=grid).numpy()
    for v in range(n):
        want = _brute_conflict(path[v], pv[v], agents[v], av[v], centres)
        np.testing.assert_array_equal(got[v], want)
        np.testing.assert_array_equal(windowed[v], want)


def test_lift_and_entropy_by_hand():
    hw = 10
    uniform = torch.full((1, hw), 1 / hw)
    cells = torch.zeros(1, hw, dtype=torch.bool)
    cells[0, :2] = True
    assert R.lift(uniform, cells).item() == pytest.approx(1.0)
    assert R.entropy(uniform).item() == pytest.approx(1.0)
    focused = torch.zeros(1, hw)
    focused[0, 0] = 1.0
    assert R.lift(focused, cells).item() == pytest.approx(hw / 2)  # all mass on C: H·W / |C|
    assert R.entropy(focused).item() == pytest.approx(0.0, abs=1e-12)
    half = torch.tensor([[0.5, 0.0, 0.5] + [0.0] * 7])
    assert R.lift(half, cells).item() == pytest.approx(0.5 * hw / 2)
    assert R.entropy(half).item() == pytest.approx(math.log(2) / math.log(hw))
    assert math.isnan(R.lift(uniform, torch.zeros(1, hw, dtype=torch.bool)).item())


def test_supervision_loss_is_least_on_the_target():
    cells = torch.zeros(2, 6, dtype=torch.bool)
    cells[0, [1, 2]] = True  # vehicle 1 has none: left out
    target = torch.tensor([[0, 0.5, 0.5, 0, 0, 0], [1 / 6] * 6])
    other = torch.tensor([[0.1, 0.4, 0.4, 0.1, 0, 0], [1 / 6] * 6])
    assert R.supervision_loss(target, cells) < R.supervision_loss(other, cells)
    assert R.supervision_loss(target, cells).item() == pytest.approx(math.log(2))


def test_the_accumulator_reports_the_mean_lift_over_samples_with_conflict_cells():
    acc = MetricAccumulator()
    acc.add_risk(torch.tensor([2.0, float("nan")]), torch.tensor([0.5, 0.7]))
    acc.add_risk(torch.tensor([4.0]), torch.tensor([0.9]))
    m = acc.compute()
    assert m["risk_lift"] == pytest.approx(3.0) and m["risk_entropy"] == pytest.approx(0.7)


# ---------------------------------------------------------------------------------------------
# bootstrap over scenes


def _scene_acc(rng, n_samples):
    acc = MetricAccumulator()
    for _ in range(n_samples):
        gt = np.array([[rng.uniform(-5, 5), rng.uniform(-5, 5), 4.0, 2.0, 0.0]])
        pred = gt + np.array([[rng.normal(0, 0.8), rng.normal(0, 0.8), 0, 0, 0]])
        acc.add_detection(pred, np.array([rng.random()]), gt)
        plan = np.zeros((1, 7, 3))
        plan[0, :, 0] = np.arange(7) * rng.uniform(1, 3)
        gt_plan = np.zeros((1, 7, 3))
        gt_plan[0, :, 0] = np.arange(7) * 2.0
        acc.add_planning(
            plan,
            gt_plan,
            np.array([[4.5, 2.0]]),
            np.zeros((1, 0, 7, 3)),
            np.zeros((1, 0, 2)),
            np.zeros((1, 0, 7), bool),
        )
        acc.add_risk(np.array([rng.uniform(0.5, 5)]), np.array([rng.uniform(0.8, 1)]))
    return acc


def test_merged_equals_accumulating_the_same_frames_again():
    rng = np.random.default_rng(0)
    scenes = [_scene_acc(rng, 3) for _ in range(4)]
    counts = [2, 0, 1, 3]
    merged = MetricAccumulator.merged(scenes, counts).compute()
    # the same frames fed again, scene by scene, as often as counted
    rng = np.random.default_rng(0)
    again = MetricAccumulator()
    for c, _ in zip(counts, range(4), strict=True):
        state = rng.bit_generator.state
        for _ in range(c):
            rng.bit_generator.state = state
            one = _scene_acc(rng, 3)
            again = MetricAccumulator.merged([again, one])
        if c == 0:
            _scene_acc(rng, 3)
    want = again.compute()
    for k in ("ap@0.5", "ade", "cr", "risk_lift", "risk_entropy"):
        assert merged[k] == pytest.approx(want[k], nan_ok=True), k


def test_bootstrap_resamples_whole_scenes_and_its_interval_holds_the_estimate():
    rng = np.random.default_rng(1)
    scenes = [_scene_acc(rng, 4) for _ in range(6)]
    boot = bootstrap(scenes, ["ade", "ap@0.5", "risk_lift"], n=200, seed=3)
    counts = resample_counts(6, 200, 3)
    assert counts.shape == (200, 6) and (counts.sum(1) == 6).all()
    i = 17  # one resample recomputed directly
    direct = MetricAccumulator.merged(scenes, counts[i]).compute()
    assert boot["ade"][i] == pytest.approx(direct["ade"])
    full = MetricAccumulator.merged(scenes).compute()
    lo, hi = ci95(boot["ade"])
    assert lo <= full["ade"] <= hi and lo < hi
    # same seed, same resamples
    again = bootstrap(scenes, ["ade"], n=200, seed=3)
    np.testing.assert_array_equal(again["ade"], boot["ade"])


def test_the_bootstrap_over_seeds_and_scenes_equals_a_brute_force_loop():
    """DESIGN §4: with several training seeds a resample draws seeds and scenes together; its
    value is the mean over the drawn seeds of each seed's metric on the drawn scenes."""
    rng = np.random.default_rng(5)
    n_scenes, n_seeds, n = 5, 3, 40
    rows = {  # row -> per seed, per scene accumulators (two planners on the same scenes)
        r: [[_scene_acc(rng, int(rng.integers(1, 4))) for _ in range(n_scenes)] for _ in range(3)]
        for r in ("a", "b")
    }
    keys = ("ade", "cr", "risk_lift", "risk_entropy")
    scenes_c, seeds_c = resample_plan(n_scenes, n_seeds, n, seed=2)
    assert scenes_c.shape == (n, n_scenes) and (scenes_c.sum(1) == n_scenes).all()
    assert seeds_c.shape == (n, n_seeds) and (seeds_c.sum(1) == n_seeds).all()
    np.testing.assert_array_equal(scenes_c, resample_counts(n_scenes, n, 2))  # same scene draws
    boots = {
        r: ratio_bootstrap([ratio_table(s, keys) for s in per], keys, scenes_c, seeds_c)
        for r, per in rows.items()
    }
    for i in range(n):  # brute force: merge, compute, average over the drawn seeds
        for r, per in rows.items():
            for k in keys:
                vals = []
                for s, times in enumerate(seeds_c[i]):
                    m = MetricAccumulator.merged(per[s], scenes_c[i]).compute()[k]
                    vals += [m] * int(times)
                assert boots[r][k][i] == pytest.approx(np.mean(vals)), (r, k, i)
    # the point value: the mean over seeds of each seed's value on every scene
    for k in keys:
        want = np.mean([MetricAccumulator.merged(s).compute()[k] for s in rows["a"]])
        got = ratio_value([ratio_table(s, keys) for s in rows["a"]], k)
        assert got == pytest.approx(want)
    # a row without seeds (a reference) is the same whatever seeds are drawn
    ref = ratio_bootstrap([ratio_table(rows["a"][0], keys)], keys, scenes_c, seeds_c)
    for i in range(n):
        assert ref["ade"][i] == pytest.approx(
            MetricAccumulator.merged(rows["a"][0], scenes_c[i]).compute()["ade"]
        )
    # the paired difference uses the same draws for both rows
    d = boots["a"]["ade"] - boots["b"]["ade"]
    assert np.isfinite(d).all()


# ---------------------------------------------------------------------------------------------
# the ordering rule


def test_paired_holds_only_when_the_interval_of_the_difference_excludes_zero():
    base = np.linspace(1.0, 2.0, 100)
    better = base - 0.5  # a is lower by 0.5 in every resample
    p = paired(1.0, 1.5, better, base, lower=True)
    assert p["held"] and p["diff"] == pytest.approx(-0.5) and p["ci95"][1] < 0
    # noisy difference that straddles 0: not shown
    noisy = base + np.where(np.arange(100) % 2 == 0, -0.3, 0.3)
    assert not paired(1.0, 1.0, noisy, base, lower=True)["held"]
    # the claim on the wrong side
    assert not paired(2.0, 1.5, base + 0.5, base, lower=True)["held"]
    # higher is better
    assert paired(0.3, 0.2, base + 0.1, base, lower=False)["held"]
    # NaN: not shown
    p = paired(float("nan"), 1.0, base, base, lower=True)
    assert not p["held"]
    p = paired(1.0, 2.0, np.full(100, np.nan), base, lower=True)
    assert not p["held"] and all(math.isnan(v) for v in p["ci95"])


def test_the_batch_form_equals_the_per_vehicle_form_on_a_toy_batch():
    from riskmm.config import load_config
    from riskmm.data import toy_batch
    from riskmm.models.risk_map import cell_centres

    cfg = load_config("demo")
    batch = toy_batch(cfg.data, batch_size=3, agents=2, boxes=8, seed=7)
    centres = cell_centres(cfg.data.bev_grid())
    path, pv, agents, av, sample = R.vehicle_paths_and_agents(batch)
    per_vehicle = R.conflict_cells(path, pv, agents[sample], av[sample], centres)
    batched = R.batch_conflict_cells(batch, centres)
    assert batched.shape == (int(batch["veh_mask"].sum()), centres.shape[0])
    assert batched.any()
    torch.testing.assert_close(batched, per_vehicle)
    # and the ego's row against the brute force
    e = 0
    want = _brute_conflict(
        path[e].numpy(),
        pv[e].numpy(),
        agents[sample[e]].numpy(),
        av[sample[e]].numpy(),
        centres.numpy(),
    )
    np.testing.assert_array_equal(batched[e].numpy(), want)
