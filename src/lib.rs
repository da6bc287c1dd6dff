//! Thin pyo3 bindings over ehcore: configuration in, numpy arrays out, the GIL released while
//! Rust runs. This file only registers; conversion is in `convert`, threads in `threads`, the
//! models in `servo` and `circuit`.

mod circuit;
mod convert;
mod law;
mod linear;
mod network;
mod servo;
mod threads;

use ehcore::status::{self, ModelKind, Status};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The text of status `code` for `model` ("servo" or "circuit").
#[pyfunction]
fn status_text(model: &str, code: i64) -> PyResult<&'static str> {
    let kind = match model {
        "servo" => ModelKind::Servo,
        "circuit" => ModelKind::Circuit,
        _ => {
            return Err(PyValueError::new_err(format!(
                "unknown model {model:?}: expected \"servo\" or \"circuit\""
            )))
        }
    };
    u8::try_from(code)
        .ok()
        .and_then(|c| Status::from_code(kind, c))
        .map(Status::text)
        .ok_or_else(|| PyValueError::new_err(format!("no status {code} for the {model}")))
}

/// What this extension is and which compiled loop this CPU runs (a batch's, `LANES` lanes).
#[pyfunction]
fn build_info(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("version", env!("CARGO_PKG_VERSION"))?;
    d.set_item("commit", env!("EHPY_COMMIT"))?;
    d.set_item("target_arch", std::env::consts::ARCH)?;
    d.set_item("target_features", ehcore::cpu::compiled_features())?;
    d.set_item(
        "simd_path",
        ehcore::cpu::simd_path(ehcore::batch::LANES).name(),
    )?;
    Ok(d)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("LANES", ehcore::batch::LANES)?;
    m.add("STATUS", status::table())?;
    m.add_function(wrap_pyfunction!(status_text, m)?)?;
    m.add_function(wrap_pyfunction!(build_info, m)?)?;
    servo::register(m)?;
    circuit::register(m)?;
    linear::register(m)?;
    law::register(m)?;
    network::register(m)?;
    Ok(())
}
