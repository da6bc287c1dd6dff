//! `servo-valve` (P, T, A, B): a four-edge spool valve. The spool is static (xv = kv·sat(u)),
//! first order (`tau` > 0) or second order (`wn` > 0, `zeta`; `model::valve::spool_acceleration`),
//! clipped at `xv_max`. With lap ℓ, A_PA = A_BT = w·max(0, xv − ℓ), A_AT = A_PB = w·max(0, −xv − ℓ),
//! each edge an orifice (`model::valve::orifice`); `g_leak` is a laminar leak from P to T.

use super::{Def, Info, Inst, Sig};
use crate::lanes::V;
use crate::model::valve;
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "servo-valve",
    hports: &["P", "T", "A", "B"],
    mports: &[],
    num: &[
        "kv", "cd", "w", "lap", "g_leak", "tau", "wn", "zeta", "xv_max", "u_max",
    ],
    sig: &["command"],
    make,
};

const KV: usize = 0;
const CD: usize = 1;
const W: usize = 2;
const LAP: usize = 3;
const G_LEAK: usize = 4;
const TAU: usize = 5;
const WN: usize = 6;
const ZETA: usize = 7;
const XV_MAX: usize = 8;
const U_MAX: usize = 9;

#[derive(Clone, Copy, PartialEq)]
enum Spool {
    Static,
    First,
    Second,
}

pub(crate) struct ServoValve {
    ports: [usize; 4],
    k: usize,
    cmd: Sig,
    spool: Spool,
    /// first spool state (xv, then xv' for the second order)
    s: usize,
    /// aux: xv as the edges see it, then u after saturation
    aux: usize,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let spool = if i.v(WN) > 0.0 {
        Spool::Second
    } else if i.v(TAU) > 0.0 {
        Spool::First
    } else {
        Spool::Static
    };
    if i.v(WN) > 0.0 && i.v(TAU) > 0.0 {
        return Err(format!(
            "network.{}: tau = {} and wn = {}: a spool is first order (tau) or second order (wn), not both",
            i.name,
            i.v(TAU),
            i.v(WN)
        ));
    }
    let s = match spool {
        Spool::Static => 0,
        Spool::First => i.state(i.signal_name("xv")),
        Spool::Second => {
            let s = i.state(i.signal_name("xv"));
            i.state(i.signal_name("xv_dot"));
            s
        }
    };
    let [p, t, a, b] = [i.h[0], i.h[1], i.h[2], i.h[3]];
    let info = Info {
        flow_nodes: vec![p, t, a, b],
        links: vec![(p, a), (a, t), (b, t), (p, b), (p, t)],
        signals: ["q_{}_A", "q_{}_B", "xv_{}", "u_{}"]
            .iter()
            .map(|f| f.replace("{}", i.name))
            .collect(),
        ..Info::default()
    };
    let c = ServoValve {
        ports: [p, t, a, b],
        k: i.p(0),
        cmd: i.sig(0),
        spool,
        s,
        aux: i.aux(2),
    };
    Ok((c.into(), info))
}

impl ServoValve {
    /// The four edge flows (P→A, A→T, B→T, P→B) and their slopes.
    #[inline]
    fn edges<const L: usize>(&self, cx: &Cx<L>) -> [(V<L>, V<L>); 4] {
        let prm = |j: usize| cx.prm[self.k + j];
        let xv = cx.aux[self.aux];
        let [p, t, a, b] = self.ports.map(|n| cx.p[n]);
        let z = V::splat(0.0);
        let lap = prm(LAP);
        let kw = prm(CD) * prm(W) * cx.fluid.sqrt_two_rho;
        let open_pa = kw * (xv - lap).max(z);
        let open_at = kw * (-xv - lap).max(z);
        [
            valve::orifice(open_pa, p - a, z),
            valve::orifice(open_at, a - t, z),
            valve::orifice(open_pa, b - t, z),
            valve::orifice(open_at, p - b, z),
        ]
    }
}

impl<const L: usize> Component<L> for ServoValve {
    fn prepare(&self, cx: &Cx<L>, aux: &mut [V<L>]) {
        let prm = |j: usize| cx.prm[self.k + j];
        let u = self.cmd.at(cx).sat(prm(U_MAX));
        let xv = match self.spool {
            Spool::Static => prm(KV) * u,
            _ => cx.x[self.s],
        };
        aux[self.aux] = xv.sat(prm(XV_MAX));
        aux[self.aux + 1] = u;
    }
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let [p, t, a, b] = self.ports;
        let [pa, at, bt, pb] = self.edges(cx);
        e.edge(p, a, pa.0, pa.1, -pa.1);
        e.edge(a, t, at.0, at.1, -at.1);
        e.edge(b, t, bt.0, bt.1, -bt.1);
        e.edge(p, b, pb.0, pb.1, -pb.1);
        let g = cx.prm[self.k + G_LEAK];
        e.edge(p, t, g * (cx.p[p] - cx.p[t]), g, -g);
    }
    fn forces(&self, cx: &Cx<L>, _force: &mut [V<L>], dx: &mut [V<L>]) {
        let prm = |j: usize| cx.prm[self.k + j];
        let cmd = prm(KV) * cx.aux[self.aux + 1];
        match self.spool {
            Spool::Static => {}
            Spool::First => dx[self.s] = (cmd - cx.x[self.s]) / prm(TAU),
            Spool::Second => {
                let (xv, xvd) = (cx.x[self.s], cx.x[self.s + 1]);
                let wn = prm(WN);
                dx[self.s] = xvd;
                dx[self.s + 1] =
                    valve::spool_acceleration(wn * wn, 2.0 * prm(ZETA) * wn, cmd, xv, xvd);
            }
        }
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        let [pa, at, bt, pb] = self.edges(cx);
        out[0] = pa.0 - at.0;
        out[1] = bt.0 - pb.0;
        out[2] = cx.aux[self.aux];
        out[3] = cx.aux[self.aux + 1];
    }
}
