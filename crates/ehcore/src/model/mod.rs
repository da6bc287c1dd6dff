//! The physical laws, each written once and generic over the lane type (`V<L>`; `V<1>` is one
//! run): valve orifice flows, the cylinder, the supply, and the pump circuit.

pub mod circuit;
pub mod cylinder;
pub mod supply;
pub mod valve;
