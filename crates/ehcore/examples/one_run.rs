//! Times one `paper` run (metrics only), best of several: `cargo run --release --example one_run`.
//! Also a small, stable target for callgrind (`-- 1` runs once).

use ehcore::batch::{run_batch, Overrides};
use ehcore::config::ServoConfig;
use std::sync::atomic::{AtomicBool, AtomicUsize};
use std::time::Instant;

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(20);
    let mut cfg = ServoConfig::paper();
    cfg.sim.t_end = 1.0;
    let steps = cfg.sim.n_steps() as f64;
    let mut best = f64::INFINITY;
    let mut rmse = 0.0;
    for _ in 0..reps {
        let t0 = Instant::now();
        let out = run_batch(
            &cfg,
            &Overrides::none(1),
            false,
            &AtomicBool::new(false),
            &AtomicUsize::new(0),
        )
        .expect("paper runs");
        best = best.min(t0.elapsed().as_secs_f64());
        rmse = out.metrics[0];
    }
    println!(
        "{:.1} ns/step (best of {reps}), rmse_e {rmse:e}",
        best / steps * 1e9
    );
}
