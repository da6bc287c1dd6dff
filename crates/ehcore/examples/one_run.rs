//! Times one `paper` run (metrics only), best of several: `cargo run --release --example one_run`
//! (`-- REPS`; `-- REPS N` times a batch of N runs on one thread instead, per run-step).
//! Also a small, stable target for callgrind (`-- 1` runs once). A third argument picks a
//! structure other than the paper's: `pid`, `pump`, `lag`, `implicit`, `sampled`, `dob2`, or
//! the built-in `lab-servo` plant (`lab`, and `lab-dob2` with DOB 2 on).

use ehcore::batch::{run_batch, Overrides};
use ehcore::config::ServoConfig;
use std::sync::atomic::{AtomicBool, AtomicUsize};
use std::time::Instant;

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(20);
    let n: usize = std::env::args()
        .nth(2)
        .and_then(|a| a.parse().ok())
        .unwrap_or(1);
    let mut cfg = ServoConfig::paper();
    let variant = std::env::args().nth(3).unwrap_or_default();
    let set = match variant.as_str() {
        "" | "paper" => Ok(()),
        "pid" => cfg.set_str("controller.kind", "pid"),
        "pump" => cfg.set_str("model", "pump-fed"),
        "lag" => cfg.set("plant.valve_tau", 2e-3),
        "implicit" => cfg.set_str("sim.method", "implicit"),
        "sampled" => cfg.set("sim.control_period", 10.0 * cfg.sim.dt),
        "dob2" => cfg.set("controller.l3", 100.0),
        "lab" => {
            cfg = ServoConfig::lab_servo();
            Ok(())
        }
        "lab-dob2" => {
            cfg = ServoConfig::lab_servo();
            cfg.set("controller.l3", 300.0)
        }
        other => Err(format!("unknown variant {other}")),
    };
    set.expect("a known variant");
    cfg.sim.t_end = if n > 1 { 0.1 } else { 1.0 };
    cfg.sim.t_skip = 0.0;
    let steps = (cfg.sim.n_steps() * n) as f64;
    let ov = Overrides {
        keys: vec!["plant.m".into()],
        values: (0..n).map(|i| 10.0 + 0.01 * i as f64).collect(),
        n,
        first: 0,
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool");
    let mut best = f64::INFINITY;
    let mut rmse = 0.0;
    for _ in 0..reps {
        let t0 = Instant::now();
        let out = pool
            .install(|| {
                run_batch(
                    &cfg,
                    &ov,
                    false,
                    &AtomicBool::new(false),
                    &AtomicUsize::new(0),
                )
            })
            .expect("paper runs");
        best = best.min(t0.elapsed().as_secs_f64());
        rmse = out.metrics[0];
    }
    println!(
        "{:.1} ns/step (best of {reps}), rmse_e {rmse:e}",
        best / steps * 1e9
    );
}
