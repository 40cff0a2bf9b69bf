//! riskmm_core: the fast ops behind RiskMM, in pure Rust.
//!
//! Every algorithm here takes slices / fixed-size nalgebra blocks and knows nothing of Python;
//! the pyo3 glue lives in `python/` (one file per op family) behind the `python` feature (turned on
//! by maturin), so the core is tested with `cargo test` and benchmarked with `cargo bench` alone.

pub mod error;
pub mod geometry;
pub mod lidar;
mod mem;
pub mod mpc;
pub mod points;
pub mod voxel;

#[cfg(feature = "python")]
mod python;

pub use error::{Error, Result};
