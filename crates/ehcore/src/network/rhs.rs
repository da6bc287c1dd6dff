//! The one right-hand side of a network, over lanes: node pressures (states, signals, the
//! algebraic solve), the components' passes, the volume nodes' C·p' = Σ q_in.

use super::components::AnyComp;
use super::{Component, Cx, Edges, Network, Role, GROUND, NODE_PRM, NONE};
use crate::lanes::V;
use crate::model::node::Bracketed;

/// Everything one evaluation writes, sized once per lane group (the step loop allocates nothing).
pub struct Work<const L: usize> {
    /// the lanes' rows (the fluid's values are read once, by [`Work::new`])
    pub prm: Vec<V<L>>,
    /// the fluid's values and products, fixed for a run
    pub(crate) fluid: super::FluidL<L>,
    pub p: Vec<V<L>>,
    pub mx: Vec<V<L>>,
    pub mv: Vec<V<L>>,
    pub force: Vec<V<L>>,
    pub aux: Vec<V<L>>,
    pub vol: Vec<V<L>>,
    pub compl: Vec<V<L>>,
    pub qin: Vec<V<L>>,
    /// the smallest chamber volume of the last evaluation
    pub vmin: V<L>,
    /// lanes that still run (a stopped lane takes no part in the solves)
    pub live: [bool; L],
    /// the algebraic pressures of the last evaluation (the next solve's start)
    alg_prev: Vec<V<L>>,
    /// the shared signals' last table rows
    hints: Vec<usize>,
    g: Vec<V<L>>,
    jac: Vec<V<L>>,
    /// coupled Newton, per lane: accepted p, trial p, step, matrix scratch
    acc: Vec<f64>,
    trial: Vec<f64>,
    delta: Vec<f64>,
    mat: Vec<f64>,
}

impl<const L: usize> Work<L> {
    pub fn new(net: &Network, rows: [&[f64]; L]) -> Self {
        let np = net.base.len();
        let prm = (0..np)
            .map(|j| V(core::array::from_fn(|l| rows[l][j])))
            .collect::<Vec<_>>();
        let nn = net.n_nodes();
        let na = net.alg.len();
        let z = |n: usize| vec![V::splat(0.0); n];
        let alg_prev = net.alg.iter().map(|&n| prm[NODE_PRM * n + 1]).collect();
        Self {
            fluid: net.fluid(&prm),
            prm,
            p: z(nn),
            mx: z(net.mech_names.len()),
            mv: z(net.mech_names.len()),
            force: z(net.mech_names.len()),
            aux: z(net.n_aux),
            vol: z(nn),
            compl: z(nn),
            qin: z(nn),
            vmin: V::splat(f64::INFINITY),
            live: [true; L],
            alg_prev,
            hints: vec![0; net.shared.len()],
            g: z(na),
            jac: z(na * na),
            acc: vec![0.0; na * L],
            trial: vec![0.0; na * L],
            delta: vec![0.0; na * L],
            mat: vec![0.0; na * (na + 1)],
        }
    }
}

/// Net outflow g and its Jacobian at the algebraic nodes.
struct Resid<'a, const L: usize> {
    idx: &'a [usize],
    g: &'a mut [V<L>],
    jac: &'a mut [V<L>],
    n: usize,
}

impl<const L: usize> Resid<'_, L> {
    #[inline(always)]
    fn alg(&self, node: usize) -> usize {
        if node == GROUND {
            NONE
        } else {
            self.idx[node]
        }
    }
}

impl<const L: usize> Edges<L> for Resid<'_, L> {
    #[inline(always)]
    fn edge(&mut self, from: usize, to: usize, q: V<L>, df: V<L>, dt: V<L>) {
        let (i, j) = (self.alg(from), self.alg(to));
        let n = self.n;
        if i != NONE {
            self.g[i] += q;
            self.jac[i * n + i] += df;
            if j != NONE {
                self.jac[i * n + j] += dt;
            }
        }
        if j != NONE {
            self.g[j] = self.g[j] - q;
            self.jac[j * n + j] = self.jac[j * n + j] - dt;
            if i != NONE {
                self.jac[j * n + i] = self.jac[j * n + i] - df;
            }
        }
    }
}

/// Σ q_in per node.
struct Inflow<'a, const L: usize>(&'a mut [V<L>]);

impl<const L: usize> Edges<L> for Inflow<'_, L> {
    #[inline(always)]
    fn edge(&mut self, from: usize, to: usize, q: V<L>, _df: V<L>, _dt: V<L>) {
        if from != GROUND {
            self.0[from] = self.0[from] - q;
        }
        if to != GROUND {
            self.0[to] += q;
        }
    }
}

/// Iterations of the coupled Newton before it stops where it is (each halves the residual at
/// least, or the step is below rounding: a few suffice).
const MAX_NEWTON: u32 = 100;

impl Network {
    /// dx = f(t, x) over the lanes; `w` then holds every pressure, body motion, flow input and
    /// the smallest chamber volume of this evaluation.
    #[inline(always)]
    pub fn eval<const L: usize>(
        &self,
        t: f64,
        left: bool,
        x: &[V<L>],
        dx: &mut [V<L>],
        w: &mut Work<L>,
    ) {
        for ((slot, sig), h) in self.shared.iter().zip(&mut w.hints) {
            w.prm[*slot] = V::splat(sig.at_hint(t, left, h));
        }
        let fluid = w.fluid;
        for (n, r) in self.roles.iter().enumerate() {
            match r {
                Role::State(s) => w.p[n] = x[*s],
                Role::Fixed(sig) => w.p[n] = V::splat(sig.at(t, left)),
                Role::Algebraic(j) => w.p[n] = w.alg_prev[*j],
                Role::Eliminated => {}
            }
        }
        for c in &self.comps {
            c.kinematics(&w.prm, x, &mut w.mx, &mut w.mv);
        }
        {
            let Work {
                prm,
                p,
                mx,
                mv,
                aux,
                ..
            } = &mut *w;
            for c in &self.comps {
                let cx = Cx {
                    t,
                    left,
                    x,
                    p,
                    mx,
                    mv,
                    aux: &[],
                    prm,
                    fluid,
                };
                c.prepare(&cx, aux);
            }
        }
        if let Some(c) = &self.closed {
            self.solve_closed(c, t, left, x, w, fluid);
        } else if self.alg.len() == 1 {
            self.solve_one(t, left, x, w, fluid);
        } else if !self.alg.is_empty() {
            self.solve_coupled(t, left, x, w, fluid);
        }
        let Work {
            prm,
            p,
            mx,
            mv,
            force,
            aux,
            vol,
            compl,
            qin,
            vmin,
            ..
        } = w;
        for &ci in &self.settle_comps {
            let cx = Cx {
                t,
                left,
                x,
                p,
                mx,
                mv,
                aux,
                prm,
                fluid,
            };
            if let Some((m, pm)) = self.comps[ci].settle(&cx) {
                p[m] = pm;
            }
        }
        let cx = Cx {
            t,
            left,
            x,
            p,
            mx,
            mv,
            aux,
            prm,
            fluid,
        };
        qin.iter_mut().for_each(|q| *q = V::splat(0.0));
        compl.iter_mut().for_each(|q| *q = V::splat(0.0));
        force.iter_mut().for_each(|q| *q = V::splat(0.0));
        for (n, v) in vol.iter_mut().enumerate() {
            *v = prm[NODE_PRM * n];
        }
        *vmin = V::splat(f64::INFINITY);
        let mut inflow = Inflow(qin);
        for c in &self.comps {
            c.flows(&cx, &mut inflow);
            c.capacity(&cx, vol, compl, vmin);
            c.forces(&cx, force, dx);
        }
        for c in &self.comps {
            c.mech(&cx, force, dx);
        }
        for &(n, s) in &self.volume_nodes {
            let cap = vol[n] / prm[NODE_PRM * n + 2] + compl[n];
            dx[s] = qin[n] / cap;
        }
    }

    /// [`super::Closed`]: the linear flows' sum and conductance at p = 0, then the branch's
    /// quadratic.
    #[inline(always)]
    fn solve_closed<const L: usize>(
        &self,
        c: &super::Closed,
        t: f64,
        left: bool,
        x: &[V<L>],
        w: &mut Work<L>,
        fluid: super::FluidL<L>,
    ) {
        w.p[c.node] = V::splat(0.0);
        w.g[0] = V::splat(0.0);
        w.jac[0] = V::splat(0.0);
        let Work {
            prm,
            p,
            mx,
            mv,
            aux,
            g,
            jac,
            alg_prev,
            ..
        } = &mut *w;
        let cx = Cx {
            t,
            left,
            x,
            p,
            mx,
            mv,
            aux,
            prm,
            fluid,
        };
        let mut r = Resid {
            idx: &self.alg_index,
            g,
            jac,
            n: 1,
        };
        for &ci in &c.linear {
            self.comps[ci].flows(&cx, &mut r);
        }
        let AnyComp::Branch(b) = &self.comps[c.branch] else {
            unreachable!("a closed form's branch is a branch")
        };
        let (pn, q, dq) = b.closed(&cx, c.node, -g[0], jac[0]);
        p[c.node] = pn;
        alg_prev[0] = pn;
        aux[b.aux] = q;
        aux[b.aux + 1] = dq;
    }

    /// The algebraic nodes' flow balances g and their dq/dp (n×n) at the pressures in `w.p`,
    /// from the components that touch them (g and jac zeroed first).
    #[inline(always)]
    fn residuals<const L: usize>(
        &self,
        t: f64,
        left: bool,
        x: &[V<L>],
        w: &mut Work<L>,
        fluid: super::FluidL<L>,
        n: usize,
    ) {
        let Work {
            prm,
            p,
            mx,
            mv,
            aux,
            g,
            jac,
            ..
        } = w;
        g[..n].iter_mut().for_each(|v| *v = V::splat(0.0));
        jac[..n * n].iter_mut().for_each(|v| *v = V::splat(0.0));
        let cx = Cx {
            t,
            left,
            x,
            p,
            mx,
            mv,
            aux,
            prm,
            fluid,
        };
        let mut r = Resid {
            idx: &self.alg_index,
            g,
            jac,
            n,
        };
        for &ci in &self.alg_comps {
            self.comps[ci].flows(&cx, &mut r);
        }
    }

    /// One algebraic node: each lane's own safeguarded Newton ([`Bracketed`]) from the last
    /// root, stepped together until every lane has converged.
    #[inline(always)]
    fn solve_one<const L: usize>(
        &self,
        t: f64,
        left: bool,
        x: &[V<L>],
        w: &mut Work<L>,
        fluid: super::FluidL<L>,
    ) {
        let node = self.alg[0];
        let start = w.alg_prev[0];
        let mut roots: [Bracketed; L] = core::array::from_fn(|l| {
            if w.live[l] {
                Bracketed::new(start.0[l])
            } else {
                Bracketed::idle(start.0[l])
            }
        });
        loop {
            if roots.iter().all(|r| r.done) {
                break;
            }
            w.p[node] = V(roots.map(|r| r.p));
            self.residuals(t, left, x, w, fluid, 1);
            for (l, root) in roots.iter_mut().enumerate() {
                if !root.done {
                    root.feed(w.g[0].0[l], w.jac[0].0[l]);
                }
            }
        }
        let p = V(roots.map(|r| r.p));
        w.p[node] = p;
        w.alg_prev[0] = p;
    }

    /// Several coupled algebraic nodes: Newton on the small system (the components' dq/dp),
    /// halving a step that does not lower the largest residual; each lane on its own, all
    /// stepped together until every lane has converged (a step below 4 ulp of p).
    fn solve_coupled<const L: usize>(
        &self,
        t: f64,
        left: bool,
        x: &[V<L>],
        w: &mut Work<L>,
        fluid: super::FluidL<L>,
    ) {
        let n = self.alg.len();
        let mut done: [bool; L] = core::array::from_fn(|l| !w.live[l]);
        let mut first = [true; L];
        let mut lam = [1.0f64; L];
        let mut norm = [f64::INFINITY; L];
        let mut it = [0u32; L];
        for l in 0..L {
            for i in 0..n {
                w.acc[l * n + i] = w.alg_prev[i].0[l];
                w.trial[l * n + i] = w.alg_prev[i].0[l];
            }
        }
        while !done.iter().all(|&d| d) {
            for (i, &node) in self.alg.iter().enumerate() {
                w.p[node] = V(core::array::from_fn(|l| w.trial[l * n + i]));
            }
            self.residuals(t, left, x, w, fluid, n);
            for l in 0..L {
                if done[l] {
                    continue;
                }
                let o = l * n;
                let gn = (0..n).map(|i| w.g[i].0[l].abs()).fold(0.0, f64::max);
                let accept = first[l] || gn <= norm[l] || lam[l] < 1e-12 || !gn.is_finite();
                if !accept {
                    lam[l] *= 0.5;
                    for i in 0..n {
                        w.trial[o + i] = w.acc[o + i] - lam[l] * w.delta[o + i];
                    }
                    continue;
                }
                // accept the trial
                let small = !first[l]
                    && (0..n).all(|i| {
                        let p = w.trial[o + i];
                        (lam[l] * w.delta[o + i]).abs() <= 4.0 * f64::EPSILON * p.abs() + 1e-300
                    });
                for i in 0..n {
                    w.acc[o + i] = w.trial[o + i];
                }
                norm[l] = gn;
                first[l] = false;
                it[l] += 1;
                if small || gn == 0.0 || it[l] >= MAX_NEWTON || !gn.is_finite() {
                    done[l] = true;
                    continue;
                }
                // solve J·Δ = g by elimination with partial pivoting
                let m = &mut w.mat;
                for i in 0..n {
                    for j in 0..n {
                        m[i * (n + 1) + j] = w.jac[i * n + j].0[l];
                    }
                    m[i * (n + 1) + n] = w.g[i].0[l];
                }
                let ok = gauss(m, n);
                for i in 0..n {
                    let d = if ok { m[i * (n + 1) + n] } else { f64::NAN };
                    w.delta[o + i] = d;
                    w.trial[o + i] = w.acc[o + i] - d;
                }
                if !ok {
                    for i in 0..n {
                        w.acc[o + i] = f64::NAN;
                    }
                    done[l] = true;
                }
                lam[l] = 1.0;
            }
        }
        for (i, &node) in self.alg.iter().enumerate() {
            let p = V(core::array::from_fn(|l| w.acc[l * n + i]));
            w.p[node] = p;
            w.alg_prev[i] = p;
        }
    }
}

/// Solves the n × (n + 1) augmented system in place (the solution in the last column);
/// false when it is singular.
fn gauss(m: &mut [f64], n: usize) -> bool {
    let w = n + 1;
    for c in 0..n {
        let piv = (c..n)
            .max_by(|&a, &b| m[a * w + c].abs().total_cmp(&m[b * w + c].abs()))
            .unwrap_or(c);
        if m[piv * w + c] == 0.0 || !m[piv * w + c].is_finite() {
            return false;
        }
        if piv != c {
            for j in 0..w {
                m.swap(piv * w + j, c * w + j);
            }
        }
        for r in c + 1..n {
            let f = m[r * w + c] / m[c * w + c];
            for j in c..w {
                m[r * w + j] -= f * m[c * w + j];
            }
        }
    }
    for c in (0..n).rev() {
        let mut s = m[c * w + n];
        for j in c + 1..n {
            s -= m[c * w + j] * m[j * w + n];
        }
        m[c * w + n] = s / m[c * w + c];
    }
    true
}
