//! `load-pressure-actuator` (P, T, rod): the lumped valve-and-cylinder plant of the paper,
//! with its load pressure x3 as a state:
//!
//! ```text
//! x3' = 4βe/Vt·(−ap·v − ctl·x3 + QL),  QL = cd·w·xv·ssqrt((pP − sgn(xv)·x3)/ρ)
//! ```
//!
//! (`model::cylinder`, `model::valve::load_flow`), the force ap·x3 on the body at `rod`, and
//! the supply flow Qs = cd·w·|xv|·sqrt(max(pP − sgn(xv)·x3, 0)/ρ) drawn from P into T
//! (`model::valve::supply_flow`). xv = kv·sat(u), or lagging it at first order (`valve_tau`).

use super::{Def, Info, Inst, Sig};
use crate::lanes::V;
use crate::model::{cylinder, valve};
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "load-pressure-actuator",
    hports: &["P", "T"],
    mports: &["rod"],
    num: &["ap", "vt", "ctl", "kv", "cd", "w", "u_max", "valve_tau"],
    sig: &["command"],
    make,
};

const AP: usize = 0;
const VT: usize = 1;
const CTL: usize = 2;
const KV: usize = 3;
const CD: usize = 4;
const W: usize = 5;
const U_MAX: usize = 6;
const TAU: usize = 7;

pub(crate) struct Lpa {
    p: usize,
    t: usize,
    rod: usize,
    k: usize,
    cmd: Sig,
    /// x3, then xv with a lag
    s: usize,
    lag: bool,
    /// aux: xv, u
    aux: usize,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let (p, t, rod) = (i.h[0], i.h[1], i.m[0]);
    let s = i.state(i.signal_name("x3"));
    let lag = i.v(TAU) > 0.0;
    if lag {
        i.state(i.signal_name("xv"));
    }
    let info = Info {
        flow_nodes: vec![p, t],
        links: vec![(p, super::G)],
        signals: ["q_{}", "x3_{}", "xv_{}", "u_{}"]
            .iter()
            .map(|f| f.replace("{}", i.name))
            .collect(),
        ..Info::default()
    };
    let c = Lpa {
        p,
        t,
        rod,
        k: i.p(0),
        cmd: i.sig(0),
        s,
        lag,
        aux: i.aux(2),
    };
    Ok((c.into(), info))
}

impl Lpa {
    /// Qs and dQs/dpP (the head floored at 1 Pa for the slope; 0 where the edge is shut).
    #[inline]
    fn supply<const L: usize>(&self, cx: &Cx<L>) -> (V<L>, V<L>) {
        let cdw = cx.prm[self.k + CD] * cx.prm[self.k + W];
        let (xv, x3, ps) = (cx.aux[self.aux], cx.x[self.s], cx.p[self.p]);
        let qs = valve::supply_flow(cdw, xv, x3, ps, cx.fluid.inv_rho);
        let head = ps - xv.sgn1() * x3;
        let one = V::splat(1.0);
        let slope = cdw * xv.abs() * 0.5 / (head.max(one) * cx.fluid.rho).sqrt();
        (qs, V::select_pos(head, slope, V::splat(0.0)))
    }
}

impl<const L: usize> Component<L> for Lpa {
    fn prepare(&self, cx: &Cx<L>, aux: &mut [V<L>]) {
        let u = self.cmd.at(cx).sat(cx.prm[self.k + U_MAX]);
        aux[self.aux] = if self.lag {
            cx.x[self.s + 1]
        } else {
            cx.prm[self.k + KV] * u
        };
        aux[self.aux + 1] = u;
    }
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let (qs, dq) = self.supply(cx);
        e.edge(self.p, self.t, qs, dq, V::splat(0.0));
    }
    fn forces(&self, cx: &Cx<L>, force: &mut [V<L>], dx: &mut [V<L>]) {
        let prm = |j: usize| cx.prm[self.k + j];
        let (x3, xv, v) = (cx.x[self.s], cx.aux[self.aux], cx.mv[self.rod]);
        let c4 = 4.0 * cx.fluid.beta_e / prm(VT);
        let ql = valve::load_flow(prm(CD) * prm(W), xv, x3, cx.p[self.p], cx.fluid.inv_rho);
        let z = V::splat(0.0);
        dx[self.s] = cylinder::pressure_rest(c4, prm(AP), prm(CTL), v, x3, z) + c4 * ql;
        if self.lag {
            dx[self.s + 1] = (prm(KV) * cx.aux[self.aux + 1] - xv) / prm(TAU);
        }
        force[self.rod] += prm(AP) * x3;
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        out[0] = self.supply(cx).0;
        out[1] = cx.x[self.s];
        out[2] = cx.aux[self.aux];
        out[3] = cx.aux[self.aux + 1];
    }
}
