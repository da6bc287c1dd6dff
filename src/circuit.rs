//! Bindings for the pump / valve / cylinder circuit (ehcore::model::circuit): one run, configuration
//! in, numpy arrays out, the GIL released while Rust runs.

use ehcore::batch::circuit::run_circuit_batch;
use ehcore::model::circuit::{
    guidance, metric_names, simulate, CircuitConfig, CYLINDER_SIGNALS, ROD_SIGNALS, SCALAR_SIGNALS,
    STATUS_CANCELLED, STATUS_INVALID,
};
use numpy::ndarray::{Array2, Array3, Array4};
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyKeyboardInterrupt, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

/// The run configuration of flat dotted keys (ehcore::model::circuit::keys; the servo's
/// convention): numbers, texts and tables as `ehpy.models.circuit.core_args` builds them.
fn circuit_config(
    numbers: &Bound<'_, PyDict>,
    texts: &Bound<'_, PyDict>,
    tables: &Bound<'_, PyDict>,
) -> PyResult<CircuitConfig> {
    let (n, s, t) = crate::convert::flat_config(numbers, texts, tables)?;
    CircuitConfig::from_keys(&n, &s, &t).map_err(PyValueError::new_err)
}

/// Runs one circuit (docs/model.md) of the configuration of [`circuit_config`]. Returns t, q_pump, p1 (T,), p2, p3, x, v, q, area (T × cylinders), with a rod z, z_dot,
/// theta, theta_dot (T,), and metrics (dict), status, t_stop. Raises ValueError when the
/// configuration is invalid and KeyboardInterrupt on Ctrl-C.
#[pyfunction]
fn simulate_circuit<'py>(
    py: Python<'py>,
    numbers: &Bound<'py, PyDict>,
    texts: &Bound<'py, PyDict>,
    tables: &Bound<'py, PyDict>,
) -> PyResult<Bound<'py, PyDict>> {
    let cfg = circuit_config(numbers, texts, tables)?;
    cfg.validate().map_err(PyValueError::new_err)?;
    // a circuit step costs about ten servo steps per cylinder (the loop's Newton solve)
    let weight = 10.0 * cfg.cylinders.len() as f64;
    let inline = cfg.sim.n_steps() as f64 * weight <= crate::threads::INLINE_STEPS;
    let out = crate::threads::run_detached(py, None, inline, |cancel, _| simulate(&cfg, cancel))?;
    if out.status == STATUS_CANCELLED {
        return Err(PyKeyboardInterrupt::new_err("circuit run cancelled"));
    }
    if out.status == STATUS_INVALID {
        return Err(PyValueError::new_err(out.error.unwrap_or_default()));
    }
    let d = PyDict::new(py);
    d.set_item("t", PyArray1::from_vec(py, out.t))?;
    for (name, v) in SCALAR_SIGNALS.iter().zip(out.scalar) {
        d.set_item(*name, PyArray1::from_vec(py, v))?;
    }
    let shape = (out.n_saved, out.n_cylinders);
    for (name, v) in CYLINDER_SIGNALS.iter().zip(out.cylinder) {
        let a = Array2::from_shape_vec(shape, v).expect("cylinder signal shape");
        d.set_item(*name, a.into_pyarray(py))?;
    }
    for (name, v) in ROD_SIGNALS.iter().zip(out.rod) {
        d.set_item(*name, PyArray1::from_vec(py, v))?;
    }
    let m = PyDict::new(py);
    for (k, v) in out.metrics {
        m.set_item(k, v)?;
    }
    d.set_item("metrics", m)?;
    d.set_item("status", out.status)?;
    d.set_item("t_stop", out.t_stop)?;
    Ok(d)
}

/// Step-size guidance for a circuit (ehcore::model::circuit::guidance: the worst-case modes against
/// the method at dt) of the configuration of `simulate_circuit`; the dict of `servo_guidance`.
#[pyfunction]
fn circuit_guidance<'py>(
    py: Python<'py>,
    numbers: &Bound<'py, PyDict>,
    texts: &Bound<'py, PyDict>,
    tables: &Bound<'py, PyDict>,
) -> PyResult<Bound<'py, PyDict>> {
    let cfg = circuit_config(numbers, texts, tables)?;
    cfg.validate().map_err(PyValueError::new_err)?;
    crate::convert::guidance_dict(py, &guidance(&cfg))
}

/// Runs n circuit runs: the configuration of `simulate_circuit` with the overrides `values`
/// (n × len(keys)) of the numeric keys `keys` (ehcore::batch::circuit: `pump.c2`, `pump.q_scale`,
/// `valve.cd`, `cylinder[1].k`, `rod.m`, `sim.t_skip`, …) on `threads` threads, GIL released.
/// Returns metrics (n × M), names (M metric names), invalid [(run, reason)] (status 3 rows),
/// and when `keep` (else None) t, traj (n × len(CIRCUIT_SCALAR_SIGNALS) × T), traj_cylinder
/// (n × len(CIRCUIT_CYLINDER_SIGNALS) × T × cylinders) and traj_rod (n × len(CIRCUIT_ROD_SIGNALS)
/// × T, None without a rod). Raises ValueError for an unknown key or a shape mismatch and
/// KeyboardInterrupt on Ctrl-C.
#[pyfunction]
#[pyo3(signature = (numbers, texts, tables, keys, values, keep=false, threads=None, progress=None))]
#[allow(clippy::too_many_arguments)]
fn simulate_circuit_batch<'py>(
    py: Python<'py>,
    numbers: &Bound<'py, PyDict>,
    texts: &Bound<'py, PyDict>,
    tables: &Bound<'py, PyDict>,
    keys: Vec<String>,
    values: PyReadonlyArray2<'py, f64>,
    keep: bool,
    threads: Option<usize>,
    progress: Option<Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let base = circuit_config(numbers, texts, tables)?;
    let (n, vals) = crate::convert::batch_values(&values, keys.len())?;
    let pool = crate::threads::pool(threads)?;
    let progress: Option<Py<PyAny>> = progress.map(|p| p.unbind());
    let result = crate::threads::run_detached(
        py,
        progress.as_ref().map(|p| p.clone_ref(py)),
        false,
        |cancel, done| {
            pool.install(|| run_circuit_batch(&base, &keys, &vals, n, keep, cancel, done))
        },
    )?;
    let out = match result {
        Ok(o) => o,
        Err(Err(_)) => return Err(PyKeyboardInterrupt::new_err("circuit batch cancelled")),
        Err(Ok(s)) => return Err(PyValueError::new_err(s)),
    };
    if let Some(cb) = &progress {
        cb.bind(py).call1((n,))?;
    }
    let d = PyDict::new(py);
    let nm = out.names.len();
    let m = Array2::from_shape_vec((n, nm), out.metrics).expect("metrics shape");
    d.set_item("metrics", m.into_pyarray(py))?;
    d.set_item("names", out.names)?;
    d.set_item("invalid", PyList::new(py, out.invalid)?)?;
    if keep {
        d.set_item("t", PyArray1::from_vec(py, out.times))?;
        let t = Array3::from_shape_vec((n, SCALAR_SIGNALS.len(), out.n_saved), out.traj)
            .expect("trajectory shape");
        d.set_item("traj", t.into_pyarray(py))?;
        let shape = (n, CYLINDER_SIGNALS.len(), out.n_saved, base.cylinders.len());
        let c =
            Array4::from_shape_vec(shape, out.traj_cylinder).expect("cylinder trajectory shape");
        d.set_item("traj_cylinder", c.into_pyarray(py))?;
        if base.rod.is_some() {
            let r = Array3::from_shape_vec((n, ROD_SIGNALS.len(), out.n_saved), out.traj_rod)
                .expect("rod trajectory shape");
            d.set_item("traj_rod", r.into_pyarray(py))?;
        } else {
            d.set_item("traj_rod", py.None())?;
        }
    } else {
        for k in ["t", "traj", "traj_cylinder", "traj_rod"] {
            d.set_item(k, py.None())?;
        }
    }
    Ok(d)
}

/// The circuit's metric names in column order for `n_cylinders` cylinders, with or without a
/// rod (status is column 0, t_stop column 1).
#[pyfunction]
#[pyo3(signature = (n_cylinders, rod=false))]
fn circuit_metric_names(n_cylinders: usize, rod: bool) -> Vec<String> {
    metric_names(n_cylinders, rod)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("CIRCUIT_SCALAR_SIGNALS", SCALAR_SIGNALS.to_vec())?;
    m.add("CIRCUIT_CYLINDER_SIGNALS", CYLINDER_SIGNALS.to_vec())?;
    m.add("CIRCUIT_ROD_SIGNALS", ROD_SIGNALS.to_vec())?;
    m.add_function(wrap_pyfunction!(simulate_circuit, m)?)?;
    m.add_function(wrap_pyfunction!(circuit_guidance, m)?)?;
    m.add_function(wrap_pyfunction!(simulate_circuit_batch, m)?)?;
    m.add_function(wrap_pyfunction!(circuit_metric_names, m)?)?;
    Ok(())
}
