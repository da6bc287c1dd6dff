//! Thin pyo3 bindings over ehcore: configuration in, numpy arrays out, the GIL released while
//! Rust runs.

mod circuit;
mod linear;

use ehcore::batch::{batch_bytes, run_batch, run_batch_on, BatchError, Overrides};
use ehcore::closed_loop::SIGNALS;
use ehcore::config::{Method, ServoConfig};
use ehcore::metrics::METRICS;
use ehcore::stiffness::{Guidance, ModeKind, Verdict};
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyKeyboardInterrupt, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

fn servo_config(
    numbers: &Bound<'_, PyDict>,
    texts: &Bound<'_, PyDict>,
    tables: &Bound<'_, PyDict>,
) -> PyResult<ServoConfig> {
    let mut c = ServoConfig::paper();
    // text keys first: they pick structure that numbers may refer to
    for (k, v) in texts.iter() {
        let (k, v): (String, String) = (k.extract()?, v.extract()?);
        c.set_str(&k, &v).map_err(PyValueError::new_err)?;
    }
    for (k, v) in numbers.iter() {
        let (k, v): (String, f64) = (k.extract()?, v.extract()?);
        c.set(&k, v).map_err(PyValueError::new_err)?;
    }
    for (k, v) in tables.iter() {
        let k: String = k.extract()?;
        let (t, vals): (Vec<f64>, Vec<f64>) = v.extract()?;
        c.set_table(&k, t, vals).map_err(PyValueError::new_err)?;
    }
    Ok(c)
}

/// The overrides of a batch, row-major, after checking their shape: (runs, values).
pub(crate) fn batch_values(
    values: &PyReadonlyArray2<'_, f64>,
    n_keys: usize,
) -> PyResult<(usize, Vec<f64>)> {
    let arr = values.as_array();
    let (n, k) = arr.dim();
    if k != n_keys {
        return Err(PyValueError::new_err(format!(
            "values has {k} columns for {n_keys} keys"
        )));
    }
    if n == 0 {
        return Err(PyValueError::new_err("a batch needs at least one run"));
    }
    Ok((n, arr.iter().copied().collect()))
}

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
const SERIAL_STEPS: f64 = 1e5;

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

/// Validates a servo configuration; returns the error text or None.
#[pyfunction]
fn validate_servo(
    numbers: &Bound<'_, PyDict>,
    texts: &Bound<'_, PyDict>,
    tables: &Bound<'_, PyDict>,
) -> PyResult<Option<String>> {
    let c = servo_config(numbers, texts, tables)?;
    Ok(c.validate().err())
}

/// Runs `n` servo runs (overrides `values` of shape (n, len(keys))) on `threads` threads.
#[pyfunction]
#[pyo3(signature = (numbers, texts, tables, keys, values, keep, threads=None, progress=None, max_bytes=None, first_index=0))]
fn simulate_servo_batch<'py>(
    py: Python<'py>,
    numbers: &Bound<'py, PyDict>,
    texts: &Bound<'py, PyDict>,
    tables: &Bound<'py, PyDict>,
    keys: Vec<String>,
    values: PyReadonlyArray2<'py, f64>,
    keep: bool,
    threads: Option<usize>,
    progress: Option<Bound<'py, PyAny>>,
    max_bytes: Option<f64>,
    first_index: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let first = first_index;
    let base = servo_config(numbers, texts, tables)?;
    let (n, vals) = batch_values(&values, keys.len())?;
    let bytes = batch_bytes(&base, n, keep);
    if let Some(limit) = max_bytes {
        if bytes > limit {
            return Err(PyValueError::new_err(format!(
                "the batch would hold {:.3} GB of results, more than the {:.3} GB allowed; keep metrics only, raise save_every or run fewer samples",
                bytes / 1e9,
                limit / 1e9
            )));
        }
    }
    let ov = Overrides {
        keys,
        values: vals,
        n,
        first,
    };
    let pool = pool(threads)?;
    let progress: Option<Py<PyAny>> = progress.map(|p| p.unbind());
    let weight = if base.sim.method == Method::Implicit {
        10.0
    } else {
        1.0
    };
    // short work runs on the calling thread: a thread hand-off costs 0.1–1 ms here (a worker's
    // idle CPU has to wake), more than a short batch takes on one core
    let work = n as f64 * base.sim.n_steps() as f64 * weight;
    let serial = n == 1 || pool.current_num_threads() == 1 || work <= SERIAL_STEPS;
    let inline = serial && work <= INLINE_STEPS;
    let result = run_detached(
        py,
        progress.as_ref().map(|p| p.clone_ref(py)),
        inline,
        |cancel, done| {
            if serial {
                run_batch_on(&base, &ov, keep, cancel, done, false)
            } else {
                pool.install(|| run_batch(&base, &ov, keep, cancel, done))
            }
        },
    )?;
    let out = match result {
        Ok(o) => o,
        Err(BatchError::Cancelled) => return Err(PyKeyboardInterrupt::new_err("batch cancelled")),
        Err(BatchError::Invalid(s)) => return Err(PyValueError::new_err(s)),
    };
    if let Some(cb) = &progress {
        cb.bind(py).call1((n,))?;
    }
    let d = PyDict::new(py);
    let m = Array2::from_shape_vec((n, METRICS.len()), out.metrics).expect("metrics shape");
    d.set_item("metrics", m.into_pyarray(py))?;
    d.set_item("t", PyArray1::from_vec(py, out.times))?;
    if keep {
        let t = Array3::from_shape_vec((n, SIGNALS.len(), out.n_saved), out.traj)
            .expect("trajectory shape");
        d.set_item("traj", t.into_pyarray(py))?;
    } else {
        d.set_item("traj", py.None())?;
    }
    d.set_item("invalid", PyList::new(py, out.invalid)?)?;
    Ok(d)
}

fn method_name(m: Method) -> &'static str {
    match m {
        Method::Euler => "euler",
        Method::Rk4 => "rk4",
        Method::Implicit => "implicit",
    }
}

/// Step-size guidance as a dict: verdict ("ok" | "inaccurate" | "unstable"), message, warnings,
/// method, dt, modes (name, |λ| [1/s], kind ("real" | "oscillatory" | "homogeneous"), damping
/// ratio, sampling period or None), fastest first, and limits {method: (dt_max, index of the
/// mode that sets it or None)} for euler, rk4 and implicit (dt_max = inf: no limit).
pub(crate) fn guidance_dict<'py>(py: Python<'py>, g: &Guidance) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item(
        "verdict",
        match g.verdict {
            Verdict::Ok => "ok",
            Verdict::Inaccurate => "inaccurate",
            Verdict::Unstable => "unstable",
        },
    )?;
    d.set_item("message", &g.message)?;
    d.set_item("warnings", g.warnings.clone())?;
    d.set_item("method", method_name(g.method))?;
    d.set_item("dt", g.dt)?;
    let modes = PyList::empty(py);
    for m in &g.modes {
        let kind = match m.kind {
            ModeKind::Real => "real",
            ModeKind::Oscillatory => "oscillatory",
            ModeKind::Homogeneous => "homogeneous",
        };
        modes.append((m.name.as_str(), m.magnitude(), kind, m.damping(), m.sampled))?;
    }
    d.set_item("modes", modes)?;
    let limits = PyDict::new(py);
    for l in &g.limits {
        limits.set_item(method_name(l.method), (l.dt_max, l.mode))?;
    }
    d.set_item("limits", limits)?;
    d.set_item("sampled_loop", g.sampled_loop)?;
    Ok(d)
}

/// Step-size guidance for a servo configuration (ehcore::stiffness::servo_guidance).
#[pyfunction]
fn servo_guidance<'py>(
    py: Python<'py>,
    numbers: &Bound<'py, PyDict>,
    texts: &Bound<'py, PyDict>,
    tables: &Bound<'py, PyDict>,
) -> PyResult<Bound<'py, PyDict>> {
    let c = servo_config(numbers, texts, tables)?;
    guidance_dict(py, &ehcore::stiffness::servo_guidance(&c))
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("SERVO_SIGNALS", SIGNALS.to_vec())?;
    m.add("SERVO_METRICS", METRICS.to_vec())?;
    m.add("SERVO_NUMERIC_KEYS", ServoConfig::numeric_keys())?;
    m.add("LANES", ehcore::batch::LANES)?;
    m.add_function(wrap_pyfunction!(validate_servo, m)?)?;
    m.add_function(wrap_pyfunction!(simulate_servo_batch, m)?)?;
    m.add_function(wrap_pyfunction!(servo_guidance, m)?)?;
    circuit::register(m)?;
    linear::register(m)?;
    Ok(())
}
