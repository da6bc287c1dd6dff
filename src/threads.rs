//! Where the work runs: the rayon pools, and a detached thread that leaves the GIL free and
//! turns Ctrl-C into the cancel flag the step loops poll.

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

/// The rayon pool of `threads` threads (None: one per core), made once per size.
pub(crate) fn pool(threads: Option<usize>) -> PyResult<Arc<rayon::ThreadPool>> {
    let threads = threads
        .unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        })
        .max(1);
    static POOLS: OnceLock<Mutex<HashMap<usize, Arc<rayon::ThreadPool>>>> = OnceLock::new();
    let mut pools = POOLS.get_or_init(Default::default).lock().unwrap();
    if let Some(p) = pools.get(&threads) {
        return Ok(p.clone());
    }
    let p = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("ehpy-{i}"))
        .build()
        .map_err(|e| PyValueError::new_err(format!("cannot start {threads} threads: {e}")))?;
    let p = Arc::new(p);
    pools.insert(threads, p.clone());
    Ok(p)
}

/// Work below this many (weighted) steps runs on the calling thread: it ends well within the
/// second Ctrl-C is allowed, and a thread hand-off would cost more than a short run.
pub(crate) const INLINE_STEPS: f64 = 2e6;

/// A batch below this many (weighted) run-steps, about a millisecond of work, runs on one
/// thread whatever the pool size: waking a second worker would take as long.
pub(crate) const SERIAL_STEPS: f64 = 1e5;

/// Runs `work` on a scoped thread with the GIL released. The calling thread wakes every 40 ms to
/// check for Ctrl-C (and report progress): a signal sets the cancel flag the work polls.
/// `inline` (short work, no progress) runs it on the calling thread, still without the GIL.
pub(crate) fn run_detached<T: Send>(
    py: Python<'_>,
    progress: Option<Py<PyAny>>,
    inline: bool,
    work: impl FnOnce(&AtomicBool, &AtomicUsize) -> T + Send,
) -> PyResult<T> {
    let cancel = AtomicBool::new(false);
    let done = AtomicUsize::new(0);
    if inline && progress.is_none() {
        return Ok(py.detach(|| work(&cancel, &done)));
    }
    let finished = AtomicBool::new(false);
    let mut err: Option<PyErr> = None;
    let out = py.detach(|| {
        let caller = std::thread::current();
        std::thread::scope(|s| {
            let h = s.spawn(|| {
                let r = work(&cancel, &done);
                finished.store(true, Ordering::Release);
                caller.unpark();
                r
            });
            let mut last = usize::MAX;
            while !finished.load(Ordering::Acquire) {
                std::thread::park_timeout(Duration::from_millis(40));
                Python::attach(|py| {
                    if let Err(e) = py.check_signals() {
                        cancel.store(true, Ordering::Relaxed);
                        err.get_or_insert(e);
                    }
                    let d = done.load(Ordering::Relaxed);
                    if let (Some(cb), true) = (&progress, d != last) {
                        last = d;
                        if let Err(e) = cb.bind(py).call1((d,)) {
                            cancel.store(true, Ordering::Relaxed);
                            err.get_or_insert(e);
                        }
                    }
                });
            }
            h.join().expect("worker thread panicked")
        })
    });
    match err {
        Some(e) => Err(e),
        None => Ok(out),
    }
}
