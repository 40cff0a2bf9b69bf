//! The ray-cast LiDAR of the synthetic scenes: thin glue over [`crate::lidar`].

use numpy::ndarray::{Array1, Array2};
use numpy::prelude::*;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use super::pool::detached;
use super::{owned, shape_err};
use crate::error::Error;
use crate::lidar;

type ScanArrays<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<i32>>);

/// raycast_lidar(sensor_to_world [4, 4] f64, beam_elevations [B] f64, num_azimuths, max_range,
///   boxes [K, 7] f32, reflectivity [K] f32 | None, min_range, ground_z | None,
///   ground_reflectivity, range_noise, seed) -> (points [N, 4] f32 sensor frame, hit_index [N] i32)
#[pyfunction]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (sensor_to_world, beam_elevations, num_azimuths, max_range, boxes, reflectivity,
    min_range, ground_z, ground_reflectivity, range_noise, seed))]
fn raycast_lidar<'py>(
    py: Python<'py>,
    sensor_to_world: PyReadonlyArray2<'py, f64>,
    beam_elevations: PyReadonlyArray1<'py, f64>,
    num_azimuths: usize,
    max_range: f64,
    boxes: PyReadonlyArray2<'py, f32>,
    reflectivity: Option<PyReadonlyArray1<'py, f32>>,
    min_range: f64,
    ground_z: Option<f64>,
    ground_reflectivity: f64,
    range_noise: f64,
    seed: u64,
) -> PyResult<ScanArrays<'py>> {
    if sensor_to_world.shape() != [4, 4] {
        return Err(Error::invalid(
            "sensor_to_world",
            format!("expected shape [4, 4], got {:?}", sensor_to_world.shape()),
        )
        .into());
    }
    if boxes.shape()[1] != lidar::BOX_COLS {
        return Err(Error::invalid(
            "boxes",
            format!("expected shape [K, 7], got {:?}", boxes.shape()),
        )
        .into());
    }
    let m = owned(&sensor_to_world);
    let mut pose = [0.0f64; 16];
    pose.copy_from_slice(&m);
    let cfg = lidar::LidarConfig {
        beam_elevations: beam_elevations.as_array().iter().copied().collect(),
        num_azimuths,
        max_range,
        min_range,
        ground_z,
        ground_reflectivity,
        range_noise,
        seed,
    };
    let bx = owned(&boxes);
    let refl: Option<Vec<f32>> = reflectivity.map(|r| r.as_array().iter().copied().collect());
    let scan = detached(py, || lidar::raycast(&pose, &cfg, &bx, refl.as_deref()))?;
    let n = scan.len();
    let pts = Array2::from_shape_vec((n, 4), scan.points).map_err(|e| shape_err("points", e))?;
    Ok((
        pts.into_pyarray(py),
        Array1::from_vec(scan.hit_index).into_pyarray(py),
    ))
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(raycast_lidar, m)?)
}
