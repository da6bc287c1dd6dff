//! ehcore: electro-hydraulic servo and pump-circuit models, observers, controllers,
//! fixed-step integrators and the batch runner. Pure Rust; the Python bindings live apart.

pub mod backstepping;
pub mod batch;
pub mod circuit;
pub mod circuit_batch;
pub mod closed_loop;
pub mod config;
pub mod dob;
pub mod implicit;
pub mod lanes;
pub mod levant;
pub mod linear;
pub mod metrics;
pub mod rng;
pub mod servo;
pub mod signals;
pub mod stiffness;
pub mod table;

pub use config::ServoConfig;
