//! `line` (a, b): a line of laminar resistance r, inertance l and volume `volume`, lumped in
//! `segments` = n sections, each l/n·q_k' = p_(k−1) − p_k − r/n·q_k (states q_k, a → b), with
//! n − 1 inner nodes of volume/n, (volume/n)/βe·p_k' = q_k − q_(k+1), and volume/(2n) at each
//! end joining nodes a and b. As n grows its lowest resonance converges to the distributed
//! line's (a quarter wave, c/(4L), for a line closed at one end). The flows start at q0, the
//! inner pressures between the end nodes' p0.
use super::{Def, Info, Inst, G};
use crate::lanes::V;
use crate::network::{Component, Cx, Edges, NODE_PRM};

pub const DEF: Def = Def {
    name: "line",
    hports: &["a", "b"],
    mports: &[],
    num: &["r", "l", "volume", "segments", "q0"],
    sig: &[],
    make,
};

const R: usize = 0;
const LI: usize = 1;
const VOLUME: usize = 2;
const Q0: usize = 4;

/// More sections than a line needs to resolve any resonance the steps can follow.
pub const MAX_SEGMENTS: f64 = 1000.0;

pub(crate) struct Line {
    a: usize,
    b: usize,
    k: usize,
    n: usize,
    /// q_1..q_n, then p_1..p_(n−1)
    s: usize,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let seg = i.v(3);
    if !((1.0..=MAX_SEGMENTS).contains(&seg) && seg.fract() == 0.0) {
        return Err(format!(
            "network.{}.segments = {seg}: must be an integer from 1 to {MAX_SEGMENTS}",
            i.name
        ));
    }
    for (j, what) in [(LI, "l"), (VOLUME, "volume")] {
        if !i.v(j).is_finite() || i.v(j) <= 0.0 {
            return Err(format!(
                "network.{}.{what} = {}: must be a finite number > 0",
                i.name,
                i.v(j)
            ));
        }
    }
    let n = seg as usize;
    let (a, b) = (i.h[0], i.h[1]);
    let s = i.state(format!("q1@{}", i.name));
    for k in 2..=n {
        i.state(format!("q{k}@{}", i.name));
    }
    for k in 1..n {
        i.state(format!("p{k}@{}", i.name));
    }
    let info = Info {
        cap_nodes: vec![a, b],
        flow_nodes: vec![a, b],
        signals: vec![i.signal_name("q")],
        ..Info::default()
    };
    Ok((
        Line {
            a,
            b,
            k: i.p(0),
            n,
            s,
        }
        .into(),
        info,
    ))
}

impl<const L: usize> Component<L> for Line {
    fn init(&self, prm: &[V<L>], x: &mut [V<L>]) {
        let (pa, pb) = (prm[NODE_PRM * self.a + 1], prm[NODE_PRM * self.b + 1]);
        let n = self.n;
        for k in 0..n {
            x[self.s + k] = prm[self.k + Q0];
        }
        for k in 1..n {
            let f = k as f64 / n as f64;
            x[self.s + n + k - 1] = pa + (pb - pa) * f;
        }
    }
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let z = V::splat(0.0);
        e.edge(self.a, G, cx.x[self.s], z, z);
        e.edge(G, self.b, cx.x[self.s + self.n - 1], z, z);
    }
    fn capacity(&self, cx: &Cx<L>, vol: &mut [V<L>], _c: &mut [V<L>], _vmin: &mut V<L>) {
        let end = cx.prm[self.k + VOLUME] * (0.5 / self.n as f64);
        vol[self.a] += end;
        vol[self.b] += end;
    }
    fn forces(&self, cx: &Cx<L>, _force: &mut [V<L>], dx: &mut [V<L>]) {
        let prm = |j: usize| cx.prm[self.k + j];
        let (n, s) = (self.n, self.s);
        let nf = n as f64;
        let (r, inv_l) = (prm(R) * (1.0 / nf), nf / prm(LI));
        let c_inner = cx.fluid.beta_e * nf / prm(VOLUME);
        // p_0 = pa, p_n = pb; the inner p_k at s + n + k − 1
        let p = |k: usize| {
            if k == 0 {
                cx.p[self.a]
            } else if k == n {
                cx.p[self.b]
            } else {
                cx.x[s + n + k - 1]
            }
        };
        for k in 1..=n {
            let q = cx.x[s + k - 1];
            dx[s + k - 1] = (p(k - 1) - p(k) - r * q) * inv_l;
        }
        for k in 1..n {
            dx[s + n + k - 1] = (cx.x[s + k - 1] - cx.x[s + k]) * c_inner;
        }
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = cx.x[self.s];
    }
}
