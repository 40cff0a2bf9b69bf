"""riskmm.ops.mpc_solve (DESIGN §3) against independent references written here: the dense KKT
system solved by numpy, scipy's SLSQP on the bounded QP, finite differences (gradcheck), and the
problem's own optimality / feasibility properties."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import scipy.optimize
import torch
from hypothesis import given
from hypothesis import strategies as st

from riskmm import _core
from riskmm.errors import NonFiniteError
from riskmm.ops import mpc_solve, mpc_solve_torch
from riskmm.ops.mpc import (
    RIDGE,
    STATUS_INFEASIBLE,
    STATUS_MAX_ITER,
    STATUS_NOT_PD,
    STATUS_OK,
)

DT = 0.5


def make_problem(b, t, seed, dtype=torch.float64, *, zero_speed=False, zero_q=False):
    """Random convex problems: Q = MᵀM (full), R full symmetric PD, speeds 5-8 m/s."""
    gen = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.randn(*s, generator=gen, dtype=torch.float64)  # noqa: E731
    m = rnd(b, t, 4, 4)
    q = m.transpose(-1, -2) @ m
    if zero_q:
        q[:, :, 2, :] = 0
        q[:, :, :, 2] = 0
    rm = rnd(b, t, 2, 2)
    r = rm.transpose(-1, -2) @ rm + 0.3 * torch.eye(2, dtype=torch.float64)
    x0 = torch.stack(
        [rnd(b), 5 + 3 * torch.rand(b, generator=gen, dtype=torch.float64), rnd(b), 0.1 * rnd(b)],
        1,
    )
    v = 8 * torch.rand(b, t, generator=gen, dtype=torch.float64)
    if zero_speed:
        v[: max(1, b // 2)] = 0
    wb = 2 + 2 * torch.rand(b, generator=gen, dtype=torch.float64)
    out = (x0, q, r, rnd(b, t, 4), rnd(b, t, 2), v, wb)
    return tuple(a.to(dtype) for a in out)


def dynamics_np(v, wb):
    a = np.eye(4)
    a[0, 1] = DT
    a[2, 3] = DT * v
    bm = np.zeros((4, 2))
    bm[1, 0] = DT
    bm[3, 1] = DT * v / wb
    return a, bm


def dense_kkt(prob, i, ridge=0.0):
    """Solves problem i by assembling and solving the full KKT system (numpy, float64), ridge-free
    unless ``ridge`` is given (DESIGN's problem has none; the op's 1e-12 ridge is within 1e-9)."""
    x0, q, r, g, h, v, wb = (np.asarray(a[i], dtype=np.float64) for a in prob)
    t = q.shape[0]
    nz, nc = 6 * t, 4 * t
    k = np.zeros((nz + nc, nz + nc))
    rhs = np.zeros(nz + nc)
    for s in range(t):
        k[4 * s : 4 * s + 4, 4 * s : 4 * s + 4] = 0.5 * (q[s] + q[s].T)
        ui = 4 * t + 2 * s
        k[ui : ui + 2, ui : ui + 2] = 0.5 * (r[s] + r[s].T) + ridge * np.eye(2)
        rhs[4 * s : 4 * s + 4] = -g[s]
        rhs[ui : ui + 2] = -h[s]
    c = np.zeros((nc, nz))
    e = np.zeros(nc)
    c[0:4, 0:4] = np.eye(4)
    e[0:4] = x0
    for s in range(t - 1):
        a, bm = dynamics_np(v[s], wb)
        rows = slice(4 * (s + 1), 4 * (s + 2))
        c[rows, 4 * (s + 1) : 4 * (s + 2)] = -np.eye(4)
        c[rows, 4 * s : 4 * s + 4] = a
        c[rows, 4 * t + 2 * s : 4 * t + 2 * s + 2] = bm
    k[nz:, :nz] = c
    k[:nz, nz:] = c.T
    rhs[nz:] = e
    z = np.linalg.solve(k, rhs)
    return z[: 4 * t].reshape(t, 4), z[4 * t : 6 * t].reshape(t, 2)


def cost_np(prob, i, u):
    """Objective of problem i at controls u [T, 2] (states by rollout), float64."""
    x0, q, r, g, h, v, wb = (np.asarray(a[i], dtype=np.float64) for a in prob)
    t = q.shape[0]
    x = x0.copy()
    f = 0.0
    for s in range(t):
        f += 0.5 * x @ q[s] @ x + g[s] @ x
        f += 0.5 * u[s] @ r[s] @ u[s] + 0.5 * RIDGE * u[s] @ u[s] + h[s] @ u[s]
        if s + 1 < t:
            a, bm = dynamics_np(v[s], wb)
            x = a @ x + bm @ u[s]
    return f


def rel_err(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


BACKENDS = ["rust", "torch"]


# ------------------------------------------------------------------------------------------------
# unconstrained: dense KKT reference
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    ("t", "kw"),
    [(7, {}), (2, {}), (20, {}), (7, {"zero_speed": True}), (7, {"zero_q": True})],
)
def test_matches_dense_kkt(backend, t, kw):
    prob = make_problem(5, t, seed=t, **kw)
    x, u = mpc_solve(*prob, dt=DT, backend=backend)
    assert x.dtype == torch.float64 and x.shape == (5, t, 4) and u.shape == (5, t, 2)
    for i in range(5):
        xd, ud = dense_kkt(prob, i)
        assert rel_err(x[i], xd) <= 1e-9
        assert rel_err(u[i], ud) <= 1e-9
    assert torch.equal(x[:, 0], prob[0])


def test_nonsymmetric_weights_use_their_symmetric_part():
    prob = list(make_problem(3, 6, seed=1))
    x_ref, u_ref = mpc_solve(*prob)
    skew_q = torch.randn(3, 6, 4, 4, dtype=torch.float64)
    skew_r = torch.randn(3, 6, 2, 2, dtype=torch.float64)
    prob[1] = prob[1] + skew_q - skew_q.transpose(-1, -2)
    prob[2] = prob[2] + skew_r - skew_r.transpose(-1, -2)
    for backend in BACKENDS:
        x, u = mpc_solve(*prob, backend=backend)
        assert rel_err(u, u_ref) < 1e-10 and rel_err(x, x_ref) < 1e-10


def per_problem_rel(a, b):
    """Max over problems of the max-abs error relative to the problem's own max-abs value."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    n = a.shape[0]
    e = np.abs(a - b).reshape(n, -1).max(1)
    return float((e / np.maximum(np.abs(b).reshape(n, -1).max(1), 1e-300)).max())


@pytest.mark.parametrize("t", [7, 20])
def test_float32_close_to_float64(t):
    """f32 inputs are solved in f64 internally: the f32 result is the f64 solution of the same
    (f32-rounded) problem up to the output rounding; before, T = 20 was off by 2e-4."""
    small_r = realistic(64, t, seed=3)
    small_r[2] = small_r[2] * 0.01
    for prob in (make_problem(64, t, seed=2), small_r):
        p32 = [a.float() for a in prob]
        x64, u64 = mpc_solve(*[a.double() for a in p32])
        for backend in BACKENDS:
            x32, u32 = mpc_solve(*p32, backend=backend)
            assert x32.dtype == torch.float32 and u32.dtype == torch.float32
            assert per_problem_rel(u32, u64) <= 1e-5
            assert per_problem_rel(x32, x64) <= 1e-5


def realistic(b, t, seed):
    """The reviewer's realistic generator: diagonal Q over 5 decades, full R over 3 decades, g from
    a reference trajectory, speeds 5-15 m/s (x0 speed clipped to 14 so v_max = 15 is feasible)."""
    r = np.random.default_rng(seed)
    x0 = np.stack(
        [r.normal(0, 1, b), r.uniform(5, 14, b), r.normal(0, 1, b), r.normal(0, 0.1, b)], 1
    )
    q = np.zeros((b, t, 4, 4))
    q[:, :, np.arange(4), np.arange(4)] = 10 ** r.uniform(-3, 2, (b, t, 4))
    rd = 10 ** r.uniform(-2, 1, (b, t, 2))
    rm = np.zeros((b, t, 2, 2))
    rm[:, :, 0, 0], rm[:, :, 1, 1] = rd[..., 0], rd[..., 1]
    off = r.uniform(-0.5, 0.5, (b, t)) * np.sqrt(rd[..., 0] * rd[..., 1])
    rm[:, :, 0, 1] = rm[:, :, 1, 0] = off
    xref = np.stack(
        [
            np.cumsum(np.full((b, t), 5.0), 1) + r.normal(0, 1, (b, t)),
            r.uniform(5, 15, (b, t)),
            r.normal(0, 1, (b, t)),
            r.normal(0, 0.1, (b, t)),
        ],
        -1,
    )
    g = -np.einsum("btij,btj->bti", q, xref)
    h = r.normal(0, 1, (b, t, 2)) * rd
    v = r.uniform(5, 15, (b, t))
    wb = r.uniform(2.5, 6, b)
    return [torch.tensor(a) for a in (x0, q, rm, g, h, v, wb)]


@pytest.mark.parametrize("t", [7, 20])
def test_float32_with_bounds_realistic(t):
    """Reviewer's p9c: in f32 the condensed Hessian (cond ~1e10 at T = 20, R×0.01) broke the
    Cholesky (false NOT_PD, NaN) and the polish (bounds violated with status OK)."""
    prob = realistic(128, t, seed=7 + t)
    prob[2] = prob[2] * 0.01
    kw = dict(v_max=15.0, u_min=[-3.0, -0.3], u_max=[2.0, 0.3])
    p32 = [a.float() for a in prob]
    x64, u64, s64 = mpc_solve(*[a.double() for a in p32], **kw, return_status=True)
    assert bool((s64 == STATUS_OK).all())
    lo, hi = np.array(kw["u_min"]), np.array(kw["u_max"])
    for backend in BACKENDS:
        x32, u32, s32 = mpc_solve(*p32, **kw, backend=backend, return_status=True)
        assert bool((s32 == STATUS_OK).all()), np.bincount(s32.numpy(), minlength=4)
        assert per_problem_rel(u32, u64) <= 1e-5
        u, v = u32.double().numpy(), x32[:, 1:, 1].double().numpy()
        assert (lo - u).max() <= 1e-6 * (1 + np.abs(lo)).max()
        assert (u - hi).max() <= 1e-6 * (1 + np.abs(hi)).max()
        assert np.abs(v).max() <= 15.0 + 1e-6 * 16
        # Active box bounds are exact.
        assert bool((u32 == torch.tensor(lo, dtype=torch.float32)).any())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_tiny_r_bounds_hold(dtype):
    """Reviewer's p8e: R = 1e-12·I gave U = -3.858 against the bound -3 with status 0 in f32."""
    prob = realistic(4, 7, seed=9)
    prob[2] = torch.eye(2, dtype=torch.float64).expand(4, 7, 2, 2) * 1e-12
    ins = [a.to(dtype) for a in prob]
    for backend in BACKENDS:
        x, u, status = mpc_solve(
            *ins, v_max=15.0, u_min=-3.0, u_max=3.0, backend=backend, return_status=True
        )
        ok = status == STATUS_OK
        assert bool(ok.any())
        assert bool((u[ok].abs() <= 3.0).all())  # exactly: active box bounds are pinned
        assert float(x[ok][:, 1:, 1].abs().max()) <= 15.0 * (1 + 1e-6)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("r_kind", ["rank_one", "tiny"])
def test_stable_for_zero_speed_and_nearly_singular_r(dtype, r_kind):
    prob = list(make_problem(4, 7, seed=3))
    prob[5] = torch.zeros_like(prob[5])  # v_ref = 0: the steering column of B vanishes
    if r_kind == "rank_one":
        r = torch.tensor([[1.0, 1.0], [1.0, 1.0 + 1e-12]], dtype=torch.float64)
    else:
        r = 1e-12 * torch.eye(2, dtype=torch.float64)
    prob[2] = r.expand(4, 7, 2, 2)
    prob = [a.to(dtype) for a in prob]
    for backend in BACKENDS:
        ins = [a.clone().requires_grad_() for a in prob]
        x, u, status = mpc_solve(*ins, backend=backend, return_status=True)
        assert bool((status == STATUS_OK).all())
        (x.square().sum() + u.square().sum()).backward()
        assert torch.isfinite(x).all() and torch.isfinite(u).all()
        for a in ins:
            assert torch.isfinite(a.grad).all()
        # The documented ridge is what makes this regular: compare with it (f64 inputs).
        if dtype == torch.float64:
            _, ud = dense_kkt([a.detach() for a in prob], 0, ridge=RIDGE)
            assert rel_err(u[0].detach(), ud) < 1e-6


# ------------------------------------------------------------------------------------------------
# gradients
# ------------------------------------------------------------------------------------------------


def _loss_fn(backend, **kw):
    gen = torch.Generator().manual_seed(5)

    def fn(*ins):
        x, u = mpc_solve(*ins, dt=DT, backend=backend, **kw)
        return x, u

    return fn, gen


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_unconstrained(backend):
    prob = make_problem(2, 4, seed=6)
    ins = [a.clone().requires_grad_() for a in prob]
    fn, _ = _loss_fn(backend)
    assert torch.autograd.gradcheck(fn, ins, eps=1e-6, atol=1e-6, rtol=1e-5)


def _strictly_active_problem():
    """Bounds that bind with multipliers well away from zero and slack well away from zero."""
    prob = list(make_problem(2, 5, seed=7))
    prob[4] = prob[4].clone()
    prob[4][:, :, 0] -= 40.0  # reward acceleration: the speed bound binds
    kw = dict(v_max=prob[0][:, 1] + 0.3, u_min=[-0.5, -0.2], u_max=[0.45, 0.2])
    return prob, kw


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_with_active_bounds(backend):
    prob, kw = _strictly_active_problem()
    x, u, status = mpc_solve(*prob, **kw, return_status=True)
    assert bool((status == STATUS_OK).all())
    # The bounds bind (speed and controls) and the point is not degenerate.
    v = x[:, 1:, 1]
    assert bool(((kw["v_max"][:, None] - v).abs() < 1e-9).any())
    assert bool(
        ((u - torch.tensor(kw["u_min"], dtype=u.dtype)).abs() < 1e-9).any()
        or ((u - torch.tensor(kw["u_max"], dtype=u.dtype)).abs() < 1e-9).any()
    )
    if backend == "torch":  # the twin's Python-level active set is slow: one problem suffices
        prob = [a[:1] for a in prob]
        kw["v_max"] = kw["v_max"][:1]
    ins = [a.clone().requires_grad_() for a in prob]
    fn, _ = _loss_fn(backend, **kw)
    assert torch.autograd.gradcheck(fn, ins, eps=1e-7, atol=1e-5, rtol=1e-4)


def test_rust_and_torch_gradients_agree():
    prob, kw = _strictly_active_problem()
    prob2 = make_problem(6, 7, seed=8)
    for p, k in [
        (prob, kw),
        (prob2, {}),
        (prob2, dict(u_min=-0.6, u_max=0.6, v_max=prob2[0][:, 1] + 0.4)),
    ]:
        grads = []
        w = torch.randn(p[0].shape[0], p[1].shape[1], 6, dtype=torch.float64)
        for backend in BACKENDS:
            ins = [a.clone().requires_grad_() for a in p]
            x, u = mpc_solve(*ins, backend=backend, **k)
            ((x * w[..., :4]).sum() + (u * w[..., 4:]).sum()).backward()
            grads.append([a.grad for a in ins] + [x.detach(), u.detach()])
        for a, b in zip(*grads, strict=True):
            assert rel_err(a, b) < 1e-8


def test_double_backward_raises():
    prob = make_problem(2, 4, seed=9)
    ins = [a.clone().requires_grad_() for a in prob]
    x, u = mpc_solve(*ins)
    with pytest.raises(RuntimeError, match="double backward"):
        torch.autograd.grad(x.square().sum() + u.sum(), ins[1], create_graph=True)


def test_in_place_edit_before_backward_is_refused():
    prob = make_problem(2, 4, seed=9)
    ins = [a.clone().requires_grad_() for a in prob]
    q = ins[1] * 1.0  # a non-leaf input that can be edited in place
    x, u = mpc_solve(ins[0], q, *ins[2:])
    with torch.no_grad():
        q.mul_(2.0)
    with pytest.raises(RuntimeError, match="inplace"):
        (x.sum() + u.sum()).backward()


def test_float32_gradients_match_float64():
    prob = make_problem(8, 7, seed=10)
    out = []
    for dt_ in (torch.float64, torch.float32):
        ins = [a.to(dt_).clone().requires_grad_() for a in prob]
        x, u = mpc_solve(*ins, u_min=-1.0, u_max=1.0)
        (x.sum() + u.sum()).backward()
        out.append([a.grad.double() for a in ins])
    for a, b in zip(*out, strict=True):
        assert rel_err(a, b) < 2e-3


# ------------------------------------------------------------------------------------------------
# bounds: feasibility and optimality against scipy
# ------------------------------------------------------------------------------------------------


def scipy_bounded(prob, i, v_max, u_min, u_max):
    t = prob[1].shape[1]
    v0 = float(prob[0][i, 1])
    fun = lambda z: cost_np(prob, i, z.reshape(t, 2))  # noqa: E731
    cum = np.zeros((t - 1, 2 * t))
    for k in range(1, t):
        cum[k - 1, 0 : 2 * k : 2] = DT
    cons = [
        {"type": "ineq", "fun": lambda z: v_max - v0 - cum @ z, "jac": lambda z: -cum},
        {"type": "ineq", "fun": lambda z: v_max + v0 + cum @ z, "jac": lambda z: cum},
    ]
    lo = np.broadcast_to(np.asarray(u_min, dtype=np.float64), (t, 2)).reshape(-1)
    hi = np.broadcast_to(np.asarray(u_max, dtype=np.float64), (t, 2)).reshape(-1)
    res = scipy.optimize.minimize(
        fun,
        np.zeros(2 * t),
        method="SLSQP",
        bounds=list(zip(lo, hi, strict=True)),
        constraints=cons,
        options={"ftol": 1e-14, "maxiter": 1000},
    )
    assert res.success, res.message
    return res.fun


@pytest.mark.parametrize("backend", BACKENDS)
def test_bounded_matches_scipy(backend):
    prob = make_problem(8, 7, seed=11)
    v_max = prob[0][:, 1] + 0.4  # per vehicle, m/s
    u_min, u_max = [-1.0, -0.25], [0.7, 0.25]
    x, u, status = mpc_solve(
        *prob, v_max=v_max, u_min=u_min, u_max=u_max, backend=backend, return_status=True
    )
    assert bool((status == STATUS_OK).all())
    lo, hi = torch.tensor(u_min, dtype=u.dtype), torch.tensor(u_max, dtype=u.dtype)
    assert bool((u >= lo - 1e-6).all() and (u <= hi + 1e-6).all())
    assert bool((x[:, 1:, 1].abs() <= v_max[:, None] + 1e-6).all())
    n_binding = 0
    for i in range(8):
        ours = cost_np(prob, i, u[i].numpy())
        ref = scipy_bounded(prob, i, float(v_max[i]), u_min, u_max)
        assert abs(ours - ref) <= 1e-6 * max(1.0, abs(ref))
        assert ours <= ref + 1e-9 * max(1.0, abs(ref))  # exact optimum: never worse than SLSQP
        _, ud = dense_kkt(prob, i)
        n_binding += int(np.abs(ud - u[i].numpy()).max() > 1e-6)
    assert n_binding >= 4  # the bounds change most of these solutions


@pytest.mark.parametrize("backend", BACKENDS)
def test_bounds_broadcast_forms(backend):
    prob = make_problem(3, 5, seed=12)
    f64 = torch.float64
    ref = mpc_solve(
        *prob,
        u_min=torch.tensor([-0.5, -0.1], dtype=f64),
        u_max=torch.tensor([0.5, 0.1], dtype=f64),
    )
    full_lo = torch.tensor([-0.5, -0.1], dtype=torch.float64).expand(3, 5, 2)
    per_b = mpc_solve(*prob, u_min=full_lo, u_max=[[[0.5, 0.1]]], backend=backend)
    for a, b in zip(ref, per_b, strict=True):
        assert rel_err(a, b) < 1e-10
    vm = torch.tensor([6.0, 7.0, 100.0], dtype=torch.float64)
    x, _ = mpc_solve(*prob, v_max=vm, backend=backend)
    assert bool((x[:, 1:, 1].abs() <= vm[:, None] + 1e-9).all())


def test_bounds_inactive_give_unconstrained_solution():
    prob = make_problem(4, 7, seed=13)
    x, u = mpc_solve(*prob)
    xb, ub = mpc_solve(*prob, v_max=1e6, u_min=-1e6, u_max=1e6)
    assert torch.equal(u, ub) and torch.equal(x, xb)


def test_infeasible_and_iteration_cap_are_reported():
    prob = make_problem(3, 7, seed=14)
    with pytest.warns(RuntimeWarning, match="3 of 3 problems are infeasible"):
        _, _, status = mpc_solve(*prob, v_max=1.0, u_min=-0.1, u_max=0.1, return_status=True)
    assert bool((status == STATUS_INFEASIBLE).all())
    with pytest.warns(RuntimeWarning, match="iteration cap"):
        _, _, status = mpc_solve(*prob, u_min=-0.01, u_max=0.01, max_iter=1, return_status=True)
    assert bool((status == STATUS_MAX_ITER).any())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mpc_solve(*prob, u_min=-0.01, u_max=0.01)  # enough iterations: no warning


def test_twin_reports_the_same_status():
    prob = make_problem(3, 7, seed=14)
    with pytest.warns(RuntimeWarning):
        _, _, st = mpc_solve_torch(*prob, v_max=1.0, u_min=-0.1, u_max=0.1, return_status=True)
    assert bool((st == STATUS_INFEASIBLE).all())


# ------------------------------------------------------------------------------------------------
# property tests
# ------------------------------------------------------------------------------------------------


@given(
    seed=st.integers(0, 10_000),
    t=st.integers(2, 9),
    bound=st.sampled_from([None, 0.3, 1.0]),
    speed=st.booleans(),
)
def test_property_feasible_and_optimal(seed, t, bound, speed):
    prob = make_problem(3, t, seed)
    kw = {}
    if bound is not None:
        kw.update(u_min=-bound, u_max=bound)
    if speed:
        kw.update(v_max=prob[0][:, 1] + 0.5)
    x, u, status = mpc_solve(*prob, **kw, return_status=True)
    assert bool((status == STATUS_OK).all())
    # Dynamics hold exactly (to rounding) and X_0 = x0.
    for i in range(3):
        xi = prob[0][i].numpy()
        for k in range(t - 1):
            a, bm = dynamics_np(float(prob[5][i, k]), float(prob[6][i]))
            xi = a @ xi + bm @ u[i, k].numpy()
            assert np.allclose(x[i, k + 1].numpy(), xi, rtol=1e-10, atol=1e-10)
    # No feasible perturbation does better (the optimum of a convex problem).
    rng = np.random.default_rng(seed)
    for i in range(3):
        best = cost_np(prob, i, u[i].numpy())
        for _ in range(5):
            cand = u[i].numpy() + 0.05 * rng.standard_normal((t, 2))
            if bound is not None:
                cand = np.clip(cand, -bound, bound)
            if speed:
                v = float(prob[0][i, 1]) + DT * np.cumsum(cand[:, 0])[:-1]
                if np.abs(v).max() > float(kw["v_max"][i]):
                    continue
            assert cost_np(prob, i, cand) >= best - 1e-9 * max(1.0, abs(best))


@given(seed=st.integers(0, 10_000), bound=st.sampled_from([None, 0.4]))
def test_property_rust_equals_twin(seed, bound):
    prob = make_problem(4, 7, seed)
    kw = {} if bound is None else dict(u_min=-bound, u_max=bound, v_max=prob[0][:, 1] + 0.2)
    a = mpc_solve(*prob, **kw, backend="rust")
    b = mpc_solve(*prob, **kw, backend="torch")
    for p, q in zip(a, b, strict=True):
        assert rel_err(p, q) < 1e-9


# ------------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------------

NAMES = ["x0", "Q", "R", "g", "h", "v_ref", "wheelbase"]


@pytest.mark.parametrize("k", range(7))
def test_shape_mismatch_names_argument(k):
    prob = list(make_problem(3, 5, seed=0))
    prob[k] = prob[k][:2]  # batch mismatch (x0's batch is 3)
    if k == 0:
        prob[0] = prob[0][:, :3]  # x0 itself: wrong state size
    with pytest.raises(ValueError, match=NAMES[k]):
        mpc_solve(*prob)


@pytest.mark.parametrize("k", range(7))
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_names_argument(k, bad):
    prob = list(make_problem(2, 4, seed=0))
    prob[k] = prob[k].clone()
    prob[k].view(-1)[0] = bad
    with pytest.raises(ValueError, match=NAMES[k]):
        mpc_solve(*prob)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("k", range(7))
def test_non_finite_input_is_a_non_finite_error(backend, k):
    """On the Rust path the core's check raises it (``Error::NonFinite``), on the twin's the
    Python one: the same type and message either way."""
    prob = list(make_problem(2, 4, seed=0))
    prob[k] = prob[k].clone()
    prob[k].view(-1)[-1] = float("nan")
    with pytest.raises(NonFiniteError, match=rf"^{NAMES[k]}: contains NaN or inf$"):
        mpc_solve(*prob, backend=backend)


def test_non_finite_error_comes_from_the_rust_core():
    """The compiled solver itself (no Python check in between) raises riskmm.errors'
    NonFiniteError, for the problem tensors and the bounds alike."""
    prob = [a.numpy().copy() for a in make_problem(2, 4, seed=0)]
    prob[1][0, 0, 0, 0] = float("inf")
    with pytest.raises(NonFiniteError, match="^Q: contains NaN or inf$"):
        _core.mpc_solve_f64(*prob, DT, None, None, None, 10)
    prob = [a.numpy().copy() for a in make_problem(2, 4, seed=0)]
    with pytest.raises(NonFiniteError, match="^v_max: contains NaN or inf$"):
        _core.mpc_solve_f64(*prob, DT, np.array([np.nan, 1.0]), None, None, 10)


def test_bad_values():
    prob = list(make_problem(2, 4, seed=0))
    short = make_problem(2, 1, seed=0)
    with pytest.raises(ValueError, match="T must be >= 2"):
        mpc_solve(*short)
    wb = prob[6].clone()
    wb[1] = 0.0
    with pytest.raises(ValueError, match="wheelbase"):
        mpc_solve(*prob[:6], wb)
    with pytest.raises(ValueError, match="v_max"):
        mpc_solve(*prob, v_max=0.0)
    with pytest.raises(ValueError, match="v_max"):
        mpc_solve(*prob, v_max=float("nan"))
    with pytest.raises(ValueError, match="u_min"):
        mpc_solve(*prob, u_min=[0.5, 0.0], u_max=[0.4, 1.0])
    with pytest.raises(ValueError, match="u_max"):
        mpc_solve(*prob, u_max=torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="dt"):
        mpc_solve(*prob, dt=0.0)
    with pytest.raises(ValueError, match="backend"):
        mpc_solve(*prob, backend="cuda")
    with pytest.raises(ValueError, match="max_iter"):
        mpc_solve(*prob, u_min=-1.0, max_iter=0)


def test_bad_dtypes():
    prob = list(make_problem(2, 4, seed=0))
    with pytest.raises(TypeError, match="x0"):
        mpc_solve(prob[0].long(), *prob[1:])
    with pytest.raises(TypeError, match="R"):
        mpc_solve(*prob[:2], prob[2].float(), *prob[3:])
    with pytest.raises(TypeError, match="g"):
        mpc_solve(*prob[:3], [1.0], *prob[4:])


def test_core_exports_match_stub():
    for name in ("mpc_solve_f32", "mpc_solve_f64"):
        assert callable(getattr(_core, name))
    assert isinstance(_core.MpcFactorization, type)
    assert not hasattr(_core, "mpc_backward_f64")  # the factorisation's method replaced it


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_factorization_backward_is_repeatable_and_none_is_zero(dtype):
    """The opaque factorisation keeps its own copies: the backward may run again (torch's
    retain_graph) with the same result, whatever happened to the returned arrays since; None is a
    zero incoming gradient; a gradient of the wrong dtype is a TypeError naming it."""
    prob = [a.numpy().astype(dtype) for a in make_problem(5, 6, seed=3)]
    solve = _core.mpc_solve_f64 if dtype == np.float64 else _core.mpc_solve_f32
    lo = np.full((5, 6, 2), -0.5, dtype=dtype)
    x, u, status, fac = solve(*prob, DT, None, lo, -lo, 20)
    assert x.dtype == dtype and u.dtype == dtype and status.dtype == np.uint8
    assert repr(fac) == f"MpcFactorization(B=5, T=6, dtype={np.dtype(dtype).name})"
    rng = np.random.default_rng(0)
    gx, gu = rng.standard_normal(x.shape).astype(dtype), rng.standard_normal(u.shape).astype(dtype)
    first = fac.backward(gx, gu)
    x[:] = np.nan  # the adjoint reads the factorisation's solution, not these arrays
    u[:] = np.nan
    again = fac.backward(gx, gu)
    assert len(first) == 8 and first[-1].dtype == np.uint8
    for a, b in zip(first, again, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    for a, b in zip(fac.backward(None, gu), fac.backward(np.zeros_like(gx), gu), strict=True):
        assert np.array_equal(a, b)
    other = np.float32 if dtype == np.float64 else np.float64
    with pytest.raises(TypeError, match="grad_x"):
        fac.backward(gx.astype(other), gu)


# ------------------------------------------------------------------------------------------------
# review follow-ups: NaN gradients, unsolved problems (zero gradients), messages, validation
# ------------------------------------------------------------------------------------------------


def test_nan_incoming_gradient_propagates_on_both_backends():
    prob = make_problem(3, 5, seed=20)
    res = []
    for backend in BACKENDS:
        ins = [a.clone().requires_grad_() for a in prob]
        x, u = mpc_solve(*ins, backend=backend)
        w = torch.ones_like(x)
        w[1, 2, 0] = float("nan")
        ((x * w).sum() + u.sum()).backward()  # no error, like any torch op
        res.append([a.grad for a in ins])
    for gr in res:
        assert not bool(torch.isfinite(gr[0][1]).all())  # problem 1 is NaN ...
        for g in gr:
            assert bool(torch.isfinite(g[[0, 2]]).all())  # ... the others are untouched
    for a, b in zip(*res, strict=True):
        assert rel_err(a[[0, 2]], b[[0, 2]]) < 1e-8


def _grads(ins, x, u, wx, wu):
    ((x * wx).sum() + (u * wu).sum()).backward()
    return [a.grad for a in ins]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_infeasible_problem_gets_zero_gradient_and_leaves_the_others_alone(backend, dtype):
    """The issue's case: v0 = 40 m/s, v_max = 10, braking bounded at -1 m/s² cannot hold. That
    problem's gradients are exactly zero (even with NaN incoming), its outputs finite; every other
    problem's gradients equal those of solving it alone."""
    b, t = 4, 7
    prob = [a.clone() for a in make_problem(b, t, seed=31, dtype=dtype)]
    bad = 2
    prob[0][bad, 1] = 40.0
    kw = dict(v_max=10.0, u_min=[-1.0, -0.3], u_max=[1.0, 0.3], backend=backend)
    gen = torch.Generator().manual_seed(3)
    wx = torch.randn(b, t, 4, generator=gen, dtype=torch.float64).to(dtype)
    wu = torch.randn(b, t, 2, generator=gen, dtype=torch.float64).to(dtype)
    wx[bad, 3, 1] = float("nan")  # an unsolved problem's gradient is zero even so
    ins = [a.clone().requires_grad_() for a in prob]
    with pytest.warns(RuntimeWarning, match="1 of 4 problems are infeasible"):
        x, u, status = mpc_solve(*ins, **kw, return_status=True)
    assert status.tolist() == [STATUS_OK] * bad + [STATUS_INFEASIBLE] + [STATUS_OK] * (b - bad - 1)
    assert bool(torch.isfinite(x).all()) and bool(torch.isfinite(u).all())
    assert torch.equal(x[bad, 0], prob[0][bad])  # the best iterate starts at x0
    grads = _grads(ins, x, u, wx, wu)
    for gr in grads:
        assert bool((gr[bad] == 0).all())
    for i in [k for k in range(b) if k != bad]:
        one = [a[i : i + 1].clone().requires_grad_() for a in prob]
        xi, ui, st = mpc_solve(*one, **kw, return_status=True)
        assert st.tolist() == [STATUS_OK]
        assert torch.equal(xi[0], x[i].detach()) and torch.equal(ui[0], u[i].detach())
        alone = _grads(one, xi, ui, wx[i : i + 1], wu[i : i + 1])
        for g_batch, g_alone in zip(grads, alone, strict=True):
            tol = 0 if backend == "rust" else (1e-12 if dtype == torch.float64 else 1e-5)
            assert rel_err(g_batch[i : i + 1].double(), g_alone.double()) <= tol


@pytest.mark.parametrize("backend", BACKENDS)
def test_iteration_cap_gives_zero_gradients(backend):
    prob = make_problem(3, 7, seed=14)
    ins = [a.clone().requires_grad_() for a in prob]
    bound = torch.tensor([0.01, 100.0, 100.0], dtype=torch.float64).view(3, 1, 1)  # tight on 0
    with pytest.warns(RuntimeWarning, match="iteration cap"):
        x, u, status = mpc_solve(
            *ins, u_min=-bound, u_max=bound, max_iter=1, return_status=True, backend=backend
        )
    capped = status == STATUS_MAX_ITER
    assert capped.tolist() == [True, False, False] and bool(torch.isfinite(x).all())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the forward warned; the backward has nothing to add
        (x.sum() + u.sum()).backward()
    for a in ins:
        assert bool((a.grad[capped] == 0).all())
        assert bool(torch.isfinite(a.grad).all())
    assert bool((ins[1].grad[~capped] != 0).any())


@pytest.mark.parametrize("backend", BACKENDS)
def test_hessian_not_pd_gives_finite_outputs_and_zero_gradients(backend):
    prob = [a.clone() for a in make_problem(3, 5, seed=8)]
    prob[2][1] = -torch.eye(2, dtype=torch.float64)  # R ≺ 0 for problem 1
    ins = [a.clone().requires_grad_() for a in prob]
    with pytest.warns(RuntimeWarning, match="not positive definite"):
        x, u, status = mpc_solve(*ins, return_status=True, backend=backend)
    assert status.tolist() == [STATUS_OK, STATUS_NOT_PD, STATUS_OK]
    assert bool((u[1] == 0).all()) and bool(torch.isfinite(x).all())  # coasting from x0
    assert float(x[1, -1, 0].detach()) == pytest.approx(
        float(prob[0][1, 0] + 4 * DT * prob[0][1, 1])
    )
    for gr in _grads(ins, x, u, torch.ones_like(x), torch.ones_like(u)):
        assert bool((gr[1] == 0).all()) and bool(torch.isfinite(gr).all())


def test_mpc_failures_counts_outcomes_and_resets():
    from riskmm.ops import mpc_failures

    mpc_failures(reset=True)
    prob = [a.clone() for a in make_problem(3, 7, seed=14)]
    prob[0][0, 1] = 20.0
    with pytest.warns(RuntimeWarning):
        mpc_solve(*prob, v_max=12.0, u_min=-0.1, u_max=0.1)
    with pytest.warns(RuntimeWarning):
        mpc_solve(*prob, v_max=12.0, u_min=-0.1, u_max=0.1, backend="torch")
    mpc_solve(*make_problem(2, 7, seed=1))
    got = mpc_failures(reset=True)
    assert got == {"problems": 8, "max_iter": 0, "infeasible": 2, "not_pd": 0, "adjoint_failed": 0}
    assert mpc_failures() == dict.fromkeys(got, 0)


def test_empty_batch_and_impossible_horizon():
    z = lambda *s: torch.zeros(s, dtype=torch.float64)  # noqa: E731
    x, u = mpc_solve(z(0, 4), z(0, 7, 4, 4), z(0, 7, 2, 2), z(0, 7, 4), z(0, 7, 2), z(0, 7), z(0))
    assert x.shape == (0, 7, 4) and u.shape == (0, 7, 2)
    t = 2**40  # zero-size tensors can claim any horizon; the size products must not overflow
    with pytest.raises(ValueError, match="horizon"):
        mpc_solve(
            z(0, 4), z(0, t, 4, 4), z(0, t, 2, 2), z(0, t, 4), z(0, t, 2), z(0, t), z(0), v_max=1.0
        )


def test_batch_mismatch_names_both_sides():
    prob = list(make_problem(3, 4, seed=0))
    small = make_problem(2, 4, seed=0)
    with pytest.raises(ValueError, match=r"x0 has B=2 but .*Q.* have B=3"):
        mpc_solve(small[0], *prob[1:])
    with pytest.raises(ValueError, match=r"^R: .*x0 has B=3 but R has B=2"):
        mpc_solve(*prob[:2], small[2], *prob[3:])
    with pytest.raises(ValueError, match=r"^wheelbase: .*x0 has B=3 but wheelbase has B=2"):
        mpc_solve(*prob[:6], small[6])


def test_validation_quirks():
    prob = make_problem(2, 4, seed=0)
    ref = mpc_solve(*prob, dt=0.25)
    out = mpc_solve(*prob, dt=torch.tensor(0.25, dtype=torch.float64))  # 0-d tensor: accepted
    assert torch.equal(ref[0], out[0]) and torch.equal(ref[1], out[1])
    with pytest.raises(TypeError, match="dt"):
        mpc_solve(*prob, dt=torch.tensor([0.25]))
    with pytest.raises(TypeError, match="dt"):
        mpc_solve(*prob, dt=True)
    with pytest.raises(ValueError, match="max_iter"):
        mpc_solve(*prob, u_min=-1.0, max_iter=2**70)
    with pytest.raises(TypeError, match="v_max"):
        mpc_solve(*prob, v_max=True)
    with pytest.raises(TypeError, match="u_min"):
        mpc_solve(*prob, u_min=[True, False])
    for backend in BACKENDS:
        with pytest.raises(
            ValueError, match=r"dt: must be a finite number in \(0, 10000\] seconds"
        ):
            mpc_solve(*prob, dt=1e200, backend=backend)


# ------------------------------------------------------------------------------------------------
# issue 16: the twin never raises on a singular system; backends and the config field
# ------------------------------------------------------------------------------------------------


def _planner_like(b, t, seed, dtype=torch.float64):
    """Shaped like the model's problems: x0 = [0, v0, 0, 0], diagonal Q ⪰ 0 and R ≻ 0, v_ref = v0,
    a cost that pulls the speed up (so |v| ≤ v_max and the control bounds bind)."""
    gen = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.rand(*s, generator=gen, dtype=torch.float64)  # noqa: E731
    v0 = 2 + 10 * rnd(b)
    z = torch.zeros(b, dtype=torch.float64)
    x0 = torch.stack([z, v0, z, z], 1)
    q = torch.diag_embed(0.01 + rnd(b, t, 4))
    r = torch.diag_embed(0.1 + rnd(b, t, 2))
    g, h = 4 * rnd(b, t, 4) - 2, 4 * rnd(b, t, 2) - 2
    g[..., 1] -= 3.0
    v = v0[:, None].expand(b, t).contiguous()
    wb = 2.5 + rnd(b)
    kw = dict(v_max=v0 + 0.5, u_min=[-1.0, -0.3], u_max=[0.6, 0.3])
    return tuple(a.to(dtype) for a in (x0, q, r, g, h, v, wb)), kw


@pytest.mark.parametrize("where", ["hessian", "condensed", "kkt"])
def test_twin_never_raises_on_a_singular_system(monkeypatch, where):
    """The twin (the path of CUDA tensors) meets an exactly singular system in one problem of a
    batch, mid-training: no exception; that problem is STATUS_NOT_PD with finite outputs and
    exactly zero gradients; every other problem is what it is alone.

    * hessian: Q = 0 and R = -RIDGE·I make the control Hessian exactly zero (the Riccati sees it);
    * condensed: the same problem with a Riccati that does not flag it (patched), so it reaches the
      bounded path and its condensed Hessian (all zeros) fails ``cholesky_ex``;
    * kkt: every working-set KKT system of that problem is made exactly singular (zeroed), so
      ``solve_ex`` fails in the active set and again in the final differentiable KKT solve.
    """
    from riskmm.ops.mpc import twin

    b, t, bad = 4, 7, 1
    prob, kw = _planner_like(b, t, seed=21)
    prob = [a.clone() for a in prob]
    if where in ("hessian", "condensed"):
        prob[1][bad] = 0.0
        prob[2][bad] = -RIDGE * torch.eye(2, dtype=torch.float64)
    if where == "condensed":
        riccati = twin._riccati

        def blind_riccati(*args):  # misses the zero Hessian: pd, U = 0 (which violates u_min)
            x, u, pd = riccati(*args)
            nan = ~torch.isfinite(u).flatten(1).all(1)
            u = torch.where(nan[:, None, None], torch.zeros_like(u), u)
            x = torch.where(nan[:, None, None], twin._rollout(args[0], u, *args[-2:]), x)
            return x, u, torch.ones_like(pd)

        monkeypatch.setattr(twin, "_riccati", blind_riccati)
        kw["u_min"] = [0.1, -0.3]  # U = 0 violates it: problem `bad` enters the active set
    if where == "kkt":
        solve_ex = torch.linalg.solve_ex

        def singular_for_bad(a, rhs, **k):
            if a.shape[0] == b:  # every problem is bounded here, so row `bad` is problem `bad`
                a = a.clone()
                a[bad] = 0.0
            return solve_ex(a, rhs, **k)

        monkeypatch.setattr(torch.linalg, "solve_ex", singular_for_bad)
    gen = torch.Generator().manual_seed(4)
    wx = torch.randn(b, t, 4, generator=gen, dtype=torch.float64)
    wu = torch.randn(b, t, 2, generator=gen, dtype=torch.float64)
    ins = [a.clone().requires_grad_() for a in prob]
    with pytest.warns(RuntimeWarning, match="1 of 4 problems have a Hessian that is not positive"):
        x, u, status = mpc_solve_torch(*ins, **kw, return_status=True)
    assert status.tolist() == [STATUS_OK] * bad + [STATUS_NOT_PD] + [STATUS_OK] * (b - bad - 1)
    assert bool(torch.isfinite(x).all()) and bool(torch.isfinite(u).all())
    assert torch.equal(x[bad, 0], prob[0][bad])
    grads = _grads(ins, x, u, wx, wu)
    for gr in grads:
        assert bool(torch.isfinite(gr).all())
        assert bool((gr[bad] == 0).all())
    monkeypatch.undo()
    for i in [k for k in range(b) if k != bad]:
        one = [a[i : i + 1].clone().requires_grad_() for a in prob]
        kw_i = dict(kw, v_max=kw["v_max"][i : i + 1])
        xi, ui, st = mpc_solve_torch(*one, **kw_i, return_status=True)
        assert st.tolist() == [STATUS_OK]
        assert rel_err(x[i].detach(), xi[0].detach()) <= 1e-12
        assert rel_err(u[i].detach(), ui[0].detach()) <= 1e-12
        alone = _grads(one, xi, ui, wx[i : i + 1], wu[i : i + 1])
        for g_batch, g_alone in zip(grads, alone, strict=True):
            assert rel_err(g_batch[i : i + 1], g_alone) <= 1e-10


@pytest.mark.parametrize("bounded", [False, True])
def test_backend_torch_equals_backend_rust(bounded):
    """backend="torch" (the twin, any device) and backend="rust" agree to 1e-6 (relative) on a
    random planner-like batch, forward and every input's gradient, in float32 as the model runs."""
    b, t = 32, 7
    prob, kw = _planner_like(b, t, seed=3, dtype=torch.float32)
    kw = kw if bounded else {}
    gen = torch.Generator().manual_seed(6)
    wx, wu = torch.randn(b, t, 4, generator=gen), torch.randn(b, t, 2, generator=gen)
    out = {}
    for backend in BACKENDS:
        ins = [a.clone().requires_grad_() for a in prob]
        x, u, status = mpc_solve(*ins, **kw, backend=backend, return_status=True)
        assert bool((status == STATUS_OK).all())
        out[backend] = [x.detach(), u.detach(), *_grads(ins, x, u, wx, wu)]
    if bounded:  # the bounds bind: this compares the active-set paths too
        assert bool((out["rust"][1][..., 0] >= 0.6 - 1e-6).any())
    for a, c in zip(out["rust"], out["torch"], strict=True):
        assert rel_err(a.double(), c.double()) <= 1e-6


def test_bad_backend_name_is_a_value_error_naming_it():
    prob = make_problem(2, 4, seed=0)
    for name in ("gpu", "Rust", "", None):
        with pytest.raises(ValueError, match=rf"^backend: .*got {re.escape(repr(name))}$"):
            mpc_solve(*prob, backend=name)


def test_auto_backend_and_the_round_trip_copies():
    """auto is Rust on the CPU (bit-equal to backend="rust"); AUTO_DEVICE_BACKEND is a real
    backend; the round trip's packed copy (here CPU -> CPU, the same code) is differentiable and
    gives each input its own gradient."""
    from riskmm.ops.mpc import AUTO_DEVICE_BACKEND
    from riskmm.ops.mpc import BACKENDS as OP_BACKENDS
    from riskmm.ops.mpc.rust import pack_to, to_host

    assert AUTO_DEVICE_BACKEND in ("rust", "torch") and set(OP_BACKENDS) == {"auto", *BACKENDS}
    prob = make_problem(3, 7, seed=2)
    a = mpc_solve(*prob)
    c = mpc_solve(*prob, backend="rust")
    assert torch.equal(a[0], c[0]) and torch.equal(a[1], c[1])
    ins = [p.clone().requires_grad_() for p in prob]
    ts = to_host(dict(zip(["x0", "Q", "R", "g", "h", "v_ref", "wheelbase"], ins, strict=True)))
    for (k, v), src in zip(ts.items(), ins, strict=True):
        assert v.shape == src.shape and v.is_contiguous() and torch.equal(v, src), k
    x, u = pack_to([ts["Q"].sum((-1, -2)), 2 * ts["h"]], torch.device("cpu"))
    (x.sum() + (u * 3).sum()).backward()
    assert torch.equal(ins[1].grad, torch.ones_like(ins[1]))
    assert torch.equal(ins[4].grad, torch.full_like(ins[4], 6.0))
    assert ins[0].grad is None or bool((ins[0].grad == 0).all())


def test_model_config_mpc_backend_reaches_the_planner():
    from riskmm.config import ModelConfig
    from riskmm.models.planner import MPCPlanner

    assert ModelConfig().mpc_backend == "auto"
    with pytest.raises(ValueError, match="^mpc_backend: .*'gpu'"):
        ModelConfig(mpc_backend="gpu")
    prob, _ = _planner_like(5, 7, seed=9, dtype=torch.float32)
    cost = {"Q": prob[1], "R": prob[2], "g": prob[3], "h": prob[4]}
    speed, size = prob[0][:, 1], torch.tensor([[4.5, 1.8]]).expand(5, 2)
    plans = {}
    for backend in ("auto", "rust", "torch"):
        planner = MPCPlanner(ModelConfig(mpc_backend=backend))
        assert planner.backend == backend
        plans[backend] = planner(cost, speed, size)["plan"]
    assert torch.equal(plans["auto"], plans["rust"])
    assert rel_err(plans["torch"].double(), plans["rust"].double()) <= 1e-6
