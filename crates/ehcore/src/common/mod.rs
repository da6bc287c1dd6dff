//! Building blocks shared by both models: tables, seeded noise, exogenous signals.

pub mod rng;
pub mod signals;
pub mod table;

/// The step loops poll the cancel flag when `i & CANCEL_POLL_MASK == 0` (every 4096 steps: an
/// atomic load per step would cost more than it saves).
pub const CANCEL_POLL_MASK: usize = 4095;
