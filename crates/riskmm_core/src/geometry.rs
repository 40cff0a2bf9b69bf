//! Oriented boxes in bird's-eye view: rotated IoU, overlap flags, rotated NMS and the
//! time-to-collision of planned ego boxes against agent boxes (DESIGN §3).
//!
//! A box is the row `(x, y, length, width, yaw)`: centre in metres, full extents along its own
//! x (heading) and y axes, yaw in radians counter-clockwise from the frame's x axis. Boxes are
//! closed sets: two boxes that only touch along an edge or at a corner *overlap* (intersection
//! area 0, IoU 0), and a zero length or width is a segment / point (area 0, IoU 0 with anything).
//! Everything is computed in `f64`.
//!
//! * **Intersection area** is an exact convex clip: box A's corners are expressed in box B's own
//!   frame, where B is the axis-aligned rectangle `[-l/2, l/2] × [-w/2, w/2]`, and clipped by its
//!   four half-planes (Sutherland–Hodgman), then the shoelace formula gives the area. Working in
//!   B's frame keeps the coordinates small (no cancellation against large world coordinates) and
//!   the clip planes axis-aligned (one comparison each); the polygon has at most 8 vertices, so it
//!   lives on the stack. parry's general convex-polygon intersection would do the same clip through
//!   heap-allocated polygons and tolerance-based vertex merging, which is slower here and no more
//!   exact.
//! * **Overlap** is the separating-axis test over the four box axes with a strict separation
//!   criterion (touching counts as overlap).
//! * **Time to collision** uses parry2d's translational shape cast ([`parry2d_f64::query::cast_shapes`],
//!   GJK directional distance) between two cuboids.
//!
//! Every pairwise op first culls with the boxes' bounding circles (radius = half the diagonal):
//! in a driving scene almost every pair is far apart, and a squared-distance comparison is much
//! cheaper than any exact test.

use parry2d_f64::math::{Pose, Vector};
use parry2d_f64::query::{cast_shapes, ShapeCastOptions};
use parry2d_f64::shape::Cuboid;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::mem::{alloc_zeroed, shape_len, size_mul, try_filled, ZeroBits};

/// Values per box row: (x, y, length, width, yaw).
pub const BOX_DIM: usize = 5;

/// Output rows handed to one rayon task at least (keeps tiny matrices off the thread pool).
const MIN_ROWS_PER_TASK: usize = 16;

/// A box prepared for the pairwise tests: centre, half extents, heading cosine / sine and the
/// bounding-circle radius.
#[derive(Debug, Clone, Copy, PartialEq)]
struct OBox {
    cx: f64,
    cy: f64,
    hl: f64,
    hw: f64,
    cos: f64,
    sin: f64,
    radius: f64,
}

impl OBox {
    fn new(x: f64, y: f64, length: f64, width: f64, yaw: f64) -> Self {
        let (sin, cos) = yaw.sin_cos();
        let (hl, hw) = (0.5 * length, 0.5 * width);
        OBox {
            cx: x,
            cy: y,
            hl,
            hw,
            cos,
            sin,
            radius: hl.hypot(hw),
        }
    }

    fn from_row(r: &[f64]) -> Self {
        OBox::new(r[0], r[1], r[2], r[3], r[4])
    }

    fn area(&self) -> f64 {
        4.0 * self.hl * self.hw
    }

    /// The bounding circles are disjoint (then the boxes are too).
    fn circles_apart(&self, o: &OBox) -> bool {
        let (dx, dy) = (o.cx - self.cx, o.cy - self.cy);
        let r = self.radius + o.radius;
        dx * dx + dy * dy > r * r
    }
}

/// Checks a flat `[K, 5]` box buffer: finite values, non-negative length and width.
fn check_boxes(arg: &'static str, boxes: &[f64]) -> Result<usize> {
    if !boxes.len().is_multiple_of(BOX_DIM) {
        return Err(Error::invalid(
            arg,
            format!(
                "expected rows of 5 values (x, y, length, width, yaw), got {} values",
                boxes.len()
            ),
        ));
    }
    for (i, r) in boxes.chunks_exact(BOX_DIM).enumerate() {
        if r.iter().any(|v| !v.is_finite()) {
            return Err(Error::non_finite(
                arg,
                format!("box {i} contains NaN or inf"),
            ));
        }
        if r[2] < 0.0 || r[3] < 0.0 {
            return Err(Error::invalid(
                arg,
                format!(
                    "box {i} has a negative length or width ({}, {})",
                    r[2], r[3]
                ),
            ));
        }
    }
    Ok(boxes.len() / BOX_DIM)
}

fn prepare(arg: &'static str, boxes: &[f64]) -> Result<Vec<OBox>> {
    check_boxes(arg, boxes)?;
    Ok(boxes.chunks_exact(BOX_DIM).map(OBox::from_row).collect())
}

/// Separating-axis test of two closed boxes (true when they share at least one point).
fn sat_overlap(a: &OBox, b: &OBox) -> bool {
    let (dx, dy) = (b.cx - a.cx, b.cy - a.cy);
    // Cosines between the axes of a (rows) and b (columns).
    let c00 = (a.cos * b.cos + a.sin * b.sin).abs(); // a.x · b.x
    let c01 = (-a.cos * b.sin + a.sin * b.cos).abs(); // a.x · b.y
    let c10 = (-a.sin * b.cos + a.cos * b.sin).abs(); // a.y · b.x
    let c11 = (a.sin * b.sin + a.cos * b.cos).abs(); // a.y · b.y
                                                     // Axes of a.
    let da_x = (dx * a.cos + dy * a.sin).abs();
    if da_x > a.hl + b.hl * c00 + b.hw * c01 {
        return false;
    }
    let da_y = (-dx * a.sin + dy * a.cos).abs();
    if da_y > a.hw + b.hl * c10 + b.hw * c11 {
        return false;
    }
    // Axes of b.
    let db_x = (dx * b.cos + dy * b.sin).abs();
    if db_x > b.hl + a.hl * c00 + a.hw * c10 {
        return false;
    }
    let db_y = (-dx * b.sin + dy * b.cos).abs();
    db_y <= b.hw + a.hl * c01 + a.hw * c11
}

/// Up to 8 vertices: a quadrilateral clipped by 4 half-planes gains at most one vertex per plane.
#[derive(Clone, Copy)]
struct Poly {
    v: [[f64; 2]; 8],
    n: usize,
}

impl Poly {
    /// Keeps the part of the polygon where `sign * p[axis] <= bound` (Sutherland–Hodgman).
    fn clip(&self, axis: usize, sign: f64, bound: f64) -> Poly {
        let mut out = Poly {
            v: [[0.0; 2]; 8],
            n: 0,
        };
        if self.n == 0 {
            return out;
        }
        let mut prev = self.v[self.n - 1];
        let mut d_prev = sign * prev[axis] - bound;
        for &cur in &self.v[..self.n] {
            let d_cur = sign * cur[axis] - bound;
            if (d_cur <= 0.0) != (d_prev <= 0.0) {
                // The edge crosses the plane: add the crossing point (d_prev != d_cur here).
                let t = d_prev / (d_prev - d_cur);
                let mut p = [
                    prev[0] + t * (cur[0] - prev[0]),
                    prev[1] + t * (cur[1] - prev[1]),
                ];
                p[axis] = sign * bound; // exact on the plane
                if out.n < 8 {
                    out.v[out.n] = p;
                    out.n += 1;
                }
            }
            if d_cur <= 0.0 && out.n < 8 {
                out.v[out.n] = cur;
                out.n += 1;
            }
            prev = cur;
            d_prev = d_cur;
        }
        out
    }

    fn area(&self) -> f64 {
        if self.n < 3 {
            return 0.0;
        }
        let mut s = 0.0;
        for i in 0..self.n {
            let p = self.v[i];
            let q = self.v[(i + 1) % self.n];
            s += p[0] * q[1] - q[0] * p[1];
        }
        0.5 * s.abs()
    }
}

/// Exact intersection area of two boxes (0 when they are apart, touch, or one is degenerate).
fn intersection_area(a: &OBox, b: &OBox) -> f64 {
    if a.area() <= 0.0 || b.area() <= 0.0 || a.circles_apart(b) {
        return 0.0;
    }
    // a's corners in b's frame: rotate (a's corner − b's centre) by −yaw_b.
    let (dx, dy) = (a.cx - b.cx, a.cy - b.cy);
    let cx = dx * b.cos + dy * b.sin;
    let cy = -dx * b.sin + dy * b.cos;
    // a's axes in b's frame.
    let (rc, rs) = (a.cos * b.cos + a.sin * b.sin, a.sin * b.cos - a.cos * b.sin);
    let ux = [rc * a.hl, rs * a.hl];
    let uy = [-rs * a.hw, rc * a.hw];
    let mut poly = Poly {
        v: [[0.0; 2]; 8],
        n: 4,
    };
    for (k, (sx, sy)) in [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)]
        .into_iter()
        .enumerate()
    {
        poly.v[k] = [cx + sx * ux[0] + sy * uy[0], cy + sx * ux[1] + sy * uy[1]];
    }
    let poly = poly
        .clip(0, 1.0, b.hl)
        .clip(0, -1.0, b.hl)
        .clip(1, 1.0, b.hw)
        .clip(1, -1.0, b.hw);
    poly.area().min(a.area()).min(b.area())
}

fn iou(a: &OBox, b: &OBox) -> f64 {
    let inter = intersection_area(a, b);
    if inter <= 0.0 {
        return 0.0;
    }
    let union = a.area() + b.area() - inter;
    if union > 0.0 {
        (inter / union).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

fn overlap(a: &OBox, b: &OBox) -> bool {
    !a.circles_apart(b) && sat_overlap(a, b)
}

/// Fills an `[N, M]` row-major matrix with `f(a_i, b_j)`, rows in parallel, where `f` is
/// 0 / false whenever the bounding circles are apart.
///
/// That lets most pairs be skipped without being visited: `b` is sorted by centre x once, and row
/// i only visits the boxes whose x lies within `r_i + max_j r_j` of `a_i`'s (a binary search gives
/// the window). In a driving scene that is a few percent of the row.
///
/// The output is allocated (zeroed, fallibly) before anything else: `[N, M]` too large for
/// memory is an `OutOfMemory` error, not an abort.
fn pairwise<T: Send + ZeroBits>(
    a: &[OBox],
    b: &[OBox],
    f: impl Fn(&OBox, &OBox) -> T + Sync,
) -> Result<Vec<T>> {
    let m = b.len();
    let mut out: Vec<T> = alloc_zeroed(size_mul(a.len(), m, "pairwise boxes")?, "pairwise boxes")?;
    if out.is_empty() {
        return Ok(out);
    }
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&i, &j| b[i].cx.total_cmp(&b[j].cx));
    let xs: Vec<f64> = order.iter().map(|&j| b[j].cx).collect();
    let r_max = b.iter().map(|o| o.radius).fold(0.0, f64::max);
    out.par_chunks_mut(m)
        .with_min_len(MIN_ROWS_PER_TASK)
        .zip(a.par_iter())
        .for_each(|(row, ai)| {
            let reach = ai.radius + r_max;
            let lo = xs.partition_point(|&x| x < ai.cx - reach);
            let hi = xs.partition_point(|&x| x <= ai.cx + reach);
            for &j in &order[lo..hi] {
                row[j] = f(ai, &b[j]);
            }
        });
    Ok(out)
}

fn aligned<T: Send>(
    a: &[OBox],
    b: &[OBox],
    f: impl Fn(&OBox, &OBox) -> T + Sync,
) -> Result<Vec<T>> {
    if a.len() != b.len() {
        return Err(Error::invalid(
            "b",
            format!(
                "aligned pairs need as many boxes as a ({}), got {}",
                a.len(),
                b.len()
            ),
        ));
    }
    Ok(a.par_iter()
        .with_min_len(1024)
        .zip(b.par_iter())
        .map(|(x, y)| f(x, y))
        .collect())
}

/// Pairwise rotated BEV IoU: `a` is `[N, 5]`, `b` is `[M, 5]` (flat, row-major), result `[N, M]`.
pub fn box_iou_bev(a: &[f64], b: &[f64]) -> Result<Vec<f64>> {
    let (a, b) = (prepare("a", a)?, prepare("b", b)?);
    pairwise(&a, &b, iou)
}

/// IoU of aligned pairs: `a` and `b` are both `[K, 5]`, result `[K]` (IoU of `a_k` with `b_k`).
pub fn box_iou_bev_aligned(a: &[f64], b: &[f64]) -> Result<Vec<f64>> {
    let (a, b) = (prepare("a", a)?, prepare("b", b)?);
    aligned(&a, &b, iou)
}

/// Pairwise overlap flags of closed boxes (touching counts): result `[N, M]`.
pub fn boxes_overlap(a: &[f64], b: &[f64]) -> Result<Vec<bool>> {
    let (a, b) = (prepare("a", a)?, prepare("b", b)?);
    pairwise(&a, &b, overlap)
}

/// Overlap flags of aligned pairs: result `[K]`.
pub fn boxes_overlap_aligned(a: &[f64], b: &[f64]) -> Result<Vec<bool>> {
    let (a, b) = (prepare("a", a)?, prepare("b", b)?);
    aligned(&a, &b, overlap)
}

/// Rotated NMS: visits the boxes by decreasing score (ties: lower index first) and keeps a box
/// unless its IoU with an already kept box is `> iou_threshold`. Returns the kept indices in the
/// order visited.
pub fn nms_bev(boxes: &[f64], scores: &[f64], iou_threshold: f64) -> Result<Vec<usize>> {
    let bx = prepare("boxes", boxes)?;
    if scores.len() != bx.len() {
        return Err(Error::invalid(
            "scores",
            format!(
                "expected {} scores (one per box), got {}",
                bx.len(),
                scores.len()
            ),
        ));
    }
    if scores.iter().any(|s| s.is_nan()) {
        return Err(Error::invalid("scores", "contains NaN"));
    }
    if !iou_threshold.is_finite() {
        return Err(Error::invalid("iou_threshold", "must be finite"));
    }
    let mut order: Vec<usize> = (0..bx.len()).collect();
    // Stable sort: equal scores keep index order. No NaN here, so total_cmp is the usual order.
    order.sort_by(|&i, &j| scores[j].total_cmp(&scores[i]));
    let mut kept: Vec<usize> = Vec::new();
    for &i in &order {
        if kept.iter().all(|&k| iou(&bx[k], &bx[i]) <= iou_threshold) {
            kept.push(i);
        }
    }
    Ok(kept)
}

/// Shapes of a batched time-to-collision problem (see [`time_to_collision`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TtcDims {
    /// Scenarios.
    pub batch: usize,
    /// Agents per scenario.
    pub agents: usize,
    /// Steps per trajectory, including the current one (k = 0).
    pub steps: usize,
}

/// `got` must be the element count of `dims` (a product that overflows matches nothing: no
/// array that large exists).
fn check_len(arg: &'static str, got: usize, dims: &[usize], shape: &str) -> Result<()> {
    if Some(got) != shape_len(dims) {
        let want = shape_len(dims).map_or_else(|| "more".to_string(), |n| n.to_string());
        return Err(Error::invalid(
            arg,
            format!("expected {want} values for shape {shape}, got {got}"),
        ));
    }
    Ok(())
}

/// Finite-difference velocity at step `k` of a `[T, 3]` pose sequence (DESIGN §3): the forward
/// difference, the last step repeating the previous one; zero when `ok(k, k+1)` is false.
fn fd_velocity(p: &[f64], k: usize, t: usize, dt: f64, ok: impl Fn(usize) -> bool) -> [f64; 2] {
    if t < 2 {
        return [0.0; 2];
    }
    let k = k.min(t - 2);
    if !(ok(k) && ok(k + 1)) {
        return [0.0; 2];
    }
    let (a, b) = (&p[3 * k..3 * k + 3], &p[3 * (k + 1)..3 * (k + 1) + 3]);
    [(b[0] - a[0]) / dt, (b[1] - a[1]) / dt]
}

/// The bounding circles (centres `ca`, `cb`, radii summing to `r`) of two boxes translating with
/// `va`, `vb` stay apart over `τ ∈ [0, horizon]` (closest approach of the centres), so the boxes
/// cannot touch.
fn swept_circles_apart(
    ca: [f64; 2],
    va: [f64; 2],
    cb: [f64; 2],
    vb: [f64; 2],
    r: f64,
    horizon: f64,
) -> bool {
    let (dx, dy) = (cb[0] - ca[0], cb[1] - ca[1]);
    let (vx, vy) = (vb[0] - va[0], vb[1] - va[1]);
    let v2 = vx * vx + vy * vy;
    let tau = if v2 > 0.0 {
        (-(dx * vx + dy * vy) / v2).clamp(0.0, horizon)
    } else {
        0.0
    };
    let (mx, my) = (dx + vx * tau, dy + vy * tau);
    mx * mx + my * my > r * r
}

/// Earliest `τ ∈ [0, horizon]` at which box `a` (yaw `yaw_a`) moving with `va` touches box `b`
/// moving with `vb` (both translate, no rotation); `+inf` if they never do, `0` if they already
/// overlap. Callers cull with [`swept_circles_apart`] first.
fn ttc_pair(
    a: &OBox,
    yaw_a: f64,
    va: [f64; 2],
    b: &OBox,
    yaw_b: f64,
    vb: [f64; 2],
    horizon: f64,
) -> f64 {
    if sat_overlap(a, b) {
        return 0.0;
    }
    if va == vb {
        return f64::INFINITY; // no relative motion and apart now: apart for ever
    }
    let opts = ShapeCastOptions {
        max_time_of_impact: horizon,
        target_distance: 0.0,
        stop_at_penetration: true,
        compute_impact_geometry_on_penetration: false,
    };
    match cast_shapes(
        &Pose::new(Vector::new(a.cx, a.cy), yaw_a),
        Vector::new(va[0], va[1]),
        &Cuboid::new(Vector::new(a.hl, a.hw)),
        &Pose::new(Vector::new(b.cx, b.cy), yaw_b),
        Vector::new(vb[0], vb[1]),
        &Cuboid::new(Vector::new(b.hl, b.hw)),
        opts,
    ) {
        Ok(Some(hit)) if hit.time_of_impact <= horizon => hit.time_of_impact.max(0.0),
        // Ok(None): no contact within the horizon. Err(Unsupported) cannot happen for two
        // cuboids; were it ever to, "no collision found" is the only honest answer.
        _ => f64::INFINITY,
    }
}

/// Time to collision of planned ego boxes against agent boxes (DESIGN §3), batched.
///
/// Inputs (flat, row-major): `ego [B, T, 3]` (x, y, yaw), `ego_size [B, 2]` (length, width),
/// `agents [B, N, T, 3]`, `agent_size [B, N, 2]`, `valid [B, N, T]`. Velocities are finite
/// differences `vel_k = (p_{k+1} − p_k) / dt`, the last step repeating the previous one; an agent
/// needs steps k and k+1 valid, else its velocity at k is 0. For every step `k ≥ 1` and valid
/// agent j, `ttc[b, j, k]` is the earliest `τ ∈ [0, horizon]` at which the ego box at
/// `(p_k + vel_k τ, yaw_k)` touches the agent box at `(q_jk + vel_jk τ, yaw_jk)` (0 if they
/// already overlap, `+inf` if never); `+inf` at k = 0 and where the agent is invalid.
/// `lateral[b, j, k] = |(q_jk − p_k) · (−sin yaw_k, cos yaw_k)|` at every entry (the formula on
/// the given values, also where invalid).
///
/// Agent poses may be non-finite where `valid` is false (padding); everything else must be finite,
/// sizes `≥ 0`, `dt > 0`, `horizon ≥ 0`. Scenarios run in parallel.
#[allow(clippy::too_many_arguments)]
pub fn time_to_collision(
    ego: &[f64],
    ego_size: &[f64],
    agents: &[f64],
    agent_size: &[f64],
    valid: &[bool],
    dims: TtcDims,
    dt: f64,
    horizon: f64,
) -> Result<(Vec<f64>, Vec<f64>)> {
    let TtcDims {
        batch: b,
        agents: n,
        steps: t,
    } = dims;
    check_len("ego", ego.len(), &[b, t, 3], "[B, T, 3]")?;
    check_len("ego_size", ego_size.len(), &[b, 2], "[B, 2]")?;
    check_len("agents", agents.len(), &[b, n, t, 3], "[B, N, T, 3]")?;
    check_len("agent_size", agent_size.len(), &[b, n, 2], "[B, N, 2]")?;
    check_len("valid", valid.len(), &[b, n, t], "[B, N, T]")?;
    if !(dt.is_finite() && dt > 0.0) {
        return Err(Error::invalid(
            "dt",
            format!("must be finite and > 0, got {dt}"),
        ));
    }
    if !(horizon.is_finite() && horizon >= 0.0) {
        return Err(Error::invalid(
            "horizon",
            format!("must be finite and >= 0, got {horizon}"),
        ));
    }
    if ego.iter().any(|v| !v.is_finite()) {
        return Err(Error::non_finite("ego", "contains NaN or inf"));
    }
    for (arg, s) in [("ego_size", ego_size), ("agent_size", agent_size)] {
        if s.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(Error::invalid(arg, "sizes must be finite and >= 0"));
        }
    }
    if let Some(i) = (0..b * n * t)
        .find(|&i| valid[i] && agents[3 * i..3 * i + 3].iter().any(|v| !v.is_finite()))
    {
        return Err(Error::non_finite(
            "agents",
            format!(
                "pose (scenario {}, agent {}, step {}) is valid but contains NaN or inf",
                i / (n * t),
                (i / t) % n,
                i % t
            ),
        ));
    }
    // b·n·t = valid.len() (checked above), so these sizes cannot overflow.
    let mut ttc = try_filled(b * n * t, f64::INFINITY, "ttc")?;
    let mut lateral: Vec<f64> = alloc_zeroed(b * n * t, "lateral")?;
    if b * n * t == 0 {
        return Ok((ttc, lateral));
    }
    ttc.par_chunks_mut(n * t)
        .zip(lateral.par_chunks_mut(n * t))
        .enumerate()
        .for_each(|(s, (ttc_s, lat_s))| {
            // Per-step ego state, shared by all agents of the scenario.
            let ego_s = &ego[s * t * 3..(s + 1) * t * 3];
            let (el, ew) = (ego_size[2 * s], ego_size[2 * s + 1]);
            let ego_box: Vec<OBox> = ego_s
                .chunks_exact(3)
                .map(|p| OBox::new(p[0], p[1], el, ew, p[2]))
                .collect();
            let ego_vel: Vec<[f64; 2]> = (0..t)
                .map(|k| fd_velocity(ego_s, k, t, dt, |_| true))
                .collect();
            for j in 0..n {
                let base = (s * n + j) * t;
                let q = &agents[3 * base..3 * (base + t)];
                let ok = |k: usize| valid[base + k];
                let (al, aw) = (agent_size[2 * (s * n + j)], agent_size[2 * (s * n + j) + 1]);
                let r = ego_box[0].radius + 0.5 * al.hypot(aw);
                for k in 0..t {
                    let (e, qk) = (&ego_box[k], &q[3 * k..3 * k + 3]);
                    // Offset across the ego heading: (q − p) · (−sin yaw, cos yaw).
                    lat_s[j * t + k] = ((qk[0] - e.cx) * -e.sin + (qk[1] - e.cy) * e.cos).abs();
                    if k == 0 || !ok(k) {
                        continue;
                    }
                    let va = fd_velocity(q, k, t, dt, ok);
                    let ve = ego_vel[k];
                    // Cheap cull on centres only, before any trigonometry of the agent box.
                    if swept_circles_apart([e.cx, e.cy], ve, [qk[0], qk[1]], va, r, horizon) {
                        continue;
                    }
                    let yaw_e = ego_s[3 * k + 2];
                    let ab = OBox::new(qk[0], qk[1], al, aw, qk[2]);
                    ttc_s[j * t + k] = ttc_pair(e, yaw_e, ve, &ab, qk[2], va, horizon);
                }
            }
        });
    Ok((ttc, lateral))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(x: f64, y: f64, l: f64, w: f64, yaw: f64) -> [f64; 5] {
        [x, y, l, w, yaw]
    }

    #[test]
    fn iou_identical_and_disjoint() {
        let a = row(1.0, 2.0, 4.0, 2.0, 0.3);
        let iou = box_iou_bev(&a, &a).unwrap();
        assert!((iou[0] - 1.0).abs() < 1e-12);
        let far = row(100.0, 2.0, 4.0, 2.0, 0.3);
        assert_eq!(box_iou_bev(&a, &far).unwrap()[0], 0.0);
    }

    #[test]
    fn iou_half_shift_axis_aligned() {
        // Two 2x2 squares shifted by 1 along x: inter 2, union 6.
        let a = row(0.0, 0.0, 2.0, 2.0, 0.0);
        let b = row(1.0, 0.0, 2.0, 2.0, 0.0);
        let iou = box_iou_bev(&a, &b).unwrap()[0];
        assert!((iou - 1.0 / 3.0).abs() < 1e-12, "{iou}");
    }

    #[test]
    fn iou_rotated_square_in_square() {
        // A square of side s and its 45° rotation about the centre intersect in a regular octagon
        // of area 2 (√2 − 1) s².
        let a = row(0.0, 0.0, 1.0, 1.0, 0.0);
        let b = row(0.0, 0.0, 1.0, 1.0, std::f64::consts::FRAC_PI_4);
        let inter = 2.0 * (2f64.sqrt() - 1.0);
        let want = inter / (2.0 - inter);
        let got = box_iou_bev(&a, &b).unwrap()[0];
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    }

    #[test]
    fn overlap_touching_and_zero_area() {
        let a = row(0.0, 0.0, 2.0, 2.0, 0.0);
        let b = row(2.0, 0.0, 2.0, 2.0, 0.0);
        assert!(boxes_overlap(&a, &b).unwrap()[0]);
        assert_eq!(box_iou_bev(&a, &b).unwrap()[0], 0.0);
        let c = row(2.0 + 1e-9, 0.0, 2.0, 2.0, 0.0);
        assert!(!boxes_overlap(&a, &c).unwrap()[0]);
        let seg = row(0.0, 0.0, 0.0, 3.0, 0.0);
        assert!(boxes_overlap(&a, &seg).unwrap()[0]);
        assert_eq!(box_iou_bev(&a, &seg).unwrap()[0], 0.0);
    }

    #[test]
    fn bad_boxes_are_errors() {
        assert!(matches!(
            box_iou_bev(&[0.0, 0.0, f64::NAN, 1.0, 0.0], &[]),
            Err(Error::NonFinite { arg: "a", .. })
        ));
        assert!(matches!(
            boxes_overlap(&[], &[0.0, 0.0, -1.0, 1.0, 0.0]),
            Err(Error::InvalidArgument { arg: "b", .. })
        ));
        assert!(box_iou_bev(&[0.0; 4], &[]).is_err());
        assert!(box_iou_bev(&[], &[0.0; 5]).unwrap().is_empty());
    }

    #[test]
    fn nms_keeps_best_of_overlapping() {
        let boxes = [
            row(0.0, 0.0, 4.0, 2.0, 0.0),
            row(0.1, 0.0, 4.0, 2.0, 0.0),
            row(10.0, 0.0, 4.0, 2.0, 0.0),
        ];
        let flat: Vec<f64> = boxes.iter().flatten().copied().collect();
        let kept = nms_bev(&flat, &[0.5, 0.9, 0.7], 0.5).unwrap();
        assert_eq!(kept, vec![1, 2]);
    }

    fn one_agent(ego: &[[f64; 3]], agent: &[[f64; 3]], valid: &[bool]) -> (Vec<f64>, Vec<f64>) {
        let t = ego.len();
        let e: Vec<f64> = ego.iter().flatten().copied().collect();
        let a: Vec<f64> = agent.iter().flatten().copied().collect();
        let dims = TtcDims {
            batch: 1,
            agents: 1,
            steps: t,
        };
        time_to_collision(&e, &[4.0, 2.0], &a, &[4.0, 2.0], valid, dims, 0.5, 0.9).unwrap()
    }

    #[test]
    fn ttc_head_on() {
        // Ego drives +x at 10 m/s, agent drives −x at 10 m/s (4 m boxes). At k = 1 ego is at 5,
        // the agent at 25: gap 20 − 4 = 16 m, closing at 20 m/s → 0.8 s.
        let ego: Vec<[f64; 3]> = (0..3).map(|k| [5.0 * k as f64, 0.0, 0.0]).collect();
        let ag: Vec<[f64; 3]> = (0..3)
            .map(|k| [30.0 - 5.0 * k as f64, 0.0, std::f64::consts::PI])
            .collect();
        let (ttc, lat) = one_agent(&ego, &ag, &[true; 3]);
        assert!(ttc[0].is_infinite());
        assert!((ttc[1] - 0.8).abs() < 1e-6, "{}", ttc[1]);
        // k = 2: ego 10, agent 20 → gap 6, closing 20 m/s (last step repeats) → 0.3 s.
        assert!((ttc[2] - 0.3).abs() < 1e-6, "{}", ttc[2]);
        assert!(lat.iter().all(|l| l.abs() < 1e-12));
    }

    #[test]
    fn ttc_invalid_and_stationary() {
        let ego = [[0.0, 0.0, 0.0]; 3];
        let ag = [[3.0, 0.0, 0.0]; 3];
        let (ttc, _) = one_agent(&ego, &ag, &[true, true, false]);
        assert_eq!(ttc[1], 0.0); // overlapping, stationary
        assert!(ttc[2].is_infinite()); // invalid step
        let far = [[10.0, 0.0, 0.0]; 3];
        let (ttc, _) = one_agent(&ego, &far, &[true; 3]);
        assert!(ttc.iter().all(|v| v.is_infinite()));
    }

    #[test]
    fn impossible_sizes_are_errors_not_aborts() {
        let a: Vec<f64> = [0.0, 0.0, 1.0, 1.0, 0.0].repeat(1 << 20);
        assert!(matches!(box_iou_bev(&a, &a), Err(Error::OutOfMemory(_))));
        assert!(matches!(boxes_overlap(&a, &a), Err(Error::OutOfMemory(_))));
        // An agents axis whose product with the others overflows matches no buffer.
        let dims = TtcDims {
            batch: 2,
            agents: usize::MAX / 4,
            steps: 7,
        };
        let r = time_to_collision(&[0.0; 42], &[1.0; 4], &[], &[], &[], dims, 0.5, 0.9);
        assert!(matches!(
            r,
            Err(Error::InvalidArgument { arg: "agents", .. })
        ));
    }
}
