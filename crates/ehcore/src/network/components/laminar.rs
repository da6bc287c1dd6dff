//! `laminar` (a, b): q = g·(pa − pb) (lines, leakages).

use super::{link_if, Def, Info, Inst};
use crate::lanes::V;
use crate::network::{Comp, Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "laminar",
    hports: &["a", "b"],
    mports: &[],
    num: &["g"],
    sig: &[],
    make,
};

struct Laminar {
    a: usize,
    b: usize,
    k: usize,
}

fn make(i: &mut Inst) -> Result<(Box<dyn Comp>, Info), String> {
    let (a, b) = (i.h[0], i.h[1]);
    let info = Info {
        flow_nodes: vec![a, b],
        links: link_if(i.v(0) > 0.0, a, b),
        signals: vec![i.signal_name("q")],
        ..Info::default()
    };
    Ok((Box::new(Laminar { a, b, k: i.p(0) }), info))
}

impl<const L: usize> Component<L> for Laminar {
    fn flows(&self, cx: &Cx<L>, e: &mut dyn Edges<L>) {
        let g = cx.prm[self.k];
        e.edge(self.a, self.b, g * (cx.p[self.a] - cx.p[self.b]), g, -g);
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = cx.prm[self.k] * (cx.p[self.a] - cx.p[self.b]);
    }
}
