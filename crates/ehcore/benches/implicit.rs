//! Cost per step of `implicit` (SDIRK2) against `rk4` at the same dt: the servo with measured
//! velocity (the smooth loop, all of it in the implicit stepper) and the four-cylinder circuit
//! `hydcyl4`; and the implicit method at 10× the step, where it is still stable.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ehcore::batch::{run_batch, Overrides};
use ehcore::config::{Method, ServoConfig};
use ehcore::model::circuit::{simulate, CircuitConfig};
use std::hint::black_box;
use std::sync::atomic::{AtomicBool, AtomicUsize};

fn servo(method: Method, dt: f64) -> ServoConfig {
    let mut c = ServoConfig::paper();
    c.structure.measured_velocity = true;
    c.sim.t_end = 0.1;
    c.sim.dt = dt;
    c.sim.method = method;
    c
}

fn hydcyl4(method: Method, dt: f64) -> CircuitConfig {
    let mut c = CircuitConfig::hydcyl4();
    c.sim.dt = dt;
    c.sim.method = method;
    c.sim.save_every = 100;
    c
}

fn bench(c: &mut Criterion) {
    let status = ehcore::metrics::METRICS
        .iter()
        .position(|&m| m == "status")
        .expect("a status metric");
    let mut g = c.benchmark_group("implicit_vs_rk4");
    g.sample_size(10);
    for (name, method, dt) in [
        ("rk4_dt1e-5", Method::Rk4, 1e-5),
        ("implicit_dt1e-5", Method::Implicit, 1e-5),
        ("implicit_dt1e-4", Method::Implicit, 1e-4),
    ] {
        let cfg = servo(method, dt);
        g.throughput(Throughput::Elements(cfg.sim.n_steps() as u64));
        g.bench_function(format!("servo_measured_velocity_{name}"), |b| {
            b.iter(|| {
                let out = run_batch(
                    black_box(&cfg),
                    &Overrides::none(1),
                    false,
                    &AtomicBool::new(false),
                    &AtomicUsize::new(0),
                )
                .unwrap();
                assert_eq!(out.metrics[status], 0.0);
                black_box(out.metrics[0])
            })
        });
        let cfg = hydcyl4(method, dt);
        g.throughput(Throughput::Elements(cfg.sim.n_steps() as u64));
        g.bench_function(format!("hydcyl4_{name}"), |b| {
            b.iter(|| {
                let out = simulate(black_box(&cfg), &AtomicBool::new(false));
                assert_eq!(out.status, 0);
                black_box(out.metrics[2].1)
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
