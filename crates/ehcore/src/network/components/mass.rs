//! `mass` (body): a body on a translational node, states x and v:
//! m·v' = ΣF + force(t) − b·v − k·x − Fs(v), Fs the smoothed Stribeck term (`model::friction`).

use super::{Def, Info, Inst, Sig};
use crate::lanes::V;
use crate::model::friction;
use crate::network::{Component, Cx};

pub const DEF: Def = Def {
    name: "mass",
    hports: &[],
    mports: &["body"],
    num: &["m", "b", "k", "fc", "fs", "vs", "v_eps", "x0", "v0"],
    sig: &["force"],
    make,
};

const M: usize = 0;
const B: usize = 1;
const K: usize = 2;
const FC: usize = 3;
const FS: usize = 4;
const VS: usize = 5;
const V_EPS: usize = 6;
const X0: usize = 7;
const V0: usize = 8;

pub(crate) struct Mass {
    body: usize,
    k: usize,
    s: usize,
    force: Sig,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let body = i.m[0];
    let s = i.state(format!("{}.x", i.name));
    i.state(format!("{}.v", i.name));
    let info = Info {
        owns: vec![body],
        ..Info::default()
    };
    let c = Mass {
        body,
        k: i.p(0),
        s,
        force: i.sig(0),
    };
    Ok((c.into(), info))
}

impl<const L: usize> Component<L> for Mass {
    fn init(&self, prm: &[V<L>], x: &mut [V<L>]) {
        x[self.s] = prm[self.k + X0];
        x[self.s + 1] = prm[self.k + V0];
    }
    fn kinematics(&self, _prm: &[V<L>], x: &[V<L>], mx: &mut [V<L>], mv: &mut [V<L>]) {
        mx[self.body] = x[self.s];
        mv[self.body] = x[self.s + 1];
    }
    fn mech(&self, cx: &Cx<L>, force: &[V<L>], dx: &mut [V<L>]) {
        let prm = |j: usize| cx.prm[self.k + j];
        let (x, v) = (cx.x[self.s], cx.x[self.s + 1]);
        let mut f = force[self.body] + self.force.at(cx) - prm(B) * v - prm(K) * x;
        let (fc, fs) = (prm(FC), prm(FS));
        if fc.0.iter().chain(fs.0.iter()).any(|&c| c != 0.0) {
            f = f - friction::stribeck(v, fc, fs, 1.0 / prm(VS), 1.0 / prm(V_EPS));
        }
        dx[self.s] = v;
        dx[self.s + 1] = f / prm(M);
    }
}
