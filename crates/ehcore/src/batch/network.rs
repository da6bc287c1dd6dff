//! Batches of network runs: one compiled [`Network`], per-run values of its numeric keys,
//! stepped [`LANES`] runs at a time in lock-step (each lane's arithmetic and solves its own,
//! so a run's numbers are the same for any thread count and grouping) on the current rayon
//! pool. A run whose values the structure cannot take is refused alone (status 3).

use super::LANES;
use crate::network::run::Ended;
use crate::network::Network;
use crate::status::Status;
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

pub struct NetBatchOut {
    pub times: Vec<f64>,
    /// [run][signal][sample]
    pub traj: Vec<f64>,
    pub ended: Vec<Ended>,
}

/// Runs `n` runs; row r of `values` (row-major, `keys.len()` wide) sets the keys for run r.
/// Errors: an unknown key or a shape mismatch (the whole batch), or cancellation.
pub fn run_network_batch(
    net: &Network,
    keys: &[String],
    values: &[f64],
    n: usize,
    cancel: &AtomicBool,
    done: &AtomicUsize,
) -> Result<NetBatchOut, super::BatchError> {
    use super::BatchError;
    let idx = keys
        .iter()
        .map(|k| net.key_index(k))
        .collect::<Result<Vec<_>, _>>()
        .map_err(BatchError::Invalid)?;
    let nk = keys.len();
    if values.len() != n * nk {
        return Err(BatchError::Invalid(format!(
            "values has {} entries for {n} runs × {nk} keys",
            values.len()
        )));
    }
    let rows: Vec<Result<Vec<f64>, String>> = (0..n)
        .map(|r| {
            let mut row = net.base.clone();
            for (j, &i) in idx.iter().enumerate() {
                row[i] = values[r * nk + j];
            }
            net.check_row(&row).map(|_| row)
        })
        .collect();
    let lanes = if n >= LANES { LANES } else { 1 };
    let per_run = net.signals.len() * net.sim.n_saved();
    let groups = n.div_ceil(lanes);
    let mut traj = vec![f64::NAN; groups * lanes * per_run];
    let mut ended: Vec<Ended> = vec![Ended::invalid(String::new()); groups * lanes];
    let work = |g: usize, t: &mut [f64], e: &mut [Ended]| {
        let run = |l: usize| g * lanes + l;
        let row = |l: usize| -> (&[f64], bool) {
            match rows.get(run(l)) {
                Some(Ok(r)) => (r.as_slice(), true),
                _ => (net.base.as_slice(), false),
            }
        };
        if lanes == 1 {
            let (r, live) = row(0);
            if live {
                let [o] = net.run_group::<1>([r], [true], t, cancel);
                e[0] = o;
            }
        } else {
            let rs: [&[f64]; LANES] = core::array::from_fn(|l| row(l).0);
            let live: [bool; LANES] = core::array::from_fn(|l| row(l).1);
            if live.iter().any(|&b| b) {
                let out = net.run_group::<LANES>(rs, live, t, cancel);
                for l in 0..LANES {
                    if live[l] {
                        e[l] = out[l].clone();
                    }
                }
            }
        }
        for l in 0..lanes {
            if let Some(Err(m)) = rows.get(run(l)) {
                e[l] = Ended::invalid(m.clone());
            }
        }
        done.fetch_add(lanes.min(n - g * lanes), Ordering::Relaxed);
    };
    if groups == 1 {
        work(0, &mut traj, &mut ended);
    } else {
        traj.par_chunks_mut(lanes * per_run)
            .zip(ended.par_chunks_mut(lanes))
            .enumerate()
            .for_each(|(g, (t, e))| work(g, t, e));
    }
    if cancel.load(Ordering::Relaxed) || ended.iter().any(|e| e.status == Status::Cancelled.code())
    {
        return Err(BatchError::Cancelled);
    }
    traj.truncate(n * per_run);
    ended.truncate(n);
    Ok(NetBatchOut {
        times: net.times(),
        traj,
        ended,
    })
}
