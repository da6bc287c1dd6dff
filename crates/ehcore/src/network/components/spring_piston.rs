//! `spring-piston` (p): a massless piston of area ac against a spring k, at x = ac·p/k; it
//! brings the volume v0 + ac·x and the compliance ac²/k to its node.

use super::{Def, Info, Inst};
use crate::lanes::V;
use crate::network::{Component, Cx};

pub const DEF: Def = Def {
    name: "spring-piston",
    hports: &["p"],
    mports: &[],
    num: &["ac", "k", "v0"],
    sig: &[],
    make,
};

pub(crate) struct SpringPiston {
    n: usize,
    k: usize,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let n = i.h[0];
    let info = Info {
        cap_nodes: vec![n],
        signals: vec![i.signal_name("x")],
        ..Info::default()
    };
    Ok((SpringPiston { n, k: i.p(0) }.into(), info))
}

impl SpringPiston {
    #[inline]
    fn x<const L: usize>(&self, cx: &Cx<L>) -> V<L> {
        cx.prm[self.k] * cx.p[self.n] / cx.prm[self.k + 1]
    }
}

impl<const L: usize> Component<L> for SpringPiston {
    #[inline(always)]
    fn capacity(&self, cx: &Cx<L>, vol: &mut [V<L>], compl: &mut [V<L>], _vmin: &mut V<L>) {
        let (ac, k) = (cx.prm[self.k], cx.prm[self.k + 1]);
        vol[self.n] += cx.prm[self.k + 2] + ac * self.x(cx);
        compl[self.n] += ac * ac / k;
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = self.x(cx);
    }
}
