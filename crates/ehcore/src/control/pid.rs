//! PID on the position error with a filtered derivative and back-calculation anti-windup
//! (see docs/model.md):
//!
//! ```text
//! u   = kp·e + ki·I + kd·D',   D' = (e − D)/tf
//! İ   = e + (sat(u) − u)·kaw/ki,   Ḋ = D'
//! ```

use crate::lanes::V;

/// The PID's gains as the step loop holds them (1/tf and kaw/ki derived once).
#[derive(Clone, Copy, Debug)]
pub struct Pid<const L: usize> {
    pub kp: V<L>,
    pub ki: V<L>,
    pub kd: V<L>,
    pub inv_tf: V<L>,
    /// kaw/ki (0 without an integral term)
    pub aw: V<L>,
}

impl<const L: usize> Pid<L> {
    /// (u, İ, Ḋ) for the error e, the integral state I and the filter state D.
    #[inline(always)]
    pub fn control(&self, e: V<L>, i: V<L>, d: V<L>, u_max: V<L>) -> (V<L>, V<L>, V<L>) {
        let deriv = (e - d) * self.inv_tf;
        let u = self.kp * e + self.ki * i + self.kd * deriv;
        (u, e + (u.sat(u_max) - u) * self.aw, deriv)
    }
}
