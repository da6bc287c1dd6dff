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
        "lab" => lab_servo(&mut cfg, 0.0),
        "lab-dob2" => lab_servo(&mut cfg, 300.0),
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

/// The keys of the built-in `lab-servo` scenario (python/ehpy/scenarios/lab-servo.toml) on top
/// of `paper`, with DOB 2's gain l3.
fn lab_servo(cfg: &mut ServoConfig, l3: f64) -> Result<(), String> {
    cfg.set_str("plant.cylinder", "two-chamber")?;
    cfg.set_str("plant.volume", "varying")?;
    for (k, v) in [
        ("sim.control_period", 1e-4),
        ("sim.delay", 1.0),
        ("plant.ap", 4.9087e-4),
        ("plant.aa", 4.9087e-4),
        ("plant.ab", 2.8981e-4),
        ("plant.va0", 3.4544e-5),
        ("plant.vb0", 2.4491e-5),
        ("plant.vt", 5.9035e-5),
        ("plant.pt", 0.0),
        ("plant.cil", 1.65815e-14),
        ("plant.cel", 1.66e-14),
        ("plant.valve_wn", 942.5),
        ("plant.valve_zeta", 0.7),
        ("plant.u_max", 10.0),
        ("plant.fc", 60.0),
        ("plant.fs", 90.0),
        ("plant.vs", 5e-3),
        ("plant.v_eps", 1e-4),
        ("plant.x_min", -0.05),
        ("plant.x_max", 0.05),
        ("plant.stop_k", 1e9),
        ("plant.stop_b", 1e5),
        ("plant.stop_delta", 1e-4),
        ("controller.model.ap", 4.9087e-4),
        ("controller.model.vt", 5.9035e-5),
        ("controller.l3", l3),
        ("noise.position_quant", 1.5259e-6),
    ] {
        cfg.set(k, v)?;
    }
    Ok(())
}
