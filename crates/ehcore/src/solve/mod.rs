//! Solvers: explicit stages ([`explicit`]), the L-stable SDIRK ([`sdirk`]) and the step-size
//! guidance that says which method and dt a loop can take ([`guidance`]).

pub mod explicit;
pub mod guidance;
pub mod sdirk;
