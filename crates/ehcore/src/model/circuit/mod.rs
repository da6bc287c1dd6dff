//! The pump / valve / cylinder / spring circuit (docs/model.md) (the Simulink `hydcyl` examples):
//! one pump with laminar leakage feeding any number of valve / line / cylinder assemblies, and
//! the `hydrod` variant in which two cylinders lift a rod with mass and inertia.
//!
//! # Equations (SI units)
//!
//! ```text
//! p1    = (Q(t) − Σ qi)/C2                        pump pressure, laminar leakage C2
//! qi    = kq,i·ssqrt(p1 − p2,i),  kq,i = Cd,i·A_i(t)·sqrt(2/ρ_i)   turbulent valve orifice
//! p2,i  = p3,i + qi/C1,i                          laminar line, valve → cylinder
//! ```
//!
//! Eliminating p2: qi = φ(kq,i, 1/C1,i, p1 − p3,i), where φ(kq, r, d) solves
//! |d| = r·|q| + q²/kq² (see [`branch_flow`]); φ is continuous, odd and strictly increasing in d.
//!
//! *Massless piston against a spring* (no `[rod]`): x = Ac·p3/K, V3 = V30 + Ac·x and
//! p3' = q/(V3/β + Ac²/K); the velocity is v = Ac·p3'/K, so it jumps when Q or A jumps.
//!
//! *Rod* (`hydrod`, exactly two cylinders: A the first, B the second; no springs): the
//! piston is attached to its rod end. Sign conventions: z (rod centre) and the piston positions
//! x are positive upwards, from the initial position (V3 = V30 at x = 0); θ is positive when end B
//! rises. Fi = Ac,i·p3,i pushes the rod up, gravity g pulls it down:
//!
//! ```text
//! M·z'' = Fa + Fb − g·M,   I·θ'' = (L/2)·(Fb − Fa),   xa = z − θ·L/2,  xb = z + θ·L/2
//! p3,i' = β_i·(qi − Ac,i·ẋi)/(V30,i + Ac,i·xi)
//! ```
//!
//! # The algebraic loop
//!
//! One cylinder: closed form q = φ(kq, 1/C1 + 1/C2, Q/C2 − p3), p1 = (Q − q)/C2 (docs/model.md).
//! Several: p1 is the unique root of the strictly increasing g(p1) = C2·p1 + Σ qi(p1) − Q,
//! found by a safeguarded Newton iteration (bisection whenever a Newton step leaves the current
//! bracket) to machine precision at every evaluation ([`solve_p1`]). The bracket is
//! [min(0, Q/C2, min p3), max(0, Q/C2, max p3)]: the documented [min(0, min p3), max(Q/C2, max p3)]
//! for Q ≥ 0, and valid for any sign of Q.
//!
//! # p3 ≥ 0
//!
//! The chamber cannot hold a negative pressure (it cavitates). Enforced three ways: flows and
//! forces use max(p3, 0); when p3 ≤ 0 and the computed p3' < 0, p3' is set to 0 (so the piston
//! does not move either); after every step a state p3 < 0 (an RK4 overshoot) is reset to 0.
//! While the clamp is active the mass balance is not kept (vapour fills the volume); none of
//! the built-in scenarios touches it.
//!
//! # Integration
//!
//! Fixed step on the grid t_i = i·dt (never accumulated), `euler`, `rk4` or `implicit`; every
//! table breakpoint must lie on the grid (refused otherwise), and the last stage of a step that
//! ends at a step of a table takes the table's left limit. `implicit` is the L-stable SDIRK2 of
//! [`crate::solve::sdirk`] over [`Circuit::rhs`] with the analytic [`Circuit::jacobian`] (both
//! models, springs and rod), refreshed at the start of every step that starts on a table
//! breakpoint; p3 is projected onto p3 ≥ 0 after each step as for the explicit methods. A step
//! the stepper cannot complete (Newton fails even on 8 substeps, or f turns non-finite) stops
//! the run with status 1 and `t_stop` at its start. The step loop allocates nothing (the
//! implicit stepper's scratch is allocated before it; a refactorisation hands a copy of the
//! small iteration matrix to nalgebra's LU).

use crate::common::table::{off_grid, Table};
use crate::config::{Method, Sim};
pub use crate::model::node;
pub use crate::model::valve::branch_flow;
use nalgebra::DMatrix;

pub mod keys;
mod run;
pub use run::*;

/// Standard gravity used by the rod model unless overridden [m/s²].
pub const G: f64 = 9.81;

/// Signals of one sample per run, in this order (t is stored apart): shape (T,).
pub const SCALAR_SIGNALS: [&str; 2] = ["q_pump", "p1"];
/// Per-cylinder signals: shape (T, cylinders), row-major.
pub const CYLINDER_SIGNALS: [&str; 6] = ["p2", "p3", "x", "v", "q", "area"];
/// Rod signals (only with a rod): shape (T,).
pub const ROD_SIGNALS: [&str; 4] = ["z", "z_dot", "theta", "theta_dot"];

/// One valve / line / cylinder assembly.
#[derive(Clone, Debug, PartialEq)]
pub struct Cylinder {
    /// Spring rate [N/m] (not used with a rod).
    pub k: f64,
    /// Piston area [m²].
    pub ac: f64,
    /// Dead volume at x = 0 [m³].
    pub v30: f64,
    /// Bulk modulus [Pa].
    pub beta: f64,
    /// Valve discharge coefficient.
    pub cd: f64,
    /// Fluid density [kg/m³].
    pub rho: f64,
    /// Laminar line conductance valve → cylinder [m³/(s·Pa)].
    pub c1: f64,
    /// Valve orifice area A(t) [m²].
    pub area: Table,
    /// Initial chamber pressure [Pa].
    pub p3_0: f64,
}

impl Default for Cylinder {
    /// The Simulink example data (docs/model.md), orifice area 0.001·t.
    fn default() -> Self {
        Self {
            k: 5e4,
            ac: 1e-3,
            v30: 2.5e-5,
            beta: 7e8,
            cd: 0.61,
            rho: 800.0,
            c1: 2e-8,
            area: Table {
                t: vec![0.0, 0.1],
                v: vec![0.0, 1e-4],
            },
            p3_0: 0.0,
        }
    }
}

/// A rigid rod on two cylinders (docs/model.md, `hydrod`).
#[derive(Clone, Debug, PartialEq)]
pub struct Rod {
    /// Mass [kg].
    pub m: f64,
    /// Moment of inertia about the centre [kg·m²].
    pub inertia: f64,
    /// Length; the cylinders act at ∓length/2 [m].
    pub length: f64,
    /// Gravity [m/s²].
    pub g: f64,
}

impl Default for Rod {
    fn default() -> Self {
        Self {
            m: 2500.0,
            inertia: 100.0,
            length: 1.5,
            g: G,
        }
    }
}

/// One circuit run, fully specified.
#[derive(Clone, Debug, PartialEq)]
pub struct CircuitConfig {
    /// Pump leakage conductance [m³/(s·Pa)].
    pub c2: f64,
    /// Pump flow Q(t) [m³/s].
    pub flow: Table,
    pub cylinders: Vec<Cylinder>,
    pub rod: Option<Rod>,
    /// Grid and method (`control_period` is not used).
    pub sim: Sim,
}

impl Default for CircuitConfig {
    /// `hydcyl` (docs/model.md).
    fn default() -> Self {
        Self {
            c2: 3e-9,
            flow: Table {
                t: vec![0.0, 0.04, 0.04, 0.05, 0.05],
                v: vec![0.005, 0.005, 0.0, 0.0, 0.005],
            },
            cylinders: vec![Cylinder::default()],
            rod: None,
            sim: Sim {
                t_end: 0.1,
                dt: 1e-5,
                method: Method::Rk4,
                save_every: 10,
                control_period: 0.0,
                t_skip: 0.0,
            },
        }
    }
}

impl CircuitConfig {
    /// The `hydcyl4` example (docs/model.md): four cylinders (K, Ac, β), (K/4, Ac/4, β), (4K, 4Ac, β),
    /// (K, Ac, β/1000) on one pump whose flow halves at 0.05 s, valves opening as 0.02·t.
    pub fn hydcyl4() -> Self {
        let base = Cylinder {
            area: Table::new(vec![0.0, 0.1], vec![0.0, 0.002]).expect("static table"),
            ..Cylinder::default()
        };
        Self {
            flow: Table::new(vec![0.0, 0.05, 0.051], vec![0.005, 0.005, 0.0025])
                .expect("static table"),
            cylinders: vec![
                base.clone(),
                Cylinder {
                    k: 5e4 / 4.0,
                    ac: 1e-3 / 4.0,
                    ..base.clone()
                },
                Cylinder {
                    k: 5e4 * 4.0,
                    ac: 4e-3,
                    ..base.clone()
                },
                Cylinder { beta: 7e5, ..base },
            ],
            ..Self::default()
        }
    }

    /// Number of states: p3 per cylinder, and (z, ż, θ, θ̇) with a rod.
    pub fn n_states(&self) -> usize {
        self.cylinders.len() + if self.rod.is_some() { 4 } else { 0 }
    }

    /// Checks what would make a run meaningless; the message names the key and the value.
    pub fn validate(&self) -> Result<(), String> {
        fn pos(key: &str, v: f64) -> Result<(), String> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{key} = {v}: must be a finite number > 0"))
            }
        }
        fn nonneg(key: &str, v: f64) -> Result<(), String> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(format!("{key} = {v}: must be a finite number >= 0"))
            }
        }
        let s = &self.sim;
        pos("sim.dt", s.dt)?;
        pos("sim.t_end", s.t_end)?;
        nonneg("sim.t_skip", s.t_skip)?;
        s.validate_grid()?;
        pos("pump.c2", self.c2)?;
        if let Some(v) = self.flow.v.iter().find(|v| **v < 0.0) {
            return Err(format!("pump.flow: q = {v}: pump flows must be >= 0"));
        }
        let mut tables = vec![("pump.flow".to_string(), &self.flow)];
        if self.cylinders.is_empty() {
            return Err("cylinder: at least one cylinder is needed".into());
        }
        for (i, c) in self.cylinders.iter().enumerate() {
            let key = |f: &str| format!("cylinder[{}].{f}", i + 1);
            if self.rod.is_none() {
                pos(&key("k"), c.k)?;
            }
            pos(&key("ac"), c.ac)?;
            pos(&key("v30"), c.v30)?;
            pos(&key("beta"), c.beta)?;
            pos(&key("rho"), c.rho)?;
            pos(&key("c1"), c.c1)?;
            nonneg(&key("cd"), c.cd)?;
            nonneg(&key("p3_0"), c.p3_0)?;
            if let Some(v) = c.area.v.iter().find(|v| **v < 0.0) {
                return Err(format!(
                    "{}: a = {v}: orifice areas must be >= 0",
                    key("area")
                ));
            }
            tables.push((key("area"), &c.area));
        }
        if let Some(r) = &self.rod {
            if self.cylinders.len() != 2 {
                return Err(format!(
                    "cylinder: {} cylinders: a rod needs exactly two (A at -length/2, B at +length/2)",
                    self.cylinders.len()
                ));
            }
            pos("rod.m", r.m)?;
            pos("rod.inertia", r.inertia)?;
            pos("rod.length", r.length)?;
            if !r.g.is_finite() {
                return Err(format!("rod.g = {}: must be a finite number", r.g));
            }
        }
        for (k, tb) in tables {
            if let Some(t) = off_grid(tb.breakpoints(s.t_end), s.dt) {
                return Err(format!(
                    "{k}: breakpoint t = {t} is not on the time grid i·dt (dt = {}); move it or change sim.dt",
                    s.dt
                ));
            }
        }
        Ok(())
    }
}

/// The one-cylinder loop in closed form: returns (p1, q).
#[inline]
pub fn p1_single(q_pump: f64, c2: f64, kq: f64, c1: f64, p3: f64) -> (f64, f64) {
    let r = 1.0 / c1 + 1.0 / c2;
    let (q, _) = branch_flow(kq, r, q_pump / c2 - p3);
    ((q_pump - q) / c2, q)
}

/// Root of the strictly increasing g(p) = c2·p + S(p) − q_pump in [lo, hi] (g(lo) ≤ 0 ≤ g(hi)),
/// where `flows(p)` returns (S(p), S'(p)), S' ≥ 0: the safeguarded Newton of
/// [`node::Root`] (the one every algebraic node uses). Returns (p, iterations).
#[inline]
pub fn solve_p1(
    q_pump: f64,
    c2: f64,
    lo: f64,
    hi: f64,
    p0: f64,
    flows: impl Fn(f64) -> (f64, f64),
) -> (f64, u32) {
    node::solve(lo, hi, p0, |p| {
        let (s, ds) = flows(p);
        (c2 * p + s - q_pump, c2 + ds)
    })
}

/// What one right-hand-side evaluation produced, recorded at grid points. Per-cylinder vectors
/// are sized once in [`Aux::new`].
#[derive(Clone, Debug, Default)]
pub struct Aux {
    pub q_pump: f64,
    pub p1: f64,
    /// Relative loop residual |C2·p1 + Σq − Q| / (|Q| + C2·|p1| + Σ|q|).
    pub residual: f64,
    /// Newton iterations of the loop solver (0 for the closed form).
    pub iterations: u32,
    pub p2: Vec<f64>,
    pub p3: Vec<f64>,
    pub x: Vec<f64>,
    pub v: Vec<f64>,
    pub q: Vec<f64>,
    pub area: Vec<f64>,
    /// Chamber volume V3 [m³].
    pub v3: Vec<f64>,
}

impl Aux {
    pub fn new(n: usize) -> Self {
        let z = || vec![0.0; n];
        Self {
            p2: z(),
            p3: z(),
            x: z(),
            v: z(),
            q: z(),
            area: z(),
            v3: z(),
            ..Default::default()
        }
    }
}

/// A circuit ready to evaluate: the configuration and per-cylinder constants.
pub struct Circuit<'a> {
    pub cfg: &'a CircuitConfig,
    /// Cd·sqrt(2/ρ) per cylinder (kq = this · A).
    kq_per_area: Vec<f64>,
}

/// Table value at t; the left limit when `left` (the last stage of a step ending at t).
#[inline]
fn table(tb: &Table, t: f64, left: bool) -> f64 {
    let mut h = 0;
    if left {
        tb.eval_left(t, &mut h)
    } else {
        tb.eval_hint(t, &mut h)
    }
}

impl<'a> Circuit<'a> {
    pub fn new(cfg: &'a CircuitConfig) -> Self {
        let kq_per_area = cfg
            .cylinders
            .iter()
            .map(|c| c.cd * (2.0 / c.rho).sqrt())
            .collect();
        Self { cfg, kq_per_area }
    }

    pub fn n_states(&self) -> usize {
        self.cfg.n_states()
    }

    /// p3 = p3_0 per cylinder; the rod at rest at z = θ = 0.
    pub fn initial_state(&self, x: &mut [f64]) {
        x.iter_mut().for_each(|v| *v = 0.0);
        for (i, c) in self.cfg.cylinders.iter().enumerate() {
            x[i] = c.p3_0;
        }
    }

    /// Pump pressure p1 for flow `qp`, state `x` and orifice coefficients `kq`: the closed form
    /// for one cylinder (which also returns its flow), the safeguarded Newton of [`solve_p1`]
    /// for several (with its iteration count).
    #[inline]
    fn pump_pressure(&self, qp: f64, x: &[f64], kq: &[f64]) -> (f64, f64, u32) {
        let cyl = &self.cfg.cylinders;
        let n = cyl.len();
        let c2 = self.cfg.c2;
        let p3 = |i: usize| x[i].max(0.0);
        if n == 1 {
            let (p1, q) = p1_single(qp, c2, kq[0], cyl[0].c1, p3(0));
            return (p1, q, 0);
        }
        let (mut lo, mut hi) = (0.0f64.min(qp / c2), 0.0f64.max(qp / c2));
        for i in 0..n {
            lo = lo.min(p3(i));
            hi = hi.max(p3(i));
        }
        // start: each branch replaced by its secant conductance qi/di at p1 = Q/C2 (no
        // flow), so nearly closed valves leave p1 near Q/C2 and open ones pull it to p3
        let p_ref = qp / c2;
        let (mut num, mut den) = (qp, c2);
        for (i, c) in cyl.iter().enumerate() {
            let d = p_ref - p3(i);
            let gi = if d != 0.0 {
                branch_flow(kq[i], 1.0 / c.c1, d).0 / d
            } else {
                branch_flow(kq[i], 1.0 / c.c1, d).1
            };
            num += gi * p3(i);
            den += gi;
        }
        let flows = |p: f64| {
            let (mut s, mut ds) = (0.0, 0.0);
            for (i, c) in cyl.iter().enumerate() {
                let (qi, dqi) = branch_flow(kq[i], 1.0 / c.c1, p - p3(i));
                s += qi;
                ds += dqi;
            }
            (s, ds)
        };
        let (p1, it) = solve_p1(qp, c2, lo, hi, num / den, flows);
        (p1, 0.0, it)
    }

    /// ∂f/∂x of [`Circuit::rhs`] at (t, x), analytic (the p3 ≥ 0 clamp included), into `jac`
    /// (n_states × n_states). `scratch` holds at least 3 × cylinders numbers.
    ///
    /// With p1 eliminated: (C2 + ΣY)·dp1 = Σ Yj·dp3j, so dqi/dp3j = Yi·(Yj/(C2 + ΣY) − δij),
    /// Yi = dqi/d(p1 − p3i) the series conductance of orifice and line ([`branch_flow`]; C1 at
    /// zero flow). Spring: p3i' = qi/Capi(p3i), Capi = V3i/βi + Aci²/Ki, dCapi/dp3i =
    /// Aci²/(Ki·βi). Rod: p3i' = βi·(qi − Aci·ẋi)/V3i with V3i = V30i + Aci·xi.
    pub fn jacobian(
        &self,
        t: f64,
        left: bool,
        x: &[f64],
        jac: &mut DMatrix<f64>,
        scratch: &mut [f64],
    ) {
        let cfg = self.cfg;
        let cyl = &cfg.cylinders;
        let n = cyl.len();
        let (kq, rest) = scratch.split_at_mut(n);
        let (y, rest) = rest.split_at_mut(n);
        let q = &mut rest[..n];
        let qp = table(&cfg.flow, t, left);
        for (i, c) in cyl.iter().enumerate() {
            kq[i] = self.kq_per_area[i] * table(&c.area, t, left);
        }
        let (p1, _, _) = self.pump_pressure(qp, x, kq);
        let p3 = |i: usize| x[i].max(0.0);
        // ∂p3/∂x of p3 = max(x, 0), taking the side of rising pressure at x = 0
        let active = |i: usize| if x[i] >= 0.0 { 1.0 } else { 0.0 };
        let mut sy = cfg.c2;
        for (i, c) in cyl.iter().enumerate() {
            let (qi, yi) = branch_flow(kq[i], 1.0 / c.c1, p1 - p3(i));
            q[i] = qi;
            y[i] = yi;
            sy += yi;
        }
        jac.fill(0.0);
        let rod = cfg.rod.as_ref();
        let h = rod.map_or(0.0, |r| 0.5 * r.length);
        for (i, c) in cyl.iter().enumerate() {
            // dqi/dxj = Yi·(Yj/ΣY − δij)·active_j
            let dq = |j: usize| {
                let own = if i == j { 1.0 } else { 0.0 };
                y[i] * (y[j] / sy - own) * active(j)
            };
            match rod {
                None => {
                    let v3 = c.v30 + c.ac * c.ac * p3(i) / c.k;
                    let cap = v3 / c.beta + c.ac * c.ac / c.k;
                    let d = q[i] / cap;
                    if x[i] <= 0.0 && d < 0.0 {
                        continue; // clamped: p3' = 0 here
                    }
                    let dcap = c.ac * c.ac / (c.k * c.beta);
                    for j in 0..n {
                        jac[(i, j)] = dq(j) / cap;
                    }
                    jac[(i, i)] -= active(i) * q[i] * dcap / (cap * cap);
                }
                Some(_) => {
                    let sgn = if i == 0 { -1.0 } else { 1.0 };
                    let pos = x[n] + sgn * h * x[n + 2];
                    let vel = x[n + 1] + sgn * h * x[n + 3];
                    let v3 = c.v30 + c.ac * pos;
                    let d = c.beta * (q[i] - c.ac * vel) / v3;
                    if x[i] <= 0.0 && d < 0.0 {
                        continue;
                    }
                    for j in 0..n {
                        jac[(i, j)] = c.beta * dq(j) / v3;
                    }
                    jac[(i, n)] = -d * c.ac / v3;
                    jac[(i, n + 2)] = -d * c.ac * sgn * h / v3;
                    jac[(i, n + 1)] = -c.beta * c.ac / v3;
                    jac[(i, n + 3)] = -c.beta * c.ac * sgn * h / v3;
                }
            }
        }
        if let Some(r) = rod {
            jac[(n, n + 1)] = 1.0;
            jac[(n + 2, n + 3)] = 1.0;
            for (i, c) in cyl.iter().enumerate() {
                let sgn = if i == 0 { -1.0 } else { 1.0 };
                jac[(n + 1, i)] = c.ac * active(i) / r.m;
                jac[(n + 3, i)] = sgn * h * c.ac * active(i) / r.inertia;
            }
        }
    }

    /// Derivatives dx = f(t, x): the hook for any integrator (an implicit one included).
    /// `left` takes the tables' left limits at t (the last stage of a step ending at a jump).
    #[inline]
    pub fn rhs(&self, t: f64, left: bool, x: &[f64], dx: &mut [f64]) {
        self.eval(t, left, x, dx, None);
    }

    /// [`Circuit::rhs`], and every recorded signal into `aux` when given. No allocation:
    /// the orifice coefficients kq live in dx until p3' overwrites them.
    #[inline]
    pub fn eval(&self, t: f64, left: bool, x: &[f64], dx: &mut [f64], mut aux: Option<&mut Aux>) {
        let cfg = self.cfg;
        let cyl = &cfg.cylinders;
        let n = cyl.len();
        let c2 = cfg.c2;
        let p3 = |i: usize| x[i].max(0.0);
        let qp = table(&cfg.flow, t, left);
        for (i, c) in cyl.iter().enumerate() {
            dx[i] = self.kq_per_area[i] * table(&c.area, t, left);
        }
        let (p1, q_single, it) = self.pump_pressure(qp, x, &dx[..n]);
        let rod = cfg.rod.as_ref();
        let h = rod.map_or(0.0, |r| 0.5 * r.length);
        let mut force = [0.0; 2];
        let (mut sum, mut scale) = (c2 * p1 - qp, qp.abs() + c2 * p1.abs());
        for (i, c) in cyl.iter().enumerate() {
            let q = if n == 1 {
                q_single
            } else {
                branch_flow(dx[i], 1.0 / c.c1, p1 - p3(i)).0
            };
            sum += q;
            scale += q.abs();
            // position, chamber volume, p3' and the piston velocity (massless: from p3')
            let (pos, v3, d, vel) = match rod {
                None => {
                    let pos = c.ac * p3(i) / c.k;
                    let v3 = c.v30 + c.ac * pos;
                    let mut d = q / (v3 / c.beta + c.ac * c.ac / c.k);
                    // p3 >= 0: a chamber at zero pressure cannot be emptied further (cavitation)
                    if x[i] <= 0.0 && d < 0.0 {
                        d = 0.0;
                    }
                    (pos, v3, d, c.ac * d / c.k)
                }
                Some(_) => {
                    let sgn = if i == 0 { -1.0 } else { 1.0 };
                    let pos = x[n] + sgn * h * x[n + 2];
                    let vel = x[n + 1] + sgn * h * x[n + 3];
                    let v3 = c.v30 + c.ac * pos;
                    let mut d = c.beta * (q - c.ac * vel) / v3;
                    if x[i] <= 0.0 && d < 0.0 {
                        d = 0.0;
                    }
                    force[i] = c.ac * p3(i);
                    (pos, v3, d, vel)
                }
            };
            dx[i] = d;
            if let Some(a) = aux.as_deref_mut() {
                a.p3[i] = p3(i);
                a.p2[i] = p3(i) + q / c.c1;
                a.q[i] = q;
                a.x[i] = pos;
                a.v[i] = vel;
                a.v3[i] = v3;
                a.area[i] = table(&c.area, t, left);
            }
        }
        if let Some(r) = rod {
            dx[n] = x[n + 1];
            dx[n + 1] = (force[0] + force[1]) / r.m - r.g;
            dx[n + 2] = x[n + 3];
            dx[n + 3] = h * (force[1] - force[0]) / r.inertia;
        }
        if let Some(a) = aux {
            a.q_pump = qp;
            a.p1 = p1;
            a.iterations = it;
            a.residual = if scale > 0.0 { sum.abs() / scale } else { 0.0 };
        }
    }
}

pub use crate::solve::guidance::circuit::{guidance, worst_case_modes};

#[cfg(test)]
mod tests {
    #![allow(clippy::field_reassign_with_default)]
    use super::*;
    use crate::solve::guidance::balanced_eigenvalues;
    use std::sync::atomic::AtomicBool;

    const EPS: f64 = f64::EPSILON;

    /// Deterministic pseudo-random numbers in [0, 1).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    #[test]
    fn branch_flow_solves_orifice_plus_line() {
        let r = 1.0 / 2e-8;
        for kq in [1e-9, 3.05e-7, 6.1e-5, 1e-2] {
            for d in [-3e7, -1e5, -1.0, -1e-9, 0.0, 1e-9, 1.0, 1e3, 1.7e6, 3e7] {
                let (q, dq) = branch_flow(kq, r, d);
                // |d| = r|q| + q²/kq², evaluated in the form with the least cancellation
                let back = r * q.abs() + q * q / (kq * kq);
                assert!(
                    (back - d.abs()).abs() <= 4.0 * EPS * d.abs(),
                    "kq {kq} d {d}: q {q} gives {back}"
                );
                assert!(q.signum() * d.signum() >= 0.0);
                if d == 0.0 {
                    continue;
                }
                let hstep = 1e-6 * d.abs();
                let fd = (branch_flow(kq, r, d + hstep).0 - branch_flow(kq, r, d - hstep).0)
                    / (2.0 * hstep);
                assert!(
                    (fd - dq).abs() <= 1e-5 * dq,
                    "kq {kq} d {d}: dq {dq} fd {fd}"
                );
            }
        }
        assert_eq!(branch_flow(0.0, r, 1e6), (0.0, 0.0));
        assert_eq!(branch_flow(1e-6, r, 0.0).1, 1.0 / r);
    }

    #[test]
    fn single_cylinder_closed_form_closes_the_loop() {
        let (c2, c1) = (3e-9, 2e-8);
        for (qp, kq, p3) in [
            (0.005, 6.1e-7, 0.0),
            (0.005, 6.1e-5, 1e6),
            (0.0, 3e-6, 1.6e6),
            (0.005, 0.0, 5e5),
            (0.002, 1e-3, 2e6),
        ] {
            let (p1, q) = p1_single(qp, c2, kq, c1, p3);
            let res = c2 * p1 + q - qp;
            assert!(
                res.abs() <= 4.0 * EPS * (qp + c2 * p1.abs() + q.abs()),
                "residual {res}"
            );
            // the same q through orifice and line from the p1 found
            let (q2, _) = branch_flow(kq, 1.0 / c1, p1 - p3);
            assert!((q2 - q).abs() <= 1e-9 * q.abs().max(1e-12), "{q} vs {q2}");
        }
    }

    fn g(qp: f64, c2: f64, kq: &[f64], c1: &[f64], p3: &[f64], p: f64) -> (f64, f64) {
        let mut s = c2 * p - qp;
        let mut scale = qp.abs() + c2 * p.abs();
        for i in 0..kq.len() {
            let q = branch_flow(kq[i], 1.0 / c1[i], p - p3[i]).0;
            s += q;
            scale += q.abs();
        }
        (s, scale)
    }

    #[test]
    fn newton_loop_solver_reaches_machine_precision_for_many_cylinders() {
        let mut rng = Lcg(7);
        let mut worst = 0.0f64;
        let mut max_it = 0;
        for case in 0..4000 {
            let n = 2 + case % 7;
            let c2 = 3e-9 * 10f64.powf(2.0 * rng.next() - 1.0);
            let qp = if case % 11 == 0 {
                0.0
            } else {
                0.01 * rng.next()
            };
            let kq: Vec<f64> = (0..n)
                .map(|i| {
                    if (case + i) % 13 == 0 {
                        0.0
                    } else {
                        6.1e-5 * 10f64.powf(-4.0 * rng.next())
                    }
                })
                .collect();
            let c1: Vec<f64> = (0..n)
                .map(|_| 2e-8 * 10f64.powf(2.0 * rng.next() - 1.0))
                .collect();
            let p3: Vec<f64> = (0..n)
                .map(|_| {
                    if rng.next() < 0.2 {
                        0.0
                    } else {
                        4e6 * rng.next()
                    }
                })
                .collect();
            let lo = p3.iter().fold(0.0f64.min(qp / c2), |a, &b| a.min(b));
            let hi = p3.iter().fold(0.0f64.max(qp / c2), |a, &b| a.max(b));
            // the bracket brackets
            assert!(g(qp, c2, &kq, &c1, &p3, lo).0 <= 0.0 && g(qp, c2, &kq, &c1, &p3, hi).0 >= 0.0);
            let p0 = lo + (hi - lo) * rng.next();
            let flows = |p: f64| {
                let (mut s, mut ds) = (0.0, 0.0);
                for i in 0..n {
                    let (q, dq) = branch_flow(kq[i], 1.0 / c1[i], p - p3[i]);
                    s += q;
                    ds += dq;
                }
                (s, ds)
            };
            let (p, it) = solve_p1(qp, c2, lo, hi, p0, flows);
            assert!(p >= lo && p <= hi);
            let (res, scale) = g(qp, c2, &kq, &c1, &p3, p);
            let rel = if scale > 0.0 { res.abs() / scale } else { 0.0 };
            worst = worst.max(rel);
            max_it = max_it.max(it);
            // a neighbouring double is not better by more than rounding: p is the root to
            // machine precision
            let up = g(qp, c2, &kq, &c1, &p3, p + 4.0 * EPS * p.abs().max(1e-300)).0;
            let dn = g(qp, c2, &kq, &c1, &p3, p - 4.0 * EPS * p.abs().max(1e-300)).0;
            assert!(
                up >= -8.0 * EPS * scale && dn <= 8.0 * EPS * scale,
                "case {case}: root not bracketed by its neighbours"
            );
            // rounding in evaluating g itself: each qi carries a few ulp, the sum n more
            assert!(
                rel <= (n as f64 + 4.0) * 2.0 * EPS,
                "case {case}: relative residual {rel:e} after {it} iterations"
            );
        }
        eprintln!("worst relative residual {worst:e}, at most {max_it} iterations");
        // from a random start; the circuit starts from the wide-open estimate and needs ~7
        assert!(max_it <= 40, "{max_it} iterations");
    }

    #[test]
    fn newton_agrees_with_closed_form_for_one_cylinder() {
        // Solve the one-cylinder loop through the general solver and compare.
        let (c2, c1) = (3e-9, 2e-8);
        for (qp, kq, p3) in [
            (0.005, 6.1e-7, 0.0),
            (0.005, 6.1e-5, 1e6),
            (0.0, 3e-6, 1.6e6),
            (0.002, 1e-3, 2e6),
        ] {
            let (p1, _) = p1_single(qp, c2, kq, c1, p3);
            let lo = 0.0f64.min(p3);
            let hi = (qp / c2).max(p3);
            let (pn, _) = solve_p1(qp, c2, lo, hi, 0.5 * (lo + hi), |p| {
                branch_flow(kq, 1.0 / c1, p - p3)
            });
            assert!((pn - p1).abs() <= 1e-12 * p1.abs().max(1.0), "{pn} vs {p1}");
        }
    }

    #[test]
    fn hydcyl_reaches_the_steady_state() {
        let mut c = CircuitConfig::default();
        c.sim.t_end = 0.3;
        let out = simulate(&c, &AtomicBool::new(false));
        assert_eq!(out.status, 0, "{:?}", out.error);
        let k = out.n_saved - 1;
        let ps = 0.005 / 3e-9;
        let (p1, p2, p3, x) = (
            out.scalar[1][k],
            out.cylinder[0][k],
            out.cylinder[1][k],
            out.cylinder[2][k],
        );
        for p in [p1, p2, p3] {
            assert!((p - ps).abs() < 1e-8 * ps, "{p} vs {ps}");
        }
        assert!((x - 1e-3 * ps / 5e4).abs() < 1e-8 * x);
        let m: std::collections::HashMap<_, _> = out.metrics.iter().cloned().collect();
        assert_eq!(m["status"], 0.0);
        assert!((m["final_x_1"] - x).abs() == 0.0);
    }

    #[test]
    fn several_cylinders_keep_the_loop_closed_every_step() {
        let c = CircuitConfig::hydcyl4();
        let out = simulate(&c, &AtomicBool::new(false));
        assert_eq!(out.status, 0);
        let m: std::collections::HashMap<_, _> = out.metrics.iter().cloned().collect();
        eprintln!(
            "max residual {:e}, max iterations {}",
            m["max_loop_residual"], m["max_newton_iterations"]
        );
        assert!(m["max_loop_residual"] <= 16.0 * EPS);
        // conservation at every sample
        for k in 0..out.n_saved {
            let q: f64 = out.cylinder[4][k * 4..k * 4 + 4].iter().sum();
            let lhs = out.scalar[0][k];
            let rhs = c.c2 * out.scalar[1][k] + q;
            assert!((lhs - rhs).abs() <= 16.0 * EPS * lhs.abs().max(1e-12));
        }
    }

    #[test]
    fn refusals() {
        let mut c = CircuitConfig::default();
        c.sim.dt = 1e-4;
        c.flow = Table::new(vec![0.0, 0.04005, 0.04005], vec![0.005, 0.005, 0.0]).unwrap();
        let out = simulate(&c, &AtomicBool::new(false));
        assert_eq!(out.status, STATUS_INVALID);
        let e = out.error.unwrap();
        assert!(
            e.contains("pump.flow") && e.contains("0.04005") && e.contains("grid"),
            "{e}"
        );
        let mut c = CircuitConfig::default();
        c.rod = Some(Rod::default());
        assert!(c.validate().unwrap_err().contains("exactly two"));
        let mut c = CircuitConfig::default();
        c.cylinders[0].beta = -1.0;
        assert!(c.validate().unwrap_err().contains("cylinder[1].beta"));
    }

    #[test]
    fn rod_at_rest_with_closed_valves_stays_put() {
        let r = Rod::default();
        let p0 = r.g * r.m / (2.0 * 1e-3);
        let closed = Table::constant(0.0);
        let cyl = Cylinder {
            area: closed,
            p3_0: p0,
            ..Cylinder::default()
        };
        let c = CircuitConfig {
            c2: 3e-10,
            flow: Table::constant(0.005),
            cylinders: vec![cyl.clone(), cyl],
            rod: Some(r),
            sim: Sim {
                t_end: 0.01,
                dt: 1e-6,
                ..CircuitConfig::default().sim
            },
        };
        let out = simulate(&c, &AtomicBool::new(false));
        assert_eq!(out.status, 0, "{:?}", out.error);
        let k = out.n_saved - 1;
        assert!(out.rod[0][k].abs() < 1e-12 && out.rod[2][k].abs() < 1e-12);
        assert!((out.scalar[1][k] - 0.005 / 3e-10).abs() < 1e-6);
    }

    fn hydrod() -> CircuitConfig {
        let r = Rod::default();
        let p0 = r.g * r.m / (2.0 * 1e-3);
        let tri = |phase: bool| {
            let t: Vec<f64> = (0..=10).map(|k| k as f64 * 0.01).collect();
            let v = (0..=10)
                .map(|k| if (k % 2 == 1) != phase { 1e-5 } else { 0.0 })
                .collect();
            Table::new(t, v).unwrap()
        };
        let cyl = |phase| Cylinder {
            area: tri(phase),
            p3_0: p0,
            ..Cylinder::default()
        };
        CircuitConfig {
            c2: 3e-10,
            flow: Table::constant(0.005),
            cylinders: vec![cyl(false), cyl(true)],
            rod: Some(r),
            sim: Sim {
                t_end: 0.1,
                dt: 1e-6,
                save_every: 100,
                ..CircuitConfig::default().sim
            },
        }
    }

    #[test]
    fn analytic_jacobian_matches_differences() {
        let mut rng = Lcg(11);
        for (name, cfg) in [
            ("hydcyl", CircuitConfig::default()),
            ("hydcyl4", CircuitConfig::hydcyl4()),
            ("hydrod", hydrod()),
        ] {
            let circ = Circuit::new(&cfg);
            let n = circ.n_states();
            let nc = cfg.cylinders.len();
            let mut jac = DMatrix::zeros(n, n);
            let mut scratch = vec![0.0; 3 * nc];
            let (mut f1, mut f2) = (vec![0.0; n], vec![0.0; n]);
            let mut worst = 0.0f64;
            for _ in 0..200 {
                let t = 0.1 * rng.next();
                let mut x = vec![0.0; n];
                for i in 0..nc {
                    x[i] = if cfg.rod.is_some() {
                        1.2e7 * (0.9 + 0.2 * rng.next())
                    } else {
                        2e6 * rng.next() + 1e3
                    };
                }
                if cfg.rod.is_some() {
                    for j in 0..4 {
                        x[nc + j] = 1e-3 * (2.0 * rng.next() - 1.0);
                    }
                }
                circ.jacobian(t, false, &x, &mut jac, &mut scratch);
                for j in 0..n {
                    let hj = 1e-6 * x[j].abs().max(if j < nc { 1e3 } else { 1e-4 });
                    let mut xp = x.clone();
                    xp[j] += hj;
                    circ.rhs(t, false, &xp, &mut f1);
                    xp[j] = x[j] - hj;
                    circ.rhs(t, false, &xp, &mut f2);
                    // column scale: the largest entry of the column or row it couples into
                    for i in 0..n {
                        let fd = (f1[i] - f2[i]) / (2.0 * hj);
                        let sc = jac.row(i).amax().max(fd.abs()).max(1e-300);
                        let err = (fd - jac[(i, j)]).abs() / sc;
                        worst = worst.max(err);
                        assert!(
                            err < 1e-4,
                            "{name}: J[{i},{j}] = {:e}, differences {fd:e} at t = {t}, x = {x:?}",
                            jac[(i, j)]
                        );
                    }
                }
            }
            eprintln!("{name}: worst relative Jacobian error {worst:.1e}");
        }
    }

    fn run(cfg: &CircuitConfig) -> CircuitOut {
        simulate(cfg, &AtomicBool::new(false))
    }

    #[test]
    fn implicit_hydcyl_converges_at_second_order() {
        // against rk4 at dt = 1e-6; the implicit error falls ~4× per halving of dt
        let mut fine = CircuitConfig::default();
        fine.sim.dt = 1e-6;
        fine.sim.save_every = 1000;
        let reference = run(&fine);
        assert_eq!(reference.status, 0);
        let mut errs = vec![];
        for dt in [1e-4, 5e-5, 2.5e-5] {
            let mut c = CircuitConfig::default();
            c.sim.dt = dt;
            c.sim.method = Method::Implicit;
            c.sim.save_every = (1e-3 / dt).round() as usize;
            let out = run(&c);
            assert_eq!(out.status, 0, "{:?}", out.error);
            assert_eq!(out.n_saved, reference.n_saved);
            let err = (0..out.n_saved)
                .map(|k| (out.cylinder[1][k] - reference.cylinder[1][k]).abs())
                .fold(0.0, f64::max);

            errs.push(err);
        }
        let ps = 0.005 / 3e-9;
        eprintln!(
            "implicit hydcyl max |p3 error| / Ps at dt = 1e-4, 5e-5, 2.5e-5: {:?}",
            errs.iter().map(|e| e / ps).collect::<Vec<_>>()
        );
        for w in errs.windows(2) {
            let order = (w[0] / w[1]).log2();
            assert!(order > 1.7, "observed order {order}: {errs:?}");
        }
        assert!(errs[0] < 1e-3 * ps);
    }

    #[test]
    fn implicit_is_stable_where_rk4_is_not() {
        // hydcyl4 with cylinder 2's spring 1000× stiffer: its pressure mode reaches ~5e5 1/s
        // near zero valve flow, so RK4 at dt = 1e-5 (|λ|·dt ≈ 5, beyond its 2.8) is unstable
        // there; the orifice's falling conductance at larger flow and the p3 ≥ 0 clamp keep it
        // finite, but cylinder 2 chatters between 0 and 1.2 MPa. The implicit method at the
        // same dt stays on the reference.
        let mut c = CircuitConfig::hydcyl4();
        c.cylinders[1].k *= 1000.0;
        c.sim.save_every = 100;
        let mut fine = c.clone();
        fine.sim.dt = 1e-7;
        fine.sim.save_every = 10000;
        let reference = run(&fine);
        assert_eq!(reference.status, 0);
        let err = |out: &CircuitOut| {
            let mut worst = 0.0f64;
            for k in 0..out.n_saved {
                for i in 0..4 {
                    let (a, b) = (out.cylinder[1][k * 4 + i], reference.cylinder[1][k * 4 + i]);
                    worst = worst.max((a - b).abs());
                }
            }
            worst
        };
        let pmax = reference.cylinder[1].iter().fold(0.0f64, |a, &b| a.max(b));
        let mut rk = c.clone();
        rk.sim.method = Method::Rk4;
        let out = run(&rk);
        let rk_err = if out.status == 0 {
            err(&out)
        } else {
            f64::INFINITY
        };
        c.sim.method = Method::Implicit;
        let out = run(&c);
        assert_eq!(out.status, 0, "{:?}", out.error);
        let imp_err = err(&out);
        eprintln!(
            "stiff hydcyl4, dt = 1e-5: max |p3 error| / max p3: rk4 {:.2e}, implicit {:.2e}",
            rk_err / pmax,
            imp_err / pmax
        );
        assert!(rk_err > 0.2 * pmax, "{rk_err}");
        assert!(imp_err < 1e-3 * pmax, "{imp_err}");
    }

    #[test]
    fn implicit_hydrod_matches_rk4() {
        let c = hydrod();
        let reference = run(&c);
        assert_eq!(reference.status, 0);
        let mut imp = c.clone();
        imp.sim.method = Method::Implicit;
        imp.sim.dt = 1e-5;
        imp.sim.save_every = 10;
        let out = run(&imp);
        assert_eq!(out.status, 0, "{:?}", out.error);
        let mut worst = [0.0f64; 2];
        let zmax = reference.rod[0].iter().fold(0.0f64, |a, &b| a.max(b.abs()));
        for k in 0..out.n_saved {
            worst[0] = worst[0].max((out.rod[0][k] - reference.rod[0][k]).abs());
            for i in 0..2 {
                worst[1] = worst[1]
                    .max((out.cylinder[1][k * 2 + i] - reference.cylinder[1][k * 2 + i]).abs());
            }
        }
        eprintln!("hydrod implicit dt = 1e-5 vs rk4 dt = 1e-6: max |z error| = {:.3e} m (max |z| {zmax:.3e}), max |p3 error| = {:.3e} Pa", worst[0], worst[1]);
        assert!(worst[0] < 1e-2 * zmax);
    }

    #[test]
    fn failing_implicit_step_stops_with_status_1() {
        // a non-finite input: a table value so large the loop overflows
        let mut c = CircuitConfig::default();
        c.sim.method = Method::Implicit;
        c.flow = Table::new(vec![0.0, 0.05, 0.05], vec![0.005, 0.005, 1e300]).unwrap();
        let out = run(&c);
        assert_eq!(out.status, STATUS_NON_FINITE, "{:?}", out.error);
        assert!(
            out.t_stop <= 0.05 + 1e-12 && out.t_stop > 0.04,
            "{}",
            out.t_stop
        );
    }

    #[test]
    fn guidance_for_the_builtins_and_a_stiff_variant() {
        use crate::solve::guidance::Verdict;
        for (name, cfg, lam) in [
            ("hydcyl", CircuitConfig::default(), 130.0),
            ("hydcyl4", CircuitConfig::hydcyl4(), 3.15e3),
            ("hydrod", hydrod(), 5.6e5),
        ] {
            let g = guidance(&cfg);
            eprintln!("{name}: {}", g.message);
            for m in &g.modes {
                eprintln!(
                    "  {:<70} λ = {:.4e} {:+.4e}i",
                    m.name, m.lambda.re, m.lambda.im
                );
            }
            assert_eq!(g.verdict, Verdict::Ok, "{name}: {}", g.message);
            let fastest = g.modes[0].magnitude();
            assert!((fastest / lam - 1.0).abs() < 0.05, "{name}: {fastest}");
        }
        // the agreement with the differences of the nonlinear rhs near zero flow (hydcyl4 at
        // t = 0.1, valves wide, at its steady state p3 = p1 = Q/C2)
        let cfg = CircuitConfig::hydcyl4();
        let circ = Circuit::new(&cfg);
        let mut jac = DMatrix::zeros(4, 4);
        let mut scratch = vec![0.0; 12];
        let x = vec![0.0025 / 3e-9; 4];
        circ.jacobian(0.1, false, &x, &mut jac, &mut scratch);
        let mut e = balanced_eigenvalues(&jac);
        e.sort_by(|a, b| b.norm().total_cmp(&a.norm()));
        let worst = worst_case_modes(&cfg)[0].magnitude();
        eprintln!(
            "hydcyl4 at zero flow, t = 0.1: |λ| = {:.4e}, worst case {worst:.4e}",
            e[0].norm()
        );
        assert!(e[0].norm() <= worst * (1.0 + 1e-6) && e[0].norm() > 0.9 * worst);
        // the stiff variant of `implicit_is_stable_where_rk4_is_not` is refused for rk4 at 1e-5
        let mut c = CircuitConfig::hydcyl4();
        c.cylinders[1].k *= 1000.0;
        let g = guidance(&c);
        eprintln!("stiff hydcyl4: {}", g.message);
        assert_eq!(g.verdict, Verdict::Unstable);
        assert!(g.message.contains("cylinder 2"), "{}", g.message);
        c.sim.method = Method::Implicit;
        assert_eq!(guidance(&c).verdict, Verdict::Ok);
    }

    #[test]
    fn grid_and_save_every() {
        let mut c = CircuitConfig::default();
        c.sim.save_every = 7;
        let out = simulate(&c, &AtomicBool::new(false));
        assert_eq!(out.n_saved, 10000 / 7 + 1);
        assert_eq!(out.t[3], 21.0 * 1e-5);
        assert_eq!(out.t[0], 0.0);
        // the step of Q at 0.04 (on the grid) shows as a jump of the pump flow
        let mut c = CircuitConfig::default();
        c.sim.save_every = 1;
        let out = simulate(&c, &AtomicBool::new(false));
        assert_eq!(out.scalar[0][3999], 0.005);
        assert_eq!(out.scalar[0][4000], 0.0);
        assert_eq!(out.scalar[0][5000], 0.005);
    }
}
