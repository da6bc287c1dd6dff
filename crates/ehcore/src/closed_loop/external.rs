//! A law outside the core (a controller written in Python): the loop is stepped one control
//! period at a time. At each sample the stepper offers what a DSP reads (the measured position,
//! the pressures, the spool, and the built-in estimators' outputs where the scenario enables
//! them), through the same sensor pipeline (noise, quantisation, delay) as the built-in sampled
//! law; the caller returns u, which is held (ZOH) while the plant integrates the period with the
//! grid step the built-in loop uses (`run`). The estimators are updated once per period by
//! Euler, as the built-in sampled law updates them, so a law that reproduces the built-in one
//! gives the built-in run.

use super::layout::{ix, NX, X};
use super::run::{Loop, Parts, Point, Sample};
use super::{Group, Outcome};
use crate::config::{ControllerKind, Cylinder, ServoConfig};
use crate::control::law::Ctl;
use crate::control::{dob, levant};
#[cfg(target_arch = "x86_64")]
use crate::cpu::{simd_path, SimdPath};
use crate::lanes::V;
use crate::model::{cylinder, valve};
use crate::status::Status;

/// The measurements offered to an external law, in this order (rows of the stepper's output).
pub const MEAS: [&str; 10] = [
    "y", "x3", "ps", "xv", "v", "v_hat", "d_hat", "d3_hat", "pa", "pb",
];
/// The estimators a law outside the core can use, updated once per period.
const OBSERVERS: [usize; 5] = [ix::Z0, ix::Z1, ix::Z2, ix::P, ix::R];

/// The reference offered with them.
pub const REFS: [&str; 4] = ["yd", "yd_dot", "yd_ddot", "yd_dddot"];

/// Which of `MEAS` a structure offers (the spool where it has dynamics, the velocity sensor
/// with measured velocity, the differentiator otherwise, the DOBs when the scenario runs them,
/// the chamber pressures with two chambers).
pub fn offered(cfg: &ServoConfig) -> [bool; MEAS.len()] {
    let s = &cfg.structure;
    let dob = s.controller == ControllerKind::BacksteppingDob;
    let two = s.cylinder == Cylinder::TwoChamber;
    [
        true,
        true,
        true,
        cfg.plant.valve_tau > 0.0 || cfg.plant.valve_wn > 0.0,
        s.measured_velocity,
        !s.measured_velocity,
        dob,
        dob && cfg.gains.l3 > 0.0,
        two,
        two,
    ]
}

/// L runs of one structure, stepped one control period per call.
pub struct External<const L: usize> {
    g: Group<L>,
    lp: Loop<L>,
    pt: Parts<L>,
    /// the stage derivatives and stage state (`Group::grid_step`)
    k: [X<L>; 5],
    x: X<L>,
    /// the grid point's noise and signals, and the law's u held over the period
    p: Point<L>,
    held: Ctl<L>,
    /// what the law reads at the sample the loop waits at
    m: Sample<L>,
    /// the grid point the loop stands at (a sample between calls)
    i: usize,
    nc: usize,
    /// [lane][signal][sample], as `Group::run` writes it (empty for metrics only)
    pub traj: Vec<f64>,
    done: bool,
}

impl<const L: usize> External<L> {
    /// `cfgs` share structure and grid, with control_period > 0.
    pub fn new(cfgs: [&ServoConfig; L], runs: [u64; L], keep: bool) -> Self {
        let g = Group::<L>::new(cfgs);
        let nc = g.sim.control_steps();
        assert!(nc > 0, "an external law needs a control period");
        let (mut lp, mut pt) = g.start::<0>(runs, keep);
        let x = g.initial_state();
        let p = g.point::<0>(&mut lp, &mut pt, &x, 0);
        let m = g.sample::<0>(&mut lp, &mut pt, &x, &p, 0.0);
        let nsave = g.sim.n_saved();
        Self {
            traj: if keep {
                vec![f64::NAN; L * super::SIGNALS.len() * nsave]
            } else {
                Vec::new()
            },
            g,
            lp,
            pt,
            k: [[V::splat(0.0); NX]; 5],
            x,
            p,
            held: Ctl::default(),
            m,
            i: 0,
            nc,
            done: false,
        }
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
        self.lp.alive
    }

    /// The estimates at the sample: (v used by the DOBs, v̂, d̂, D̂3), from the sampled (and
    /// delayed) measurements, as `Group::controller` has them.
    #[inline(always)]
    fn estimates(&self) -> (V<L>, V<L>, V<L>, V<L>) {
        let (g, x, f, m) = (&self.g, &self.x, &self.g.flags, &self.m);
        let zero = V::splat(0.0);
        let v_hat = x[ix::Z1];
        let v = if f.measured { m.x2 } else { v_hat };
        let (d_hat, d3_hat) = if f.kind == ControllerKind::BacksteppingDob {
            let c = &g.model;
            let (d_hat, _) = dob::force(x[ix::P], g.gains.l0, c.m, c.k, c.b, c.ap, m.y, v, m.x3);
            (
                d_hat,
                if f.dob2 {
                    x[ix::R] + g.gains.l3 * m.x3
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
        let m = &self.m;
        let (v, v_hat, d_hat, d3_hat) = self.estimates();
        let rows = [m.y, m.x3, m.ps, m.xv, v, v_hat, d_hat, d3_hat, m.pa, m.pb];
        let r = &self.p.s0.refs;
        let rr = [r.yd, r.yd1, r.yd2, r.yd3];
        let w = L.min(stride - at);
        for (k, v) in rows.iter().enumerate() {
            meas[k * stride + at..][..w].copy_from_slice(&v.0[..w]);
        }
        for (k, v) in rr.iter().enumerate() {
            refs[k * stride + at..][..w].copy_from_slice(&v.0[..w]);
        }
    }

    /// Ends the lanes where `stop` is set with `status` at the current sample.
    pub fn stop(&mut self, stop: [bool; L], status: u8) {
        let t = self.t();
        let lp = &mut self.lp;
        for l in 0..L {
            if stop[l] && lp.alive[l] {
                lp.alive[l] = false;
                lp.out[l] = Outcome { status, t_stop: t };
            }
        }
        if !lp.alive.iter().any(|&a| a) {
            self.done = true;
        }
    }

    /// Holds u over one control period: the estimators take their Euler step with it, the
    /// plant integrates to the next sample (or t_end). Returns true when the run has ended.
    /// Compiled for the CPU's vector features as `Group::run` is, with the same numbers.
    pub fn advance(&mut self, u: V<L>) -> bool {
        #[cfg(target_arch = "x86_64")]
        match simd_path(L) {
            // SAFETY: `simd_path` gives Avx512 only on a CPU with AVX-512F and FMA
            SimdPath::Avx512 => return unsafe { self.advance_avx512(u) },
            // SAFETY: `simd_path` gives Avx2 only on a CPU with AVX2 and FMA
            SimdPath::Avx2 => return unsafe { self.advance_avx2(u) },
            SimdPath::Portable => {}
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
        // a non-finite u ends its lane here, before the input limit could clip it to ±u_max
        let mut u = u;
        let mut bad = [false; L];
        for l in 0..L {
            if !u.0[l].is_finite() {
                bad[l] = true;
                u.0[l] = 0.0;
            }
        }
        if bad.iter().any(|&b| b) {
            self.stop(bad, Status::NonFinite.code());
            if self.done {
                return true;
            }
        }
        let (v, v_hat, d_hat, d3_hat) = self.estimates();
        let rates = self.observer_rates(v, u);
        let g = &self.g;
        // the estimators' Euler step (`Group::estimators_step` on the states a law outside
        // the core has: no PID integrator or filter)
        let tc = V::splat(g.sim.control_period);
        for (j, d) in OBSERVERS.into_iter().zip(rates) {
            self.x[j] = self.x[j] + tc * d;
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
                self.p = g.point::<0>(&mut self.lp, &mut self.pt, &self.x, self.i);
            }
            let (lp, pt, x) = (&mut self.lp, &mut self.pt, &mut self.x);
            let [k1, k2, k3, k4, tmp] = &mut self.k;
            let held = &self.held;
            if g.grid_step::<0>(
                lp,
                pt,
                x,
                g.act::<0>(),
                [k1, k2, k3, k4, tmp],
                &self.p,
                held,
                true,
                self.i,
                &mut self.traj,
            ) {
                self.done = true;
                return true;
            }
            self.i += 1;
        }
        let t = self.i as f64 * g.sim.dt;
        self.p = g.point::<0>(&mut self.lp, &mut self.pt, &self.x, self.i);
        self.m = g.sample::<0>(&mut self.lp, &mut self.pt, &self.x, &self.p, t);
        false
    }

    /// The estimators' rates at the sample with the law's u (as `Group::controller` has them
    /// with its own u), in `OBSERVERS` order; zero for those the structure does not run.
    #[inline(always)]
    fn observer_rates(&self, v: V<L>, u: V<L>) -> [V<L>; OBSERVERS.len()] {
        let (g, x, f, s) = (&self.g, &self.x, &self.g.flags, &self.m);
        let (gn, m, k) = (&g.gains, &g.model, &g.k);
        let (y, x3) = (s.y, s.x3);
        // a small array: an X<L> here is 18 vectors zeroed every period
        let mut d = [V::splat(0.0); OBSERVERS.len()];
        const Z0: usize = 0;
        const Z1: usize = 1;
        const Z2: usize = 2;
        const P: usize = 3;
        const R: usize = 4;
        if f.order2 {
            let (a, b, c) = levant::order2(
                [x[ix::Z0], x[ix::Z1], x[ix::Z2]],
                y,
                gn.levant_l,
                k.sqrt_l,
                k.cbrt_l,
            );
            d[Z0] = a;
            d[Z1] = b;
            d[Z2] = c;
        } else {
            let (a, b) = levant::order1(x[ix::Z0], x[ix::Z1], y, gn.levant_l, k.sqrt_l);
            d[Z0] = a;
            d[Z1] = b;
        }
        if f.kind == ControllerKind::BacksteppingDob {
            let (_, dp) = dob::force(x[ix::P], gn.l0, m.m, m.k, m.b, m.ap, y, v, x3);
            d[P] = dp;
            if f.dob2 {
                let ps_c = if f.supply_measured { s.ps } else { m.ps };
                let xv_c = m.kv * u.sat(g.plant.u_max);
                let ql = valve::load_flow(k.cdw_m, xv_c, x3, ps_c, k.inv_rho_m);
                let f3 = cylinder::pressure_rate(k.c4m, m.ap, m.ctl, v, x3, ql);
                let (_, dr) = dob::pressure(x[ix::R], gn.l3, x3, f3);
                d[R] = dr;
            }
        }
        d
    }

    /// Each lane's metrics (METRICS order) into `m` ([lane][metric]) and its outcome.
    pub fn finish(&self, m: &mut [f64]) -> [Outcome; L] {
        self.g.finish(&self.pt.acc, self.lp.out, m)
    }
}
