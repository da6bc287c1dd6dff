//! Bindings for the linear analysis (ehcore::solve::linear): loop matrices at an operating point, the
//! sampled loop's one-period map and the closed loop's own right-hand side.

use crate::servo::servo_config;
use ehcore::closed_loop::NX;
use ehcore::solve::guidance::Loop;
use ehcore::solve::guidance::ServoOptions;
use ehcore::solve::jacobian::{bare_state, servo_linear};
use ehcore::solve::linear::{
    closed_loop_rhs, law_at_sample, loop_matrices, plant_rhs, sampled_map, Matrix, STATES,
};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// (kind, closed, held) as handed to Python.
type LoopMatrices<'py> = (
    &'static str,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
);

fn to_numpy<'py>(py: Python<'py>, a: &Matrix) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((a.nrows(), a.ncols()), |(i, j)| a[(i, j)]).into_pyarray(py)
}

/// (kind, closed, held): the loop with the law inside ("plant" | "backstepping" | "pid") and
/// the plant with u held, linearised at load pressure x3 and spool opening xv (v̂ = x2).
#[pyfunction]
fn servo_loop_matrices<'py>(
    py: Python<'py>,
    numbers: &Bound<'py, PyDict>,
    texts: &Bound<'py, PyDict>,
    tables: &Bound<'py, PyDict>,
    x3: f64,
    xv: f64,
) -> PyResult<LoopMatrices<'py>> {
    let c = servo_config(numbers, texts, tables)?;
    let (kind, closed, held) = loop_matrices(&c, x3, xv);
    let kind = match kind {
        Loop::Plant => "plant",
        Loop::Backstepping => "backstepping",
        Loop::Pid => "pid",
    };
    Ok((kind, to_numpy(py, &closed), to_numpy(py, &held)))
}

/// The sampled loop's one-period map at period t (balanced coordinates), or None.
#[pyfunction]
fn servo_sampled_map<'py>(
    py: Python<'py>,
    numbers: &Bound<'py, PyDict>,
    texts: &Bound<'py, PyDict>,
    tables: &Bound<'py, PyDict>,
    x3: f64,
    xv: f64,
    period: f64,
) -> PyResult<Option<Bound<'py, PyArray2<f64>>>> {
    let c = servo_config(numbers, texts, tables)?;
    Ok(sampled_map(&c, x3, xv, period).map(|m| to_numpy(py, &m)))
}

/// (dx, u): the closed loop's derivatives at (t, x) (x in the order of SERVO_STATES) without
/// noise, the law evaluated at x; `refs` (yd, ẏd, ÿd, yd‴) and `d` replace the signals when given.
#[pyfunction]
#[pyo3(signature = (numbers, texts, tables, t, x, refs=None, d=None))]
#[allow(clippy::too_many_arguments)]
fn servo_rhs(
    numbers: &Bound<'_, PyDict>,
    texts: &Bound<'_, PyDict>,
    tables: &Bound<'_, PyDict>,
    t: f64,
    x: Vec<f64>,
    refs: Option<[f64; 4]>,
    d: Option<f64>,
) -> PyResult<(Vec<f64>, f64)> {
    let c = servo_config(numbers, texts, tables)?;
    let x = state(x)?;
    let inputs = match (refs, d) {
        (None, None) => None,
        (Some(r), Some(d)) => Some((r, d)),
        _ => return Err(PyValueError::new_err("give both refs and d, or neither")),
    };
    let (dx, u) = closed_loop_rhs(&c, t, &x, inputs);
    Ok((dx.to_vec(), u))
}

/// x as the closed loop's state vector (SERVO_STATES order), or a clear error.
fn state(x: Vec<f64>) -> PyResult<[f64; NX]> {
    x.try_into().map_err(|v: Vec<f64>| {
        PyValueError::new_err(format!("x has {} entries, not {NX}", v.len()))
    })
}

/// The plant's derivatives at (t, x) (x in the order of SERVO_STATES) with u held and load
/// force d; the controller states' entries are 0.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn servo_plant_rhs(
    numbers: &Bound<'_, PyDict>,
    texts: &Bound<'_, PyDict>,
    tables: &Bound<'_, PyDict>,
    t: f64,
    x: Vec<f64>,
    u: f64,
    d: f64,
) -> PyResult<Vec<f64>> {
    let c = servo_config(numbers, texts, tables)?;
    Ok(plant_rhs(&c, t, &state(x)?, u, d).to_vec())
}

/// (u, rates, refs): the law from the measurements meas = (y, load pressure, x2) and the controller
/// states in x, with the reference refs = (yd, ẏd, ÿd, yd‴) (None: the scenario's at t); u before the limit and the
/// controller states' rates (the other entries 0) and the reference it used.
#[pyfunction]
#[pyo3(signature = (numbers, texts, tables, t, x, meas, refs=None))]
fn servo_law(
    numbers: &Bound<'_, PyDict>,
    texts: &Bound<'_, PyDict>,
    tables: &Bound<'_, PyDict>,
    t: f64,
    x: Vec<f64>,
    meas: [f64; 3],
    refs: Option<[f64; 4]>,
) -> PyResult<(f64, Vec<f64>, [f64; 4])> {
    let c = servo_config(numbers, texts, tables)?;
    let (u, rates, used) = law_at_sample(&c, t, &state(x)?, meas, refs);
    Ok((u, rates.to_vec(), used))
}

/// The loop in measurement form at (t, x) with u held and load force d, differentiated in the
/// core (ehcore::solve::jacobian): a dict with the plant's and the observers' state names and
/// the matrices a, bu, bd, cm, km, ko, kr, gm, go, gr.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn servo_linearization<'py>(
    py: Python<'py>,
    numbers: &Bound<'py, PyDict>,
    texts: &Bound<'py, PyDict>,
    tables: &Bound<'py, PyDict>,
    t: f64,
    x: Vec<f64>,
    u: f64,
    d: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let c = servo_config(numbers, texts, tables)?;
    let l = servo_linear(&c, t, &state(x)?, u, d);
    let out = PyDict::new(py);
    let names = |v: &[usize]| v.iter().map(|&i| STATES[i]).collect::<Vec<_>>();
    out.set_item("plant", names(&l.plant))?;
    out.set_item("obs", names(&l.obs))?;
    for (k, m) in [
        ("a", &l.a),
        ("bu", &l.bu),
        ("bd", &l.bd),
        ("cm", &l.cm),
        ("km", &l.km),
        ("ko", &l.ko),
        ("kr", &l.kr),
        ("gm", &l.gm),
        ("go", &l.go),
        ("gr", &l.gr),
    ] {
        out.set_item(k, to_numpy(py, m))?;
    }
    Ok(out)
}

/// (x3, xv, u, state): the step-size guidance's operating point (load pressure, spool opening,
/// the held u that opens it) and the closed loop's state there (SERVO_STATES order); with `x3`
/// and `xv` given, the state at those instead.
#[pyfunction]
#[pyo3(signature = (numbers, texts, tables, x3=None, xv=None))]
fn servo_operating_point(
    numbers: &Bound<'_, PyDict>,
    texts: &Bound<'_, PyDict>,
    tables: &Bound<'_, PyDict>,
    x3: Option<f64>,
    xv: Option<f64>,
) -> PyResult<(f64, f64, f64, Vec<f64>)> {
    let c = servo_config(numbers, texts, tables)?;
    let o = ServoOptions::from_config(&c);
    let (x3, xv) = (x3.unwrap_or(o.x3), xv.unwrap_or(o.xv));
    let (x, u) = bare_state(&c, x3, xv);
    Ok((x3, xv, u, x.to_vec()))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(servo_linearization, m)?)?;
    m.add_function(wrap_pyfunction!(servo_operating_point, m)?)?;
    m.add("SERVO_STATES", STATES.to_vec())?;
    m.add_function(wrap_pyfunction!(servo_loop_matrices, m)?)?;
    m.add_function(wrap_pyfunction!(servo_sampled_map, m)?)?;
    m.add_function(wrap_pyfunction!(servo_rhs, m)?)?;
    m.add_function(wrap_pyfunction!(servo_plant_rhs, m)?)?;
    m.add_function(wrap_pyfunction!(servo_law, m)?)?;
    Ok(())
}
