//! ehcore: electro-hydraulic servo and pump-circuit models, observers, controllers,
//! fixed-step integrators and the batch runner. Pure Rust; the Python bindings live apart.
//!
//! Layout (each concept in one place):
//!
//! - [`model`]: the physical laws: valve orifice flows, cylinder, supply / pump, the circuit;
//! - [`control`]: the law interface and the laws and estimators (backstepping, DOB, Levant, PID);
//! - [`solve`]: stepping methods (explicit, SDIRK) and step-size guidance;
//! - [`closed_loop`]: the servo loop: state layout, right-hand side, stepping, compiled variants;
//! - [`batch`]: many runs from one base configuration (servo and circuit);
//! - [`common`]: tables, seeded noise, reference and disturbance signals;
//! - [`lanes`]: `V<L>`, L runs in lock-step; [`cpu`]: which compiled loop this CPU runs;
//! - [`config`], [`metrics`], [`status`]: the servo's keys, its metrics and every run outcome.

pub mod batch;
pub mod closed_loop;
pub mod common;
pub mod config;
pub mod control;
pub mod cpu;
pub mod lanes;
pub mod metrics;
pub mod model;
pub mod network;
pub mod solve;
pub mod status;

pub use config::ServoConfig;
