//! Levant's robust exact differentiator (first and second order, recursive form).

use crate::lanes::V;

/// First order's gains (λ1, λ0) on √L·|e|^½ and L·sgn e (Levant 2003, the paper's choice).
pub const ORDER1_GAINS: [f64; 2] = [1.5, 1.1];
/// Second order's gains (λ2, λ1, λ0) on L^⅓·|e|^⅔, L^½·|·|^½ and L·sgn (Levant 2003).
pub const ORDER2_GAINS: [f64; 3] = [2.0, 1.5, 1.1];

/// First order: returns (ż0, ż1); v̂ = z1. `l` bounds |ÿ|, `sqrt_l` = √l.
#[inline(always)]
pub fn order1<const L: usize>(z0: V<L>, z1: V<L>, y: V<L>, l: V<L>, sqrt_l: V<L>) -> (V<L>, V<L>) {
    let e = z0 - y;
    let [l1, l0] = ORDER1_GAINS;
    let dz0 = -l1 * sqrt_l * e.ssqrt() + z1;
    let dz1 = -l0 * l * e.sgn0();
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
    let [l2, l1, l0] = ORDER2_GAINS;
    let v0 = -l2 * cbrt_l * e23 + z[1];
    let v1 = -l1 * sqrt_l * (z[1] - v0).ssqrt() + z[2];
    let dz2 = -l0 * l * (z[2] - v1).sgn0();
    (v0, v1, dz2)
}
