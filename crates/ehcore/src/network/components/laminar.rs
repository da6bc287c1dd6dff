//! `laminar` (a, b): q = g·(pa − pb) (lines, leakages).

use super::{link_if, Def, Info, Inst};
use crate::lanes::V;
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "laminar",
    hports: &["a", "b"],
    mports: &[],
    num: &["g"],
    sig: &[],
    make,
};

pub(crate) struct Laminar {
    a: usize,
    b: usize,
    k: usize,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let (a, b) = (i.h[0], i.h[1]);
    let info = Info {
        flow_nodes: vec![a, b],
        links: link_if(i.v(0) > 0.0, a, b),
        signals: vec![i.signal_name("q")],
        ..Info::default()
    };
    Ok((Laminar { a, b, k: i.p(0) }.into(), info))
}

impl<const L: usize> Component<L> for Laminar {
    #[inline(always)]
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let g = cx.prm[self.k];
        e.edge(self.a, self.b, g * (cx.p[self.a] - cx.p[self.b]), g, -g);
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = cx.prm[self.k] * (cx.p[self.a] - cx.p[self.b]);
    }
}
