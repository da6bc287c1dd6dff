//! Checks of the guidance against finite-difference Jacobians of independent models and
//! against runs.

use super::sampled::*;
use super::servo::*;
use super::*;
use crate::config::Pump;
use crate::config::*;
use nalgebra::DMatrix;

fn fd_jacobian(n: usize, x: &[f64], scale: &[f64], f: &dyn Fn(&[f64], &mut [f64])) -> DMatrix<f64> {
    let mut f0 = vec![0.0; n];
    let mut f1 = vec![0.0; n];
    let mut f2 = vec![0.0; n];
    f(x, &mut f0);
    let mut xp = x.to_vec();
    let mut j = DMatrix::zeros(n, n);
    for c in 0..n {
        let h = 1e-6 * scale[c].max(x[c].abs());
        xp[c] = x[c] + h;
        f(&xp, &mut f1);
        xp[c] = x[c] - h;
        f(&xp, &mut f2);
        xp[c] = x[c];
        for r in 0..n {
            j[(r, c)] = (f1[r] - f2[r]) / (2.0 * h);
        }
    }
    j
}

fn eig_sorted(j: &DMatrix<f64>) -> Vec<Complex<f64>> {
    let mut e = balanced_eigenvalues(j);
    e.sort_by(|a, b| b.norm().total_cmp(&a.norm()));
    e
}

fn ssqrt(a: f64) -> f64 {
    a.signum() * a.abs().sqrt()
}

/// The servo plant and the backstepping-DOB law (docs/model.md), written out again here
/// (independent of the simulation code), on the states (x1, x2, x3, p[, r]). `v_ext` is the
/// velocity estimate, held fixed (Levant) or None (measured: v = x2).
fn servo_local(p: &Plant, m: &Model, g: &Gains, v_ext: Option<f64>, x: &[f64], dx: &mut [f64]) {
    let (x1, x2, x3, pp) = (x[0], x[1], x[2], x[3]);
    let rr = if x.len() > 4 { x[4] } else { 0.0 };
    let d3_hat = rr + g.l3 * x3;
    let v = v_ext.unwrap_or(x2);
    let (yd, yd1, yd2, yd3) = (0.01, 0.02, 0.0, 0.0);
    let d_hat = pp - g.l0 * m.m * v;
    let c1 = m.k - m.m * (g.k1 * g.k2 + 1.0);
    let c2 = m.b - m.m * (g.k1 + g.k2);
    let z1 = x1 - yd;
    let z2 = v - yd1 + g.k1 * z1;
    let (m12, m1k) = (m.m * (g.k1 + g.k2), m.m * (g.k1 * g.k2 + 1.0));
    let a2 = (c1 * x1 + c2 * v + d_hat + m.m * yd2 + m12 * yd1 + m1k * yd) / m.ap;
    let z3 = x3 - a2;
    let x2dot = (m.ap * x3 - m.k * x1 - m.b * v - d_hat) / m.m;
    let a2dot = (c1 * v + c2 * x2dot + m.m * yd3 + m12 * yd2 + m1k * yd1) / m.ap;
    let c4m = 4.0 * m.beta_e / m.vt;
    let phi = c4m * m.ap * v + c4m * m.ctl * x3 + a2dot - g.k3 * z3 - m.ap / m.m * z2 - d3_hat;
    let gm = c4m * m.cd * m.w * m.kv / m.rho.sqrt();
    let sg = if phi < 0.0 { -1.0 } else { 1.0 };
    let u = phi / (gm * (m.ps - sg * x3).max(g.eps * m.ps).sqrt());
    let xv = p.kv * u;
    let sx = if xv < 0.0 { -1.0 } else { 1.0 };
    let ql = p.cd * p.w * xv * ssqrt((p.ps - sx * x3) / p.rho);
    dx[0] = x2;
    dx[1] = (p.ap * x3 - p.k * x1 - p.b * x2 - 200.0) / p.m;
    dx[2] = 4.0 * p.beta_e / p.vt * (-p.ap * x2 - p.ctl * x3 + ql);
    dx[3] = g.l0 * (m.ap * x3 - m.k * x1 - m.b * v - pp + g.l0 * m.m * v);
    if x.len() > 4 {
        // the law's own valve model, as the simulation evaluates f3
        let ql_m = m.cd * m.w * m.kv * u * ssqrt((m.ps - sx * x3) / m.rho);
        let f3 = c4m * (-m.ap * v - m.ctl * x3 + ql_m);
        dx[4] = -g.l3 * (f3 + rr + g.l3 * x3);
    }
}

/// As T → 0 the one-period map of the sampled loop is I + T·A of the continuous loop: each
/// eigenvalue μ(T) is 1 + λT + O(T²) for an eigenvalue λ of `servo_loop_matrix` (the
/// remainder falls a hundredfold from T = 1e-6 to 1e-7 s).
#[test]
fn sampled_map_tends_to_the_continuous_loop() {
    let c = ServoConfig::paper();
    for (kind, measured) in [
        (ControllerKind::BacksteppingDob, false),
        (ControllerKind::BacksteppingDob, true),
        (ControllerKind::Pid, false),
    ] {
        let o = opts(kind, measured, 0.0);
        let (_, a) = servo_loop_matrix(&c.plant, &c.model, &c.gains, &o);
        let lam = balanced_eigenvalues(&a);
        let remainder = |l: &Complex<f64>, t: f64| {
            let m = sampled_loop_map(&c.plant, &c.model, &c.gains, &o, t).expect("a loop");
            let mu = balanced_eigenvalues(&m);
            assert_eq!(mu.len(), lam.len());
            let want = Complex::new(1.0, 0.0) + l * t;
            mu.iter()
                .map(|x| (x - want).norm())
                .fold(f64::INFINITY, f64::min)
        };
        for l in &lam {
            let (e6, e7) = (remainder(l, 1e-6), remainder(l, 1e-7));
            assert!(
                e6 < 0.05 * l.norm() * 1e-6,
                "{kind:?} {measured}: λ = {l}, {e6:e}"
            );
            assert!(
                e7 < e6 / 30.0 + 1e-11,
                "{kind:?} {measured}: λ = {l}, {e6:e} {e7:e}"
            );
        }
    }
}

/// The paper's law sampled: stable at 5e-4 s, unstable at 1.5e-3 s (past the Euler limit of
/// its error dynamics, 2/1700 s); a plant ten times stiffer than the law's model diverges
/// above about 1e-5 s (the held pressure pole near 2e5 1/s).
#[test]
fn sampled_loop_radius_brackets_the_runs() {
    let c = ServoConfig::paper();
    let o = opts(ControllerKind::BacksteppingDob, false, 0.0);
    let r = |p: &Plant, t: f64| sampled_loop_radius(p, &c.model, &c.gains, &o, t).unwrap();
    assert!(r(&c.plant, 5e-4) < 1.0);
    assert!(r(&c.plant, 1.5e-3) > 1.0);
    let mut stiff = c.plant;
    stiff.beta_e *= 10.0;
    stiff.vt /= 10.0;
    assert!(r(&stiff, 8e-6) < 1.0);
    assert!(r(&stiff, 2e-5) > 1.0);
}

fn opts(controller: ControllerKind, measured: bool, control_period: f64) -> ServoOptions {
    ServoOptions {
        controller,
        measured_velocity: measured,
        levant_order: 1,
        noise: 0.0,
        x3: 200.0 / 4.812e-4,
        xv: 2e-6,
        dt: 1e-5,
        control_period,
        pump: None,
        prefilter: None,
    }
}

/// Operating point of the local model: x1 = yd, x2 = ẏd, x3 = load, p with d̂ = 200.
fn op_state(g: &Gains, m: &Model) -> [f64; 4] {
    let v = 0.02;
    [0.01, v, 200.0 / 4.812e-4, 200.0 + g.l0 * m.m * v]
}

/// The estimates (integrated, non-homogeneous), fastest first, against the eigenvalues.
fn compare(modes: &[Mode], e: &[Complex<f64>], tol: f64) {
    let est: Vec<Complex<f64>> = modes
        .iter()
        .filter(|m| m.kind != ModeKind::Homogeneous && m.sampled.is_none())
        .map(|m| m.lambda)
        .collect();
    let got: Vec<Complex<f64>> = e.iter().filter(|l| l.im >= 0.0).copied().collect();
    assert_eq!(est.len(), got.len(), "{est:?} vs {got:?}");
    for (a, b) in est.iter().zip(&got) {
        assert!((a - b).norm() <= tol * b.norm(), "{a} vs {b}");
    }
}

fn show(what: &str, e: &[Complex<f64>], modes: &[Mode]) {
    eprintln!(
        "{what}: Jacobian eigenvalues {:?}",
        e.iter()
            .map(|l| format!("{:.1}{:+.1}i", l.re, l.im))
            .collect::<Vec<_>>()
    );
    for md in modes {
        eprintln!(
            "  {:<90} λ = {:.1} {:+.1}i",
            md.name, md.lambda.re, md.lambda.im
        );
    }
}

#[test]
fn servo_levant_loop_matches_the_jacobian() {
    for (beta_scale, l3) in [(1.0, 0.0), (100.0, 0.0), (1.0, 500.0)] {
        let mut p = Plant::default();
        p.beta_e *= beta_scale;
        let mut m = Model::default();
        m.beta_e *= beta_scale;
        let g = Gains {
            l3,
            ..Gains::default()
        };
        let x = op_state(&g, &m);
        let n = if l3 > 0.0 { 5 } else { 4 };
        let xs = [x[0], x[1], x[2], x[3], -l3 * x[2]];
        let sc = [0.01, 0.01, 1e6, 100.0, 1e6];
        let j = fd_jacobian(n, &xs[..n], &sc, &|x, dx| {
            servo_local(&p, &m, &g, Some(0.02), x, dx)
        });
        let e = eig_sorted(&j);
        let modes = servo_modes(
            &p,
            &m,
            &g,
            &opts(ControllerKind::BacksteppingDob, false, 0.0),
        );
        show(
            &format!("levant velocity, βe ×{beta_scale}, l3 = {l3}"),
            &e,
            &modes,
        );
        compare(&modes, &e, 0.01);
    }
}

#[test]
fn servo_measured_velocity_is_the_error_dynamics() {
    let (p, m, g) = (Plant::default(), Model::default(), Gains::default());
    let x = op_state(&g, &m);
    let j = fd_jacobian(4, &x, &[0.01, 0.01, 1e6, 100.0], &|x, dx| {
        servo_local(&p, &m, &g, None, x, dx)
    });
    let e = eig_sorted(&j);
    let modes = servo_modes(
        &p,
        &m,
        &g,
        &opts(ControllerKind::BacksteppingDob, true, 0.0),
    );
    show("measured velocity", &e, &modes);
    compare(&modes, &e, 0.01);
    // exact states: the loop is the error system (docs/model.md) plus the DOB, −l0
    let loop_modes: Vec<&Mode> = modes
        .iter()
        .filter(|m| m.kind != ModeKind::Homogeneous)
        .collect();
    assert_eq!(loop_modes.len(), 4);
    for md in loop_modes {
        assert!(
            md.name.starts_with("error dynamics") || md.name.starts_with("force DOB"),
            "{}",
            md.name
        );
    }
}

#[test]
fn servo_held_control_is_the_open_loop_plant() {
    // control_period > 0: between samples u is held, so the integrator sees the plant
    let p = Plant::default();
    let xv = 2e-6;
    let x3 = 200.0 / p.ap;
    let f = |x: &[f64], dx: &mut [f64]| {
        let ql = p.cd * p.w * xv * ssqrt((p.ps - x[2]) / p.rho);
        dx[0] = x[1];
        dx[1] = (p.ap * x[2] - p.k * x[0] - p.b * x[1] - 200.0) / p.m;
        dx[2] = 4.0 * p.beta_e / p.vt * (-p.ap * x[1] - p.ctl * x[2] + ql);
    };
    let j = fd_jacobian(3, &[0.0, 0.0, x3], &[0.01, 0.01, 1e6], &f);
    let e = eig_sorted(&j);
    let mut o = opts(ControllerKind::BacksteppingDob, false, 1e-4);
    o.xv = xv;
    o.x3 = x3;
    let modes = servo_modes(&p, &Model::default(), &Gains::default(), &o);
    show("u held", &e, &modes);
    compare(&modes, &e, 1e-3);
    let oil = modes
        .iter()
        .find(|m| m.name.starts_with("oil column"))
        .unwrap();
    // the closed forms: ω_h and the (x2, x3) block with the pressure pole on its diagonal
    assert!((hydraulic_frequency(&p) - oil.magnitude()).abs() / oil.magnitude() < 0.01);
    let c4 = 4.0 * p.beta_e / p.vt;
    let [l, _] = pair(
        -p.b / p.m,
        p.ap / p.m,
        -c4 * p.ap,
        pressure_pole(&p, x3, xv),
    );
    assert!((l - oil.lambda).norm() < 1e-3 * l.norm());
    assert!(oil.damping() < 0.1, "lightly damped: {}", oil.damping());
    // the observers and the law are sampled
    assert!(modes
        .iter()
        .any(|m| m.name.contains("l0") && m.sampled == Some(1e-4)));
}

#[test]
fn servo_pid_loop_matches_the_jacobian() {
    let p = Plant::default();
    let g = Gains::default();
    let x3 = 200.0 / p.ap;
    // x1, x2, x3, derivative filter, integral; yd = 0
    let f = |x: &[f64], dx: &mut [f64]| {
        let e = -x[0];
        let deriv = (e - x[3]) / g.tf;
        let u = g.kp * e + g.ki * x[4] + g.kd * deriv;
        let ql = p.cd * p.w * p.kv * u * ssqrt((p.ps - x[2]) / p.rho);
        dx[0] = x[1];
        dx[1] = (p.ap * x[2] - p.k * x[0] - p.b * x[1] - 200.0) / p.m;
        dx[2] = 4.0 * p.beta_e / p.vt * (-p.ap * x[1] - p.ctl * x[2] + ql);
        dx[3] = deriv;
        dx[4] = e;
    };
    let j = fd_jacobian(
        5,
        &[0.0, 0.0, x3, 0.0, 0.0],
        &[0.01, 0.01, 1e6, 0.01, 0.01],
        &f,
    );
    let e = eig_sorted(&j);
    let mut o = opts(ControllerKind::Pid, false, 0.0);
    o.xv = 0.0;
    let modes = servo_modes(&p, &Model::default(), &g, &o);
    show("PID", &e, &modes);
    compare(&modes, &e, 1e-3);
    assert!(modes.iter().any(|m| m.name.starts_with("oil column")));
    assert!(modes
        .iter()
        .any(|m| m.name.starts_with("PID derivative filter")));
}

#[test]
fn predicted_limit_holds_for_the_nonlinear_loop() {
    // the local closed loop (βe ×100, velocity estimate held) stepped by RK4 just inside and
    // just outside the radius (no safety factor), and by the implicit method far outside
    let mut p = Plant::default();
    p.beta_e *= 100.0;
    let mut m = Model::default();
    m.beta_e *= 100.0;
    let g = Gains::default();
    let modes = servo_modes(
        &p,
        &m,
        &g,
        &opts(ControllerKind::BacksteppingDob, false, 0.0),
    );
    let gd = assess(modes, Method::Rk4, 1e-5);
    let lim = gd.limit(Method::Rk4).dt_max / SAFETY;
    let x0 = op_state(&g, &m);
    let f = |x: &[f64], dx: &mut [f64]| servo_local(&p, &m, &g, Some(0.02), x, dx);
    let rk4 = |dt: f64, steps: usize| -> f64 {
        let mut x = x0.to_vec();
        x[2] += 1e3;
        let (mut k1, mut k2, mut k3, mut k4, mut t) =
            ([0.0; 4], [0.0; 4], [0.0; 4], [0.0; 4], [0.0; 4]);
        let mut worst: f64 = 0.0;
        for _ in 0..steps {
            f(&x, &mut k1);
            for i in 0..4 {
                t[i] = x[i] + 0.5 * dt * k1[i];
            }
            f(&t, &mut k2);
            for i in 0..4 {
                t[i] = x[i] + 0.5 * dt * k2[i];
            }
            f(&t, &mut k3);
            for i in 0..4 {
                t[i] = x[i] + dt * k3[i];
            }
            f(&t, &mut k4);
            for i in 0..4 {
                x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
            let dev = (x[2] - x0[2]).abs();
            worst = if dev.is_finite() {
                worst.max(dev)
            } else {
                f64::INFINITY
            };
        }
        worst
    };
    let (inside, outside) = (rk4(0.95 * lim, 3000), rk4(1.05 * lim, 3000));
    eprintln!("nonlinear loop, RK4 radius {lim:.3e} s: max |x3 − x3op| at 0.95× = {inside:.2e} Pa, at 1.05× = {outside:.2e} Pa");
    assert!(inside < 1e6, "{inside}");
    assert!(outside > 1e9, "{outside}");
    // the implicit method at dt = 1e-3 (7× the RK4 radius) stays bounded
    let mut sys = crate::solve::sdirk::FnSystem {
        n: 4,
        f: |_t: f64, _l: bool, x: &[f64], dx: &mut [f64]| f(x, dx),
    };
    let mut st = crate::solve::sdirk::Sdirk::new(4, crate::solve::sdirk::Options::default());
    st.set_scale(&[0.01, 0.01, 1e6, 100.0]);
    let mut x = x0.to_vec();
    x[2] += 1e3;
    let mut worst: f64 = 0.0;
    for i in 0..300 {
        st.step(&mut sys, i as f64 * 1e-3, 1e-3, &mut x).unwrap();
        worst = worst.max((x[2] - x0[2]).abs());
    }
    eprintln!(
        "implicit at dt = 1e-3: max |x3 − x3op| = {worst:.2e} Pa, {:?}",
        st.totals()
    );
    assert!(worst < 1e6);
}

#[test]
fn stability_radii() {
    let re = Complex::new(-1.0, 0.0);
    let im = Complex::new(0.0, 1.0);
    assert!((stability_radius(Method::Euler, re) - 2.0).abs() < 1e-12);
    assert_eq!(stability_radius(Method::Euler, im), 0.0);
    assert!((stability_radius(Method::Rk4, re) - 2.785).abs() < 1e-3);
    assert!((stability_radius(Method::Rk4, im) - 8f64.sqrt()).abs() < 1e-6);
    assert_eq!(stability_radius(Method::Implicit, im), f64::INFINITY);
    // Euler on a damped pair: r = 2ζ
    let z = Complex::new(-0.1, (1.0f64 - 0.01).sqrt());
    assert!((stability_radius(Method::Euler, z) - 0.2).abs() < 1e-12);
}

#[test]
fn rk4_limit_is_where_the_oil_column_blows_up() {
    // open-loop plant (x2, x3) at its own limit: 0.98× stays bounded, 1.02× grows
    let p = Plant::default();
    let c4 = 4.0 * p.beta_e / p.vt;
    let a = [[-p.b / p.m, p.ap / p.m], [-c4 * p.ap, -c4 * p.ctl]];
    let [l, _] = pair(a[0][0], a[0][1], a[1][0], a[1][1]);
    let r = stability_radius(Method::Rk4, l / l.norm());
    let dt_lim = r / l.norm();
    let grow = |dt: f64| {
        let f = |x: [f64; 2]| {
            [
                a[0][0] * x[0] + a[0][1] * x[1],
                a[1][0] * x[0] + a[1][1] * x[1],
            ]
        };
        let mut x = [0.0, 1e6];
        let n0 = (x[0] * c4 * p.ap).hypot(x[1]);
        for _ in 0..2_000 {
            let k1 = f(x);
            let k2 = f([x[0] + 0.5 * dt * k1[0], x[1] + 0.5 * dt * k1[1]]);
            let k3 = f([x[0] + 0.5 * dt * k2[0], x[1] + 0.5 * dt * k2[1]]);
            let k4 = f([x[0] + dt * k3[0], x[1] + dt * k3[1]]);
            for i in 0..2 {
                x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
        }
        (x[0] * c4 * p.ap).hypot(x[1]) / n0
    };
    let (below, above) = (grow(0.98 * dt_lim), grow(1.02 * dt_lim));
    eprintln!("RK4 on the open-loop oil column: limit {dt_lim:.3e} s; growth over 2000 steps at 0.98×: {below:.2e}, at 1.02×: {above:.2e}");
    assert!(below < 1.0 && above > 1e3);
}

#[test]
fn verdicts_and_messages() {
    // the paper's run: RK4 at 1e-5 is far inside every limit
    let c = ServoConfig::paper();
    let gd = servo_guidance(&c);
    eprintln!("paper: {}", gd.message);
    for m in &gd.modes {
        eprintln!(
            "  {:<80} λ = {:.1} {:+.1}i",
            m.name, m.lambda.re, m.lambda.im
        );
    }
    for l in &gd.limits {
        eprintln!("  limit {:?}: {:.3e}", l.method, l.dt_max);
    }
    assert_eq!(gd.verdict, Verdict::Ok);
    assert!(gd.limit(Method::Rk4).dt_max > 1e-4);
    assert_eq!(gd.limit(Method::Implicit).dt_max, f64::INFINITY);
    // a stiffer oil column (βe ×100: ω_h ≈ 16400 rad/s) at dt = 1e-3
    let mut c = ServoConfig::paper();
    c.plant.beta_e *= 100.0;
    c.model.beta_e *= 100.0;
    c.sim.dt = 1e-3;
    let gd = servo_guidance(&c);
    eprintln!("βe ×100, dt = 1e-3: {}", gd.message);
    assert_eq!(gd.verdict, Verdict::Unstable);
    assert!(
        gd.message.contains("exceeds the rk4 stability limit") && gd.message.contains("oil column")
    );
    assert!(gd.message.contains("use method = \"implicit\""));
    let lim = gd.limit(Method::Rk4).dt_max;
    assert!(lim > 5e-5 && lim < 2e-4, "{lim}");
    // implicit: no stability limit; the oscillation is resolved poorly at 1e-3
    c.sim.method = Method::Implicit;
    let gd = servo_guidance(&c);
    eprintln!("βe ×100, implicit, dt = 1e-3: {}", gd.message);
    assert_eq!(gd.verdict, Verdict::Inaccurate);
    // sampled control: DOB by Euler at the period; l0 = 1490 allows T < 0.8·2/1490
    let mut c = ServoConfig::paper();
    c.sim.control_period = 2e-3;
    c.sim.dt = 1e-5;
    let gd = servo_guidance(&c);
    eprintln!("control_period = 2e-3: {}", gd.message);
    assert_eq!(gd.verdict, Verdict::Unstable);
    assert!(gd
        .message
        .contains("control_period = 2.0e-3 exceeds the Euler limit"));
    // Euler on the lightly damped held-u oil column: limit 0.8·2ζ/ω
    let mut c = ServoConfig::paper();
    c.sim.control_period = 1e-4;
    c.sim.method = Method::Euler;
    c.sim.dt = 1e-4;
    let gd = servo_guidance(&c);
    eprintln!("euler, u held, dt = 1e-4: {}", gd.message);
    assert_eq!(gd.verdict, Verdict::Unstable);
    let lim = gd.limit(Method::Euler).dt_max;
    let oil = &gd.modes[gd.limit(Method::Euler).mode.unwrap()];
    assert!((lim - SAFETY * 2.0 * oil.damping() / oil.magnitude()).abs() < 1e-12 * lim.max(1.0));
    // pump-fed: the supply node
    let mut c = ServoConfig::paper();
    c.structure.supply = SupplyModel::Pump;
    c.pump = Pump {
        vs: 1e-6,
        ..Pump::default()
    };
    let gd = servo_guidance(&c);
    assert!(gd.modes.iter().any(|m| m.name.starts_with("supply node")));
}

#[test]
fn non_finite_matrices_end_with_nan_eigenvalues() {
    // inf row sums once made balance() double forever; nalgebra's Schur iterates without a bound
    for bad in [f64::INFINITY, f64::NAN, 1e300] {
        let a = DMatrix::from_row_slice(
            3,
            3,
            &[bad, 1.0, 0.0, -1.0, -bad, 1e300, 0.0, -1e-300, 5e-324],
        );
        let e = balanced_eigenvalues(&a);
        assert_eq!(e.len(), 3);
        if !bad.is_finite() {
            assert!(e.iter().all(|l| l.re.is_nan()));
        }
    }
}
