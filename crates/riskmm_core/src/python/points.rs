//! The training-sample builder's LiDAR stage: thin glue over [`crate::points`].

use numpy::ndarray::{Array1, Array2};
use numpy::prelude::*;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray2};
use pyo3::prelude::*;

use super::pool::pool;
use super::{row_major, shape_err};
use crate::error::Error;
use crate::points::{self, Crop, Move, POINT_COLS};

type CroppedArrays<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<i64>>);

/// What `obj` is, for an error message: its dtype and shape if it has them, else its type.
fn describe(obj: &Bound<'_, PyAny>) -> String {
    match (obj.getattr("dtype"), obj.getattr("shape")) {
        (Ok(dtype), Ok(shape)) => format!("dtype {dtype} and shape {shape}"),
        _ => match obj.get_type().name() {
            Ok(name) => format!("a {name}"),
            Err(_) => "another object".to_string(),
        },
    }
}

/// `obj` as a float64 / float32 numpy array of rank 2 with `cols` columns (and `rows` rows if
/// given), or an error naming `arg[index]`.
fn array2<'py, T: numpy::Element>(
    obj: &Bound<'py, PyAny>,
    arg: &'static str,
    index: usize,
    rows: Option<usize>,
    cols: usize,
) -> PyResult<PyReadonlyArray2<'py, T>> {
    let dtype = if std::mem::size_of::<T>() == 8 {
        "float64"
    } else {
        "float32"
    };
    let want = match rows {
        Some(r) => format!("[{r}, {cols}]"),
        None => format!("[N, {cols}]"),
    };
    let array = obj.cast::<PyArray2<T>>().map_err(|_| Error::InvalidType {
        arg,
        msg: format!(
            "{arg}[{index}]: expected a {dtype} numpy array of shape {want}, got {}",
            describe(obj)
        ),
    })?;
    let array = array
        .try_readonly()
        .map_err(|e| Error::invalid(arg, format!("{arg}[{index}]: {e}")))?;
    let shape = array.shape();
    if shape[1] != cols || rows.is_some_and(|r| shape[0] != r) {
        return Err(Error::invalid(
            arg,
            format!("{arg}[{index}]: expected shape {want}, got {shape:?}"),
        )
        .into());
    }
    Ok(array)
}

/// move_and_crop(clouds: list of [N_b, 4] f32, moves: list of [4, 4] f64 | None,
///   cloud_ids: list of int, lo: (x, y, z), hi: (x, y, z))
///   -> (points [K, 4] f32, point_cloud [K] i64)
///
/// Each cloud moved by its matrix (rounded to f32; None: unchanged), cropped to
/// `lo <= x, y, z <= hi` with a finite intensity, the kept points concatenated in order with the
/// id of their cloud (see `crate::points`).
#[pyfunction]
fn move_and_crop<'py>(
    py: Python<'py>,
    clouds: Vec<Bound<'py, PyAny>>,
    moves: Vec<Option<Bound<'py, PyAny>>>,
    cloud_ids: Vec<i64>,
    lo: [f32; 3],
    hi: [f32; 3],
) -> PyResult<CroppedArrays<'py>> {
    let arrays = clouds
        .iter()
        .enumerate()
        .map(|(b, c)| array2::<f32>(c, "clouds", b, None, POINT_COLS))
        .collect::<PyResult<Vec<_>>>()?;
    let mut mvs: Vec<Option<Move>> = Vec::with_capacity(moves.len());
    for (b, m) in moves.iter().enumerate() {
        mvs.push(match m {
            None => None,
            Some(m) => {
                let a = array2::<f64>(m, "moves", b, Some(4), 4)?;
                let mut matrix = [0.0f64; 16];
                // In logical (row-major) order, whatever the memory layout.
                for (d, &v) in matrix.iter_mut().zip(a.as_array().iter()) {
                    *d = v;
                }
                Some(Move::from_matrix(&matrix))
            }
        });
    }
    let crop = Crop { lo, hi };
    // The points are read in place, with the GIL held (as the dynamic voxeliser's first pass,
    // `voxel::dynamic_cells`): the op reads each point twice and writes it once, and a copy made
    // to release the GIL (the other ops' rule, `super`) doubled the sample builder's LiDAR stage
    // (fresh pages for every cloud), measured 28 ms a sample against 15.5 ms. Clouds that are
    // not C-contiguous are copied first, in row-major order (`super::row_major`).
    let data: Vec<_> = arrays.iter().map(row_major).collect();
    let slices: Vec<&[f32]> = data.iter().map(|d| d.as_ref()).collect();
    let out = pool(py)?.install(|| points::move_and_crop(&slices, &mvs, &cloud_ids, &crop))?;
    let k = out.len();
    let pts =
        Array2::from_shape_vec((k, POINT_COLS), out.points).map_err(|e| shape_err("points", e))?;
    Ok((
        pts.into_pyarray(py),
        Array1::from_vec(out.point_cloud).into_pyarray(py),
    ))
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(move_and_crop, m)?)
}
