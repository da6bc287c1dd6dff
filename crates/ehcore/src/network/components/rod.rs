//! `rod` (a, b): a rigid rod of mass m and inertia i about its centre, length l, under gravity
//! g, states z, ż, θ, θ̇; port a sits at z − θ·l/2, b at z + θ·l/2 (both translational nodes it
//! moves itself): m·z'' = Fa + Fb − g·m, i·θ'' = (l/2)·(Fb − Fa).

use super::{Def, Info, Inst};
use crate::lanes::V;
use crate::network::{Component, Cx};

pub const DEF: Def = Def {
    name: "rod",
    hports: &[],
    mports: &["a", "b"],
    num: &["m", "i", "l", "g"],
    sig: &[],
    make,
};

pub(crate) struct Rod {
    a: usize,
    b: usize,
    k: usize,
    s: usize,
}

fn make(i: &mut Inst) -> Result<(super::AnyComp, Info), String> {
    let (a, b) = (i.m[0], i.m[1]);
    if a == b {
        return Err(format!(
            "network.{}: ports a and b join the same mechanical node",
            i.name
        ));
    }
    let s = i.state(i.signal_name("z"));
    for f in ["z_dot", "theta", "theta_dot"] {
        i.state(i.signal_name(f));
    }
    let info = Info {
        owns: vec![a, b],
        signals: ["z", "z_dot", "theta", "theta_dot"]
            .iter()
            .map(|f| i.signal_name(f))
            .collect(),
        ..Info::default()
    };
    Ok((Rod { a, b, k: i.p(0), s }.into(), info))
}

impl<const L: usize> Component<L> for Rod {
    fn kinematics(&self, prm: &[V<L>], x: &[V<L>], mx: &mut [V<L>], mv: &mut [V<L>]) {
        let h = 0.5 * prm[self.k + 2];
        let [z, zd, th, thd] = [x[self.s], x[self.s + 1], x[self.s + 2], x[self.s + 3]];
        mx[self.a] = z - th * h;
        mx[self.b] = z + th * h;
        mv[self.a] = zd - thd * h;
        mv[self.b] = zd + thd * h;
    }
    fn mech(&self, cx: &Cx<L>, force: &[V<L>], dx: &mut [V<L>]) {
        let prm = |j: usize| cx.prm[self.k + j];
        let (m, i, h, g) = (prm(0), prm(1), 0.5 * prm(2), prm(3));
        let (fa, fb) = (force[self.a], force[self.b]);
        dx[self.s] = cx.x[self.s + 1];
        dx[self.s + 1] = (fa + fb - g * m) / m;
        dx[self.s + 2] = cx.x[self.s + 3];
        dx[self.s + 3] = h * (fb - fa) / i;
    }
    fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
        for j in 0..4 {
            out[j] = cx.x[self.s + j];
        }
    }
}
