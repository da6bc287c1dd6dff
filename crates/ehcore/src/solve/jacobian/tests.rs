//! The differences of the one right-hand side against the closed forms of the load-pressure
//! loop (guidance::servo), on the paper's plant with its static valve, where those are exact.

use super::*;
use crate::config::ServoConfig;
use crate::solve::guidance::{sampled_loop_radius, servo_loop_matrix, ServoOptions};
use crate::solve::linear::law_at_sample;

fn paper(controller: ControllerKind, period: f64) -> (ServoConfig, ServoOptions) {
    let mut c = ServoConfig::paper();
    c.structure.controller = controller;
    c.structure.measured_velocity = true;
    c.sim.control_period = period;
    // a load and a moving spool: Kc > 0 and the law's head below Ps
    c.disturbance.offset = 800.0;
    let mut o = ServoOptions::from_config(&c);
    // the closed form assumes the held u is the law's own there: open the spool at it
    // (the backstepping law's inverse of the valve reads the sign and the head of its own u)
    if controller != ControllerKind::Pid {
        let (x, _) = bare_state(&c, o.x3, 0.0);
        let (u, _, _) = law_at_sample(&c, 0.0, &x, [x[ix::X1], x[ix::X3], x[ix::X2]], None);
        o.xv = c.plant.kv * u;
    }
    assert!(
        o.xv != 0.0 && o.x3 > 0.0,
        "{controller:?} xv {} x3 {}",
        o.xv,
        o.x3
    );
    (c, o)
}

fn rel_rows(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    let mut worst: f64 = 0.0;
    for i in 0..b.nrows() {
        let s = (0..b.ncols()).map(|j| b[(i, j)].abs()).fold(0.0, f64::max);
        for j in 0..b.ncols() {
            worst = worst.max((a[(i, j)] - b[(i, j)]).abs() / s.max(f64::MIN_POSITIVE));
        }
    }
    worst
}

/// The continuous closed loop [[A + bu·km·cm, bu·ko], [gm·cm, go]] from the halves.
fn closed(l: &ServoLinear) -> DMatrix<f64> {
    let (np, no) = (l.a.nrows(), l.go.nrows());
    let mut m = DMatrix::zeros(np + no, np + no);
    let kx = &l.bu * &l.km * &l.cm;
    m.view_mut((0, 0), (np, np)).copy_from(&(&l.a + kx));
    m.view_mut((0, np), (np, no)).copy_from(&(&l.bu * &l.ko));
    m.view_mut((np, 0), (no, np)).copy_from(&(&l.gm * &l.cm));
    m.view_mut((np, np), (no, no)).copy_from(&l.go);
    m
}

#[test]
fn held_plant_is_the_closed_form() {
    let (c, o) = paper(ControllerKind::BacksteppingDob, 1e-4);
    let (x, u) = bare_state(&c, o.x3, o.xv);
    let l = servo_linear(&c, 0.0, &x, u, 0.0);
    let (_, held) = servo_loop_matrix(&c.plant, &c.model, &c.gains, &o);
    assert_eq!(l.plant, [ix::X1, ix::X2, ix::X3]);
    let e = rel_rows(&l.a, &held);
    // measured 4.1e-9 (row-relative)
    assert!(e < 4e-8, "held plant: {e:e}\n{}\n{held}", l.a);
    // bu = (4βe/Vt)·Kq·kv, bd = −1/m
    let p = &c.plant;
    let (kq, _) = crate::model::valve::coefficients(p, o.x3, o.xv);
    let bu = 4.0 * p.beta_e / p.vt * kq * p.kv;
    assert!((l.bu[(2, 0)] - bu).abs() < 1e-7 * bu);
    assert!((l.bd[(1, 0)] + 1.0 / p.m).abs() < 1e-7 / p.m);
}

#[test]
fn continuous_loop_is_the_closed_form() {
    for kind in [
        ControllerKind::BacksteppingDob,
        ControllerKind::Backstepping,
        ControllerKind::Pid,
    ] {
        let (c, o) = paper(kind, 0.0);

        let (x, u) = bare_state(&c, o.x3, o.xv);
        let l = servo_linear(&c, 0.0, &x, u, 0.0);
        let m = closed(&l);
        let (_, cf) = servo_loop_matrix(&c.plant, &c.model, &c.gains, &o);
        assert_eq!(m.shape(), cf.shape(), "{kind:?}");
        let e = rel_rows(&m, &cf);
        // measured 4.1e-9 for each law
        assert!(e < 4e-8, "{kind:?}: {e:e}\n{m}\n{cf}");
    }
}

#[test]
fn sampled_map_has_the_closed_form_radius() {
    for kind in [ControllerKind::BacksteppingDob, ControllerKind::Pid] {
        for t in [2e-5, 1e-4, 5e-4, 1.5e-3] {
            let (c, o) = paper(kind, t);
            let (x, u) = bare_state(&c, o.x3, o.xv);
            let l = servo_linear(&c, 0.0, &x, u, 0.0);
            let fd = spectral_radius(&sampled_map(&c, &l, t));
            let cf = sampled_loop_radius(&c.plant, &c.model, &c.gains, &o, t).unwrap();
            assert!(
                (fd - cf).abs() < 1e-7 * cf,
                "{kind:?} T = {t}: {fd} vs {cf}"
            );
        }
    }
}

#[test]
fn central_differences_are_second_order() {
    // f = (sin x0·x1, exp x1): exact Jacobian, error O(h²) ~ 1e-12 at h = 1e-6
    let j = central(&[0.3, -1.2], &[1.0, 1.0], 2, |x, o| {
        o[0] = x[0].sin() * x[1];
        o[1] = x[1].exp();
    });
    let want = [[0.3f64.cos() * -1.2, 0.3f64.sin()], [0.0, (-1.2f64).exp()]];
    for i in 0..2 {
        for k in 0..2 {
            assert!((j[(i, k)] - want[i][k]).abs() < 1e-9, "{i}{k}");
        }
    }
}

/// |a − b| ≤ tol·|b| (and a sign check when b = 0).
fn close(a: f64, b: f64, tol: f64, what: &str) {
    assert!((a - b).abs() <= tol * b.abs(), "{what}: {a:e} vs {b:e}");
}

#[test]
fn pump_fed_plant_is_the_closed_form_at_its_supply_pressure() {
    // the pump-fed servo: the load-pressure rows are the paper's closed form with Ps at the
    // supply pressure where the supply node rests, and the supply row is the guidance's
    // supply-node mode −(β/Vs)·(C2 + ∂Qs/∂p1)
    let (mut c, o) = paper(ControllerKind::BacksteppingDob, 1e-4);
    c.set_str("model", "pump-fed").unwrap();
    let o = ServoOptions {
        pump: Some(c.pump),
        ..o
    };
    let (x, u) = bare_state(&c, o.x3, o.xv);
    let l = servo_linear(&c, 0.0, &x, u, 0.0);
    assert_eq!(l.plant, [ix::X1, ix::X2, ix::X3, ix::PS]);
    let ps = x[ix::PS];
    assert!(ps > 0.0 && ps < 1.5 * c.plant.ps, "{ps}");
    let rest = plant_rhs(&c, 0.0, &x, u, 0.0)[ix::PS];
    assert!(
        rest.abs() < 1e-6 * ps * c.pump.beta / c.pump.vs,
        "ṗs = {rest:e}"
    );
    let mut at_ps = c.plant;
    at_ps.ps = ps;
    let (_, held) = servo_loop_matrix(&at_ps, &c.model, &c.gains, &o);
    let a3 = l.a.view((0, 0), (3, 3)).into_owned();
    let e = rel_rows(&a3, &held);
    assert!(e < 1e-6, "held plant at ps: {e:e}\n{a3}\n{held}");
    let p = &c.plant;
    let head = ps - o.xv.signum() * o.x3;
    let dqs = p.cd * p.w * o.xv.abs() / (2.0 * (p.rho * head).sqrt());
    close(
        l.a[(3, 3)],
        -c.pump.beta / c.pump.vs * (c.pump.c2 + dqs),
        1e-6,
        "supply node",
    );
    // ∂ẋ3/∂ps = (4βe/Vt)·Kq·xv/(2·head) (the valve's head)
    let (kq, _) = crate::model::valve::coefficients(&at_ps, o.x3, o.xv);
    close(
        l.a[(2, 3)],
        4.0 * p.beta_e / p.vt * kq * o.xv / (2.0 * head),
        1e-6,
        "∂ẋ3/∂ps",
    );
}

#[test]
fn lab_plant_is_its_equations_written_out() {
    // lab-servo: two chambers with varying volumes, the 150 Hz second-order valve, friction
    // at rest (left out: viscous b only); each entry against its equation (docs/model.md)
    let c = ServoConfig::lab_servo();
    let o = ServoOptions::from_config(&c);
    let (x, u) = bare_state(&c, o.x3, o.xv);
    assert!(o.xv > 0.0);
    let l = servo_linear(&c, 0.0, &x, u, 0.0);
    assert_eq!(l.plant, [ix::X1, ix::X2, ix::X3, ix::PB, ix::XV, ix::XVD]);
    let p = &c.plant;
    let (aa, ab, va, vb, ..) = p.chambers();
    let (pa, pb) = (x[ix::X3], x[ix::PB]);
    let (wn, z) = (p.valve_wn, p.valve_zeta);
    let (i1, i2, ia, ib, iv, id) = (0, 1, 2, 3, 4, 5);
    let a = &l.a;
    let tol = 1e-6;
    close(a[(i1, i2)], 1.0, tol, "ẋ1/x2");
    close(a[(i2, i1)], -p.k / p.m, tol, "ẋ2/x1");
    close(a[(i2, i2)], -p.b / p.m, tol, "ẋ2/x2");
    close(a[(i2, ia)], aa / p.m, tol, "ẋ2/pa");
    close(a[(i2, ib)], -ab / p.m, tol, "ẋ2/pb");
    close(a[(ia, i2)], -p.beta_e * aa / va, tol, "ṗa/x2");
    close(a[(ib, i2)], p.beta_e * ab / vb, tol, "ṗb/x2");
    // the valve's flows: qa = Cd·w·xv·√(2(Ps − pa)/ρ), qb = Cd·w·xv·√(2 pb/ρ) (Pt = 0)
    let ka = p.cd * p.w * (2.0 * (p.ps - pa) / p.rho).sqrt();
    let kb = p.cd * p.w * (2.0 * (pb - p.pt) / p.rho).sqrt();
    close(a[(ia, iv)], p.beta_e / va * ka, tol, "ṗa/xv");
    close(a[(ib, iv)], -p.beta_e / vb * kb, tol, "ṗb/xv");
    let qa = ka * o.xv;
    close(
        a[(ia, ia)],
        -p.beta_e / va * (qa / (2.0 * (p.ps - pa)) + p.cil + p.cel),
        tol,
        "ṗa/pa",
    );
    close(
        a[(ib, ib)],
        -p.beta_e / vb * (kb * o.xv / (2.0 * (pb - p.pt)) + p.cil + p.cel),
        tol,
        "ṗb/pb",
    );
    close(a[(ia, ib)], p.beta_e / va * p.cil, 1e-4, "ṗa/pb");
    close(a[(iv, id)], 1.0, tol, "ẋv/xvd");
    close(a[(id, iv)], -wn * wn, tol, "ẍv/xv");
    close(a[(id, id)], -2.0 * z * wn, tol, "ẍv/xvd");
    close(l.bu[(id, 0)], wn * wn * p.kv, tol, "ẍv/u");
    close(l.bd[(i2, 0)], -1.0 / p.m, tol, "ẋ2/d");
}
