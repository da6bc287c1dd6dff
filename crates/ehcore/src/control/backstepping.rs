//! The backstepping law (docs/model.md) (corrected from the paper, §3.3).

use crate::config::{Gains, Model};
use crate::lanes::V;

/// Reference yd and its first three derivatives.
#[derive(Clone, Copy, Debug, Default)]
pub struct Refs<const L: usize> {
    pub yd: V<L>,
    pub yd1: V<L>,
    pub yd2: V<L>,
    pub yd3: V<L>,
}

/// Constants of the law, computed once per run from the controller's model and gains.
#[derive(Clone, Copy, Debug)]
pub struct Law<const L: usize> {
    k1: V<L>,
    k3: V<L>,
    /// k − m(k1k2+1), b − m(k1+k2): α2 is linear in x1 and v with these.
    c1: V<L>,
    c2: V<L>,
    m_k12: V<L>,
    m_k1k2: V<L>,
    m: V<L>,
    k: V<L>,
    b: V<L>,
    ap: V<L>,
    inv_m: V<L>,
    inv_ap: V<L>,
    c4ap: V<L>,
    c4ctl: V<L>,
    ap_over_m: V<L>,
    /// 1 / (4βe·Cd·w·kv/(Vt·√ρ))
    inv_gain: V<L>,
    eps: V<L>,
    /// φ is linear in (x1, v, x3, d̂) and the reference: φ = a·(x1, v, x3, d̂) + r·(yd..yd‴) − D̂3.
    /// Summed as a short tree instead of the nested form, the law's critical path is a quarter
    /// as long; `phi_nested` keeps the documented form for the tests.
    a: [V<L>; 4],
    r: [V<L>; 4],
}

impl<const L: usize> Law<L> {
    pub fn new(m: &Model<V<L>>, g: &Gains<V<L>>) -> Self {
        let c4 = 4.0 * m.beta_e / m.vt;
        let k12 = g.k1 + g.k2;
        let k1k2 = g.k1 * g.k2 + 1.0;
        Self {
            k1: g.k1,
            k3: g.k3,
            c1: m.k - m.m * k1k2,
            c2: m.b - m.m * k12,
            m_k12: m.m * k12,
            m_k1k2: m.m * k1k2,
            m: m.m,
            k: m.k,
            b: m.b,
            ap: m.ap,
            inv_m: 1.0 / m.m,
            inv_ap: 1.0 / m.ap,
            c4ap: c4 * m.ap,
            c4ctl: c4 * m.ctl,
            ap_over_m: m.ap / m.m,
            inv_gain: 1.0 / (c4 * m.cd * m.w * m.kv / m.rho.sqrt()),
            eps: g.eps,
            a: [V::splat(0.0); 4],
            r: [V::splat(0.0); 4],
        }
        .with_linear_form()
    }

    fn with_linear_form(mut self) -> Self {
        let (m, k, b, k1, k3) = (self.m, self.k, self.b, self.k1, self.k3);
        let (c1, c2) = (self.c1, self.c2);
        let inv_ap = self.inv_ap;
        let apm = self.ap_over_m;
        let c2m = c2 * self.inv_m;
        self.a = [
            (k3 * c1 - c2m * k) * inv_ap - apm * k1,
            self.c4ap + (c1 - c2m * b + k3 * c2) * inv_ap - apm,
            self.c4ctl + c2m - k3,
            (k3 - c2m) * inv_ap,
        ];
        self.r = [
            k3 * self.m_k1k2 * inv_ap + apm * k1,
            (self.m_k1k2 + k3 * self.m_k12) * inv_ap + apm,
            (self.m_k12 + k3 * m) * inv_ap,
            m * inv_ap,
        ];
        self
    }

    /// The reference's share of φ (known before the states of the stage are).
    #[inline(always)]
    pub fn phi_ref(&self, r: &Refs<L>) -> V<L> {
        (self.r[0] * r.yd + self.r[1] * r.yd1) + (self.r[2] * r.yd2 + self.r[3] * r.yd3)
    }

    /// Virtual control α2: the load pressure that makes z2 decay.
    #[inline(always)]
    pub fn alpha2(&self, r: &Refs<L>, x1: V<L>, v: V<L>, d_hat: V<L>) -> V<L> {
        (self.c1 * x1
            + self.c2 * v
            + d_hat
            + self.m * r.yd2
            + self.m_k12 * r.yd1
            + self.m_k1k2 * r.yd)
            * self.inv_ap
    }

    /// The control u = φ/g / √head as its two factors: φ/g and the law's head Ps − sgn(φ)·x3,
    /// floored at eps·Ps (`ps` is the supply pressure the controller assumes). The plant folds
    /// the head into its own valve root, which takes a division and a root off the loop's
    /// critical path (see `closed_loop`).
    #[inline(always)]
    pub fn control(
        &self,
        r: &Refs<L>,
        x1: V<L>,
        v: V<L>,
        x3: V<L>,
        d_hat: V<L>,
        d3_hat: V<L>,
        ps: V<L>,
    ) -> (V<L>, V<L>) {
        let phi_g = self.phi(r, x1, v, x3, d_hat, d3_hat) * self.inv_gain;
        // the sign of φ/g is the sign of φ (an underflow to ∓0 gives u = ∓0 either way)
        (phi_g, (ps - phi_g.sgn1() * x3).max(self.eps * ps))
    }

    /// One run's heads for both signs of φ, [Ps − x3, Ps + x3] floored as in `control`, for
    /// starting the roots before φ is known.
    #[inline(always)]
    pub fn heads(&self, x3: f64, ps: f64) -> V<2> {
        V([ps - x3, ps + x3]).max(V::splat(self.eps.0[0] * ps))
    }

    #[inline(always)]
    fn phi(&self, r: &Refs<L>, x1: V<L>, v: V<L>, x3: V<L>, d_hat: V<L>, d3_hat: V<L>) -> V<L> {
        let a = &self.a;
        ((a[0] * x1 + a[1] * v) + (a[2] * x3 - d3_hat)) + (self.phi_ref(r) + a[3] * d_hat)
    }

    /// φ in the nested form (docs/model.md) (z1, z2, α2, z3, α̇2), for checking the linear form.
    #[inline(always)]
    pub fn phi_nested(
        &self,
        r: &Refs<L>,
        x1: V<L>,
        v: V<L>,
        x3: V<L>,
        d_hat: V<L>,
        d3_hat: V<L>,
    ) -> V<L> {
        let z1 = x1 - r.yd;
        let z2 = v - r.yd1 + self.k1 * z1;
        let z3 = x3 - self.alpha2(r, x1, v, d_hat);
        // ẋ2 from the model with d̂ (never differentiate the observer output)
        let x2dot = (self.ap * x3 - self.k * x1 - self.b * v - d_hat) * self.inv_m;
        let a2dot = (self.c1 * v
            + self.c2 * x2dot
            + self.m * r.yd3
            + self.m_k12 * r.yd2
            + self.m_k1k2 * r.yd1)
            * self.inv_ap;
        self.c4ap * v + self.c4ctl * x3 + a2dot - self.k3 * z3 - self.ap_over_m * z2 - d3_hat
    }

    /// z2 and z3 of the error coordinates, from any (x1, v, x3) and d̂.
    #[inline(always)]
    pub fn errors(
        &self,
        r: &Refs<L>,
        x1: V<L>,
        v: V<L>,
        x3: V<L>,
        d_hat: V<L>,
    ) -> (V<L>, V<L>, V<L>) {
        let z1 = x1 - r.yd;
        let z2 = v - r.yd1 + self.k1 * z1;
        (z1, z2, x3 - self.alpha2(r, x1, v, d_hat))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::common::rng::Rng;

    #[test]
    fn linear_form_equals_the_nested_law() {
        let mut rng = Rng::new(1, 2);
        let mut u = |lo: f64, hi: f64| lo + (hi - lo) * rng.uniform();
        for _ in 0..2000 {
            let m = Model {
                m: u(2.0, 40.0),
                beta_e: u(5e8, 3e9),
                b: u(0.0, 3000.0),
                k: u(0.0, 1e4),
                ..Model::default()
            };
            let g = Gains {
                k1: u(10.0, 1000.0),
                k2: u(10.0, 3000.0),
                k3: u(1.0, 500.0),
                ..Gains::default()
            };
            let law = Law::<1>::new(&Model::gather([&m]), &Gains::gather([&g]));
            let r = Refs {
                yd: V([u(-0.02, 0.02)]),
                yd1: V([u(-0.1, 0.1)]),
                yd2: V([u(-1.0, 1.0)]),
                yd3: V([u(-5.0, 5.0)]),
            };
            let (x1, v, x3) = (V([u(-0.03, 0.03)]), V([u(-0.1, 0.1)]), V([u(-1e7, 1e7)]));
            let (dh, d3) = (V([u(-500.0, 500.0)]), V([u(-1e9, 1e9)]));
            let a = law.phi(&r, x1, v, x3, dh, d3).0[0];
            let b = law.phi_nested(&r, x1, v, x3, dh, d3).0[0];
            // both forms sum terms of size |c4·Ap·v| and more: compare at that scale
            let scale = (law.c4ap.0[0] * v.0[0]).abs()
                + (law.c4ctl.0[0] * x3.0[0]).abs()
                + d3.0[0].abs()
                + 1e3 * x3.0[0].abs()
                + 1.0;
            assert!((a - b).abs() <= 1e-12 * scale, "{a} vs {b}");
        }
    }
}
