//! The pyo3 bindings: the only module of the crate that knows Python (feature `python`), split per
//! op family as huggingface tokenizers' `bindings/python/src/` is:
//!
//! * [`pool`]: the fork-safe thread pool every op runs in, and `num_threads`;
//! * [`voxel`]: fixed-size and dynamic pillars, PointPillars point features;
//! * [`geometry`]: BEV box IoU / overlap / NMS, time to collision;
//! * [`lidar`]: the ray-cast LiDAR of the synthetic scenes;
//! * [`mpc`]: the planner's solve and the opaque `MpcFactorization` its backward pass reuses;
//! * [`points`]: the training-sample builder's LiDAR stage (move, crop, concatenate clouds).
//!
//! Arrays arrive as rust-numpy read-only views and are copied into owned buffers before the GIL is
//! released (another Python thread could otherwise mutate them mid-computation); results leave as
//! numpy arrays that take ownership of the Rust buffers (no copy). Every error is a
//! [`crate::Error`] mapped to a Python exception by the one `From` impl below.

mod geometry;
mod lidar;
mod mpc;
mod points;
mod pool;
mod voxel;

use numpy::PyUntypedArrayMethods;
use pyo3::exceptions::{PyMemoryError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyType;

use crate::error::Error;

impl From<Error> for PyErr {
    fn from(e: Error) -> PyErr {
        match e {
            Error::InvalidArgument { .. } => PyValueError::new_err(e.to_string()),
            Error::NonFinite { .. } => non_finite_error(e.to_string()),
            Error::InvalidType { .. } => PyTypeError::new_err(e.to_string()),
            Error::OutOfMemory(_) => PyMemoryError::new_err(e.to_string()),
        }
    }
}

/// `riskmm.errors.NonFiniteError(msg)` (a `ValueError` subclass), looked up when the error is
/// raised so that the Python package owns the type; a plain `ValueError` if that module cannot be
/// imported or does not define it as a `ValueError`.
fn non_finite_error(msg: String) -> PyErr {
    Python::attach(|py| {
        let class = py
            .import("riskmm.errors")
            .and_then(|m| m.getattr("NonFiniteError"))
            .ok()
            .and_then(|c| c.cast_into::<PyType>().ok())
            .filter(|c| c.is_subclass_of::<PyValueError>().unwrap_or(false));
        match class {
            Some(class) => PyErr::from_type(class, msg),
            None => PyValueError::new_err(msg),
        }
    })
}

/// A C-order copy of an array of any rank (works for non-contiguous views too).
fn owned<T: numpy::Element + Copy, D: numpy::ndarray::Dimension>(
    a: &numpy::PyReadonlyArray<'_, T, D>,
) -> Vec<T> {
    match c_slice(a) {
        Some(s) => s.to_vec(),
        None => a.as_array().iter().copied().collect(), // logical (row-major) order
    }
}

/// The array's data as a row-major slice, or None where it is not C-contiguous. (`as_slice`
/// alone also accepts a Fortran-ordered array, whose memory order is column-major.)
fn c_slice<'a, T: numpy::Element, D: numpy::ndarray::Dimension>(
    a: &'a numpy::PyReadonlyArray<'_, T, D>,
) -> Option<&'a [T]> {
    if a.is_c_contiguous() {
        a.as_slice().ok()
    } else {
        None
    }
}

/// The array's data in row-major order: borrowed where it is C-contiguous (read in place, for
/// the ops that keep the GIL instead of copying), else a copy.
fn row_major<'a, T: numpy::Element + Copy, D: numpy::ndarray::Dimension>(
    a: &'a numpy::PyReadonlyArray<'_, T, D>,
) -> std::borrow::Cow<'a, [T]> {
    match c_slice(a) {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(owned(a)),
    }
}

/// A result buffer that does not match its shape. Cannot happen (the core sizes its outputs),
/// but is reported through the error enum like everything else rather than unwrapped.
fn shape_err(arg: &'static str, e: impl std::fmt::Display) -> PyErr {
    Error::invalid(arg, format!("result shape: {e}")).into()
}

/// riskmm._core: the compiled ops. Use them through `riskmm.ops`, which validates and wraps them
/// as torch functions.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    pool::register(m)?;
    voxel::register(m)?;
    geometry::register(m)?;
    lidar::register(m)?;
    mpc::register(m)?;
    points::register(m)?;
    Ok(())
}
