//! Dynamic voxelisation (DESIGN §3 `voxelize_dynamic`): every point keeps its voxel index, no
//! padding and no caps, plus the two per-point ops the dynamic PointPillars encoder needs.
//!
//! * [`voxelize_dynamic`] / [`voxelize_dynamic_batch`]: the grid and cell rule of
//!   [`super::voxelize`] (so the same points are dropped: outside the grid, or any non-finite
//!   feature), voxels numbered in order of first appearance (spconv's order), `point_voxel[i]` the
//!   voxel of point `i` or [`NO_VOXEL`].
//! * [`pillar_segments`]: a stable counting sort of the valid points by voxel, O(N + M).
//! * [`point_features_dynamic`]: the PointPillars point features per point, bit-equal to
//!   [`super::pillar_point_features`] on the same points (same f32 arithmetic in the same order).
//!
//! The voxeliser works in the `i64` output buffer itself: a parallel pass writes each point's
//! linear cell index there (or −1) ([`point_cells`], the only pass that reads the points), then
//! the numbering pass overwrites it in place with the voxel index ([`number_cloud`],
//! [`number_batch`]); a batch numbers its clouds in parallel.
//!
//! The numbering of one cloud is one sequential pass (one table lookup a point, ~4 ns). A
//! parallel numbering was built and measured (every point `fetch_min`s its index into a shared
//! per-cell table, firsts are counted per chunk, prefix-summed and scattered: same result), and it
//! was slower on the 2-core machine the benchmarks run on, 1.7x on a 100k-point sweep and 1.7x on
//! a 1M-point cloud: it makes four random table accesses a point where the sequential pass makes
//! one. A per-chunk numbering with a merge costs about the same as the sequential pass at two
//! cores when, as here, voxels are ~15 % of the points (the merge walks every chunk's voxels).

use std::collections::HashMap;

use rayon::prelude::*;

use super::{check_points, with_dense_table, RowPtr, VoxelConfig, MIN_POINTS_PER_TASK};
use crate::error::{Error, Result};
use crate::mem::{alloc_zeroed, size_mul, try_with_capacity};

/// `point_voxel` of a point that is in no voxel (outside the grid or non-finite).
pub const NO_VOXEL: i64 = -1;

/// Result of [`voxelize_dynamic`] / [`voxelize_dynamic_batch`].
#[derive(Debug, Clone, PartialEq)]
pub struct DynamicVoxels {
    /// `[M, 3]` as (z, y, x) for one cloud, `[M, 4]` as (cloud, z, y, x) for a batch.
    pub coords: Vec<i32>,
    /// `[N]` (`[ΣN]` for a batch): the voxel of each point, or [`NO_VOXEL`].
    pub point_voxel: Vec<i64>,
    /// M.
    pub num_voxels: usize,
}

/// Pass 1 (parallel): each point's linear cell index (or −1) into `pv`.
fn write_cells(points: &[f32], num_features: usize, cfg: &VoxelConfig, pv: &mut [i64]) {
    let kernel = cfg.kernel();
    pv.par_chunks_mut(MIN_POINTS_PER_TASK)
        .zip(points.par_chunks(MIN_POINTS_PER_TASK * num_features))
        .for_each(|(d, p)| kernel.fill(p, num_features, d));
}

/// Room for the voxel list: never more voxels than points or cells.
fn cells_capacity(n: usize, cfg: &VoxelConfig) -> Result<Vec<u64>> {
    try_with_capacity((n as u64).min(cfg.num_cells()) as usize, "voxel cells")
}

/// Sequential numbering: `pv` holds cell indices (or −1) in, voxel indices (or −1) out; returns
/// the voxels' cells in order of first appearance.
fn number_sequential(pv: &mut [i64], cfg: &VoxelConfig) -> Result<Vec<u64>> {
    let mut cells = cells_capacity(pv.len(), cfg)?;
    if cfg.dense() {
        let n_cells = cfg.num_cells() as usize;
        // One extra entry, `n_cells`, for the dropped points: they look it up like any other
        // point and read −1 back, with no branch on whether the point was dropped (that branch
        // is unpredictable on a LiDAR sweep). Empty entries are −1, so the sentinel is i32::MIN
        // and the voxel read is max(entry, −1).
        with_dense_table(n_cells + 1, |table| {
            table[n_cells] = i32::MIN;
            for d in pv.iter_mut() {
                let c = *d;
                let idx = if c < 0 { n_cells } else { c as usize };
                let slot = &mut table[idx];
                if *slot == -1 {
                    // M ≤ cells ≤ 2^24 here, so the voxel index fits the i32 table.
                    *slot = cells.len() as i32;
                    cells.push(c as u64);
                }
                *d = i64::from((*slot).max(-1));
            }
            table[n_cells] = -1;
            for &c in &cells {
                table[c as usize] = -1;
            }
        })?;
    } else {
        let mut map: HashMap<u64, i64> = HashMap::new();
        for d in pv.iter_mut() {
            if *d < 0 {
                continue;
            }
            let c = *d as u64;
            *d = *map.entry(c).or_insert_with(|| {
                cells.push(c);
                cells.len() as i64 - 1
            });
        }
    }
    Ok(cells)
}

/// Each point's cell (or −1), for one cloud or several: the first of the voxeliser's two phases,
/// and the only one that reads the points. The bindings run it before releasing the GIL, in place
/// of the copy of the points other ops make (it writes 8 bytes a point, a copy would write 4·F,
/// and the points are then never needed again); [`number_cloud`] / [`number_batch`] finish.
#[derive(Debug, Clone, PartialEq)]
pub struct PointCells {
    /// `[ΣN_b]` linear cell indices (or −1), overwritten in place by the voxel indices.
    cells: Vec<i64>,
    /// `N_b` per cloud.
    sizes: Vec<usize>,
}

/// Phase 1 of [`voxelize_dynamic`] / [`voxelize_dynamic_batch`] (see [`PointCells`]): the
/// clouds are row-major `[N_b, F]`, all with the same F.
pub fn point_cells(
    clouds: &[&[f32]],
    num_features: usize,
    cfg: &VoxelConfig,
) -> Result<PointCells> {
    let mut sizes = try_with_capacity(clouds.len(), "clouds")?;
    for cloud in clouds {
        sizes.push(check_points(cloud, num_features)?);
    }
    if i32::try_from(clouds.len()).is_err() {
        return Err(Error::invalid(
            "clouds",
            format!("at most {} clouds, got {}", i32::MAX, clouds.len()),
        ));
    }
    // The clouds exist, so their total length does not overflow.
    let total: usize = sizes.iter().sum();
    let mut cells: Vec<i64> = alloc_zeroed(total, "point_voxel")?;
    let mut parts: Vec<&mut [i64]> = try_with_capacity(clouds.len(), "clouds")?;
    let mut rest: &mut [i64] = &mut cells;
    for &n in &sizes {
        let (head, tail) = rest.split_at_mut(n);
        parts.push(head);
        rest = tail;
    }
    parts
        .into_par_iter()
        .zip(clouds.par_iter())
        .for_each(|(part, cloud)| write_cells(cloud, num_features, cfg, part));
    Ok(PointCells { cells, sizes })
}

/// Phase 2 for one cloud: coords `[M, 3]` (z, y, x) and the voxel of each point.
pub fn number_cloud(pc: PointCells, cfg: &VoxelConfig) -> Result<DynamicVoxels> {
    if pc.sizes.len() != 1 {
        return Err(Error::invalid(
            "points",
            format!("expected one cloud, got {}", pc.sizes.len()),
        ));
    }
    let mut pv = pc.cells;
    let cells = number_sequential(&mut pv, cfg)?;
    let m = cells.len();
    let mut coords = try_with_capacity(size_mul(m, 3, "coords")?, "coords")?;
    coords.extend(cells.iter().flat_map(|&c| cfg.zyx_of(c)));
    Ok(DynamicVoxels {
        coords,
        point_voxel: pv,
        num_voxels: m,
    })
}

/// Phase 2 for a batch: coords `[M, 4]` (cloud, z, y, x), the voxels of cloud b after those of
/// cloud b − 1, and each point's voxel in those coords. The clouds are numbered in parallel, each
/// by one sequential pass.
pub fn number_batch(pc: PointCells, cfg: &VoxelConfig) -> Result<DynamicVoxels> {
    let PointCells { mut cells, sizes } = pc;
    let mut parts: Vec<&mut [i64]> = try_with_capacity(sizes.len(), "clouds")?;
    let mut rest: &mut [i64] = &mut cells;
    for &n in &sizes {
        let (head, tail) = rest.split_at_mut(n);
        parts.push(head);
        rest = tail;
    }
    // Voxel indices local to each cloud first.
    let voxel_cells: Vec<Vec<u64>> = parts
        .par_iter_mut()
        .map(|part| number_sequential(part, cfg))
        .collect::<Result<_>>()?;
    // Offsets: voxels of cloud b follow those of clouds 0 … b − 1.
    let mut offsets = try_with_capacity(voxel_cells.len(), "clouds")?;
    let mut m = 0usize;
    for c in &voxel_cells {
        offsets.push(m as i64);
        m += c.len();
    }
    parts
        .into_par_iter()
        .zip(offsets.par_iter())
        .filter(|(_, &off)| off > 0)
        .for_each(|(part, &off)| {
            part.par_iter_mut()
                .with_min_len(MIN_POINTS_PER_TASK)
                .for_each(|d| {
                    if *d >= 0 {
                        *d += off;
                    }
                });
        });
    // Coords, cloud by cloud in parallel, each into its own rows.
    let mut coords: Vec<i32> = alloc_zeroed(size_mul(m, 4, "coords")?, "coords")?;
    let mut rows: Vec<&mut [i32]> = try_with_capacity(voxel_cells.len(), "clouds")?;
    let mut rest: &mut [i32] = &mut coords;
    for c in &voxel_cells {
        let (head, tail) = rest.split_at_mut(4 * c.len());
        rows.push(head);
        rest = tail;
    }
    rows.into_par_iter()
        .zip(voxel_cells.par_iter())
        .enumerate()
        .for_each(|(b, (out, c))| {
            for (row, &cell) in out.chunks_exact_mut(4).zip(c) {
                let [z, y, x] = cfg.zyx_of(cell);
                row.copy_from_slice(&[b as i32, z, y, x]);
            }
        });
    Ok(DynamicVoxels {
        coords,
        point_voxel: cells,
        num_voxels: m,
    })
}

/// Voxelises one cloud of `points.len() / num_features` points (row-major `[N, F]`) without
/// padding: coords `[M, 3]` (z, y, x) and the voxel of each point (module docs).
pub fn voxelize_dynamic(
    points: &[f32],
    num_features: usize,
    cfg: &VoxelConfig,
) -> Result<DynamicVoxels> {
    number_cloud(point_cells(&[points], num_features, cfg)?, cfg)
}

/// Voxelises several clouds (each row-major `[N_b, F]`, same F) in parallel: coords `[M, 4]` as
/// (cloud, z, y, x) with the voxels of cloud b after those of cloud b − 1, and `point_voxel`
/// `[ΣN_b]` for the concatenation of the clouds, indexing into those coords.
pub fn voxelize_dynamic_batch(
    clouds: &[&[f32]],
    num_features: usize,
    cfg: &VoxelConfig,
) -> Result<DynamicVoxels> {
    number_batch(point_cells(clouds, num_features, cfg)?, cfg)
}

/// The valid points grouped by voxel: `order [N']` the indices of the points with a voxel,
/// sorted by voxel and, within a voxel, in input order (a stable sort); `counts [M]` the points
/// per voxel, so voxel v's points are `order[s_v .. s_v + counts[v]]` with `s_v` the exclusive
/// prefix sum of `counts`.
#[derive(Debug, Clone, PartialEq)]
pub struct Segments {
    pub order: Vec<i64>,
    pub counts: Vec<i64>,
}

/// Counting sort of the points by voxel, O(N + M) (see [`Segments`]). `point_voxel` entries
/// must be −1 (no voxel) or in `0 .. num_voxels`.
pub fn pillar_segments(point_voxel: &[i64], num_voxels: usize) -> Result<Segments> {
    let mut counts: Vec<i64> = alloc_zeroed(num_voxels, "counts")?;
    let m = num_voxels as u64;
    let mut valid = 0usize;
    for (i, &v) in point_voxel.iter().enumerate() {
        if v == NO_VOXEL {
            continue;
        }
        if v < 0 || v as u64 >= m {
            return Err(Error::invalid(
                "point_voxel",
                format!(
                    "point_voxel[{i}] = {v} is outside -1 ..= num_voxels - 1 = {}",
                    m as i64 - 1
                ),
            ));
        }
        counts[v as usize] += 1;
        valid += 1;
    }
    let mut next: Vec<i64> = try_with_capacity(num_voxels, "segment starts")?;
    let mut s = 0i64;
    next.extend(counts.iter().map(|&c| {
        let start = s;
        s += c;
        start
    }));
    let mut order: Vec<i64> = alloc_zeroed(valid, "order")?;
    for (i, &v) in point_voxel.iter().enumerate() {
        if v >= 0 {
            let slot = &mut next[v as usize];
            order[*slot as usize] = i as i64;
            *slot += 1;
        }
    }
    Ok(Segments { order, counts })
}

/// PointPillars point features per point (OpenPCDet `PillarVFE`, absolute xyz, no distance).
///
/// `points` `[N, F]` (F ≥ 3), `point_voxel` `[N]` from [`voxelize_dynamic`] (or the batch form),
/// `coords` `[M, C]` with `C = 3` (z, y, x) or `C = 4` (cloud, z, y, x). Returns `[N, F + 6]`:
/// the F point features, `xyz − mean(xyz of the voxel's points)`, `xyz − centre of the voxel's
/// cell`; rows of points without a voxel are zero. Equal, bit for bit, to the rows of
/// [`super::pillar_point_features`] when no voxel lost points to `max_points`.
pub fn point_features_dynamic(
    points: &[f32],
    num_features: usize,
    point_voxel: &[i64],
    coords: &[i32],
    coord_cols: usize,
    cfg: &VoxelConfig,
) -> Result<Vec<f32>> {
    let n = check_points(points, num_features)?;
    if point_voxel.len() != n {
        return Err(Error::invalid(
            "point_voxel",
            format!("has {} entries, points has {n} rows", point_voxel.len()),
        ));
    }
    if coord_cols != 3 && coord_cols != 4 {
        return Err(Error::invalid(
            "coords",
            format!("needs 3 (z, y, x) or 4 (cloud, z, y, x) columns, got {coord_cols}"),
        ));
    }
    if !coords.len().is_multiple_of(coord_cols) {
        return Err(Error::invalid(
            "coords",
            format!("{} values are not whole rows of {coord_cols}", coords.len()),
        ));
    }
    let m = coords.len() / coord_cols;
    let seg = pillar_segments(point_voxel, m)?;
    let f_out = num_features + 6;
    let mut out: Vec<f32> = alloc_zeroed(size_mul(n, f_out, "features")?, "features")?;
    if seg.order.is_empty() {
        return Ok(out);
    }
    let mut starts: Vec<usize> = try_with_capacity(m, "segment starts")?;
    let mut s = 0usize;
    starts.extend(seg.counts.iter().map(|&c| {
        let start = s;
        s += c as usize;
        start
    }));
    let [vx, vy, vz] = cfg.voxel_size;
    // Same expressions as `pillar_point_features`, so the results are bit-equal.
    let offset = [
        vx / 2.0 + cfg.pc_range[0],
        vy / 2.0 + cfg.pc_range[1],
        vz / 2.0 + cfg.pc_range[2],
    ];
    let len = out.len();
    let ptr = RowPtr(out.as_mut_ptr());
    let order = &seg.order;
    coords
        .par_chunks_exact(coord_cols)
        .zip(seg.counts.par_iter().zip(starts.par_iter()))
        .with_min_len(256)
        .for_each(|(c, (&cnt, &start))| {
            let idx = &order[start..start + cnt as usize];
            let c = &c[coord_cols - 3..];
            let centre = [
                c[2] as f32 * vx + offset[0],
                c[1] as f32 * vy + offset[1],
                c[0] as f32 * vz + offset[2],
            ];
            let mut mean = [0.0f32; 3];
            for &i in idx {
                let p = &points[i as usize * num_features..];
                for k in 0..3 {
                    mean[k] += p[k];
                }
            }
            let denom = (idx.len() as f32).max(1.0);
            for mk in &mut mean {
                *mk /= denom;
            }
            for &i in idx {
                let i = i as usize;
                let p = &points[i * num_features..(i + 1) * num_features];
                let mut row = [0.0f32; 6];
                for k in 0..3 {
                    row[k] = p[k] - mean[k];
                    row[3 + k] = p[k] - centre[k];
                }
                let start = i * f_out;
                assert!(start + f_out <= len);
                // SAFETY: row i is inside `out` (checked above) and point i is in exactly one
                // voxel's segment, so this task is the only writer of these elements.
                unsafe {
                    let dst = ptr.get().add(start);
                    std::ptr::copy_nonoverlapping(p.as_ptr(), dst, num_features);
                    std::ptr::copy_nonoverlapping(row.as_ptr(), dst.add(num_features), 6);
                }
            }
        });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::super::tests::cloud;
    use super::super::{pillar_point_features, voxelize, voxelize_batch};
    use super::*;

    /// Plain sequential reference: spconv's floor rule, first-appearance numbering with a hash
    /// map.
    fn reference(points: &[f32], f: usize, cfg: &VoxelConfig) -> (Vec<i32>, Vec<i64>) {
        let g = cfg.grid_size();
        let mut map: HashMap<[i64; 3], i64> = HashMap::new();
        let mut coords = Vec::new();
        let mut pv = Vec::new();
        for p in points.chunks_exact(f) {
            let c: [i64; 3] = std::array::from_fn(|a| {
                ((p[a] - cfg.pc_range[a]) / cfg.voxel_size[a]).floor() as i64
            });
            let inside = (0..3).all(|a| c[a] >= 0 && c[a] < g[a] as i64);
            if !inside || p.iter().any(|v| !v.is_finite()) {
                pv.push(NO_VOXEL);
                continue;
            }
            let next = map.len() as i64;
            let v = *map.entry(c).or_insert_with(|| {
                coords.extend_from_slice(&[c[2] as i32, c[1] as i32, c[0] as i32]);
                next
            });
            pv.push(v);
        }
        (coords, pv)
    }

    fn cfg() -> VoxelConfig {
        VoxelConfig::dynamic([0.5, 0.5, 4.0], [-10.0, -6.0, -3.0, 10.0, 6.0, 1.0]).unwrap()
    }

    #[test]
    fn matches_reference_small_and_large() {
        for (n, seed) in [(0usize, 1u64), (3000, 2), (200_000, 3)] {
            for f in [3usize, 4, 6] {
                let pts = cloud(n, f, seed + f as u64);
                let d = voxelize_dynamic(&pts, f, &cfg()).unwrap();
                let (coords, pv) = reference(&pts, f, &cfg());
                assert_eq!(d.coords, coords);
                assert_eq!(d.point_voxel, pv);
                assert_eq!(d.num_voxels, coords.len() / 3);
            }
        }
    }

    #[test]
    fn coords_equal_padded_voxelize() {
        let pts = cloud(5000, 4, 4);
        let d = voxelize_dynamic(&pts, 4, &cfg()).unwrap();
        let padded = VoxelConfig::new(cfg().voxel_size, cfg().pc_range, 1, 1 << 20).unwrap();
        assert_eq!(d.coords, voxelize(&pts, 4, &padded).unwrap().coords);
    }

    #[test]
    fn hash_path_matches_reference() {
        let fine =
            VoxelConfig::dynamic([0.01, 0.01, 0.01], [-10.0, -6.0, -3.0, 10.0, 6.0, 1.0]).unwrap();
        assert!(!fine.dense());
        let pts = cloud(3000, 4, 5);
        let d = voxelize_dynamic(&pts, 4, &fine).unwrap();
        let (coords, pv) = reference(&pts, 4, &fine);
        assert_eq!((d.coords, d.point_voxel), (coords, pv));
        let b = voxelize_dynamic_batch(&[&pts, &pts], 4, &fine).unwrap();
        assert_eq!(b.num_voxels, 2 * d.num_voxels);
    }

    #[test]
    fn drops_like_voxelize() {
        let pts = [
            0.1,
            0.1,
            0.0,
            1.0, //
            f32::NAN,
            0.1,
            0.0,
            1.0, //
            0.1,
            0.1,
            0.0,
            f32::INFINITY, //
            10.0,
            0.0,
            0.0,
            1.0, // x == x_max: outside
            -10.0,
            -6.0,
            -3.0,
            2.0, //
            0.2,
            0.2,
            0.5,
            1.0, // same cell as point 0
        ];
        let d = voxelize_dynamic(&pts, 4, &cfg()).unwrap();
        assert_eq!(d.point_voxel, vec![0, -1, -1, -1, 1, 0]);
        assert_eq!(d.coords, vec![0, 12, 20, 0, 0, 0]);
    }

    #[test]
    fn batch_offsets_voxels_per_cloud() {
        let clouds: Vec<Vec<f32>> = (0..5).map(|i| cloud(800 * i, 4, 20 + i as u64)).collect();
        let refs: Vec<&[f32]> = clouds.iter().map(|c| c.as_slice()).collect();
        let b = voxelize_dynamic_batch(&refs, 4, &cfg()).unwrap();
        let (mut coords, mut pv, mut m) = (Vec::new(), Vec::new(), 0i64);
        for (i, c) in clouds.iter().enumerate() {
            let d = voxelize_dynamic(c, 4, &cfg()).unwrap();
            for zyx in d.coords.chunks(3) {
                coords.push(i as i32);
                coords.extend_from_slice(zyx);
            }
            pv.extend(d.point_voxel.iter().map(|&v| if v < 0 { v } else { v + m }));
            m += d.num_voxels as i64;
        }
        assert_eq!(
            (b.coords, b.point_voxel, b.num_voxels as i64),
            (coords, pv, m)
        );
        let empty = voxelize_dynamic_batch(&[], 4, &cfg()).unwrap();
        assert_eq!(empty.num_voxels, 0);
    }

    #[test]
    fn segments_are_a_stable_sort() {
        let pv = [2i64, -1, 0, 2, 2, 0, -1, 1];
        let s = pillar_segments(&pv, 4).unwrap();
        assert_eq!(s.order, vec![2, 5, 7, 0, 3, 4]);
        assert_eq!(s.counts, vec![2, 1, 3, 0]);
        for bad in [[4i64], [-2]] {
            assert!(matches!(
                pillar_segments(&bad, 4),
                Err(Error::InvalidArgument {
                    arg: "point_voxel",
                    ..
                })
            ));
        }
    }

    #[test]
    fn point_features_equal_padded_features_bit_for_bit() {
        let c = cfg();
        for (clouds, f) in [(1usize, 4usize), (3, 5)] {
            let cl: Vec<Vec<f32>> = (0..clouds).map(|i| cloud(4000, f, 40 + i as u64)).collect();
            let refs: Vec<&[f32]> = cl.iter().map(|c| c.as_slice()).collect();
            let all: Vec<f32> = cl.concat();
            let d = voxelize_dynamic_batch(&refs, f, &c).unwrap();
            let padded_cfg = VoxelConfig::new(c.voxel_size, c.pc_range, 4000, 1 << 20).unwrap();
            let v = voxelize_batch(&refs, f, &padded_cfg).unwrap();
            assert_eq!(v.coords, d.coords);
            let pf =
                pillar_point_features(&v.voxels, &v.num_points, &v.coords, 4, 4000, f, &padded_cfg)
                    .unwrap();
            let df = point_features_dynamic(&all, f, &d.point_voxel, &d.coords, 4, &c).unwrap();
            let seg = pillar_segments(&d.point_voxel, d.num_voxels).unwrap();
            let mut pos = 0;
            for (vox, &cnt) in seg.counts.iter().enumerate() {
                for slot in 0..cnt as usize {
                    let i = seg.order[pos] as usize;
                    pos += 1;
                    let row = &pf[(vox * 4000 + slot) * (f + 6)..][..f + 6];
                    assert_eq!(&df[i * (f + 6)..(i + 1) * (f + 6)], row);
                }
            }
            for (i, &v) in d.point_voxel.iter().enumerate() {
                if v < 0 {
                    assert!(df[i * (f + 6)..(i + 1) * (f + 6)].iter().all(|&x| x == 0.0));
                }
            }
        }
    }

    #[test]
    fn bad_inputs_name_the_argument() {
        let c = cfg();
        let pts = cloud(10, 4, 1);
        assert!(matches!(
            point_features_dynamic(&pts, 4, &[0; 9], &[0, 0, 0], 3, &c),
            Err(Error::InvalidArgument {
                arg: "point_voxel",
                ..
            })
        ));
        assert!(matches!(
            point_features_dynamic(&pts, 4, &[0; 10], &[0, 0], 3, &c),
            Err(Error::InvalidArgument { arg: "coords", .. })
        ));
        assert!(matches!(
            point_features_dynamic(&pts, 4, &[1; 10], &[0, 0, 0], 3, &c),
            Err(Error::InvalidArgument {
                arg: "point_voxel",
                ..
            })
        ));
        assert!(matches!(
            voxelize_dynamic(&pts[..7], 4, &c),
            Err(Error::InvalidArgument { arg: "points", .. })
        ));
    }
}
