//! The servo's modes: the analytic linearisation of the loop the integrator advances at an
//! operating point, each eigenvalue named after the closed-form estimate it matches.

use super::eigen::balanced_eigenvalues;
use super::{Mode, ModeKind};
use crate::config::{
    ControllerKind, Cylinder, Gains, Model, Plant, Pump, RefKind, ServoConfig, SupplyModel,
};
use crate::model::valve;
use nalgebra::{Complex, DMatrix, Matrix3};

/// What the servo modes depend on besides the parameter groups.
#[derive(Clone, Debug, PartialEq)]
pub struct ServoOptions {
    pub controller: ControllerKind,
    pub measured_velocity: bool,
    pub levant_order: u8,
    /// Position noise level (std + bound) [m]; sets the Levant error level.
    pub noise: f64,
    /// Operating point: load pressure x3 [Pa] and spool opening xv [m].
    pub x3: f64,
    pub xv: f64,
    /// Integration step (sets Levant's discretisation floor when it is integrated).
    pub dt: f64,
    /// 0 = continuous control; > 0: observers and the law are sampled at this period.
    pub control_period: f64,
    /// Supply pump (pump-fed servo), with its supply volume.
    pub pump: Option<Pump>,
    /// Bandwidth of the reference prefilter (the `filtered` reference).
    pub prefilter: Option<f64>,
}

impl ServoOptions {
    /// From a run configuration: operating point at the mean load (x3 = d_offset/Ap) and the
    /// spool opening for the reference's peak velocity.
    pub fn from_config(c: &ServoConfig) -> Self {
        let p = &c.plant;
        let x3 = (c.disturbance.offset / p.ap).clamp(-0.9 * p.ps, 0.9 * p.ps);
        let r = &c.reference;
        let v = match c.structure.reference {
            RefKind::Sine => 2.0 * std::f64::consts::PI * r.frequency * r.amplitude,
            // the 7th-order smooth step peaks at 35/16 of the mean velocity
            RefKind::SmoothStep => 35.0 / 16.0 * (r.to - r.from).abs() / r.duration,
            RefKind::Constant | RefKind::Filtered => 0.0,
        };
        let head = (p.ps - x3).max(1e-3 * p.ps);
        let xv = if p.cd * p.w > 0.0 {
            p.ap * v.abs() / (p.cd * p.w * (head / p.rho).sqrt())
        } else {
            0.0
        };
        Self {
            controller: c.structure.controller,
            measured_velocity: c.structure.measured_velocity,
            levant_order: c.structure.levant_order,
            noise: c.noise.position_std + c.noise.position_bound,
            x3,
            xv,
            dt: c.sim.dt,
            control_period: c.sim.control_period,
            pump: (c.structure.supply == SupplyModel::Pump).then_some(c.pump),
            prefilter: (c.structure.reference == RefKind::Filtered).then_some(c.reference.omega),
        }
    }
}

/// Hydraulic natural frequency ω_h = sqrt(4βe·Ap²/(Vt·m)) [rad/s].
pub fn hydraulic_frequency(p: &Plant) -> f64 {
    (4.0 * p.beta_e * p.ap * p.ap / (p.vt * p.m)).sqrt()
}

/// Eigenvalues of the error system (docs/model.md) (exact states):
/// [[−k1, 1, 0], [−1, −k2, Ap/m], [0, −Ap/m, −k3]].
pub fn error_dynamics(model: &Model, g: &Gains) -> [Complex<f64>; 3] {
    let a = model.ap / model.m;
    let m = Matrix3::new(-g.k1, 1.0, 0.0, -1.0, -g.k2, a, 0.0, -a, -g.k3);
    let e = super::eigen::eigenvalues(DMatrix::from_iterator(3, 3, m.iter().copied()));
    [e[0], e[1], e[2]]
}

/// Pressure pole of the open-loop plant, −(4βe/Vt)·(Ctl + Kc) [1/s].
pub fn pressure_pole(p: &Plant, x3: f64, xv: f64) -> f64 {
    let (_, kc) = valve::coefficients(p, x3, xv);
    -4.0 * p.beta_e / p.vt * (p.ctl + kc)
}

/// Roots of the 2×2 block [[d22, k32], [k23, d33]] (x2, x3): the oil column.
pub(crate) fn pair(d22: f64, k32: f64, k23: f64, d33: f64) -> [Complex<f64>; 2] {
    let tr = d22 + d33;
    let det = d22 * d33 - k32 * k23;
    let disc = Complex::new(tr * tr / 4.0 - det, 0.0).sqrt();
    let c = Complex::new(tr / 2.0, 0.0);
    [c + disc, c - disc]
}

/// Which loop the integrator advances.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Loop {
    /// u held (sampled control) or open loop: states (x1, x2, x3).
    Plant,
    /// Continuous backstepping: (x1, x2, x3), then p (force DOB) and r (pressure DOB) when on.
    Backstepping,
    /// Continuous PID: (x1, x2, x3, derivative filter, integral).
    Pid,
}

/// The loop the integrator advances, linearised at the operating point: the plant (docs/model.md)
/// with, when the law runs inside the right-hand side, the law of §3 (on the model
/// parameters) and the DOBs of §2. With the differentiator's v̂ as the velocity, v̂ is an input
/// here (its own states are not smooth: see [`ModeKind::Homogeneous`]); with measured
/// velocity v = x2. Returns the kind of loop and the matrix.
pub fn servo_loop_matrix(
    plant: &Plant,
    model: &Model,
    g: &Gains,
    o: &ServoOptions,
) -> (Loop, DMatrix<f64>) {
    let (p, m) = (plant, model);
    let c4p = 4.0 * p.beta_e / p.vt;
    let c4m = 4.0 * m.beta_e / m.vt;
    let (kq, kc) = valve::coefficients(p, o.x3, o.xv);
    let continuous = o.control_period <= 0.0;
    let bs = continuous
        && matches!(
            o.controller,
            ControllerKind::BacksteppingDob | ControllerKind::Backstepping
        );
    let pid = continuous && o.controller == ControllerKind::Pid;
    let plant_rows = |a: &mut DMatrix<f64>| {
        a[(0, 1)] = 1.0;
        a[(1, 0)] = -p.k / p.m;
        a[(1, 1)] = -p.b / p.m;
        a[(1, 2)] = p.ap / p.m;
        a[(2, 1)] = -c4p * p.ap;
    };
    if bs {
        let dob = o.controller == ControllerKind::BacksteppingDob;
        let pdob = dob && g.l3 > 0.0;
        let n = 3 + usize::from(dob) + usize::from(pdob);
        let (ip, ir) = (3, 3 + usize::from(dob));
        let mut a = DMatrix::zeros(n, n);
        plant_rows(&mut a);
        let c1 = m.k - m.m * (g.k1 * g.k2 + 1.0);
        let c2 = m.b - m.m * (g.k1 + g.k2);
        // ∂φ/∂(x1, v, x3, d̂) of φ = c4·Ap·v + c4·Ctl·x3 + α̇2 − k3·z3 − (Ap/m)·z2 − D̂3
        let phi_x1 = -c2 * m.k / (m.m * m.ap) + g.k3 * c1 / m.ap - m.ap / m.m * g.k1;
        let phi_v = c4m * m.ap + (c1 - c2 * m.b / m.m) / m.ap + g.k3 * c2 / m.ap - m.ap / m.m;
        let phi_x3 = c4m * m.ctl + c2 / m.m - g.k3;
        let phi_dh = (g.k3 - c2 / m.m) / m.ap;
        // chained through d̂ = p − l0·m·v and D̂3 = r + l3·x3
        let dv = if o.measured_velocity { 1.0 } else { 0.0 };
        let phi_v_total = phi_v + if dob { phi_dh * (-g.l0 * m.m) } else { 0.0 };
        let dphi_x2 = dv * phi_v_total;
        let dphi_x3 = phi_x3 - if pdob { g.l3 } else { 0.0 };
        // the plant's valve over the law's inverse of the model's: (4βe/Vt)·QL = ratio(x3)·φ
        let sig = if o.xv < 0.0 { -1.0 } else { 1.0 };
        let head_p = (p.ps - sig * o.x3).max(1e-6 * p.ps);
        let head_m_raw = m.ps - sig * o.x3;
        let head_m = head_m_raw.max(g.eps * m.ps);
        let gain_p = c4p * p.cd * p.w * p.kv / p.rho.sqrt();
        let gain_m = c4m * m.cd * m.w * m.kv / m.rho.sqrt();
        let ratio = gain_p / gain_m * (head_p / head_m).sqrt();
        let unclamped = if head_m_raw > g.eps * m.ps {
            sig / (2.0 * head_m)
        } else {
            0.0
        };
        let dratio = ratio * (-sig / (2.0 * head_p) + unclamped);
        let phi_op = c4p * p.cd * p.w * o.xv * (head_p / p.rho).sqrt() / ratio;
        a[(2, 0)] = ratio * phi_x1;
        a[(2, 1)] += ratio * dphi_x2;
        a[(2, 2)] = -c4p * p.ctl + ratio * dphi_x3 + phi_op * dratio;
        if dob {
            a[(2, ip)] = ratio * phi_dh;
            // p' = l0·(Ap·x3 − k·x1 − b·v − p + l0·m·v)
            a[(ip, 0)] = -g.l0 * m.k;
            a[(ip, 1)] = dv * g.l0 * (-m.b + g.l0 * m.m);
            a[(ip, 2)] = g.l0 * m.ap;
            a[(ip, ip)] = -g.l0;
        }
        if pdob {
            a[(2, ir)] = -ratio;
            // r' = −l3·(f3 + r + l3·x3), f3 = c4·(−Ap·v − Ctl·x3) + φ (the law's own valve);
            // ∂/∂r: −l3·(−1 + 1) = 0
            a[(ir, 0)] = -g.l3 * phi_x1;
            a[(ir, 1)] = -g.l3 * dv * (-c4m * m.ap + phi_v_total);
            a[(ir, 2)] = -g.l3 * (-c4m * m.ctl + dphi_x3 + g.l3);
            a[(ir, ip)] = -g.l3 * phi_dh;
        }
        (Loop::Backstepping, a)
    } else if pid {
        let mut a = DMatrix::zeros(5, 5);
        plant_rows(&mut a);
        a[(2, 2)] = -c4p * (p.ctl + kc);
        // u = kp·e + ki·I + kd·(e − D)/tf with e = yd − x1
        let ku = c4p * kq * p.kv;
        a[(2, 0)] = ku * (-g.kp - g.kd / g.tf);
        a[(2, 3)] = ku * (-g.kd / g.tf);
        a[(2, 4)] = ku * g.ki;
        a[(3, 0)] = -1.0 / g.tf;
        a[(3, 3)] = -1.0 / g.tf;
        a[(4, 0)] = -1.0;
        (Loop::Pid, a)
    } else {
        let mut a = DMatrix::zeros(3, 3);
        plant_rows(&mut a);
        a[(2, 2)] = -c4p * (p.ctl + kc);
        (Loop::Plant, a)
    }
}

/// Fastest modes of the servo as the integrator sees it (see the module notes): the
/// eigenvalues of [`servo_loop_matrix`], each named after the closed-form estimate it matches
/// (the oil column at ω_h, the pressure pole, the error dynamics, −l0, −l3, −1/tf) or after the
/// loop when no single estimate describes it; then the modes outside that loop (the
/// differentiator, the spool, the supply node, the prefilter) and, when the law is sampled, the
/// law and the observers by Euler at the control period. Sorted by |λ|, fastest first. `plant`
/// is the truth the integrator advances, `model` what the controller assumes.
pub fn servo_modes(plant: &Plant, model: &Model, g: &Gains, o: &ServoOptions) -> Vec<Mode> {
    let p = plant;
    let mut modes = Vec::new();
    let sampled = (o.control_period > 0.0).then_some(o.control_period);
    let wh = hydraulic_frequency(p);
    let c4p = 4.0 * p.beta_e / p.vt;
    let d_open = pressure_pole(p, o.x3, o.xv);
    let backstepping = matches!(
        o.controller,
        ControllerKind::BacksteppingDob | ControllerKind::Backstepping
    );
    let dob = o.controller == ControllerKind::BacksteppingDob;

    // closed-form estimates, by name
    let mut named: Vec<(String, Complex<f64>)> = Vec::new();
    let [oil_open, _] = pair(-p.b / p.m, p.ap / p.m, -c4p * p.ap, d_open);
    let held = if sampled.is_some() {
        "u held between samples"
    } else {
        "open loop"
    };
    named.push((
        format!("oil column ({held}; ω_h = {wh:.0} rad/s)"),
        oil_open,
    ));
    named.push((
        "pressure pole: leak Ctl + valve flow-pressure coefficient Kc".into(),
        Complex::new(d_open, 0.0),
    ));
    let mut law: Vec<(String, Complex<f64>)> = Vec::new();
    if backstepping {
        let mut err = error_dynamics(model, g);
        err.sort_by(|a, b| b.norm().total_cmp(&a.norm()));
        for (i, l) in err.iter().enumerate() {
            if l.im < 0.0 {
                continue;
            }
            let which = ["fastest", "middle", "slowest"][i];
            law.push((format!("error dynamics (k1, k2, k3), {which}"), *l));
        }
        if dob {
            law.push(("force DOB (−l0)".into(), Complex::new(-g.l0, 0.0)));
            if g.l3 > 0.0 {
                law.push(("pressure DOB (−l3)".into(), Complex::new(-g.l3, 0.0)));
            }
        }
    }
    if o.controller == ControllerKind::Pid {
        law.push((
            "PID derivative filter (−1/tf)".into(),
            Complex::new(-1.0 / g.tf, 0.0),
        ));
    }
    if sampled.is_none() {
        named.extend(law.iter().cloned());
    }

    let (kind, a) = servo_loop_matrix(p, model, g, o);
    let generic = match kind {
        Loop::Plant => "plant (position against the spring)".to_string(),
        Loop::Backstepping => {
            format!("servo loop (oil column ω_h = {wh:.0} rad/s, law and DOB coupled)")
        }
        Loop::Pid => "PID position loop".to_string(),
    };
    for l in balanced_eigenvalues(&a).iter() {
        if l.im < 0.0 {
            continue;
        }
        let best = named
            .iter()
            .map(|(n, c)| (n, (l - c).norm() / c.norm().max(f64::MIN_POSITIVE)))
            .min_by(|x, y| x.1.total_cmp(&y.1));
        let name = match best {
            Some((n, d)) if d < 0.05 => n.clone(),
            _ => format!(
                "{generic}, {} mode",
                if l.im > 0.0 { "oscillatory" } else { "real" }
            ),
        };
        modes.push(Mode::from_complex(name, *l, None));
    }
    if sampled.is_some() {
        for (n, l) in law {
            modes.push(Mode::from_complex(n, l, sampled));
        }
    }
    // the differentiator runs in every configuration (v̂ is recorded even when unused)
    let h = sampled.unwrap_or(o.dt);
    let ll = g.levant_l;
    let (e, rate) = if o.levant_order == 2 {
        let e = o.noise.max(ll * h * h * h);
        (e, 4.0 / 3.0 * (ll / e).cbrt())
    } else {
        let e = o.noise.max(ll * h * h);
        (e, 0.75 * (ll / e).sqrt())
    };
    modes.push(Mode {
        name: format!("Levant differentiator (homogeneous; rate at |e| ≈ {e:.1e} m)"),
        lambda: Complex::new(-rate, 0.0),
        kind: ModeKind::Homogeneous,
        sampled,
    });
    if p.valve_tau > 0.0 {
        modes.push(Mode::real(
            "valve spool lag (−1/valve_tau)",
            -1.0 / p.valve_tau,
            None,
        ));
    }
    if let Some(pump) = &o.pump {
        if pump.vs > 0.0 {
            let sig = if o.xv < 0.0 { -1.0 } else { 1.0 };
            let head = (p.ps - sig * o.x3).max(1e-6 * p.ps);
            let dqs = p.cd * p.w * o.xv.abs() / (2.0 * (p.rho * head).sqrt());
            modes.push(Mode::real(
                "supply node (β/Vs)·(C2 + ∂Qs/∂p1)",
                -pump.beta / pump.vs * (pump.c2 + dqs),
                None,
            ));
        }
    }
    if let Some(w) = o.prefilter {
        modes.push(Mode::real(
            "reference prefilter (−omega, fourfold)",
            -w,
            None,
        ));
    }
    modes.sort_by(|a, b| b.magnitude().total_cmp(&a.magnitude()));
    modes
}

/// The richer plant's own fast modes (docs/model.md), integrated at dt whatever the control
/// period: the friction's slope at rest, the end-stop contact, the second-order spool and the
/// two-chamber oil column.
pub fn lab_modes(c: &ServoConfig) -> Vec<Mode> {
    let p = &c.plant;
    let mut modes = Vec::new();
    let f0 = p.fs.max(p.fc);
    if f0 > 0.0 {
        modes.push(Mode::real(
            format!(
                "friction slope at rest fs/(m·v_eps) (v_eps = {:.1e} m/s)",
                p.v_eps
            ),
            -f0 / (p.m * p.v_eps),
            None,
        ));
    }
    if p.x_min.is_finite() || p.x_max.is_finite() {
        let [l, _] = pair(-(p.b + p.stop_b) / p.m, 1.0 / p.m, -(p.k + p.stop_k), 0.0);
        let name = format!(
            "end-stop contact (stop_k = {:.1e} N/m, stop_b = {:.1e} N·s/m)",
            p.stop_k, p.stop_b
        );
        modes.push(Mode::from_complex(name, l, None));
    }
    if p.valve_wn > 0.0 {
        let (wn, z) = (p.valve_wn, p.valve_zeta);
        let [l, _] = pair(0.0, 1.0, -wn * wn, -2.0 * z * wn);
        let name = format!("servo valve (valve_wn = {wn:.0} rad/s, ζ = {z})");
        modes.push(Mode::from_complex(name, l, None));
    }
    if c.structure.cylinder == Cylinder::TwoChamber {
        let (aa, ab, va0, vb0, _, _) = p.chambers();
        let kh = p.beta_e * (aa * aa / va0 + ab * ab / vb0);
        let o = ServoOptions::from_config(c);
        // damped as the load-pressure model's pressure pole (an estimate: the dt limit is set
        // by the magnitude)
        let d_open = pressure_pole(p, o.x3, o.xv);
        let [l, _] = pair(-p.b / p.m, 1.0 / p.m, -kh, d_open);
        let wh = (kh / p.m).sqrt();
        let name = format!("two-chamber oil column βe·(aa²/va0 + ab²/vb0)/m (ω = {wh:.0} rad/s)");
        modes.push(Mode::from_complex(name, l, None));
    }
    modes
}
