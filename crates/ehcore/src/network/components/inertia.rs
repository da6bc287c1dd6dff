//! `inertia` (shaft): a rotating body on a rotational node, states θ and ω:
//! j·ω' = Στ + torque(t) − b·ω − Fs(ω), Fs the smoothed Stribeck term (`model::friction`) in
//! N·m and rad/s.
use super::{Def, Info, Inst, Sig};
use crate::lanes::V;
use crate::model::friction;
use crate::network::{Component, Cx};

pub const DEF: Def = Def {
    name: "inertia",
    hports: &[],
    mports: &["shaft"],
    num: &["j", "b", "fc", "fs", "vs", "v_eps", "theta0", "omega0"],
    sig: &["torque"],
    make,
};

const J: usize = 0;
const B: usize = 1;
const FC: usize = 2;
const FS: usize = 3;
const VS: usize = 4;
const V_EPS: usize = 5;
const THETA0: usize = 6;
const OMEGA0: usize = 7;

pub(crate) struct Inertia {
    shaft: usize,
    k: usize,
    s: usize,
    torque: Sig,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let shaft = i.m[0];
    let s = i.state(format!("theta@{}", i.name));
    i.state(format!("omega@{}", i.name));
    let info = Info {
        owns: vec![shaft],
        ..Info::default()
    };
    let c = Inertia {
        shaft,
        k: i.p(0),
        s,
        torque: i.sig(0),
    };
    Ok((c.into(), info))
}

impl<const L: usize> Component<L> for Inertia {
    fn init(&self, prm: &[V<L>], x: &mut [V<L>]) {
        x[self.s] = prm[self.k + THETA0];
        x[self.s + 1] = prm[self.k + OMEGA0];
    }
    fn kinematics(&self, _prm: &[V<L>], x: &[V<L>], mx: &mut [V<L>], mv: &mut [V<L>]) {
        mx[self.shaft] = x[self.s];
        mv[self.shaft] = x[self.s + 1];
    }
    fn mech(&self, cx: &Cx<L>, force: &[V<L>], dx: &mut [V<L>]) {
        let prm = |j: usize| cx.prm[self.k + j];
        let w = cx.x[self.s + 1];
        let mut tq = force[self.shaft] + self.torque.at(cx) - prm(B) * w;
        let (fc, fs) = (prm(FC), prm(FS));
        if fc.0.iter().chain(fs.0.iter()).any(|&c| c != 0.0) {
            tq = tq - friction::stribeck(w, fc, fs, 1.0 / prm(VS), 1.0 / prm(V_EPS));
        }
        dx[self.s] = w;
        dx[self.s + 1] = tq / prm(J);
    }
}
