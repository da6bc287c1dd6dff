//! `cylinder` (A, B, rod): two chambers (volumes va0 + aa·x and vb0 − ab·x join nodes A and
//! B), internal leakage cil·(pA − pB), external cel·p from each chamber, end stops
//! (`model::stops`), and the force aa·pA − ab·pB on the body at `rod`.

use super::{link_if, Def, Info, Inst, G};
use crate::lanes::V;
use crate::model::stops;
use crate::network::{Component, Cx, Edges};

pub const DEF: Def = Def {
    name: "cylinder",
    hports: &["A", "B"],
    mports: &["rod"],
    num: &[
        "aa",
        "ab",
        "va0",
        "vb0",
        "cil",
        "cel",
        "x_min",
        "x_max",
        "stop_k",
        "stop_b",
        "stop_delta",
    ],
    sig: &[],
    make,
};

const AA: usize = 0;
const AB: usize = 1;
const VA0: usize = 2;
const VB0: usize = 3;
const CIL: usize = 4;
const CEL: usize = 5;
const X_MIN: usize = 6;
const X_MAX: usize = 7;
const STOP_K: usize = 8;
const STOP_B: usize = 9;
const STOP_DELTA: usize = 10;

pub(crate) struct Cylinder {
    a: usize,
    b: usize,
    rod: usize,
    k: usize,
    stops: bool,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let (a, b, rod) = (i.h[0], i.h[1], i.m[0]);
    // the chambers must keep a volume over the stroke the stops allow
    let (lo, hi) = (i.v(X_MIN), i.v(X_MAX));
    if lo.is_finite() && i.v(VA0) + i.v(AA) * lo <= 0.0 {
        return Err(format!(
            "network.{}: chamber A is empty at x_min = {lo} (va0 + aa·x_min = {} m³): raise va0 or x_min",
            i.name,
            i.v(VA0) + i.v(AA) * lo
        ));
    }
    if hi.is_finite() && i.v(VB0) - i.v(AB) * hi <= 0.0 {
        return Err(format!(
            "network.{}: chamber B is empty at x_max = {hi} (vb0 − ab·x_max = {} m³): raise vb0 or lower x_max",
            i.name,
            i.v(VB0) - i.v(AB) * hi
        ));
    }
    let mut links = link_if(i.v(CIL) > 0.0, a, b);
    links.extend(link_if(i.v(CEL) > 0.0, a, G));
    links.extend(link_if(i.v(CEL) > 0.0, b, G));
    let info = Info {
        cap_nodes: vec![a, b],
        flow_nodes: vec![a, b],
        links,
        ..Info::default()
    };
    let c = Cylinder {
        a,
        b,
        rod,
        k: i.p(0),
        stops: lo.is_finite() || hi.is_finite(),
    };
    Ok((c.into(), info))
}

impl<const L: usize> Component<L> for Cylinder {
    fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
        let prm = |j: usize| cx.prm[self.k + j];
        let (pa, pb) = (cx.p[self.a], cx.p[self.b]);
        let v = cx.mv[self.rod];
        let (cil, cel, z) = (prm(CIL), prm(CEL), V::splat(0.0));
        e.edge(self.a, self.b, cil * (pa - pb), cil, -cil);
        e.edge(self.a, G, cel * pa, cel, z);
        e.edge(self.b, G, cel * pb, cel, z);
        // the chambers' volume change driven by the piston: dVA/dt = aa·v, dVB/dt = −ab·v
        e.edge(self.a, G, prm(AA) * v, z, z);
        e.edge(self.b, G, -(prm(AB) * v), z, z);
    }
    fn capacity(&self, cx: &Cx<L>, vol: &mut [V<L>], _c: &mut [V<L>], vmin: &mut V<L>) {
        let prm = |j: usize| cx.prm[self.k + j];
        let x = cx.mx[self.rod];
        let va = prm(VA0) + prm(AA) * x;
        let vb = prm(VB0) - prm(AB) * x;
        vol[self.a] += va;
        vol[self.b] += vb;
        *vmin = vmin.min(va).min(vb);
    }
    fn forces(&self, cx: &Cx<L>, force: &mut [V<L>], _dx: &mut [V<L>]) {
        let prm = |j: usize| cx.prm[self.k + j];
        let mut f = prm(AA) * cx.p[self.a] - prm(AB) * cx.p[self.b];
        if self.stops {
            let (x, v) = (cx.mx[self.rod], cx.mv[self.rod]);
            let inv_delta = 1.0 / prm(STOP_DELTA);
            f += stops::force(
                x,
                v,
                prm(X_MIN),
                prm(X_MAX),
                prm(STOP_K),
                prm(STOP_B),
                inv_delta,
            );
        }
        force[self.rod] += f;
    }
}
