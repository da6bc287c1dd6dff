//! The load-pressure cylinder with a spring, a damper and a mass (see docs/model.md):
//!
//! ```text
//! m·ẍ = Ap·x3 − k·x1 − b·x2 − d
//! ẋ3  = 4βe/Vt·(−Ap·x2 − Ctl·x3 + QL − qd)
//! ```
//!
//! ẋ3 is returned as its part without the valve flow ([`pressure_rest`]) so a step can add the
//! flow's root last (`lanes::Slope`).

use crate::lanes::V;

/// ẋ2 = (Ap·x3 − k·x1 − b·x2 − d)/m, `inv_m` = 1/m.
#[inline(always)]
pub fn acceleration<const L: usize>(
    ap: V<L>,
    k: V<L>,
    b: V<L>,
    inv_m: V<L>,
    x: [V<L>; 3],
    d: V<L>,
) -> V<L> {
    let [x1, x2, x3] = x;
    (ap * x3 - k * x1 - b * x2 - d) * inv_m
}

/// ẋ3 without the valve flow, 4βe/Vt·(−Ap·x2 − Ctl·x3 − qd), `c4` = 4βe/Vt.
#[inline(always)]
pub fn pressure_rest<const L: usize>(
    c4: V<L>,
    ap: V<L>,
    ctl: V<L>,
    x2: V<L>,
    x3: V<L>,
    qd: V<L>,
) -> V<L> {
    c4 * (-ap * x2 - ctl * x3 - qd)
}

/// ẋ3 = 4βe/Vt·(−Ap·v − Ctl·x3 + QL) with the valve flow given (the law's own model of the
/// cylinder, as the pressure observer evaluates it), `c4` = 4βe/Vt.
#[inline(always)]
pub fn pressure_rate<const L: usize>(
    c4: V<L>,
    ap: V<L>,
    ctl: V<L>,
    v: V<L>,
    x3: V<L>,
    ql: V<L>,
) -> V<L> {
    c4 * (-ap * v - ctl * x3 + ql)
}

/// The two-chamber cylinder's pressure rates (docs/model.md):
///
/// ```text
/// pA' = βe/VA·( QA − aa·x2 − cil·(pA − pB) − cel·pA − qd)
/// pB' = βe/VB·(−QB + ab·x2 + cil·(pA − pB) − cel·pB + qd)
/// ```
///
/// qd, the lumped flow disturbance, passes from A to B (a cross-port flow), so that the
/// symmetric cylinder's pA − pB sees it as the load-pressure model's x3 does.
#[inline(always)]
pub fn chamber_rates<const L: usize>(
    beta: V<L>,
    vol: (V<L>, V<L>),
    q: (V<L>, V<L>),
    area: (V<L>, V<L>),
    x2: V<L>,
    p: (V<L>, V<L>),
    leak: (V<L>, V<L>),
    qd: V<L>,
) -> (V<L>, V<L>) {
    let ((va, vb), (qa, qb), (aa, ab), (pa, pb), (cil, cel)) = (vol, q, area, p, leak);
    let qi = cil * (pa - pb);
    (
        beta / va * (qa - aa * x2 - qi - cel * pa - qd),
        beta / vb * (-qb + ab * x2 + qi - cel * pb + qd),
    )
}
