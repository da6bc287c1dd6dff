//! Many runs from one base configuration and per-run overrides: the servo ([`servo`], lanes
//! of `V<LANES>`) and the circuit ([`circuit`], one run per task), on the current rayon pool.

pub mod circuit;
pub mod network;
pub mod servo;

pub use servo::{
    batch_bytes, run_batch, run_batch_on, run_single, BatchError, BatchOut, Overrides, LANES,
};
