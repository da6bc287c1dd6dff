//! Batches of circuit runs (`model = "circuit"`): one base [`CircuitConfig`] and
//! per-run overrides of numeric keys, run with rayon (one run per task) on the current pool.
//!
//! # Keys
//!
//! Dotted names, cylinders numbered from 1 as in the scenario's error keys and metric names:
//!
//! - `pump.c2`; `pump.q_scale`, a factor on every value of the pump flow table Q(t) (1 = the
//!   base flow; must be finite and ≥ 0);
//! - `valve.cd`, `valve.rho`, `valve.c1`: set on *every* cylinder (the Python layer expands a
//!   scenario's `valve.*` into the `cylinder[i].*` of the cylinders that inherit it);
//! - `cylinder[i].k` (not with a rod), `.ac`, `.v30`, `.beta`, `.cd`, `.rho`, `.c1`, `.p3_0`;
//! - `rod.m`, `rod.inertia`, `rod.length`, `rod.g` (only with a rod);
//! - `sim.t_skip`.
//!
//! Overrides are applied in key order on a copy of the base. p3_0 is never derived here (the
//! Python layer computes a rod's holding pressure g·m/(2·ac) and passes it as `cylinder[i].p3_0`).
//!
//! An unknown key refuses the whole batch ([`parse_key`]); a value that makes one run invalid
//! gives that run status 3 (its message in `invalid`), the others still run. Each run is
//! computed on its own, so results are bit-identical for any thread count.

pub use crate::model::circuit::keys::{apply, numeric_keys, parse_key, Key};
use crate::model::circuit::{
    metric_names, simulate, CircuitConfig, CYLINDER_SIGNALS, ROD_SIGNALS, SCALAR_SIGNALS,
    STATUS_CANCELLED, STATUS_INVALID,
};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// Results of a circuit batch.
#[derive(Clone, Debug, Default)]
pub struct CircuitBatchOut {
    /// Metric names ([`metric_names`] of the base), M of them.
    pub names: Vec<String>,
    /// n × M, row-major.
    pub metrics: Vec<f64>,
    /// Sample times (only when trajectories are kept).
    pub times: Vec<f64>,
    /// With `keep`: n × [`SCALAR_SIGNALS`] × n_saved, row-major; empty otherwise.
    pub traj: Vec<f64>,
    /// With `keep`: n × [`CYLINDER_SIGNALS`] × n_saved × cylinders, row-major; empty otherwise.
    pub traj_cylinder: Vec<f64>,
    /// With `keep` and a rod: n × [`ROD_SIGNALS`] × n_saved, row-major; empty otherwise.
    pub traj_rod: Vec<f64>,
    pub n_saved: usize,
    /// (run index, reason) of the runs refused with status 3.
    pub invalid: Vec<(usize, String)>,
}

/// The batch was cancelled (the flag was set).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Cancelled;

/// Runs `values.len() / keys.len()` runs (row-major values, one row per run; with no keys,
/// `n` copies of the base) on the current rayon pool. `done` counts finished runs. Errors: an
/// unknown key (Err(Ok(message))) or cancellation (Err(Err(Cancelled))).
pub fn run_circuit_batch(
    base: &CircuitConfig,
    keys: &[String],
    values: &[f64],
    n: usize,
    keep: bool,
    cancel: &AtomicBool,
    done: &AtomicUsize,
) -> Result<CircuitBatchOut, Result<String, Cancelled>> {
    let parsed: Vec<Key> = keys
        .iter()
        .map(|k| parse_key(base, k))
        .collect::<Result<_, _>>()
        .map_err(Ok)?;
    let nk = keys.len();
    if values.len() != n * nk {
        return Err(Ok(format!(
            "values has {} entries for {n} runs × {nk} keys",
            values.len()
        )));
    }
    let names = metric_names(base.cylinders.len(), base.rod.is_some());
    let nm = names.len();
    let n_saved = base.sim.n_saved();
    // per run: scalar, cylinder and rod signals, each in the layout of one run's output
    let ncyl = base.cylinders.len();
    let n_rod = if base.rod.is_some() {
        ROD_SIGNALS.len()
    } else {
        0
    };
    let sizes = if keep {
        [
            SCALAR_SIGNALS.len() * n_saved,
            CYLINDER_SIGNALS.len() * n_saved * ncyl,
            n_rod * n_saved,
        ]
    } else {
        [0; 3]
    };
    let blank = || sizes.map(|k| vec![f64::NAN; k]);
    type Run = (Vec<f64>, [Vec<f64>; 3], Option<String>);
    let runs: Vec<Run> = (0..n)
        .into_par_iter()
        .map(|r| {
            let invalid = |msg: String| {
                let mut m = vec![f64::NAN; nm];
                m[0] = STATUS_INVALID as f64;
                m[1] = 0.0;
                (m, blank(), Some(msg))
            };
            if cancel.load(Ordering::Relaxed) {
                let mut m = vec![f64::NAN; nm];
                m[0] = STATUS_CANCELLED as f64;
                return (m, blank(), None);
            }
            let mut cfg = base.clone();
            let row = &values[r * nk..(r + 1) * nk];
            for (&k, &v) in parsed.iter().zip(row) {
                if let Err(e) = apply(&mut cfg, k, v) {
                    done.fetch_add(1, Ordering::Relaxed);
                    return invalid(e);
                }
            }
            let out = simulate(&cfg, cancel);
            done.fetch_add(1, Ordering::Relaxed);
            let m: Vec<f64> = out.metrics.iter().map(|(_, v)| *v).collect();
            let traj = if keep && out.status != STATUS_INVALID {
                [out.scalar.concat(), out.cylinder.concat(), out.rod.concat()]
            } else {
                blank()
            };
            let err = if out.status == STATUS_INVALID {
                out.error
            } else {
                None
            };
            (m, traj, err)
        })
        .collect();
    if cancel.load(Ordering::Relaxed) {
        return Err(Err(Cancelled));
    }
    let mut out = CircuitBatchOut {
        names,
        metrics: Vec::with_capacity(n * nm),
        traj: Vec::with_capacity(n * sizes[0]),
        traj_cylinder: Vec::with_capacity(n * sizes[1]),
        traj_rod: Vec::with_capacity(n * sizes[2]),
        n_saved: if keep { n_saved } else { 0 },
        times: if keep {
            let (dt, se) = (base.sim.dt, base.sim.save_every);
            (0..n_saved).map(|k| (k * se) as f64 * dt).collect()
        } else {
            Vec::new()
        },
        invalid: Vec::new(),
    };
    for (r, (m, [ts, tc, tr], e)) in runs.into_iter().enumerate() {
        out.metrics.extend(m);
        out.traj.extend(ts);
        out.traj_cylinder.extend(tc);
        out.traj_rod.extend(tr);
        if let Some(e) = e {
            out.invalid.push((r, e));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::circuit::Rod;

    fn short() -> CircuitConfig {
        let mut c = CircuitConfig::default();
        c.sim.t_end = 0.02;
        c
    }

    fn run(c: &CircuitConfig, keys: &[&str], values: &[f64], n: usize) -> CircuitBatchOut {
        let keys: Vec<String> = keys.iter().map(|s| s.to_string()).collect();
        run_circuit_batch(
            c,
            &keys,
            values,
            n,
            true,
            &AtomicBool::new(false),
            &AtomicUsize::new(0),
        )
        .unwrap()
    }

    #[test]
    fn rows_match_single_runs_and_invalid_rows_stand_alone() {
        let c = short();
        let vals = [3e-9, 5e4, 6e-9, -1.0, 1.5e-9, 2e4];
        let b = run(&c, &["pump.c2", "cylinder[1].k"], &vals, 3);
        let nm = b.names.len();
        assert_eq!(b.invalid.len(), 1);
        assert_eq!(b.invalid[0].0, 1);
        assert!(
            b.invalid[0].1.contains("cylinder[1].k"),
            "{}",
            b.invalid[0].1
        );
        assert_eq!(b.metrics[nm], STATUS_INVALID as f64);
        for r in [0, 2] {
            let mut one = c.clone();
            one.c2 = vals[2 * r];
            one.cylinders[0].k = vals[2 * r + 1];
            let o = simulate(&one, &AtomicBool::new(false));
            let m: Vec<f64> = o.metrics.iter().map(|(_, v)| *v).collect();
            assert_eq!(&b.metrics[r * nm..(r + 1) * nm], &m[..]);
            let t = &b.traj[r * 2 * b.n_saved..(r + 1) * 2 * b.n_saved];
            assert_eq!(t, &o.scalar.concat()[..]);
            let w = CYLINDER_SIGNALS.len() * b.n_saved;
            assert_eq!(
                &b.traj_cylinder[r * w..(r + 1) * w],
                &o.cylinder.concat()[..]
            );
        }
    }

    #[test]
    fn keys_are_checked() {
        let c = short();
        for bad in [
            "pump.c3",
            "cylinder[2].k",
            "cylinder[0].k",
            "rod.m",
            "valve.area",
        ] {
            let e = parse_key(&c, bad).unwrap_err();
            assert!(e.contains(bad) && e.contains("pump.c2"), "{e}");
        }
        assert_eq!(parse_key(&c, "cylinder[1].beta"), Ok(Key::Cylinder(0, 3)));
        let mut r = c.clone();
        r.cylinders.push(r.cylinders[0].clone());
        r.rod = Some(Rod::default());
        assert!(parse_key(&r, "cylinder[2].k").unwrap_err().contains("rod"));
        assert_eq!(parse_key(&r, "rod.g"), Ok(Key::Rod(3)));
        let mut q = c.clone();
        apply(&mut q, Key::QScale, 0.5).unwrap();
        assert_eq!(q.flow.v[0], 0.0025);
        assert!(apply(&mut q, Key::QScale, f64::NAN).is_err());
    }

    #[test]
    fn thread_count_does_not_change_bits() {
        let c = short();
        let vals: Vec<f64> = (0..6).map(|i| 1e-9 * (1.0 + i as f64)).collect();
        let go = |t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
                .install(|| run(&c, &["pump.c2"], &vals, 6))
        };
        let (a, b) = (go(1), go(2));
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.metrics), bits(&b.metrics));
        assert_eq!(bits(&a.traj), bits(&b.traj));
    }
}
