//! Stepping one lane group to t_end: Euler, RK4 or SDIRK on the grid i·dt, the sampled law,
//! noise, the non-finite probe, the status, metrics and the record.

use super::exo::{At, Exo, Sig};
use super::layout::{ix, CTRL_STATES, NX, SIGNALS, X};
use super::rhs::Aux;
use super::variants::Flags;
use super::{Group, Outcome};
use crate::common::rng::Rng;
use crate::config::Method;
use crate::control::law::Ctl;
use crate::lanes::V;
use crate::metrics::{Accum, METRICS};
use crate::solve::explicit;
use crate::solve::sdirk::{OdeSystem, Options, Sdirk};
use crate::status::Status;

/// Typical magnitudes the implicit stepper scales its Newton tolerance by (each state's scale
/// is the larger of its typical value and |x(0)|; pressures use Ps, the spool kv).
pub(crate) mod newton_scale {
    /// positions [m], velocities [m/s] and the differentiator and PID states
    pub const MOTION: f64 = 1e-2;
    /// floor of the force observer's state p = l0·m·v + d̂ [N]
    pub const FORCE_DOB: f64 = 1e3;
    /// floor of the pressure observer's state r = D̂3 − l3·x3 [Pa/s]
    pub const PRESSURE_DOB: f64 = 1e6;
}
use crate::common::CANCEL_POLL_MASK;
use std::sync::atomic::{AtomicBool, Ordering};

/// The closed loop as an ODE in the states the implicit stepper integrates; the others (the
/// Levant differentiator, or the sampled controller) stay frozen over the step.
pub(crate) struct ImplicitLoop<'a, const L: usize> {
    pub(crate) g: &'a Group<L>,
    pub(crate) x: X<L>,
    pub(crate) dx: X<L>,
    pub(crate) idx: [usize; NX],
    pub(crate) n: usize,
    pub(crate) noise: V<L>,
    pub(crate) held: Option<Ctl<L>>,
}

impl<const L: usize> ImplicitLoop<'_, L> {
    pub(crate) fn gather(&self, from: &X<L>, out: &mut [f64]) {
        for (k, &j) in self.idx[..self.n].iter().enumerate() {
            out[k * L..(k + 1) * L].copy_from_slice(&from[j].0);
        }
    }
    pub(crate) fn scatter(&mut self, xs: &[f64]) {
        for (k, &j) in self.idx[..self.n].iter().enumerate() {
            self.x[j].0.copy_from_slice(&xs[k * L..(k + 1) * L]);
        }
    }
}

impl<const L: usize> OdeSystem for ImplicitLoop<'_, L> {
    fn dim(&self) -> usize {
        self.n * L
    }
    fn rhs(&mut self, t: f64, left: bool, x: &[f64], dx: &mut [f64]) {
        self.scatter(x);
        let sig = self.g.sig_exact(t, &self.x);
        self.g.rhs::<0, true>(
            t,
            left,
            &self.x,
            &sig,
            self.noise,
            self.held.as_ref(),
            &mut self.dx,
        );
        for (k, &j) in self.idx[..self.n].iter().enumerate() {
            dx[k * L..(k + 1) * L].copy_from_slice(&self.dx[j].0);
        }
    }
}

impl<const L: usize> Group<L> {
    #[inline(always)]
    pub(crate) fn draw_noise(&self, rng: &mut [Rng; L]) -> V<L> {
        let mut n = V::splat(0.0);
        for l in 0..L {
            let sd = self.noise.position_std.0[l];
            let bd = self.noise.position_bound.0[l];
            if sd > 0.0 {
                n.0[l] += sd * rng[l].normal();
            }
            if bd > 0.0 {
                n.0[l] += bd * (2.0 * rng[l].uniform() - 1.0);
            }
        }
        n
    }

    /// V1, V2, V3 (docs/model.md) from the true states and the true d.
    #[inline(always)]
    pub fn lyapunov(&self, x: &X<L>, a: &Aux<L>) -> [V<L>; 3] {
        let (z1, z2, z3) = self.k.law.errors(
            &a.refs,
            x[ix::X1],
            x[ix::X2],
            self.seen_pressure::<0>(x),
            a.ctl.d_hat,
        );
        let dt = a.d - a.ctl.d_hat;
        let v1 = 0.5 * z1 * z1;
        let v2 = v1 + 0.5 * (z2 * z2 + dt * dt);
        [v1, v2, v2 + 0.5 * z3 * z3]
    }

    #[inline(always)]
    pub(crate) fn run_inner<const FAST: u8>(
        &self,
        runs: [u64; L],
        traj: &mut [f64],
        metrics: &mut [f64],
        cancel: &AtomicBool,
    ) -> [Outcome; L] {
        let f = self.fl::<FAST>();
        let sim = &self.sim;
        let n = sim.n_steps();
        let nc = sim.control_steps();
        let (mut lp, mut pt) = self.start::<FAST>(runs, !traj.is_empty());
        let mut x = self.initial_state();
        let mut ctl_count = 0usize;
        let mut held = Ctl::<L>::default();
        let act = self.act::<FAST>();
        // wide lanes' stage derivatives and stage state: separate locals, which the compiler
        // can split into registers (in a struct they stay in memory)
        let z = [V::splat(0.0); NX];
        let (mut k1, mut k2, mut k3, mut k4, mut tmp) = (z, z, z, z, z);
        for i in 0..=n {
            if i & CANCEL_POLL_MASK == 0 && cancel.load(Ordering::Relaxed) {
                let t = i as f64 * sim.dt;
                for o in lp.out.iter_mut() {
                    *o = Outcome {
                        status: Status::Cancelled.code(),
                        t_stop: t,
                    };
                }
                return lp.out;
            }
            let p = self.point::<FAST>(&mut lp, &mut pt, &x, i);
            if nc > 0 {
                if ctl_count == 0 {
                    // discrete controller: u_k from the samples at t_k, then Euler on the
                    // estimators
                    let t = i as f64 * sim.dt;
                    let m = self.sample::<FAST>(&mut lp, &mut pt, &x, &p, t);
                    let mut d = [V::splat(0.0); NX];
                    held = if f.delay {
                        // the measured velocity is sampled (and delayed) with the rest
                        let mut xc = x;
                        xc[ix::X2] = m.x2;
                        self.controller::<FAST>(t, false, m.y, m.x3, m.ps, &xc, &p.s0.refs, &mut d)
                    } else {
                        self.controller::<FAST>(t, false, m.y, m.x3, m.ps, &x, &p.s0.refs, &mut d)
                    };
                    self.estimators_step(&mut x, &d);
                }
                // countdowns instead of i % n: an integer division per step costs more than
                // the record
                ctl_count = if ctl_count == 0 {
                    nc - 1
                } else {
                    ctl_count - 1
                };
            }
            if self.grid_step::<FAST>(
                &mut lp,
                &mut pt,
                &mut x,
                act,
                [&mut k1, &mut k2, &mut k3, &mut k4, &mut tmp],
                &p,
                &held,
                nc > 0,
                i,
                traj,
            ) {
                break;
            }
        }
        self.finish(&pt.acc, lp.out, metrics)
    }
}

/// What a DSP reads at a sample (`Group::sample`): the measured position, the pressure the
/// controller sees, the supply, the velocity x2 (for a velocity sensor), the spool and the two
/// chambers' pressures.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Sample<const L: usize> {
    pub(crate) y: V<L>,
    pub(crate) x3: V<L>,
    pub(crate) ps: V<L>,
    pub(crate) x2: V<L>,
    pub(crate) xv: V<L>,
    pub(crate) pa: V<L>,
    pub(crate) pb: V<L>,
}

/// A grid point's noise and exogenous signals (`Group::point`).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Point<const L: usize> {
    pub(crate) noise: V<L>,
    pub(crate) s0: Sig<L>,
}

/// The implicit stepper and the states it integrates.
pub(crate) struct Implicit {
    sd: Sdirk,
    xs: Vec<f64>,
    idx: [usize; NX],
    n: usize,
}

/// The state of L runs between grid points, with [`Parts`], the state x, the grid point
/// ([`Point`]) and the held law, which the caller keeps: everything the step loop carries, so
/// that the built-in loop (`run_inner`) and a law outside the core (`external`) step the same
/// way. Plain data only (nothing to drop, nothing handed to code out of line): a struct the
/// compiler must keep in memory would slow the built-in loop.
pub(crate) struct Loop<const L: usize> {
    pub(crate) alive: [bool; L],
    pub(crate) out: [Outcome; L],
    pub(crate) exo: Exo<L>,
    /// the last grid point and the number of saved samples (divisions, done once)
    n: usize,
    nsave: usize,
    save_count: usize,
    saved: usize,
    skip_from: usize,
    inv_ps: V<L>,
    keep: bool,
    /// how many samples the delay line has taken
    n_samples: usize,
}

/// The loop's parts that live in memory: the noise generators, the streamed metrics, the
/// implicit stepper and the delay line.
pub(crate) struct Parts<const L: usize> {
    rng: [Rng; L],
    pub(crate) acc: Accum<L>,
    implicit: Option<Implicit>,
    /// the samples of the last `delay` + 1 periods (a DSP's pipeline)
    past: Vec<Sample<L>>,
}

impl<const L: usize> Group<L> {
    /// The states the structure integrates; a compiled structure's as a constant list
    /// (`Flags::COMPILED_ACTIVE`), so the compiler keeps the state in registers.
    #[inline(always)]
    pub(crate) fn act<const FAST: u8>(&self) -> &[usize] {
        let act: &[usize] = match FAST {
            0 => &self.active[..self.n_active],
            _ => Flags::COMPILED_ACTIVE[FAST as usize - 1],
        };
        debug_assert_eq!(&self.active[..self.n_active], act);
        act
    }

    /// The loop at t = 0, before grid point 0 (`point`); `keep` records the signals.
    #[inline(always)]
    pub(crate) fn start<const FAST: u8>(&self, runs: [u64; L], keep: bool) -> (Loop<L>, Parts<L>) {
        // the state x is the caller's (`initial_state`)
        let sim = &self.sim;
        let n_delay = if self.fl::<FAST>().delay {
            self.s.delay + 1
        } else {
            1
        };
        let lp = Loop {
            exo: self.exo(),
            alive: [true; L],
            out: [Outcome {
                status: Status::Ok.code(),
                t_stop: sim.t_end,
            }; L],
            n: sim.n_steps(),
            nsave: sim.n_saved(),
            save_count: 0,
            saved: 0,
            skip_from: (sim.t_skip / sim.dt - 1e-9).ceil().max(0.0) as usize,
            inv_ps: 1.0 / self.plant.ps,
            keep,
            n_samples: 0,
        };
        let parts = Parts {
            rng: core::array::from_fn(|l| Rng::new(self.seeds[l], runs[l])),
            acc: Accum::new(),
            implicit: (sim.method == Method::Implicit).then(|| self.implicit()),
            past: vec![Sample::default(); n_delay],
        };
        (lp, parts)
    }

    /// The implicit stepper: it takes the smooth part; the sign-switching differentiator (or
    /// the sampled controller) is advanced explicitly.
    fn implicit(&self) -> Implicit {
        let x = self.initial_state();
        let levant = [ix::Z0, ix::Z1, ix::Z2];
        let (mut idx, mut n) = ([0usize; NX], 0);
        for &j in &self.active[..self.n_active] {
            let frozen = if self.sim.control_steps() > 0 {
                CTRL_STATES.contains(&j)
            } else {
                levant.contains(&j)
            };
            if !frozen {
                idx[n] = j;
                n += 1;
            }
        }
        let mut sd = Sdirk::new(n * L, Options::default());
        let mut scale = vec![1.0; n * L];
        for (k, &j) in idx[..n].iter().enumerate() {
            for l in 0..L {
                let p = &self.plant;
                let typical = match j {
                    ix::X1 | ix::X2 => newton_scale::MOTION,
                    ix::X3 | ix::PS | ix::PB => p.ps.0[l],
                    ix::XV => p.kv.0[l],
                    ix::XVD => p.kv.0[l] * p.valve_wn.0[l],
                    ix::P => {
                        self.gains.l0.0[l] * self.model.m.0[l] * newton_scale::MOTION
                            + newton_scale::FORCE_DOB
                    }
                    ix::R => self.gains.l3.0[l] * p.ps.0[l] + newton_scale::PRESSURE_DOB,
                    _ => newton_scale::MOTION,
                };
                scale[k * L + l] = typical.max(x[j].0[l].abs());
            }
        }
        sd.set_scale(&scale);
        Implicit {
            sd,
            xs: vec![0.0; n * L],
            idx,
            n,
        }
    }

    /// Grid point i: the exogenous generators advanced to it, the noise drawn, the signals.
    #[inline(always)]
    pub(crate) fn point<const FAST: u8>(
        &self,
        lp: &mut Loop<L>,
        pt: &mut Parts<L>,
        x: &X<L>,
        i: usize,
    ) -> Point<L> {
        let dt = self.sim.dt;
        if i > 0 {
            lp.exo.r.iter_mut().for_each(|g| g.advance(i, dt));
            if self.dist_sine {
                lp.exo.d.advance(i, dt);
            }
            if self.fl::<FAST>().fdist {
                lp.exo.q.advance(i, dt);
            }
        }
        let noise = if self.noise_on {
            self.draw_noise(&mut pt.rng)
        } else {
            V::splat(0.0)
        };
        Point {
            noise,
            s0: self.sig::<FAST>(&lp.exo, i as f64 * dt, At::Grid, x),
        }
    }

    /// What the law reads at the sample t (after `point`): with a delay, the samples of
    /// `delay` periods ago (the first sample stands in for those before it). Call once per
    /// sample: it feeds the delay line.
    #[inline(always)]
    pub(crate) fn sample<const FAST: u8>(
        &self,
        lp: &mut Loop<L>,
        pt: &mut Parts<L>,
        x: &X<L>,
        p: &Point<L>,
        t: f64,
    ) -> Sample<L> {
        let f = self.fl::<FAST>();
        // with the pump p1 is algebraic (x[PS] is not advanced): the supply, as the rhs sees it
        let ps = if f.pump {
            let q = self.pump.q_scale * Self::table(&self.s.pump_flow, t, false);
            self.supply(true, q, x[ix::XV], x)
        } else {
            self.plant.ps
        };
        let now = Sample {
            y: self.measure::<FAST>(x[ix::X1], p.noise),
            x3: self.seen_pressure::<FAST>(x),
            ps,
            x2: x[ix::X2],
            xv: x[ix::XV],
            pa: x[ix::X3],
            pb: x[ix::PB],
        };
        if !f.delay {
            return now;
        }
        let past = &mut pt.past;
        let nd = past.len();
        if lp.n_samples == 0 {
            past.iter_mut().for_each(|p| *p = now);
        }
        past[lp.n_samples % nd] = now;
        lp.n_samples += 1;
        past[lp.n_samples % nd]
    }

    /// The estimators' Euler step over one control period, from their rates at the sample.
    #[inline(always)]
    pub(crate) fn estimators_step(&self, x: &mut X<L>, d: &X<L>) {
        let tc = self.sim.control_period;
        for j in CTRL_STATES {
            x[j] = x[j] + tc * d[j];
        }
    }

    /// Records grid point i (probe, status, metrics, the saved signals) and integrates to
    /// i + 1, the law held where `sampled`. True when the run has ended (t_end, every lane
    /// stopped, or the implicit stepper failed).
    #[inline(always)]
    pub(crate) fn grid_step<const FAST: u8>(
        &self,
        lp: &mut Loop<L>,
        pt: &mut Parts<L>,
        x: &mut X<L>,
        act: &[usize],
        wide: [&mut X<L>; 5],
        p: &Point<L>,
        held: &Ctl<L>,
        sampled: bool,
        i: usize,
        traj: &mut [f64],
    ) -> bool {
        // a compiled structure's list is a constant here (its loops unroll); the general
        // list is read once before the loop by the caller (re-read per step, it costs 8-12 %)
        let act = if FAST == 0 { act } else { self.act::<FAST>() };
        let f = self.fl::<FAST>();
        let sim = &self.sim;
        let dt = sim.dt;
        let t = i as f64 * dt;
        let Loop {
            alive,
            out,
            exo,
            n,
            nsave,
            save_count,
            saved,
            skip_from,
            inv_ps,
            keep,
            ..
        } = lp;
        let Parts { acc, implicit, .. } = pt;
        let (noise, s0) = (p.noise, &p.s0);
        let sampled = if sampled { Some(held) } else { None };
        // one lane's stages are fresh locals each step (rhs writes every active state's
        // derivative), which the compiler keeps in registers
        let mut one;
        let [k1, k2, k3, k4, tmp] = if L == 1 {
            one = [[V::splat(0.0); NX]; 5];
            let [a, b, c, d, e] = &mut one;
            [a, b, c, d, e]
        } else {
            wide
        };
        let aux = self.rhs::<FAST, true>(t, false, x, s0, noise, sampled, k1);
        // record the grid point; v·0 is NaN exactly when v is not finite, so one sum of
        // such products tests every watched value at once
        let z0 = V::splat(0.0);
        let mut probe =
            (x[ix::X1] * z0 + x[ix::X2] * z0) + (x[ix::X3] * z0 + aux.ctl.u * z0) + aux.ps * z0;
        let x3 = self.seen_pressure::<FAST>(x);
        let lab = if f.two_chamber {
            probe = probe + x[ix::PB] * z0;
            Some(self.chamber_status(x, aux.ps))
        } else {
            None
        };
        for l in 0..L {
            if !alive[l] {
                continue;
            }
            if probe.0[l].is_nan() {
                alive[l] = false;
                out[l] = Outcome {
                    status: Status::NonFinite.code(),
                    t_stop: t,
                };
                continue;
            }
            if let Some(st) = lab {
                if st.0[l] >= 2.0 {
                    // a chamber emptied: the model has no meaning past here
                    alive[l] = false;
                    out[l] = Outcome {
                        status: Status::NonFinite.code(),
                        t_stop: t,
                    };
                    continue;
                }
                if st.0[l] > 0.0 && out[l].status == Status::Ok.code() {
                    out[l].status = Status::PressureRange.code();
                }
            } else if x3.0[l].abs() > aux.ps.0[l].abs() && out[l].status == Status::Ok.code() {
                out[l].status = Status::PressureRange.code();
            }
        }
        let e = x[ix::X1] - aux.refs.yd;
        if i >= *skip_from {
            let ps_inv = if f.pump { 1.0 / aux.ps } else { *inv_ps };
            acc.add(e, &aux, x[ix::X2], x3, ps_inv);
        }
        // countdowns instead of i % n: an integer division per step costs more than the record
        let save_now = *save_count == 0;
        *save_count = if save_now {
            sim.save_every - 1
        } else {
            *save_count - 1
        };
        if *keep && save_now {
            let (nsave, ns) = (*nsave, SIGNALS.len());
            debug_assert!(traj.len() == L * ns * nsave);
            let kk = *saved;
            *saved += 1;
            let [v1, v2, v3] = self.lyapunov(x, &aux);
            let (pa, pb) = if f.two_chamber {
                (x[ix::X3], x[ix::PB])
            } else {
                (V::splat(0.0), V::splat(0.0))
            };
            let sig: [V<L>; SIGNALS.len()] = [
                x[ix::X1],
                x[ix::X2],
                x3,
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
                pa,
                pb,
            ];
            for l in 0..L {
                if alive[l] {
                    let base = l * ns * nsave;
                    for (s, v) in sig.iter().enumerate() {
                        traj[base + s * nsave + kk] = v.0[l];
                    }
                }
            }
        }
        if i == *n || !alive.iter().any(|&a| a) {
            return true;
        }
        let h = dt;
        match sim.method {
            Method::Euler => {
                explicit::euler(x, act, V::splat(h), k1);
            }
            Method::Implicit => {
                let imp = implicit
                    .as_mut()
                    .expect("stepper built for the implicit method");
                let mut sys = ImplicitLoop {
                    g: self,
                    x: *x,
                    dx: [V::splat(0.0); NX],
                    idx: imp.idx,
                    n: imp.n,
                    noise,
                    held: sampled.copied(),
                };
                sys.gather(x, &mut imp.xs);
                if imp.sd.step(&mut sys, t, h, &mut imp.xs).is_err() {
                    for l in 0..L {
                        if alive[l] {
                            alive[l] = false;
                            out[l] = Outcome {
                                status: Status::NonFinite.code(),
                                t_stop: t,
                            };
                        }
                    }
                    return true;
                }
                sys.scatter(&imp.xs);
                *x = sys.x;
                if sampled.is_none() {
                    for j in [ix::Z0, ix::Z1, ix::Z2] {
                        if act.contains(&j) {
                            x[j] = x[j] + h * k1[j];
                        }
                    }
                }
            }
            Method::Rk4 => {
                let t1 = (i + 1) as f64 * dt;
                let th = t + 0.5 * h;
                let sh = self.sig::<FAST>(exo, th, At::Half, x);
                // fused: the stage sums are on the loop's critical path
                let hh = V::splat(0.5 * h);
                explicit::stage_state(tmp, x, act, hh, k1, ix::X3, &aux.dx3);
                let sh = if f.filtered {
                    self.sig::<FAST>(exo, th, At::Half, tmp)
                } else {
                    sh
                };
                let a2 = self.rhs::<FAST, false>(th, false, tmp, &sh, noise, sampled, k2);
                explicit::stage_state(tmp, x, act, hh, k2, ix::X3, &a2.dx3);
                let sh = if f.filtered {
                    self.sig::<FAST>(exo, th, At::Half, tmp)
                } else {
                    sh
                };
                let a3 = self.rhs::<FAST, false>(th, false, tmp, &sh, noise, sampled, k3);
                explicit::stage_state(tmp, x, act, V::splat(h), k3, ix::X3, &a3.dx3);
                let s1 = self.sig::<FAST>(exo, t1, At::End, tmp);
                let a4 = self.rhs::<FAST, false>(t1, true, tmp, &s1, noise, sampled, k4);
                explicit::rk4_update(x, act, h, [&*k1, &*k2, &*k3, &*k4], ix::X3, &a4.dx3);
            }
        }
        false
    }

    /// Each lane's metrics (METRICS order) into `metrics` ([lane][metric]) and its outcome.
    /// (The loop's parts by value or on the heap: a reference to the loop itself would keep
    /// its state out of registers.)
    pub(crate) fn finish(
        &self,
        acc: &Accum<L>,
        out: [Outcome; L],
        metrics: &mut [f64],
    ) -> [Outcome; L] {
        let nm = METRICS.len();
        for l in 0..L {
            acc.write(l, self.sim.dt, out[l], &mut metrics[l * nm..(l + 1) * nm]);
        }
        out
    }
}
