//! `orifice` (a, b): q = cd·area(t)·sqrt(2/ρ)·ssqrt(pa − pb), linear below `p_lam`
//! (`model::valve::orifice`).

use super::{Def, Info, Inst, Sig};
use crate::lanes::V;
use crate::model::valve;
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "orifice",
    hports: &["a", "b"],
    mports: &[],
    num: &["cd", "p_lam"],
    sig: &["area"],
    make,
};

pub(crate) struct Orifice {
    a: usize,
    b: usize,
    k: usize,
    area: Sig,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let (a, b) = (i.h[0], i.h[1]);
    let info = Info {
        flow_nodes: vec![a, b],
        links: vec![(a, b)],
        signals: vec![i.signal_name("q")],
        ..Info::default()
    };
    let c = Orifice {
        a,
        b,
        k: i.p(0),
        area: i.sig(0),
    };
    Ok((c.into(), info))
}

impl Orifice {
    #[inline]
    fn q<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        let kq = cx.prm[self.k] * cx.fluid.sqrt_two_rho * self.area.at(cx);
        valve::orifice(kq, cx.p[self.a] - cx.p[self.b], cx.prm[self.k + 1])
    }
}

impl<const L: usize> Component<L> for Orifice {
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let (q, dq) = self.q(cx);
        e.edge(self.a, self.b, q, dq, -dq);
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = self.q(cx).0;
    }
}
