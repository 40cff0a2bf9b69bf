"""The pure-torch twin of ``mpc_solve`` (any device; the reference the Rust path is tested
against): the same problem, the same float64 arithmetic, the same bounds rule and status codes.

Batched Riccati over T differentiated by autograd; the bounded problems by the same dual active set
(Goldfarb-Idnani), vectorised over the batch on the QP condensed onto U, then one differentiable
KKT solve at the active set, so its gradient is the same implicit one. Unsolved problems get an
exactly zero gradient through :class:`_ZeroRows` (package docstring, "Training safety").

Never raises on a singular or indefinite system (it runs mid-training on the GPU): every dense
factorisation is an ``_ex`` call (``cholesky_ex`` of the condensed Hessian, ``solve_ex`` of the
working-set KKT systems) whose per-problem ``info`` (or a non-finite solution) maps to
``STATUS_NOT_PD``, as the Rust core's failed condensed / working-set factorisations do; such a
problem keeps its last finite iterate. The ``_ex`` calls also skip the host synchronisation that
the raising calls make to check ``info`` on CUDA."""

from __future__ import annotations

import torch

from riskmm.ops.mpc.status import STATUS_INFEASIBLE, STATUS_MAX_ITER, STATUS_NOT_PD, STATUS_OK

RIDGE = 1e-12  # the Rust core's `mpc::RIDGE`
_FEAS_TOL = {torch.float64: 1e-10, torch.float32: 1e-6}


def solve_torch(ts: dict[str, torch.Tensor], dt: float, bounds, max_iter: int):
    """``(X, U, status)`` of the validated problem tensors ``ts`` (finite values, any device) by
    the twin; differentiable by autograd, with zero gradients for the unsolved problems."""
    gate = None
    if torch.is_grad_enabled() and any(v.requires_grad for v in ts.values()):
        gate = _Gate()
        ts = dict(zip(ts, _ZeroRows.apply(gate, *ts.values()), strict=True))
    x, u, status = _solve_torch(ts, float(dt), bounds, int(max_iter))
    if gate is not None:
        gate.bad = status != STATUS_OK
    return x, u, status


class _Gate:
    """Which problems the twin's backward pass must cut out (``bad [B]`` bool), known only after
    the forward solve."""

    bad: torch.Tensor | None = None


class _ZeroRows(torch.autograd.Function):
    """Identity on the twin's inputs whose backward sets the gradient rows of the problems that
    ``gate.bad`` marks to exactly zero. Zeroing the incoming gradients instead would not do: the
    backward pass of a failed problem's graph can turn 0 into NaN (0 · inf, 0 / 0)."""

    @staticmethod
    def forward(ctx, gate, *ts):
        ctx.gate = gate
        return tuple(t.view_as(t) for t in ts)

    @staticmethod
    def backward(ctx, *grads):
        bad = ctx.gate.bad
        out = []
        for gr in grads:
            if gr is None or bad is None or not bool(bad.any()):
                out.append(gr)
                continue
            m = bad.to(gr.device).reshape((-1,) + (1,) * (gr.dim() - 1))
            out.append(torch.where(m, torch.zeros_like(gr), gr))
        return (None, *out)


def _solve_torch(ts, dt, bounds, max_iter):
    """The twin, computed in float64 (package docstring); X, U are cast back to the inputs' dtype
    (differentiably) and the bounds are checked again at that dtype's tolerance."""
    out_dtype = ts["x0"].dtype
    ts = {k: v.to(torch.float64) for k, v in ts.items()}
    bounds = tuple(None if v is None else v.to(torch.float64) for v in bounds)
    x, u, status = _solve_torch_f64(ts, dt, bounds, max_iter, _FEAS_TOL[out_dtype])
    return x.to(out_dtype), u.to(out_dtype), status


def _solve_torch_f64(ts, dt, bounds, max_iter, out_tol):
    x0, q, r, g, h = ts["x0"], ts["Q"], ts["R"], ts["g"], ts["h"]
    b, t = q.shape[:2]
    qs = 0.5 * (q + q.transpose(-1, -2))
    rr = 0.5 * (r + r.transpose(-1, -2)) + RIDGE * torch.eye(2, dtype=r.dtype, device=r.device)
    a, bm = _dynamics(ts["v_ref"], ts["wheelbase"], dt)
    x, u, pd = _riccati(x0, qs, rr, g, h, a, bm)
    status = torch.where(pd, STATUS_OK, STATUS_NOT_PD).to(torch.uint8)
    unsolved = False  # whether some problem may not be STATUS_OK (then the final guard runs)
    if any(v is not None for v in bounds):
        normals, rhs, en = _constraints(b, t, dt, x0.detach(), bounds)
        tol = _FEAS_TOL[x0.dtype]
        slack = u.detach().reshape(b, 2 * t) @ normals - rhs
        viol = (en & (slack < -tol * (1 + rhs.abs()))).any(1) & pd
        idx = viol.nonzero().squeeze(1)
        if idx.numel():
            sub = lambda v: v[idx]  # noqa: E731
            gmat, qc = _condense(sub(x0), sub(qs), sub(rr), sub(g), sub(h), sub(a), sub(bm))
            with torch.no_grad():
                act, st, u_it = _active_set(
                    gmat.detach(),
                    qc.detach(),
                    normals,
                    rhs[idx],
                    en,
                    max_iter,
                    tol,
                    u.detach()[idx].reshape(-1, 2 * t),
                )
            # Differentiable KKT solve at the active set: G U + q = N_A w, N_Aᵀ U = b_A.
            n = 2 * t
            na = normals[None] * act[:, None, :].to(x0.dtype)
            kkt = torch.cat(
                [
                    torch.cat([gmat, -na], 2),
                    torch.cat([na.transpose(1, 2), torch.diag_embed((~act).to(x0.dtype))], 2),
                ],
                1,
            )
            # b_A depends on x0 (speed bounds) differentiably.
            sub_bounds = [None if v is None else v[idx] for v in bounds]
            _, rhs_d, _ = _constraints(len(idx), t, dt, sub(x0), sub_bounds)
            sol, info = torch.linalg.solve_ex(kkt, torch.cat([-qc, rhs_d * act.to(x0.dtype)], 1))
            # A singular final KKT system (or a problem the active set already gave up on as
            # not PD): its last finite active-set iterate, STATUS_NOT_PD, zero gradient.
            failed = (info != 0) | ~torch.isfinite(sol).all(1) | (st == STATUS_NOT_PD)
            st = torch.where(failed, STATUS_NOT_PD, st).to(torch.uint8)
            u_flat = torch.where(failed[:, None], u_it, sol[:, :n])
            # Active box bounds hold exactly (their implicit gradient is 0 there anyway).
            vm, lo, hi = sub_bounds
            if lo is not None:
                u_flat = torch.where(act[:, :n], lo.reshape(-1, n), u_flat)
            if hi is not None:
                u_flat = torch.where(act[:, n : 2 * n], hi.reshape(-1, n), u_flat)
            # Re-check every bound at the output dtype's tolerance: never a violated "OK".
            with torch.no_grad():
                slack_c = u_flat.detach() @ normals - rhs_d.detach()
                bad = (en & (slack_c < -out_tol * (1 + rhs_d.detach().abs()))).any(1) & ~failed
                st = torch.where(bad & (st == STATUS_OK), STATUS_MAX_ITER, st).to(torch.uint8)
            u_c = u_flat.reshape(-1, t, 2)
            u = u.index_put((idx,), u_c)
            x = x.index_put((idx,), _rollout(sub(x0), u_c, sub(a), sub(bm)))
            status = status.index_put((idx,), st)
            unsolved = True
    if not bool(pd.all()):
        # No optimum: U = 0 and its rollout (as the Rust core), finite, marked STATUS_NOT_PD.
        coast = torch.zeros_like(u)
        keep = pd[:, None, None]
        x = torch.where(keep, x, _rollout(x0, coast, a, bm))
        u = torch.where(keep, u, coast)
        unsolved = True
    if unsolved:
        # As the Rust core's `not_pd`: an unsolved problem whose iterate or rollout is not finite
        # (overflow) coasts instead. Only checked when some problem may be unsolved (a sync).
        with torch.no_grad():
            finite = torch.isfinite(x).flatten(1).all(1) & torch.isfinite(u).flatten(1).all(1)
            stray = (status != STATUS_OK) & ~finite
        if bool(stray.any()):
            coast = torch.zeros_like(u)
            keep = ~stray[:, None, None]
            x = torch.where(keep, x, _rollout(x0, coast, a, bm))
            u = torch.where(keep, u, coast)
    return x, u, status


def _dynamics(v_ref, wheelbase, dt):
    """``A [B, T-1, 4, 4]``, ``B [B, T-1, 4, 2]`` (differentiable in v_ref and wheelbase)."""
    b, t = v_ref.shape
    v = v_ref[:, : t - 1]
    z = torch.zeros_like(v)
    o = torch.ones_like(v)
    a = torch.stack([o, dt * o, z, z, z, o, z, z, z, z, o, dt * v, z, z, z, o], dim=-1).reshape(
        b, t - 1, 4, 4
    )
    bm = torch.stack([z, z, dt * o, z, z, z, z, dt * v / wheelbase[:, None]], dim=-1).reshape(
        b, t - 1, 4, 2
    )
    return a, bm


def _inv2(m):
    det = m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0]
    adj = torch.stack([m[..., 1, 1], -m[..., 0, 1], -m[..., 1, 0], m[..., 0, 0]], -1)
    return adj.reshape(m.shape) / det[..., None, None], det


def _riccati(x0, qs, rr, g, h, a, bm):
    """Batched Riccati with linear terms -> X [B, T, 4], U [B, T, 2], positive-definite flag [B]."""
    t = qs.shape[1]
    mv = lambda m, v: (m @ v.unsqueeze(-1)).squeeze(-1)  # noqa: E731
    inv, det = _inv2(rr[:, t - 1])
    pd = (rr[:, t - 1, 0, 0] > 0) & (det > 0)
    ks = [None] * t
    kff = [None] * t
    ks[t - 1] = torch.zeros_like(qs[:, 0, :2, :])
    kff[t - 1] = -mv(inv, h[:, t - 1])
    p_mat, p_vec = qs[:, t - 1], g[:, t - 1]
    for k in reversed(range(t - 1)):
        ak, bk = a[:, k], bm[:, k]
        pa = p_mat @ ak
        qxx = qs[:, k] + ak.transpose(-1, -2) @ pa
        qux = bk.transpose(-1, -2) @ pa
        quu = rr[:, k] + bk.transpose(-1, -2) @ p_mat @ bk
        qu = h[:, k] + mv(bk.transpose(-1, -2), p_vec)
        qx = g[:, k] + mv(ak.transpose(-1, -2), p_vec)
        inv, det = _inv2(quu)
        pd = pd & (quu[..., 0, 0] > 0) & (det > 0)
        ks[k] = -inv @ qux
        kff[k] = -mv(inv, qu)
        p_mat = qxx + qux.transpose(-1, -2) @ ks[k]
        p_mat = 0.5 * (p_mat + p_mat.transpose(-1, -2))
        p_vec = qx + mv(qux.transpose(-1, -2), kff[k])
    xs, us = [x0], []
    for k in range(t):
        uk = mv(ks[k], xs[-1]) + kff[k]
        us.append(uk)
        if k + 1 < t:
            xs.append(mv(a[:, k], xs[-1]) + mv(bm[:, k], uk))
    return torch.stack(xs, 1), torch.stack(us, 1), pd


def _rollout(x0, u, a, bm):
    xs = [x0]
    for k in range(u.shape[1] - 1):
        xs.append((a[:, k] @ xs[-1].unsqueeze(-1) + bm[:, k] @ u[:, k].unsqueeze(-1)).squeeze(-1))
    return torch.stack(xs, 1)


def _condense(x0, qs, rr, g, h, a, bm):
    """G [B, n, n] and q [B, n] of the QP in U (n = 2T), from the states' affine map X(U)."""
    b, t = qs.shape[:2]
    n = 2 * t
    phi = [torch.eye(4, dtype=x0.dtype, device=x0.device).expand(b, 4, 4)]
    su = [x0.new_zeros(b, 4, n)]
    for k in range(t - 1):
        phi.append(a[:, k] @ phi[-1])
        nxt = a[:, k] @ su[-1]
        col = torch.nn.functional.pad(bm[:, k], (2 * k, n - 2 * k - 2))
        su.append(nxt + col)
    phi_t, su_t = torch.stack(phi, 1), torch.stack(su, 1)  # [B, T, 4, 4], [B, T, 4, n]
    qsu = qs @ su_t
    eye_t = torch.eye(t, dtype=x0.dtype, device=x0.device)
    r_bd = torch.einsum("bkac,kl->bkalc", rr, eye_t).reshape(b, n, n)
    gmat = torch.einsum("btin,btim->bnm", su_t, qsu) + r_bd
    xfree = (phi_t @ x0[:, None, :, None]).squeeze(-1)  # [B, T, 4]
    lin = (qs @ xfree.unsqueeze(-1)).squeeze(-1) + g
    qc = torch.einsum("btin,bti->bn", su_t, lin) + h.reshape(b, n)
    return 0.5 * (gmat + gmat.transpose(-1, -2)), qc


def _constraints(b, t, dt, x0, bounds):
    """Normals N [n, m], right-hand sides b [B, m], enabled [m] for ``Nᵀ U ≥ b`` (layout as the
    Rust core: lower / upper control bounds, then lower / upper speed bounds for k = 1 … T-1)."""
    vm, lo, hi = bounds
    n, dev, dt_ = 2 * t, x0.device, x0.dtype
    eye = torch.eye(n, dtype=dt_, device=dev)
    cum = torch.zeros(n, t - 1, dtype=dt_, device=dev)
    for k in range(1, t):
        cum[0 : 2 * k : 2, k - 1] = dt
    normals = torch.cat([eye, -eye, cum, -cum], dim=1)
    v0 = x0[:, 1:2]
    zu = x0.new_zeros(b, n)
    zv = x0.new_zeros(b, t - 1)
    rhs = torch.cat(
        [
            zu if lo is None else lo.reshape(b, n),
            zu if hi is None else -hi.reshape(b, n),
            zv if vm is None else (-vm[:, None] - v0).expand(b, t - 1),
            zv if vm is None else (v0 - vm[:, None]).expand(b, t - 1),
        ],
        dim=1,
    )
    en = torch.tensor(
        [lo is not None] * n + [hi is not None] * n + [vm is not None] * (2 * (t - 1)),
        device=dev,
    )
    return normals, rhs, en


def _active_set(gmat, qc, normals, rhs, en, max_iter, tol, u_start):
    """Goldfarb-Idnani dual active set, vectorised over the batch (no grad). Every step of every
    problem re-solves the KKT system of its working set (inactive rows pinned by identity rows).
    ``u_start [B, n]`` is the unconstrained (Riccati) solution, the iterate a problem keeps when
    its condensed Hessian ``gmat`` turns out not positive definite. A failed factorisation (a
    singular working-set KKT system) ends that problem as ``STATUS_NOT_PD`` at its last finite
    iterate, never an exception. Returns the active mask [B, m], status [B] and the last iterate
    U [B, n]."""
    bsz, n = qc.shape
    m = normals.shape[1]
    dev, dt_ = qc.device, qc.dtype
    eps = torch.finfo(dt_).eps
    chol, info = torch.linalg.cholesky_ex(gmat)
    u = torch.cholesky_solve(-qc.unsqueeze(-1), chol).squeeze(-1)
    not_pd = (info != 0) | ~torch.isfinite(u).all(1)
    u = torch.where(not_pd[:, None], u_start, u)
    act = torch.zeros(bsz, m, dtype=torch.bool, device=dev)
    mult = torch.zeros(bsz, m, dtype=dt_, device=dev)
    p = torch.full((bsz,), -1, dtype=torch.long, device=dev)
    up = torch.zeros(bsz, dtype=dt_, device=dev)
    done = not_pd.clone()
    status = torch.where(not_pd, STATUS_NOT_PD, 0).to(torch.uint8)
    nnorm = normals.norm(dim=0)
    rows = torch.arange(bsz, device=dev)
    steps = torch.zeros(bsz, dtype=torch.long, device=dev)
    for _ in range(max_iter + m + 1):
        # Pick the most violated constraint where none is being added.
        slack = u @ normals - rhs
        viol = en & ~act & (slack < -tol * (1 + rhs.abs()))
        need = (p < 0) & ~done
        score = torch.where(viol, slack / nnorm, torch.full_like(slack, float("inf")))
        best = score.argmin(1)
        has = viol.any(1)
        done = done | (need & ~has)
        p = torch.where(need & has, best, p)
        up = torch.where(need & has, torch.zeros_like(up), up)
        run = ~done & (p >= 0)
        if not bool(run.any()):
            break
        steps = steps + run.long()
        over = run & (steps > max_iter)
        status = torch.where(over, torch.full_like(status, STATUS_MAX_ITER), status)
        done = done | over
        run = run & ~over
        if not bool(run.any()):
            break
        pc = p.clamp(min=0)
        n_p = normals[:, pc].T  # [B, n]
        na = normals[None] * act[:, None, :].to(dt_)  # [B, n, m]
        kkt = torch.cat(
            [
                torch.cat([gmat, na], 2),
                torch.cat([na.transpose(1, 2), torch.diag_embed((~act).to(dt_))], 2),
            ],
            1,
        )
        sol, info = torch.linalg.solve_ex(kkt, torch.cat([n_p, u.new_zeros(bsz, m)], 1))
        failed = run & ((info != 0) | ~torch.isfinite(sol).all(1))
        status = torch.where(failed, torch.full_like(status, STATUS_NOT_PD), status)
        done = done | failed
        run = run & ~failed
        sol = torch.where(run[:, None], sol, torch.zeros_like(sol))  # no NaN into idle rows
        z, r = sol[:, :n], sol[:, n:]  # G z + N_A r = n_p, N_Aᵀ z = 0
        ztn = (z * n_p).sum(1)
        sp = slack[rows, pc]
        ratio = torch.where(act & (r > eps), mult / r, torch.full_like(r, float("inf")))
        t1, drop = ratio.min(1)
        full_ok = ztn > 1e3 * eps * (n_p * n_p).sum(1).clamp(min=eps)
        t2 = torch.where(full_ok, -sp / ztn.clamp(min=eps), torch.full_like(ztn, float("inf")))
        infeasible = run & torch.isinf(t1) & torch.isinf(t2)
        status = torch.where(infeasible, torch.full_like(status, STATUS_INFEASIBLE), status)
        done = done | infeasible
        run = run & ~infeasible
        step = torch.minimum(t1, t2)
        step = torch.where(run, step, torch.zeros_like(step))
        primal = run & torch.isfinite(t2)
        u = u + torch.where(primal[:, None], step[:, None] * z, torch.zeros_like(z))
        mult = torch.where(run[:, None] & act, mult - step[:, None] * r, mult)
        up = up + step
        add = run & (t2 <= t1)
        rem = run & ~add
        act[rows[add], pc[add]] = True
        mult[rows[add], pc[add]] = up[add]
        act[rows[rem], drop[rem]] = False
        mult[rows[rem], drop[rem]] = 0
        p = torch.where(add, torch.full_like(p, -1), p)
    return act, status, u
