//! Conversions between Python objects and ehcore's types: configurations and batch overrides
//! in, guidance and statuses out.

use ehcore::common::table::Table;
use ehcore::config::Method;
use ehcore::solve::guidance::{Guidance, ModeKind, Verdict};
use numpy::PyReadonlyArray2;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

/// A configuration in the one convention of both models: three dicts of flat dotted keys,
/// numbers {key: float}, texts {key: str} and tables {key: (t, values)}, as key-value lists.
pub(crate) type FlatConfig = (
    Vec<(String, f64)>,
    Vec<(String, String)>,
    Vec<(String, Table)>,
);

pub(crate) fn flat_config(
    numbers: &Bound<'_, PyDict>,
    texts: &Bound<'_, PyDict>,
    tables: &Bound<'_, PyDict>,
) -> PyResult<FlatConfig> {
    let wrong = |k: &str, what: &str| PyValueError::new_err(format!("{k}: must be {what}"));
    let mut n = Vec::with_capacity(numbers.len());
    for (k, v) in numbers.iter() {
        let k: String = k.extract()?;
        let v = v.extract::<f64>().map_err(|_| wrong(&k, "a number"))?;
        n.push((k, v));
    }
    let mut s = Vec::with_capacity(texts.len());
    for (k, v) in texts.iter() {
        let k: String = k.extract()?;
        let v = v.extract::<String>().map_err(|_| wrong(&k, "a text"))?;
        s.push((k, v));
    }
    let mut t = Vec::with_capacity(tables.len());
    for (k, v) in tables.iter() {
        let k: String = k.extract()?;
        let (tt, vv) = v
            .extract::<(Vec<f64>, Vec<f64>)>()
            .map_err(|_| wrong(&k, "a table (t, values)"))?;
        let table = Table::new(tt, vv).map_err(|e| PyValueError::new_err(format!("{k}: {e}")))?;
        t.push((k, table));
    }
    Ok((n, s, t))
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

pub(crate) fn method_name(m: Method) -> &'static str {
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
