//! `check-valve` (a, b): the relief's poppet (`model::valve::poppet`), so it opens a → b only,
//! once pa − pb passes `p_crack`, fully at `p_full`; plus a laminar leakage g_leak·(pa − pb)
//! both ways (a seat that does not seal).
use super::{relief_valve::check_band, Def, Info, Inst};
use crate::lanes::V;
use crate::model::valve;
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "check-valve",
    hports: &["a", "b"],
    mports: &[],
    num: &["p_crack", "p_full", "area_max", "cd", "g_leak"],
    sig: &[],
    make,
};

const P_CRACK: usize = 0;
const P_FULL: usize = 1;
const AREA_MAX: usize = 2;
const CD: usize = 3;
const G_LEAK: usize = 4;

pub(crate) struct Check {
    a: usize,
    b: usize,
    k: usize,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    check_band(i)?;
    let (a, b) = (i.h[0], i.h[1]);
    let info = Info {
        flow_nodes: vec![a, b],
        links: vec![(a, b)],
        signals: vec![i.signal_name("q")],
        ..Info::default()
    };
    Ok((Check { a, b, k: i.p(0) }.into(), info))
}

impl Check {
    #[inline]
    fn q<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        let prm = |j: usize| cx.prm[self.k + j];
        let dp = cx.p[self.a] - cx.p[self.b];
        let (area, darea) = valve::poppet(dp, prm(P_CRACK), prm(P_FULL), prm(AREA_MAX));
        let (q, dq) = valve::poppet_flow(prm(CD) * cx.fluid.sqrt_two_rho, dp, area, darea);
        let g = prm(G_LEAK);
        (q + g * dp, dq + g)
    }
}

impl<const L: usize> Component<L> for Check {
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let (q, dq) = self.q(cx);
        e.edge(self.a, self.b, q, dq, -dq);
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = self.q(cx).0;
    }
}
