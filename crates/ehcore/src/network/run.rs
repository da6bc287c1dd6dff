//! Stepping a lane group of network runs on the grid t_i = i·dt: Euler or RK4 (the last stage
//! of a step takes the tables' left limits, so a step ending at a step of a table sees the
//! value before it), the status checks at every grid point, the record every `save_every`.

use super::{Component, Cx, Network, Work};
use crate::common::CANCEL_POLL_MASK;
use crate::lanes::V;
use crate::network::plan::NetMethod;
use crate::solve::explicit::{euler_slice, rk4_slice, stage_slice};
use crate::status::Status;
use std::sync::atomic::{AtomicBool, Ordering};

/// How one run ended.
#[derive(Clone, Debug, PartialEq)]
pub struct Ended {
    pub status: u8,
    pub t_stop: f64,
    pub message: String,
}

impl Ended {
    fn ok(t_end: f64) -> Self {
        Self {
            status: Status::Ok.code(),
            t_stop: t_end,
            message: String::new(),
        }
    }
    pub fn invalid(message: String) -> Self {
        Self {
            status: Status::Invalid.code(),
            t_stop: 0.0,
            message,
        }
    }
}

/// Status 1 (the run stops): a chamber volume ≤ 0 or a non-finite state.
const STOPPED: u8 = 1;
/// Status 2 (a flag): a node pressure outside [p_min, p_max].
const PRESSURE: u8 = 2;

impl Network {
    /// Samples per run and the sample times.
    pub fn times(&self) -> Vec<f64> {
        let (dt, se) = (self.sim.dt, self.sim.save_every);
        (0..self.sim.n_saved())
            .map(|k| (k * se) as f64 * dt)
            .collect()
    }

    /// Runs L runs with parameter rows `rows`; lanes not `live` are skipped (their record stays
    /// as given). `traj` holds per lane [signal][sample], NaN-filled by the caller. Compiled
    /// for the widest vector instructions the CPU has (the lanes' arithmetic is IEEE either
    /// way, so the numbers do not depend on it).
    pub fn run_group<const L: usize>(
        &self,
        rows: [&[f64]; L],
        live: [bool; L],
        traj: &mut [f64],
        cancel: &AtomicBool,
    ) -> [Ended; L] {
        #[cfg(target_arch = "x86_64")]
        {
            let fma = std::is_x86_feature_detected!("fma");
            if L >= 8 && fma && std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F and FMA, checked just above.
                return unsafe { self.run_avx512(rows, live, traj, cancel) };
            }
            if fma && std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 and FMA, checked just above.
                return unsafe { self.run_avx2(rows, live, traj, cancel) };
            }
        }
        self.run_inner(rows, live, traj, cancel)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn run_avx512<const L: usize>(
        &self,
        rows: [&[f64]; L],
        live: [bool; L],
        traj: &mut [f64],
        cancel: &AtomicBool,
    ) -> [Ended; L] {
        self.run_inner(rows, live, traj, cancel)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_avx2<const L: usize>(
        &self,
        rows: [&[f64]; L],
        live: [bool; L],
        traj: &mut [f64],
        cancel: &AtomicBool,
    ) -> [Ended; L] {
        self.run_inner(rows, live, traj, cancel)
    }

    #[inline(always)]
    fn run_inner<const L: usize>(
        &self,
        rows: [&[f64]; L],
        live: [bool; L],
        traj: &mut [f64],
        cancel: &AtomicBool,
    ) -> [Ended; L] {
        let sim = self.sim;
        let (dt, nsteps, se) = (sim.dt, sim.n_steps(), sim.save_every);
        let nsave = sim.n_saved();
        let ns = self.signals.len();
        let nx = self.states.len();
        let mut w = Work::new(self, rows);
        w.live = live;
        let mut ended: [Ended; L] = core::array::from_fn(|_| Ended::ok(sim.t_end));
        let z = V::splat(0.0);
        let mut x = vec![z; nx];
        for c in &self.comps {
            c.init(&w.prm, &mut x);
        }
        for &(n, s) in &self.volume_nodes {
            x[s] = w.prm[super::NODE_PRM * n + 1];
        }
        let (mut k1, mut k2, mut k3, mut k4, mut tmp) = (
            vec![z; nx],
            vec![z; nx],
            vec![z; nx],
            vec![z; nx],
            vec![z; nx],
        );
        let mut rec = vec![z; ns];
        let h = dt;
        let mut save_in = 0;
        for i in 0..=nsteps {
            let ti = i as f64 * dt;
            if i & CANCEL_POLL_MASK == 0 && cancel.load(Ordering::Relaxed) {
                for (l, e) in ended.iter_mut().enumerate() {
                    if w.live[l] {
                        *e = Ended {
                            status: Status::Cancelled.code(),
                            t_stop: ti,
                            message: "cancelled".into(),
                        };
                    }
                }
                return ended;
            }
            self.eval(ti, false, &x, &mut k1, &mut w);
            self.check(ti, &x, &k1, &mut w, &mut ended);
            // the record every `se` steps, counted without a division per step
            if save_in == 0 {
                save_in = se;
                let k = i / se;
                self.record(ti, &x, &w, &mut rec);
                for l in 0..L {
                    if w.live[l] {
                        let o = l * ns * nsave;
                        for (s, v) in rec.iter().enumerate() {
                            traj[o + s * nsave + k] = v.0[l];
                        }
                    }
                }
            }
            save_in -= 1;
            if i == nsteps || !w.live.iter().any(|&b| b) {
                break;
            }
            match sim.method {
                NetMethod::Euler => euler_slice(&mut x, h, &k1),
                NetMethod::Rk4 => {
                    stage_slice(&mut tmp, &x, 0.5 * h, &k1);
                    self.eval(ti + 0.5 * h, false, &tmp, &mut k2, &mut w);
                    stage_slice(&mut tmp, &x, 0.5 * h, &k2);
                    self.eval(ti + 0.5 * h, false, &tmp, &mut k3, &mut w);
                    stage_slice(&mut tmp, &x, h, &k3);
                    self.eval((i + 1) as f64 * dt, true, &tmp, &mut k4, &mut w);
                    rk4_slice(&mut x, h, [&k1, &k2, &k3, &k4]);
                }
            }
        }
        ended
    }

    /// The grid point's checks for each live lane: status 1 stops it, status 2 flags it.
    fn check<const L: usize>(
        &self,
        t: f64,
        x: &[V<L>],
        dx: &[V<L>],
        w: &mut Work<L>,
        ended: &mut [Ended; L],
    ) {
        let (lo, hi) = (self.sim.p_min, self.sim.p_max);
        for l in 0..L {
            if !w.live[l] {
                continue;
            }
            let stop = |why: String| Ended {
                status: STOPPED,
                t_stop: t,
                message: why,
            };
            if let Some(j) = self.alg.iter().position(|&n| !w.p[n].0[l].is_finite()) {
                ended[l] = stop(format!(
                    "node {}: no pressure balances its flows at t = {t} (the run stopped)",
                    self.node_names[self.alg[j]]
                ));
            } else if let Some(j) =
                (0..x.len()).find(|&j| !(x[j].0[l].is_finite() && dx[j].0[l].is_finite()))
            {
                ended[l] = stop(format!(
                    "state {} turned non-finite at t = {t} (the run stopped)",
                    self.states[j]
                ));
            } else if w.vmin.0[l] < 0.0
                || self.volume_nodes.iter().any(|&(n, _)| w.vol[n].0[l] <= 0.0)
            {
                ended[l] = stop(format!(
                    "a chamber volume reached zero at t = {t} (the run stopped)"
                ));
            } else {
                if ended[l].status == 0 {
                    if let Some(n) = (0..self.n_nodes()).find(|&n| {
                        let p = w.p[n].0[l];
                        !(p >= lo && p <= hi)
                    }) {
                        ended[l] = Ended {
                            status: PRESSURE,
                            t_stop: self.sim.t_end,
                            message: format!(
                                "node {}: pressure {:.6e} Pa outside [{lo:e}, {hi:e}] at t = {t} (first; the run went on)",
                                self.node_names[n],
                                w.p[n].0[l]
                            ),
                        };
                    }
                }
                continue;
            }
            w.live[l] = false;
        }
    }

    /// Every signal at the last evaluation, in [`Network::signals`] order.
    fn record<const L: usize>(&self, t: f64, x: &[V<L>], w: &Work<L>, out: &mut [V<L>]) {
        let nn = self.n_nodes();
        out[..nn].copy_from_slice(&w.p);
        for m in 0..self.mech_names.len() {
            out[nn + 2 * m] = w.mx[m];
            out[nn + 2 * m + 1] = w.mv[m];
        }
        let cx = Cx {
            t,
            left: false,
            x,
            p: &w.p,
            mx: &w.mx,
            mv: &w.mv,
            aux: &w.aux,
            prm: &w.prm,
            fluid: w.fluid,
        };
        for (c, &o) in self.comps.iter().zip(&self.sig_off) {
            c.record(&cx, &mut out[o..]);
        }
    }

    /// One run of the base row: (times, [signal][sample], how it ended).
    pub fn run_one(&self, cancel: &AtomicBool) -> (Vec<f64>, Vec<f64>, Ended) {
        let mut traj = vec![f64::NAN; self.signals.len() * self.sim.n_saved()];
        let [e] = self.run_group::<1>([&self.base], [true], &mut traj, cancel);
        (self.times(), traj, e)
    }
}
