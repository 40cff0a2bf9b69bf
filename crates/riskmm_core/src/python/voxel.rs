//! Pillar voxelisation (DESIGN §3 `voxelize`, `voxelize_dynamic`) and the PointPillars point
//! features: thin glue over [`crate::voxel`].

use numpy::ndarray::{Array1, Array2, Array3};
use numpy::prelude::*;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3,
};
use pyo3::prelude::*;

use super::pool::{detached, pool};
use super::{owned, row_major, shape_err};
use crate::error::Error;
use crate::voxel::dynamic::{self as dynvox, DynamicVoxels};
use crate::voxel::{self, VoxelConfig, Voxels};

type VoxelArrays<'py> = (
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray2<i32>>,
    Bound<'py, PyArray1<i32>>,
);

fn voxels_to_py(py: Python<'_>, v: Voxels, coord_cols: usize) -> PyResult<VoxelArrays<'_>> {
    let voxels = Array3::from_shape_vec((v.num_voxels, v.max_points, v.num_features), v.voxels)
        .map_err(|e| shape_err("voxels", e))?;
    let coords = Array2::from_shape_vec((v.num_voxels, coord_cols), v.coords)
        .map_err(|e| shape_err("coords", e))?;
    Ok((
        voxels.into_pyarray(py),
        coords.into_pyarray(py),
        Array1::from_vec(v.num_points).into_pyarray(py),
    ))
}

/// voxelize(points [N, F] f32, voxel_size, pc_range, max_points, max_voxels)
///   -> (voxels [M, P, F] f32, coords [M, 3] i32 (z, y, x), num_points [M] i32)
#[pyfunction]
fn voxelize<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    voxel_size: [f32; 3],
    pc_range: [f32; 6],
    max_points: usize,
    max_voxels: usize,
) -> PyResult<VoxelArrays<'py>> {
    let cfg = VoxelConfig::new(voxel_size, pc_range, max_points, max_voxels)?;
    let f = points.shape()[1];
    let pts = owned(&points);
    let v = detached(py, || voxel::voxelize(&pts, f, &cfg))?;
    voxels_to_py(py, v, 3)
}

/// voxelize_batch(clouds: list of [N_b, F] f32, ...) -> (voxels, coords [M, 4] (b, z, y, x), num_points)
#[pyfunction]
fn voxelize_batch<'py>(
    py: Python<'py>,
    clouds: Vec<PyReadonlyArray2<'py, f32>>,
    voxel_size: [f32; 3],
    pc_range: [f32; 6],
    max_points: usize,
    max_voxels: usize,
) -> PyResult<VoxelArrays<'py>> {
    let cfg = VoxelConfig::new(voxel_size, pc_range, max_points, max_voxels)?;
    let f = clouds.first().map_or(4, |c| c.shape()[1]);
    if let Some((i, c)) = clouds.iter().enumerate().find(|(_, c)| c.shape()[1] != f) {
        return Err(Error::invalid(
            "clouds",
            format!(
                "clouds[{i}] has {} features, clouds[0] has {f}",
                c.shape()[1]
            ),
        )
        .into());
    }
    let owned: Vec<Vec<f32>> = clouds.iter().map(owned).collect();
    let v = detached(py, || {
        let refs: Vec<&[f32]> = owned.iter().map(|c| c.as_slice()).collect();
        voxel::voxelize_batch(&refs, f, &cfg)
    })?;
    voxels_to_py(py, v, 4)
}

/// pillar_point_features(voxels [M, P, F], num_points [M], coords [M, 3|4], voxel_size, pc_range)
///   -> [M, P, F + 6] f32
#[pyfunction]
fn pillar_point_features<'py>(
    py: Python<'py>,
    voxels: PyReadonlyArray3<'py, f32>,
    num_points: PyReadonlyArray1<'py, i32>,
    coords: PyReadonlyArray2<'py, i32>,
    voxel_size: [f32; 3],
    pc_range: [f32; 6],
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let cfg = VoxelConfig::new(voxel_size, pc_range, 1, 1)?;
    let [m, p, f] = [voxels.shape()[0], voxels.shape()[1], voxels.shape()[2]];
    let cols = coords.shape()[1];
    // One memcpy of the contiguous buffer (an element-wise iterator copy cost ~2x the op).
    let vox: Vec<f32> = owned(&voxels);
    let num: Vec<i32> = owned(&num_points);
    let crd = owned(&coords);
    let out = detached(py, || {
        voxel::pillar_point_features(&vox, &num, &crd, cols, p, f, &cfg)
    })?;
    let out = Array3::from_shape_vec((m, p, f + 6), out).map_err(|e| shape_err("voxels", e))?;
    Ok(out.into_pyarray(py))
}

// ---- dynamic voxels ----

type DynamicArrays<'py> = (Bound<'py, PyArray2<i32>>, Bound<'py, PyArray1<i64>>);

fn dynamic_to_py(
    py: Python<'_>,
    v: DynamicVoxels,
    coord_cols: usize,
) -> PyResult<DynamicArrays<'_>> {
    let coords = Array2::from_shape_vec((v.num_voxels, coord_cols), v.coords)
        .map_err(|e| shape_err("coords", e))?;
    Ok((
        coords.into_pyarray(py),
        Array1::from_vec(v.point_voxel).into_pyarray(py),
    ))
}

/// Phase 1 of the dynamic voxeliser (`dynvox::point_cells`) on the arrays themselves, with the
/// GIL held: it is the only pass that reads the points, so it takes the place of the copy the
/// other ops make before releasing the GIL (and writes 8 bytes a point instead of 4·F).
/// Arrays that are not C-contiguous (strided, Fortran-ordered) are copied first.
fn dynamic_cells(
    py: Python<'_>,
    clouds: &[PyReadonlyArray2<'_, f32>],
    f: usize,
    cfg: &VoxelConfig,
) -> PyResult<dynvox::PointCells> {
    let data: Vec<_> = clouds.iter().map(row_major).collect();
    let slices: Vec<&[f32]> = data.iter().map(|d| d.as_ref()).collect();
    Ok(pool(py)?.install(|| dynvox::point_cells(&slices, f, cfg))?)
}

/// voxelize_dynamic(points [N, F] f32, voxel_size, pc_range)
///   -> (coords [M, 3] i32 (z, y, x), point_voxel [N] i64)
#[pyfunction]
fn voxelize_dynamic<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    voxel_size: [f32; 3],
    pc_range: [f32; 6],
) -> PyResult<DynamicArrays<'py>> {
    let cfg = VoxelConfig::dynamic(voxel_size, pc_range)?;
    let f = points.shape()[1];
    let pc = dynamic_cells(py, std::slice::from_ref(&points), f, &cfg)?;
    let v = detached(py, || dynvox::number_cloud(pc, &cfg))?;
    dynamic_to_py(py, v, 3)
}

/// voxelize_dynamic_batch(clouds: list of [N_b, F] f32, voxel_size, pc_range)
///   -> (coords [M, 4] i32 (cloud, z, y, x), point_voxel [ΣN_b] i64)
#[pyfunction]
fn voxelize_dynamic_batch<'py>(
    py: Python<'py>,
    clouds: Vec<PyReadonlyArray2<'py, f32>>,
    voxel_size: [f32; 3],
    pc_range: [f32; 6],
) -> PyResult<DynamicArrays<'py>> {
    let cfg = VoxelConfig::dynamic(voxel_size, pc_range)?;
    let f = clouds.first().map_or(4, |c| c.shape()[1]);
    if let Some((i, c)) = clouds.iter().enumerate().find(|(_, c)| c.shape()[1] != f) {
        return Err(Error::invalid(
            "clouds",
            format!(
                "clouds[{i}] has {} features, clouds[0] has {f}",
                c.shape()[1]
            ),
        )
        .into());
    }
    let pc = dynamic_cells(py, &clouds, f, &cfg)?;
    let v = detached(py, || dynvox::number_batch(pc, &cfg))?;
    dynamic_to_py(py, v, 4)
}

type SegmentArrays<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>);

/// pillar_segments(point_voxel [N] i64, num_voxels) -> (order [N'] i64, counts [M] i64)
#[pyfunction]
fn pillar_segments<'py>(
    py: Python<'py>,
    point_voxel: PyReadonlyArray1<'py, i64>,
    num_voxels: usize,
) -> PyResult<SegmentArrays<'py>> {
    let pv = owned(&point_voxel);
    let s = detached(py, || dynvox::pillar_segments(&pv, num_voxels))?;
    Ok((
        Array1::from_vec(s.order).into_pyarray(py),
        Array1::from_vec(s.counts).into_pyarray(py),
    ))
}

/// point_features_dynamic(points [N, F] f32, point_voxel [N] i64, coords [M, 3|4] i32,
///   voxel_size, pc_range) -> [N, F + 6] f32
#[pyfunction]
fn point_features_dynamic<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    point_voxel: PyReadonlyArray1<'py, i64>,
    coords: PyReadonlyArray2<'py, i32>,
    voxel_size: [f32; 3],
    pc_range: [f32; 6],
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let cfg = VoxelConfig::dynamic(voxel_size, pc_range)?;
    let [n, f] = [points.shape()[0], points.shape()[1]];
    let cols = coords.shape()[1];
    let (pts, pv, crd) = (owned(&points), owned(&point_voxel), owned(&coords));
    let out = detached(py, || {
        dynvox::point_features_dynamic(&pts, f, &pv, &crd, cols, &cfg)
    })?;
    let out = Array2::from_shape_vec((n, f + 6), out).map_err(|e| shape_err("points", e))?;
    Ok(out.into_pyarray(py))
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(voxelize, m)?)?;
    m.add_function(wrap_pyfunction!(voxelize_batch, m)?)?;
    m.add_function(wrap_pyfunction!(pillar_point_features, m)?)?;
    m.add_function(wrap_pyfunction!(voxelize_dynamic, m)?)?;
    m.add_function(wrap_pyfunction!(voxelize_dynamic_batch, m)?)?;
    m.add_function(wrap_pyfunction!(pillar_segments, m)?)?;
    m.add_function(wrap_pyfunction!(point_features_dynamic, m)?)?;
    Ok(())
}
