//! Pillar / voxel assignment of LiDAR points, with exactly the semantics of spconv 2.x's CPU
//! `PointToVoxel` on finite points, plus the PointPillars point features.
//!
//! Semantics (DESIGN §3 `voxelize`), all arithmetic in `f32` as spconv does it:
//! * grid size per axis `g = round((max − min) / size)` (half away from zero);
//! * a point's cell per axis `c = floor((p − min) / size)`; the point is dropped unless
//!   `0 ≤ c < g` on all three axes;
//! * voxels are numbered in order of first appearance; once `max_voxels` exist, points of new
//!   cells are dropped;
//! * inside a voxel, points keep their input order, and only the first `max_points` are kept;
//! * coordinates are `(z, y, x)`; unused point rows are zero.
//!
//! A point with any non-finite feature is dropped (spconv's result there is undefined; dropping
//! keeps NaN out of the network).
//!
//! The work is done in three passes: a parallel pass that computes every point's linear cell
//! index, one ordered pass that numbers voxels and slots (the only inherently sequential part; it
//! touches one integer table per point), and a parallel scatter of the point rows into the
//! `[M, P, F]` output, which is allocated for the `M` voxels found and never for `max_voxels`.
//!
//! The dynamic (unpadded) voxelisation of DESIGN §3 `voxelize_dynamic`, and the per-point ops on
//! its output, live in [`dynamic`].

pub mod dynamic;

use std::cell::RefCell;
use std::collections::HashMap;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::mem::{alloc_zeroed, size_mul, try_with_capacity};

/// Sentinel for "this point is dropped" in the per-point index buffer.
pub(crate) const DROPPED: u64 = u64::MAX;
/// Grids with at most this many cells use a dense per-thread lookup table (4 bytes a cell);
/// larger ones fall back to a hash map.
const DENSE_TABLE_MAX_CELLS: u64 = 1 << 24;
/// Largest grid (cells in all) accepted: linear cell indices must fit an `i64` (the dynamic
/// voxeliser keeps them in its `i64` output buffer between its passes).
const MAX_CELLS: u64 = 1 << 62;
/// Minimum points per rayon task in the per-point passes.
pub(crate) const MIN_POINTS_PER_TASK: usize = 8192;

/// The voxel grid and capacity limits. Build it with [`VoxelConfig::new`], which validates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelConfig {
    /// Voxel size (x, y, z) in metres.
    pub voxel_size: [f32; 3],
    /// Point-cloud range (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
    pub pc_range: [f32; 6],
    /// Points kept per voxel.
    pub max_points: usize,
    /// Voxels kept per cloud.
    pub max_voxels: usize,
    grid: [u64; 3],
    kernel: CellKernel,
}

/// The cell of a point, computed without branches: linear index `(z·gy + y)·gx + x`, or −1
/// for a dropped point (outside the grid, or a non-finite feature: NaN fails the range tests,
/// ±inf lands outside).
///
/// Per axis `q = (p − min) / size` in f32, as spconv; `floor(q) >= 0` iff `q >= 0`, `floor(q) < g`
/// iff `q < g` (g an integer), and for `q >= 0` truncation is floor: spconv's cells without calling
/// `floorf` (a libm call on baseline x86-64). All three axes are computed and the result selected
/// at the end, so clouds where many points fall outside the grid cost no mispredictions; `q` is
/// clamped into `[0, g − 1]` before the integer conversion, so the index of a dropped point is
/// garbage but never overflows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct CellKernel {
    lo: [f32; 3],
    size: [f32; 3],
    /// `g` as f32.
    g: [f32; 3],
    /// The largest f32 ≤ `g − 1`.
    g_last: [f32; 3],
    /// `[1, gx, gx·gy]`.
    stride: [i64; 3],
    /// `[1, gx, gx·gy]` as f32, used when the grid has at most 2^24 cells (then every cell
    /// index is exact in f32, and the index is a float dot product instead of 64-bit integer
    /// multiplies, which baseline x86-64 vectorises badly).
    stride_f: Option<[f32; 3]>,
}

impl CellKernel {
    fn new(voxel_size: [f32; 3], pc_range: [f32; 6], grid: [u64; 3]) -> Self {
        let last = |g: u64| {
            let m = (g - 1) as f32;
            // (g − 1) as f32 may round up (g > 2^24): step down to stay inside the grid.
            if m as u64 > g - 1 {
                f32::from_bits(m.to_bits() - 1)
            } else {
                m
            }
        };
        CellKernel {
            lo: [pc_range[0], pc_range[1], pc_range[2]],
            size: voxel_size,
            g: grid.map(|g| g as f32),
            g_last: grid.map(last),
            stride: [1, grid[0] as i64, (grid[0] * grid[1]) as i64],
            stride_f: (grid[0] * grid[1] * grid[2] <= 1 << 24)
                .then(|| [1.0, grid[0] as f32, (grid[0] * grid[1]) as f32]),
        }
    }

    /// [`Self::cell`] for grids of at most 2^24 cells (`stride_f`), same result.
    #[inline(always)]
    #[allow(clippy::needless_range_loop)] // one axis indexes five arrays
    fn cell_small(&self, p: &[f32], stride_f: &[f32; 3]) -> i64 {
        let mut inside = p[3..].iter().fold(true, |ok, v| ok & v.is_finite());
        let mut lin = 0.0f32;
        for a in 0..3 {
            let q = (p[a] - self.lo[a]) / self.size[a];
            inside &= (q >= 0.0) & (q < self.g[a]);
            let qc = if q > 0.0 { q } else { 0.0 };
            let qc = if qc < self.g_last[a] {
                qc
            } else {
                self.g_last[a]
            };
            // SAFETY: qc is finite and in [0, g − 1] ⊂ [0, 2^24], representable as i32.
            let c = unsafe { qc.to_int_unchecked::<i32>() } as f32;
            // Integers below 2^24: exact.
            lin += c * stride_f[a];
        }
        // SAFETY: lin is an integer in [0, 2^24).
        let lin = unsafe { lin.to_int_unchecked::<i32>() };
        if inside {
            i64::from(lin)
        } else {
            -1
        }
    }

    /// The cell of the point `p` (`p.len()` ≥ 3).
    #[inline(always)]
    #[allow(clippy::needless_range_loop)] // one axis indexes five arrays
    pub(crate) fn cell(&self, p: &[f32]) -> i64 {
        let mut inside = p[3..].iter().fold(true, |ok, v| ok & v.is_finite());
        let mut lin = 0i64;
        for a in 0..3 {
            let q = (p[a] - self.lo[a]) / self.size[a];
            inside &= (q >= 0.0) & (q < self.g[a]);
            // max / min written as selects (maxss / minss); NaN goes to 0.
            let qc = if q > 0.0 { q } else { 0.0 };
            let qc = if qc < self.g_last[a] {
                qc
            } else {
                self.g_last[a]
            };
            // SAFETY: qc is finite and in [0, g − 1] ⊂ [0, 1e9], so it is representable as i32.
            let c = unsafe { qc.to_int_unchecked::<i32>() };
            lin += i64::from(c) * self.stride[a];
        }
        if inside {
            lin
        } else {
            -1
        }
    }

    /// Cells of the rows of `points` (`[N, f]` row-major) into `out` (`[N]`), serially.
    pub(crate) fn fill(&self, points: &[f32], f: usize, out: &mut [i64]) {
        // With F known at compile time the row has a fixed length: no bounds checks, and the
        // finiteness test of the extra features is unrolled.
        match f {
            3 => self.fill_fixed::<3>(points, out),
            4 => self.fill_fixed::<4>(points, out),
            5 => self.fill_fixed::<5>(points, out),
            _ => {
                for (d, p) in out.iter_mut().zip(points.chunks_exact(f)) {
                    *d = self.cell(p);
                }
            }
        }
    }

    fn fill_fixed<const F: usize>(&self, points: &[f32], out: &mut [i64]) {
        match &self.stride_f {
            Some(sf) => {
                for (d, p) in out.iter_mut().zip(points.chunks_exact(F)) {
                    *d = self.cell_small(p, sf);
                }
            }
            None => {
                for (d, p) in out.iter_mut().zip(points.chunks_exact(F)) {
                    *d = self.cell(p);
                }
            }
        }
    }
}

impl VoxelConfig {
    /// Validates the arguments and derives the grid size (`round((max − min) / size)` per axis).
    pub fn new(
        voxel_size: [f32; 3],
        pc_range: [f32; 6],
        max_points: usize,
        max_voxels: usize,
    ) -> Result<Self> {
        let grid = grid_of(voxel_size, pc_range)?;
        if max_points < 1 {
            return Err(Error::invalid("max_points", "must be at least 1"));
        }
        if max_voxels < 1 {
            return Err(Error::invalid("max_voxels", "must be at least 1"));
        }
        Ok(Self {
            voxel_size,
            pc_range,
            max_points,
            max_voxels,
            grid,
            kernel: CellKernel::new(voxel_size, pc_range, grid),
        })
    }

    /// The grid alone, without caps (every in-grid point is kept, any number of voxels): the
    /// configuration of the dynamic voxeliser and of the point-feature ops.
    pub fn dynamic(voxel_size: [f32; 3], pc_range: [f32; 6]) -> Result<Self> {
        let grid = grid_of(voxel_size, pc_range)?;
        Ok(Self {
            voxel_size,
            pc_range,
            max_points: usize::MAX,
            max_voxels: usize::MAX,
            grid,
            kernel: CellKernel::new(voxel_size, pc_range, grid),
        })
    }

    /// Grid size (x, y, z) in cells.
    pub fn grid_size(&self) -> [u64; 3] {
        self.grid
    }

    /// Cells in the grid (≤ 2^62, checked by the constructors).
    pub(crate) fn num_cells(&self) -> u64 {
        self.grid[0] * self.grid[1] * self.grid[2]
    }

    /// Whether the grid is small enough for the dense per-thread cell table.
    pub(crate) fn dense(&self) -> bool {
        self.num_cells() <= DENSE_TABLE_MAX_CELLS
    }

    /// Linear cell index `(z·gy + y)·gx + x` of one point as `i64`, or −1 for a dropped point
    /// (see [`CellKernel`]).
    #[inline(always)]
    pub(crate) fn cell_index(&self, p: &[f32]) -> i64 {
        self.kernel.cell(p)
    }

    /// The per-point cell computation, with the grid's constants laid out for it.
    pub(crate) fn kernel(&self) -> &CellKernel {
        &self.kernel
    }

    /// `(z, y, x)` of a linear cell index.
    #[inline(always)]
    pub(crate) fn zyx_of(&self, lin: u64) -> [i32; 3] {
        if self.num_cells() <= u64::from(u32::MAX) {
            // 32-bit divisions are several times cheaper than 64-bit ones on x86-64, and the
            // dense grids (the common case) all fit.
            let (lin, gx, gy) = (lin as u32, self.grid[0] as u32, self.grid[1] as u32);
            let (yz, x) = (lin / gx, lin % gx);
            return [(yz / gy) as i32, (yz % gy) as i32, x as i32];
        }
        let x = lin % self.grid[0];
        let yz = lin / self.grid[0];
        let y = yz % self.grid[1];
        let z = yz / self.grid[1];
        [z as i32, y as i32, x as i32]
    }
}

/// Validates the grid arguments and derives the grid size per axis; the product of the three is
/// checked too (a huge grid is a `ValueError`, never an overflow).
fn grid_of(voxel_size: [f32; 3], pc_range: [f32; 6]) -> Result<[u64; 3]> {
    if voxel_size.iter().any(|s| !s.is_finite() || *s <= 0.0) {
        return Err(Error::invalid(
            "voxel_size",
            format!("every voxel size must be finite and > 0, got {voxel_size:?}"),
        ));
    }
    if pc_range.iter().any(|r| !r.is_finite()) {
        return Err(Error::invalid(
            "pc_range",
            format!("the range must be finite, got {pc_range:?}"),
        ));
    }
    for axis in 0..3 {
        if pc_range[axis + 3] <= pc_range[axis] {
            return Err(Error::invalid(
                "pc_range",
                format!(
                    "max must exceed min on every axis (x_min, y_min, z_min, x_max, y_max, z_max), got {pc_range:?}"
                ),
            ));
        }
    }
    let mut grid = [0u64; 3];
    for axis in 0..3 {
        let g = ((pc_range[axis + 3] - pc_range[axis]) / voxel_size[axis]).round();
        if !(1.0..=1.0e9).contains(&g) {
            return Err(Error::invalid(
                "voxel_size",
                format!(
                    "the grid along axis {axis} would have {g} cells; it needs between 1 and 1e9"
                ),
            ));
        }
        grid[axis] = g as u64;
    }
    let cells = grid[0]
        .checked_mul(grid[1])
        .and_then(|c| c.checked_mul(grid[2]))
        .filter(|&c| c <= MAX_CELLS);
    if cells.is_none() {
        return Err(Error::invalid(
            "voxel_size",
            format!("the grid {grid:?} (x, y, z) has more than 2^62 cells"),
        ));
    }
    Ok(grid)
}

/// Result of voxelising one cloud (or a batch): row-major buffers.
#[derive(Debug, Clone, PartialEq)]
pub struct Voxels {
    /// `[M, max_points, F]` point rows, unused rows zero.
    pub voxels: Vec<f32>,
    /// `[M, 3]` as (z, y, x) for one cloud, `[M, 4]` as (batch, z, y, x) for a batch.
    pub coords: Vec<i32>,
    /// `[M]` points kept per voxel (1 ..= max_points).
    pub num_points: Vec<i32>,
    /// M.
    pub num_voxels: usize,
    /// F.
    pub num_features: usize,
    /// P (the config's `max_points`).
    pub max_points: usize,
}

/// What the ordered pass found for one cloud: per point its destination row (or `DROPPED`),
/// per voxel its linear cell and point count.
struct Assignment {
    dest: Vec<u64>,
    cells: Vec<u64>,
    counts: Vec<i32>,
}

thread_local! {
    /// Dense cell → voxel table, all −1 between calls (only touched cells are reset).
    static DENSE_TABLE: RefCell<Vec<i32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` with this thread's dense cell table, at least `cells` long and all −1; `f` must
/// leave every entry it set back at −1. No rayon call may happen inside `f` (a work-stealing
/// worker could otherwise re-enter the borrow).
pub(crate) fn with_dense_table<R>(cells: usize, f: impl FnOnce(&mut [i32]) -> R) -> Result<R> {
    DENSE_TABLE.with(|t| {
        let mut table = t.borrow_mut();
        if table.len() < cells {
            let extra = cells - table.len();
            table.try_reserve_exact(extra).map_err(|_| {
                Error::OutOfMemory(format!("cannot allocate a cell table of {cells} entries"))
            })?;
            table.resize(cells, -1);
        }
        Ok(f(&mut table[..cells]))
    })
}

pub(crate) fn check_points(points: &[f32], num_features: usize) -> Result<usize> {
    if num_features < 3 {
        return Err(Error::invalid(
            "points",
            format!("needs at least 3 features (x, y, z) per point, got {num_features}"),
        ));
    }
    if !points.len().is_multiple_of(num_features) {
        return Err(Error::invalid(
            "points",
            format!(
                "buffer of {} values is not a whole number of {num_features}-feature points",
                points.len()
            ),
        ));
    }
    Ok(points.len() / num_features)
}

/// Cell → voxel lookup used by the ordered pass.
trait CellTable {
    fn get(&self, cell: u64) -> Option<usize>;
    fn insert(&mut self, cell: u64, voxel: usize);
}

struct DenseTable<'a>(&'a mut [i32]);

impl CellTable for DenseTable<'_> {
    #[inline(always)]
    fn get(&self, cell: u64) -> Option<usize> {
        let v = self.0[cell as usize];
        (v >= 0).then_some(v as usize)
    }
    #[inline(always)]
    fn insert(&mut self, cell: u64, voxel: usize) {
        self.0[cell as usize] = voxel as i32;
    }
}

impl CellTable for HashMap<u64, usize> {
    fn get(&self, cell: u64) -> Option<usize> {
        HashMap::get(self, &cell).copied()
    }
    fn insert(&mut self, cell: u64, voxel: usize) {
        HashMap::insert(self, cell, voxel);
    }
}

/// The ordered pass: first-appearance voxel numbering and per-voxel slots.
fn place(
    dest: &mut [u64],
    cells: &mut Vec<u64>,
    counts: &mut Vec<i32>,
    cfg: &VoxelConfig,
    table: &mut impl CellTable,
) {
    // num_points is int32, so no voxel holds more than i32::MAX points whatever max_points says.
    let p_max = cfg.max_points.min(i32::MAX as usize) as u64;
    let stride = cfg.max_points as u64;
    for d in dest.iter_mut() {
        if *d == DROPPED {
            continue;
        }
        let v = match table.get(*d) {
            Some(v) => v,
            None if cells.len() < cfg.max_voxels => {
                let v = cells.len();
                table.insert(*d, v);
                cells.push(*d);
                counts.push(0);
                v
            }
            None => {
                *d = DROPPED;
                continue;
            }
        };
        let n = counts[v] as u64;
        if n < p_max {
            counts[v] += 1;
            // Wraps only when M·P overflows, and then the M·P·F output is refused (OutOfMemory)
            // before `dest` is used.
            *d = (v as u64).wrapping_mul(stride).wrapping_add(n);
        } else {
            *d = DROPPED;
        }
    }
}

/// Pass 1 (parallel) and pass 2 (ordered) for one cloud.
fn assign(points: &[f32], num_features: usize, cfg: &VoxelConfig) -> Result<Assignment> {
    // Pass 1: linear cell per point, in parallel.
    let mut dest: Vec<u64> = try_with_capacity(points.len() / num_features, "point cells")?;
    points
        .par_chunks_exact(num_features)
        .with_min_len(MIN_POINTS_PER_TASK)
        .map(|p| match cfg.cell_index(p) {
            c if c >= 0 => c as u64,
            _ => DROPPED,
        })
        .collect_into_vec(&mut dest);

    // Pass 2: number voxels in order of first appearance and give each point its slot. `dest`
    // is overwritten in place: cell index in, destination row (voxel · P + slot) out. The
    // per-voxel lists grow with the voxels found (at most min(N, max_voxels, cells)).
    let cap = dest.len().min(cfg.max_voxels) as u64;
    let cap = cap.min(cfg.num_cells()) as usize;
    let mut cells: Vec<u64> = try_with_capacity(cap, "voxel cells")?;
    let mut counts: Vec<i32> = try_with_capacity(cap, "voxel counts")?;
    if cfg.dense() {
        with_dense_table(cfg.num_cells() as usize, |table| {
            let mut dense = DenseTable(table);
            place(&mut dest, &mut cells, &mut counts, cfg, &mut dense);
            for &c in &cells {
                dense.0[c as usize] = -1;
            }
        })?;
    } else {
        let mut map: HashMap<u64, usize> = HashMap::new();
        place(&mut dest, &mut cells, &mut counts, cfg, &mut map);
    }
    Ok(Assignment {
        dest,
        cells,
        counts,
    })
}

/// A raw output pointer shared by the parallel scatter. Every point has a distinct destination
/// row (pass 2 hands out each (voxel, slot) once), so concurrent writes never overlap.
#[derive(Clone, Copy)]
pub(crate) struct RowPtr(pub(crate) *mut f32);
unsafe impl Send for RowPtr {}
unsafe impl Sync for RowPtr {}

impl RowPtr {
    /// Through a method, so closures capture the `Sync` wrapper rather than the raw pointer.
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// Pass 3 (parallel): copy point rows to their destinations in `out` (`[M, P, F]`, zeroed).
fn scatter(points: &[f32], num_features: usize, dest: &[u64], out: &mut [f32]) {
    let len = out.len();
    let ptr = RowPtr(out.as_mut_ptr());
    points
        .par_chunks_exact(num_features)
        .zip(dest.par_iter())
        .with_min_len(MIN_POINTS_PER_TASK)
        .for_each(|(p, &d)| {
            if d == DROPPED {
                return;
            }
            let start = d as usize * num_features;
            assert!(start + num_features <= len);
            // SAFETY: `start..start + F` is inside `out` (checked above) and no other point has
            // the same destination row, so this is the only writer of these elements.
            unsafe {
                std::ptr::copy_nonoverlapping(p.as_ptr(), ptr.get().add(start), num_features);
            }
        });
}

/// Voxelises one cloud of `points.len() / num_features` points, row-major `[N, F]`.
pub fn voxelize(points: &[f32], num_features: usize, cfg: &VoxelConfig) -> Result<Voxels> {
    check_points(points, num_features)?;
    // The padded output's row size must exist before anything is computed: a huge max_points
    // is an OutOfMemory error, not an overflow.
    let row = size_mul(cfg.max_points, num_features, "voxels")?;
    let a = assign(points, num_features, cfg)?;
    let m = a.cells.len();
    let mut voxels = alloc_zeroed(size_mul(m, row, "voxels")?, "voxels")?;
    scatter(points, num_features, &a.dest, &mut voxels);
    let coords = a.cells.iter().flat_map(|&c| cfg.zyx_of(c)).collect();
    Ok(Voxels {
        voxels,
        coords,
        num_points: a.counts,
        num_voxels: m,
        num_features,
        max_points: cfg.max_points,
    })
}

/// Voxelises several clouds (each row-major `[N_b, F]`, same F) in parallel; coords are
/// `(batch, z, y, x)` and voxels of cloud b follow those of cloud b − 1.
pub fn voxelize_batch(clouds: &[&[f32]], num_features: usize, cfg: &VoxelConfig) -> Result<Voxels> {
    for cloud in clouds {
        check_points(cloud, num_features)?;
    }
    let row = size_mul(cfg.max_points, num_features, "voxels")?;
    let assignments: Vec<Assignment> = clouds
        .par_iter()
        .map(|c| assign(c, num_features, cfg))
        .collect::<Result<_>>()?;
    let m_total: usize = assignments.iter().map(|a| a.cells.len()).sum();
    let mut voxels = alloc_zeroed(size_mul(m_total, row, "voxels")?, "voxels")?;

    // Hand each cloud its own disjoint slice of the output, then scatter all clouds at once.
    let mut parts: Vec<&mut [f32]> = Vec::with_capacity(clouds.len());
    let mut rest: &mut [f32] = &mut voxels;
    for a in &assignments {
        let (head, tail) = rest.split_at_mut(a.cells.len() * row);
        parts.push(head);
        rest = tail;
    }
    parts
        .into_par_iter()
        .zip(clouds.par_iter().zip(assignments.par_iter()))
        .for_each(|(out, (cloud, a))| scatter(cloud, num_features, &a.dest, out));

    let mut coords = try_with_capacity(size_mul(m_total, 4, "coords")?, "coords")?;
    let mut num_points = try_with_capacity(m_total, "num_points")?;
    for (b, a) in assignments.iter().enumerate() {
        for &c in &a.cells {
            coords.push(b as i32);
            coords.extend_from_slice(&cfg.zyx_of(c));
        }
        num_points.extend_from_slice(&a.counts);
    }
    Ok(Voxels {
        voxels,
        coords,
        num_points,
        num_voxels: m_total,
        num_features,
        max_points: cfg.max_points,
    })
}

/// PointPillars point features (OpenPCDet `PillarVFE`, absolute xyz, no distance channel).
///
/// `voxels` is `[M, P, F]`, `num_points` `[M]`, `coords` `[M, C]` with `C = 3` (z, y, x) or
/// `C = 4` (batch, z, y, x). Returns `[M, P, F + 6]`: the F point features, then
/// `xyz − mean(xyz of the voxel's points)`, then `xyz − centre of the voxel's cell`; padded rows
/// are zero. With F = 4 these are the 10 channels `[x, y, z, r, x−x̄, y−ȳ, z−z̄, x−x_c, y−y_c, z−z_c]`.
pub fn pillar_point_features(
    voxels: &[f32],
    num_points: &[i32],
    coords: &[i32],
    coord_cols: usize,
    max_points: usize,
    num_features: usize,
    cfg: &VoxelConfig,
) -> Result<Vec<f32>> {
    let m = num_points.len();
    if num_features < 3 {
        return Err(Error::invalid(
            "voxels",
            "needs at least 3 features (x, y, z)",
        ));
    }
    let row_in = size_mul(max_points, num_features, "voxels")?;
    if Some(voxels.len()) != m.checked_mul(row_in) {
        return Err(Error::invalid(
            "voxels",
            format!(
                "has {} values, expected M·P·F = {m}·{max_points}·{num_features}",
                voxels.len()
            ),
        ));
    }
    if coord_cols != 3 && coord_cols != 4 {
        return Err(Error::invalid(
            "coords",
            format!("needs 3 (z, y, x) or 4 (batch, z, y, x) columns, got {coord_cols}"),
        ));
    }
    if Some(coords.len()) != m.checked_mul(coord_cols) {
        return Err(Error::invalid(
            "coords",
            format!("has {} rows, expected M = {m}", coords.len() / coord_cols),
        ));
    }
    if let Some(bad) = num_points
        .iter()
        .find(|&&n| n < 0 || n as usize > max_points)
    {
        return Err(Error::invalid(
            "num_points",
            format!("{bad} is outside 0 ..= max_points = {max_points}"),
        ));
    }
    let f_out = num_features + 6;
    let row_out = size_mul(max_points, f_out, "pillar features")?;
    let mut out = alloc_zeroed(size_mul(m, row_out, "pillar features")?, "pillar features")?;
    let [vx, vy, vz] = cfg.voxel_size;
    let offset = [
        vx / 2.0 + cfg.pc_range[0],
        vy / 2.0 + cfg.pc_range[1],
        vz / 2.0 + cfg.pc_range[2],
    ];
    if out.is_empty() {
        // M = 0 or P = 0 (chunks of length 0 do not exist).
        return Ok(out);
    }
    out.par_chunks_mut(row_out)
        .zip(voxels.par_chunks(row_in))
        .zip(num_points.par_iter().zip(coords.par_chunks(coord_cols)))
        .for_each(|((o, v), (&n, c))| {
            let n = n as usize;
            let c = &c[coord_cols - 3..];
            // Cell centre: (z, y, x) coords scaled back to metres.
            let centre = [
                c[2] as f32 * vx + offset[0],
                c[1] as f32 * vy + offset[1],
                c[0] as f32 * vz + offset[2],
            ];
            let mut mean = [0.0f32; 3];
            for p in v.chunks_exact(num_features).take(n) {
                for k in 0..3 {
                    mean[k] += p[k];
                }
            }
            let denom = (n as f32).max(1.0);
            for mk in &mut mean {
                *mk /= denom;
            }
            for (orow, p) in o
                .chunks_exact_mut(f_out)
                .zip(v.chunks_exact(num_features))
                .take(n)
            {
                orow[..num_features].copy_from_slice(p);
                for k in 0..3 {
                    orow[num_features + k] = p[k] - mean[k];
                    orow[num_features + 3 + k] = p[k] - centre[k];
                }
            }
        });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Plain sequential reference of the same semantics (spconv's loop, written out).
    fn reference(points: &[f32], f: usize, cfg: &VoxelConfig) -> Voxels {
        let g = cfg.grid_size();
        let mut map: HashMap<[i64; 3], usize> = HashMap::new();
        let mut coords: Vec<[i32; 3]> = Vec::new();
        let mut rows: Vec<Vec<Vec<f32>>> = Vec::new();
        for p in points.chunks_exact(f) {
            if p.iter().any(|v| !v.is_finite()) {
                continue;
            }
            let mut c = [0i64; 3];
            let mut ok = true;
            for a in 0..3 {
                let x = ((p[a] - cfg.pc_range[a]) / cfg.voxel_size[a]).floor() as i64;
                if x < 0 || x >= g[a] as i64 {
                    ok = false;
                }
                c[a] = x;
            }
            if !ok {
                continue;
            }
            let v = match map.get(&c) {
                Some(&v) => v,
                None => {
                    if coords.len() >= cfg.max_voxels {
                        continue;
                    }
                    map.insert(c, coords.len());
                    coords.push([c[2] as i32, c[1] as i32, c[0] as i32]);
                    rows.push(Vec::new());
                    coords.len() - 1
                }
            };
            if rows[v].len() < cfg.max_points {
                rows[v].push(p.to_vec());
            }
        }
        let m = coords.len();
        let mut voxels = vec![0.0; m * cfg.max_points * f];
        for (v, r) in rows.iter().enumerate() {
            for (s, p) in r.iter().enumerate() {
                let o = (v * cfg.max_points + s) * f;
                voxels[o..o + f].copy_from_slice(p);
            }
        }
        Voxels {
            voxels,
            coords: coords.concat(),
            num_points: rows.iter().map(|r| r.len() as i32).collect(),
            num_voxels: m,
            num_features: f,
            max_points: cfg.max_points,
        }
    }

    /// Small deterministic generator (xorshift) so the tests need no extra crate (also used by
    /// the dynamic voxeliser's tests).
    pub(super) fn cloud(n: usize, f: usize, seed: u64) -> Vec<f32> {
        let mut s = seed | 1;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f32 / (1u64 << 53) as f32
        };
        (0..n * f)
            .map(|i| match i % f {
                0 => next() * 24.0 - 12.0,
                1 => next() * 16.0 - 8.0,
                2 => next() * 5.0 - 3.5,
                _ => next(),
            })
            .collect()
    }

    fn cfg(max_points: usize, max_voxels: usize) -> VoxelConfig {
        VoxelConfig::new(
            [0.5, 0.5, 4.0],
            [-10.0, -6.0, -3.0, 10.0, 6.0, 1.0],
            max_points,
            max_voxels,
        )
        .unwrap()
    }

    #[test]
    fn grid_size_rounds() {
        let c = VoxelConfig::new(
            [0.16, 0.16, 4.0],
            [-70.4, -40.0, -3.0, 70.4, 40.0, 1.0],
            32,
            1,
        )
        .unwrap();
        assert_eq!(c.grid_size(), [880, 500, 1]);
    }

    #[test]
    fn matches_reference_on_random_clouds() {
        for (seed, (mp, mv)) in [(1u64, (32, 32000)), (2, (2, 50)), (3, (1, 1)), (4, (5, 7))] {
            for f in 3..=6 {
                let pts = cloud(3000, f, seed * 7 + f as u64);
                let c = cfg(mp, mv);
                assert_eq!(voxelize(&pts, f, &c).unwrap(), reference(&pts, f, &c));
            }
        }
    }

    #[test]
    fn drops_non_finite_and_out_of_range_points() {
        let pts = vec![
            0.1,
            0.1,
            0.0,
            1.0, //
            f32::NAN,
            0.1,
            0.0,
            1.0, //
            0.1,
            f32::INFINITY,
            0.0,
            1.0, //
            0.1,
            0.1,
            0.0,
            f32::NAN, //
            10.0,
            0.0,
            0.0,
            1.0, // x == x_max → cell 40 == grid → dropped
            -10.0,
            -6.0,
            -3.0,
            2.0, // exactly on the lower bounds → kept in cell 0
        ];
        let v = voxelize(&pts, 4, &cfg(4, 10)).unwrap();
        assert_eq!(v.num_voxels, 2);
        assert_eq!(v.coords, vec![0, 12, 20, 0, 0, 0]);
        assert_eq!(v.num_points, vec![1, 1]);
    }

    #[test]
    fn empty_cloud_gives_no_voxels() {
        let v = voxelize(&[], 4, &cfg(4, 10)).unwrap();
        assert_eq!((v.num_voxels, v.voxels.len(), v.coords.len()), (0, 0, 0));
    }

    #[test]
    fn batch_equals_clouds_one_by_one() {
        let clouds: Vec<Vec<f32>> = (0..5)
            .map(|i| cloud(1000 + 300 * i, 4, 11 + i as u64))
            .collect();
        let refs: Vec<&[f32]> = clouds.iter().map(|c| c.as_slice()).collect();
        let c = cfg(8, 400);
        let b = voxelize_batch(&refs, 4, &c).unwrap();
        let mut voxels = Vec::new();
        let mut coords = Vec::new();
        let mut num = Vec::new();
        for (i, cl) in clouds.iter().enumerate() {
            let v = voxelize(cl, 4, &c).unwrap();
            voxels.extend(v.voxels);
            for zyx in v.coords.chunks(3) {
                coords.push(i as i32);
                coords.extend_from_slice(zyx);
            }
            num.extend(v.num_points);
        }
        assert_eq!((b.voxels, b.coords, b.num_points), (voxels, coords, num));
    }

    #[test]
    fn hash_map_path_matches_dense_path() {
        // 0.01 m voxels in 3D: 2000·1200·400 cells, past the dense-table limit.
        let fine = VoxelConfig::new(
            [0.01, 0.01, 0.01],
            [-10.0, -6.0, -3.0, 10.0, 6.0, 1.0],
            3,
            900,
        )
        .unwrap();
        assert!(fine.num_cells() > DENSE_TABLE_MAX_CELLS);
        let pts = cloud(2000, 4, 5);
        assert_eq!(voxelize(&pts, 4, &fine).unwrap(), reference(&pts, 4, &fine));
    }

    #[test]
    fn impossible_sizes_are_errors_not_panics() {
        let pts = cloud(100, 4, 1);
        for mp in [usize::MAX, 1 << 62, 1 << 40] {
            let c = cfg(mp, 10);
            assert!(matches!(voxelize(&pts, 4, &c), Err(Error::OutOfMemory(_))));
            assert!(matches!(
                voxelize_batch(&[&pts, &pts], 4, &c),
                Err(Error::OutOfMemory(_))
            ));
        }
        // 1e9 cells per axis is allowed, 1e27 in all is not.
        assert!(matches!(
            VoxelConfig::new([1e-3; 3], [0.0, 0.0, 0.0, 1e6, 1e6, 1e6], 1, 1),
            Err(Error::InvalidArgument {
                arg: "voxel_size",
                ..
            })
        ));
        // voxels [1, P = 0, 4] (numpy allows it) must not reach a zero-length chunk.
        let f = pillar_point_features(&[], &[0], &[0, 0, 0], 3, 0, 4, &cfg(1, 1)).unwrap();
        assert!(f.is_empty());
    }

    #[test]
    fn rejects_bad_config() {
        let r = [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0];
        assert!(matches!(
            VoxelConfig::new([0.0, 1.0, 1.0], r, 1, 1),
            Err(Error::InvalidArgument {
                arg: "voxel_size",
                ..
            })
        ));
        assert!(matches!(
            VoxelConfig::new([1.0; 3], [1.0, -1.0, -1.0, -1.0, 1.0, 1.0], 1, 1),
            Err(Error::InvalidArgument {
                arg: "pc_range",
                ..
            })
        ));
        assert!(matches!(
            VoxelConfig::new([1.0; 3], r, 0, 1),
            Err(Error::InvalidArgument {
                arg: "max_points",
                ..
            })
        ));
        assert!(matches!(
            VoxelConfig::new([1.0; 3], r, 1, 0),
            Err(Error::InvalidArgument {
                arg: "max_voxels",
                ..
            })
        ));
        assert!(matches!(
            voxelize(&[1.0; 5], 4, &cfg(1, 1)),
            Err(Error::InvalidArgument { arg: "points", .. })
        ));
    }

    #[test]
    fn pillar_features_by_hand() {
        let c = cfg(3, 10);
        // Two points in cell (x 20, y 12): centre (0.25, 0.25, -1.0).
        let pts = [0.1, 0.2, 0.0, 0.5, 0.3, 0.4, -1.0, 0.7];
        let v = voxelize(&pts, 4, &c).unwrap();
        let feats =
            pillar_point_features(&v.voxels, &v.num_points, &v.coords, 3, 3, 4, &c).unwrap();
        let expect = [
            0.1, 0.2, 0.0, 0.5, -0.1, -0.1, 0.5, -0.15, -0.05, 1.0, //
            0.3, 0.4, -1.0, 0.7, 0.1, 0.1, -0.5, 0.05, 0.15, 0.0, //
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ];
        for (a, b) in feats.iter().zip(expect.iter()) {
            assert!((a - b).abs() < 1e-6, "{feats:?}");
        }
    }
}
