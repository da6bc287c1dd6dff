//! Where the work runs: the rayon pools, and a detached thread that leaves the GIL free and
//! turns Ctrl-C into the cancel flag the step loops poll.

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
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

/// Persistent workers for work handed out many times a second (a Python law's batch: one
/// hand-off per control period). A hand-off is a list of parts that the caller and the workers
/// claim one at a time, so the caller does every part a busy or descheduled worker does not
/// take (never slower than one thread, on a loaded machine too). Each thread claims its own
/// share of the parts first, the same share every hand-off, so a part's data stays in one
/// core's cache (claimed first-come, the groups wandered between the cores: 40 % slower on
/// two); then it takes what is left of the others'. Between hand-offs a worker spins briefly,
/// then yields, then naps, so an idle team costs next to nothing.
pub(crate) struct Team {
    shared: Arc<TeamShared>,
    handles: Vec<std::thread::JoinHandle<()>>,
}

struct TeamShared {
    /// hand-off number << 32
    ticket: AtomicU64,
    /// threads in the team (the caller included)
    size: usize,
    /// per part, the last hand-off that claimed it
    claims: Vec<AtomicU64>,
    /// parts in the current hand-off
    parts: AtomicUsize,
    /// parts finished in the current hand-off
    finished: AtomicUsize,
    quit: AtomicBool,
    /// the current job: a pointer to a `&(dyn Fn(usize) + Sync)` that lives until every part
    /// is finished
    job: AtomicPtr<()>,
}

type Job<'a> = &'a (dyn Fn(usize) + Sync);

/// Waits until `ready()`: spins about `spin` first, then yields, then naps (100 µs).
fn wait_until(ready: impl Fn() -> bool, spin: Duration) {
    let t0 = std::time::Instant::now();
    let mut k = 0u32;
    while !ready() {
        k = k.wrapping_add(1);
        if !k.is_multiple_of(64) {
            std::hint::spin_loop();
            continue;
        }
        let waited = t0.elapsed();
        if waited < spin {
            std::hint::spin_loop();
        } else if waited < spin * 20 {
            std::thread::yield_now();
        } else {
            std::thread::sleep(Duration::from_micros(100));
        }
    }
}

impl TeamShared {
    /// Runs parts of hand-off `epoch` until none is left: thread `me`'s own share first, then
    /// the others' in turn.
    fn work(&self, epoch: u64, me: usize) {
        let parts = self.parts.load(Ordering::Acquire);
        let share = |i: usize| (i * parts / self.size, (i + 1) * parts / self.size);
        for r in 0..self.size {
            let (a, b) = share((me + r) % self.size);
            for k in a..b {
                if self.ticket.load(Ordering::Acquire) >> 32 != epoch {
                    return;
                }
                if self.claims[k].fetch_max(epoch, Ordering::AcqRel) >= epoch {
                    continue;
                }
                // SAFETY: part k of this hand-off is claimed and not yet finished, so the
                // caller is still inside `Team::run`, which keeps the job alive
                let job: Job<'_> = unsafe { *(self.job.load(Ordering::Acquire) as *const Job<'_>) };
                // a panic still counts the part finished, so the caller never waits forever
                let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job(k)));
                self.finished.fetch_add(1, Ordering::AcqRel);
            }
        }
    }
}

impl Team {
    /// `n` threads in all: the caller and `n - 1` workers, for hand-offs of up to `max_parts`.
    pub(crate) fn new(n: usize, max_parts: usize) -> PyResult<Self> {
        let shared = Arc::new(TeamShared {
            ticket: AtomicU64::new(0),
            size: n.max(1),
            claims: (0..max_parts).map(|_| AtomicU64::new(0)).collect(),
            parts: AtomicUsize::new(0),
            finished: AtomicUsize::new(0),
            quit: AtomicBool::new(false),
            job: AtomicPtr::new(std::ptr::null_mut()),
        });
        let mut handles = Vec::new();
        for w in 1..n.max(1) {
            let s = shared.clone();
            let h = std::thread::Builder::new()
                .name(format!("ehpy-law-{w}"))
                .spawn(move || {
                    let mut seen = 0;
                    loop {
                        wait_until(
                            || s.ticket.load(Ordering::Acquire) >> 32 != seen,
                            Duration::from_micros(100),
                        );
                        if s.quit.load(Ordering::Acquire) {
                            return;
                        }
                        seen = s.ticket.load(Ordering::Acquire) >> 32;
                        s.work(seen, w);
                    }
                })
                .map_err(|e| PyValueError::new_err(format!("cannot start a worker thread: {e}")))?;
            handles.push(h);
        }
        Ok(Self { shared, handles })
    }

    /// Threads in the team (the caller included).
    pub(crate) fn size(&self) -> usize {
        self.handles.len() + 1
    }

    /// Runs `job(k)` for the parts k = 0 … parts − 1, on the caller and whichever workers
    /// are free, and returns when every part is done.
    pub(crate) fn run(&self, parts: usize, job: Job<'_>) {
        let s = &self.shared;
        assert!(
            parts <= s.claims.len(),
            "a hand-off larger than the team was made for"
        );
        let epoch = (s.ticket.load(Ordering::Acquire) >> 32) + 1;
        s.finished.store(0, Ordering::Relaxed);
        s.parts.store(parts, Ordering::Relaxed);
        s.job
            .store(&job as *const Job<'_> as *mut (), Ordering::Release);
        s.ticket.store(epoch << 32, Ordering::Release);
        s.work(epoch, 0);
        // only parts a worker is in the middle of are left
        wait_until(
            || s.finished.load(Ordering::Acquire) == parts,
            Duration::from_millis(1),
        );
    }
}

impl Drop for Team {
    fn drop(&mut self) {
        let s = &self.shared;
        s.quit.store(true, Ordering::Release);
        let epoch = (s.ticket.load(Ordering::Acquire) >> 32) + 1;
        s.ticket.store(epoch << 32, Ordering::Release);
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}
