//! `accumulator` (p): a gas-charged accumulator of total volume v0 precharged to p_pre. Above
//! the precharge the gas (absolute pressure p + p_ref) follows the polytropic law
//! vg = v0·((p_pre + p_ref)/(p + p_ref))^(1/n); its fluid volume v0 − vg joins the node's V and
//! its d/dp = vg/(n·(p + p_ref)) the node's compliance. Below the precharge it is empty (both 0),
//! so the node needs a volume of its own.
use super::{Def, Info, Inst};
use crate::lanes::V;
use crate::network::{Component, Cx};

pub const DEF: Def = Def {
    name: "accumulator",
    hports: &["p"],
    mports: &[],
    num: &["v0", "p_pre", "n"],
    sig: &[],
    make,
};

const V0: usize = 0;
const P_PRE: usize = 1;
const N: usize = 2;

pub(crate) struct Accumulator {
    node: usize,
    k: usize,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let node = i.h[0];
    let info = Info {
        vanishing: vec![node],
        signals: vec![i.signal_name("vf")],
        ..Info::default()
    };
    Ok((Accumulator { node, k: i.p(0) }.into(), info))
}

impl Accumulator {
    /// Fluid volume and its d/dp at the node's pressure.
    #[inline]
    fn fluid<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        let prm = |j: usize| cx.prm[self.k + j];
        let (v0, n) = (prm(V0), prm(N));
        let pre = prm(P_PRE) + cx.fluid.p_ref;
        let pa = cx.p[self.node] + cx.fluid.p_ref;
        // the gas's share of v0: (pre/p)^(1/n), 1 at and below the precharge
        let ratio = (pre / pa.max(pre)).zip(1.0 / n, f64::powf);
        let gas = v0 * ratio;
        let above = pa - pre;
        let z = V::splat(0.0);
        (
            V::select_pos(above, v0 - gas, z),
            V::select_pos(above, gas / (n * pa), z),
        )
    }
}

impl<const L: usize> Component<L> for Accumulator {
    fn capacity(&self, cx: &Cx<L>, vol: &mut [V<L>], compl: &mut [V<L>], _vmin: &mut V<L>) {
        let (vf, c) = self.fluid(cx);
        vol[self.node] += vf;
        compl[self.node] += c;
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = self.fluid(cx).0;
    }
}
