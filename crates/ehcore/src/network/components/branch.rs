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
}

impl Branch {
    #[inline(always)]
    fn q<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        let kq = cx.prm[self.k_orifice] * cx.fluid.sqrt_two_rho * self.area.at(cx);
        let r = 1.0 / cx.prm[self.k_line];
        valve::branch_flow_lanes(kq, r, cx.p[self.u] - cx.p[self.d])
    }

    /// The pressure of its end `n` where its outflow q balances an inflow `qs` − G·p_n (flow
    /// sources and lines to known pressures, `qs` = Σ q_source + Σ g·p, `cond` = G > 0):
    /// p_n = (qs − q)/G, q the branch's flow with the resistance 1/G added (what the pump
    /// circuit's closed form computes).
    #[inline(always)]
    pub(crate) fn closed<const L: usize>(
        &self,
        cx: &Cx<L>,
        n: usize,
        qs: V<L>,
        cond: V<L>,
    ) -> V<L> {
        let far = if self.u == n { self.d } else { self.u };
        let kq = cx.prm[self.k_orifice] * cx.fluid.sqrt_two_rho * self.area.at(cx);
        let r = 1.0 / cx.prm[self.k_line] + 1.0 / cond;
        let (q, _) = valve::branch_flow_lanes(kq, r, qs / cond - cx.p[far]);
        (qs - q) / cond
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
