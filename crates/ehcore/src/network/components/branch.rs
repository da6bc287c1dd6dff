//! An orifice and a laminar line in series through an algebraic node joined to nothing else,
//! the node eliminated in closed form (`model::valve::branch_flow`): the network builds it in
//! place of the two (the pump circuit's valve and line). Its flow q runs from the orifice's far
//! node u to the line's far node d; the middle pressure is p_d + q/g.

use super::Sig;
use crate::lanes::V;
use crate::model::valve;
use crate::network::{Component, Cx, Edges};

pub(crate) struct Branch {
    pub u: usize,
    pub d: usize,
    pub m: usize,
    /// the orifice's cd (then p_lam), the line's g
    pub k_orifice: usize,
    pub k_line: usize,
    pub area: Sig,
    /// +1 when the orifice's ports run u → m (its recorded flow is q), else −1
    pub s_orifice: f64,
    /// +1 when the line's ports run m → d
    pub s_line: f64,
    /// two auxiliary slots: q and dq/d(p_u − p_d) of the closed form that solved its end node
    pub aux: usize,
    /// its end node is solved in closed form ([`Branch::closed`]): the flow that balanced the
    /// node is the flow (not one recomputed from the node's pressure, which rounds apart)
    pub cached: bool,
}

impl Branch {
    #[inline(always)]
    fn q<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        if self.cached {
            return (cx.aux[self.aux], cx.aux[self.aux + 1]);
        }
        self.q_fresh(cx)
    }

    #[inline(always)]
    fn q_fresh<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        let kq = cx.prm[self.k_orifice] * cx.fluid.sqrt_two_rho * self.area.at(cx);
        let r = 1.0 / cx.prm[self.k_line];
        valve::branch_flow_lanes(kq, r, cx.p[self.u] - cx.p[self.d])
    }

    /// The pressure of its end `n` where its outflow balances an inflow `qs` − G·p_n (flow
    /// sources and lines to known pressures, `qs` = Σ q_source + Σ g·p, `cond` = G > 0):
    /// p_n = (qs − q_out)/G, q_out the branch's flow with the resistance 1/G added (what the
    /// pump circuit's closed form computes). Returns p_n and the branch's (q, dq) from u to d.
    #[inline(always)]
    pub(crate) fn closed<const L: usize>(
        &self,
        cx: &Cx<L>,
        n: usize,
        qs: V<L>,
        cond: V<L>,
    ) -> (V<L>, V<L>, V<L>) {
        let far = if self.u == n { self.d } else { self.u };
        let kq = cx.prm[self.k_orifice] * cx.fluid.sqrt_two_rho * self.area.at(cx);
        let r = 1.0 / cx.prm[self.k_line];
        let (q, _) = valve::branch_flow_lanes(kq, r + 1.0 / cond, qs / cond - cx.p[far]);
        let pn = (qs - q) / cond;
        // its flow u → d and the derivative by p_u − p_d at the solved pressures
        let k2 = kq * kq;
        let dq = V::select_pos(kq, k2 / (r * k2 + 2.0 * q.abs()), V::splat(0.0));
        let q_ud = if self.u == n { q } else { -q };
        (pn, q_ud, dq)
    }
}

impl<const L: usize> Component<L> for Branch {
    #[inline(always)]
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let (q, dq) = self.q(cx);
        e.edge(self.u, self.d, q, dq, -dq);
    }
    #[inline(always)]
    fn settle(&self, cx: &Cx<L>) -> Option<(usize, V<L>)> {
        let q = self.q(cx).0;
        Some((self.m, cx.p[self.d] + q / cx.prm[self.k_line]))
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        let q = self.q(cx).0;
        out[0] = q * self.s_orifice;
        out[1] = q * self.s_line;
    }
}
