//! The supply: a constant pressure Ps, or a pump with laminar leakage C2 feeding the valve
//! (see docs/model.md). Without a supply volume the pump pressure is algebraic.

use crate::config::Plant;
use crate::lanes::V;

/// Supply pressure p1 solving C2·p1 + Qs(p1) = Q exactly (no supply volume).
/// With s = p1 − σ·x3 and c = Cd·w·|xv|/√ρ: C2·s + c·√s = Q − C2·σ·x3, a quadratic in √s.
#[inline(always)]
pub fn supply_pressure<const L: usize>(
    p: &Plant<V<L>>,
    c2: V<L>,
    q: V<L>,
    xv: V<L>,
    x3: V<L>,
) -> V<L> {
    let sig = xv.sgn1();
    let c = p.cd * p.w * xv.abs() / p.rho.sqrt();
    let k = q - c2 * sig * x3;
    let kp = k.max(V::splat(0.0));
    let rs = 2.0 * kp / (c + (c * c + 4.0 * c2 * kp).sqrt());
    let on = rs * rs + sig * x3;
    V::select_pos(k, on, q / c2)
}

/// The supply volume's pressure rate ṗ1 = β/Vs·(Q − C2·p1 − Qs), `vs_ratio` = β/Vs.
#[inline(always)]
pub fn pressure_rate<const L: usize>(
    vs_ratio: V<L>,
    q_pump: V<L>,
    c2: V<L>,
    p1: V<L>,
    qs: V<L>,
) -> V<L> {
    vs_ratio * (q_pump - c2 * p1 - qs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::valve;

    #[test]
    fn supply_pressure_solves_the_loop() {
        let p = Plant::gather([&Plant::default()]);
        let c2 = V([8e-11]);
        let q = V([1e-3]);
        for (xv, x3) in [
            (1e-5, 2e6),
            (-1e-5, -3e6),
            (0.0, 1e6),
            (1e-4, 0.0),
            (1e-5, 2e7),
        ] {
            let (xv, x3) = (V([xv]), V([x3]));
            let p1 = supply_pressure(&p, c2, q, xv, x3);
            let qs = valve::supply_flow(p.cd * p.w, xv, x3, p1, 1.0 / p.rho);
            let res = c2 * p1 + qs - q;
            assert!(res.0[0].abs() < 1e-15, "residual {res:?}");
        }
    }
}
