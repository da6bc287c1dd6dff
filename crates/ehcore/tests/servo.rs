use ehcore::batch::run_single;
use ehcore::config::{ControllerKind, ServoConfig};
use ehcore::metrics::METRICS;

fn metric(out: &ehcore::batch::BatchOut, name: &str) -> f64 {
    out.metrics[METRICS.iter().position(|m| *m == name).unwrap()]
}

#[test]
fn dob_beats_plain_backstepping_on_paper() {
    let mut c = ServoConfig::paper();
    c.sim.t_end = 1.0;
    let with = run_single(&c).unwrap();
    c.structure.controller = ControllerKind::Backstepping;
    let without = run_single(&c).unwrap();
    let (a, b) = (metric(&with, "max_abs_e"), metric(&without, "max_abs_e"));
    eprintln!(
        "max|e| with DOB {a:e}, without {b:e}; status {} {}",
        metric(&with, "status"),
        metric(&without, "status")
    );
    for m in METRICS {
        eprintln!("{m}: {} | {}", metric(&with, m), metric(&without, m));
    }
    assert_eq!(metric(&with, "status"), 0.0);
    assert!(a * 50.0 < b, "{a} vs {b}");
}

#[test]
fn lanes_equal_single_runs() {
    // 20 runs step as a 16-lane group and a padded one; each run alone steps as one lane,
    // with its own code path for the valve flow: every row must equal its single run bit for
    // bit (φ changes sign through the sine, so both of the single run's branches are taken)
    use ehcore::batch::{run_batch, Overrides};
    use std::sync::atomic::{AtomicBool, AtomicUsize};
    let mut c = ServoConfig::paper();
    c.sim.t_end = 0.05;
    c.sim.t_skip = 0.0;
    let n = 20;
    let m = |i: usize| 8.0 + 0.25 * i as f64;
    let ov = Overrides {
        keys: vec!["plant.m".into()],
        values: (0..n).map(m).collect(),
        n,
        first: 0,
    };
    let b = run_batch(&c, &ov, true, &AtomicBool::new(false), &AtomicUsize::new(0)).unwrap();
    let (nm, nt) = (METRICS.len(), b.traj.len() / n);
    for i in 0..n {
        let mut ci = c.clone();
        ci.plant.m = m(i);
        let s = run_single(&ci).unwrap();
        assert_eq!(
            s.metrics,
            b.metrics[i * nm..(i + 1) * nm].to_vec(),
            "metrics of run {i}"
        );
        assert_eq!(
            s.traj,
            b.traj[i * nt..(i + 1) * nt].to_vec(),
            "signals of run {i}"
        );
    }
}

#[test]
fn batch_is_bit_identical_across_threads_and_keeps_failed_rows() {
    use ehcore::batch::{run_batch, Overrides};
    use std::sync::atomic::{AtomicBool, AtomicUsize};
    let mut c = ServoConfig::paper();
    c.sim.t_end = 0.3;
    c.sim.t_skip = 0.1;
    c.noise.position_std = 1e-7;
    let n = 37; // not a multiple of the lane width
    let mut vals: Vec<f64> = (0..n).map(|i| 1.2e9 + 2e7 * i as f64).collect();
    vals[5] = -1.0; // invalid: refused before running, status 3
    let ov = Overrides {
        keys: vec!["plant.beta_e".into()],
        values: vals,
        n,
        first: 0,
    };
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            run_batch(
                &c,
                &ov,
                false,
                &AtomicBool::new(false),
                &AtomicUsize::new(0),
            )
            .unwrap()
        })
    };
    let (a, b) = (run(1), run(2));
    let serial = ehcore::batch::run_batch_on(
        &c,
        &ov,
        false,
        &AtomicBool::new(false),
        &AtomicUsize::new(0),
        false,
    )
    .unwrap();
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.metrics), bits(&b.metrics));
    assert_eq!(bits(&a.metrics), bits(&serial.metrics));
    let nm = METRICS.len();
    let status = |i: usize| a.metrics[i * nm + 12];
    assert_eq!(status(5), 3.0);
    assert_eq!(a.invalid.len(), 1);
    assert!((0..n).filter(|&i| i != 5).all(|i| status(i) == 0.0));
}

/// Lanes with and without spool lag or an input limit share a group; each must still get the
/// numbers of its own single run (the flow term takes a different form in each case).
#[test]
fn mixed_lag_and_limit_lanes_equal_single_runs() {
    use ehcore::batch::{run_batch, Overrides, LANES};
    use std::sync::atomic::{AtomicBool, AtomicUsize};
    let mut c = ServoConfig::paper();
    c.sim.t_end = 0.05;
    c.sim.t_skip = 0.0;
    let n = LANES + 3;
    let tau = |i: usize| if i % 3 == 1 { 2e-4 } else { 0.0 };
    let umax = |i: usize| if i % 4 == 2 { 3.0 } else { f64::INFINITY };
    let ov = Overrides {
        keys: vec!["plant.valve_tau".into(), "plant.u_max".into()],
        values: (0..n).flat_map(|i| [tau(i), umax(i)]).collect(),
        n,
        first: 0,
    };
    let none = AtomicBool::new(false);
    let b = run_batch(&c, &ov, true, &none, &AtomicUsize::new(0)).unwrap();
    let nm = METRICS.len();
    let per = b.traj.len() / n;
    for i in [0, 1, 2, 5, 6, LANES + 1] {
        let mut ci = c.clone();
        ci.plant.valve_tau = tau(i);
        ci.plant.u_max = umax(i);
        let s = run_batch(&ci, &Overrides::none(1), true, &none, &AtomicUsize::new(0)).unwrap();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&s.metrics),
            bits(&b.metrics[i * nm..(i + 1) * nm]),
            "run {i}"
        );
        assert_eq!(
            bits(&s.traj),
            bits(&b.traj[i * per..(i + 1) * per]),
            "run {i}"
        );
    }
}

#[test]
fn a_non_finite_held_u_stops_its_lane_before_the_input_limit() {
    use ehcore::closed_loop::external::External;
    use ehcore::lanes::V;
    let mut c = ServoConfig::paper();
    c.set("sim.control_period", 1e-4).unwrap();
    c.set("sim.t_end", 0.01).unwrap();
    c.set("sim.t_skip", 0.0).unwrap();
    c.set("plant.u_max", 10.0).unwrap(); // ±10 would clip a NaN or an inf to a finite u
    let cfgs = [&c; 4];
    let mut e = External::<4>::new(cfgs, [0; 4], false);
    let mut k = 0;
    while !e.done() {
        let bad = if k >= 20 { f64::NAN } else { 0.0 };
        let inf = if k >= 30 { f64::INFINITY } else { 0.0 };
        e.advance(V([0.0, bad, 0.0, inf]));
        k += 1;
    }
    let mut m = vec![0.0; 4 * METRICS.len()];
    let out = e.finish(&mut m);
    let st: Vec<u8> = out.iter().map(|o| o.status).collect();
    assert_eq!(st, [0, 1, 0, 1]);
    assert!((out[1].t_stop - 20e-4).abs() < 1e-12, "{}", out[1].t_stop);
    assert!((out[3].t_stop - 30e-4).abs() < 1e-12, "{}", out[3].t_stop);
}
