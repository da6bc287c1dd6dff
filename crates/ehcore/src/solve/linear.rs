//! Linear analysis of the servo: the loop matrices the step-size guidance builds
//! ([`servo_loop_matrix`], [`sampled_loop_map`]) at an operating point chosen by the caller (a
//! point of the run's own trajectory), and the closed loop's own right-hand side, against which
//! the linearisation is checked by finite differences. [`plant_rhs`] (the plant with u held)
//! and [`law_at_sample`] (the law and its observers' rates from given measurements) are the two
//! halves of that right-hand side, from the same code the runs use: the Python front
//! linearises them by finite differences, so that every plant and law stays written once.

use crate::closed_loop::{ix, Ctl, Group, NX};
use crate::config::ServoConfig;
use crate::lanes::V;
use crate::solve::guidance::{sampled_loop_map, servo_loop_matrix, Loop, ServoOptions};
use nalgebra::DMatrix;

/// The matrices returned here (the bindings need no nalgebra of their own).
pub type Matrix = DMatrix<f64>;

/// Names of the closed loop's state vector, in the order of [`closed_loop_rhs`].
pub const STATES: [&str; NX] = [
    "x1", "x2", "x3", "xv", "z0", "z1", "z2", "p", "r", "ps", "f0", "f1", "f2", "f3", "pi", "pd",
    "pb", "xvd",
];

/// The guidance's options at load pressure `x3` and spool opening `xv`, with v̂ = x2 (the
/// differentiator has no derivative at e = 0) and the given control period.
fn options(c: &ServoConfig, x3: f64, xv: f64, control_period: f64) -> ServoOptions {
    ServoOptions {
        x3,
        xv,
        measured_velocity: true,
        control_period,
        ..ServoOptions::from_config(c)
    }
}

/// The loop with the law inside the right-hand side (continuous control) and the plant with u
/// held, both linearised at (x3, xv). The state order of the first is that of
/// [`servo_loop_matrix`]: (x1, x2, x3), then p and r (backstepping with its DOBs) or the PID's
/// derivative filter and integral; the second is (x1, x2, x3).
pub fn loop_matrices(c: &ServoConfig, x3: f64, xv: f64) -> (Loop, DMatrix<f64>, DMatrix<f64>) {
    let (kind, closed) = servo_loop_matrix(&c.plant, &c.model, &c.gains, &options(c, x3, xv, 0.0));
    let (_, held) = servo_loop_matrix(&c.plant, &c.model, &c.gains, &options(c, x3, xv, 1.0));
    (kind, closed, held)
}

/// The one-period map of the sampled loop at period `t` (in the guidance's balanced
/// coordinates: its eigenvalues are the loop's), or None when nothing sampled feeds back.
pub fn sampled_map(c: &ServoConfig, x3: f64, xv: f64, t: f64) -> Option<DMatrix<f64>> {
    sampled_loop_map(&c.plant, &c.model, &c.gains, &options(c, x3, xv, t), t)
}

/// The closed loop's derivatives of every state (see [`STATES`]) at (t, x) without noise, the
/// law evaluated at x; `inputs` replaces the reference (yd, ẏd, ÿd, yd‴) and the load force d.
/// Returns the derivatives and u.
pub fn closed_loop_rhs(
    c: &ServoConfig,
    t: f64,
    x: &[f64; NX],
    inputs: Option<([f64; 4], f64)>,
) -> ([f64; NX], f64) {
    let g = Group::<1>::new([c]);
    let xs = x.map(|v| V([v]));
    let inputs = inputs.map(|(r, d)| (r.map(|v| V([v])), V([d])));
    let (dx, u) = g.derivatives(t, &xs, inputs);
    (dx.map(|v| v.0[0]), u.0[0])
}

/// The plant's derivatives at (t, x) with u held (the law is not evaluated; the entries of the
/// controller states are 0), load force `d`; the flow disturbance is the scenario's at t.
pub fn plant_rhs(c: &ServoConfig, t: f64, x: &[f64; NX], u: f64, d: f64) -> [f64; NX] {
    // the held u is read only when the structure is sampled: give it a period if it has none
    let mut c = c.clone();
    if c.sim.control_steps() == 0 {
        c.sim.control_period = c.sim.dt;
    }
    let g = Group::<1>::new([&c]);
    let xs = x.map(|v| V([v]));
    let mut sig = g.sig_exact(t, &xs);
    sig.d = V([d]);
    let held = Ctl {
        u: V([u]),
        ..Ctl::default()
    };
    let mut dx = [V([0.0]); NX];
    g.rhs::<0, true>(t, false, &xs, &sig, V([0.0]), Some(&held), &mut dx);
    dx.map(|v| v.0[0])
}

/// The law at one evaluation from the measurements `meas` = (y, the load pressure it sees, the
/// velocity x2 it reads when `velocity = "measured"`) and the controller states in `x`, with
/// the reference (yd, ẏd, ÿd, yd‴) (None: the scenario's at t): u (before the limit) and the rates of the controller
/// states (the other entries 0), and the reference it used. With a control period this is the sample's law, whose rates
/// the run applies by one Euler step; without, the law inside the right-hand side.
pub fn law_at_sample(
    c: &ServoConfig,
    t: f64,
    x: &[f64; NX],
    meas: [f64; 3],
    refs: Option<[f64; 4]>,
) -> (f64, [f64; NX], [f64; 4]) {
    let g = Group::<1>::new([c]);
    let mut xs = x.map(|v| V([v]));
    xs[ix::X2] = V([meas[2]]);
    let mut sig = g.sig_exact(t, &xs);
    if let Some(r) = refs {
        sig.refs.yd = V([r[0]]);
        sig.refs.yd1 = V([r[1]]);
        sig.refs.yd2 = V([r[2]]);
        sig.refs.yd3 = V([r[3]]);
    }
    let mut dx = [V([0.0]); NX];
    let ps = g.plant.ps;
    let ctl = g.controller::<0>(
        t,
        false,
        V([meas[0]]),
        V([meas[1]]),
        ps,
        &xs,
        &sig.refs,
        &mut dx,
    );
    let r = &sig.refs;
    let used = [r.yd.0[0], r.yd1.0[0], r.yd2.0[0], r.yd3.0[0]];
    (ctl.u.0[0], dx.map(|v| v.0[0]), used)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn held_plant_matches_its_equations() {
        let c = ServoConfig::paper();
        let (_, _, a) = loop_matrices(&c, 0.0, 0.0);
        let p = &c.plant;
        assert_eq!(a[(0, 1)], 1.0);
        assert!((a[(1, 0)] + p.k / p.m).abs() < 1e-12);
        assert!((a[(2, 1)] + 4.0 * p.beta_e / p.vt * p.ap).abs() < 1e-6 * p.beta_e);
    }

    #[test]
    fn rhs_of_the_plant_at_rest_is_the_load() {
        let c = ServoConfig::paper();
        let x = [0.0; NX];
        let (dx, _) = closed_loop_rhs(&c, 0.0, &x, Some(([0.0; 4], 100.0)));
        assert!((dx[1] + 100.0 / c.plant.m).abs() < 1e-12);
    }

    #[test]
    fn the_halves_make_the_whole() {
        // the closed loop's rhs is the plant at the law's u, with the law's observer rates
        let c = ServoConfig::paper();
        let mut x = [0.0; NX];
        x[ix::X1] = 1e-3;
        x[ix::X2] = 2e-3;
        x[ix::X3] = 1e6;
        x[ix::P] = 50.0;
        let refs = [2e-3, 0.01, 0.0, 0.0];
        let (dx, u) = closed_loop_rhs(&c, 0.1, &x, Some((refs, 30.0)));
        let (u_law, rates, used) = law_at_sample(&c, 0.1, &x, [x[0], x[2], x[1]], Some(refs));
        let plant = plant_rhs(&c, 0.1, &x, u_law, 30.0);
        assert!((u - u_law).abs() <= 1e-12 * u.abs());
        assert_eq!(used, refs);
        for i in [ix::X1, ix::X2, ix::X3] {
            assert!(
                (dx[i] - plant[i]).abs() <= 1e-9 * dx[i].abs().max(1.0),
                "{i}"
            );
        }
        assert!((dx[ix::P] - rates[ix::P]).abs() <= 1e-9 * dx[ix::P].abs());
    }
}
