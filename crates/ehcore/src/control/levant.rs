//! Levant's robust exact differentiator (first and second order, recursive form).

use crate::lanes::V;

/// First order: returns (ż0, ż1); v̂ = z1. `l` bounds |ÿ|, `sqrt_l` = √l.
#[inline(always)]
pub fn order1<const L: usize>(z0: V<L>, z1: V<L>, y: V<L>, l: V<L>, sqrt_l: V<L>) -> (V<L>, V<L>) {
    let e = z0 - y;
    let dz0 = -1.5 * sqrt_l * e.ssqrt() + z1;
    let dz1 = -1.1 * l * e.sgn0();
    (dz0, dz1)
}

/// Second order: returns (ż0, ż1, ż2); v̂ = z1. `l` bounds the jerk; `sqrt_l`, `cbrt_l` its roots.
#[inline(always)]
pub fn order2<const L: usize>(
    z: [V<L>; 3],
    y: V<L>,
    l: V<L>,
    sqrt_l: V<L>,
    cbrt_l: V<L>,
) -> (V<L>, V<L>, V<L>) {
    let e = z[0] - y;
    // |e|^(2/3)·sgn(e) = sgn(e)·cbrt(e²)
    let e23 = e.sgn0() * (e * e).map(f64::cbrt);
    let v0 = -2.0 * cbrt_l * e23 + z[1];
    let v1 = -1.5 * sqrt_l * (z[1] - v0).ssqrt() + z[2];
    let dz2 = -1.1 * l * (z[2] - v1).sgn0();
    (v0, v1, dz2)
}
