//! Disturbance observers (docs/model.md), built on auxiliary states so no derivative is measured.

use crate::lanes::V;

/// DOB 1 on the force balance m·ẍ = Ap·x3 − k·x1 − b·v − d. Returns (d̂, ṗ).
/// With v = x2 the error obeys d̃' = −l0·d̃ + ḋ.
#[inline(always)]
pub fn force<const L: usize>(
    p: V<L>,
    l0: V<L>,
    m: V<L>,
    k: V<L>,
    b: V<L>,
    ap: V<L>,
    x1: V<L>,
    v: V<L>,
    x3: V<L>,
) -> (V<L>, V<L>) {
    let lmv = l0 * m * v;
    let d_hat = p - lmv;
    let dp = l0 * (ap * x3 - k * x1 - b * v - p + lmv);
    (d_hat, dp)
}

/// DOB 2 on the pressure equation x3' = f3 + D3. Returns (D̂3, ṙ); l3 = 0 leaves D̂3 = r = 0.
#[inline(always)]
pub fn pressure<const L: usize>(r: V<L>, l3: V<L>, x3: V<L>, f3: V<L>) -> (V<L>, V<L>) {
    let d3_hat = r + l3 * x3;
    let dr = -l3 * (f3 + r + l3 * x3);
    (d3_hat, dr)
}
