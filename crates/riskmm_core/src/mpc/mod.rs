//! The planner's batched LTV-LQ solve (DESIGN §3 `mpc_solve`), its analytic adjoint, and the
//! speed / control bounds.
//!
//! Per problem (horizon T, states X = [s, v, l, φ], controls U = [a, δ]):
//!
//! ```text
//! min  Σ_{k=0}^{T-1} ½ X_kᵀ Q_k X_k + ½ U_kᵀ (R_k + ε I) U_k + g_k·X_k + h_k·U_k
//! s.t. X_0 = x0,  X_{k+1} = A_k X_k + B_k U_k   (k = 0 … T−2)
//!      optional  |v_k| ≤ v_max (k ≥ 1),  u_min ≤ U_k ≤ u_max
//! ```
//!
//! * Only the symmetric parts of `Q_k` and `R_k` enter (the cost is a quadratic form), so the
//!   gradients returned for them are symmetric: `∂L/∂Q_k = ½(dX_k X_kᵀ + X_k dX_kᵀ)`.
//! * `ε = RIDGE = 1e-12` is the only regularisation; it keeps the stage control Hessian invertible
//!   when `v_ref = 0` makes the steering column of `B_k` vanish and `R` is nearly singular. Against
//!   the ridge-free problem it moves the solution by about `ε / λ_min(R)` relative (≤ 1e-10 for
//!   λ_min(R) ≥ 1e-2; the tests compare with a ridge-free dense KKT).
//! * All arithmetic is done in f64, for f32 inputs too: each problem's inputs are widened inside
//!   the per-problem loop (per-task scratch, no batch-sized f64 copies), solved, and its X, U (and
//!   gradients) are rounded back once. The condensed Hessian over U is badly conditioned
//!   (cond ~1e10 at T = 20 with small R), so an f32 Cholesky / polish fails or violates bounds; the
//!   problem is tiny, so the widening costs little. The factors kept for the backward pass (`lam`,
//!   `factor`, `cond`, `mu`) are f64 whatever the input dtype.
//! * Bounds after the active set: the final working set is re-solved exactly ("polish"), the
//!   active box-bounded controls are set exactly to their bound, and every bound is checked again
//!   at the output dtype's tolerance; a violation resumes the active-set iteration (within the
//!   same `max_iter` cap, else `STATUS_MAX_ITER`), so a returned `STATUS_OK` holds the bounds.
//! * Unconstrained: a Riccati recursion with linear terms, O(T), with the products by the sparse
//!   `A_k`, `B_k` done as row / column updates ([`stage`]). The factor (`K_k`, `Quu⁻¹`) is returned
//!   and reused by the backward pass, which is the same recursion with the incoming gradients as the
//!   linear terms and `x0 = 0` (the KKT matrix is symmetric), followed by the multiplier chain rule
//!   for the dynamics: `∂L/∂A_k = dλ_{k+1} X_kᵀ + λ_{k+1} dX_kᵀ`, `∂L/∂B_k = dλ_{k+1} U_kᵀ +
//!   λ_{k+1} dU_kᵀ`, which v_ref and the wheelbase reach through `A_k[2,3]` and `B_k[3,1]`.
//! * Constrained: problems whose unconstrained solution already satisfies the bounds keep it (it
//!   is then the constrained optimum). The others are condensed onto U and solved exactly by a dual
//!   active-set method ([`qp`], see its docs for the choice); the gradient is the implicit one at the
//!   final active set (the same adjoint, with the active constraints as homogeneous equalities).
//!   The backward pass reuses the stored factors: the Riccati one, and for the problems that went
//!   through the active set, the condensed Hessian's Cholesky factor.
//! * Training safety: a problem that was not solved (iteration cap, infeasible, Hessian not PD)
//!   returns finite outputs (its last iterate, marked by its status) and an exactly zero gradient
//!   when its status is passed to [`backward`]; so is a solved problem whose adjoint fails. Its
//!   point is not an optimum, so it has no implicit gradient, and a NaN one would reach every
//!   shared weight of the network through the optimiser step. Every other problem's gradient is
//!   unchanged (problems are independent).
//!
//! Sign convention of the multipliers: Lagrangian `f + Σ λ_{k+1}ᵀ(A_k X_k + B_k U_k − X_{k+1}) +
//! λ_0ᵀ(x0 − X_0) + Σ μᵢ (nᵢᵀ z − bᵢ)`, so `λ_0 = ∂f*/∂x0` and `μ ≤ 0` for active bounds.

mod qp;
mod stage;

use nalgebra::{Matrix2, Matrix2x4, Vector4};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::mem::{shape_len, size_mul, try_filled};
use qp::{kind, num_constraints, Condensed, Cons, Kind};
use stage::{inv_pd2, load_factor, riccati_step, store_factor, sym2, sym4, vec2, vec4, Dyn};

pub use stage::FACTOR_LEN;

/// The ridge `ε` added to every stage control Hessian (see the module docs).
pub const RIDGE: f64 = 1e-12;
/// Longest horizon accepted. Far beyond any planner (the bounded solve is O(T²) memory and
/// O(T³) time per problem); it keeps every per-problem size product (6T − 2 bound slots, the
/// (2T)² condensed factor) far from overflow, also for an empty batch whose T is unconstrained
/// by any data.
pub const MAX_HORIZON: usize = 1 << 20;
/// Default cap on the active-set steps per problem.
pub const DEFAULT_MAX_ITER: usize = 100;

/// Status of one problem: solved.
pub const STATUS_OK: u8 = 0;
/// The active-set iteration hit its cap; the returned point is the last iterate (not optimal).
pub const STATUS_MAX_ITER: u8 = 1;
/// The bounds cannot all hold (e.g. |v_0| far above v_max with tight acceleration bounds); the
/// returned point is the last iterate.
pub const STATUS_INFEASIBLE: u8 = 2;
/// A stage control Hessian or the condensed Hessian was not positive definite (Q not PSD or R not
/// PD, or overflow): no optimum exists; the outputs are the last finite U iterate (else U = 0) and
/// its rollout, never NaN.
pub const STATUS_NOT_PD: u8 = 3;

/// The float types the solver runs in (f32, f64).
pub trait Real: nalgebra::RealField + Copy + Send + Sync + 'static {
    /// Feasibility tolerance of a bound, relative to `1 + |bound|`.
    const FEAS_TOL: f64;
    /// Machine epsilon.
    const EPS: f64;
    fn c(x: f64) -> Self;
    fn finite(self) -> bool;
    /// The value as f64 (exact).
    fn w(self) -> f64;
    /// The slice itself when it already is f64 (no copy), else `None`.
    fn as_f64(s: &[Self]) -> Option<&[f64]>;
}

impl Real for f64 {
    const FEAS_TOL: f64 = 1e-10;
    const EPS: f64 = f64::EPSILON;
    #[inline(always)]
    fn c(x: f64) -> f64 {
        x
    }
    #[inline(always)]
    fn finite(self) -> bool {
        self.is_finite()
    }
    #[inline(always)]
    fn w(self) -> f64 {
        self
    }
    #[inline(always)]
    fn as_f64(s: &[f64]) -> Option<&[f64]> {
        Some(s)
    }
}

impl Real for f32 {
    const FEAS_TOL: f64 = 1e-6;
    const EPS: f64 = f32::EPSILON as f64;
    #[inline(always)]
    fn c(x: f64) -> f32 {
        x as f32
    }
    #[inline(always)]
    fn finite(self) -> bool {
        self.is_finite()
    }
    #[inline(always)]
    fn w(self) -> f64 {
        f64::from(self)
    }
    #[inline(always)]
    fn as_f64(_: &[f32]) -> Option<&[f64]> {
        None
    }
}

/// `s` as f64: borrowed when it already is, else widened into `buf` (per-task scratch of one
/// problem's size). Widening per problem, not the whole batch up front, keeps the f32 path free of
/// batch-sized f64 copies, whose first-touch page faults and memory traffic cost about as much as
/// the solve.
#[inline]
fn wide<'a, T: Real>(s: &'a [T], buf: &'a mut Vec<f64>) -> &'a [f64] {
    match T::as_f64(s) {
        Some(w) => w,
        None => {
            buf.clear();
            buf.extend(s.iter().map(|&x| x.w()));
            buf
        }
    }
}

/// Rounds f64 values into the output dtype.
#[inline]
fn narrow_into<T: Real>(out: &mut [T], v: &[f64]) {
    for (o, &x) in out.iter_mut().zip(v) {
        *o = T::c(x);
    }
}

/// Per-task buffers for one problem's inputs widened to f64 (unused for f64 inputs).
#[derive(Default)]
struct InBuf {
    q: Vec<f64>,
    r: Vec<f64>,
    g: Vec<f64>,
    h: Vec<f64>,
    v: Vec<f64>,
}

/// `x > 0` and finite (false for NaN).
#[inline(always)]
pub(crate) fn positive<T: Real>(x: T) -> bool {
    x > T::zero() && x.finite()
}

/// A batch of planner problems: flat C-order views of the DESIGN §3 tensors.
#[derive(Clone, Copy, Debug)]
pub struct Problem<'a, T> {
    pub batch: usize,
    pub horizon: usize,
    /// Step length in seconds.
    pub dt: T,
    /// `[B, 4]`
    pub x0: &'a [T],
    /// `[B, T, 4, 4]`
    pub q: &'a [T],
    /// `[B, T, 2, 2]`
    pub r: &'a [T],
    /// `[B, T, 4]`
    pub g: &'a [T],
    /// `[B, T, 2]`
    pub h: &'a [T],
    /// `[B, T]` in m/s; entry T−1 is unused (no dynamics step leaves the last state).
    pub v_ref: &'a [T],
    /// `[B]` in metres.
    pub wheelbase: &'a [T],
}

/// Optional bounds, already broadcast: `v_max [B]` (m/s), `u_min`, `u_max` `[B, T, 2]`.
#[derive(Clone, Copy, Debug)]
pub struct Bounds<'a, T> {
    pub v_max: Option<&'a [T]>,
    pub u_min: Option<&'a [T]>,
    pub u_max: Option<&'a [T]>,
    /// Cap on active-set steps per problem.
    pub max_iter: usize,
}

impl<T> Bounds<'_, T> {
    fn any(&self) -> bool {
        self.v_max.is_some() || self.u_min.is_some() || self.u_max.is_some()
    }
}

/// Forward result. `x [B, T, 4]`, `u [B, T, 2]` in the input dtype; the rest is the solver's f64
/// state: `lam` the dynamics multipliers (costates) `λ_k` `[B, T, 4]`, `factor` the Riccati factor
/// `[B, T, FACTOR_LEN]`, `mu [B, M]` the bound multipliers and `active [B, M]` the final active set
/// (`M = 6T − 2`, layout in [`qp`]; both empty when no bounds were given), `status [B]` one of the
/// `STATUS_*` codes.
#[derive(Clone, Debug)]
pub struct Solution<T> {
    pub x: Vec<T>,
    pub u: Vec<T>,
    pub lam: Vec<f64>,
    pub factor: Vec<f64>,
    pub mu: Vec<f64>,
    pub active: Vec<u8>,
    pub status: Vec<u8>,
    /// The condensed Hessian's Cholesky factor `[B, 2T, 2T]` of the problems solved by the active
    /// set (zeros elsewhere), reused by the backward pass; empty when no bounds were given.
    pub cond: Vec<f64>,
}

/// What the backward pass needs of the forward result (borrowed, e.g. from the `Solution` that
/// the bindings' `MpcFactorization` keeps).
#[derive(Clone, Copy, Debug)]
pub struct SolutionView<'a, T> {
    pub x: &'a [T],
    pub u: &'a [T],
    pub lam: &'a [f64],
    pub factor: &'a [f64],
    pub active: &'a [u8],
    /// `Solution::cond`, or empty (then the backward pass re-forms the factor where needed).
    pub cond: &'a [f64],
    /// `Solution::status` `[B]`, or empty (every problem solved). A problem whose status is not
    /// `STATUS_OK` gets an exactly zero gradient (it has no implicit gradient, and a NaN one
    /// would poison every shared weight).
    pub status: &'a [u8],
}

impl<T> Solution<T> {
    pub fn view(&self) -> SolutionView<'_, T> {
        SolutionView {
            x: &self.x,
            u: &self.u,
            lam: &self.lam,
            factor: &self.factor,
            active: &self.active,
            cond: &self.cond,
            status: &self.status,
        }
    }
}

/// Gradients of a scalar loss, in the shapes of the [`Problem`] inputs.
#[derive(Clone, Debug)]
pub struct Grads<T> {
    pub x0: Vec<T>,
    pub q: Vec<T>,
    pub r: Vec<T>,
    pub g: Vec<T>,
    pub h: Vec<T>,
    pub v_ref: Vec<T>,
    pub wheelbase: Vec<T>,
    /// `[B]`: 1 where the problem was solved but its adjoint could not be (a singular KKT system
    /// at a degenerate active set); that problem's gradient is zero.
    pub adjoint_failed: Vec<u8>,
}

/// Number of bound slots per problem for horizon `t`: `4T + 2(T − 1)`.
pub fn num_bound_slots(t: usize) -> usize {
    num_constraints(t)
}

/// `s` must hold the element count of `dims` (a product that overflows matches nothing: no
/// array that large exists).
fn check_len<T>(arg: &'static str, s: &[T], dims: &[usize], shape: &str) -> Result<()> {
    if Some(s.len()) != shape_len(dims) {
        let want = shape_len(dims).map_or_else(|| "more".to_string(), |n| n.to_string());
        return Err(Error::invalid(
            arg,
            format!("expected {want} values ({shape}), got {}", s.len()),
        ));
    }
    Ok(())
}

fn check_finite<T: Real>(arg: &'static str, s: &[T]) -> Result<()> {
    // `v · 0` is NaN exactly for NaN and ±inf; eight independent sums let the loop vectorise.
    let mut acc = [T::zero(); 8];
    let mut chunks = s.chunks_exact(8);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v * T::zero();
        }
    }
    let tail = chunks
        .remainder()
        .iter()
        .fold(T::zero(), |a, &v| a + v * T::zero());
    if !acc.iter().fold(tail, |a, &v| a + v).finite() {
        return Err(Error::non_finite(arg, "contains NaN or inf"));
    }
    Ok(())
}

impl<T: Real> Problem<'_, T> {
    /// Validates lengths, finiteness and ranges (argument names as in the Python API).
    pub fn validate(&self) -> Result<()> {
        let (b, t) = (self.batch, self.horizon);
        if !(2..=MAX_HORIZON).contains(&t) {
            return Err(Error::invalid(
                "Q",
                format!("horizon T must be in [2, {MAX_HORIZON}], got {t}"),
            ));
        }
        if !positive(self.dt) {
            return Err(Error::invalid("dt", "must be finite and > 0"));
        }
        check_len("x0", self.x0, &[b, 4], "[B, 4]")?;
        check_len("Q", self.q, &[b, t, 16], "[B, T, 4, 4]")?;
        check_len("R", self.r, &[b, t, 4], "[B, T, 2, 2]")?;
        check_len("g", self.g, &[b, t, 4], "[B, T, 4]")?;
        check_len("h", self.h, &[b, t, 2], "[B, T, 2]")?;
        check_len("v_ref", self.v_ref, &[b, t], "[B, T]")?;
        check_len("wheelbase", self.wheelbase, &[b], "[B]")?;
        for (arg, s) in [
            ("x0", self.x0),
            ("Q", self.q),
            ("R", self.r),
            ("g", self.g),
            ("h", self.h),
            ("v_ref", self.v_ref),
            ("wheelbase", self.wheelbase),
        ] {
            check_finite(arg, s)?;
        }
        if self.wheelbase.iter().any(|&l| !positive(l)) {
            return Err(Error::invalid("wheelbase", "every wheelbase must be > 0"));
        }
        Ok(())
    }
}

impl<T: Real> Bounds<'_, T> {
    fn validate(&self, b: usize, t: usize) -> Result<()> {
        if let Some(v) = self.v_max {
            check_len("v_max", v, &[b], "[B]")?;
            check_finite("v_max", v)?;
            if v.iter().any(|&x| !positive(x)) {
                return Err(Error::invalid("v_max", "must be > 0"));
            }
        }
        if let Some(u) = self.u_min {
            check_len("u_min", u, &[b, t, 2], "[B, T, 2]")?;
            check_finite("u_min", u)?;
        }
        if let Some(u) = self.u_max {
            check_len("u_max", u, &[b, t, 2], "[B, T, 2]")?;
            check_finite("u_max", u)?;
        }
        if let (Some(lo), Some(hi)) = (self.u_min, self.u_max) {
            if lo.iter().zip(hi).any(|(l, h)| l > h) {
                return Err(Error::invalid("u_min", "must be <= u_max everywhere"));
            }
        }
        if self.max_iter == 0 {
            return Err(Error::invalid("max_iter", "must be >= 1"));
        }
        Ok(())
    }
}

/// Per-problem slices of the inputs.
struct One<'a, T> {
    t: usize,
    dt: T,
    x0: Vector4<T>,
    q: &'a [T],
    r: &'a [T],
    g: &'a [T],
    h: &'a [T],
    v: &'a [T],
    wb: T,
}

impl<T: Real> One<'_, T> {
    #[inline(always)]
    fn dy(&self, k: usize) -> Dyn<T> {
        Dyn::new(self.dt, self.v[k], self.wb)
    }

    #[inline(always)]
    fn qk(&self, k: usize) -> nalgebra::Matrix4<T> {
        sym4(&self.q[16 * k..])
    }

    /// Fills the Riccati factor; false if a stage Hessian is not positive definite.
    fn factorise(&self, fac: &mut [T]) -> bool {
        let t = self.t;
        let ridge = T::c(RIDGE);
        let rl = sym2(&self.r[4 * (t - 1)..]) + Matrix2::identity() * ridge;
        let Some(qi) = inv_pd2(&rl) else { return false };
        store_factor(&mut fac[FACTOR_LEN * (t - 1)..], &Matrix2x4::zeros(), &qi);
        let mut p = self.qk(t - 1);
        for k in (0..t - 1).rev() {
            let rk = sym2(&self.r[4 * k..]);
            let Some((kk, qi, pn)) = riccati_step(&self.dy(k), &p, &self.qk(k), &rk, ridge) else {
                return false;
            };
            store_factor(&mut fac[FACTOR_LEN * k..], &kk, &qi);
            p = pn;
        }
        true
    }

    /// The LQ solve with the stored factor, linear terms `(g, h)` and start `x0`.
    fn linear_solve(&self, fac: &[T], x0: Vector4<T>, g: &[T], h: &[T], x: &mut [T], u: &mut [T]) {
        let t = self.t;
        // Backward: feed-forward terms (kept in u until the forward pass overwrites them).
        let (_, qi) = load_factor(&fac[FACTOR_LEN * (t - 1)..]);
        let kff = -(qi * vec2(&h[2 * (t - 1)..]));
        u[2 * (t - 1)] = kff[0];
        u[2 * (t - 1) + 1] = kff[1];
        let mut p = vec4(&g[4 * (t - 1)..]);
        for k in (0..t - 1).rev() {
            let d = self.dy(k);
            let (kk, qi) = load_factor(&fac[FACTOR_LEN * k..]);
            let qu = vec2(&h[2 * k..]) + d.bt(&p);
            let kff = -(qi * qu);
            u[2 * k] = kff[0];
            u[2 * k + 1] = kff[1];
            p = vec4(&g[4 * k..]) + d.at(&p) + kk.transpose() * qu;
        }
        let mut xk = x0;
        for k in 0..t {
            let (kk, _) = load_factor(&fac[FACTOR_LEN * k..]);
            let uk = kk * xk + vec2(&u[2 * k..]);
            x[4 * k..4 * k + 4].copy_from_slice(xk.as_slice());
            u[2 * k] = uk[0];
            u[2 * k + 1] = uk[1];
            if k + 1 < t {
                xk = self.dy(k).step(&xk, &uk);
            }
        }
    }

    /// Costates `λ_k = Q_k X_k + g_k + A_kᵀ λ_{k+1} + (speed multipliers at k on v_k)`.
    fn costates(&self, g: &[T], x: &[T], speed: Option<(&[T], &[u8])>, lam: &mut [T]) {
        let t = self.t;
        let mut l = Vector4::zeros();
        for k in (0..t).rev() {
            let mut lk = self.qk(k) * vec4(&x[4 * k..]) + vec4(&g[4 * k..]);
            if k + 1 < t {
                lk += self.dy(k).at(&l);
            }
            if let (Some((mu, act)), true) = (speed, k >= 1) {
                let n = 2 * t;
                let lo = 2 * n + k - 1;
                let hi = 2 * n + (t - 1) + k - 1;
                if act[lo] != 0 {
                    lk[1] += mu[lo];
                }
                if act[hi] != 0 {
                    lk[1] -= mu[hi];
                }
            }
            lam[4 * k..4 * k + 4].copy_from_slice(lk.as_slice());
            l = lk;
        }
    }

    /// X from U by the dynamics, starting at `x0`.
    fn rollout(&self, u: &[T], x: &mut [T]) {
        self.rollout_from(self.x0, u, x);
    }

    /// X from U by the dynamics, starting at `x_start` (the adjoint's dX starts at 0).
    fn rollout_from(&self, x_start: Vector4<T>, u: &[T], x: &mut [T]) {
        let mut xk = x_start;
        for k in 0..self.t {
            x[4 * k..4 * k + 4].copy_from_slice(xk.as_slice());
            if k + 1 < self.t {
                xk = self.dy(k).step(&xk, &vec2(&u[2 * k..]));
            }
        }
    }

    fn load_condensed(&self, c: &mut Condensed<T>) {
        let ridge = Matrix2::identity() * T::c(RIDGE);
        for k in 0..self.t {
            c.qs[k] = self.qk(k);
            c.rs[k] = sym2(&self.r[4 * k..]) + ridge;
            c.dy[k] = self.dy(k);
        }
    }

    /// The adjoint's linear term in U, `q_adj = Suᵀ gx + gu` (`Su` the map from U to X of the
    /// dynamics), by one backward sweep: `[T, 2]` into `qadj`.
    fn adjoint_linear_term(&self, gx: &[T], gu: &[T], qadj: &mut [T]) {
        let t = self.t;
        let mut nu = Vector4::zeros();
        for k in (0..t).rev() {
            let mut qa = vec2(&gu[2 * k..]);
            if k + 1 < t {
                let d = self.dy(k);
                qa += d.bt(&nu);
                nu = vec4(&gx[4 * k..]) + d.at(&nu);
            } else {
                nu = vec4(&gx[4 * k..]);
            }
            qadj[2 * k] = qa[0];
            qadj[2 * k + 1] = qa[1];
        }
    }
}

impl<'a> One<'a, f64> {
    /// Problem `i` of `p` in f64: borrowed for f64 inputs, else widened into `buf`.
    fn wide<T: Real>(p: &'a Problem<'_, T>, i: usize, buf: &'a mut InBuf) -> Self {
        let t = p.horizon;
        let InBuf { q, r, g, h, v } = buf;
        One {
            t,
            dt: p.dt.w(),
            x0: Vector4::from_fn(|a, _| p.x0[4 * i + a].w()),
            q: wide(&p.q[16 * t * i..16 * t * (i + 1)], q),
            r: wide(&p.r[4 * t * i..4 * t * (i + 1)], r),
            g: wide(&p.g[4 * t * i..4 * t * (i + 1)], g),
            h: wide(&p.h[2 * t * i..2 * t * (i + 1)], h),
            v: wide(&p.v_ref[t * i..t * (i + 1)], v),
            wb: p.wheelbase[i].w(),
        }
    }
}

/// Batch rows per rayon task (the per-problem work is ~1 µs).
const MIN_PROBLEMS_PER_TASK: usize = 16;

/// Solves every problem of the batch (rayon over the batch), in f64 whatever `T` is (module docs);
/// bounds are finally checked at `T`'s feasibility tolerance.
pub fn solve<T: Real>(p: &Problem<'_, T>, bounds: Option<&Bounds<'_, T>>) -> Result<Solution<T>> {
    // Validating in `T` is the same as in f64: widening is exact and keeps order and finiteness.
    p.validate()?;
    let (b, t) = (p.batch, p.horizon);
    let bounds = bounds.filter(|bd| bd.any());
    if let Some(bd) = bounds {
        bd.validate(b, t)?;
    }
    let out_tol = T::FEAS_TOL.max(f64::FEAS_TOL);
    // b·t·16 = Q's length (validated), so the per-input sizes below cannot overflow; the
    // condensed factor [B, 2T, 2T] can, and is checked. Every buffer is allocated fallibly.
    let m = num_constraints(t);
    let mut sol = Solution {
        x: try_filled(b * t * 4, T::zero(), "X")?,
        u: try_filled(b * t * 2, T::zero(), "U")?,
        lam: try_filled(b * t * 4, 0.0, "lam")?,
        factor: try_filled(b * t * FACTOR_LEN, 0.0, "factor")?,
        mu: Vec::new(),
        active: Vec::new(),
        status: try_filled(b, STATUS_OK, "status")?,
        cond: Vec::new(),
    };
    if b == 0 {
        return Ok(sol);
    }
    // Without bounds, one dummy slot per problem keeps the parallel zip below aligned.
    let (cond_len, m_len) = if bounds.is_some() {
        (size_mul(4 * t, t, "cond")?, m)
    } else {
        (1, 1)
    };
    let mut cond = try_filled(size_mul(b, cond_len, "cond")?, 0.0, "cond")?;
    let mut mu = try_filled(b * m_len, 0.0, "mu")?;
    let mut active = try_filled(b * m_len, 0u8, "active")?;
    /// Per-task scratch: the widened inputs and bounds, and X, U in f64 before rounding.
    #[derive(Default)]
    struct Scratch {
        inp: InBuf,
        lo: Vec<f64>,
        hi: Vec<f64>,
        x: Vec<f64>,
        u: Vec<f64>,
        cond: Option<Condensed<f64>>,
    }
    sol.x
        .par_chunks_mut(4 * t)
        .zip(sol.u.par_chunks_mut(2 * t))
        .zip(sol.lam.par_chunks_mut(4 * t))
        .zip(sol.factor.par_chunks_mut(FACTOR_LEN * t))
        .zip(mu.par_chunks_mut(m_len))
        .zip(active.par_chunks_mut(m_len))
        .zip(sol.status.par_iter_mut())
        .zip(cond.par_chunks_mut(cond_len))
        .enumerate()
        .with_min_len(MIN_PROBLEMS_PER_TASK)
        .for_each_init(
            Scratch::default,
            |s, (i, (((((((xo, uo), lam), fac), mu), act), st), lfac))| {
                let Scratch {
                    inp,
                    lo,
                    hi,
                    x,
                    u,
                    cond,
                } = s;
                x.clear();
                x.resize(4 * t, 0.0);
                u.clear();
                u.resize(2 * t, 0.0);
                *st = solve_one(
                    p, i, bounds, out_tol, inp, lo, hi, cond, x, u, lam, fac, mu, act, lfac,
                );
                narrow_into(xo, x);
                narrow_into(uo, u);
            },
        );
    if bounds.is_some() {
        sol.cond = cond;
        sol.mu = mu;
        sol.active = active;
    }
    Ok(sol)
}

/// Problem `i` of the forward pass, in f64 (X, U into `x`, `u`); returns its status.
#[allow(clippy::too_many_arguments)]
fn solve_one<T: Real>(
    p: &Problem<'_, T>,
    i: usize,
    bounds: Option<&Bounds<'_, T>>,
    out_tol: f64,
    inp: &mut InBuf,
    lo: &mut Vec<f64>,
    hi: &mut Vec<f64>,
    cond: &mut Option<Condensed<f64>>,
    x: &mut [f64],
    u: &mut [f64],
    lam: &mut [f64],
    fac: &mut [f64],
    mu: &mut [f64],
    act: &mut [u8],
    lfac: &mut [f64],
) -> u8 {
    let t = p.horizon;
    let one = One::wide(p, i, inp);
    if !one.factorise(fac) {
        // No optimum exists; `u` is still all zeros: the coasting rollout.
        return not_pd(&one, x, u, lam);
    }
    one.linear_solve(fac, one.x0, one.g, one.h, x, u);
    if let Some(bd) = bounds {
        let cons = Cons {
            t,
            dt: one.dt,
            v0: one.x0[1],
            v_max: bd.v_max.map(|v| v[i].w()),
            u_min: bd.u_min.map(|s| wide(&s[2 * t * i..2 * t * (i + 1)], lo)),
            u_max: bd.u_max.map(|s| wide(&s[2 * t * i..2 * t * (i + 1)], hi)),
            out_tol,
        };
        if cons.most_violated(u, None).is_some() {
            let c = cond.get_or_insert_with(|| Condensed::new(t));
            let st = solve_constrained(&one, &cons, bd.max_iter, c, x, u, mu, act);
            if st == STATUS_NOT_PD {
                return not_pd(&one, x, u, lam);
            }
            lfac.copy_from_slice(c.factor());
            one.costates(one.g, x, Some((mu, act)), lam);
            return st;
        }
    }
    one.costates(one.g, x, None, lam);
    STATUS_OK
}

/// Outputs of a problem whose Hessian is not positive definite (no optimum exists): the last
/// finite iterate of U (the unconstrained Riccati solution or the active set's, else zeros) and
/// its rollout, so that nothing non-finite leaves the solver; `lam` zero (unused: the backward
/// pass gives such a problem a zero gradient).
fn not_pd(one: &One<'_, f64>, x: &mut [f64], u: &mut [f64], lam: &mut [f64]) -> u8 {
    if !u.iter().all(|v| v.is_finite()) {
        u.fill(0.0);
    }
    one.rollout(u, x);
    if !x.iter().all(|v| v.is_finite()) {
        u.fill(0.0);
        one.rollout(u, x);
    }
    lam.fill(0.0);
    STATUS_NOT_PD
}

#[allow(clippy::too_many_arguments)]
fn solve_constrained<T: Real>(
    one: &One<'_, T>,
    cons: &Cons<'_, T>,
    max_iter: usize,
    c: &mut Condensed<T>,
    x: &mut [T],
    u: &mut [T],
    mu: &mut [T],
    act: &mut [u8],
) -> u8 {
    one.load_condensed(c);
    if !c.build(one.x0, one.g, one.h) {
        return STATUS_NOT_PD;
    }
    let st = c.solve(cons, max_iter);
    u.copy_from_slice(&c.u);
    one.rollout(u, x);
    for (&i, &ua) in c.act.iter().zip(&c.uact) {
        act[i] = 1;
        // Goldfarb–Idnani's u ≥ 0 is −μ in the stage Lagrangian's sign.
        mu[i] = -ua;
    }
    st
}

/// Gradients of a loss with incoming gradients `grad_x [B, T, 4]` (∂L/∂X, including X_0 = x0,
/// which passes straight to x0) and `grad_u [B, T, 2]`, at the solution `sol` of `p`; computed in
/// f64 (module docs). NaN / inf in the incoming gradients propagate (as in any torch op): they
/// reach the gradients of their own problem only. A problem that was not solved (`sol.status`
/// not OK) or whose adjoint fails (`Grads::adjoint_failed`) gets exactly zero gradients, whatever
/// its incoming gradients; the others are unaffected.
///
/// Per problem: the adjoint solve ([`Adjoint::solve`]) gives `(dX, dU, dλ)`, the solution of the
/// KKT system at the solution with the incoming gradients as its right-hand side, and
/// [`input_grads`] turns them into the gradients of the inputs.
pub fn backward<T: Real>(
    p: &Problem<'_, T>,
    sol: &SolutionView<'_, T>,
    grad_x: &[T],
    grad_u: &[T],
) -> Result<Grads<T>> {
    p.validate()?;
    let (b, t) = (p.batch, p.horizon);
    let m = num_constraints(t);
    check_len("grad_x", grad_x, &[b, t, 4], "[B, T, 4]")?;
    check_len("grad_u", grad_u, &[b, t, 2], "[B, T, 2]")?;
    sol.validate(b, t)?;
    let mut gr = Grads::zeros(b, t)?;
    if b == 0 {
        return Ok(gr);
    }
    /// Per-task scratch: one problem's inputs, incoming gradients and solution widened to f64,
    /// and the adjoint's work arrays.
    struct Scratch {
        inp: InBuf,
        gx: Vec<f64>,
        gu: Vec<f64>,
        x: Vec<f64>,
        u: Vec<f64>,
        adj: Adjoint,
    }
    // The stored condensed factor of problem i, if the forward pass kept them.
    let n2 = 4 * t * t;
    let stored_cond =
        |i: usize| (sol.cond.len() == b * n2).then(|| &sol.cond[n2 * i..n2 * (i + 1)]);
    gr.x0
        .par_chunks_mut(4)
        .zip(gr.q.par_chunks_mut(16 * t))
        .zip(gr.r.par_chunks_mut(4 * t))
        .zip(gr.g.par_chunks_mut(4 * t))
        .zip(gr.h.par_chunks_mut(2 * t))
        .zip(gr.v_ref.par_chunks_mut(t))
        .zip(gr.wheelbase.par_iter_mut())
        .zip(gr.adjoint_failed.par_iter_mut())
        .enumerate()
        .with_min_len(MIN_PROBLEMS_PER_TASK)
        .for_each_init(
            || Scratch {
                inp: InBuf::default(),
                gx: Vec::new(),
                gu: Vec::new(),
                x: Vec::new(),
                u: Vec::new(),
                adj: Adjoint::new(t, m),
            },
            |s, (i, (((((((x0, q), r), g), h), v_ref), wheelbase), failed))| {
                if sol.status.get(i).is_some_and(|&st| st != STATUS_OK) {
                    return; // not solved: the gradient stays exactly zero
                }
                let one = One::wide(p, i, &mut s.inp);
                let gx = wide(&grad_x[4 * t * i..4 * t * (i + 1)], &mut s.gx);
                let gu = wide(&grad_u[2 * t * i..2 * t * (i + 1)], &mut s.gu);
                let fac = &sol.factor[FACTOR_LEN * t * i..FACTOR_LEN * t * (i + 1)];
                let act: &[u8] = if sol.active.is_empty() {
                    &[]
                } else {
                    &sol.active[m * i..m * (i + 1)]
                };
                if !s.adj.solve(&one, fac, act, stored_cond(i), gx, gu) {
                    // Nothing was written to this problem's gradients: they stay zero.
                    *failed = 1;
                    return;
                }
                let at = Point {
                    x: wide(&sol.x[4 * t * i..4 * t * (i + 1)], &mut s.x),
                    u: wide(&sol.u[2 * t * i..2 * t * (i + 1)], &mut s.u),
                    lam: &sol.lam[4 * t * i..4 * t * (i + 1)],
                };
                let rows = GradRows {
                    x0,
                    q,
                    r,
                    g,
                    h,
                    v_ref,
                    wheelbase,
                };
                input_grads(&one, &at, &s.adj, rows);
            },
        );
    Ok(gr)
}

impl<T> SolutionView<'_, T> {
    /// Lengths for batch `b`, horizon `t` (argument names as the bindings pass them).
    fn validate(&self, b: usize, t: usize) -> Result<()> {
        check_len("x", self.x, &[b, t, 4], "[B, T, 4]")?;
        check_len("u", self.u, &[b, t, 2], "[B, T, 2]")?;
        check_len("lam", self.lam, &[b, t, 4], "[B, T, 4]")?;
        check_len("factor", self.factor, &[b, t, FACTOR_LEN], "[B, T, 11]")?;
        let m = num_constraints(t);
        if !self.active.is_empty() {
            check_len("active", self.active, &[b, m], "[B, 6T - 2]")?;
        }
        if !self.cond.is_empty() {
            check_len("cond", self.cond, &[b, 4, t, t], "[B, 2T, 2T]")?;
        }
        if !self.status.is_empty() {
            check_len("status", self.status, &[b], "[B]")?;
        }
        Ok(())
    }
}

impl<T: Real> Grads<T> {
    /// All-zero gradients for batch `b`, horizon `t` (sizes of validated inputs: no overflow;
    /// allocated fallibly all the same).
    fn zeros(b: usize, t: usize) -> Result<Self> {
        let z = |n: usize| try_filled(n, T::zero(), "gradients");
        Ok(Grads {
            x0: z(b * 4)?,
            q: z(b * t * 16)?,
            r: z(b * t * 4)?,
            g: z(b * t * 4)?,
            h: z(b * t * 2)?,
            v_ref: z(b * t)?,
            wheelbase: z(b)?,
            adjoint_failed: try_filled(b, 0u8, "adjoint_failed")?,
        })
    }
}

/// One problem's forward solution in f64: `X [T, 4]`, `U [T, 2]`, costates `λ [T, 4]`.
struct Point<'a> {
    x: &'a [f64],
    u: &'a [f64],
    lam: &'a [f64],
}

/// One problem's rows of [`Grads`].
struct GradRows<'a, T> {
    x0: &'a mut [T],
    q: &'a mut [T],
    r: &'a mut [T],
    g: &'a mut [T],
    h: &'a mut [T],
    v_ref: &'a mut [T],
    wheelbase: &'a mut T,
}

/// The adjoint solve of one problem (f64, per-task work arrays of one problem's size): `dx`,
/// `du`, `dlam` solve the KKT system at the solution (`x0 = 0`, the incoming gradients as linear
/// terms, the final active set as homogeneous equalities); `dmu` are the active bounds'
/// multipliers.
struct Adjoint {
    dx: Vec<f64>,
    du: Vec<f64>,
    dlam: Vec<f64>,
    qadj: Vec<f64>,
    dmu: Vec<f64>,
    dmu_full: Vec<f64>,
    act: Vec<usize>,
    cond: Option<Condensed<f64>>,
}

impl Adjoint {
    fn new(t: usize, m: usize) -> Self {
        Adjoint {
            dx: vec![0.0; 4 * t],
            du: vec![0.0; 2 * t],
            dlam: vec![0.0; 4 * t],
            qadj: vec![0.0; 2 * t],
            dmu: vec![0.0; 2 * t + 1],
            dmu_full: vec![0.0; m],
            act: Vec::with_capacity(m),
            cond: None,
        }
    }

    /// Solves for `(dX, dU, dλ)` of problem `one` with the incoming gradients `gx [T, 4]`,
    /// `gu [T, 2]`: with the Riccati factor `fac` when no bound is active (`act` all zero or
    /// empty), else on the condensed QP at the active set, with the stored Cholesky factor
    /// `stored_cond` or one re-formed here. False if the adjoint system is singular (or the
    /// re-formed Hessian not positive definite).
    fn solve(
        &mut self,
        one: &One<'_, f64>,
        fac: &[f64],
        act: &[u8],
        stored_cond: Option<&[f64]>,
        gx: &[f64],
        gu: &[f64],
    ) -> bool {
        self.act.clear();
        self.act.extend((0..act.len()).filter(|&j| act[j] != 0));
        if self.act.is_empty() {
            one.linear_solve(fac, Vector4::zeros(), gx, gu, &mut self.dx, &mut self.du);
            one.costates(gx, &self.dx, None, &mut self.dlam);
            return true;
        }
        self.solve_active(one, act, stored_cond, gx, gu)
    }

    /// [`Adjoint::solve`] at a non-empty active set (`self.act`).
    fn solve_active(
        &mut self,
        one: &One<'_, f64>,
        act: &[u8],
        stored_cond: Option<&[f64]>,
        gx: &[f64],
        gu: &[f64],
    ) -> bool {
        let t = one.t;
        let c = self.cond.get_or_insert_with(|| Condensed::new(t));
        let ok = match stored_cond {
            Some(factor) => {
                c.set_factor(factor);
                true
            }
            None => {
                one.load_condensed(c);
                c.build(one.x0, one.g, one.h)
            }
        };
        one.adjoint_linear_term(gx, gu, &mut self.qadj);
        let cons = Cons {
            t,
            dt: one.dt,
            v0: one.x0[1],
            v_max: None,
            u_min: None,
            u_max: None,
            out_tol: f64::FEAS_TOL,
        };
        if !(ok && c.adjoint(&cons, &self.act, &self.qadj, &mut self.du, &mut self.dmu)) {
            return false;
        }
        one.rollout_from(Vector4::zeros(), &self.du, &mut self.dx);
        self.dmu_full.fill(0.0);
        for (a, &j) in self.act.iter().enumerate() {
            self.dmu_full[j] = self.dmu[a];
        }
        one.costates(gx, &self.dx, Some((&self.dmu_full, act)), &mut self.dlam);
        true
    }
}

/// The gradients of one problem's inputs from its solution `at` and its adjoint `adj`:
/// `∂L/∂Q_k = ½(dX_k X_kᵀ + X_k dX_kᵀ)`, `∂L/∂R_k` likewise in U, `∂L/∂g_k = dX_k`,
/// `∂L/∂h_k = dU_k`, `∂L/∂x0 = dλ_0`, and v_ref and the wheelbase through `A_k[2,3]` and
/// `B_k[3,1]` by the multiplier chain rule (module docs); rounded into `T` once.
fn input_grads<T: Real>(one: &One<'_, f64>, at: &Point<'_>, adj: &Adjoint, out: GradRows<'_, T>) {
    let t = one.t;
    let Point { x, u, lam } = *at;
    let GradRows {
        x0: gx0,
        q: gq,
        r: grr,
        g: gg,
        h: gh,
        v_ref: gv,
        wheelbase: gl,
    } = out;
    let half = 0.5;
    let mut dl_dwb = 0.0;
    for k in 0..t {
        let xk = vec4(&x[4 * k..]);
        let dxk = vec4(&adj.dx[4 * k..]);
        let uk = vec2(&u[2 * k..]);
        let duk = vec2(&adj.du[2 * k..]);
        for a in 0..4 {
            for c in 0..4 {
                gq[16 * k + 4 * a + c] = T::c(half * (dxk[a] * xk[c] + xk[a] * dxk[c]));
            }
            gg[4 * k + a] = T::c(dxk[a]);
        }
        for a in 0..2 {
            for c in 0..2 {
                grr[4 * k + 2 * a + c] = T::c(half * (duk[a] * uk[c] + uk[a] * duk[c]));
            }
            gh[2 * k + a] = T::c(duk[a]);
        }
        if k + 1 < t {
            let (l1, dl1) = (&lam[4 * (k + 1)..], &adj.dlam[4 * (k + 1)..]);
            let ga23 = dl1[2] * xk[3] + l1[2] * dxk[3];
            let gb31 = dl1[3] * uk[1] + l1[3] * duk[1];
            gv[k] = T::c(one.dt * ga23 + one.dt / one.wb * gb31);
            dl_dwb -= gb31 * one.dt * one.v[k] / (one.wb * one.wb);
        } else {
            gv[k] = T::zero();
        }
    }
    *gl = T::c(dl_dwb);
    narrow_into(gx0, &adj.dlam[..4]);
}

/// Is slot `j` of horizon `t` a speed bound (used by tests and bindings to describe the layout)?
pub fn bound_slot_is_speed(t: usize, j: usize) -> bool {
    matches!(kind(t, j), Kind::Speed(..))
}

#[cfg(test)]
mod tests;
