//! Smoothed Stribeck friction (docs/model.md), the part beyond the viscous b·v:
//!
//! ```text
//! Ff(v) = b·v + (fc + (fs − fc)·exp(−(v/vs)²))·tanh(v/v_eps)
//! ```
//!
//! tanh replaces the sign so the force is smooth at v = 0; its slope fs/v_eps at rest is what
//! makes the loop stiff (the step-size guidance counts it).

use crate::lanes::V;

// exp and tanh are the lanes' own (crate::lanes::math): branch-free, so a batch vectorises

/// (fc + (fs − fc)·exp(−(v/vs)²))·tanh(v/v_eps), `inv_vs` = 1/vs, `inv_veps` = 1/v_eps.
#[inline(always)]
pub fn stribeck<const L: usize>(v: V<L>, fc: V<L>, fs: V<L>, inv_vs: V<L>, inv_veps: V<L>) -> V<L> {
    let r = v * inv_vs;
    (fc + (fs - fc) * (-(r * r)).exp()) * (v * inv_veps).tanh()
}
