//! The sampled-data loop: the law held over a control period T while the plant runs, the
//! observers by Euler at T; its one-period map and the largest period that keeps it stable; and
//! the servo's verdict ([`servo_guidance`]), the continuous modes joined with that check. The
//! verdict's map for a lab loop is [`crate::solve::jacobian::sampled_map`] (the core's one
//! Jacobian, which `ehpy.linearize` reads too); the closed form here ([`sampled_loop_map`], the
//! load-pressure plant only) is its test oracle and still the load-pressure plant's map.

use super::eigen::{balance, balanced_eigenvalues};
use super::servo::{lab_modes, servo_loop_matrix, servo_modes, Loop, ServoOptions};
use super::{assess, Guidance, Verdict};
use crate::config::{ControllerKind, Cylinder, Gains, Model, Plant, ServoConfig};
use crate::solve::jacobian::{self, spectral_radius, ServoLinear};
use nalgebra::DMatrix;

/// The sampled-data loop over one control period T (docs/numerics.md): u_k is the law, linearised, at
/// the samples, held while the plant runs (the exact transition of the held plant over T), and
/// the observer states take one Euler step of T. Returns the one-period map, in balanced
/// coordinates (its eigenvalues are the loop's), or None when nothing sampled feeds back.
pub fn sampled_loop_map(
    plant: &Plant,
    model: &Model,
    g: &Gains,
    o: &ServoOptions,
    t: f64,
) -> Option<DMatrix<f64>> {
    if t <= 0.0 {
        return None;
    }
    let cont = ServoOptions {
        control_period: 0.0,
        ..o.clone()
    };
    let (kind, ac) = servo_loop_matrix(plant, model, g, &cont);
    if kind == Loop::Plant {
        return None;
    }
    let held = ServoOptions {
        control_period: t,
        ..o.clone()
    };
    let (_, ap) = servo_loop_matrix(plant, model, g, &held);
    let (kq, _) = crate::model::valve::coefficients(plant, o.x3, o.xv);
    let b = 4.0 * plant.beta_e / plant.vt * kq * plant.kv;
    if b == 0.0 || !b.is_finite() {
        return None;
    }
    let n = ac.nrows();
    // the law's share of ẋ3 in the continuous loop is b·u: u = K·(states)
    let k: Vec<f64> = (0..n)
        .map(|j| (ac[(2, j)] - if j < 3 { ap[(2, j)] } else { 0.0 }) / b)
        .collect();
    // x1 is in metres and x3 in pascals: work in the balanced coordinates of the loop
    let (acb, d) = balance(&ac);
    let mut aug = DMatrix::zeros(4, 4);
    for i in 0..3 {
        for j in 0..3 {
            aug[(i, j)] = ap[(i, j)] * d[j] / d[i];
        }
    }
    aug[(2, 3)] = b / d[2];
    // [[Φ, Γ], [0, 1]] = exp([[A, b], [0, 0]]·T)
    let e = (aug * t).exp();
    let mut m = DMatrix::zeros(n, n);
    for i in 0..n {
        for j in 0..n {
            m[(i, j)] = if i < 3 {
                let phi = if j < 3 { e[(i, j)] } else { 0.0 };
                phi + e[(i, 3)] * k[j] * d[j]
            } else {
                f64::from(u8::from(i == j)) + t * acb[(i, j)]
            };
        }
    }
    Some(m)
}

/// Spectral radius of [`sampled_loop_map`] at period `t` (> 1: the sampled loop diverges).
pub fn sampled_loop_radius(
    plant: &Plant,
    model: &Model,
    g: &Gains,
    o: &ServoOptions,
    t: f64,
) -> Option<f64> {
    let m = drop_unused_states(sampled_loop_map(plant, model, g, o, t)?);
    // a NaN eigenvalue (the analysis gave up) must not read as stable
    Some(
        balanced_eigenvalues(&m)
            .iter()
            .map(|l| l.norm())
            .fold(0.0, |a, b| if b.is_nan() { f64::NAN } else { a.max(b) }),
    )
}

/// The map without the law's states that nothing reads (e.g. a PID's integral with ki = 0): such a
/// state only accumulates, its eigenvalue 1 is no divergence of the loop.
fn drop_unused_states(mut m: DMatrix<f64>) -> DMatrix<f64> {
    loop {
        let n = m.nrows();
        let unused = (3..n).find(|&j| (0..n).all(|i| i == j || m[(i, j)] == 0.0));
        match unused {
            Some(j) => m = m.remove_row(j).remove_column(j),
            None => return m,
        }
    }
}

/// Scan of [`largest_stable_period`]: from t·SCAN_FROM up to t, STEP apart.
pub(crate) const SCAN_FROM: f64 = 1e-3;
pub(crate) const STEP: f64 = 1.02;

/// The largest period up to `t` below which `stable` holds all the way down (a log scan from
/// t·SCAN_FROM), or None when it fails at the shortest period.
fn scan_up(t: f64, stable: impl Fn(f64) -> bool) -> Option<f64> {
    let mut best = None;
    let mut tt = t * SCAN_FROM;
    while tt < t && stable(tt) {
        best = Some(tt);
        tt *= STEP;
    }
    if tt >= t && stable(t) {
        best = Some(t);
    }
    best
}

/// Modes and verdict for a servo run as configured; a sampled law is also checked as the
/// sampled-data loop it is ([`loop_radius`]).
pub fn servo_guidance(c: &ServoConfig) -> Guidance {
    let o = ServoOptions::from_config(c);
    let mut modes = servo_modes(&c.plant, &c.model, &c.gains, &o);
    modes.extend(lab_modes(c));
    modes.sort_by(|a, b| b.magnitude().total_cmp(&a.magnitude()));
    let mut g = assess(modes, c.sim.method, c.sim.dt);
    let t = o.control_period;
    let sampled = if t > 0.0 { loop_radius(c, &o, t) } else { None };
    if let Some((rho, safe)) = sampled {
        g.sampled_loop = Some((rho, safe));
        // stable at t but not at some shorter period: an island between resonances of the
        // held plant, which the nonlinear loop does not keep
        let island = rho < 1.0 && safe.is_none_or(|s| s < t / STEP);
        if rho >= 1.0 || island {
            // control_period is a multiple of dt
            let dt = c.sim.dt;
            let fix = match safe {
                None => format!("no period down to {:.1e} is stable", t * SCAN_FROM),
                Some(s) if s >= dt => {
                    format!("use control_period <= {:.1e}", (s / dt).floor() * dt)
                }
                Some(s) => format!(
                    "only periods below {s:.1e} are stable, shorter than dt = {dt:.1e}: run the law continuously (control_period = 0) or refine dt"
                ),
            };
            let what = if island {
                format!(
                    "is stable at this period ({rho:.3}) only in a window: shorter periods diverge"
                )
            } else {
                format!("diverges (spectral radius {rho:.3} > 1)")
            };
            g.warnings.insert(
                0,
                format!(
                    "control_period = {t:.1e}: the sampled loop (the plant over one period with u held, the law and observers updated once a period) {what}; {fix}"
                ),
            );
            // the lab effects' own divergence is said, not refused: the built-in lab-servo
            // rings at its ~260 Hz limit cycle by design (docs/numerics.md)
            let core_holds = !island
                && lab_loop(c)
                && loop_radius(&load_pressure_core(c), &o, t).is_none_or(|(r, _)| r < 1.0);
            if core_holds {
                g.warnings[0].push_str(
                    " (with the lab plant's servo valve, chambers, friction and delay; the load-pressure plant alone is stable here, so the run is not refused: expect it to ring)",
                );
                if g.verdict == Verdict::Ok {
                    g.verdict = Verdict::Inaccurate;
                }
            } else {
                g.verdict = Verdict::Unstable;
            }
            g.message = g.warnings.join("; ");
        }
    }
    g
}

/// The sampled loop's spectral radius at period `t` and the largest period below which it is
/// stable all the way down, at the guidance's operating point; None when nothing sampled feeds
/// back. A lab loop ([`lab_loop`]) from the core's one Jacobian, the one `ehpy.linearize` reads
/// for it; the load-pressure plant from its closed form, as `ehpy.linearize` does (the two
/// agree to 1e-7 where the held u is the law's own, `solve/jacobian/tests.rs`).
fn loop_radius(c: &ServoConfig, o: &ServoOptions, t: f64) -> Option<(f64, Option<f64>)> {
    if !lab_loop(c) {
        let rho = sampled_loop_radius(&c.plant, &c.model, &c.gains, o, t)?;
        return Some((
            rho,
            largest_stable_period(&c.plant, &c.model, &c.gains, o, t),
        ));
    }
    let lin = loop_linear(c, o)?;
    let radius = |tt: f64| spectral_radius(&jacobian::sampled_map(c, &lin, tt));
    Some((radius(t), scan_up(t, |tt| radius(tt) < 1.0)))
}

/// The largest period up to `t` below which the closed-form sampled loop is stable all the way
/// down (a log scan), or None when even the shortest period scanned is unstable.
pub(crate) fn largest_stable_period(
    plant: &Plant,
    model: &Model,
    g: &Gains,
    o: &ServoOptions,
    t: f64,
) -> Option<f64> {
    scan_up(t, |tt| {
        sampled_loop_radius(plant, model, g, o, tt).is_some_and(|r| r < 1.0)
    })
}

/// Whether the loop has what the paper's load-pressure plant leaves out: two chambers, a
/// second-order spool, friction or the DSP's delay.
pub fn lab_loop(c: &ServoConfig) -> bool {
    let p = &c.plant;
    c.structure.cylinder == Cylinder::TwoChamber
        || p.valve_wn > 0.0
        || p.fc > 0.0
        || p.fs > 0.0
        || c.structure.delay > 0
}

/// The configuration without the lab effects of [`lab_loop`]: the load-pressure plant on the
/// same parameters (plant.ap, vt, ctl), a static valve, no friction, no delay.
fn load_pressure_core(c: &ServoConfig) -> ServoConfig {
    let mut c = c.clone();
    c.structure.cylinder = Cylinder::LoadPressure;
    c.structure.delay = 0;
    c.plant.valve_wn = 0.0;
    c.plant.fc = 0.0;
    c.plant.fs = 0.0;
    c
}

/// The loop in measurement form at the guidance's operating point
/// ([`jacobian::bare_state`]), or None when nothing sampled feeds back (no law, or u at its
/// limit there).
pub fn loop_linear(c: &ServoConfig, o: &ServoOptions) -> Option<ServoLinear> {
    if c.structure.controller == ControllerKind::None {
        return None;
    }
    let (x, u) = jacobian::bare_state(c, o.x3, o.xv);
    if u.abs() >= c.plant.u_max {
        return None;
    }
    let lin = jacobian::servo_linear(c, 0.0, &x, u, 0.0);
    let finite = lin.a.iter().chain(lin.km.iter()).all(|v| v.is_finite());
    finite.then_some(lin)
}
