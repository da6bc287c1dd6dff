//! `motor` (A, B, shaft): a hydraulic motor of displacement d [m³/rad] on a rotational node:
//! it passes q = d·ω + c_leak·(pA − pB) from A to B and puts the torque d·(pA − pB) on the shaft.
use super::{link_if, Def, Info, Inst};
use crate::lanes::V;
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "motor",
    hports: &["A", "B"],
    mports: &["shaft"],
    num: &["d", "c_leak"],
    sig: &[],
    make,
};

pub(crate) struct Motor {
    a: usize,
    b: usize,
    shaft: usize,
    k: usize,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let (a, b, shaft) = (i.h[0], i.h[1], i.m[0]);
    let info = Info {
        flow_nodes: vec![a, b],
        links: link_if(i.v(1) > 0.0, a, b),
        signals: vec![i.signal_name("q")],
        ..Info::default()
    };
    let c = Motor {
        a,
        b,
        shaft,
        k: i.p(0),
    };
    Ok((c.into(), info))
}

impl Motor {
    #[inline]
    fn q<const L: usize>(&self, cx: &Cx<L>) -> V<L> {
        let (d, c) = (cx.prm[self.k], cx.prm[self.k + 1]);
        d * cx.mv[self.shaft] + c * (cx.p[self.a] - cx.p[self.b])
    }
}

impl<const L: usize> Component<L> for Motor {
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let c = cx.prm[self.k + 1];
        e.edge(self.a, self.b, self.q(cx), c, -c);
    }
    fn forces(&self, cx: &Cx<L>, force: &mut [V<L>], _dx: &mut [V<L>]) {
        force[self.shaft] += cx.prm[self.k] * (cx.p[self.a] - cx.p[self.b]);
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = self.q(cx);
    }
}
