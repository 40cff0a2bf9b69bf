//! BEV box geometry (DESIGN §3 `box_iou_bev`, `boxes_overlap`, `time_to_collision`) and NMS:
//! thin glue over [`crate::geometry`].
//!
//! Boxes arrive as float64 `[K, 5]` rows (x, y, length, width, yaw); the Python wrapper converts
//! float32 input. Every call copies its inputs before the GIL is released.

use numpy::ndarray::{Array1, Array2, Array3};
use numpy::prelude::*;
use numpy::{
    IntoPyArray, PyArray1, PyArray3, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3,
};
use pyo3::prelude::*;

use super::pool::detached;
use super::{owned, shape_err};
use crate::error::Error;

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

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(box_iou_bev, m)?)?;
    m.add_function(wrap_pyfunction!(boxes_overlap, m)?)?;
    m.add_function(wrap_pyfunction!(nms_bev, m)?)?;
    m.add_function(wrap_pyfunction!(time_to_collision, m)?)?;
    Ok(())
}
