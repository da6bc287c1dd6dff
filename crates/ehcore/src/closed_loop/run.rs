//! Stepping one lane group to t_end: Euler, RK4 or SDIRK on the grid i·dt, the sampled law,
//! noise, the non-finite probe, the status, metrics and the record.

use super::exo::At;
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
        let (dt, n, se) = (sim.dt, sim.n_steps(), sim.save_every);
        // the measurements of the last `delay` + 1 samples (y, x3, ps, x2), oldest first read
        let n_delay = if f.delay { self.s.delay + 1 } else { 1 };
        let mut past = vec![[V::<L>::splat(0.0); 4]; n_delay];
        let mut n_samples = 0usize;
        let nsave = sim.n_saved();
        let ns = SIGNALS.len();
        let keep = !traj.is_empty();
        debug_assert!(!keep || traj.len() == L * ns * nsave);
        let nc = sim.control_steps();
        let mut rng: [Rng; L] = core::array::from_fn(|l| Rng::new(self.seeds[l], runs[l]));
        let mut x = self.initial_state();
        let mut noise = V::splat(0.0);
        let mut held = Ctl::<L>::default();
        let mut alive = [true; L];
        let mut out = [Outcome {
            status: Status::Ok.code(),
            t_stop: sim.t_end,
        }; L];
        let mut acc = Accum::<L>::new();
        let z = [V::splat(0.0); NX];
        let (mut k1, mut k2, mut k3, mut k4, mut tmp) = (z, z, z, z, z);
        let h = dt;
        // a compiled structure integrates a constant list (Flags::COMPILED_ACTIVE)
        let act: &[usize] = match FAST {
            0 => &self.active[..self.n_active],
            _ => Flags::COMPILED_ACTIVE[FAST as usize - 1],
        };
        debug_assert_eq!(&self.active[..self.n_active], act);
        let skip_from = (sim.t_skip / dt - 1e-9).ceil().max(0.0) as usize;
        let mut exo = self.exo();
        let inv_ps = 1.0 / self.plant.ps;
        let levant = [ix::Z0, ix::Z1, ix::Z2];
        let (mut save_count, mut ctl_count, mut saved) = (0usize, 0usize, 0usize);
        let (mut sdirk, mut xs, mut imp_idx, mut imp_n) = (None, Vec::new(), [0usize; NX], 0);
        if sim.method == Method::Implicit {
            // the stepper takes the smooth part; the sign-switching differentiator (or the
            // sampled controller) is advanced explicitly
            for &j in act {
                let frozen = if nc > 0 {
                    CTRL_STATES.contains(&j)
                } else {
                    levant.contains(&j)
                };
                if !frozen {
                    imp_idx[imp_n] = j;
                    imp_n += 1;
                }
            }
            let mut sd = Sdirk::new(imp_n * L, Options::default());
            let mut scale = vec![1.0; imp_n * L];
            for (k, &j) in imp_idx[..imp_n].iter().enumerate() {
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
            sdirk = Some(sd);
            xs = vec![0.0; imp_n * L];
        }
        for i in 0..=n {
            let t = i as f64 * dt;
            if i > 0 {
                exo.r.iter_mut().for_each(|g| g.advance(i, dt));
                if self.dist_sine {
                    exo.d.advance(i, dt);
                }
                if f.fdist {
                    exo.q.advance(i, dt);
                }
            }
            if i & CANCEL_POLL_MASK == 0 && cancel.load(Ordering::Relaxed) {
                for o in out.iter_mut() {
                    *o = Outcome {
                        status: Status::Cancelled.code(),
                        t_stop: t,
                    };
                }
                return out;
            }
            if self.noise_on {
                noise = self.draw_noise(&mut rng);
            }
            let s0 = self.sig::<FAST>(&exo, t, At::Grid, &x);
            let sampled = if nc > 0 {
                if ctl_count == 0 {
                    // discrete controller: u_k from the estimates at t_k, then Euler on them
                    // with vs = 0 p1 is algebraic (x[PS] is not advanced): the supply, as the rhs sees it
                    let ps_meas = if f.pump {
                        let q = self.pump.q_scale * Self::table(&self.s.pump_flow, t, false);
                        self.supply(true, q, x[ix::XV], &x)
                    } else {
                        self.plant.ps
                    };
                    let mut d = z;
                    let y = self.measure::<FAST>(x[ix::X1], noise);
                    let x3 = self.seen_pressure::<FAST>(&x);
                    held = if f.delay {
                        // a DSP's pipeline: the law sees the samples of `delay` periods ago
                        // (the first sample stands in for those before it)
                        let now = [y, x3, ps_meas, x[ix::X2]];
                        if n_samples == 0 {
                            past.iter_mut().for_each(|p| *p = now);
                        }
                        past[n_samples % n_delay] = now;
                        let [y, x3, ps_meas, x2] = past[(n_samples + 1) % n_delay];
                        let mut xc = x;
                        xc[ix::X2] = x2;
                        self.controller::<FAST>(t, false, y, x3, ps_meas, &xc, &s0.refs, &mut d)
                    } else {
                        self.controller::<FAST>(t, false, y, x3, ps_meas, &x, &s0.refs, &mut d)
                    };
                    n_samples += 1;
                    let tc = sim.control_period;
                    for j in CTRL_STATES {
                        x[j] = x[j] + tc * d[j];
                    }
                }
                Some(&held)
            } else {
                None
            };
            let aux = self.rhs::<FAST, true>(t, false, &x, &s0, noise, sampled, &mut k1);
            // record the grid point; v·0 is NaN exactly when v is not finite, so one sum of
            // such products tests every watched value at once
            let z0 = V::splat(0.0);
            let mut probe =
                (x[ix::X1] * z0 + x[ix::X2] * z0) + (x[ix::X3] * z0 + aux.ctl.u * z0) + aux.ps * z0;
            let x3 = self.seen_pressure::<FAST>(&x);
            let lab = if f.two_chamber {
                probe = probe + x[ix::PB] * z0;
                Some(self.chamber_status(&x, aux.ps))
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
            if i >= skip_from {
                let ps_inv = if f.pump { 1.0 / aux.ps } else { inv_ps };
                acc.add(e, &aux, x[ix::X2], x3, ps_inv);
            }
            // countdowns instead of i % n: an integer division per step costs more than the record
            let save_now = save_count == 0;
            save_count = if save_now { se - 1 } else { save_count - 1 };
            if nc > 0 {
                ctl_count = if ctl_count == 0 {
                    nc - 1
                } else {
                    ctl_count - 1
                };
            }
            if keep && save_now {
                let kk = saved;
                saved += 1;
                let [v1, v2, v3] = self.lyapunov(&x, &aux);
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
            if i == n || !alive.iter().any(|&a| a) {
                break;
            }
            match sim.method {
                Method::Euler => {
                    explicit::euler(&mut x, act, V::splat(h), &k1);
                }
                Method::Implicit => {
                    let sd = sdirk
                        .as_mut()
                        .expect("stepper built for the implicit method");
                    let mut sys = ImplicitLoop {
                        g: self,
                        x,
                        dx: z,
                        idx: imp_idx,
                        n: imp_n,
                        noise,
                        held: sampled.copied(),
                    };
                    sys.gather(&x, &mut xs);
                    if sd.step(&mut sys, t, h, &mut xs).is_err() {
                        for l in 0..L {
                            if alive[l] {
                                alive[l] = false;
                                out[l] = Outcome {
                                    status: Status::NonFinite.code(),
                                    t_stop: t,
                                };
                            }
                        }
                        break;
                    }
                    sys.scatter(&xs);
                    x = sys.x;
                    if nc == 0 {
                        for j in levant {
                            if act.contains(&j) {
                                x[j] = x[j] + h * k1[j];
                            }
                        }
                    }
                }
                Method::Rk4 => {
                    let t1 = (i + 1) as f64 * dt;
                    let th = t + 0.5 * h;
                    let sh = self.sig::<FAST>(&exo, th, At::Half, &x);
                    // fused: the stage sums are on the loop's critical path
                    let hh = V::splat(0.5 * h);
                    explicit::stage_state(&mut tmp, &x, act, hh, &k1, ix::X3, &aux.dx3);
                    let sh = if f.filtered {
                        self.sig::<FAST>(&exo, th, At::Half, &tmp)
                    } else {
                        sh
                    };
                    let a2 = self.rhs::<FAST, false>(th, false, &tmp, &sh, noise, sampled, &mut k2);
                    explicit::stage_state(&mut tmp, &x, act, hh, &k2, ix::X3, &a2.dx3);
                    let sh = if f.filtered {
                        self.sig::<FAST>(&exo, th, At::Half, &tmp)
                    } else {
                        sh
                    };
                    let a3 = self.rhs::<FAST, false>(th, false, &tmp, &sh, noise, sampled, &mut k3);
                    explicit::stage_state(&mut tmp, &x, act, V::splat(h), &k3, ix::X3, &a3.dx3);
                    let s1 = self.sig::<FAST>(&exo, t1, At::End, &tmp);
                    let a4 = self.rhs::<FAST, false>(t1, true, &tmp, &s1, noise, sampled, &mut k4);
                    explicit::rk4_update(&mut x, act, h, [&k1, &k2, &k3, &k4], ix::X3, &a4.dx3);
                }
            }
        }
        for l in 0..L {
            let m = &mut metrics[l * METRICS.len()..(l + 1) * METRICS.len()];
            acc.write(l, dt, out[l], m);
        }
        out
    }
}
