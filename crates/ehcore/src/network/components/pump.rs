//! `pump` (in, out): q = d·speed(t) − c_leak·(p_out − p_in) from in to out.

use super::{link_if, Def, Info, Inst, Sig};
use crate::lanes::V;
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "pump",
    hports: &["in", "out"],
    mports: &[],
    num: &["d", "c_leak"],
    sig: &["speed"],
    make,
};

pub(crate) struct Pump {
    a: usize,
    b: usize,
    k: usize,
    speed: Sig,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let (a, b) = (i.h[0], i.h[1]);
    let info = Info {
        flow_nodes: vec![a, b],
        links: link_if(i.v(1) > 0.0, a, b),
        signals: vec![i.signal_name("q")],
        ..Info::default()
    };
    let c = Pump {
        a,
        b,
        k: i.p(0),
        speed: i.sig(0),
    };
    Ok((c.into(), info))
}

impl Pump {
    #[inline]
    fn q<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        let (d, c) = (cx.prm[self.k], cx.prm[self.k + 1]);
        (d * self.speed.at(cx) - c * (cx.p[self.b] - cx.p[self.a]), c)
    }
}

impl<const L: usize> Component<L> for Pump {
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let (q, c) = self.q(cx);
        e.edge(self.a, self.b, q, c, -c);
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = self.q(cx).0;
    }
}
