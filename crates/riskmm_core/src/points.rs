//! The LiDAR stage of the training-sample builder (`riskmm.data.V2XSampleDataset._lidar`): a
//! sample's clouds, each optionally moved by a rigid transform, cropped to the voxel grid and
//! concatenated with the cloud index of every point, in one call.
//!
//! Semantics, bit for bit those of the numpy code it replaced (kept as the reference in
//! `tests/test_points_op.py`), all arithmetic in `f32`:
//! * a move is a row-major 4×4 `f64` matrix rounded entry-wise to `f32` (numpy's
//!   `astype(np.float32)`: round to nearest, ties to even), rotation `r` and offset `o`;
//! * a moved coordinate is `((r[i][0]·x + r[i][1]·y) + r[i][2]·z) + o[i]`, each product and sum
//!   rounded on its own (no fused multiply-add: Rust never contracts `a * b + c`, and nothing here
//!   calls `mul_add`); intensity is kept as it is; a cloud without a move keeps its raw values;
//! * a point is kept iff its intensity is finite and `lo[a] ≤ c[a] ≤ hi[a]` for each moved
//!   coordinate `c` (NaN compares false, so a non-finite coordinate is dropped);
//! * the kept points keep their order, cloud after cloud; `point_cloud[j]` is the id given to
//!   the cloud of point `j`.
//!
//! Two parallel passes over chunks of the clouds: one counts the points each chunk keeps, the
//! other (after a prefix sum of the counts) recomputes the moved coordinates and writes the kept
//! points straight into their place in the output, which is allocated once, uninitialised, for
//! exactly the kept points. A chunk that keeps everything is written without the tests.
//!
//! Measured on the sample builder (a sample: ~20 clouds, ~600k points, 98 % kept; 2 cores):
//! ~3 ms a call, against ~12.8 ms for the numpy code. The output's fresh pages dominate (14 MB a
//! sample; page faults cost several µs each on the benchmark VM): two threads take them in
//! parallel, and huge pages are asked for. A single sequential pass (each point read once,
//! no count) was 2.3 ms where the process reuses freed memory but 5.3 ms with fresh pages, so
//! the two passes stay.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::mem::{try_with_capacity, try_with_capacity_huge};

/// Values per point: x, y, z, intensity.
pub const POINT_COLS: usize = 4;

/// Points per rayon task (128 KiB of input).
const CHUNK_POINTS: usize = 8192;

/// A rigid move in `f32`: `p' = r·p + o` (see the module docs for the exact arithmetic).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Move {
    /// Rotation rows.
    pub r: [[f32; 3]; 3],
    /// Offset.
    pub o: [f32; 3],
}

impl Move {
    /// From a row-major 4×4 `f64` matrix (the last row is ignored), each entry rounded to `f32`.
    pub fn from_matrix(m: &[f64; 16]) -> Self {
        let f = |i: usize, j: usize| m[4 * i + j] as f32;
        Move {
            r: [0, 1, 2].map(|i| [f(i, 0), f(i, 1), f(i, 2)]),
            o: [f(0, 3), f(1, 3), f(2, 3)],
        }
    }

    #[inline(always)]
    fn apply(&self, x: f32, y: f32, z: f32) -> [f32; 3] {
        let row = |r: &[f32; 3], o: f32| ((r[0] * x + r[1] * y) + r[2] * z) + o;
        [
            row(&self.r[0], self.o[0]),
            row(&self.r[1], self.o[1]),
            row(&self.r[2], self.o[2]),
        ]
    }
}

/// The crop box, bounds included.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crop {
    pub lo: [f32; 3],
    pub hi: [f32; 3],
}

impl Crop {
    /// Branch-free (`&` on bools).
    #[inline(always)]
    fn keeps(&self, c: [f32; 3], intensity: f32) -> bool {
        intensity.is_finite()
            & (c[0] >= self.lo[0])
            & (c[0] <= self.hi[0])
            & (c[1] >= self.lo[1])
            & (c[1] <= self.hi[1])
            & (c[2] >= self.lo[2])
            & (c[2] <= self.hi[2])
    }
}

/// Result of [`move_and_crop`].
#[derive(Debug, Clone, PartialEq)]
pub struct Cropped {
    /// `[K, 4]` row-major: the kept points.
    pub points: Vec<f32>,
    /// `[K]`: the id of each kept point's cloud.
    pub point_cloud: Vec<i64>,
}

impl Cropped {
    /// K, the kept points.
    pub fn len(&self) -> usize {
        self.point_cloud.len()
    }

    pub fn is_empty(&self) -> bool {
        self.point_cloud.is_empty()
    }
}

/// One rayon task: up to [`CHUNK_POINTS`] consecutive points of one cloud.
#[derive(Clone, Copy)]
struct Chunk<'a> {
    points: &'a [f32],
    mv: Option<&'a Move>,
    id: i64,
}

/// The coordinates a kernel tests and writes: the raw ones ([`Raw`]) or moved ones ([`Move`]);
/// a type parameter, so that each kernel is compiled once for each (no branch per point).
trait Coords: Sync {
    fn xyz(&self, p: &[f32; 4]) -> [f32; 3];
}

/// No move.
struct Raw;

impl Coords for Raw {
    #[inline(always)]
    fn xyz(&self, p: &[f32; 4]) -> [f32; 3] {
        [p[0], p[1], p[2]]
    }
}

impl Coords for Move {
    #[inline(always)]
    fn xyz(&self, p: &[f32; 4]) -> [f32; 3] {
        self.apply(p[0], p[1], p[2])
    }
}

#[inline(always)]
fn point(p: &[f32]) -> &[f32; 4] {
    // Callers pass `chunks_exact(4)` items: the conversion cannot fail, and is compiled away.
    p.try_into().unwrap_or(&[f32::NAN; 4])
}

/// How many points of `points` (`[n, 4]`) `crop` keeps.
fn count<C: Coords>(points: &[f32], c: &C, crop: &Crop) -> usize {
    points
        .chunks_exact(POINT_COLS)
        .map(|p| {
            let p = point(p);
            usize::from(crop.keeps(c.xyz(p), p[3]))
        })
        .sum()
}

/// Writes the points of `points` that `crop` keeps into `out`, which has room for exactly those
/// ([`count`]).
fn write<C: Coords>(points: &[f32], c: &C, crop: &Crop, out: &mut [MaybeUninit<f32>]) {
    let all = out.len() == points.len();
    let mut dest = out.chunks_exact_mut(POINT_COLS);
    if all {
        // Everything is kept.
        for (d, p) in (&mut dest).zip(points.chunks_exact(POINT_COLS)) {
            let p = point(p);
            let [x, y, z] = c.xyz(p);
            for (d, v) in d.iter_mut().zip([x, y, z, p[3]]) {
                d.write(v);
            }
        }
        return;
    }
    for p in points.chunks_exact(POINT_COLS) {
        let p = point(p);
        let [x, y, z] = c.xyz(p);
        if crop.keeps([x, y, z], p[3]) {
            let Some(d) = dest.next() else { return };
            for (d, v) in d.iter_mut().zip([x, y, z, p[3]]) {
                d.write(v);
            }
        }
    }
    // `out` holds exactly the kept points, so nothing is left; were it otherwise, it is still
    // fully initialised.
    for d in dest {
        d.fill(MaybeUninit::new(0.0));
    }
}

impl Chunk<'_> {
    fn count(&self, crop: &Crop) -> usize {
        match self.mv {
            Some(m) => count(self.points, m, crop),
            None => count(self.points, &Raw, crop),
        }
    }

    fn write(&self, crop: &Crop, out: &mut [MaybeUninit<f32>]) {
        match self.mv {
            Some(m) => write(self.points, m, crop, out),
            None => write(self.points, &Raw, crop, out),
        }
    }
}

/// Moves each cloud `clouds[b]` (row-major `[N_b, 4]`: x, y, z, intensity) by `moves[b]` (none:
/// unchanged), keeps the points inside `crop` with a finite intensity, and concatenates them,
/// each with `cloud_ids[b]` (module docs).
pub fn move_and_crop(
    clouds: &[&[f32]],
    moves: &[Option<Move>],
    cloud_ids: &[i64],
    crop: &Crop,
) -> Result<Cropped> {
    if moves.len() != clouds.len() {
        return Err(Error::invalid(
            "moves",
            format!(
                "expected one per cloud ({}), got {}",
                clouds.len(),
                moves.len()
            ),
        ));
    }
    if cloud_ids.len() != clouds.len() {
        return Err(Error::invalid(
            "cloud_ids",
            format!(
                "expected one per cloud ({}), got {}",
                clouds.len(),
                cloud_ids.len()
            ),
        ));
    }
    if let Some((b, c)) = clouds
        .iter()
        .enumerate()
        .find(|(_, c)| !c.len().is_multiple_of(POINT_COLS))
    {
        return Err(Error::invalid(
            "clouds",
            format!(
                "clouds[{b}]: buffer of {} values is not a whole number of 4-value points",
                c.len()
            ),
        ));
    }
    let n_chunks: usize = clouds
        .iter()
        .map(|c| c.len().div_ceil(CHUNK_POINTS * POINT_COLS))
        .sum();
    let mut chunks: Vec<Chunk<'_>> = try_with_capacity(n_chunks, "cloud chunks")?;
    for ((cloud, mv), &id) in clouds.iter().zip(moves).zip(cloud_ids) {
        chunks.extend(cloud.chunks(CHUNK_POINTS * POINT_COLS).map(|points| Chunk {
            points,
            mv: mv.as_ref(),
            id,
        }));
    }
    let counts: Vec<usize> = chunks.par_iter().map(|c| c.count(crop)).collect();
    let total: usize = counts.iter().sum();
    // Kept points never outnumber the input points, which exist: no overflow.
    let mut points: Vec<f32> = try_with_capacity_huge(total * POINT_COLS, "points")?;
    let mut point_cloud: Vec<i64> = try_with_capacity_huge(total, "point_cloud")?;
    {
        let mut parts = try_with_capacity(chunks.len(), "cloud chunks")?;
        let mut rest_p = &mut points.spare_capacity_mut()[..total * POINT_COLS];
        let mut rest_c = &mut point_cloud.spare_capacity_mut()[..total];
        for &k in &counts {
            let (p, tail_p) = rest_p.split_at_mut(k * POINT_COLS);
            let (c, tail_c) = rest_c.split_at_mut(k);
            parts.push((p, c));
            (rest_p, rest_c) = (tail_p, tail_c);
        }
        parts
            .into_par_iter()
            .zip(chunks.par_iter())
            .for_each(|((p, c), chunk)| {
                chunk.write(crop, p);
                c.fill(MaybeUninit::new(chunk.id));
            });
    }
    // SAFETY: the parts cover the first `total · 4` (`total`) slots of the buffers exactly, and
    // every slot of every part was written above (`write` initialises all of its part).
    unsafe {
        points.set_len(total * POINT_COLS);
        point_cloud.set_len(total);
    }
    Ok(Cropped {
        points,
        point_cloud,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const CROP: Crop = Crop {
        lo: [-1.0, -2.0, -3.0],
        hi: [1.0, 2.0, 3.0],
    };

    /// The obvious sequential loop.
    fn reference(clouds: &[&[f32]], moves: &[Option<Move>], ids: &[i64], crop: &Crop) -> Cropped {
        let (mut points, mut point_cloud) = (Vec::new(), Vec::new());
        for ((cloud, mv), &id) in clouds.iter().zip(moves).zip(ids) {
            for p in cloud.chunks_exact(4) {
                let c = match mv {
                    Some(m) => {
                        let mut c = [0.0f32; 3];
                        for (i, ci) in c.iter_mut().enumerate() {
                            let a = m.r[i][0] * p[0];
                            let b = m.r[i][1] * p[1];
                            let s = a + b;
                            let d = m.r[i][2] * p[2];
                            *ci = (s + d) + m.o[i];
                        }
                        c
                    }
                    None => [p[0], p[1], p[2]],
                };
                let inside = (0..3).all(|a| crop.lo[a] <= c[a] && c[a] <= crop.hi[a]);
                if p[3].is_finite() && inside {
                    points.extend_from_slice(&[c[0], c[1], c[2], p[3]]);
                    point_cloud.push(id);
                }
            }
        }
        Cropped {
            points,
            point_cloud,
        }
    }

    /// A deterministic pseudo-random cloud in [-1.5, 1.5]³ (scaled per axis), with NaN / inf
    /// sprinkled in.
    fn cloud(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 3.0 - 1.5
        };
        let mut v: Vec<f32> = (0..4 * n)
            .map(|i| next() * [1.0, 2.0, 3.0, 1.0][i % 4])
            .collect();
        for (i, x) in v.iter_mut().enumerate() {
            match i % 97 {
                5 => *x = f32::NAN,
                11 => *x = f32::INFINITY,
                13 => *x = f32::NEG_INFINITY,
                _ => {}
            }
        }
        v
    }

    fn rot_z(yaw: f64, t: [f64; 3]) -> Move {
        let (s, c) = yaw.sin_cos();
        Move::from_matrix(&[
            c, -s, 0.0, t[0], s, c, 0.0, t[1], 0.0, 0.0, 1.0, t[2], 0.0, 0.0, 0.0, 1.0,
        ])
    }

    fn same(a: &Cropped, b: &Cropped) {
        assert_eq!(a.point_cloud, b.point_cloud);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.points), bits(&b.points));
    }

    #[test]
    fn matches_the_sequential_loop() {
        // Sizes around the chunk size, an empty cloud, moved and unmoved clouds.
        let sizes = [
            0,
            1,
            100,
            CHUNK_POINTS - 1,
            CHUNK_POINTS,
            2 * CHUNK_POINTS + 7,
            3000,
        ];
        let owned: Vec<Vec<f32>> = sizes
            .iter()
            .enumerate()
            .map(|(i, &n)| cloud(n, i as u64))
            .collect();
        let clouds: Vec<&[f32]> = owned.iter().map(|c| c.as_slice()).collect();
        let moves: Vec<Option<Move>> = (0..sizes.len())
            .map(|i| (i % 2 == 1).then(|| rot_z(0.3 * i as f64, [0.1, -0.2, 0.05 * i as f64])))
            .collect();
        let ids: Vec<i64> = (0..sizes.len() as i64).map(|i| 3 * i + 1).collect();
        let got = move_and_crop(&clouds, &moves, &ids, &CROP).unwrap();
        let want = reference(&clouds, &moves, &ids, &CROP);
        assert!(!want.is_empty() && want.len() < sizes.iter().sum::<usize>());
        same(&got, &want);
        assert_eq!(got.points.len(), 4 * got.len());
    }

    #[test]
    fn everything_kept_is_a_copy_or_a_plain_move() {
        let c: Vec<f32> = (0..4 * 20000).map(|i| (i % 7) as f32 * 0.1).collect();
        let wide = Crop {
            lo: [-10.0; 3],
            hi: [10.0; 3],
        };
        let mv = [None, Some(rot_z(1.0, [0.5, 0.5, 0.5]))];
        let clouds = [c.as_slice(), c.as_slice()];
        let got = move_and_crop(&clouds, &mv, &[0, 1], &wide).unwrap();
        same(&got, &reference(&clouds, &mv, &[0, 1], &wide));
        assert_eq!(&got.points[..c.len()], c.as_slice());
        assert_eq!(got.len(), 40000);
    }

    #[test]
    fn empty_input_and_nothing_kept() {
        let got = move_and_crop(&[], &[], &[], &CROP).unwrap();
        assert!(got.is_empty() && got.points.is_empty());
        let c = cloud(500, 9);
        let far = [Some(rot_z(0.0, [100.0, 0.0, 0.0]))];
        let got = move_and_crop(&[c.as_slice()], &far, &[4], &CROP).unwrap();
        assert!(got.is_empty());
    }

    #[test]
    fn the_move_is_rounded_to_f32_entry_wise() {
        let m = Move::from_matrix(&[
            0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 9.0, 9.0, 9.0, 9.0,
        ]);
        assert_eq!(m.r[1], [0.5f32, 0.6f32, 0.7f32]);
        assert_eq!(m.o, [0.4f32, 0.8f32, 1.2f32]);
        // No fused multiply-add: the sum is rounded after each step.
        let [x, _, _] = m.apply(1.0e-3, 3.0, -7.0);
        let want = ((0.1f32 * 1.0e-3f32 + 0.2f32 * 3.0f32) + 0.3f32 * -7.0f32) + 0.4f32;
        assert_eq!(x.to_bits(), want.to_bits());
    }

    #[test]
    fn bad_arguments_are_errors() {
        let c = cloud(10, 1);
        let clouds = [c.as_slice()];
        let e = move_and_crop(&clouds, &[], &[0], &CROP).unwrap_err();
        assert!(
            matches!(e, Error::InvalidArgument { arg: "moves", .. }),
            "{e}"
        );
        let e = move_and_crop(&clouds, &[None], &[], &CROP).unwrap_err();
        assert!(
            matches!(
                e,
                Error::InvalidArgument {
                    arg: "cloud_ids",
                    ..
                }
            ),
            "{e}"
        );
        let e = move_and_crop(&[&c[..7]], &[None], &[0], &CROP).unwrap_err();
        assert!(e.to_string().contains("clouds[0]"), "{e}");
    }
}
