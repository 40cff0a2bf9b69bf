//! Ray-cast LiDAR for the synthetic V2X scenes: a spinning multi-beam sensor against oriented 3-D
//! boxes (vehicles, pedestrians, buildings) and a flat ground plane, so that occlusion is physical.
//!
//! Frames and units: metres and radians. The sensor pose is a row-major 4×4 sensor-to-world
//! matrix (rotation must be orthonormal; roll and pitch are allowed). Boxes and the ground plane are
//! in the world frame; returned points are in the SENSOR frame (x forward, y left, z up).
//!
//! Rays: beam `b` (elevation `e_b`, radians, positive up) and azimuth column `j`
//! (`a_j = 2π j / num_azimuths`, counter-clockwise from the sensor's x axis) give the sensor-frame
//! direction `(cos e cos a, cos e sin a, sin e)`. Each ray returns its nearest hit with range in
//! `[min_range, max_range]` (ranges measured from the sensor origin, before noise); rays without one
//! return nothing. Points come out ordered by beam, then azimuth (ring order).
//!
//! A box that contains the sensor origin is ignored (a sensor inside a box, e.g. on its own
//! vehicle, sees out of it). Boxes are upright: `[x, y, z_centre, length, width, height, yaw]`,
//! length along the box's heading `yaw` (counter-clockwise about world z).
//!
//! Range noise: the measured range is `r + σ·n`, `n ~ N(0, 1)` drawn from a counter-based
//! generator keyed on `(seed, ray index)`, so results do not depend on the thread schedule.
//! Intensity: `reflectivity × |cos θ|`, θ the angle between the ray and the hit surface's normal,
//! clamped to `[0, 1]`; per box reflectivity, one value for the ground.
//!
//! Culling: each box is reduced to a bounding circle in the sensor's horizontal plane; boxes out of
//! range are dropped and the others are listed in the world-azimuth bins their circle spans, so a
//! ray tests only the boxes of its bin (exact: a ray can only hit a box whose circle its
//! horizontal direction crosses).

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::mem::{try_filled, try_with_capacity};

/// Columns of a box row: x, y, z_centre, length, width, height, yaw.
pub const BOX_COLS: usize = 7;
/// Hit index of a ground return (box hits give the box's row).
pub const GROUND: i32 = -1;

const N_BINS: usize = 1024;
const TWO_PI: f64 = std::f64::consts::TAU;

/// Sensor and scene settings of one scan.
#[derive(Debug, Clone)]
pub struct LidarConfig {
    /// Beam elevations in radians, each in (-π/2, π/2).
    pub beam_elevations: Vec<f64>,
    /// Azimuth columns per revolution (≥ 1).
    pub num_azimuths: usize,
    /// Farthest range returned, metres (> 0).
    pub max_range: f64,
    /// Nearest range returned, metres (≥ 0, < max_range).
    pub min_range: f64,
    /// World z of the ground plane; `None` = no ground.
    pub ground_z: Option<f64>,
    /// Reflectivity of the ground, in [0, 1].
    pub ground_reflectivity: f64,
    /// Standard deviation of the range noise, metres (≥ 0).
    pub range_noise: f64,
    /// Seed of the range noise.
    pub seed: u64,
}

impl LidarConfig {
    /// Checks every field; errors name the Python argument.
    pub fn validate(&self) -> Result<()> {
        if self.beam_elevations.is_empty() {
            return Err(Error::invalid("beam_elevations", "needs at least one beam"));
        }
        let half_pi = std::f64::consts::FRAC_PI_2;
        if let Some(e) = self
            .beam_elevations
            .iter()
            .find(|e| !e.is_finite() || e.abs() >= half_pi)
        {
            return Err(Error::invalid(
                "beam_elevations",
                format!("every elevation must be finite and in (-pi/2, pi/2) radians, got {e}"),
            ));
        }
        if self.num_azimuths == 0 {
            return Err(Error::invalid("num_azimuths", "must be at least 1"));
        }
        if !(self.max_range.is_finite() && self.max_range > 0.0) {
            return Err(Error::invalid(
                "max_range",
                format!("must be finite and > 0, got {}", self.max_range),
            ));
        }
        if !(self.min_range.is_finite() && self.min_range >= 0.0 && self.min_range < self.max_range)
        {
            return Err(Error::invalid(
                "min_range",
                format!(
                    "must be finite, >= 0 and < max_range = {}, got {}",
                    self.max_range, self.min_range
                ),
            ));
        }
        if let Some(z) = self.ground_z {
            if !z.is_finite() {
                return Err(Error::invalid(
                    "ground_z",
                    format!("must be finite, got {z}"),
                ));
            }
        }
        if !(self.ground_reflectivity.is_finite()
            && (0.0..=1.0).contains(&self.ground_reflectivity))
        {
            return Err(Error::invalid(
                "ground_reflectivity",
                format!("must be in [0, 1], got {}", self.ground_reflectivity),
            ));
        }
        if !(self.range_noise.is_finite() && self.range_noise >= 0.0) {
            return Err(Error::invalid(
                "range_noise",
                format!("must be finite and >= 0, got {}", self.range_noise),
            ));
        }
        Ok(())
    }

    /// Rays per scan (saturating: an absurd count fails the allocation, not the multiply).
    pub fn num_rays(&self) -> usize {
        self.beam_elevations.len().saturating_mul(self.num_azimuths)
    }
}

/// One scan: `points` is `[N, 4]` row-major (x, y, z, intensity) in the sensor frame, `hit_index`
/// `[N]` the box row each point hit ([`GROUND`] for the ground).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scan {
    pub points: Vec<f32>,
    pub hit_index: Vec<i32>,
}

impl Scan {
    pub fn len(&self) -> usize {
        self.hit_index.len()
    }
    pub fn is_empty(&self) -> bool {
        self.hit_index.is_empty()
    }
}

/// An upright box prepared for slab tests: centre, heading cos/sin, half sizes.
#[derive(Debug, Clone, Copy)]
struct PreparedBox {
    c: [f64; 3],
    cos: f64,
    sin: f64,
    half: [f64; 3],
}

/// The sensor pose split into rotation (row-major) and origin, validated.
#[derive(Debug, Clone, Copy)]
struct Pose {
    r: [[f64; 3]; 3],
    o: [f64; 3],
}

fn parse_pose(m: &[f64; 16]) -> Result<Pose> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(Error::non_finite("sensor_to_world", "contains NaN or inf"));
    }
    let bottom = [m[12], m[13], m[14], m[15]];
    if bottom != [0.0, 0.0, 0.0, 1.0] {
        return Err(Error::invalid(
            "sensor_to_world",
            format!("last row must be [0, 0, 0, 1], got {bottom:?}"),
        ));
    }
    let r = [[m[0], m[1], m[2]], [m[4], m[5], m[6]], [m[8], m[9], m[10]]];
    // R^T R = I within a tolerance loose enough for float32 poses.
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > 1e-4 {
                return Err(Error::invalid(
                    "sensor_to_world",
                    "the 3x3 rotation block is not orthonormal",
                ));
            }
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    if det < 0.0 {
        return Err(Error::invalid(
            "sensor_to_world",
            "the rotation block is a reflection (det < 0)",
        ));
    }
    Ok(Pose {
        r,
        o: [m[3], m[7], m[11]],
    })
}

fn prepare_boxes(
    boxes: &[f32],
    reflectivity: Option<&[f32]>,
) -> Result<(Vec<PreparedBox>, Vec<f64>)> {
    if !boxes.len().is_multiple_of(BOX_COLS) {
        return Err(Error::invalid(
            "boxes",
            format!("expected shape [K, 7], got {} values", boxes.len()),
        ));
    }
    let k = boxes.len() / BOX_COLS;
    let mut out = Vec::with_capacity(k);
    for (i, b) in boxes.chunks_exact(BOX_COLS).enumerate() {
        if b.iter().any(|v| !v.is_finite()) {
            return Err(Error::non_finite(
                "boxes",
                format!("row {i} contains NaN or inf"),
            ));
        }
        if b[3] <= 0.0 || b[4] <= 0.0 || b[5] <= 0.0 {
            return Err(Error::invalid(
                "boxes",
                format!(
                    "row {i}: length, width and height must be > 0, got {:?}",
                    &b[3..6]
                ),
            ));
        }
        let yaw = f64::from(b[6]);
        out.push(PreparedBox {
            c: [f64::from(b[0]), f64::from(b[1]), f64::from(b[2])],
            cos: yaw.cos(),
            sin: yaw.sin(),
            half: [
                0.5 * f64::from(b[3]),
                0.5 * f64::from(b[4]),
                0.5 * f64::from(b[5]),
            ],
        });
    }
    let refl = match reflectivity {
        None => vec![0.6; k],
        Some(r) => {
            if r.len() != k {
                return Err(Error::invalid(
                    "reflectivity",
                    format!("expected {k} values (one per box), got {}", r.len()),
                ));
            }
            if let Some(v) = r
                .iter()
                .find(|v| !(v.is_finite() && (0.0..=1.0).contains(*v)))
            {
                return Err(Error::invalid(
                    "reflectivity",
                    format!("every value must be in [0, 1], got {v}"),
                ));
            }
            r.iter().map(|&v| f64::from(v)).collect()
        }
    };
    Ok((out, refl))
}

/// Ray/box slab test in the box frame. Returns `(t, normal axis, sign)` of the entry point for
/// `t > 0`, or `None` (no hit, or the origin is inside the box).
#[inline]
fn slab(o: [f64; 3], d: [f64; 3], b: &PreparedBox) -> Option<(f64, usize, f64)> {
    // World → box frame: translate by -c, rotate by -yaw about z.
    let px = o[0] - b.c[0];
    let py = o[1] - b.c[1];
    let lo = [
        b.cos * px + b.sin * py,
        -b.sin * px + b.cos * py,
        o[2] - b.c[2],
    ];
    let ld = [
        b.cos * d[0] + b.sin * d[1],
        -b.sin * d[0] + b.cos * d[1],
        d[2],
    ];
    let mut t_enter = f64::NEG_INFINITY;
    let mut t_exit = f64::INFINITY;
    let mut axis = 0usize;
    let mut sign = 0.0;
    for a in 0..3 {
        if ld[a].abs() < 1e-12 {
            if lo[a].abs() > b.half[a] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / ld[a];
        let t0 = (-b.half[a] - lo[a]) * inv;
        let t1 = (b.half[a] - lo[a]) * inv;
        let (near, far, s) = if t0 < t1 {
            (t0, t1, -1.0)
        } else {
            (t1, t0, 1.0)
        };
        if near > t_enter {
            t_enter = near;
            axis = a;
            sign = s;
        }
        t_exit = t_exit.min(far);
        if t_enter > t_exit {
            return None;
        }
    }
    if t_enter <= 0.0 {
        return None; // behind the sensor, or the sensor is inside the box
    }
    Some((t_enter, axis, sign))
}

/// splitmix64: a counter-based generator, so noise is a pure function of (seed, ray).
#[inline]
fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A standard normal sample for ray `i` (Box–Muller on two uniforms in (0, 1]).
#[inline]
fn normal(seed: u64, i: u64) -> f64 {
    let k = splitmix(seed ^ splitmix(i));
    let u1 = ((splitmix(k) >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
    let u2 = (splitmix(k ^ 0xD1B5_4A32_D192_ED03) >> 11) as f64 / (1u64 << 53) as f64;
    (-2.0 * u1.ln()).sqrt() * (TWO_PI * u2).cos()
}

#[inline]
fn bin_of(dx: f64, dy: f64) -> usize {
    let a = dy.atan2(dx) + std::f64::consts::PI; // [0, 2π]
    ((a / TWO_PI * N_BINS as f64) as usize).min(N_BINS - 1)
}

/// Lists, per world-azimuth bin, the boxes a ray of that bin may hit (CSR: `starts`, `items`),
/// each list sorted by the box's nearest possible range so a ray stops at the first box that
/// cannot beat its current hit. Boxes whose bounding circle contains the sensor's horizontal
/// position go in every bin. Also returns each box's nearest possible range.
fn bin_boxes(
    pose: &Pose,
    boxes: &[PreparedBox],
    max_range: f64,
) -> (Vec<usize>, Vec<u32>, Vec<f64>) {
    let mut lists: Vec<Vec<u32>> = vec![Vec::new(); N_BINS];
    let mut near = vec![f64::INFINITY; boxes.len()];
    let bin_w = TWO_PI / N_BINS as f64;
    for (k, b) in boxes.iter().enumerate() {
        let dx = b.c[0] - pose.o[0];
        let dy = b.c[1] - pose.o[1];
        let dz = b.c[2] - pose.o[2];
        let r_xy = (b.half[0] * b.half[0] + b.half[1] * b.half[1]).sqrt();
        let r3 = (r_xy * r_xy + b.half[2] * b.half[2]).sqrt();
        let d_xy = (dx * dx + dy * dy).sqrt();
        near[k] = ((d_xy * d_xy + dz * dz).sqrt() - r3).max(0.0);
        if near[k] > max_range {
            continue;
        }
        // A small margin keeps rays that graze the circle from slipping between bins.
        if d_xy <= r_xy * 1.000_001 + 1e-9 {
            lists.iter_mut().for_each(|l| l.push(k as u32));
            continue;
        }
        let centre = dy.atan2(dx) + std::f64::consts::PI;
        let half = (r_xy / d_xy).min(1.0).asin() + 1e-9;
        let first = ((centre - half) / bin_w).floor() as i64 - 1;
        let last = ((centre + half) / bin_w).floor() as i64 + 1;
        let n = N_BINS as i64;
        let count = (last - first + 1).min(n);
        for off in 0..count {
            let bin = (first + off).rem_euclid(n) as usize;
            lists[bin].push(k as u32);
        }
    }
    let mut starts = Vec::with_capacity(N_BINS + 1);
    let mut items = Vec::new();
    starts.push(0);
    for l in &mut lists {
        l.sort_by(|&a, &b| {
            near[a as usize]
                .total_cmp(&near[b as usize])
                .then(a.cmp(&b))
        });
        items.extend_from_slice(l);
        starts.push(items.len());
    }
    (starts, items, near)
}

/// One ray's result: the point in the sensor frame (x, y, z, intensity) and what it hit;
/// `k == NO_HIT` for a ray without a return.
#[derive(Clone, Copy)]
struct Hit {
    p: [f32; 4],
    k: i32,
}

const NO_HIT: i32 = i32::MIN;
const MISS: Hit = Hit {
    p: [0.0; 4],
    k: NO_HIT,
};

/// A vector of `n` copies of `v`, or [`Error::OutOfMemory`] (an absurd ray count must not abort).
fn filled<T: Clone>(n: usize, v: T) -> Result<Vec<T>> {
    try_filled(n, v, "raycast_lidar rays")
}

/// Casts one scan. `sensor_to_world` is row-major 4×4; `boxes` is `[K, 7]` row-major (see the
/// module docs); `reflectivity` is `[K]` in [0, 1] (default 0.6 for every box).
pub fn raycast(
    sensor_to_world: &[f64; 16],
    cfg: &LidarConfig,
    boxes: &[f32],
    reflectivity: Option<&[f32]>,
) -> Result<Scan> {
    cfg.validate()?;
    let pose = parse_pose(sensor_to_world)?;
    let (boxes, refl) = prepare_boxes(boxes, reflectivity)?;
    let n_az = cfg.num_azimuths;
    let n_rays = cfg.num_rays();
    let (starts, items, near) = bin_boxes(&pose, &boxes, cfg.max_range);

    // Sensor-frame directions are shared by all beams of a column up to the elevation factor.
    let mut az = filled(n_az, (0.0, 0.0))?;
    for (j, v) in az.iter_mut().enumerate() {
        let a = TWO_PI * j as f64 / n_az as f64;
        *v = (a.cos(), a.sin());
    }
    let r = pose.r;
    // A level sensor (no roll / pitch) maps a column to one world azimuth for every beam.
    let level = r[2][0].abs() < 1e-12 && r[2][1].abs() < 1e-12;
    let mut col_bin = filled(if level { n_az } else { 0 }, 0usize)?;
    for (b, &(c, s)) in col_bin.iter_mut().zip(&az) {
        *b = bin_of(r[0][0] * c + r[0][1] * s, r[1][0] * c + r[1][1] * s);
    }

    let mut hits = filled(n_rays, MISS)?;
    hits.par_chunks_mut(n_az)
        .enumerate()
        .for_each(|(beam, row)| {
            let e = cfg.beam_elevations[beam];
            let (ce, se) = (e.cos(), e.sin());
            for (j, hit) in row.iter_mut().enumerate() {
                let (ca, sa) = az[j];
                let ds = [ce * ca, ce * sa, se];
                let d = [
                    r[0][0] * ds[0] + r[0][1] * ds[1] + r[0][2] * ds[2],
                    r[1][0] * ds[0] + r[1][1] * ds[1] + r[1][2] * ds[2],
                    r[2][0] * ds[0] + r[2][1] * ds[1] + r[2][2] * ds[2],
                ];
                // (range, what, intensity) of the nearest hit so far.
                let mut best = (f64::INFINITY, NO_HIT, 0.0);
                if let Some(gz) = cfg.ground_z {
                    if d[2] < 0.0 && pose.o[2] > gz {
                        let t = (gz - pose.o[2]) / d[2];
                        best = (t, GROUND, cfg.ground_reflectivity * (-d[2]));
                    }
                }
                let bin = if level {
                    col_bin[j]
                } else {
                    bin_of(d[0], d[1])
                };
                for &k in &items[starts[bin]..starts[bin + 1]] {
                    if near[k as usize] >= best.0 {
                        break; // sorted by nearest possible range: nothing left can be closer
                    }
                    let b = &boxes[k as usize];
                    if let Some((t, axis, sign)) = slab(pose.o, d, b) {
                        if t < best.0 {
                            // Normal in the box frame is ±e_axis; its world form rotates by yaw.
                            let cos_inc = match axis {
                                0 => (b.cos * d[0] + b.sin * d[1]) * sign,
                                1 => (-b.sin * d[0] + b.cos * d[1]) * sign,
                                _ => d[2] * sign,
                            };
                            best = (t, k as i32, refl[k as usize] * cos_inc.abs());
                        }
                    }
                }
                let (t, k, intensity) = best;
                if k == NO_HIT || t < cfg.min_range || t > cfg.max_range {
                    continue;
                }
                let range = if cfg.range_noise > 0.0 {
                    let i = (beam * n_az + j) as u64;
                    (t + cfg.range_noise * normal(cfg.seed, i)).max(0.0)
                } else {
                    t
                };
                *hit = Hit {
                    p: [
                        (range * ds[0]) as f32,
                        (range * ds[1]) as f32,
                        (range * ds[2]) as f32,
                        intensity.clamp(0.0, 1.0) as f32,
                    ],
                    k,
                };
            }
        });

    let n_hit = hits.iter().filter(|h| h.k != NO_HIT).count();
    let mut scan = Scan {
        // n_hit ≤ n_rays, whose 24-byte hits exist: 4 · n_hit cannot overflow.
        points: try_with_capacity(n_hit * 4, "points")?,
        hit_index: try_with_capacity(n_hit, "hit_index")?,
    };
    for h in hits.iter().filter(|h| h.k != NO_HIT) {
        scan.points.extend_from_slice(&h.p);
        scan.hit_index.push(h.k);
    }
    Ok(scan)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn identity_at(x: f64, y: f64, z: f64) -> [f64; 16] {
        [
            1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0,
        ]
    }

    fn yawed_at(yaw: f64, x: f64, y: f64, z: f64) -> [f64; 16] {
        let (c, s) = (yaw.cos(), yaw.sin());
        [
            c, -s, 0.0, x, s, c, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0,
        ]
    }

    fn cfg(beams: Vec<f64>, n_az: usize) -> LidarConfig {
        LidarConfig {
            beam_elevations: beams,
            num_azimuths: n_az,
            max_range: 100.0,
            min_range: 0.0,
            ground_z: Some(0.0),
            ground_reflectivity: 0.3,
            range_noise: 0.0,
            seed: 0,
        }
    }

    fn world_point(pose: &[f64; 16], p: &[f32]) -> [f64; 3] {
        let (x, y, z) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        [
            pose[0] * x + pose[1] * y + pose[2] * z + pose[3],
            pose[4] * x + pose[5] * y + pose[6] * z + pose[7],
            pose[8] * x + pose[9] * y + pose[10] * z + pose[11],
        ]
    }

    /// Distance of a world point to the surface of an upright box (0 on the surface).
    fn surface_distance(p: [f64; 3], b: &[f32]) -> f64 {
        let (c, s) = (f64::from(b[6]).cos(), f64::from(b[6]).sin());
        let dx = p[0] - f64::from(b[0]);
        let dy = p[1] - f64::from(b[1]);
        let l = [c * dx + s * dy, -s * dx + c * dy, p[2] - f64::from(b[2])];
        let h = [
            f64::from(b[3]) / 2.0,
            f64::from(b[4]) / 2.0,
            f64::from(b[5]) / 2.0,
        ];
        let outside: f64 = (0..3)
            .map(|a| (l[a].abs() - h[a]).max(0.0).powi(2))
            .sum::<f64>()
            .sqrt();
        let inside = (0..3).map(|a| l[a].abs() - h[a]).fold(f64::MIN, f64::max);
        if outside > 0.0 {
            outside
        } else {
            inside.abs()
        }
    }

    #[test]
    fn points_lie_on_the_surfaces_they_hit() {
        let boxes: Vec<f32> = vec![
            10.0, 2.0, 0.8, 4.5, 1.9, 1.6, 0.4, //
            -8.0, -6.0, 1.5, 10.0, 2.5, 3.0, -1.1, //
            3.0, -15.0, 5.0, 20.0, 12.0, 10.0, 0.2,
        ];
        let beams: Vec<f64> = (0..16)
            .map(|i| (-25.0 + 2.0 * i as f64).to_radians())
            .collect();
        let pose = yawed_at(0.7, 1.0, -1.0, 1.9);
        let scan = raycast(&pose, &cfg(beams, 720), &boxes, None).expect("scan");
        assert!(scan.len() > 1000);
        let mut per_box = [0usize; 3];
        for (p, &k) in scan.points.chunks_exact(4).zip(&scan.hit_index) {
            let w = world_point(&pose, p);
            if k == GROUND {
                assert!(w[2].abs() < 1e-3, "ground point at z = {}", w[2]);
            } else {
                let b = &boxes[k as usize * 7..k as usize * 7 + 7];
                assert!(surface_distance(w, b) < 1e-3, "point {w:?} off box {k}");
                per_box[k as usize] += 1;
            }
            assert!((0.0..=1.0).contains(&p[3]));
        }
        assert!(per_box.iter().all(|&n| n > 0), "{per_box:?}");
    }

    #[test]
    fn near_box_shadows_far_box() {
        // A wall 10 m ahead covering ±10° of azimuth, a bigger wall behind it at 30 m.
        let boxes: Vec<f32> = vec![
            10.0,
            0.0,
            2.0,
            0.5,
            2.0 * 10.0 * 0.176,
            4.0,
            0.0, //
            30.0,
            0.0,
            2.0,
            0.5,
            40.0,
            4.0,
            0.0,
        ];
        let mut c = cfg(vec![0.0], 3600);
        c.ground_z = None;
        let pose = identity_at(0.0, 0.0, 2.0);
        let scan = raycast(&pose, &c, &boxes, None).expect("scan");
        for (p, &k) in scan.points.chunks_exact(4).zip(&scan.hit_index) {
            let az = f64::from(p[1]).atan2(f64::from(p[0])).to_degrees();
            if az.abs() < 9.5 {
                assert_eq!(k, 0, "azimuth {az} should hit the near box");
            }
            if k == 1 {
                assert!(az.abs() > 9.9, "far box seen through the near one at {az}");
            }
        }
        assert!(scan.hit_index.contains(&1));
    }

    #[test]
    fn ground_hits_at_the_right_range() {
        let h = 1.8;
        let beams: Vec<f64> = vec![-0.05, -0.2, -0.4];
        let mut c = cfg(beams.clone(), 90);
        c.max_range = 200.0;
        let scan = raycast(&identity_at(5.0, 5.0, h), &c, &[], None).expect("scan");
        assert_eq!(scan.len(), 3 * 90);
        for (i, p) in scan.points.chunks_exact(4).enumerate() {
            let e: f64 = beams[i / 90];
            let want = h / (-e).sin();
            let r = (p[0] as f64).hypot(p[1] as f64).hypot(p[2] as f64);
            assert!((r - want).abs() < 1e-3 * want, "{r} vs {want}");
            assert!((f64::from(p[2]) + h).abs() < 1e-4);
            let want_i = 0.3 * (-e).sin();
            assert!((f64::from(p[3]) - want_i).abs() < 1e-6);
        }
        // The flattest beam reaches 36 m: with max_range 30 it disappears.
        c.max_range = 30.0;
        let scan = raycast(&identity_at(5.0, 5.0, h), &c, &[], None).expect("scan");
        assert_eq!(scan.len(), 2 * 90);
    }

    #[test]
    fn sensor_inside_a_box_sees_out() {
        let boxes: Vec<f32> = vec![
            0.0, 0.0, 1.0, 4.0, 2.0, 2.5, 0.3, 20.0, 0.0, 1.0, 2.0, 2.0, 2.0, 0.0,
        ];
        let mut c = cfg(vec![0.0], 360);
        c.ground_z = None;
        let scan = raycast(&identity_at(0.0, 0.0, 1.5), &c, &boxes, None).expect("scan");
        assert!(scan.hit_index.iter().all(|&k| k == 1));
        assert!(!scan.is_empty());
    }

    #[test]
    fn binning_matches_brute_force() {
        // Tilted sensor (general path) and many boxes around: every ray's nearest hit must match
        // a loop over all boxes.
        let mut boxes = Vec::new();
        for i in 0..40 {
            let a = i as f32 * 0.9;
            let d = 5.0 + (i % 7) as f32 * 6.0;
            boxes.extend_from_slice(&[d * a.cos(), d * a.sin(), 1.0, 4.0, 2.0, 2.0, a * 1.3]);
        }
        let (cr, sr) = (0.05f64.cos(), 0.05f64.sin());
        let (cp, sp) = (0.08f64.cos(), 0.08f64.sin());
        // R = Rz(0.3) · Ry(0.08) · Rx(0.05)
        let rz = [
            [0.3f64.cos(), -0.3f64.sin(), 0.0],
            [0.3f64.sin(), 0.3f64.cos(), 0.0],
            [0.0, 0.0, 1.0],
        ];
        let ry = [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]];
        let rx = [[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]];
        let mul = |a: [[f64; 3]; 3], b: [[f64; 3]; 3]| {
            let mut m = [[0.0; 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
                }
            }
            m
        };
        let r = mul(mul(rz, ry), rx);
        let pose = [
            r[0][0], r[0][1], r[0][2], 0.5, r[1][0], r[1][1], r[1][2], -0.5, r[2][0], r[2][1],
            r[2][2], 1.9, 0.0, 0.0, 0.0, 1.0,
        ];
        let beams: Vec<f64> = (0..8)
            .map(|i| (-15.0 + 2.5 * i as f64).to_radians())
            .collect();
        let c = cfg(beams.clone(), 400);
        let scan = raycast(&pose, &c, &boxes, None).expect("scan");
        let (prepared, _) = prepare_boxes(&boxes, None).expect("boxes");
        let p = parse_pose(&pose).expect("pose");
        let mut expected = Vec::new();
        for &e in &beams {
            for j in 0..400 {
                let a = TWO_PI * j as f64 / 400.0;
                let ds = [e.cos() * a.cos(), e.cos() * a.sin(), e.sin()];
                let d: Vec<f64> = (0..3)
                    .map(|i| (0..3).map(|k| p.r[i][k] * ds[k]).sum())
                    .collect();
                let d = [d[0], d[1], d[2]];
                let mut best = (f64::INFINITY, 0i32);
                if d[2] < 0.0 {
                    best = ((0.0 - p.o[2]) / d[2], GROUND);
                }
                for (k, b) in prepared.iter().enumerate() {
                    if let Some((t, _, _)) = slab(p.o, d, b) {
                        if t < best.0 {
                            best = (t, k as i32);
                        }
                    }
                }
                if best.0 <= c.max_range {
                    expected.push(best.1);
                }
            }
        }
        assert_eq!(scan.hit_index, expected);
    }

    #[test]
    fn noise_is_deterministic_and_scaled() {
        let mut c = cfg(vec![-0.3], 2000);
        c.range_noise = 0.05;
        c.seed = 7;
        let pose = identity_at(0.0, 0.0, 2.0);
        let a = raycast(&pose, &c, &[], None).expect("scan");
        let b = raycast(&pose, &c, &[], None).expect("scan");
        assert_eq!(a, b);
        let want = 2.0 / 0.3f64.sin();
        let errs: Vec<f64> = a
            .points
            .chunks_exact(4)
            .map(|p| (p[0] as f64).hypot(p[1] as f64).hypot(p[2] as f64) - want)
            .collect();
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        let sd = (errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / errs.len() as f64).sqrt();
        assert!(mean.abs() < 0.005, "{mean}");
        assert!((sd - 0.05).abs() < 0.005, "{sd}");
        c.seed = 8;
        assert_ne!(raycast(&pose, &c, &[], None).expect("scan"), a);
    }

    #[test]
    fn bad_input_names_the_argument() {
        let pose = identity_at(0.0, 0.0, 2.0);
        let mut c = cfg(vec![0.0], 10);
        let arg = |r: Result<Scan>| match r {
            Err(Error::InvalidArgument { arg, .. } | Error::NonFinite { arg, .. }) => arg,
            other => panic!("expected InvalidArgument or NonFinite, got {other:?}"),
        };
        assert_eq!(arg(raycast(&pose, &c, &[1.0; 6], None)), "boxes");
        assert_eq!(
            arg(raycast(
                &pose,
                &c,
                &[1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0],
                None
            )),
            "boxes"
        );
        assert_eq!(arg(raycast(&pose, &c, &[f32::NAN; 7], None)), "boxes");
        assert_eq!(
            arg(raycast(&pose, &c, &[1.0; 7], Some(&[2.0]))),
            "reflectivity"
        );
        assert_eq!(
            arg(raycast(&pose, &c, &[1.0; 7], Some(&[]))),
            "reflectivity"
        );
        let mut bad = pose;
        bad[0] = 2.0;
        assert_eq!(arg(raycast(&bad, &c, &[], None)), "sensor_to_world");
        bad = pose;
        bad[3] = f64::NAN;
        assert_eq!(arg(raycast(&bad, &c, &[], None)), "sensor_to_world");
        bad = pose;
        bad[14] = 1.0;
        assert_eq!(arg(raycast(&bad, &c, &[], None)), "sensor_to_world");
        c.max_range = 0.0;
        assert_eq!(arg(raycast(&pose, &c, &[], None)), "max_range");
        c.max_range = 10.0;
        c.num_azimuths = 0;
        assert_eq!(arg(raycast(&pose, &c, &[], None)), "num_azimuths");
        c.num_azimuths = 10;
        c.beam_elevations = vec![2.0];
        assert_eq!(arg(raycast(&pose, &c, &[], None)), "beam_elevations");
        c.beam_elevations = vec![];
        assert_eq!(arg(raycast(&pose, &c, &[], None)), "beam_elevations");
        c.beam_elevations = vec![0.0];
        c.range_noise = -1.0;
        assert_eq!(arg(raycast(&pose, &c, &[], None)), "range_noise");
        c.range_noise = 0.0;
        c.min_range = 20.0;
        assert_eq!(arg(raycast(&pose, &c, &[], None)), "min_range");
        c.min_range = 0.0;
        c.num_azimuths = usize::MAX / 2;
        assert!(matches!(
            raycast(&pose, &c, &[], None),
            Err(Error::OutOfMemory(_))
        ));
    }
}
