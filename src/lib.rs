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

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("LANES", ehcore::batch::LANES)?;
    m.add("STATUS", status::table())?;
    m.add_function(wrap_pyfunction!(status_text, m)?)?;
    servo::register(m)?;
    circuit::register(m)?;
    linear::register(m)?;
    law::register(m)?;
    network::register(m)?;
    Ok(())
}
