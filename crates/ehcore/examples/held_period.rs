//! Times a law outside the core (`closed_loop::external::External`, what a Python law drives)
//! against the built-in sampled law on the same lanes: `cargo run --release --example
//! held_period [-- REPS]`. The paper's scenario at control_period = 1e-4, 16 lanes, u = 0 held
//! (the plant's work without a law's); ns per run-step, best of REPS.

use ehcore::closed_loop::external::External;
use ehcore::closed_loop::Group;
use ehcore::config::ServoConfig;
use ehcore::lanes::V;
use ehcore::metrics::METRICS;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

const L: usize = 16;
const GROUPS: usize = 16;

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(7);
    let cfgs: Vec<ServoConfig> = (0..L)
        .map(|i| {
            let mut c = ServoConfig::paper();
            c.set("sim.control_period", 1e-4).expect("a period");
            c.set("sim.t_end", 0.3).expect("an end");
            c.set("sim.t_skip", 0.1).expect("a skip");
            c.set("plant.m", 8.0 + 0.25 * i as f64).expect("a mass");
            c
        })
        .collect();
    let refs: [&ServoConfig; L] = core::array::from_fn(|i| &cfgs[i]);
    let steps = (cfgs[0].sim.n_steps() * L * GROUPS) as f64;
    let (mut best_b, mut best_e) = (f64::INFINITY, f64::INFINITY);
    let mut ratios = Vec::new();
    let cancel = AtomicBool::new(false);
    let mut m = vec![0.0; L * METRICS.len()];
    for _ in 0..reps {
        let t0 = Instant::now();
        for _ in 0..GROUPS {
            let g = Group::<L>::new(refs);
            g.run([0; L], &mut [], &mut m, &cancel);
        }
        let tb = t0.elapsed().as_secs_f64();
        best_b = best_b.min(tb);
        let t0 = Instant::now();
        let mut ext: Vec<External<L>> = (0..GROUPS)
            .map(|_| External::new(refs, [0; L], false))
            .collect();
        // period by period across the groups, as the stepper runs a Python law's batch
        while !ext[0].done() {
            for e in ext.iter_mut() {
                e.advance(V::splat(0.0));
            }
        }
        for e in &ext {
            e.finish(&mut m);
        }
        let te = t0.elapsed().as_secs_f64();
        best_e = best_e.min(te);
        ratios.push(te / tb);
    }
    ratios.sort_by(f64::total_cmp);
    println!(
        "built-in sampled law {:.2} ns/run-step, held u (external) {:.2} ns/run-step (best of \
         {reps}), ratio {:.3} (median of the pairs)",
        best_b / steps * 1e9,
        best_e / steps * 1e9,
        ratios[ratios.len() / 2]
    );
}
