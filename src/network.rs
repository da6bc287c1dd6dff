//! Bindings for networks (ehcore::network): the plan dict in, numpy arrays out, the GIL
//! released while Rust runs, Ctrl-C as for the other models.

use ehcore::batch::network::run_network_batch;
use ehcore::batch::BatchError;
use ehcore::common::table::Table;
use ehcore::network::*;
use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyKeyboardInterrupt, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

fn bad(msg: String) -> PyErr {
    PyValueError::new_err(msg)
}

fn item<'py>(d: &Bound<'py, PyDict>, key: &str, at: &str) -> PyResult<Bound<'py, PyAny>> {
    d.get_item(key)?
        .ok_or_else(|| bad(format!("plan: {at}{key} is missing")))
}

fn num(d: &Bound<'_, PyDict>, key: &str, at: &str) -> PyResult<f64> {
    item(d, key, at)?
        .extract::<f64>()
        .map_err(|_| bad(format!("plan: {at}{key} must be a number")))
}

fn text(d: &Bound<'_, PyDict>, key: &str, at: &str) -> PyResult<String> {
    item(d, key, at)?
        .extract::<String>()
        .map_err(|_| bad(format!("plan: {at}{key} must be a text")))
}

fn dict<'py>(v: &Bound<'py, PyAny>, at: &str) -> PyResult<Bound<'py, PyDict>> {
    v.cast::<PyDict>()
        .cloned()
        .map_err(|_| bad(format!("plan: {at} must be a dict")))
}

fn signal(v: &Bound<'_, PyAny>, at: &str) -> PyResult<Signal> {
    let d = dict(v, at)?;
    let at = format!("{at}.");
    match text(&d, "kind", &at)?.as_str() {
        "const" => Ok(Signal::Const(num(&d, "value", &at)?)),
        "table" => {
            let t: Vec<f64> = item(&d, "t", &at)?
                .extract()
                .map_err(|_| bad(format!("plan: {at}t must be a list of numbers")))?;
            let v: Vec<f64> = item(&d, "v", &at)?
                .extract()
                .map_err(|_| bad(format!("plan: {at}v must be a list of numbers")))?;
            Table::new(t, v)
                .map(Signal::Table)
                .map_err(|e| bad(format!("plan: {at}: {e}")))
        }
        "sine" => Ok(Signal::Sine {
            amplitude: num(&d, "amplitude", &at)?,
            frequency: num(&d, "frequency", &at)?,
            offset: num(&d, "offset", &at)?,
        }),
        k => Err(bad(format!(
            "plan: {at}kind = {k:?}: expected \"const\", \"table\" or \"sine\""
        ))),
    }
}

fn list<'py>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Vec<Bound<'py, PyAny>>> {
    let v = item(d, key, "")?;
    let l = v
        .cast::<PyList>()
        .map_err(|_| bad(format!("plan: {key} must be a list")))?;
    Ok(l.iter().collect())
}

/// The plan dict (see python/ehpy/_core.pyi) as ehcore's [`Plan`].
fn parse_plan(plan: &Bound<'_, PyDict>) -> PyResult<Plan> {
    let f = dict(&item(plan, "fluid", "")?, "fluid")?;
    let fluid = Fluid {
        beta_e: num(&f, "beta_e", "fluid.")?,
        rho: num(&f, "rho", "fluid.")?,
        p_ref: num(&f, "p_ref", "fluid.")?,
    };
    let mut nodes = Vec::new();
    for (i, n) in list(plan, "nodes")?.iter().enumerate() {
        let at = format!("nodes[{i}].");
        let d = dict(n, &at)?;
        let kind = match text(&d, "kind", &at)?.as_str() {
            "volume" => NodeKind::Volume,
            "algebraic" => NodeKind::Algebraic,
            "fixed" => NodeKind::Fixed,
            k => {
                return Err(bad(format!(
                    "plan: {at}kind = {k:?}: expected \"volume\", \"algebraic\" or \"fixed\""
                )))
            }
        };
        let pressure = match d.get_item("pressure")? {
            Some(p) if !p.is_none() => Some(signal(&p, &format!("{at}pressure"))?),
            _ => None,
        };
        nodes.push(NodeSpec {
            name: text(&d, "name", &at)?,
            kind,
            volume: num(&d, "volume", &at)?,
            p0: num(&d, "p0", &at)?,
            beta_e: num(&d, "beta_e", &at)?,
            pressure,
        });
    }
    let mut mech = Vec::new();
    for (i, m) in list(plan, "mech")?.iter().enumerate() {
        let at = format!("mech[{i}].");
        let d = dict(m, &at)?;
        let kind = match text(&d, "kind", &at)?.as_str() {
            "translation" => MechKind::Translation,
            "rotation" => MechKind::Rotation,
            k => {
                return Err(bad(format!(
                    "plan: {at}kind = {k:?}: expected \"translation\" or \"rotation\""
                )))
            }
        };
        mech.push(MechSpec {
            name: text(&d, "name", &at)?,
            kind,
        });
    }
    let mut comps = Vec::new();
    for (i, c) in list(plan, "components")?.iter().enumerate() {
        let at = format!("components[{i}].");
        let d = dict(c, &at)?;
        let name = text(&d, "name", &at)?;
        let mut spec = CompSpec {
            kind: text(&d, "type", &at)?,
            name,
            ports: Vec::new(),
            num: Vec::new(),
            sig: Vec::new(),
        };
        for (k, v) in dict(&item(&d, "ports", &at)?, &format!("{at}ports"))?.iter() {
            let k: String = k.extract()?;
            let v = v
                .extract::<usize>()
                .map_err(|_| bad(format!("plan: {at}ports.{k} must be a node index")))?;
            spec.ports.push((k, v));
        }
        for (k, v) in dict(&item(&d, "num", &at)?, &format!("{at}num"))?.iter() {
            let k: String = k.extract()?;
            let v = v
                .extract::<f64>()
                .map_err(|_| bad(format!("plan: {at}num.{k} must be a number")))?;
            spec.num.push((k, v));
        }
        for (k, v) in dict(&item(&d, "sig", &at)?, &format!("{at}sig"))?.iter() {
            let k: String = k.extract()?;
            let s = signal(&v, &format!("{at}sig.{k}"))?;
            spec.sig.push((k, s));
        }
        comps.push(spec);
    }
    let s = dict(&item(plan, "sim", "")?, "sim")?;
    let method = match text(&s, "method", "sim.")?.as_str() {
        "euler" => NetMethod::Euler,
        "rk4" => NetMethod::Rk4,
        m => {
            return Err(bad(format!(
                "sim.method = {m:?}: a network runs \"euler\" or \"rk4\""
            )))
        }
    };
    let save_every = item(&s, "save_every", "sim.")?
        .extract::<usize>()
        .map_err(|_| bad("sim.save_every: must be an integer >= 1".into()))?;
    let sim = NetSim {
        dt: num(&s, "dt", "sim.")?,
        t_end: num(&s, "t_end", "sim.")?,
        method,
        save_every,
        t_skip: num(&s, "t_skip", "sim.")?,
        p_min: num(&s, "p_min", "sim.")?,
        p_max: num(&s, "p_max", "sim.")?,
    };
    Ok(Plan {
        fluid,
        nodes,
        mech,
        comps,
        sim,
    })
}

fn compile(plan: &Bound<'_, PyDict>) -> PyResult<Network> {
    Network::new(&parse_plan(plan)?).map_err(bad)
}

/// Checks a plan as the core compiles it; returns its states, algebraic nodes, signals and
/// the nodes solved in closed form. Raises ValueError (one line) when the network cannot run.
#[pyfunction]
fn network_check<'py>(py: Python<'py>, plan: &Bound<'py, PyDict>) -> PyResult<Bound<'py, PyDict>> {
    let net = compile(plan)?;
    let d = PyDict::new(py);
    d.set_item("states", net.states.clone())?;
    let alg: Vec<String> = net.alg.iter().map(|&n| net.node_names[n].clone()).collect();
    d.set_item("algebraic", alg)?;
    d.set_item("signals", net.signals.clone())?;
    d.set_item("eliminated", net.eliminated())?;
    Ok(d)
}

/// The result dict of `n` runs: t, signals {name: (n, T)}, status, t_stop, message.
fn result<'py>(
    py: Python<'py>,
    net: &Network,
    n: usize,
    times: Vec<f64>,
    traj: Vec<f64>,
    ended: &[ehcore::network::run::Ended],
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let nt = times.len();
    let ns = net.signals.len();
    d.set_item("t", PyArray1::from_vec(py, times))?;
    let sigs = PyDict::new(py);
    for (s, name) in net.signals.iter().enumerate() {
        let mut a = Array2::<f64>::zeros((n, nt));
        for r in 0..n {
            let o = r * ns * nt + s * nt;
            a.row_mut(r)
                .as_slice_mut()
                .expect("row-major")
                .copy_from_slice(&traj[o..o + nt]);
        }
        sigs.set_item(name, a.into_pyarray(py))?;
    }
    d.set_item("signals", sigs)?;
    let status: Array1<i32> = ended.iter().map(|e| e.status as i32).collect();
    d.set_item("status", status.into_pyarray(py))?;
    let t_stop: Array1<f64> = ended.iter().map(|e| e.t_stop).collect();
    d.set_item("t_stop", t_stop.into_pyarray(py))?;
    let msg: Vec<String> = ended.iter().map(|e| e.message.clone()).collect();
    d.set_item("message", msg)?;
    Ok(d)
}

/// One run of the plan; the result dict with n = 1. Raises ValueError for a plan the core
/// refuses and KeyboardInterrupt on Ctrl-C.
#[pyfunction]
fn network_run<'py>(py: Python<'py>, plan: &Bound<'py, PyDict>) -> PyResult<Bound<'py, PyDict>> {
    let net = compile(plan)?;
    let weight = 4.0 * (1 + net.comps_len()) as f64;
    let inline = net.sim.n_steps() as f64 * weight <= crate::threads::INLINE_STEPS;
    let (t, traj, e) =
        crate::threads::run_detached(py, None, inline, |cancel, _| net.run_one(cancel))?;
    if e.status == ehcore::status::Status::Cancelled.code() {
        return Err(PyKeyboardInterrupt::new_err("network run cancelled"));
    }
    result(py, &net, 1, t, traj, &[e])
}

/// n runs of the plan, run i with row i of `values` for `keys` (network.COMP.PARAM,
/// node.NODE.volume|p0|beta_e, fluid.beta_e|rho|p_ref), on `threads` threads (None: one per
/// core), the GIL released. A run the structure cannot take has status 3 and its message; an
/// unknown key raises ValueError, Ctrl-C KeyboardInterrupt.
#[pyfunction]
#[pyo3(signature = (plan, keys, values, threads=None))]
fn network_batch<'py>(
    py: Python<'py>,
    plan: &Bound<'py, PyDict>,
    keys: Vec<String>,
    values: PyReadonlyArray2<'py, f64>,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyDict>> {
    let net = compile(plan)?;
    let (n, vals) = crate::convert::batch_values(&values, keys.len())?;
    let bytes = (n * net.signals.len() * net.sim.n_saved()) as f64 * 8.0;
    if bytes > 3e10 {
        return Err(bad(format!(
            "the batch would hold {:.1} GB of signals: raise sim.save_every or split it",
            bytes / 1e9
        )));
    }
    let pool = crate::threads::pool(threads)?;
    let out = crate::threads::run_detached(py, None, false, |cancel, done| {
        pool.install(|| run_network_batch(&net, &keys, &vals, n, cancel, done))
    })?;
    let out = match out {
        Ok(o) => o,
        Err(BatchError::Cancelled) => {
            return Err(PyKeyboardInterrupt::new_err("network batch cancelled"))
        }
        Err(BatchError::Invalid(m)) => return Err(bad(m)),
    };
    result(py, &net, n, out.times, out.traj, &out.ended)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(network_check, m)?)?;
    m.add_function(wrap_pyfunction!(network_run, m)?)?;
    m.add_function(wrap_pyfunction!(network_batch, m)?)?;
    Ok(())
}
