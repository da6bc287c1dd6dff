//! The law interface: what a controller hands the plant at one evaluation. Every law
//! (backstepping with or without DOBs, PID, an open-loop table) fills a [`Ctl`]; the plant
//! reads only `u` (and, for backstepping's fused valve flow, `phi_g` and `head`).

use crate::lanes::V;

/// What the controller produced at one evaluation.
#[derive(Clone, Copy, Debug, Default)]
pub struct Ctl<const L: usize> {
    pub u: V<L>,
    pub v_hat: V<L>,
    pub d_hat: V<L>,
    pub d3_hat: V<L>,
    /// u = phi_g / √head for backstepping (`Law::control`); phi_g = u, head = 1 otherwise.
    pub phi_g: V<L>,
    pub head: V<L>,
}
