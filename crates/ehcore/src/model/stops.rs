//! End stops: a spring-damper contact whose damping is phased in over the depth `stop_delta`
//! (as Simscape's hard stop does), so the force is continuous at first contact
//! (docs/model.md). Past x_max, δ = x1 − x_max > 0:
//! F = −max(0, k·δ + b·min(1, δ/Δ)·x2); past x_min, δ = x_min − x1 > 0:
//! F = +max(0, k·δ − b·min(1, δ/Δ)·x2); 0 in between. The max(0, ·) keeps the stop from
//! pulling the piston back in.

use crate::lanes::V;

/// The stop force on the piston [N]; infinite limits give 0. `inv_delta` = 1/stop_delta.
#[inline(always)]
pub fn force<const L: usize>(
    x1: V<L>,
    x2: V<L>,
    x_min: V<L>,
    x_max: V<L>,
    k: V<L>,
    b: V<L>,
    inv_delta: V<L>,
) -> V<L> {
    let (zero, one) = (V::splat(0.0), V::splat(1.0));
    let dh = (x1 - x_max).max(zero);
    let dl = (x_min - x1).max(zero);
    let fh = (k * dh + b * (dh * inv_delta).min(one) * x2).max(zero);
    let fl = (k * dl - b * (dl * inv_delta).min(one) * x2).max(zero);
    fl - fh
}
