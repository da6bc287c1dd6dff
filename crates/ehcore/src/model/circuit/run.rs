//! Running one circuit on the grid: explicit or implicit steps, the p3 ≥ 0 projection, the
//! status, the running metrics and the stored samples.

use super::*;
use crate::common::CANCEL_POLL_MASK;
use crate::config::Method;
use crate::solve::sdirk::{OdeSystem, Options, Sdirk};
use crate::status::Status;
use std::sync::atomic::{AtomicBool, Ordering};

/// Outcome of a run ([`Status`] by code): 0 ok, 1 non-finite state (stopped at `t_stop`), 2 a chamber volume
/// V3 ≤ 0 (the piston bottomed out; rod model only; stopped), 3 invalid configuration (refused
/// before running, see `error`), 4 cancelled.
pub const STATUS_OK: u8 = Status::Ok.code();
pub const STATUS_NON_FINITE: u8 = Status::NonFinite.code();
pub const STATUS_VOLUME: u8 = Status::ChamberVolume.code();
pub const STATUS_INVALID: u8 = Status::Invalid.code();
pub const STATUS_CANCELLED: u8 = Status::Cancelled.code();

/// Stored outputs of one run. Samples after a stop are NaN.
#[derive(Clone, Debug, Default)]
pub struct CircuitOut {
    /// t_k = k·save_every·dt.
    pub t: Vec<f64>,
    pub n_cylinders: usize,
    pub n_saved: usize,
    /// [`SCALAR_SIGNALS`], each of length n_saved.
    pub scalar: Vec<Vec<f64>>,
    /// [`CYLINDER_SIGNALS`], each n_saved × n_cylinders, row-major ([sample][cylinder]).
    pub cylinder: Vec<Vec<f64>>,
    /// [`ROD_SIGNALS`] with a rod (each n_saved), empty otherwise.
    pub rod: Vec<Vec<f64>>,
    /// Name and value, see [`metric_names`].
    pub metrics: Vec<(String, f64)>,
    pub status: u8,
    pub t_stop: f64,
    pub error: Option<String>,
}

/// Metric names for `n` cylinders (cylinders numbered from 1, as in "cylinder 1"), over the grid
/// points with t ≥ sim.t_skip:
///
/// - `status`, `t_stop` (t_end when the run finished);
/// - `max_p1`, `min_p1`, `mean_p1`, `final_p1` (pump pressure [Pa]; final = at t_end);
/// - `max_loop_residual`: largest relative residual |C2·p1 + Σq − Q|/(|Q| + C2|p1| + Σ|q|) of the
///   algebraic loop at the grid points (all of them, t_skip not applied); `max_newton_iterations`;
/// - per cylinder i: `max_p3_i`, `final_p3_i`, `max_x_i`, `final_x_i`, `max_abs_v_i`;
/// - with a rod: `max_z`, `min_z`, `final_z`, `max_abs_theta`, `final_theta`.
///
/// Every value except status and t_stop is NaN unless the run finished (status 0).
pub fn metric_names(n: usize, rod: bool) -> Vec<String> {
    let mut m: Vec<String> = [
        "status",
        "t_stop",
        "max_p1",
        "min_p1",
        "mean_p1",
        "final_p1",
        "max_loop_residual",
        "max_newton_iterations",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for i in 1..=n {
        for f in ["max_p3", "final_p3", "max_x", "final_x", "max_abs_v"] {
            m.push(format!("{f}_{i}"));
        }
    }
    if rod {
        m.extend(
            ["max_z", "min_z", "final_z", "max_abs_theta", "final_theta"]
                .iter()
                .map(|s| s.to_string()),
        );
    }
    m
}

/// Running metrics (memory O(cylinders)).
struct Accum {
    n: f64,
    max_p1: f64,
    min_p1: f64,
    sum_p1: f64,
    max_res: f64,
    max_it: u32,
    max_p3: Vec<f64>,
    max_x: Vec<f64>,
    max_v: Vec<f64>,
    max_z: f64,
    min_z: f64,
    max_th: f64,
}

impl Accum {
    fn new(n: usize) -> Self {
        let ninf = f64::NEG_INFINITY;
        Self {
            n: 0.0,
            max_p1: ninf,
            min_p1: f64::INFINITY,
            sum_p1: 0.0,
            max_res: 0.0,
            max_it: 0,
            max_p3: vec![ninf; n],
            max_x: vec![ninf; n],
            max_v: vec![0.0; n],
            max_z: ninf,
            min_z: f64::INFINITY,
            max_th: 0.0,
        }
    }

    #[inline]
    fn add(&mut self, a: &Aux, x: &[f64], rod: bool) {
        self.n += 1.0;
        self.max_p1 = self.max_p1.max(a.p1);
        self.min_p1 = self.min_p1.min(a.p1);
        self.sum_p1 += a.p1;
        for i in 0..a.p3.len() {
            self.max_p3[i] = self.max_p3[i].max(a.p3[i]);
            self.max_x[i] = self.max_x[i].max(a.x[i]);
            self.max_v[i] = self.max_v[i].max(a.v[i].abs());
        }
        if rod {
            let n = a.p3.len();
            self.max_z = self.max_z.max(x[n]);
            self.min_z = self.min_z.min(x[n]);
            self.max_th = self.max_th.max(x[n + 2].abs());
        }
    }

    fn write(&self, last: &Aux, x: &[f64], rod: bool, status: u8, t_stop: f64) -> Vec<f64> {
        let ok = status == STATUS_OK && self.n > 0.0;
        let f = |v: f64| if ok { v } else { f64::NAN };
        let mut m = vec![
            status as f64,
            t_stop,
            f(self.max_p1),
            f(self.min_p1),
            f(self.sum_p1 / self.n.max(1.0)),
            f(last.p1),
            f(self.max_res),
            f(self.max_it as f64),
        ];
        for i in 0..last.p3.len() {
            m.extend([
                f(self.max_p3[i]),
                f(last.p3[i]),
                f(self.max_x[i]),
                f(last.x[i]),
                f(self.max_v[i]),
            ]);
        }
        if rod {
            let n = last.p3.len();
            m.extend([
                f(self.max_z),
                f(self.min_z),
                f(x[n]),
                f(self.max_th),
                f(x[n + 2]),
            ]);
        }
        m
    }
}

/// Runs one circuit to t_end (or until it stops; see the status constants). Invalid
/// configurations are refused with status 3 and the reason in `error`, before any work.
pub fn simulate(cfg: &CircuitConfig, cancel: &AtomicBool) -> CircuitOut {
    let ncyl = cfg.cylinders.len();
    let rod = cfg.rod.is_some();
    let names = metric_names(ncyl, rod);
    if let Err(e) = cfg.validate() {
        let mut m = vec![f64::NAN; names.len()];
        m[0] = STATUS_INVALID as f64;
        m[1] = 0.0;
        return CircuitOut {
            n_cylinders: ncyl,
            metrics: names.into_iter().zip(m).collect(),
            status: STATUS_INVALID,
            error: Some(e),
            ..Default::default()
        };
    }
    // breakpoints exactly on the grid i·dt (validation allows a relative 1e-7 off it)
    let snapped = snap_to_grid(cfg);
    let cfg = &snapped;
    let sim = &cfg.sim;
    let (dt, nsteps, se) = (sim.dt, sim.n_steps(), sim.save_every);
    let nsave = sim.n_saved();
    let circ = Circuit::new(cfg);
    let nx = circ.n_states();
    let nan = f64::NAN;
    let t: Vec<f64> = (0..nsave).map(|k| (k * se) as f64 * dt).collect();
    let mut scalar = vec![vec![nan; nsave]; SCALAR_SIGNALS.len()];
    let mut cylinder = vec![vec![nan; nsave * ncyl]; CYLINDER_SIGNALS.len()];
    let mut rod_out = if rod {
        vec![vec![nan; nsave]; ROD_SIGNALS.len()]
    } else {
        Vec::new()
    };
    let mut x = vec![0.0; nx];
    circ.initial_state(&mut x);
    let (mut k1, mut k2, mut k3, mut k4, mut tmp) = (
        vec![0.0; nx],
        vec![0.0; nx],
        vec![0.0; nx],
        vec![0.0; nx],
        vec![0.0; nx],
    );
    let mut aux = Aux::new(ncyl);
    let mut acc = Accum::new(ncyl);
    // implicit: the stepper, its adapter and the grid indices of the table breakpoints (a
    // fresh Jacobian for the step that starts at one)
    let implicit = sim.method == Method::Implicit;
    let (mut stepper, mut ode, breaks) = if implicit {
        let mut st = Sdirk::new(nx, Options::default());
        st.set_scale(&state_scale(cfg));
        let mut b: Vec<usize> = std::iter::once(&cfg.flow)
            .chain(cfg.cylinders.iter().map(|c| &c.area))
            .flat_map(|tb| tb.breakpoints(sim.t_end))
            .map(|t| (t / dt).round() as usize)
            .collect();
        b.sort_unstable();
        b.dedup();
        (
            Some(st),
            Some(CircuitOde {
                circ: &circ,
                scratch: vec![0.0; 3 * ncyl],
                dt,
            }),
            b,
        )
    } else {
        (None, None, Vec::new())
    };
    let mut next_break = 0;
    let mut error = None;
    let (mut status, mut t_stop) = (STATUS_OK, sim.t_end);
    let skip_from = (sim.t_skip / dt - 1e-9).ceil().max(0.0) as usize;
    let h = dt;
    for i in 0..=nsteps {
        let ti = i as f64 * dt;
        if i & CANCEL_POLL_MASK == 0 && cancel.load(Ordering::Relaxed) {
            status = STATUS_CANCELLED;
            t_stop = ti;
            break;
        }
        circ.eval(ti, false, &x, &mut k1, Some(&mut aux));
        if !(x.iter().all(|v| v.is_finite())
            && aux.p1.is_finite()
            && k1.iter().all(|v| v.is_finite()))
        {
            status = STATUS_NON_FINITE;
            t_stop = ti;
            break;
        }
        if aux.v3.iter().any(|&v| v <= 0.0) {
            status = STATUS_VOLUME;
            t_stop = ti;
            break;
        }
        acc.max_res = acc.max_res.max(aux.residual);
        acc.max_it = acc.max_it.max(aux.iterations);
        if i >= skip_from {
            acc.add(&aux, &x, rod);
        }
        if i % se == 0 {
            let k = i / se;
            scalar[0][k] = aux.q_pump;
            scalar[1][k] = aux.p1;
            for (s, v) in [&aux.p2, &aux.p3, &aux.x, &aux.v, &aux.q, &aux.area]
                .into_iter()
                .enumerate()
            {
                cylinder[s][k * ncyl..(k + 1) * ncyl].copy_from_slice(v);
            }
            if rod {
                for s in 0..4 {
                    rod_out[s][k] = x[ncyl + s];
                }
            }
        }
        if i == nsteps {
            break;
        }
        match sim.method {
            Method::Implicit => {
                let (st, ode) = (
                    stepper.as_mut().expect("implicit stepper"),
                    ode.as_mut().expect("implicit adapter"),
                );
                while next_break < breaks.len() && breaks[next_break] <= i {
                    if breaks[next_break] == i {
                        st.invalidate_jacobian();
                    }
                    next_break += 1;
                }
                if let Err(e) = st.step(ode, ti, h, &mut x) {
                    // x keeps its value at ti: stop here, never retry forever
                    status = STATUS_NON_FINITE;
                    t_stop = ti;
                    error = Some(e.to_string());
                    break;
                }
            }
            Method::Euler => {
                for j in 0..nx {
                    x[j] += h * k1[j];
                }
            }
            Method::Rk4 => {
                for j in 0..nx {
                    tmp[j] = x[j] + 0.5 * h * k1[j];
                }
                circ.rhs(ti + 0.5 * h, false, &tmp, &mut k2);
                for j in 0..nx {
                    tmp[j] = x[j] + 0.5 * h * k2[j];
                }
                circ.rhs(ti + 0.5 * h, false, &tmp, &mut k3);
                for j in 0..nx {
                    tmp[j] = x[j] + h * k3[j];
                }
                circ.rhs((i + 1) as f64 * dt, true, &tmp, &mut k4);
                for j in 0..nx {
                    x[j] += (h / 6.0) * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
                }
            }
        }
        for p in x[..ncyl].iter_mut() {
            if *p < 0.0 {
                *p = 0.0;
            }
        }
    }
    let m = acc.write(&aux, &x, rod, status, t_stop);
    CircuitOut {
        t,
        n_cylinders: ncyl,
        n_saved: nsave,
        scalar,
        cylinder,
        rod: rod_out,
        metrics: names.into_iter().zip(m).collect(),
        status,
        t_stop,
        error,
    }
}

/// A copy of `cfg` with every table's breakpoints on the grid's own doubles.
fn snap_to_grid(cfg: &CircuitConfig) -> CircuitConfig {
    let mut c = cfg.clone();
    let (dt, t_end) = (c.sim.dt, c.sim.t_end);
    c.flow.snap_to_grid(dt, t_end);
    for cy in c.cylinders.iter_mut() {
        cy.area.snap_to_grid(dt, t_end);
    }
    c
}

/// The circuit as an [`OdeSystem`] for the implicit stepper, with the analytic Jacobian.
struct CircuitOde<'c, 'a> {
    circ: &'c Circuit<'a>,
    scratch: Vec<f64>,
    dt: f64,
}

impl CircuitOde<'_, '_> {
    /// A stage time within rounding of a grid point is that grid point (the stepper's t + h
    /// can be an ulp past (i + 1)·dt, which would put a step's last stage after a jump).
    #[inline]
    fn on_grid(&self, t: f64) -> f64 {
        let k = (t / self.dt).round();
        let g = k * self.dt;
        if (t - g).abs() <= 1e-9 * self.dt {
            g
        } else {
            t
        }
    }
}

impl OdeSystem for CircuitOde<'_, '_> {
    fn dim(&self) -> usize {
        self.circ.n_states()
    }
    fn rhs(&mut self, t: f64, left: bool, x: &[f64], dx: &mut [f64]) {
        let t = self.on_grid(t);
        self.circ.rhs(t, left, x, dx);
    }
    fn jacobian(&mut self, t: f64, left: bool, x: &[f64], jac: &mut DMatrix<f64>) -> bool {
        let t = self.on_grid(t);
        self.circ.jacobian(t, left, x, jac, &mut self.scratch);
        true
    }
}

/// Typical magnitude of each state, for the implicit stepper's tolerance: the pump's no-load
/// pressure max Q/C2 (or the largest p3_0) for every p3; 1 mm, 1 mm/s, 1 mrad, 1 mrad/s for the
/// rod (the tolerance is relative to scale + |x|, so larger motions set their own).
fn state_scale(cfg: &CircuitConfig) -> Vec<f64> {
    let qmax = cfg.flow.v.iter().copied().fold(0.0f64, f64::max);
    let p0 = cfg.cylinders.iter().map(|c| c.p3_0).fold(0.0f64, f64::max);
    let p = (qmax / cfg.c2).max(p0).max(1e5);
    let mut s = vec![p; cfg.cylinders.len()];
    if cfg.rod.is_some() {
        s.extend([1e-3; 4]);
    }
    s
}
