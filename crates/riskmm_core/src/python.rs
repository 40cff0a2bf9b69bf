//! The pyo3 bindings: the only file of the crate that knows Python (feature `python`).
//!
//! Arrays arrive as rust-numpy read-only views and are copied into owned buffers before the GIL is
//! released (another Python thread could otherwise mutate them mid-computation); results leave as
//! numpy arrays that take ownership of the Rust buffers (no copy). Every error is a
//! [`crate::Error`] mapped to a Python exception by the one `From` impl below.

use numpy::ndarray::{Array1, Array2, Array3};
use numpy::prelude::*;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3,
};
use pyo3::exceptions::{PyMemoryError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use std::sync::{Arc, Mutex};

use crate::error::Error;
use crate::lidar;
use crate::voxel::dynamic::{self as dynvox, DynamicVoxels};
use crate::voxel::{self, VoxelConfig, Voxels};

impl From<Error> for PyErr {
    fn from(e: Error) -> PyErr {
        match e {
            Error::InvalidArgument { .. } => PyValueError::new_err(e.to_string()),
            Error::InvalidType { .. } => PyTypeError::new_err(e.to_string()),
            Error::OutOfMemory(_) => PyMemoryError::new_err(e.to_string()),
        }
    }
}

/// The thread pool every op runs in.
///
/// rayon's global pool does not survive `fork()`: the child inherits a registry whose worker
/// threads do not exist, and its first parallel call waits forever (torch's DataLoader forks its
/// workers). So the ops run in a pool of ours, rebuilt whenever the process id changes.
///
/// Its size ([`pool_size`]): `RISKMM_NUM_THREADS` if set (> 0); else, inside a torch DataLoader
/// worker, the worker's share of the cores, `max(1, cores / num_workers)` (so N workers together
/// use the machine once instead of N times over); else `cores`. `cores` is `RAYON_NUM_THREADS` if
/// set, else the CPUs this process may run on.
fn pool(py: Python<'_>) -> PyResult<Arc<rayon::ThreadPool>> {
    static POOL: Mutex<Option<(u32, Arc<rayon::ThreadPool>)>> = Mutex::new(None);
    let pid = std::process::id();
    let mut guard = POOL.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some((owner, pool)) = guard.as_ref() {
        if *owner == pid {
            return Ok(Arc::clone(pool));
        }
    }
    // In a forked child the inherited pool's threads are gone: leak it rather than drop it (a
    // drop would signal threads that do not exist).
    if let Some(stale) = guard.take() {
        std::mem::forget(stale);
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(pool_size(py))
        .thread_name(|i| format!("riskmm-{i}"))
        .build()
        .map_err(|e| Error::OutOfMemory(format!("cannot start the thread pool: {e}")))?;
    let pool = Arc::new(pool);
    *guard = Some((pid, Arc::clone(&pool)));
    Ok(pool)
}

/// A positive integer from the environment variable `name`, if set and valid.
fn env_threads(name: &str) -> Option<usize> {
    std::env::var(name)
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
}

/// `num_workers` of the torch DataLoader worker this process is, if it is one. Asks torch only
/// if the process has already imported it (never imports it); any failure counts as "not a
/// worker".
fn dataloader_workers(py: Python<'_>) -> Option<usize> {
    let modules = py.import("sys").ok()?.getattr("modules").ok()?;
    let modules = modules.cast_into::<PyDict>().ok()?;
    let data = modules.get_item("torch.utils.data").ok()??;
    let info = data.getattr("get_worker_info").ok()?.call0().ok()?;
    if info.is_none() {
        return None;
    }
    info.getattr("num_workers").ok()?.extract::<usize>().ok()
}

/// The pool size of this process (see [`pool`]).
fn pool_size(py: Python<'_>) -> usize {
    if let Some(n) = env_threads("RISKMM_NUM_THREADS") {
        return n;
    }
    let cores = env_threads("RAYON_NUM_THREADS")
        .or_else(|| std::thread::available_parallelism().ok().map(|n| n.get()))
        .unwrap_or(1);
    match dataloader_workers(py) {
        Some(w) if w > 0 => (cores / w).max(1),
        _ => cores,
    }
}

/// num_threads() -> the size of the ops' thread pool in this process (builds it if needed).
#[pyfunction]
fn num_threads(py: Python<'_>) -> PyResult<usize> {
    Ok(pool(py)?.current_num_threads())
}

/// Runs `f` with the GIL released, inside [`pool`], and maps its error to a Python exception.
fn detached<T: Send>(py: Python<'_>, f: impl FnOnce() -> crate::Result<T> + Send) -> PyResult<T> {
    let pool = pool(py)?;
    Ok(py.detach(|| pool.install(f))?)
}

/// A C-order copy of an array of any rank (works for non-contiguous views too).
fn owned<T: numpy::Element + Copy, D: numpy::ndarray::Dimension>(
    a: &numpy::PyReadonlyArray<'_, T, D>,
) -> Vec<T> {
    match a.as_slice() {
        Ok(s) => s.to_vec(),
        Err(_) => a.as_array().iter().copied().collect(),
    }
}

/// A result buffer that does not match its shape. Cannot happen (the core sizes its outputs),
/// but is reported through the error enum like everything else rather than unwrapped.
fn shape_err(arg: &'static str, e: impl std::fmt::Display) -> PyErr {
    Error::invalid(arg, format!("result shape: {e}")).into()
}

// ---------------------------------------------------------------------------------------------
// voxel
// ---------------------------------------------------------------------------------------------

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
/// Non-contiguous arrays are copied first.
fn dynamic_cells(
    py: Python<'_>,
    clouds: &[PyReadonlyArray2<'_, f32>],
    f: usize,
    cfg: &VoxelConfig,
) -> PyResult<dynvox::PointCells> {
    let copies: Vec<Option<Vec<f32>>> = clouds
        .iter()
        .map(|c| c.as_slice().is_err().then(|| owned(c)))
        .collect();
    let slices: Vec<&[f32]> = clouds
        .iter()
        .zip(&copies)
        .map(|(c, copy)| match copy {
            Some(v) => v.as_slice(),
            None => c.as_slice().unwrap_or(&[]),
        })
        .collect();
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

// ---- geometry ----
// Boxes arrive as float64 `[K, 5]` rows (x, y, length, width, yaw); the Python wrapper converts
// float32 input. Every call copies its inputs before the GIL is released.

fn box_rows(arg: &'static str, a: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<f64>> {
    if a.shape()[1] != crate::geometry::BOX_DIM {
        return Err(Error::invalid(
            arg,
            format!(
                "expected shape [K, 5] (x, y, length, width, yaw), got {:?}",
                a.shape()
            ),
        )
        .into());
    }
    Ok(owned(a))
}

/// A pairwise box op: `[N, M]` from `pairs`, or `[N]` from `rows` when `aligned`.
fn pairwise_boxes<'py, T: numpy::Element + Send>(
    py: Python<'py>,
    a: PyReadonlyArray2<'py, f64>,
    b: PyReadonlyArray2<'py, f64>,
    aligned: bool,
    pairs: fn(&[f64], &[f64]) -> crate::Result<Vec<T>>,
    rows: fn(&[f64], &[f64]) -> crate::Result<Vec<T>>,
) -> PyResult<Bound<'py, PyAny>> {
    let (n, m) = (a.shape()[0], b.shape()[0]);
    let (av, bv) = (box_rows("a", &a)?, box_rows("b", &b)?);
    if aligned {
        let out = detached(py, || rows(&av, &bv))?;
        return Ok(Array1::from_vec(out).into_pyarray(py).into_any());
    }
    let out = detached(py, || pairs(&av, &bv))?;
    let out = Array2::from_shape_vec((n, m), out).map_err(|e| shape_err("a", e))?;
    Ok(out.into_pyarray(py).into_any())
}

/// box_iou_bev(a [N, 5] f64, b [M, 5] f64, aligned) -> [N, M] f64 (or [N] when aligned)
#[pyfunction]
fn box_iou_bev<'py>(
    py: Python<'py>,
    a: PyReadonlyArray2<'py, f64>,
    b: PyReadonlyArray2<'py, f64>,
    aligned: bool,
) -> PyResult<Bound<'py, PyAny>> {
    use crate::geometry::{box_iou_bev, box_iou_bev_aligned};
    pairwise_boxes(py, a, b, aligned, box_iou_bev, box_iou_bev_aligned)
}

/// boxes_overlap(a [N, 5] f64, b [M, 5] f64, aligned) -> [N, M] bool (or [N] when aligned)
#[pyfunction]
fn boxes_overlap<'py>(
    py: Python<'py>,
    a: PyReadonlyArray2<'py, f64>,
    b: PyReadonlyArray2<'py, f64>,
    aligned: bool,
) -> PyResult<Bound<'py, PyAny>> {
    use crate::geometry::{boxes_overlap, boxes_overlap_aligned};
    pairwise_boxes(py, a, b, aligned, boxes_overlap, boxes_overlap_aligned)
}

/// nms_bev(boxes [N, 5] f64, scores [N] f64, iou_threshold) -> kept indices [K] i64
#[pyfunction]
fn nms_bev<'py>(
    py: Python<'py>,
    boxes: PyReadonlyArray2<'py, f64>,
    scores: PyReadonlyArray1<'py, f64>,
    iou_threshold: f64,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let bv = box_rows("boxes", &boxes)?;
    let sv = owned(&scores);
    let kept = detached(py, || crate::geometry::nms_bev(&bv, &sv, iou_threshold))?;
    let kept: Vec<i64> = kept.into_iter().map(|i| i as i64).collect();
    Ok(Array1::from_vec(kept).into_pyarray(py))
}

type TtcArrays<'py> = (Bound<'py, PyArray3<f64>>, Bound<'py, PyArray3<f64>>);

/// time_to_collision(ego [B,T,3], ego_size [B,2], agents [B,N,T,3], agent_size [B,N,2],
///   valid [B,N,T] bool, dt, horizon) -> (ttc [B,N,T], lateral [B,N,T]), all f64
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn time_to_collision<'py>(
    py: Python<'py>,
    ego: PyReadonlyArray3<'py, f64>,
    ego_size: PyReadonlyArray2<'py, f64>,
    agents: numpy::PyReadonlyArray4<'py, f64>,
    agent_size: PyReadonlyArray3<'py, f64>,
    valid: PyReadonlyArray3<'py, bool>,
    dt: f64,
    horizon: f64,
) -> PyResult<TtcArrays<'py>> {
    let [b, t, c] = [ego.shape()[0], ego.shape()[1], ego.shape()[2]];
    if c != 3 {
        return Err(Error::invalid(
            "ego",
            format!("expected shape [B, T, 3], got {:?}", ego.shape()),
        )
        .into());
    }
    let n = agents.shape()[1];
    let dims = crate::geometry::TtcDims {
        batch: b,
        agents: n,
        steps: t,
    };
    let (e, es, a, asz, v) = (
        owned(&ego),
        owned(&ego_size),
        owned(&agents),
        owned(&agent_size),
        owned(&valid),
    );
    let (ttc, lat) = detached(py, || {
        crate::geometry::time_to_collision(&e, &es, &a, &asz, &v, dims, dt, horizon)
    })?;
    let ttc = Array3::from_shape_vec((b, n, t), ttc).map_err(|e| shape_err("agents", e))?;
    let lat = Array3::from_shape_vec((b, n, t), lat).map_err(|e| shape_err("agents", e))?;
    Ok((ttc.into_pyarray(py), lat.into_pyarray(py)))
}

// ---- lidar ----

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

// ---- mpc ----
// mpc_solve_{f32,f64} / mpc_backward_{f32,f64}: thin glue over `crate::mpc`. `riskmm.ops.mpc`
// validates shapes (naming the argument) and broadcasts the bounds before calling these; the core
// checks lengths, finiteness and ranges again, so nothing here can panic on user input.

use numpy::ndarray::Array4;
use numpy::{PyArray4, PyReadonlyArrayDyn};

// X, U in the input dtype; lam, factor, mu, cond are the solver's f64 state (crate::mpc docs).
type MpcForward<'py, T> = (
    Bound<'py, PyArray3<T>>,
    Bound<'py, PyArray3<T>>,
    Bound<'py, PyArray3<f64>>,
    Bound<'py, PyArray3<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<u8>>,
    Bound<'py, PyArray1<u8>>,
    Bound<'py, PyArray1<f64>>,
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

fn mpc_dims<T: numpy::Element>(
    x0: &PyReadonlyArrayDyn<'_, T>,
    q: &PyReadonlyArrayDyn<'_, T>,
) -> PyResult<(usize, usize)> {
    let (xs, qs) = (x0.shape(), q.shape());
    if xs.len() != 2 || qs.len() != 4 {
        return Err(Error::invalid("Q", "expected x0 [B, 4] and Q [B, T, 4, 4]").into());
    }
    Ok((xs[0], qs[1]))
}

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

impl<T: crate::mpc::Real> MpcInputs<T> {
    fn problem(&self, dt: T) -> crate::mpc::Problem<'_, T> {
        crate::mpc::Problem {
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
    let (b, t) = mpc_dims(x0, q)?;
    Ok(MpcInputs {
        b,
        t,
        x0: owned(x0),
        q: owned(q),
        r: owned(r),
        g: owned(g),
        h: owned(h),
        v: owned(v_ref),
        wb: owned(wheelbase),
    })
}

#[allow(clippy::too_many_arguments)]
fn mpc_solve_impl<'py, T: crate::mpc::Real + numpy::Element>(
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
    let inp = mpc_inputs(&x0, &q, &r, &g, &h, &v_ref, &wheelbase)?;
    let (vm, lo, hi) = (
        v_max.as_ref().map(owned),
        u_min.as_ref().map(owned),
        u_max.as_ref().map(owned),
    );
    let sol = detached(py, || {
        let bounds = crate::mpc::Bounds {
            v_max: vm.as_deref(),
            u_min: lo.as_deref(),
            u_max: hi.as_deref(),
            max_iter,
        };
        crate::mpc::solve(&inp.problem(dt), Some(&bounds))
    })?;
    let (b, t) = (inp.b, inp.t);
    // Bound multipliers / active set are [B, 0] when no bounds were given.
    let m = if sol.active.is_empty() {
        0
    } else {
        crate::mpc::num_bound_slots(t)
    };
    let a3 = |v: Vec<T>, c: usize, arg: &'static str| {
        Array3::from_shape_vec((b, t, c), v).map_err(|e| shape_err(arg, e))
    };
    let a3w = |v: Vec<f64>, c: usize, arg: &'static str| {
        Array3::from_shape_vec((b, t, c), v).map_err(|e| shape_err(arg, e))
    };
    Ok((
        a3(sol.x, 4, "x")?.into_pyarray(py),
        a3(sol.u, 2, "u")?.into_pyarray(py),
        a3w(sol.lam, 4, "lam")?.into_pyarray(py),
        a3w(sol.factor, crate::mpc::FACTOR_LEN, "factor")?.into_pyarray(py),
        Array2::from_shape_vec((b, m), sol.mu)
            .map_err(|e| shape_err("mu", e))?
            .into_pyarray(py),
        Array2::from_shape_vec((b, m), sol.active)
            .map_err(|e| shape_err("active", e))?
            .into_pyarray(py),
        Array1::from_vec(sol.status).into_pyarray(py),
        Array1::from_vec(sol.cond).into_pyarray(py),
    ))
}

#[allow(clippy::too_many_arguments)]
fn mpc_backward_impl<'py, T: crate::mpc::Real + numpy::Element>(
    py: Python<'py>,
    x0: PyReadonlyArrayDyn<'py, T>,
    q: PyReadonlyArrayDyn<'py, T>,
    r: PyReadonlyArrayDyn<'py, T>,
    g: PyReadonlyArrayDyn<'py, T>,
    h: PyReadonlyArrayDyn<'py, T>,
    v_ref: PyReadonlyArrayDyn<'py, T>,
    wheelbase: PyReadonlyArrayDyn<'py, T>,
    dt: T,
    x: PyReadonlyArrayDyn<'py, T>,
    u: PyReadonlyArrayDyn<'py, T>,
    lam: PyReadonlyArrayDyn<'py, f64>,
    factor: PyReadonlyArrayDyn<'py, f64>,
    active: PyReadonlyArrayDyn<'py, u8>,
    cond: PyReadonlyArrayDyn<'py, f64>,
    status: PyReadonlyArrayDyn<'py, u8>,
    grad_x: PyReadonlyArrayDyn<'py, T>,
    grad_u: PyReadonlyArrayDyn<'py, T>,
) -> PyResult<MpcGrads<'py, T>> {
    let inp = mpc_inputs(&x0, &q, &r, &g, &h, &v_ref, &wheelbase)?;
    let (xs, us, ls, fs, acts, cs, sts) = (
        owned(&x),
        owned(&u),
        owned(&lam),
        owned(&factor),
        owned(&active),
        owned(&cond),
        owned(&status),
    );
    let (gx, gu) = (owned(&grad_x), owned(&grad_u));
    let gr = detached(py, || {
        let view = crate::mpc::SolutionView {
            x: &xs,
            u: &us,
            lam: &ls,
            factor: &fs,
            active: &acts,
            cond: &cs,
            status: &sts,
        };
        crate::mpc::backward(&inp.problem(dt), &view, &gx, &gu)
    })?;
    let (b, t) = (inp.b, inp.t);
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

macro_rules! mpc_bindings {
    ($solve:ident, $backward:ident, $t:ty) => {
        /// mpc_solve_*(x0 [B,4], Q [B,T,4,4], R [B,T,2,2], g [B,T,4], h [B,T,2], v_ref [B,T],
        /// wheelbase [B], dt, v_max [B] | None, u_min [B,T,2] | None, u_max [B,T,2] | None,
        /// max_iter) -> (X, U, lam, factor, mu, active, status, cond)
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

        /// mpc_backward_*(x0, Q, R, g, h, v_ref, wheelbase, dt, X, U, lam, factor, active, cond,
        /// status, grad_X, grad_U) -> (dx0, dQ, dR, dg, dh, dv_ref, dwheelbase, adjoint_failed);
        /// problems whose status is not OK, or whose adjoint fails, get zero gradients
        #[pyfunction]
        #[allow(clippy::too_many_arguments)]
        fn $backward<'py>(
            py: Python<'py>,
            x0: PyReadonlyArrayDyn<'py, $t>,
            q: PyReadonlyArrayDyn<'py, $t>,
            r: PyReadonlyArrayDyn<'py, $t>,
            g: PyReadonlyArrayDyn<'py, $t>,
            h: PyReadonlyArrayDyn<'py, $t>,
            v_ref: PyReadonlyArrayDyn<'py, $t>,
            wheelbase: PyReadonlyArrayDyn<'py, $t>,
            dt: $t,
            x: PyReadonlyArrayDyn<'py, $t>,
            u: PyReadonlyArrayDyn<'py, $t>,
            lam: PyReadonlyArrayDyn<'py, f64>,
            factor: PyReadonlyArrayDyn<'py, f64>,
            active: PyReadonlyArrayDyn<'py, u8>,
            cond: PyReadonlyArrayDyn<'py, f64>,
            status: PyReadonlyArrayDyn<'py, u8>,
            grad_x: PyReadonlyArrayDyn<'py, $t>,
            grad_u: PyReadonlyArrayDyn<'py, $t>,
        ) -> PyResult<MpcGrads<'py, $t>> {
            mpc_backward_impl(
                py, x0, q, r, g, h, v_ref, wheelbase, dt, x, u, lam, factor, active, cond, status,
                grad_x, grad_u,
            )
        }
    };
}

mpc_bindings!(mpc_solve_f32, mpc_backward_f32, f32);
mpc_bindings!(mpc_solve_f64, mpc_backward_f64, f64);

// (each op family adds its section above this line: mpc, geometry, lidar)

// ---------------------------------------------------------------------------------------------
// module
// ---------------------------------------------------------------------------------------------

/// riskmm._core: the compiled ops. Use them through `riskmm.ops`, which validates and wraps them
/// as torch functions.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(voxelize, m)?)?;
    m.add_function(wrap_pyfunction!(voxelize_batch, m)?)?;
    m.add_function(wrap_pyfunction!(pillar_point_features, m)?)?;
    m.add_function(wrap_pyfunction!(voxelize_dynamic, m)?)?;
    m.add_function(wrap_pyfunction!(voxelize_dynamic_batch, m)?)?;
    m.add_function(wrap_pyfunction!(pillar_segments, m)?)?;
    m.add_function(wrap_pyfunction!(point_features_dynamic, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    // (each op family registers its functions below this line)
    m.add_function(wrap_pyfunction!(box_iou_bev, m)?)?;
    m.add_function(wrap_pyfunction!(boxes_overlap, m)?)?;
    m.add_function(wrap_pyfunction!(nms_bev, m)?)?;
    m.add_function(wrap_pyfunction!(time_to_collision, m)?)?;
    m.add_function(wrap_pyfunction!(raycast_lidar, m)?)?;
    m.add_function(wrap_pyfunction!(mpc_solve_f32, m)?)?;
    m.add_function(wrap_pyfunction!(mpc_solve_f64, m)?)?;
    m.add_function(wrap_pyfunction!(mpc_backward_f32, m)?)?;
    m.add_function(wrap_pyfunction!(mpc_backward_f64, m)?)?;
    Ok(())
}
