//! Many servo runs from one base configuration and per-run overrides, on the current rayon pool.
//!
//! Runs are stepped LANES at a time in lock-step, grouped by run index; lane arithmetic is
//! lane-wise IEEE, so every run's numbers are the same for any thread count or chunking.

use crate::closed_loop::{Group, SIGNALS};
use crate::config::{ServoConfig, SIM_KEYS};
use crate::metrics::METRICS;
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

pub const LANES: usize = 16;

/// Per-run overrides: `values[run * keys.len() + j]` is the value of `keys[j]` for `run`.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    pub keys: Vec<String>,
    pub values: Vec<f64>,
    pub n: usize,
    /// Index of the first run: run i draws its noise from (seed, first + i), so a study split
    /// into chunks gets the same numbers as one batch.
    pub first: u64,
}

impl Overrides {
    pub fn none(n: usize) -> Self {
        Self {
            keys: vec![],
            values: vec![],
            n,
            first: 0,
        }
    }
    /// Overriding these changes the grid or the structure, so runs cannot share lanes.
    fn structural(&self) -> bool {
        self.keys.iter().any(|k| {
            SIM_KEYS.contains(&k.as_str()) && k != "noise.seed" || k == "controller.levant_order"
        })
    }
}

pub struct BatchOut {
    /// [run][metric], METRICS order.
    pub metrics: Vec<f64>,
    /// [run][signal][sample], SIGNALS order; empty unless trajectories were kept.
    pub traj: Vec<f64>,
    pub times: Vec<f64>,
    pub n: usize,
    pub n_saved: usize,
    /// Error text of the runs refused before running (status 3), by run index.
    pub invalid: Vec<(usize, String)>,
}

#[derive(Debug, PartialEq)]
pub enum BatchError {
    Invalid(String),
    Cancelled,
}

impl std::fmt::Display for BatchError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BatchError::Invalid(s) => write!(f, "{s}"),
            BatchError::Cancelled => write!(f, "cancelled"),
        }
    }
}

/// Bytes a batch would hold (for refusing what would not fit before allocating).
pub fn batch_bytes(base: &ServoConfig, n: usize, keep: bool) -> f64 {
    let m = (n * METRICS.len()) as f64 * 8.0;
    if keep {
        m + n as f64 * SIGNALS.len() as f64 * base.sim.n_saved() as f64 * 8.0
    } else {
        m
    }
}

fn config_for(base: &ServoConfig, ov: &Overrides, run: usize) -> Result<ServoConfig, String> {
    let mut c = base.clone();
    let k = ov.keys.len();
    for (j, key) in ov.keys.iter().enumerate() {
        c.set(key, ov.values[run * k + j])?;
    }
    c.validate()?;
    Ok(c)
}

pub fn run_batch(
    base: &ServoConfig,
    ov: &Overrides,
    keep: bool,
    cancel: &AtomicBool,
    done: &AtomicUsize,
) -> Result<BatchOut, BatchError> {
    run_batch_on(base, ov, keep, cancel, done, true)
}

/// `run_batch`, or with `parallel` false on the calling thread alone with no rayon task: for
/// short batches, where handing work to a pool (waking its threads) would cost more than the
/// runs. Same results either way.
pub fn run_batch_on(
    base: &ServoConfig,
    ov: &Overrides,
    keep: bool,
    cancel: &AtomicBool,
    done: &AtomicUsize,
    parallel: bool,
) -> Result<BatchOut, BatchError> {
    base.validate().map_err(BatchError::Invalid)?;
    let n = ov.n;
    if ov.values.len() != n * ov.keys.len() {
        return Err(BatchError::Invalid(
            "override values do not match keys × runs".into(),
        ));
    }
    // a known key reads back (probing by setting a value would refuse levant_order = 0)
    for key in &ov.keys {
        if base.get(key).is_none() {
            return Err(BatchError::Invalid(format!(
                "unknown or invalid numeric key {key}"
            )));
        }
    }
    let structural = ov.structural();
    if structural && keep {
        return Err(BatchError::Invalid(
            "overriding sim.* or controller.levant_order changes the time grid; use keep=\"metrics\"".into(),
        ));
    }
    // the implicit stepper solves one run at a time
    let implicit = base.sim.method == crate::config::Method::Implicit;
    let lanes = if structural || implicit || n < LANES {
        1
    } else {
        LANES
    };
    let groups = n.div_ceil(lanes);
    let nm = METRICS.len();
    let ns = SIGNALS.len();
    let nsave = base.sim.n_saved();
    let per_run_traj = if keep { ns * nsave } else { 0 };
    let mut metrics = vec![f64::NAN; groups * lanes * nm];
    let mut traj = if keep {
        vec![f64::NAN; groups * lanes * per_run_traj]
    } else {
        Vec::new()
    };
    let invalid = std::sync::Mutex::new(Vec::new());
    let cancelled = AtomicBool::new(false);
    let work = |g: usize, mchunk: &mut [f64], tchunk: &mut [f64]| {
        if cancel.load(Ordering::Relaxed) {
            cancelled.store(true, Ordering::Relaxed);
            return;
        }
        let runs: Vec<usize> = (g * lanes..(g + 1) * lanes).collect();
        let cfgs: Vec<Result<ServoConfig, String>> = runs
            .iter()
            .map(|&r| {
                if r < n {
                    config_for(base, ov, r)
                } else {
                    Ok(base.clone())
                }
            })
            .collect();
        let ok: Vec<&ServoConfig> = cfgs.iter().map(|c| c.as_ref().unwrap_or(base)).collect();
        let st = if lanes == 1 {
            Group::<1>::new([ok[0]])
                .run([runs[0] as u64 + ov.first], tchunk, mchunk, cancel)
                .map(|o| o.status)
                .to_vec()
        } else {
            let arr: [&ServoConfig; LANES] = core::array::from_fn(|i| ok[i]);
            Group::<LANES>::new(arr)
                .run(
                    core::array::from_fn(|i| runs[i] as u64 + ov.first),
                    tchunk,
                    mchunk,
                    cancel,
                )
                .map(|o| o.status)
                .to_vec()
        };
        if st.contains(&4) {
            cancelled.store(true, Ordering::Relaxed);
        }
        for (i, c) in cfgs.iter().enumerate() {
            if let Err(e) = c {
                let m = &mut mchunk[i * nm..(i + 1) * nm];
                m.iter_mut().for_each(|v| *v = f64::NAN);
                m[12] = 3.0;
                m[13] = 0.0;
                if keep {
                    tchunk[i * per_run_traj..(i + 1) * per_run_traj]
                        .iter_mut()
                        .for_each(|v| *v = f64::NAN);
                }
                invalid.lock().unwrap().push((runs[i], e.clone()));
            }
        }
        done.fetch_add(runs.iter().filter(|&&r| r < n).count(), Ordering::Relaxed);
    };
    if groups == 1 || !parallel {
        // one group: no task to hand to the pool (waking a worker costs more than a short run)
        let tn = if keep { lanes * per_run_traj } else { 0 };
        for (g, m) in metrics.chunks_mut(lanes * nm).enumerate() {
            let t = if keep {
                &mut traj[g * tn..(g + 1) * tn]
            } else {
                &mut []
            };
            work(g, m, t);
        }
    } else if keep {
        metrics
            .par_chunks_mut(lanes * nm)
            .zip(traj.par_chunks_mut(lanes * per_run_traj))
            .enumerate()
            .for_each(|(g, (m, t))| work(g, m, t));
    } else {
        metrics
            .par_chunks_mut(lanes * nm)
            .enumerate()
            .for_each(|(g, m)| work(g, m, &mut []));
    }
    if cancelled.load(Ordering::Relaxed) {
        return Err(BatchError::Cancelled);
    }
    metrics.truncate(n * nm);
    traj.truncate(n * per_run_traj);
    let se = base.sim.save_every;
    let times = (0..nsave).map(|k| (k * se) as f64 * base.sim.dt).collect();
    let mut invalid = invalid.into_inner().unwrap();
    invalid.sort_by_key(|(r, _)| *r);
    Ok(BatchOut {
        metrics,
        traj,
        times,
        n,
        n_saved: nsave,
        invalid,
    })
}

/// One run (trajectories kept).
pub fn run_single(cfg: &ServoConfig) -> Result<BatchOut, BatchError> {
    run_batch(
        cfg,
        &Overrides::none(1),
        true,
        &AtomicBool::new(false),
        &AtomicUsize::new(0),
    )
}
