//! `flow-source` (a, b): a flow q(t) from a to b, whatever the pressures.

use super::{Def, Info, Inst, Sig};
use crate::lanes::V;
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "flow-source",
    hports: &["a", "b"],
    mports: &[],
    num: &[],
    sig: &["q"],
    make,
};

pub(crate) struct FlowSource {
    a: usize,
    b: usize,
    q: Sig,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let (a, b) = (i.h[0], i.h[1]);
    let info = Info {
        flow_nodes: vec![a, b],
        signals: vec![i.signal_name("q")],
        ..Info::default()
    };
    Ok((FlowSource { a, b, q: i.sig(0) }.into(), info))
}

impl<const L: usize> Component<L> for FlowSource {
    #[inline(always)]
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let z = V::splat(0.0);
        e.edge(self.a, self.b, self.q.at(cx), z, z);
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = self.q.at(cx);
    }
}
