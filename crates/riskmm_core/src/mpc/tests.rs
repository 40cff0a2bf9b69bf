//! Unit tests against a dense KKT solve written here (nalgebra DMatrix LU), finite differences
//! and the KKT conditions of the bounded problem.

#![allow(clippy::needless_range_loop)]

use nalgebra::{DMatrix, DVector};

use super::*;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn sym(&mut self) -> f64 {
        2.0 * self.next() - 1.0
    }
}

struct Data {
    b: usize,
    t: usize,
    x0: Vec<f64>,
    q: Vec<f64>,
    r: Vec<f64>,
    g: Vec<f64>,
    h: Vec<f64>,
    v: Vec<f64>,
    wb: Vec<f64>,
}

impl Data {
    fn random(b: usize, t: usize, seed: u64) -> Data {
        let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
        let mut d = Data {
            b,
            t,
            x0: vec![],
            q: vec![],
            r: vec![],
            g: vec![],
            h: vec![],
            v: vec![],
            wb: vec![],
        };
        for i in 0..b {
            d.x0.extend([
                rng.sym(),
                5.0 + 3.0 * rng.next(),
                rng.sym(),
                0.1 * rng.sym(),
            ]);
            d.wb.push(2.0 + 2.0 * rng.next());
            for _ in 0..t {
                // Q = MᵀM (PSD, full) with a zeroed diagonal entry on some problems.
                let m: Vec<f64> = (0..16).map(|_| rng.sym()).collect();
                for a in 0..4 {
                    for c in 0..4 {
                        let mut s = 0.0;
                        for j in 0..4 {
                            s += m[j * 4 + a] * m[j * 4 + c];
                        }
                        if i % 3 == 1 && (a == 2 || c == 2) {
                            s = 0.0;
                        }
                        d.q.push(s);
                    }
                }
                let (a, c, o) = (0.5 + rng.next(), 0.5 + rng.next(), 0.3 * rng.sym());
                d.r.extend([a, o, o, c]);
                d.g.extend((0..4).map(|_| rng.sym()));
                d.h.extend((0..2).map(|_| rng.sym()));
                d.v.push(if i % 4 == 2 { 0.0 } else { 8.0 * rng.next() });
            }
        }
        d
    }

    fn problem(&self) -> Problem<'_, f64> {
        Problem {
            batch: self.b,
            horizon: self.t,
            dt: 0.5,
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

/// Dense KKT of problem i, ridge-free (DESIGN's problem): returns (X, U) from an LU solve of the
/// full saddle-point system. The op's 1e-12 ridge moves the solution by ~1e-12 / λ_min(R).
fn dense(d: &Data, i: usize) -> (Vec<f64>, Vec<f64>) {
    let (t, dt) = (d.t, 0.5);
    let nz = 6 * t;
    let nc = 4 * t;
    let xi = |k: usize| 4 * k;
    let ui = |k: usize| 4 * t + 2 * k;
    let mut k_mat = DMatrix::<f64>::zeros(nz + nc, nz + nc);
    let mut rhs = DVector::<f64>::zeros(nz + nc);
    for k in 0..t {
        for a in 0..4 {
            for c in 0..4 {
                k_mat[(xi(k) + a, xi(k) + c)] = d.q[16 * (t * i + k) + 4 * a + c];
            }
            rhs[xi(k) + a] = -d.g[4 * (t * i + k) + a];
        }
        for a in 0..2 {
            for c in 0..2 {
                k_mat[(ui(k) + a, ui(k) + c)] = d.r[4 * (t * i + k) + 2 * a + c];
            }
            rhs[ui(k) + a] = -d.h[2 * (t * i + k) + a];
        }
    }
    let mut put = |row: usize, col: usize, v: f64| {
        k_mat[(nz + row, col)] += v;
        k_mat[(col, nz + row)] += v;
    };
    for a in 0..4 {
        put(a, xi(0) + a, 1.0);
        rhs[nz + a] = d.x0[4 * i + a];
    }
    for k in 0..t - 1 {
        let v = d.v[t * i + k];
        let mut am = DMatrix::<f64>::identity(4, 4);
        am[(0, 1)] = dt;
        am[(2, 3)] = dt * v;
        let mut bm = DMatrix::<f64>::zeros(4, 2);
        bm[(1, 0)] = dt;
        bm[(3, 1)] = dt * v / d.wb[i];
        let row = 4 * (k + 1);
        for a in 0..4 {
            put(row + a, xi(k + 1) + a, -1.0);
            for c in 0..4 {
                put(row + a, xi(k) + c, am[(a, c)]);
            }
            for c in 0..2 {
                put(row + a, ui(k) + c, bm[(a, c)]);
            }
        }
    }
    let sol = k_mat.lu().solve(&rhs).expect("dense KKT is regular");
    (
        sol.as_slice()[..4 * t].to_vec(),
        sol.as_slice()[4 * t..6 * t].to_vec(),
    )
}

fn rel(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    let den: f64 = b.iter().map(|y| y.abs()).fold(1e-300, f64::max);
    num / den
}

#[test]
fn matches_dense_kkt() {
    for t in [2usize, 7, 20] {
        let d = Data::random(8, t, t as u64);
        let s = solve(&d.problem(), None).unwrap();
        assert!(s.status.iter().all(|&v| v == STATUS_OK));
        for i in 0..d.b {
            let (x, u) = dense(&d, i);
            let e = rel(&s.x[4 * t * i..4 * t * (i + 1)], &x)
                .max(rel(&s.u[2 * t * i..2 * t * (i + 1)], &u));
            assert!(e < 1e-9, "T={t} problem {i}: rel err {e}");
        }
    }
}

/// f32 inputs are solved in f64: the result is the f64 solution of the f32-rounded problem up to
/// the output rounding (before, T = 20 was off by ~1e-4).
#[test]
fn f32_close_to_f64() {
    for t in [7, 20] {
        f32_close_to_f64_at(t);
    }
}

fn f32_close_to_f64_at(t: usize) {
    let mut d = Data::random(4, t, 3);
    let rt = |v: &mut Vec<f64>| v.iter_mut().for_each(|x| *x = f64::from(*x as f32));
    for v in [
        &mut d.x0, &mut d.q, &mut d.r, &mut d.g, &mut d.h, &mut d.v, &mut d.wb,
    ] {
        rt(v);
    }
    let s64 = solve(&d.problem(), None).unwrap();
    let c = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let (x0, q, r, g, h, v, wb) = (
        c(&d.x0),
        c(&d.q),
        c(&d.r),
        c(&d.g),
        c(&d.h),
        c(&d.v),
        c(&d.wb),
    );
    let p32 = Problem {
        batch: d.b,
        horizon: d.t,
        dt: 0.5f32,
        x0: &x0,
        q: &q,
        r: &r,
        g: &g,
        h: &h,
        v_ref: &v,
        wheelbase: &wb,
    };
    let s32 = solve(&p32, None).unwrap();
    let u32: Vec<f64> = s32.u.iter().map(|&x| x as f64).collect();
    let e = rel(&u32, &s64.u);
    assert!(e < 1e-6, "T={t}: rel err {e}");
}

/// L = Σ w_x·X + w_u·U with fixed random weights; checks every gradient by central differences.
fn check_grads(d: &Data, bounds: Option<&Bounds<'_, f64>>, tol: f64) {
    let (b, t) = (d.b, d.t);
    let mut rng = Rng(77);
    let wx: Vec<f64> = (0..b * t * 4).map(|_| rng.sym()).collect();
    let wu: Vec<f64> = (0..b * t * 2).map(|_| rng.sym()).collect();
    let loss = |d: &Data| {
        let s = solve(&d.problem(), bounds).unwrap();
        let lx: f64 = s.x.iter().zip(&wx).map(|(a, b)| a * b).sum();
        let lu: f64 = s.u.iter().zip(&wu).map(|(a, b)| a * b).sum();
        lx + lu
    };
    let s = solve(&d.problem(), bounds).unwrap();
    let gr = backward(&d.problem(), &s.view(), &wx, &wu).unwrap();
    let eps = 1e-6;
    type Field = fn(&mut Data) -> &mut Vec<f64>;
    let fields: [(&str, Field, &Vec<f64>); 7] = [
        ("x0", |d| &mut d.x0, &gr.x0),
        ("Q", |d| &mut d.q, &gr.q),
        ("R", |d| &mut d.r, &gr.r),
        ("g", |d| &mut d.g, &gr.g),
        ("h", |d| &mut d.h, &gr.h),
        ("v_ref", |d| &mut d.v, &gr.v_ref),
        ("wheelbase", |d| &mut d.wb, &gr.wheelbase),
    ];
    for (name, f, an) in fields {
        let n = f(&mut Data::random(0, 2, 0)).len().max(an.len());
        for j in (0..n).step_by(1 + n / 40) {
            let mut dp = Data::random(d.b, d.t, 0);
            for (dst, src) in [
                (&mut dp.x0, &d.x0),
                (&mut dp.q, &d.q),
                (&mut dp.r, &d.r),
                (&mut dp.g, &d.g),
                (&mut dp.h, &d.h),
                (&mut dp.v, &d.v),
                (&mut dp.wb, &d.wb),
            ] {
                dst.clone_from(src);
            }
            let mut dm = Data::random(d.b, d.t, 0);
            for (dst, src) in [
                (&mut dm.x0, &d.x0),
                (&mut dm.q, &d.q),
                (&mut dm.r, &d.r),
                (&mut dm.g, &d.g),
                (&mut dm.h, &d.h),
                (&mut dm.v, &d.v),
                (&mut dm.wb, &d.wb),
            ] {
                dst.clone_from(src);
            }
            f(&mut dp)[j] += eps;
            f(&mut dm)[j] -= eps;
            let fd = (loss(&dp) - loss(&dm)) / (2.0 * eps);
            let e = (fd - an[j]).abs() / (1.0 + fd.abs());
            assert!(e < tol, "{name}[{j}]: fd {fd} vs analytic {}", an[j]);
        }
    }
}

#[test]
fn gradients_unconstrained() {
    check_grads(&Data::random(3, 5, 11), None, 1e-6);
}

#[test]
fn gradients_with_active_bounds() {
    let mut d = Data::random(3, 5, 12);
    // A reward on acceleration drives the speed into its bound.
    for k in 0..3 * 5 {
        d.h[2 * k] -= 40.0;
    }
    let (lo, hi) = (vec![-0.3; 3 * 5 * 2], vec![0.4; 3 * 5 * 2]);
    let vmax: Vec<f64> = (0..3).map(|i| d.x0[4 * i + 1] + 0.3).collect();
    let bd = Bounds {
        v_max: Some(&vmax),
        u_min: Some(&lo),
        u_max: Some(&hi),
        max_iter: DEFAULT_MAX_ITER,
    };
    let s = solve(&d.problem(), Some(&bd)).unwrap();
    assert!(s.status.iter().all(|&v| v == STATUS_OK));
    let m = num_bound_slots(5);
    let speed_active = (0..3 * m).any(|j| s.active[j] != 0 && bound_slot_is_speed(5, j % m));
    assert!(speed_active, "a speed bound is active");
    assert!(s.active.iter().any(|&a| a != 0), "bounds are active");
    check_grads(&d, Some(&bd), 1e-5);
    // Without the stored condensed factor the backward pass re-forms it: same gradients.
    let (wx, wu) = (vec![0.3; 3 * 5 * 4], vec![-0.2; 3 * 5 * 2]);
    let g1 = backward(&d.problem(), &s.view(), &wx, &wu).unwrap();
    let view = SolutionView {
        cond: &[],
        ..s.view()
    };
    let g2 = backward(&d.problem(), &view, &wx, &wu).unwrap();
    assert!(rel(&g1.q, &g2.q) < 1e-12 && rel(&g1.v_ref, &g2.v_ref) < 1e-12);
}

/// KKT conditions of the bounded problem, from the dense Hessian of the condensed problem built by
/// finite differences of the cost (exact for a quadratic).
#[test]
fn bounded_solution_is_kkt() {
    let t = 7;
    let d = Data::random(6, t, 5);
    let (lo, hi) = (vec![-1.0; 6 * t * 2], vec![0.8; 6 * t * 2]);
    let vmax: Vec<f64> = (0..6).map(|i| d.x0[4 * i + 1] + 0.3).collect();
    let bd = Bounds {
        v_max: Some(&vmax),
        u_min: Some(&lo),
        u_max: Some(&hi),
        max_iter: DEFAULT_MAX_ITER,
    };
    let s = solve(&d.problem(), Some(&bd)).unwrap();
    for i in 0..d.b {
        assert_eq!(s.status[i], STATUS_OK);
        let u = &s.u[2 * t * i..2 * t * (i + 1)];
        let x = &s.x[4 * t * i..4 * t * (i + 1)];
        for k in 0..t {
            for a in 0..2 {
                assert!(u[2 * k + a] >= -1.0 - 1e-9 && u[2 * k + a] <= 0.8 + 1e-9);
            }
            if k >= 1 {
                assert!(
                    x[4 * k + 1].abs() <= vmax[i] + 1e-9,
                    "speed {}",
                    x[4 * k + 1]
                );
            }
        }
        // Cost as a function of U (states by rollout), and its gradient by central differences.
        let cost = |uu: &[f64]| {
            let mut xk = [
                d.x0[4 * i],
                d.x0[4 * i + 1],
                d.x0[4 * i + 2],
                d.x0[4 * i + 3],
            ];
            let mut c = 0.0;
            for k in 0..t {
                let q = &d.q[16 * (t * i + k)..];
                let r = &d.r[4 * (t * i + k)..];
                let (a, dl) = (uu[2 * k], uu[2 * k + 1]);
                for p in 0..4 {
                    for m in 0..4 {
                        c += 0.5 * xk[p] * q[4 * p + m] * xk[m];
                    }
                    c += d.g[4 * (t * i + k) + p] * xk[p];
                }
                c += 0.5 * (r[0] * a * a + (r[1] + r[2]) * a * dl + r[3] * dl * dl);
                c += 0.5 * RIDGE * (a * a + dl * dl);
                c += d.h[2 * (t * i + k)] * a + d.h[2 * (t * i + k) + 1] * dl;
                let v = d.v[t * i + k];
                xk = [
                    xk[0] + 0.5 * xk[1],
                    xk[1] + 0.5 * a,
                    xk[2] + 0.5 * v * xk[3],
                    xk[3] + 0.5 * v / d.wb[i] * dl,
                ];
            }
            c
        };
        let mut grad = vec![0.0; 2 * t];
        for j in 0..2 * t {
            let (mut up, mut um) = (u.to_vec(), u.to_vec());
            up[j] += 1e-5;
            um[j] -= 1e-5;
            grad[j] = (cost(&up) - cost(&um)) / 2e-5;
        }
        // Stationarity: grad = Σ u_i n_i with u_i ≥ 0 on active bounds (Goldfarb–Idnani sign).
        let m = num_bound_slots(t);
        let mu = &s.mu[m * i..m * (i + 1)];
        let act = &s.active[m * i..m * (i + 1)];
        let mut resid = grad.clone();
        for j in 0..m {
            if act[j] == 0 {
                continue;
            }
            assert!(mu[j] <= 1e-9, "dual sign at slot {j}: {}", mu[j]);
            match qp::kind(t, j) {
                Kind::Lower(c) => resid[c] += mu[j],
                Kind::Upper(c) => resid[c] -= mu[j],
                Kind::Speed(k, lower) => {
                    for jj in 0..k {
                        resid[2 * jj] += if lower { 0.5 } else { -0.5 } * mu[j];
                    }
                }
            }
        }
        let e = resid.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        assert!(e < 1e-5, "problem {i}: stationarity residual {e}");
    }
}

#[test]
fn iteration_cap_and_infeasible_are_reported() {
    let t = 7;
    let d = Data::random(2, t, 9);
    let (lo, hi) = (vec![-0.1; 2 * t * 2], vec![0.1; 2 * t * 2]);
    let vmax = vec![1.0; 2]; // v0 ≥ 5 m/s cannot get below 1 m/s with |a| ≤ 0.1
    let bd = Bounds {
        v_max: Some(&vmax),
        u_min: Some(&lo),
        u_max: Some(&hi),
        max_iter: DEFAULT_MAX_ITER,
    };
    let s = solve(&d.problem(), Some(&bd)).unwrap();
    assert!(s.status.iter().all(|&v| v == STATUS_INFEASIBLE));
    let bd1 = Bounds {
        v_max: None,
        max_iter: 1,
        ..bd
    };
    let s = solve(&d.problem(), Some(&bd1)).unwrap();
    assert!(s.status.contains(&STATUS_MAX_ITER));
}

#[test]
fn bad_input_is_an_error() {
    let d = Data::random(2, 3, 1);
    let mut p = d.problem();
    p.horizon = 1;
    assert!(solve(&p, None).is_err());
    let wb = vec![0.0, 1.0];
    let p = Problem {
        wheelbase: &wb,
        ..d.problem()
    };
    assert!(matches!(
        solve(&p, None),
        Err(Error::InvalidArgument {
            arg: "wheelbase",
            ..
        })
    ));
    let mut q = d.q.clone();
    q[3] = f64::NAN;
    let p = Problem {
        q: &q,
        ..d.problem()
    };
    assert!(matches!(
        solve(&p, None),
        Err(Error::NonFinite { arg: "Q", .. })
    ));
    for pos in [0, 9, q.len() - 1] {
        let mut q = d.q.clone();
        q[pos] = f64::NEG_INFINITY;
        let p = Problem {
            q: &q,
            ..d.problem()
        };
        assert!(solve(&p, None).is_err(), "inf at {pos}");
    }
    let (lo, hi) = (vec![1.0; 12], vec![0.0; 12]);
    let bd = Bounds {
        v_max: None,
        u_min: Some(&lo),
        u_max: Some(&hi),
        max_iter: 10,
    };
    assert!(matches!(
        solve(&d.problem(), Some(&bd)),
        Err(Error::InvalidArgument { arg: "u_min", .. })
    ));
}

#[test]
fn zero_speed_and_nearly_singular_r_stay_finite() {
    let mut d = Data::random(2, 7, 4);
    d.v.iter_mut().for_each(|v| *v = 0.0);
    for k in 0..2 * 7 {
        d.r[4 * k..4 * k + 4].copy_from_slice(&[1.0, 1.0, 1.0, 1.0 + 1e-12]);
    }
    let s = solve(&d.problem(), None).unwrap();
    assert!(s.status.iter().all(|&v| v == STATUS_OK));
    let ones_x = vec![1.0; d.b * 7 * 4];
    let ones_u = vec![1.0; d.b * 7 * 2];
    let gr = backward(&d.problem(), &s.view(), &ones_x, &ones_u).unwrap();
    for v in [&s.x, &s.u, &gr.q, &gr.r, &gr.v_ref, &gr.wheelbase, &gr.x0] {
        assert!(v.iter().all(|x| x.is_finite()));
    }
}

/// An infeasible problem (v0 = 40 m/s, v_max = 10, |a| ≤ 1) keeps finite outputs and gets zero
/// gradients, even with NaN incoming; the other problems' gradients are those of the batch
/// without it. A Hessian that is not PD gives the coasting rollout.
#[test]
fn unsolved_problems_get_zero_gradients() {
    let (b, t) = (3, 6);
    let mut d = Data::random(b, t, 21);
    d.x0[4 + 1] = 40.0;
    let vmax = vec![10.0; b];
    let (lo, hi) = (vec![-1.0; b * t * 2], vec![1.0; b * t * 2]);
    let bd = Bounds {
        v_max: Some(&vmax),
        u_min: Some(&lo),
        u_max: Some(&hi),
        max_iter: DEFAULT_MAX_ITER,
    };
    let s = solve(&d.problem(), Some(&bd)).unwrap();
    assert_eq!(s.status, vec![STATUS_OK, STATUS_INFEASIBLE, STATUS_OK]);
    assert!(s.x.iter().chain(&s.u).all(|v| v.is_finite()));
    let mut wx: Vec<f64> = (0..b * t * 4).map(|i| (i as f64 * 0.37).sin()).collect();
    let wu: Vec<f64> = (0..b * t * 2).map(|i| (i as f64 * 0.11).cos()).collect();
    let all = backward(
        &d.problem(),
        &SolutionView {
            status: &[],
            ..s.view()
        },
        &wx,
        &wu,
    )
    .unwrap();
    wx[4 * t + 3] = f64::NAN;
    let gr = backward(&d.problem(), &s.view(), &wx, &wu).unwrap();
    for (g, a, n) in [
        (&gr.q, &all.q, 16 * t),
        (&gr.x0, &all.x0, 4),
        (&gr.v_ref, &all.v_ref, t),
        (&gr.wheelbase, &all.wheelbase, 1),
    ] {
        assert!(g[n..2 * n].iter().all(|&v| v == 0.0));
        assert_eq!(&g[..n], &a[..n]);
        assert_eq!(&g[2 * n..], &a[2 * n..]);
    }
    assert_eq!(gr.adjoint_failed, vec![0; b]);

    let mut r = d.r.clone();
    r[4 * t..4 * t + 4].copy_from_slice(&[-1.0, 0.0, 0.0, -1.0]);
    let p = Problem {
        r: &r,
        ..d.problem()
    };
    let s = solve(&p, None).unwrap();
    assert_eq!(s.status[1], STATUS_NOT_PD);
    assert!(s.u[2 * t..4 * t].iter().all(|&v| v == 0.0));
    assert!(s.x.iter().all(|v| v.is_finite()));
}
