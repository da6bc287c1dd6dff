//! Solvers: explicit stages ([`explicit`]), the L-stable SDIRK ([`sdirk`]) and the step-size
//! guidance that says which method and dt a loop can take ([`guidance`]); the servo loop's
//! linearisation for the user's linear analysis ([`linear`]).

pub mod explicit;
pub mod guidance;
pub mod jacobian;
pub mod linear;
pub mod sdirk;
