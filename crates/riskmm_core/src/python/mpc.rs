//! The planner's MPC (DESIGN §3 `mpc_solve`): thin glue over [`crate::mpc`].
//!
//! `mpc_solve_f32` / `mpc_solve_f64` return `(X, U, status, factorization)`; `factorization` is
//! an opaque [`MpcFactorization`] that keeps, in Rust, everything the backward pass reuses (the
//! solver's f64 state: costates, Riccati factor, final active set, condensed Cholesky factor; and
//! the forward's inputs and solution), so none of it crosses into Python as arrays. Its
//! `backward(grad_x, grad_u)` is the analytic adjoint.
//!
//! `riskmm.ops.mpc` validates shapes (naming the argument) and broadcasts the bounds before calling
//! these; the core checks lengths, finiteness and ranges again, so nothing here can panic on user
//! input.

use numpy::ndarray::{Array1, Array2, Array3, Array4};
use numpy::prelude::*;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArray4, PyReadonlyArrayDyn};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use super::pool::detached;
use super::{owned, shape_err};
use crate::error::Error;
use crate::mem::try_filled;
use crate::mpc::{Bounds, Problem, Real, Solution};

/// The dtypes the solver binds: the numpy element types that are also [`Real`], and the
/// [`Saved`] variant that holds a forward pass in each.
trait Dtype: Real + numpy::Element {
    const NAME: &'static str;
    fn saved(forward: Forward<Self>) -> Saved;
}

impl Dtype for f32 {
    const NAME: &'static str = "float32";
    fn saved(forward: Forward<f32>) -> Saved {
        Saved::F32(forward)
    }
}

impl Dtype for f64 {
    const NAME: &'static str = "float64";
    fn saved(forward: Forward<f64>) -> Saved {
        Saved::F64(forward)
    }
}

/// Owned C-order copies of the seven problem tensors (`B`, `T` from x0 and Q).
struct MpcInputs<T> {
    b: usize,
    t: usize,
    x0: Vec<T>,
    q: Vec<T>,
    r: Vec<T>,
    g: Vec<T>,
    h: Vec<T>,
    v: Vec<T>,
    wb: Vec<T>,
}

impl<T: Real> MpcInputs<T> {
    fn problem(&self, dt: T) -> Problem<'_, T> {
        Problem {
            batch: self.b,
            horizon: self.t,
            dt,
            x0: &self.x0,
            q: &self.q,
            r: &self.r,
            g: &self.g,
            h: &self.h,
            v_ref: &self.v,
            wheelbase: &self.wb,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn mpc_inputs<T: numpy::Element + Copy>(
    x0: &PyReadonlyArrayDyn<'_, T>,
    q: &PyReadonlyArrayDyn<'_, T>,
    r: &PyReadonlyArrayDyn<'_, T>,
    g: &PyReadonlyArrayDyn<'_, T>,
    h: &PyReadonlyArrayDyn<'_, T>,
    v_ref: &PyReadonlyArrayDyn<'_, T>,
    wheelbase: &PyReadonlyArrayDyn<'_, T>,
) -> PyResult<MpcInputs<T>> {
    let (xs, qs) = (x0.shape(), q.shape());
    if xs.len() != 2 || qs.len() != 4 {
        return Err(Error::invalid("Q", "expected x0 [B, 4] and Q [B, T, 4, 4]").into());
    }
    Ok(MpcInputs {
        b: xs[0],
        t: qs[1],
        x0: owned(x0),
        q: owned(q),
        r: owned(r),
        g: owned(g),
        h: owned(h),
        v: owned(v_ref),
        wb: owned(wheelbase),
    })
}

/// One forward pass as the backward pass needs it: its inputs, step, and solution (X, U and the
/// solver state; `Solution::status` gives unsolved problems their zero gradient).
struct Forward<T> {
    inputs: MpcInputs<T>,
    dt: T,
    sol: Solution<T>,
}

enum Saved {
    F32(Forward<f32>),
    F64(Forward<f64>),
}

/// The state an `mpc_solve_*` call leaves for its backward pass, opaque to Python. Immutable
/// (`frozen`): `backward` may run any number of times (torch's `retain_graph=True`), from any
/// thread, with the GIL released.
#[pyclass(frozen, module = "riskmm._core", name = "MpcFactorization")]
struct MpcFactorization {
    saved: Saved,
}

type MpcForward<'py, T> = (
    Bound<'py, PyArray3<T>>,
    Bound<'py, PyArray3<T>>,
    Bound<'py, PyArray1<u8>>,
    MpcFactorization,
);

type MpcGrads<'py, T> = (
    Bound<'py, PyArray2<T>>,
    Bound<'py, PyArray4<T>>,
    Bound<'py, PyArray4<T>>,
    Bound<'py, PyArray3<T>>,
    Bound<'py, PyArray3<T>>,
    Bound<'py, PyArray2<T>>,
    Bound<'py, PyArray1<T>>,
    Bound<'py, PyArray1<u8>>,
);

#[allow(clippy::too_many_arguments)]
fn mpc_solve_impl<'py, T: Dtype>(
    py: Python<'py>,
    x0: PyReadonlyArrayDyn<'py, T>,
    q: PyReadonlyArrayDyn<'py, T>,
    r: PyReadonlyArrayDyn<'py, T>,
    g: PyReadonlyArrayDyn<'py, T>,
    h: PyReadonlyArrayDyn<'py, T>,
    v_ref: PyReadonlyArrayDyn<'py, T>,
    wheelbase: PyReadonlyArrayDyn<'py, T>,
    dt: T,
    v_max: Option<PyReadonlyArrayDyn<'py, T>>,
    u_min: Option<PyReadonlyArrayDyn<'py, T>>,
    u_max: Option<PyReadonlyArrayDyn<'py, T>>,
    max_iter: usize,
) -> PyResult<MpcForward<'py, T>> {
    let inputs = mpc_inputs(&x0, &q, &r, &g, &h, &v_ref, &wheelbase)?;
    let (vm, lo, hi) = (
        v_max.as_ref().map(owned),
        u_min.as_ref().map(owned),
        u_max.as_ref().map(owned),
    );
    let sol = detached(py, || {
        let bounds = Bounds {
            v_max: vm.as_deref(),
            u_min: lo.as_deref(),
            u_max: hi.as_deref(),
            max_iter,
        };
        crate::mpc::solve(&inputs.problem(dt), Some(&bounds))
    })?;
    let (b, t) = (inputs.b, inputs.t);
    // The outputs are copies: the factorisation keeps the solution the adjoint is taken at,
    // whatever Python later does with the arrays it returns.
    let x = Array3::from_shape_vec((b, t, 4), sol.x.clone()).map_err(|e| shape_err("x", e))?;
    let u = Array3::from_shape_vec((b, t, 2), sol.u.clone()).map_err(|e| shape_err("u", e))?;
    let status = Array1::from_vec(sol.status.clone());
    let factorization = MpcFactorization {
        saved: T::saved(Forward { inputs, dt, sol }),
    };
    Ok((
        x.into_pyarray(py),
        u.into_pyarray(py),
        status.into_pyarray(py),
        factorization,
    ))
}

/// An incoming gradient as an owned buffer of the forward's dtype (zeros for None, torch's
/// "no gradient reached this output").
fn incoming<'py, T: Dtype>(
    arg: &'static str,
    grad: Option<&Bound<'py, PyAny>>,
    len: usize,
) -> PyResult<Vec<T>> {
    let Some(grad) = grad else {
        return Ok(try_filled(len, T::zero(), arg)?);
    };
    let a = grad
        .extract::<PyReadonlyArrayDyn<'py, T>>()
        .map_err(|e| Error::InvalidType {
            arg,
            msg: format!("expected a {} array (the forward's dtype): {e}", T::NAME),
        })?;
    Ok(owned(&a))
}

impl<T: Dtype> Forward<T> {
    fn backward<'py>(
        &self,
        py: Python<'py>,
        grad_x: Option<&Bound<'py, PyAny>>,
        grad_u: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<MpcGrads<'py, T>> {
        let (b, t) = (self.inputs.b, self.inputs.t);
        let gx = incoming::<T>("grad_x", grad_x, b * t * 4)?;
        let gu = incoming::<T>("grad_u", grad_u, b * t * 2)?;
        let gr = detached(py, || {
            crate::mpc::backward(&self.inputs.problem(self.dt), &self.sol.view(), &gx, &gu)
        })?;
        Ok((
            Array2::from_shape_vec((b, 4), gr.x0)
                .map_err(|e| shape_err("x0", e))?
                .into_pyarray(py),
            Array4::from_shape_vec((b, t, 4, 4), gr.q)
                .map_err(|e| shape_err("Q", e))?
                .into_pyarray(py),
            Array4::from_shape_vec((b, t, 2, 2), gr.r)
                .map_err(|e| shape_err("R", e))?
                .into_pyarray(py),
            Array3::from_shape_vec((b, t, 4), gr.g)
                .map_err(|e| shape_err("g", e))?
                .into_pyarray(py),
            Array3::from_shape_vec((b, t, 2), gr.h)
                .map_err(|e| shape_err("h", e))?
                .into_pyarray(py),
            Array2::from_shape_vec((b, t), gr.v_ref)
                .map_err(|e| shape_err("v_ref", e))?
                .into_pyarray(py),
            Array1::from_vec(gr.wheelbase).into_pyarray(py),
            Array1::from_vec(gr.adjoint_failed).into_pyarray(py),
        ))
    }
}

#[pymethods]
impl MpcFactorization {
    /// backward(grad_x [B,T,4] | None, grad_u [B,T,2] | None) -> (dx0, dQ, dR, dg, dh, dv_ref,
    /// dwheelbase, adjoint_failed [B] u8), in the forward's dtype; None is a zero gradient.
    /// Problems whose status is not OK, or whose adjoint fails, get exactly zero gradients.
    #[pyo3(signature = (grad_x, grad_u))]
    fn backward<'py>(
        &self,
        py: Python<'py>,
        grad_x: Option<Bound<'py, PyAny>>,
        grad_u: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let (gx, gu) = (grad_x.as_ref(), grad_u.as_ref());
        match &self.saved {
            Saved::F32(f) => f.backward(py, gx, gu)?.into_pyobject(py),
            Saved::F64(f) => f.backward(py, gx, gu)?.into_pyobject(py),
        }
    }

    fn __repr__(&self) -> String {
        let (b, t, dtype) = match &self.saved {
            Saved::F32(f) => (f.inputs.b, f.inputs.t, f32::NAME),
            Saved::F64(f) => (f.inputs.b, f.inputs.t, f64::NAME),
        };
        format!("MpcFactorization(B={b}, T={t}, dtype={dtype})")
    }
}

macro_rules! mpc_solve_binding {
    ($solve:ident, $t:ty) => {
        /// mpc_solve_*(x0 [B,4], Q [B,T,4,4], R [B,T,2,2], g [B,T,4], h [B,T,2], v_ref [B,T],
        /// wheelbase [B], dt, v_max [B] | None, u_min [B,T,2] | None, u_max [B,T,2] | None,
        /// max_iter) -> (X [B,T,4], U [B,T,2], status [B] u8, MpcFactorization)
        #[pyfunction]
        #[allow(clippy::too_many_arguments)]
        #[pyo3(signature = (x0, q, r, g, h, v_ref, wheelbase, dt, v_max, u_min, u_max, max_iter))]
        fn $solve<'py>(
            py: Python<'py>,
            x0: PyReadonlyArrayDyn<'py, $t>,
            q: PyReadonlyArrayDyn<'py, $t>,
            r: PyReadonlyArrayDyn<'py, $t>,
            g: PyReadonlyArrayDyn<'py, $t>,
            h: PyReadonlyArrayDyn<'py, $t>,
            v_ref: PyReadonlyArrayDyn<'py, $t>,
            wheelbase: PyReadonlyArrayDyn<'py, $t>,
            dt: $t,
            v_max: Option<PyReadonlyArrayDyn<'py, $t>>,
            u_min: Option<PyReadonlyArrayDyn<'py, $t>>,
            u_max: Option<PyReadonlyArrayDyn<'py, $t>>,
            max_iter: usize,
        ) -> PyResult<MpcForward<'py, $t>> {
            mpc_solve_impl(
                py, x0, q, r, g, h, v_ref, wheelbase, dt, v_max, u_min, u_max, max_iter,
            )
        }
    };
}

mpc_solve_binding!(mpc_solve_f32, f32);
mpc_solve_binding!(mpc_solve_f64, f64);

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<MpcFactorization>()?;
    m.add_function(wrap_pyfunction!(mpc_solve_f32, m)?)?;
    m.add_function(wrap_pyfunction!(mpc_solve_f64, m)?)?;
    Ok(())
}
