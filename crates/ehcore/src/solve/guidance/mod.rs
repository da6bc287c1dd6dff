//! Step-size guidance (docs/numerics.md): the fastest modes of the servo loop and the pump circuit, and
//! what they mean for a fixed-step method at a given dt.
//!
//! Servo: the eigenvalues of the analytic linearisation, at an operating point, of the loop
//! the integrator advances ([`servo_loop_matrix`]: plant, law and DOBs when the law runs in
//! the right-hand side; the plant with u held when it is sampled), each named after the
//! closed-form estimate it matches — the oil column at ω_h = sqrt(4βe·Ap²/(Vt·m)), the
//! pressure pole −(4βe/Vt)(Ctl + Kc), the error dynamics (docs/model.md), −l0, −l3, −1/tf — or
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

pub mod circuit;
pub mod eigen;
pub mod sampled;
pub mod servo;

pub use eigen::{balanced_eigenvalues, pressure_mode_name};
pub use sampled::{sampled_loop_map, sampled_loop_radius, servo_guidance};
pub use servo::{
    error_dynamics, hydraulic_frequency, pressure_pole, servo_loop_matrix, servo_modes, Loop,
    ServoOptions,
};

use crate::config::Method;
use nalgebra::Complex;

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

#[cfg(test)]
mod tests;
