//! A law outside the core (a controller written in Python): the loop is stepped one control
//! period at a time. At each sample the stepper offers what a DSP reads (the measured position,
//! the pressures, the spool, and the built-in estimators' outputs where the scenario enables
//! them); the caller returns u, which is held (ZOH) while the plant integrates the period on the
//! grid i·dt with the scenario's method. The estimators are updated once per period by Euler,
//! as the built-in sampled law updates them, so a law that reproduces the built-in one gives
//! the built-in run. Noise, status, metrics and the record are those of `run`.

use super::exo::{At, Exo, Sig};
use super::layout::{ix, CTRL_STATES, NX, SIGNALS, X};
use super::run::{newton_scale, ImplicitLoop};
use super::{Group, Outcome};
use crate::common::rng::Rng;
use crate::config::{ControllerKind, Method, ServoConfig};
use crate::control::law::Ctl;
use crate::control::{dob, levant};
use crate::lanes::V;
use crate::metrics::{Accum, METRICS};
use crate::model::{cylinder, valve};
use crate::solve::explicit;
use crate::solve::sdirk::{Options, Sdirk};
use crate::status::Status;

/// The measurements offered to an external law, in this order (rows of the stepper's output).
pub const MEAS: [&str; 8] = ["y", "x3", "ps", "xv", "v", "v_hat", "d_hat", "d3_hat"];
/// The reference offered with them.
pub const REFS: [&str; 4] = ["yd", "yd_dot", "yd_ddot", "yd_dddot"];

/// Which of `MEAS` a structure offers (the spool with a lag, the velocity sensor with measured
/// velocity, the differentiator otherwise, the DOBs when the scenario runs them).
pub fn offered(cfg: &ServoConfig) -> [bool; 8] {
    let s = &cfg.structure;
    let dob = s.controller == ControllerKind::BacksteppingDob;
    [
        true,
        true,
        true,
        cfg.plant.valve_tau > 0.0,
        s.measured_velocity,
        !s.measured_velocity,
        dob,
        dob && cfg.gains.l3 > 0.0,
    ]
}

/// L runs of one structure, stepped one control period per call.
pub struct External<const L: usize> {
    g: Group<L>,
    rng: [Rng; L],
    x: X<L>,
    noise: V<L>,
    held: Ctl<L>,
    alive: [bool; L],
    out: [Outcome; L],
    acc: Accum<L>,
    exo: Exo<L>,
    s0: Sig<L>,
    /// the grid point the loop stands at (a sample once `prepare`d)
    i: usize,
    n: usize,
    nc: usize,
    saved: usize,
    save_count: usize,
    skip_from: usize,
    act: Vec<usize>,
    sdirk: Option<Sdirk>,
    xs: Vec<f64>,
    imp_idx: [usize; NX],
    imp_n: usize,
    keep: bool,
    /// the stages' derivatives and state, kept between steps (as `run_inner` keeps them)
    k: [X<L>; 5],
    /// [lane][signal][sample], as `Group::run` writes it (empty for metrics only)
    pub traj: Vec<f64>,
    done: bool,
}

impl<const L: usize> External<L> {
    /// `cfgs` share structure and grid, with control_period > 0.
    pub fn new(cfgs: [&ServoConfig; L], runs: [u64; L], keep: bool) -> Self {
        let g = Group::<L>::new(cfgs);
        let sim = &g.sim;
        let (n, nc) = (sim.n_steps(), sim.control_steps());
        assert!(nc > 0, "an external law needs a control period");
        let nsave = sim.n_saved();
        let rng = core::array::from_fn(|l| Rng::new(g.seeds[l], runs[l]));
        let x = g.initial_state();
        let act = g.active[..g.n_active].to_vec();
        let mut me = Self {
            rng,
            x,
            noise: V::splat(0.0),
            held: Ctl::default(),
            alive: [true; L],
            out: [Outcome {
                status: Status::Ok.code(),
                t_stop: sim.t_end,
            }; L],
            acc: Accum::new(),
            exo: g.exo(),
            s0: Sig::default(),
            i: 0,
            n,
            nc,
            saved: 0,
            save_count: 0,
            skip_from: (sim.t_skip / sim.dt - 1e-9).ceil().max(0.0) as usize,
            act,
            sdirk: None,
            xs: Vec::new(),
            imp_idx: [0; NX],
            imp_n: 0,
            keep,
            k: [[V::splat(0.0); NX]; 5],
            traj: if keep {
                vec![f64::NAN; L * SIGNALS.len() * nsave]
            } else {
                Vec::new()
            },
            done: false,
            g,
        };
        if me.g.sim.method == Method::Implicit {
            me.implicit_setup();
        }
        me.prepare();
        me
    }

    fn implicit_setup(&mut self) {
        let g = &self.g;
        for &j in &self.act {
            if !CTRL_STATES.contains(&j) {
                self.imp_idx[self.imp_n] = j;
                self.imp_n += 1;
            }
        }
        let mut sd = Sdirk::new(self.imp_n * L, Options::default());
        let mut scale = vec![1.0; self.imp_n * L];
        let p = &g.plant;
        for (k, &j) in self.imp_idx[..self.imp_n].iter().enumerate() {
            for l in 0..L {
                let typical = match j {
                    ix::X3 | ix::PS => p.ps.0[l],
                    ix::XV => p.kv.0[l],
                    _ => newton_scale::MOTION,
                };
                scale[k * L + l] = typical.max(self.x[j].0[l].abs());
            }
        }
        sd.set_scale(&scale);
        self.sdirk = Some(sd);
        self.xs = vec![0.0; self.imp_n * L];
    }

    /// The time of the sample the loop waits at.
    pub fn t(&self) -> f64 {
        self.i as f64 * self.g.sim.dt
    }

    pub fn done(&self) -> bool {
        self.done
    }

    /// Lanes still running.
    pub fn alive(&self) -> [bool; L] {
        self.alive
    }

    /// Grid point i's signals and noise (the exogenous generators advance once per point).
    #[inline(always)]
    fn prepare(&mut self) {
        let (i, dt) = (self.i, self.g.sim.dt);
        let t = i as f64 * dt;
        if i > 0 {
            self.exo.r.iter_mut().for_each(|g| g.advance(i, dt));
            if self.g.dist_sine {
                self.exo.d.advance(i, dt);
            }
            if self.g.flags.fdist {
                self.exo.q.advance(i, dt);
            }
        }
        if self.g.noise_on {
            self.noise = self.g.draw_noise(&mut self.rng);
        }
        self.s0 = self.g.sig::<0>(&self.exo, t, At::Grid, &self.x);
    }

    #[inline(always)]
    fn ps_meas(&self) -> V<L> {
        if self.g.flags.pump {
            self.x[ix::PS]
        } else {
            self.g.plant.ps
        }
    }

    /// The estimates at the sample: (v used by the DOBs, v̂, d̂, D̂3).
    #[inline(always)]
    fn estimates(&self, y: V<L>, x3: V<L>) -> (V<L>, V<L>, V<L>, V<L>) {
        let (g, x, f) = (&self.g, &self.x, &self.g.flags);
        let zero = V::splat(0.0);
        let v_hat = x[ix::Z1];
        let v = if f.measured { x[ix::X2] } else { v_hat };
        let (d_hat, d3_hat) = if f.kind == ControllerKind::BacksteppingDob {
            let m = &g.model;
            let (d_hat, _) = dob::force(x[ix::P], g.gains.l0, m.m, m.k, m.b, m.ap, y, v, x3);
            (
                d_hat,
                if f.dob2 {
                    x[ix::R] + g.gains.l3 * x3
                } else {
                    zero
                },
            )
        } else {
            (zero, zero)
        };
        (v, v_hat, d_hat, d3_hat)
    }

    /// Writes the measurements (`MEAS` rows) and the reference (`REFS` rows) of lane l at
    /// `meas[row * stride + at + l]`, `refs[...]` likewise.
    pub fn measure(&self, meas: &mut [f64], refs: &mut [f64], stride: usize, at: usize) {
        let x = &self.x;
        let y = x[ix::X1] + self.noise;
        let x3 = x[ix::X3];
        let (v, v_hat, d_hat, d3_hat) = self.estimates(y, x3);
        let v_meas = if self.g.flags.measured { v } else { x[ix::X2] };
        let rows = [
            y,
            x3,
            self.ps_meas(),
            x[ix::XV],
            v_meas,
            v_hat,
            d_hat,
            d3_hat,
        ];
        let r = &self.s0.refs;
        let rr = [r.yd, r.yd1, r.yd2, r.yd3];
        for l in 0..L.min(stride - at) {
            for (k, v) in rows.iter().enumerate() {
                meas[k * stride + at + l] = v.0[l];
            }
            for (k, v) in rr.iter().enumerate() {
                refs[k * stride + at + l] = v.0[l];
            }
        }
    }

    /// Ends the lanes where `stop` is set with `status` at the current sample.
    pub fn stop(&mut self, stop: [bool; L], status: u8) {
        let t = self.t();
        for l in 0..L {
            if stop[l] && self.alive[l] {
                self.alive[l] = false;
                self.out[l] = Outcome { status, t_stop: t };
            }
        }
        if !self.alive.iter().any(|&a| a) {
            self.done = true;
        }
    }

    /// Holds u over one control period: the estimators take their Euler step with it, the
    /// plant integrates to the next sample (or t_end). Returns true when the run has ended.
    /// Compiled for the CPU's vector features as `Group::run` is, with the same numbers.
    pub fn advance(&mut self, u: V<L>) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            let fma = std::is_x86_feature_detected!("fma");
            if L >= 8 && fma && std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F and FMA, checked just above.
                return unsafe { self.advance_avx512(u) };
            }
            if fma && std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 and FMA, checked just above.
                return unsafe { self.advance_avx2(u) };
            }
        }
        self.advance_inner(u)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn advance_avx2(&mut self, u: V<L>) -> bool {
        self.advance_inner(u)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn advance_avx512(&mut self, u: V<L>) -> bool {
        self.advance_inner(u)
    }

    #[inline(always)]
    fn advance_inner(&mut self, u: V<L>) -> bool {
        if self.done {
            return true;
        }
        let tc = self.g.sim.control_period;
        let y = self.x[ix::X1] + self.noise;
        let x3 = self.x[ix::X3];
        let (v, v_hat, d_hat, d3_hat) = self.estimates(y, x3);
        let d = self.observer_rates(y, x3, v, u);
        for j in CTRL_STATES {
            self.x[j] = self.x[j] + tc * d[j];
        }
        self.held = Ctl {
            u,
            v_hat,
            d_hat,
            d3_hat,
            phi_g: u,
            head: V::splat(1.0),
        };
        for c in 0..self.nc {
            if c > 0 {
                self.prepare();
            }
            if self.grid_step() {
                self.done = true;
                return true;
            }
            self.i += 1;
        }
        self.prepare();
        false
    }

    /// The estimators' rates at the sample with the law's u (as `Group::controller` has them
    /// with its own u).
    #[inline(always)]
    fn observer_rates(&self, y: V<L>, x3: V<L>, v: V<L>, u: V<L>) -> X<L> {
        let (g, x, f) = (&self.g, &self.x, &self.g.flags);
        let (gn, m, k) = (&g.gains, &g.model, &g.k);
        let mut d = [V::splat(0.0); NX];
        if f.order2 {
            let (a, b, c) = levant::order2(
                [x[ix::Z0], x[ix::Z1], x[ix::Z2]],
                y,
                gn.levant_l,
                k.sqrt_l,
                k.cbrt_l,
            );
            d[ix::Z0] = a;
            d[ix::Z1] = b;
            d[ix::Z2] = c;
        } else {
            let (a, b) = levant::order1(x[ix::Z0], x[ix::Z1], y, gn.levant_l, k.sqrt_l);
            d[ix::Z0] = a;
            d[ix::Z1] = b;
        }
        if f.kind == ControllerKind::BacksteppingDob {
            let (_, dp) = dob::force(x[ix::P], gn.l0, m.m, m.k, m.b, m.ap, y, v, x3);
            d[ix::P] = dp;
            if f.dob2 {
                let ps_c = if f.supply_measured {
                    self.ps_meas()
                } else {
                    m.ps
                };
                let xv_c = m.kv * u.sat(g.plant.u_max);
                let ql = valve::load_flow(k.cdw_m, xv_c, x3, ps_c, k.inv_rho_m);
                let f3 = cylinder::pressure_rate(k.c4m, m.ap, m.ctl, v, x3, ql);
                let (_, dr) = dob::pressure(x[ix::R], gn.l3, x3, f3);
                d[ix::R] = dr;
            }
        }
        d
    }

    /// Records grid point i and integrates to i + 1 (as `run_inner` does); true at the end.
    #[inline(always)]
    fn grid_step(&mut self) -> bool {
        let g = &self.g;
        let sim = &g.sim;
        let (dt, i) = (sim.dt, self.i);
        let t = i as f64 * dt;
        let f = g.flags;
        let z = [V::splat(0.0); NX];
        let [k1, k2, k3, k4, tmp] = &mut self.k;
        let held = Some(&self.held);
        let x = &mut self.x;
        let noise = self.noise;
        let s0 = self.s0;
        let aux = g.rhs::<0, true>(t, false, x, &s0, noise, held, k1);
        let z0 = V::splat(0.0);
        let probe =
            (x[ix::X1] * z0 + x[ix::X2] * z0) + (x[ix::X3] * z0 + aux.ctl.u * z0) + aux.ps * z0;
        for l in 0..L {
            if !self.alive[l] {
                continue;
            }
            if probe.0[l].is_nan() {
                self.alive[l] = false;
                self.out[l] = Outcome {
                    status: Status::NonFinite.code(),
                    t_stop: t,
                };
                continue;
            }
            if x[ix::X3].0[l].abs() > aux.ps.0[l].abs() && self.out[l].status == Status::Ok.code() {
                self.out[l].status = Status::PressureRange.code();
            }
        }
        let e = x[ix::X1] - aux.refs.yd;
        if i >= self.skip_from {
            let ps_inv = 1.0 / aux.ps;
            self.acc.add(e, &aux, x[ix::X2], x[ix::X3], ps_inv);
        }
        let save_now = self.save_count == 0;
        self.save_count = if save_now {
            sim.save_every - 1
        } else {
            self.save_count - 1
        };
        if self.keep && save_now {
            let nsave = sim.n_saved();
            let ns = SIGNALS.len();
            let kk = self.saved;
            self.saved += 1;
            let [v1, v2, v3] = g.lyapunov(x, &aux);
            let sig: [V<L>; 16] = [
                x[ix::X1],
                x[ix::X2],
                x[ix::X3],
                aux.xv,
                aux.refs.yd,
                e,
                aux.ctl.u,
                aux.ctl.v_hat,
                aux.d,
                aux.ctl.d_hat,
                aux.ctl.d3_hat,
                v1,
                v2,
                v3,
                aux.ps,
                aux.qs,
            ];
            for l in 0..L {
                if self.alive[l] {
                    let base = l * ns * nsave;
                    for (s, v) in sig.iter().enumerate() {
                        self.traj[base + s * nsave + kk] = v.0[l];
                    }
                }
            }
        }
        if i == self.n || !self.alive.iter().any(|&a| a) {
            return true;
        }
        let act = &self.act[..];
        let h = dt;
        match sim.method {
            Method::Euler => explicit::euler(x, act, V::splat(h), k1),
            Method::Implicit => {
                let sd = self
                    .sdirk
                    .as_mut()
                    .expect("stepper built for the implicit method");
                let mut sys = ImplicitLoop {
                    g,
                    x: *x,
                    dx: z,
                    idx: self.imp_idx,
                    n: self.imp_n,
                    noise,
                    held: held.copied(),
                };
                sys.gather(x, &mut self.xs);
                if sd.step(&mut sys, t, h, &mut self.xs).is_err() {
                    for l in 0..L {
                        if self.alive[l] {
                            self.alive[l] = false;
                            self.out[l] = Outcome {
                                status: Status::NonFinite.code(),
                                t_stop: t,
                            };
                        }
                    }
                    return true;
                }
                sys.scatter(&self.xs);
                *x = sys.x;
            }
            Method::Rk4 => {
                let exo = &self.exo;
                let t1 = (i + 1) as f64 * dt;
                let th = t + 0.5 * h;
                let sh = g.sig::<0>(exo, th, At::Half, x);
                let hh = V::splat(0.5 * h);
                explicit::stage_state(tmp, x, act, hh, k1, ix::X3, &aux.dx3);
                let sh = if f.filtered {
                    g.sig::<0>(exo, th, At::Half, tmp)
                } else {
                    sh
                };
                let a2 = g.rhs::<0, false>(th, false, tmp, &sh, noise, held, k2);
                explicit::stage_state(tmp, x, act, hh, k2, ix::X3, &a2.dx3);
                let sh = if f.filtered {
                    g.sig::<0>(exo, th, At::Half, tmp)
                } else {
                    sh
                };
                let a3 = g.rhs::<0, false>(th, false, tmp, &sh, noise, held, k3);
                explicit::stage_state(tmp, x, act, V::splat(h), k3, ix::X3, &a3.dx3);
                let s1 = g.sig::<0>(exo, t1, At::End, tmp);
                let a4 = g.rhs::<0, false>(t1, true, tmp, &s1, noise, held, k4);
                explicit::rk4_update(x, act, h, [&*k1, &*k2, &*k3, &*k4], ix::X3, &a4.dx3);
            }
        }
        false
    }

    /// Each lane's metrics (METRICS order) into `m` ([lane][metric]) and its outcome.
    pub fn finish(&self, m: &mut [f64]) -> [Outcome; L] {
        let dt = self.g.sim.dt;
        for l in 0..L {
            let nm = METRICS.len();
            self.acc
                .write(l, dt, self.out[l], &mut m[l * nm..(l + 1) * nm]);
        }
        self.out
    }
}
