//! The physical laws, each written once and generic over the lane type (`V<L>`; `V<1>` is one
//! run): valve orifice flows and spool dynamics, the cylinder (load-pressure and two-chamber),
//! friction, end stops, the supply, and the pump circuit.

pub mod circuit;
pub mod cylinder;
pub mod friction;
pub mod node;
pub mod stops;
pub mod supply;
pub mod valve;
