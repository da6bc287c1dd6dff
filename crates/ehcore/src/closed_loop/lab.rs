//! The richer plant labs have (docs/model.md): the two-chamber cylinder's constants, the
//! extra forces (Stribeck friction, end stops), the second-order spool and the position
//! sensor's quantisation. Every part is off unless a lane asks for it (`Flags`), so the paper's
//! plant runs the code it always ran.

use super::layout::{ix, X};
use super::Group;
use crate::config::Plant;
use crate::lanes::V;
use crate::model::{cylinder, friction, stops, valve};

/// Per-run constants of the richer plant, derived once.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Lab<const L: usize> {
    pub(crate) aa: V<L>,
    pub(crate) ab: V<L>,
    /// ab/aa: the load pressure is pA − (ab/aa)·pB
    pub(crate) ratio: V<L>,
    pub(crate) va0: V<L>,
    pub(crate) vb0: V<L>,
    pub(crate) two_rho: V<L>,
    pub(crate) inv_vs: V<L>,
    pub(crate) inv_veps: V<L>,
    pub(crate) wn2: V<L>,
    pub(crate) two_zeta_wn: V<L>,
    pub(crate) inv_delta: V<L>,
}

impl<const L: usize> Lab<L> {
    pub(crate) fn new(p: [&Plant; L]) -> Self {
        let lane = |f: &dyn Fn(&Plant) -> f64| V(core::array::from_fn(|i| f(p[i])));
        Self {
            aa: lane(&|q| q.chambers().0),
            ab: lane(&|q| q.chambers().1),
            ratio: lane(&|q| q.chambers().1 / q.chambers().0),
            va0: lane(&|q| q.chambers().2),
            vb0: lane(&|q| q.chambers().3),
            two_rho: lane(&|q| 2.0 / q.rho),
            inv_vs: lane(&|q| 1.0 / q.vs),
            inv_veps: lane(&|q| 1.0 / q.v_eps),
            wn2: lane(&|q| q.valve_wn * q.valve_wn),
            two_zeta_wn: lane(&|q| 2.0 * q.valve_zeta * q.valve_wn),
            inv_delta: lane(&|q| 1.0 / q.stop_delta),
        }
    }
}

impl<const L: usize> Group<L> {
    /// The pressure the controller sees: x3, or pA − (ab/aa)·pB with two chambers.
    #[inline(always)]
    pub(crate) fn load_pressure(&self, x: &X<L>) -> V<L> {
        x[ix::X3] - self.k.lab.ratio * x[ix::PB]
    }

    /// [`Self::load_pressure`] when the structure has two chambers, else x3.
    #[inline(always)]
    pub(crate) fn seen_pressure<const FAST: u8>(&self, x: &X<L>) -> V<L> {
        if self.fl::<FAST>().two_chamber {
            self.load_pressure(x)
        } else {
            x[ix::X3]
        }
    }

    /// y = q·round(y/q) where q = noise.position_quant > 0 (lanes with q = 0 pass y).
    #[inline(always)]
    pub(crate) fn quantise(&self, y: V<L>) -> V<L> {
        let q = self.noise.position_quant;
        V::select_pos(q, q * (y / q).round(), y)
    }

    /// The measured position: x1 + noise, quantised after the noise.
    #[inline(always)]
    pub(crate) fn measure<const FAST: u8>(&self, x1: V<L>, noise: V<L>) -> V<L> {
        let y = x1 + noise;
        if self.fl::<FAST>().quant {
            self.quantise(y)
        } else {
            y
        }
    }

    /// The spool position the flows see: the second-order spool's state where a lane has one
    /// (writing its derivatives), the command elsewhere.
    #[inline(always)]
    pub(crate) fn spool2(&self, xv_cmd: V<L>, x: &X<L>, dx: &mut X<L>) -> V<L> {
        let k = &self.k.lab;
        let (xv, xvd) = (x[ix::XV], x[ix::XVD]);
        dx[ix::XV] = xvd;
        dx[ix::XVD] = valve::spool_acceleration(k.wn2, k.two_zeta_wn, xv_cmd, xv, xvd);
        V::select_pos(self.plant.valve_wn, xv, xv_cmd)
    }

    /// Forces beyond the load-pressure model's: −(Stribeck part of Ff) + Fstop [N].
    #[inline(always)]
    pub(crate) fn extra_force<const FAST: u8>(&self, x1: V<L>, x2: V<L>) -> V<L> {
        let f = self.fl::<FAST>();
        let (p, k) = (&self.plant, &self.k.lab);
        let mut force = V::splat(0.0);
        if f.friction {
            force = force - friction::stribeck(x2, p.fc, p.fs, k.inv_vs, k.inv_veps);
        }
        if f.stops {
            let fs = stops::force(x1, x2, p.x_min, p.x_max, p.stop_k, p.stop_b, k.inv_delta);
            force = force + fs;
        }
        force
    }

    /// The chamber volumes (VA, VB) at x1.
    #[inline(always)]
    pub(crate) fn volumes(&self, x1: V<L>) -> (V<L>, V<L>) {
        let k = &self.k.lab;
        if self.s.volume_constant {
            (k.va0, k.vb0)
        } else {
            (k.va0 + k.aa * x1, k.vb0 - k.ab * x1)
        }
    }

    /// Each lane's two-chamber check at a grid point, for all lanes at once (no branches):
    /// 2 where a chamber has emptied (VA or VB ≤ 0), else 1 where pA or pB is outside
    /// [pT − 0.05·Ps, 1.05·Ps] at supply `ps`, else 0.
    #[inline(always)]
    pub(crate) fn chamber_status(&self, x: &X<L>, ps: V<L>) -> V<L> {
        let (va, vb) = self.volumes(x[ix::X1]);
        let (lo, hi) = (self.plant.pt - 0.05 * ps, 1.05 * ps);
        let (pa, pb) = (x[ix::X3], x[ix::PB]);
        let mut st = V::splat(0.0);
        for l in 0..L {
            let emptied = (va.0[l] <= 0.0) | (vb.0[l] <= 0.0);
            let (lo, hi) = (lo.0[l], hi.0[l]);
            let out = (pa.0[l] < lo) | (pa.0[l] > hi) | (pb.0[l] < lo) | (pb.0[l] > hi);
            st.0[l] = f64::from(u8::from(out)).max(2.0 * f64::from(u8::from(emptied)));
        }
        st
    }

    /// The two-chamber cylinder's (ẋ2, ṗA, ṗB) with the spool at `xv`, supply `ps`, load
    /// force `d`, flow disturbance `qd` and the extra forces `fx`.
    #[inline(always)]
    pub(crate) fn two_chamber(
        &self,
        x: &X<L>,
        xv: V<L>,
        ps: V<L>,
        d: V<L>,
        qd: V<L>,
        fx: V<L>,
    ) -> (V<L>, V<L>, V<L>) {
        let (p, k) = (&self.plant, &self.k.lab);
        let (x1, x2, pa, pb) = (x[ix::X1], x[ix::X2], x[ix::X3], x[ix::PB]);
        let acc = (k.aa * pa - k.ab * pb - p.k * x1 - p.b * x2 - d + fx) * self.k.inv_mp;
        let q = valve::chamber_flows(self.k.cdw_p, xv, pa, pb, ps, p.pt, k.two_rho);
        let (dpa, dpb) = cylinder::chamber_rates(
            p.beta_e,
            self.volumes(x1),
            q,
            (k.aa, k.ab),
            x2,
            (pa, pb),
            (p.cil, p.cel),
            qd,
        );
        (acc, dpa, dpb)
    }
}
