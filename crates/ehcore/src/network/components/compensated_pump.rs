//! `compensated-pump` (in, out): a pressure-compensated variable pump. Its displacement falls
//! from d_max to zero as p_out rises over the band [p_set − p_band, p_set],
//! d = d_max·clamp((p_set − p_out)/p_band, 0, 1) (with `tau` > 0 the displacement lags that at
//! first order: the compensator's own dynamics), and q = d·speed(t) − c_leak·(p_out − p_in).
use super::{link_if, Def, Info, Inst, Sig, G};
use crate::lanes::V;
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "compensated-pump",
    hports: &["in", "out"],
    mports: &[],
    num: &["d_max", "p_set", "p_band", "c_leak", "tau"],
    sig: &["speed"],
    make,
};

const D_MAX: usize = 0;
const P_SET: usize = 1;
const P_BAND: usize = 2;
const C_LEAK: usize = 3;
const TAU: usize = 4;

pub(crate) struct CompensatedPump {
    a: usize,
    b: usize,
    k: usize,
    speed: Sig,
    /// the lagged displacement's state
    lag: Option<usize>,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    if i.v(P_BAND).is_nan() || i.v(P_BAND) <= 0.0 {
        return Err(format!(
            "network.{}.p_band = {}: must be > 0",
            i.name,
            i.v(P_BAND)
        ));
    }
    let (a, b) = (i.h[0], i.h[1]);
    let lag = (i.v(TAU) > 0.0).then(|| i.state(i.signal_name("d")));
    // without a lag the flow depends on p_out itself, which it may then determine
    let mut links = link_if(i.v(C_LEAK) > 0.0, a, b);
    links.extend(link_if(lag.is_none(), b, G));
    let info = Info {
        flow_nodes: vec![a, b],
        links,
        signals: vec![i.signal_name("q"), i.signal_name("d")],
        ..Info::default()
    };
    let c = CompensatedPump {
        a,
        b,
        k: i.p(0),
        speed: i.sig(0),
        lag,
    };
    Ok((c.into(), info))
}

impl CompensatedPump {
    /// The compensator's displacement at p_out and its slope by p_out.
    #[inline]
    fn target<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        let prm = |j: usize| cx.prm[self.k + j];
        let (d_max, z) = (prm(D_MAX), V::splat(0.0));
        let gain = d_max / prm(P_BAND);
        let below = prm(P_SET) - cx.p[self.b];
        let d = (below * gain).max(z).min(d_max);
        let slope = V::select_pos(below, V::select_pos(d_max - below * gain, -gain, z), z);
        (d, slope)
    }
    /// (q, d, dq/dp_out without the leakage).
    #[inline]
    fn q<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>, V<L>) {
        let speed = self.speed.at(cx);
        let (d, dd) = match self.lag {
            None => self.target(cx),
            Some(s) => (cx.x[s], V::splat(0.0)),
        };
        let c = cx.prm[self.k + C_LEAK];
        let q = d * speed - c * (cx.p[self.b] - cx.p[self.a]);
        (q, d, dd * speed)
    }
}

impl<const L: usize> Component<L> for CompensatedPump {
    fn init(&self, prm: &[V<L>], x: &mut [V<L>]) {
        // the compensator starts at full stroke
        if let Some(s) = self.lag {
            x[s] = prm[self.k + D_MAX];
        }
    }
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let (q, _, dqb) = self.q(cx);
        let c = cx.prm[self.k + C_LEAK];
        e.edge(self.a, self.b, q, c, dqb - c);
    }
    fn forces(&self, cx: &Cx<L>, _force: &mut [V<L>], dx: &mut [V<L>]) {
        if let Some(s) = self.lag {
            dx[s] = (self.target(cx).0 - cx.x[s]) / cx.prm[self.k + TAU];
        }
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        let (q, d, _) = self.q(cx);
        out[0] = q;
        out[1] = d;
    }
}
