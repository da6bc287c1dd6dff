//! Step-size guidance (SPEC §7): the fastest modes of the servo loop and the pump circuit, and
//! what they mean for a fixed-step method at a given dt.
//!
//! Servo: the eigenvalues of the analytic linearisation, at an operating point, of the loop
//! the integrator advances ([`servo_loop_matrix`]: plant, law and DOBs when the law runs in
//! the right-hand side; the plant with u held when it is sampled), each named after the
//! closed-form estimate it matches — the oil column at ω_h = sqrt(4βe·Ap²/(Vt·m)), the
//! pressure pole −(4βe/Vt)(Ctl + Kc), the error dynamics of SPEC §3.1, −l0, −l3, −1/tf — or
//! after the loop when none does. (With the differentiator's v̂ as velocity, the law and the
//! force DOB couple with the oil column: the paper's loop has −3109, −266 ± 1102i and −29
//! where the closed forms say ω_h = 1640, l0 = 1490, k2 = 1700; with measured velocity the
//! law cancels the oil column and the loop is exactly the error dynamics plus −l0.) Circuit:
//! the exact linearisation with the algebraic p1 eliminated ([`circuit_jacobian`]). Both are
//! checked against finite-difference Jacobians of independent nonlinear models in the tests.
//!
//! A [`Mode`] is an eigenvalue λ; for a method with stability function R the step is stable
//! when |R(λ·dt)| ≤ 1.
//! Along the ray of λ that holds up to a radius r(arg λ): explicit Euler has r = 2 on the
//! negative real axis and 2ζ for a mode of damping ζ (none on the imaginary axis); classic RK4
//! has 2.785 on the real axis and 2√2 ≈ 2.83 on the imaginary axis; the L-stable implicit
//! method has no limit. The limit dt of a mode is `SAFETY · r / |λ|`.
//!
//! Modes that the run advances by explicit Euler at the control period (observers and the
//! sampled control law when `control_period > 0`) carry `sampled = Some(T)` and are checked
//! against Euler at T whatever the method. Levant's differentiator is homogeneous: its
//! linearised rate 0.75·√(L/|e|) grows as the error |e| shrinks, down to the floor |e| ~ L·dt²
//! the step itself sets, where |λ|·dt ≈ 0.75 for any dt; it limits accuracy (v̂ chatters at
//! ~L·dt), not the step size, and is reported but kept out of the limits.

use crate::config::{
    ControllerKind, Gains, Method, Model, Plant, Pump, RefKind, ServoConfig, SupplyModel,
};
use nalgebra::{Complex, DMatrix, Matrix3};

/// Fraction of the stability radius used for the limit dt (the λ are estimates).
pub const SAFETY: f64 = 0.8;
/// |λ|·dt above which a lightly damped oscillatory mode is poorly resolved.
pub const ACCURACY_LIMIT: f64 = 0.5;
/// Damping ratio below which an oscillatory mode counts as lightly damped.
pub const LIGHT_DAMPING: f64 = 0.3;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModeKind {
    /// A real eigenvalue.
    Real,
    /// A complex pair; `lambda` is the member with Im > 0.
    Oscillatory,
    /// A homogeneous (finite-time) term with no fixed rate; `lambda` is its linearised rate at
    /// the error level the step allows. Not used for the limits.
    Homogeneous,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Mode {
    pub name: String,
    pub lambda: Complex<f64>,
    pub kind: ModeKind,
    /// Some(T): advanced by explicit Euler at period T (a sampled controller or observer),
    /// whatever the integration method.
    pub sampled: Option<f64>,
}

impl Mode {
    fn real(name: impl Into<String>, lambda: f64, sampled: Option<f64>) -> Self {
        Self {
            name: name.into(),
            lambda: Complex::new(lambda, 0.0),
            kind: ModeKind::Real,
            sampled,
        }
    }
    fn from_complex(name: impl Into<String>, l: Complex<f64>, sampled: Option<f64>) -> Self {
        let osc = l.im.abs() > 1e-9 * l.norm();
        let lambda = if osc {
            Complex::new(l.re, l.im.abs())
        } else {
            Complex::new(l.re, 0.0)
        };
        let kind = if osc {
            ModeKind::Oscillatory
        } else {
            ModeKind::Real
        };
        Self {
            name: name.into(),
            lambda,
            kind,
            sampled,
        }
    }
    /// |λ| [rad/s].
    pub fn magnitude(&self) -> f64 {
        self.lambda.norm()
    }
    /// Damping ratio ζ = −Re λ / |λ| (1 for a decaying real mode).
    pub fn damping(&self) -> f64 {
        let m = self.magnitude();
        if m > 0.0 {
            -self.lambda.re / m
        } else {
            1.0
        }
    }
    /// Limit dt of this mode for `method` (∞ when none, 0 when no dt is stable).
    pub fn dt_limit(&self, method: Method) -> f64 {
        let m = self.magnitude();
        if m.is_nan() || m <= 0.0 || self.kind == ModeKind::Homogeneous {
            return f64::INFINITY;
        }
        SAFETY * stability_radius(method, self.lambda / m) / m
    }
}

/// Largest r with |R(r·u)| ≤ 1 along the unit direction u (Re u ≤ 0), for the method's
/// stability function R. Euler: −2·Re u; RK4: by scan and bisection (2.785 at u = −1,
/// 2√2 at u = i); implicit: ∞. A direction with Re u > 0 (an unstable mode) gives 0.
pub fn stability_radius(method: Method, u: Complex<f64>) -> f64 {
    let u = u / u.norm();
    if u.re > 1e-12 {
        return 0.0;
    }
    match method {
        Method::Euler => (-2.0 * u.re).max(0.0),
        Method::Implicit => f64::INFINITY,
        Method::Rk4 => {
            let unstable = |r: f64| {
                let z = u * r;
                let z2 = z * z;
                let rz = Complex::new(1.0, 0.0) + z + z2 / 2.0 + z2 * z / 6.0 + z2 * z2 / 24.0;
                rz.norm() > 1.0 + 1e-12
            };
            // the RK4 region reaches at most |z| ≈ 2.9; scan, then bisect the first exit
            let step = 1e-3;
            let mut r = step;
            while r < 4.0 && !unstable(r) {
                r += step;
            }
            let (mut lo, mut hi) = (r - step, r);
            for _ in 0..50 {
                let mid = 0.5 * (lo + hi);
                if unstable(mid) {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            lo
        }
    }
}

fn method_name(m: Method) -> &'static str {
    match m {
        Method::Euler => "euler",
        Method::Rk4 => "rk4",
        Method::Implicit => "implicit",
    }
}

/// Limit dt for one method and the mode that sets it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MethodLimit {
    pub method: Method,
    /// ∞ when no integrated mode limits the step.
    pub dt_max: f64,
    /// Index into `Guidance::modes`.
    pub mode: Option<usize>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Stable and no accuracy warning.
    Ok,
    /// Stable, but a warning applies (a poorly resolved oscillation or a sampled mode near
    /// its limit).
    Inaccurate,
    /// dt (or the control period) exceeds a stability limit.
    Unstable,
}

/// The modes, the limit dt per method, and the verdict for one method and dt.
#[derive(Clone, Debug, PartialEq)]
pub struct Guidance {
    pub modes: Vec<Mode>,
    /// euler, rk4, implicit, in this order.
    pub limits: Vec<MethodLimit>,
    pub method: Method,
    pub dt: f64,
    pub verdict: Verdict,
    /// One line per problem (stability first, then accuracy).
    pub warnings: Vec<String>,
    /// A one-paragraph summary suitable for a log or an error message.
    pub message: String,
    /// A sampled law: the spectral radius of the sampled-data loop's one-period map, and the
    /// largest period up to the configured one below which it is stable all the way down.
    pub sampled_loop: Option<(f64, Option<f64>)>,
}

impl Guidance {
    pub fn limit(&self, method: Method) -> &MethodLimit {
        self.limits
            .iter()
            .find(|l| l.method == method)
            .expect("every method has a limit")
    }
}

fn describe(m: &Mode) -> String {
    match m.kind {
        ModeKind::Oscillatory => format!(
            "{} (ω ≈ {:.0} rad/s, ζ = {:.2})",
            m.name,
            m.magnitude(),
            m.damping()
        ),
        _ => format!("{} (|λ| ≈ {:.0} 1/s)", m.name, m.magnitude()),
    }
}

/// Checks `modes` against `method` at step `dt`.
pub fn assess(modes: Vec<Mode>, method: Method, dt: f64) -> Guidance {
    let mut limits = Vec::with_capacity(3);
    for me in [Method::Euler, Method::Rk4, Method::Implicit] {
        let mut best = (f64::INFINITY, None);
        for (i, m) in modes.iter().enumerate() {
            if m.sampled.is_some() || m.lambda.re > 0.0 {
                continue;
            }
            let l = m.dt_limit(me);
            if l < best.0 {
                best = (l, Some(i));
            }
        }
        limits.push(MethodLimit {
            method: me,
            dt_max: best.0,
            mode: best.1,
        });
    }
    let mut warnings = Vec::new();
    let mut unstable = false;
    let lim = *limits
        .iter()
        .find(|l| l.method == method)
        .expect("method listed");
    let name = method_name(method);
    if dt > lim.dt_max {
        unstable = true;
        let m = &modes[lim.mode.expect("a finite limit has a mode")];
        warnings.push(if lim.dt_max > 0.0 {
            format!(
                "dt = {dt:.1e} exceeds the {name} stability limit {:.1e} s set by the {}; use method = \"implicit\" or dt <= {:.1e}",
                lim.dt_max,
                describe(m),
                lim.dt_max
            )
        } else {
            format!(
                "{name} is unstable at any dt for the undamped {}; use method = \"rk4\" or \"implicit\"",
                describe(m)
            )
        });
    }
    for m in &modes {
        if m.lambda.re > 0.0 && m.kind != ModeKind::Homogeneous {
            warnings.push(format!(
                "the {} is unstable in continuous time (Re λ = {:.3e})",
                describe(m),
                m.lambda.re
            ));
        }
    }
    // sampled modes: explicit Euler at their period
    for m in &modes {
        if let Some(tc) = m.sampled {
            let l = m.dt_limit(Method::Euler);
            if tc > l {
                unstable = true;
                warnings.push(format!(
                    "control_period = {tc:.1e} exceeds the Euler limit {l:.1e} s of the sampled {}; use control_period <= {l:.1e}",
                    describe(m)
                ));
            }
        }
    }
    let mut inaccurate = false;
    for m in &modes {
        let h = m.sampled.unwrap_or(dt);
        let z = m.magnitude() * h;
        if m.kind == ModeKind::Oscillatory
            && m.damping() < LIGHT_DAMPING
            && z > ACCURACY_LIMIT
            && m.lambda.re <= 0.0
        {
            let stable_here = m.sampled.is_some() || dt <= lim.dt_max;
            if stable_here {
                inaccurate = true;
                let what = if m.sampled.is_some() {
                    "control_period"
                } else {
                    "dt"
                };
                warnings.push(format!(
                    "{what} = {h:.1e} resolves the lightly damped {} with only {:.1} steps per period (|λ|·{what} = {z:.2}); expect amplitude and phase errors{}; {what} <= {:.1e} resolves it",
                    describe(m),
                    2.0 * std::f64::consts::PI / z,
                    if method == Method::Implicit && m.sampled.is_none() { " (the implicit method damps it numerically)" } else { "" },
                    ACCURACY_LIMIT / m.magnitude()
                ));
            }
        }
    }
    let verdict = if unstable {
        Verdict::Unstable
    } else if inaccurate {
        Verdict::Inaccurate
    } else {
        Verdict::Ok
    };
    let message = if warnings.is_empty() {
        match lim.mode {
            Some(i) => {
                let m = &modes[i];
                format!(
                    "dt = {dt:.1e} is within the {name} stability limit {:.1e} s set by the {} (|λ|·dt = {:.3})",
                    lim.dt_max,
                    describe(m),
                    m.magnitude() * dt
                )
            }
            None => format!("dt = {dt:.1e}: no mode limits the {name} step"),
        }
    } else {
        warnings.join("; ")
    };
    Guidance {
        modes,
        limits,
        method,
        dt,
        verdict,
        warnings,
        message,
        sampled_loop: None,
    }
}

// ---------------------------------------------------------------------------------------
// Servo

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

/// Valve flow gain Kq = ∂QL/∂xv and flow-pressure coefficient Kc = −∂QL/∂x3 at (x3, xv).
pub fn valve_coefficients(p: &Plant, x3: f64, xv: f64) -> (f64, f64) {
    let sig = if xv < 0.0 { -1.0 } else { 1.0 };
    let head = (p.ps - sig * x3).max(1e-6 * p.ps);
    let kq = p.cd * p.w * (head / p.rho).sqrt();
    let kc = p.cd * p.w * xv.abs() / (2.0 * (p.rho * head).sqrt());
    (kq, kc)
}

/// Eigenvalues of the error system of SPEC §3.1 (exact states):
/// [[−k1, 1, 0], [−1, −k2, Ap/m], [0, −Ap/m, −k3]].
pub fn error_dynamics(model: &Model, g: &Gains) -> [Complex<f64>; 3] {
    let a = model.ap / model.m;
    let m = Matrix3::new(-g.k1, 1.0, 0.0, -1.0, -g.k2, a, 0.0, -a, -g.k3);
    let e = m.complex_eigenvalues();
    [e[0], e[1], e[2]]
}

/// Pressure pole of the open-loop plant, −(4βe/Vt)·(Ctl + Kc) [1/s].
pub fn pressure_pole(p: &Plant, x3: f64, xv: f64) -> f64 {
    let (_, kc) = valve_coefficients(p, x3, xv);
    -4.0 * p.beta_e / p.vt * (p.ctl + kc)
}

/// Roots of the 2×2 block [[d22, k32], [k23, d33]] (x2, x3): the oil column.
fn pair(d22: f64, k32: f64, k23: f64, d33: f64) -> [Complex<f64>; 2] {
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

/// The loop the integrator advances, linearised at the operating point: the plant of SPEC §1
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
    let (kq, kc) = valve_coefficients(p, o.x3, o.xv);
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

/// Names a circuit pressure mode by its eigenvector: the pump node when every cylinder moves
/// together, else the cylinder that dominates it (numbered from 1).
pub fn pressure_mode_name(v: &[f64], single: &str, cylinder: &str) -> String {
    if v.len() == 1 {
        return single.to_string();
    }
    let same_sign = v.iter().all(|&x| x >= -1e-12) || v.iter().all(|&x| x <= 1e-12);
    let dom = (0..v.len())
        .max_by(|&a, &b| v[a].abs().total_cmp(&v[b].abs()))
        .unwrap_or(0);
    if same_sign && v.iter().all(|x| x.abs() > 1e-3 * v[dom].abs()) {
        format!(
            "pump node C2 (all cylinders together, mostly cylinder {})",
            dom + 1
        )
    } else {
        format!("cylinder {} {cylinder}", dom + 1)
    }
}

/// Eigenvalues after diagonal balancing (Parlett–Reinsch, powers of 2): the loop matrices
/// mix entries from 1e-5 to 1e15, and without balancing the eigenvalues of the slower modes
/// are lost to rounding.
pub fn balanced_eigenvalues(a: &DMatrix<f64>) -> Vec<Complex<f64>> {
    balance(a).0.complex_eigenvalues().iter().copied().collect()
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

/// Modes and verdict for a servo run as configured; a sampled law is also checked as the
/// sampled-data loop it is ([`sampled_loop_radius`]).
pub fn servo_guidance(c: &ServoConfig) -> Guidance {
    let o = ServoOptions::from_config(c);
    let mut g = assess(
        servo_modes(&c.plant, &c.model, &c.gains, &o),
        c.sim.method,
        c.sim.dt,
    );
    let t = o.control_period;
    if let Some(rho) = sampled_loop_radius(&c.plant, &c.model, &c.gains, &o, t) {
        let safe = largest_stable_period(&c.plant, &c.model, &c.gains, &o, t);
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
            g.verdict = Verdict::Unstable;
            g.message = g.warnings.join("; ");
        }
    }
    g
}

/// Diagonal balancing (Parlett–Reinsch, powers of 2): returns D⁻¹·A·D and the diagonal of D.
fn balance(a: &DMatrix<f64>) -> (DMatrix<f64>, Vec<f64>) {
    let n = a.nrows();
    let mut b = a.clone();
    let mut d = vec![1.0; n];
    for _ in 0..100 {
        let mut done = true;
        for i in 0..n {
            let (mut c, mut r) = (0.0f64, 0.0f64);
            for j in 0..n {
                if j != i {
                    c += b[(j, i)].abs();
                    r += b[(i, j)].abs();
                }
            }
            if c == 0.0 || r == 0.0 {
                continue;
            }
            let s0 = c + r;
            let mut f = 1.0;
            while c < r / 2.0 {
                c *= 2.0;
                r /= 2.0;
                f *= 2.0;
            }
            while c >= 2.0 * r {
                c /= 2.0;
                r *= 2.0;
                f /= 2.0;
            }
            if (c + r) < 0.95 * s0 {
                done = false;
                d[i] *= f;
                for j in 0..n {
                    b[(i, j)] /= f;
                    b[(j, i)] *= f;
                }
            }
        }
        if done {
            break;
        }
    }
    (b, d)
}

/// The sampled-data loop over one control period T (SPEC §7): u_k is the law, linearised, at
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
    let (kq, _) = valve_coefficients(plant, o.x3, o.xv);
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
    let m = sampled_loop_map(plant, model, g, o, t)?;
    Some(
        balanced_eigenvalues(&m)
            .iter()
            .map(|l| l.norm())
            .fold(0.0, f64::max),
    )
}

/// Scan of [`largest_stable_period`]: from t·SCAN_FROM up to t, STEP apart.
const SCAN_FROM: f64 = 1e-3;
const STEP: f64 = 1.02;

/// The largest period up to `t` below which the sampled loop is stable all the way down (a log
/// scan), or None when even the shortest period scanned is unstable.
fn largest_stable_period(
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

// ---------------------------------------------------------------------------------------
// Circuit

/// One valve / cylinder / spring assembly of SPEC §5.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CylinderParams {
    pub k: f64,
    pub ac: f64,
    pub v30: f64,
    pub beta: f64,
}

/// Pump (leakage C2), valves (Cd, ρ), lines (C1) and cylinders.
#[derive(Clone, Debug, PartialEq)]
pub struct CircuitParams {
    pub c2: f64,
    pub cd: f64,
    pub rho: f64,
    pub c1: f64,
    pub cylinders: Vec<CylinderParams>,
}

impl CircuitParams {
    /// The Simulink data of SPEC §5 with the given cylinders.
    pub fn simulink(cylinders: Vec<CylinderParams>) -> Self {
        Self {
            c2: 3e-9,
            cd: 0.61,
            rho: 800.0,
            c1: 2e-8,
            cylinders,
        }
    }
}

impl CylinderParams {
    pub fn simulink() -> Self {
        Self {
            k: 5e4,
            ac: 1e-3,
            v30: 2.5e-5,
            beta: 7e8,
        }
    }
}

/// Operating point: pump flow, valve areas and cylinder pressures.
#[derive(Clone, Debug, PartialEq)]
pub struct CircuitOp {
    pub q_pump: f64,
    pub area: Vec<f64>,
    pub p3: Vec<f64>,
}

/// Flow through orifice kq and line C1 in series for a drop d = p1 − p3 (SPEC §5 closed form
/// with R = 1/C1).
fn valve_line_flow(kq: f64, c1: f64, d: f64) -> f64 {
    if kq <= 0.0 || d == 0.0 {
        return 0.0;
    }
    let a = kq / c1;
    d.signum() * 2.0 * kq * d.abs() / (a + (a * a + 4.0 * d.abs()).sqrt())
}

/// Pump pressure p1 and valve flows at the operating point (bisection on the increasing
/// g(p1) = C2·p1 + Σ qi − Q over the bracket of SPEC §5).
pub fn circuit_flows(c: &CircuitParams, op: &CircuitOp) -> (f64, Vec<f64>) {
    let kq: Vec<f64> = op
        .area
        .iter()
        .map(|a| c.cd * a * (2.0 / c.rho).sqrt())
        .collect();
    let g = |p1: f64| -> f64 {
        c.c2 * p1
            + kq.iter()
                .zip(&op.p3)
                .map(|(&k, &p3)| valve_line_flow(k, c.c1, p1 - p3))
                .sum::<f64>()
            - op.q_pump
    };
    let pmin = op.p3.iter().copied().fold(0.0f64, f64::min);
    let pmax = op.p3.iter().copied().fold(op.q_pump / c.c2, f64::max);
    let (mut lo, mut hi) = (pmin, pmax);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if g(mid) > 0.0 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    let p1 = 0.5 * (lo + hi);
    let q = kq
        .iter()
        .zip(&op.p3)
        .map(|(&k, &p3)| valve_line_flow(k, c.c1, p1 - p3))
        .collect();
    (p1, q)
}

/// ∂p3'/∂p3 of the circuit (cylinders × cylinders) at `op`, with p1 eliminated:
/// dqi/dp3j = Yi·(Yj/(C2 + ΣY) − δij), Yi = 1/(1/Gi + 1/C1) the series conductance of orifice
/// (Gi = kq/(2√Δi), infinite at zero flow) and line; then p3i' = qi/Capi with
/// Capi = V3i/βi + Aci²/Ki and dCapi/dp3i = Aci²/(Ki·βi).
pub fn circuit_jacobian(c: &CircuitParams, op: &CircuitOp) -> DMatrix<f64> {
    let n = c.cylinders.len();
    let (_, q) = circuit_flows(c, op);
    let mut y = vec![0.0; n];
    let mut cap = vec![0.0; n];
    let mut dcap = vec![0.0; n];
    for i in 0..n {
        let cy = &c.cylinders[i];
        let kq = c.cd * op.area[i] * (2.0 / c.rho).sqrt();
        y[i] = if kq <= 0.0 {
            0.0
        } else {
            // orifice drop Δ = (q/kq)², conductance G = kq/(2√Δ) = kq²/(2|q|)
            let g = if q[i] == 0.0 {
                f64::INFINITY
            } else {
                kq * kq / (2.0 * q[i].abs())
            };
            1.0 / (1.0 / g + 1.0 / c.c1)
        };
        let v3 = cy.v30 + cy.ac * cy.ac * op.p3[i] / cy.k;
        cap[i] = v3 / cy.beta + cy.ac * cy.ac / cy.k;
        dcap[i] = cy.ac * cy.ac / (cy.k * cy.beta);
    }
    let sy: f64 = c.c2 + y.iter().sum::<f64>();
    DMatrix::from_fn(n, n, |i, j| {
        let dq = y[i] * (y[j] / sy - if i == j { 1.0 } else { 0.0 });
        let mut v = dq / cap[i];
        if i == j {
            v -= q[i] * dcap[i] / (cap[i] * cap[i]);
        }
        v
    })
}

/// Modes of the circuit at `op`, or the worst case over any run (zero flow, so the orifices
/// conduct without limit and only the lines C1 and the pump C2 remain, and empty cylinders,
/// p3 = 0) when `op` is None. Each mode is named by the cylinder that dominates it.
pub fn circuit_modes(c: &CircuitParams, op: Option<&CircuitOp>) -> Vec<Mode> {
    let n = c.cylinders.len();
    let worst;
    let op = match op {
        Some(o) => o,
        None => {
            // any area > 0 with zero flow: q = 0 makes every orifice conductance infinite
            worst = CircuitOp {
                q_pump: 0.0,
                area: vec![1.0; n],
                p3: vec![0.0; n],
            };
            &worst
        }
    };
    let j = circuit_jacobian(c, op);
    // D^{1/2}·J·D^{-1/2} with D = diag(Cap) is symmetric: use the symmetric eigensolver
    let cap: Vec<f64> = (0..n)
        .map(|i| {
            let cy = &c.cylinders[i];
            (cy.v30 + cy.ac * cy.ac * op.p3[i] / cy.k) / cy.beta + cy.ac * cy.ac / cy.k
        })
        .collect();
    let s = DMatrix::from_fn(n, n, |a, b| {
        let v = (cap[a] / cap[b]).sqrt() * j[(a, b)];
        let w = (cap[b] / cap[a]).sqrt() * j[(b, a)];
        0.5 * (v + w)
    });
    let eig = s.symmetric_eigen();
    let mut modes = Vec::with_capacity(n);
    for k in 0..n {
        let v = eig.eigenvectors.column(k);
        let lam = eig.eigenvalues[k];
        let v: Vec<f64> = v.iter().copied().collect();
        let name = pressure_mode_name(
            &v,
            "cylinder pressure (orifice, line C1 and pump leakage C2 in series)",
            "pressure (orifice and line C1)",
        );
        modes.push(Mode::real(name, lam, None));
    }
    modes.sort_by(|a, b| b.magnitude().total_cmp(&a.magnitude()));
    modes
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Pump;

    fn fd_jacobian(
        n: usize,
        x: &[f64],
        scale: &[f64],
        f: &dyn Fn(&[f64], &mut [f64]),
    ) -> DMatrix<f64> {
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

    /// The servo plant and the backstepping-DOB law of SPEC §1–§3, written out again here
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
        // exact states: the loop is the error system of SPEC §3.1 plus the DOB, −l0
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
        let mut sys = crate::implicit::FnSystem {
            n: 4,
            f: |_t: f64, _l: bool, x: &[f64], dx: &mut [f64]| f(x, dx),
        };
        let mut st = crate::implicit::Sdirk::new(4, crate::implicit::Options::default());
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
            gd.message.contains("exceeds the rk4 stability limit")
                && gd.message.contains("oil column")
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
        assert!(
            (lim - SAFETY * 2.0 * oil.damping() / oil.magnitude()).abs() < 1e-12 * lim.max(1.0)
        );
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

    /// One cylinder, closed form of SPEC §5: p3' = q(S)/Cap(p3), S = Q/C2 − p3.
    fn one_cylinder_rhs(c: &CircuitParams, q_pump: f64, area: f64, p3: f64) -> f64 {
        let cy = &c.cylinders[0];
        let kq = c.cd * area * (2.0 / c.rho).sqrt();
        let r = 1.0 / c.c1 + 1.0 / c.c2;
        let s = q_pump / c.c2 - p3;
        let q =
            s.signum() * 2.0 * kq * s.abs() / (r * kq + (r * r * kq * kq + 4.0 * s.abs()).sqrt());
        let v3 = cy.v30 + cy.ac * cy.ac * p3 / cy.k;
        q / (v3 / cy.beta + cy.ac * cy.ac / cy.k)
    }

    #[test]
    fn one_cylinder_mode_matches_the_closed_form() {
        let c = CircuitParams::simulink(vec![CylinderParams::simulink()]);
        let steady = 0.005 / c.c2;
        for (area, p3) in [
            (1e-5, 0.0),
            (5e-5, 0.5 * steady),
            (1e-4, 0.9 * steady),
            (1e-4, 0.999 * steady),
            (1e-6, 0.1 * steady),
        ] {
            let h = 1e-4 * steady;
            let fd = (one_cylinder_rhs(&c, 0.005, area, p3 + h)
                - one_cylinder_rhs(&c, 0.005, area, p3 - h))
                / (2.0 * h);
            let op = CircuitOp {
                q_pump: 0.005,
                area: vec![area],
                p3: vec![p3],
            };
            let m = circuit_modes(&c, Some(&op));
            eprintln!(
                "A = {area:e}, p3 = {p3:.3e}: closed-form FD {fd:.4e}, estimate {:.4e}",
                m[0].lambda.re
            );
            assert!(
                (m[0].lambda.re - fd).abs() <= 1e-4 * fd.abs(),
                "{} vs {fd}",
                m[0].lambda.re
            );
        }
        // the worst case is the zero-flow limit: −1/((1/C1 + 1/C2)·Cap(0))
        let cy = c.cylinders[0];
        let cap0 = cy.v30 / cy.beta + cy.ac * cy.ac / cy.k;
        let w = circuit_modes(&c, None);
        assert!(
            (w[0].lambda.re + 1.0 / ((1.0 / c.c1 + 1.0 / c.c2) * cap0)).abs()
                < 1e-9 * w[0].magnitude()
        );
    }

    #[test]
    fn four_cylinders_match_the_jacobian() {
        let base = CylinderParams::simulink();
        let cyl = vec![
            base,
            CylinderParams {
                k: base.k / 4.0,
                ac: base.ac / 4.0,
                ..base
            },
            CylinderParams {
                k: base.k * 4.0,
                ac: base.ac * 4.0,
                ..base
            },
            CylinderParams {
                beta: base.beta / 1000.0,
                ..base
            },
        ];
        let c = CircuitParams::simulink(cyl);
        let op = CircuitOp {
            q_pump: 0.0025,
            area: vec![1e-3; 4],
            p3: vec![3e5, 8e5, 1e5, 5e5],
        };
        // the loop solved by bisection for each perturbed state, as the simulation does
        let f = |p3: &[f64], dx: &mut [f64]| {
            let o = CircuitOp {
                p3: p3.to_vec(),
                ..op.clone()
            };
            let (_, q) = circuit_flows(&c, &o);
            for i in 0..4 {
                let cy = &c.cylinders[i];
                let v3 = cy.v30 + cy.ac * cy.ac * p3[i] / cy.k;
                dx[i] = q[i] / (v3 / cy.beta + cy.ac * cy.ac / cy.k);
            }
        };
        let j_fd = fd_jacobian(4, &op.p3, &[1e6; 4], &f);
        let j = circuit_jacobian(&c, &op);
        let err = (&j_fd - &j).norm() / j.norm();
        let e_fd = eig_sorted(&j_fd);
        let modes = circuit_modes(&c, Some(&op));
        eprintln!("hydcyl4 Jacobian rel. error {err:.2e}; FD eigenvalues {e_fd:?}");
        for m in &modes {
            eprintln!("  {:<70} λ = {:.2}", m.name, m.lambda.re);
        }
        assert!(err < 1e-4);
        for (m, e) in modes.iter().zip(&e_fd) {
            assert!((m.magnitude() - e.norm()).abs() / e.norm() < 1e-4);
        }
        // worst case bound is above every operating point
        let w = circuit_modes(&c, None);
        assert!(w[0].magnitude() >= modes[0].magnitude());
        eprintln!(
            "hydcyl4 worst case: {} at {:.0} 1/s",
            w[0].name,
            w[0].magnitude()
        );
        let gd = assess(w, Method::Rk4, 1e-4);
        eprintln!("hydcyl4 rk4 at dt = 1e-4: {}", gd.message);
    }
}
