//! Bindings for the servo (ehcore::closed_loop, ehcore::batch::servo): configuration as three
//! dicts (numbers, texts, tables), batches as an override matrix, results as numpy arrays.

use crate::convert::{batch_values, guidance_dict};
use crate::threads::{pool, run_detached, INLINE_STEPS, SERIAL_STEPS};
use ehcore::batch::{batch_bytes, run_batch, run_batch_on, BatchError, Overrides};
use ehcore::closed_loop::SIGNALS;
use ehcore::config::{Bound as Lower, Method, ServoConfig};
use ehcore::metrics::METRICS;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyKeyboardInterrupt, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

pub(crate) fn servo_config(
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

/// Step-size guidance for a servo configuration (ehcore::solve::guidance::servo_guidance).
#[pyfunction]
fn servo_guidance<'py>(
    py: Python<'py>,
    numbers: &Bound<'py, PyDict>,
    texts: &Bound<'py, PyDict>,
    tables: &Bound<'py, PyDict>,
) -> PyResult<Bound<'py, PyDict>> {
    let c = servo_config(numbers, texts, tables)?;
    guidance_dict(py, &ehcore::solve::guidance::servo_guidance(&c))
}

/// Per run: the verdict code and the limit dt of its method.
type Verdicts<'py> = (Bound<'py, PyArray1<i8>>, Bound<'py, PyArray1<f64>>);

/// The step-size verdict each run of a batch would get alone (overrides as
/// `simulate_servo_batch` takes them), on `threads` threads without the GIL: per run the verdict
/// (0 ok, 1 inaccurate, 2 unstable, -1 values the run refuses) and the limit dt [s] of its
/// method (inf: none; NaN for refused values).
#[pyfunction]
#[pyo3(signature = (numbers, texts, tables, keys, values, threads=None))]
fn servo_guidance_batch<'py>(
    py: Python<'py>,
    numbers: &Bound<'py, PyDict>,
    texts: &Bound<'py, PyDict>,
    tables: &Bound<'py, PyDict>,
    keys: Vec<String>,
    values: PyReadonlyArray2<'py, f64>,
    threads: Option<usize>,
) -> PyResult<Verdicts<'py>> {
    use ehcore::solve::guidance::Verdict;
    use rayon::prelude::*;
    let base = servo_config(numbers, texts, tables)?;
    let (n, vals) = batch_values(&values, keys.len())?;
    let pool = pool(threads)?;
    let k = keys.len();
    let one = |i: usize| -> (i8, f64) {
        let mut c = base.clone();
        for (j, key) in keys.iter().enumerate() {
            if c.set(key, vals[i * k + j]).is_err() {
                return (-1, f64::NAN);
            }
        }
        if c.validate().is_err() {
            return (-1, f64::NAN);
        }
        let g = ehcore::solve::guidance::servo_guidance(&c);
        let v = match g.verdict {
            Verdict::Ok => 0,
            Verdict::Inaccurate => 1,
            Verdict::Unstable => 2,
        };
        (v, g.limit(g.method).dt_max)
    };
    // detached: a long batch of sampled loops (milliseconds a run) still answers Ctrl-C
    let out: Vec<(i8, f64)> = run_detached(py, None, n == 1, |cancel, _done| {
        pool.install(|| {
            (0..n)
                .into_par_iter()
                .map(|i| {
                    if cancel.load(std::sync::atomic::Ordering::Relaxed) {
                        (-1, f64::NAN)
                    } else {
                        one(i)
                    }
                })
                .collect()
        })
    })?;
    let (verdicts, limits): (Vec<i8>, Vec<f64>) = out.into_iter().unzip();
    Ok((
        PyArray1::from_vec(py, verdicts),
        PyArray1::from_vec(py, limits),
    ))
}

/// The servo's numeric keys: (key, default, lower, lower_inclusive, upper, kind) with kind
/// "float" or "int"; lower = -inf when unbounded. The bounds are those `validate_servo` and the
/// setters enforce on a key alone.
#[pyfunction]
fn servo_schema() -> Vec<(String, f64, f64, bool, f64, &'static str)> {
    ServoConfig::schema()
        .into_iter()
        .map(|s| {
            let (lo, incl) = match s.lower {
                Lower::None => (f64::NEG_INFINITY, false),
                Lower::AtLeast(v) => (v, true),
                Lower::Above(v) => (v, false),
            };
            let kind = if s.integer { "int" } else { "float" };
            (s.key, s.default, lo, incl, s.upper, kind)
        })
        .collect()
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("SERVO_SIGNALS", SIGNALS.to_vec())?;
    m.add("SERVO_METRICS", METRICS.to_vec())?;
    m.add("SERVO_NUMERIC_KEYS", ServoConfig::numeric_keys())?;
    m.add_function(wrap_pyfunction!(validate_servo, m)?)?;
    m.add_function(wrap_pyfunction!(simulate_servo_batch, m)?)?;
    m.add_function(wrap_pyfunction!(servo_guidance, m)?)?;
    m.add_function(wrap_pyfunction!(servo_guidance_batch, m)?)?;
    m.add_function(wrap_pyfunction!(servo_schema, m)?)?;
    Ok(())
}
