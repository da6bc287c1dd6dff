//! Building blocks shared by both models: tables, seeded noise, exogenous signals.

pub mod rng;
pub mod signals;
pub mod table;
