//! Bindings for a law written in Python (ehcore::closed_loop::external): a stepper object that
//! holds N runs, advances them one control period per call with u held, and writes what the
//! law reads into numpy arrays that Python keeps and reuses between calls.

use crate::convert::batch_values;
use crate::servo::servo_config;
use crate::threads::Team;
use ehcore::batch::LANES;
use ehcore::closed_loop::external::{offered, External, MEAS, REFS};
use ehcore::closed_loop::SIGNALS;
use ehcore::config::{Method, ServoConfig, SIM_KEYS};
use ehcore::lanes::V;
use ehcore::metrics::METRICS;
use ehcore::status::Status;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyFloat, PyList};

/// Run-steps per period above which a period is spread over the team (about 50 µs of work;
/// below, a hand-off to the workers costs more than it saves).
const PARALLEL_STEPS: usize = 1_500;

enum Lanes {
    One(Box<External<1>>),
    Wide(Box<External<LANES>>),
}

impl Lanes {
    fn width(&self) -> usize {
        match self {
            Lanes::One(_) => 1,
            Lanes::Wide(_) => LANES,
        }
    }
    fn advance(&mut self, u: &[f64], at: usize) -> bool {
        let get = |l: usize| u.get(at + l).copied().unwrap_or(0.0);
        match self {
            Lanes::One(e) => e.advance(V([get(0)])),
            Lanes::Wide(e) => e.advance(V(core::array::from_fn(get))),
        }
    }
    fn measure(&self, meas: &mut [f64], refs: &mut [f64], stride: usize, at: usize) {
        match self {
            Lanes::One(e) => e.measure(meas, refs, stride, at),
            Lanes::Wide(e) => e.measure(meas, refs, stride, at),
        }
    }
    fn done(&self) -> bool {
        match self {
            Lanes::One(e) => e.done(),
            Lanes::Wide(e) => e.done(),
        }
    }
    fn t(&self) -> f64 {
        match self {
            Lanes::One(e) => e.t(),
            Lanes::Wide(e) => e.t(),
        }
    }
    fn stop(&mut self, status: u8) {
        match self {
            Lanes::One(e) => e.stop([true], status),
            Lanes::Wide(e) => e.stop([true; LANES], status),
        }
    }
    fn finish(&self, m: &mut [f64]) {
        match self {
            Lanes::One(e) => {
                e.finish(m);
            }
            Lanes::Wide(e) => {
                e.finish(m);
            }
        }
    }
    fn traj(&self) -> &[f64] {
        match self {
            Lanes::One(e) => &e.traj,
            Lanes::Wide(e) => &e.traj,
        }
    }
}

/// N servo runs under a law outside the core, one control period per `advance`.
#[pyclass(module = "ehpy._core")]
pub struct ServoStepper {
    groups: Vec<Lanes>,
    n: usize,
    keep: bool,
    scalar: bool,
    n_saved: usize,
    times: Vec<f64>,
    steps_per_period: usize,
    offered: [bool; MEAS.len()],
    meas_buf: Vec<f64>,
    refs_buf: Vec<f64>,
    u_buf: Vec<f64>,
    meas: Py<PyArray2<f64>>,
    refs: Py<PyArray2<f64>>,
    /// with `scalar`: the dicts the law reads, updated in place with floats
    meas_dict: Option<Py<PyDict>>,
    refs_dict: Option<Py<PyDict>>,
    invalid: Vec<(usize, String)>,
    /// threads asked for (None: one per core); the team starts on the first period that
    /// is worth spreading
    threads: usize,
    team: Option<Team>,
}

/// The groups, shared with the team's workers: each worker steps its own groups only.
struct Shared(*mut Lanes);
// SAFETY: every group is touched by exactly one thread per period (`Team::run` hands each part
// out once).
unsafe impl Sync for Shared {}

fn config_for(
    base: &ServoConfig,
    keys: &[String],
    vals: &[f64],
    run: usize,
) -> Result<ServoConfig, String> {
    let mut c = base.clone();
    for (j, key) in keys.iter().enumerate() {
        c.set(key, vals[run * keys.len() + j])?;
    }
    c.validate()?;
    Ok(c)
}

impl ServoStepper {
    fn write_out(&mut self, py: Python<'_>) -> PyResult<()> {
        let stride = self.n;
        let mut at = 0;
        for g in &self.groups {
            g.measure(&mut self.meas_buf, &mut self.refs_buf, stride, at);
            at += g.width();
        }
        if let (Some(md), Some(rd)) = (&self.meas_dict, &self.refs_dict) {
            let (md, rd) = (md.bind(py), rd.bind(py));
            for (k, name) in MEAS.iter().enumerate() {
                if self.offered[k] {
                    md.set_item(*name, PyFloat::new(py, self.meas_buf[k]))?;
                }
            }
            for (k, name) in REFS.iter().enumerate() {
                rd.set_item(*name, PyFloat::new(py, self.refs_buf[k]))?;
            }
        } else {
            let m = self.meas.bind(py);
            // SAFETY: the arrays are owned by this stepper, C-contiguous, and only read by
            // Python between calls (the GIL is held here).
            unsafe { m.as_slice_mut() }
                .map_err(|e| PyValueError::new_err(e.to_string()))?
                .copy_from_slice(&self.meas_buf);
            let r = self.refs.bind(py);
            unsafe { r.as_slice_mut() }
                .map_err(|e| PyValueError::new_err(e.to_string()))?
                .copy_from_slice(&self.refs_buf);
        }
        Ok(())
    }

    fn all_done(&self) -> bool {
        self.groups.iter().all(Lanes::done)
    }
}

#[pymethods]
impl ServoStepper {
    /// `scalar` (one run): the law reads floats from `meas_dict` / `refs_dict`, updated in place;
    /// otherwise it reads rows of the arrays `meas` and `refs`, shape (rows, n).
    #[new]
    #[pyo3(signature = (numbers, texts, tables, keys, values, keep, threads=None, first_index=0, meas_dict=None, refs_dict=None))]
    fn new(
        py: Python<'_>,
        numbers: &Bound<'_, PyDict>,
        texts: &Bound<'_, PyDict>,
        tables: &Bound<'_, PyDict>,
        keys: Vec<String>,
        values: PyReadonlyArray2<'_, f64>,
        keep: bool,
        threads: Option<usize>,
        first_index: u64,
        meas_dict: Option<Bound<'_, PyDict>>,
        refs_dict: Option<Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let base = servo_config(numbers, texts, tables)?;
        base.validate().map_err(PyValueError::new_err)?;
        if base.sim.control_steps() == 0 {
            return Err(PyValueError::new_err(
                "a law written in Python runs at the control period: set sim.control_period > 0 (a multiple of sim.dt)",
            ));
        }
        let (n, vals) = batch_values(&values, keys.len())?;
        for key in &keys {
            if SIM_KEYS.contains(&key.as_str()) && key != "noise.seed"
                || key == "controller.levant_order"
            {
                return Err(PyValueError::new_err(format!(
                    "with a law written in Python, {key} cannot vary within a batch (every run shares the control grid)"
                )));
            }
            base.clone()
                .set(key, 0.0)
                .or_else(|e| {
                    if e.contains("unknown") {
                        Err(e)
                    } else {
                        Ok(())
                    }
                })
                .map_err(PyValueError::new_err)?;
        }
        let scalar = meas_dict.is_some() && refs_dict.is_some();
        if scalar && n != 1 {
            return Err(PyValueError::new_err(
                "scalar measurements need a single run",
            ));
        }
        let lanes = if base.sim.method == Method::Implicit || n < LANES {
            1
        } else {
            LANES
        };
        let mut groups = Vec::new();
        let mut invalid = Vec::new();
        // a measurement is offered when any run has it (a spool lag varied across the batch)
        let mut offer = offered(&base);
        let mut run = 0;
        while run < n {
            let cfgs: Vec<ServoConfig> = (run..run + lanes)
                .map(|r| {
                    if r < n {
                        config_for(&base, &keys, &vals, r).unwrap_or_else(|e| {
                            invalid.push((r, e));
                            base.clone()
                        })
                    } else {
                        base.clone()
                    }
                })
                .collect();
            for c in &cfgs {
                for (o, p) in offer.iter_mut().zip(offered(c)) {
                    *o |= p;
                }
            }
            let runs = |i: usize| (run + i) as u64 + first_index;
            if lanes == 1 {
                groups.push(Lanes::One(Box::new(External::new(
                    [&cfgs[0]],
                    [runs(0)],
                    keep,
                ))));
            } else {
                let arr: [&ServoConfig; LANES] = core::array::from_fn(|i| &cfgs[i]);
                groups.push(Lanes::Wide(Box::new(External::new(
                    arr,
                    core::array::from_fn(runs),
                    keep,
                ))));
            }
            run += lanes;
        }
        let (nm, nr) = (MEAS.len(), REFS.len());
        let meas = Array2::<f64>::zeros((nm, n)).into_pyarray(py).unbind();
        let refs = Array2::<f64>::zeros((nr, n)).into_pyarray(py).unbind();
        let nsave = base.sim.n_saved();
        let se = base.sim.save_every;
        let mut me = Self {
            n,
            keep,
            scalar,
            n_saved: nsave,
            times: (0..nsave).map(|k| (k * se) as f64 * base.sim.dt).collect(),
            steps_per_period: base.sim.control_steps(),
            offered: offer,
            meas_buf: vec![0.0; nm * n],
            refs_buf: vec![0.0; nr * n],
            u_buf: vec![0.0; n],
            meas,
            refs,
            meas_dict: meas_dict.map(Bound::unbind),
            refs_dict: refs_dict.map(Bound::unbind),
            invalid,
            threads: threads
                .unwrap_or_else(|| {
                    std::thread::available_parallelism()
                        .map(|n| n.get())
                        .unwrap_or(1)
                })
                .max(1),
            team: None,
            groups,
        };
        me.write_out(py)?;
        Ok(me)
    }

    /// The measurement rows (shape (rows, n)); `meas_rows` names the offered ones.
    #[getter]
    fn meas<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.meas.bind(py).clone()
    }

    #[getter]
    fn refs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.refs.bind(py).clone()
    }

    /// (name, row) of each measurement the scenario offers.
    #[getter]
    fn meas_rows(&self) -> Vec<(&'static str, usize)> {
        MEAS.iter()
            .enumerate()
            .filter(|(k, _)| self.offered[*k])
            .map(|(k, s)| (*s, k))
            .collect()
    }

    #[getter]
    fn ref_names(&self) -> Vec<&'static str> {
        REFS.to_vec()
    }

    /// The time of the sample the runs wait at.
    #[getter]
    fn t(&self) -> f64 {
        self.groups
            .iter()
            .find(|g| !g.done())
            .map_or(f64::NAN, Lanes::t)
    }

    #[getter]
    fn done(&self) -> bool {
        self.all_done()
    }

    #[getter]
    fn n(&self) -> usize {
        self.n
    }

    /// Holds `u` (a float for every run, or an (n,) float array) for one control period and
    /// steps every run to the next sample. Returns that sample's time, or None when every run
    /// has ended.
    fn advance(&mut self, py: Python<'_>, u: &Bound<'_, PyAny>) -> PyResult<Option<f64>> {
        if let Ok(v) = u.cast::<PyFloat>() {
            let v = v.value();
            self.u_buf.iter_mut().for_each(|x| *x = v);
        } else if let Some(a) = u
            .cast::<PyArray1<f64>>()
            .ok()
            // SAFETY: read once here, with the GIL held, before any Python code can run
            .and_then(|a| unsafe { a.as_slice() }.ok())
            .filter(|a| a.len() == self.n)
        {
            // a float array of the right shape: copied without the borrow checks' bookkeeping
            self.u_buf.copy_from_slice(a);
        } else if let Ok(a) = u.extract::<PyReadonlyArray1<'_, f64>>() {
            let a = a.as_array();
            if a.len() != self.n {
                return Err(PyValueError::new_err(format!(
                    "u has {} values for {} runs",
                    a.len(),
                    self.n
                )));
            }
            for (d, s) in self.u_buf.iter_mut().zip(a.iter()) {
                *d = *s;
            }
        } else if let Ok(v) = u.extract::<f64>() {
            self.u_buf.iter_mut().for_each(|x| *x = v);
        } else {
            return Err(PyTypeError::new_err(format!(
                "u must be a float or a float array of shape ({},), got {}",
                self.n,
                u.get_type().name()?
            )));
        }
        let work = self.n * self.steps_per_period;
        let u_buf = &self.u_buf;
        let n_threads = self.threads.min(self.groups.len());
        if work > PARALLEL_STEPS && n_threads > 1 {
            if self.team.as_ref().map(Team::size) != Some(n_threads) {
                self.team = Some(Team::new(n_threads, self.groups.len())?);
            }
            let team = self.team.as_ref().expect("team just made");
            let shared = Shared(self.groups.as_mut_ptr());
            let job = |k: usize| {
                let sh = &shared;
                // SAFETY: k < len, and the team hands each part to exactly one thread
                let g = unsafe { &mut *sh.0.add(k) };
                let width = g.width();
                g.advance(u_buf, k * width);
            };
            let parts = self.groups.len();
            py.detach(|| team.run(parts, &job));
        } else {
            let groups = &mut self.groups;
            let mut step = || {
                for (k, g) in groups.iter_mut().enumerate() {
                    let w = g.width();
                    g.advance(u_buf, k * w);
                }
            };
            if work > PARALLEL_STEPS {
                py.detach(step);
            } else {
                step();
            }
        }
        if self.all_done() {
            return Ok(None);
        }
        self.write_out(py)?;
        Ok(Some(self.t()))
    }

    /// Ends every run still going at the current sample with `status` (5: the law raised).
    fn stop(&mut self, status: u8) {
        for g in &mut self.groups {
            g.stop(status);
        }
    }

    /// The metrics, the time grid, the kept trajectories and the invalid runs, as
    /// `simulate_servo_batch` returns them.
    fn finish<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let nm = METRICS.len();
        let ns = SIGNALS.len();
        let per = ns * self.n_saved;
        let mut metrics = vec![f64::NAN; self.groups.iter().map(Lanes::width).sum::<usize>() * nm];
        let mut traj = Vec::with_capacity(if self.keep { self.n * per } else { 0 });
        let mut at = 0;
        for g in &self.groups {
            g.finish(&mut metrics[at * nm..(at + g.width()) * nm]);
            if self.keep {
                traj.extend_from_slice(g.traj());
            }
            at += g.width();
        }
        metrics.truncate(self.n * nm);
        traj.truncate(self.n * per);
        for (r, _) in &self.invalid {
            let m = &mut metrics[r * nm..(r + 1) * nm];
            m.iter_mut().for_each(|v| *v = f64::NAN);
            m[12] = Status::Invalid.code() as f64;
            m[13] = 0.0;
            if self.keep {
                traj[r * per..(r + 1) * per]
                    .iter_mut()
                    .for_each(|v| *v = f64::NAN);
            }
        }
        let d = PyDict::new(py);
        let m = Array2::from_shape_vec((self.n, nm), metrics).expect("metrics shape");
        d.set_item("metrics", m.into_pyarray(py))?;
        d.set_item("t", PyArray1::from_vec(py, self.times.clone()))?;
        if self.keep {
            let t =
                Array3::from_shape_vec((self.n, ns, self.n_saved), traj).expect("trajectory shape");
            d.set_item("traj", t.into_pyarray(py))?;
        } else {
            d.set_item("traj", py.None())?;
        }
        d.set_item("invalid", PyList::new(py, self.invalid.clone())?)?;
        d.set_item("scalar", self.scalar)?;
        Ok(d)
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("LAW_MEAS", MEAS.to_vec())?;
    m.add("LAW_REFS", REFS.to_vec())?;
    m.add_class::<ServoStepper>()?;
    Ok(())
}
