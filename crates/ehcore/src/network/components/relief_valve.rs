//! `relief-valve` (a, b): a poppet opening from `p_crack` to `p_full` across pa − pb
//! (`model::valve::poppet`), q = orifice(area, pa − pb); with `tau` > 0 the area lags the
//! static opening at first order (the poppet's own dynamics).
use super::{Def, Info, Inst};
use crate::lanes::V;
use crate::model::valve;
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "relief-valve",
    hports: &["a", "b"],
    mports: &[],
    num: &["p_crack", "p_full", "area_max", "cd", "tau"],
    sig: &[],
    make,
};

const P_CRACK: usize = 0;
const P_FULL: usize = 1;
const AREA_MAX: usize = 2;
const CD: usize = 3;
const TAU: usize = 4;

pub(crate) struct Relief {
    a: usize,
    b: usize,
    k: usize,
    /// the lagged area's state
    lag: Option<usize>,
}

/// The poppet's band must be open upwards (shared with `check-valve`).
pub(super) fn check_band(i: &Inst) -> Result<(), String> {
    let (lo, hi) = (i.v(P_CRACK), i.v(P_FULL));
    if hi.is_nan() || lo.is_nan() || hi <= lo {
        return Err(format!(
            "network.{}.p_full = {hi}: must be above p_crack = {lo}",
            i.name
        ));
    }
    Ok(())
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    check_band(i)?;
    let (a, b) = (i.h[0], i.h[1]);
    let lag = (i.v(TAU) > 0.0).then(|| i.state(i.signal_name("area")));
    let info = Info {
        flow_nodes: vec![a, b],
        links: vec![(a, b)],
        signals: vec![i.signal_name("q")],
        ..Info::default()
    };
    let c = Relief {
        a,
        b,
        k: i.p(0),
        lag,
    };
    Ok((c.into(), info))
}

impl Relief {
    /// The static opening at the present drop and its slope.
    #[inline]
    fn opening<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        let prm = |j: usize| cx.prm[self.k + j];
        let dp = cx.p[self.a] - cx.p[self.b];
        valve::poppet(dp, prm(P_CRACK), prm(P_FULL), prm(AREA_MAX))
    }
    #[inline]
    fn q<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        let dp = cx.p[self.a] - cx.p[self.b];
        let k_area = cx.prm[self.k + CD] * cx.fluid.sqrt_two_rho;
        let (area, darea) = match self.lag {
            None => self.opening(cx),
            Some(s) => (cx.x[s], V::splat(0.0)),
        };
        valve::poppet_flow(k_area, dp, area, darea)
    }
}

impl<const L: usize> Component<L> for Relief {
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let (q, dq) = self.q(cx);
        e.edge(self.a, self.b, q, dq, -dq);
    }
    fn forces(&self, cx: &Cx<L>, _force: &mut [V<L>], dx: &mut [V<L>]) {
        if let Some(s) = self.lag {
            dx[s] = (self.opening(cx).0 - cx.x[s]) / cx.prm[self.k + TAU];
        }
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = self.q(cx).0;
    }
}
