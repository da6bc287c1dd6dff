//! Run configuration: numeric parameter groups (addressable by dotted key, gathered into lanes)
//! and the structural choices that every run of a lane group shares.

use crate::common::table::Table;
use crate::lanes::V;

macro_rules! params {
    ($(#[$doc:meta])* $name:ident, $prefix:literal { $($f:ident = $def:expr),* $(,)? }) => {
        $(#[$doc])*
        #[derive(Clone, Copy, Debug, PartialEq)]
        pub struct $name<T = f64> { $(pub $f: T),* }

        impl Default for $name<f64> {
            fn default() -> Self { Self { $($f: $def),* } }
        }

        impl $name<f64> {
            pub const PREFIX: &'static str = $prefix;
            pub const FIELDS: &'static [&'static str] = &[$(stringify!($f)),*];
            pub fn set(&mut self, field: &str, v: f64) -> bool {
                match field { $(stringify!($f) => { self.$f = v; true })* _ => false }
            }
            pub fn get(&self, field: &str) -> Option<f64> {
                match field { $(stringify!($f) => Some(self.$f),)* _ => None }
            }
            pub fn values(&self) -> impl Iterator<Item = (&'static str, f64)> + '_ {
                [$((stringify!($f), self.$f)),*].into_iter()
            }
            pub fn gather<const L: usize>(src: [&Self; L]) -> $name<V<L>> {
                $name { $($f: V(core::array::from_fn(|i| src[i].$f))),* }
            }
        }
    };
}

params!(
    /// Servo plant (docs/model.md) (the truth being simulated).
    Plant, "plant" {
        m = 10.0, k = 50.0, b = 1000.0, ap = 4.812e-4, beta_e = 1.8e9, vt = 6.2e-5,
        ctl = 2.48815e-14, w = 5.2e-3, rho = 840.0, cd = 0.6, kv = 1.33e-5, ps = 12e6,
        u_max = f64::INFINITY, valve_tau = 0.0, x0_1 = 0.0, x0_2 = 0.0, x0_3 = 0.0,
        // two-chamber cylinder (docs/model.md); 0 (areas, volumes) or < 0 (pressures): derived
        aa = 0.0, ab = 0.0, va0 = 0.0, vb0 = 0.0, pt = 0.0, cil = 1.65815e-14, cel = 1.66e-14,
        pa0 = -1.0, pb0 = -1.0,
        // smoothed Stribeck friction
        fc = 0.0, fs = 0.0, vs = 1e-3, v_eps = 1e-4,
        // second-order servo valve (0: off) and the spool's stroke limit
        valve_wn = 0.0, valve_zeta = 0.7, xv_max = f64::INFINITY,
        // end stops
        x_min = f64::NEG_INFINITY, x_max = f64::INFINITY, stop_k = 1e9, stop_b = 1e5,
        stop_delta = 1e-4,
    }
);

params!(
    /// The plant model the controller and observers are designed on (nominal plant).
    Model, "controller.model" {
        m = 10.0, k = 50.0, b = 1000.0, ap = 4.812e-4, beta_e = 1.8e9, vt = 6.2e-5,
        ctl = 2.48815e-14, w = 5.2e-3, rho = 840.0, cd = 0.6, kv = 1.33e-5, ps = 12e6,
    }
);

params!(
    /// Controller and observer gains (backstepping, DOBs, Levant, PID).
    Gains, "controller" {
        k1 = 350.0, k2 = 1700.0, k3 = 130.0, l0 = 1490.0, l3 = 0.0, levant_l = 50.0,
        eps = 1e-3, kp = 5000.0, ki = 2e5, kd = 0.0, tf = 1e-3, kaw = 1.0,
    }
);

params!(
    /// Reference signal parameters (docs/model.md); which are used depends on the kind.
    Reference, "reference" {
        amplitude = 0.02, frequency = 0.5, offset = 0.0, phase = 0.0,
        from = 0.0, to = 0.01, t0 = 0.0, duration = 0.5, value = 0.0, omega = 50.0,
    }
);

params!(
    /// offset + amplitude·sin(2πf·t + phase) + step after step_time.
    Disturbance, "disturbance" {
        offset = 200.0, amplitude = 100.0, frequency = 1.0, phase = 0.0, step = 0.0,
        step_time = 0.0,
    }
);

params!(
    /// Sensor noise on the measured position.
    Noise, "noise" { position_std = 0.0, position_bound = 0.0, position_quant = 0.0 }
);

params!(
    /// Supply pump of the pump-fed servo (docs/model.md); flow from the table, scaled by q_scale.
    Pump, "pump" { c2 = 8.333333333333333e-11, vs = 1e-3, beta = 1.8e9, q_scale = 1.0 }
);

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    Euler,
    Rk4,
    Implicit,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ControllerKind {
    BacksteppingDob,
    Backstepping,
    Pid,
    None,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RefKind {
    Sine,
    SmoothStep,
    Constant,
    Filtered,
}

/// The true plant's cylinder (docs/model.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cylinder {
    /// the paper's load-pressure model (x3)
    LoadPressure,
    /// chamber pressures pA, pB
    TwoChamber,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SupplyModel {
    Constant,
    Pump,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Sim {
    pub t_end: f64,
    pub dt: f64,
    pub method: Method,
    pub save_every: usize,
    pub control_period: f64,
    pub t_skip: f64,
}

impl Default for Sim {
    fn default() -> Self {
        Self {
            t_end: 2.0,
            dt: 1e-5,
            method: Method::Rk4,
            save_every: 10,
            control_period: 0.0,
            t_skip: 0.5,
        }
    }
}

impl Sim {
    pub fn n_steps(&self) -> usize {
        (self.t_end / self.dt).round() as usize
    }
    pub fn n_saved(&self) -> usize {
        self.n_steps() / self.save_every + 1
    }
    /// Checks the grid: t_end a whole number of steps of dt, save_every >= 1, not absurdly long.
    pub fn validate_grid(&self) -> Result<(), String> {
        let s = self;
        if s.save_every == 0 {
            return Err("sim.save_every = 0: must be an integer >= 1".into());
        }
        let n = s.t_end / s.dt;
        if (n - n.round()).abs() > 1e-6 * n.max(1.0) || n.round() < 1.0 {
            return Err(format!(
                "sim.t_end = {} is not a multiple of sim.dt = {}",
                s.t_end, s.dt
            ));
        }
        if n.round() > 1e10 {
            return Err(format!(
                "sim.t_end / sim.dt = {n:.3e} steps: more than 1e10"
            ));
        }
        Ok(())
    }

    /// Steps per controller sample (0 = continuous).
    pub fn control_steps(&self) -> usize {
        if self.control_period > 0.0 {
            (self.control_period / self.dt).round() as usize
        } else {
            0
        }
    }
}

/// Choices shared by every run of a lane group.
#[derive(Clone, Debug, PartialEq)]
pub struct Structure {
    pub controller: ControllerKind,
    pub measured_velocity: bool,
    pub levant_order: u8,
    pub reference: RefKind,
    pub reference_table: Table,
    pub u_table: Table,
    pub supply: SupplyModel,
    /// Controller divides by sqrt(ps − sgn·x3) with the measured supply instead of the nominal.
    pub supply_measured: bool,
    pub pump_flow: Table,
    pub cylinder: Cylinder,
    /// two-chamber volumes held at va0, vb0 (`plant.volume = "constant"`)
    pub volume_constant: bool,
    /// `sim.delay`: the law sees the measurements of this many control periods ago.
    pub delay: usize,
}

impl Default for Structure {
    fn default() -> Self {
        Self {
            controller: ControllerKind::BacksteppingDob,
            measured_velocity: false,
            levant_order: 1,
            reference: RefKind::Sine,
            reference_table: Table::constant(0.0),
            u_table: Table::constant(0.0),
            supply: SupplyModel::Constant,
            supply_measured: false,
            pump_flow: Table::constant(1e-3),
            cylinder: Cylinder::LoadPressure,
            volume_constant: false,
            delay: 0,
        }
    }
}

/// One servo run, fully specified.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct ServoConfig {
    pub plant: Plant,
    pub model: Model,
    pub gains: Gains,
    pub reference: Reference,
    pub disturbance: Disturbance,
    pub flow_disturbance: Disturbance,
    pub noise: Noise,
    pub pump: Pump,
    pub seed: u64,
    pub sim: Sim,
    pub structure: Structure,
}

/// Keys of `Sim` and the seed: numeric, but changing them changes the grid, not a lane.
/// Numeric keys that take whole numbers.
/// The longest `sim.delay` [control periods]: the linearised loop carries each delayed sample
/// as a state, so its analysis grows with the delay (at 20 it answers within seconds).
pub const MAX_DELAY: usize = 20;

pub const INTEGER_KEYS: &[&str] = &[
    "controller.levant_order",
    "noise.seed",
    "sim.save_every",
    "sim.delay",
];

/// A numeric key's lower bound.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Bound {
    None,
    /// v >= the bound
    AtLeast(f64),
    /// v > the bound
    Above(f64),
}

/// One numeric key of the servo: its default and the range the checks accept.
#[derive(Clone, Debug, PartialEq)]
pub struct KeySchema {
    pub key: String,
    pub default: f64,
    pub lower: Bound,
    /// inclusive (∞: none)
    pub upper: f64,
    pub integer: bool,
}

pub const SIM_KEYS: &[&str] = &[
    "sim.t_end",
    "sim.dt",
    "sim.save_every",
    "sim.control_period",
    "sim.t_skip",
    "sim.delay",
    "noise.seed",
];

impl ServoConfig {
    /// The built-in `lab-servo` scenario (its file in the Python package,
    /// `scenarios/lab-servo.toml`) as keys on `paper`: what the core's own tests and examples
    /// run as the lab plant.
    pub fn lab_servo() -> Self {
        let mut cfg = Self::paper();
        cfg.set_str("plant.cylinder", "two-chamber")
            .expect("a lab-servo key");
        cfg.set_str("plant.volume", "varying")
            .expect("a lab-servo key");
        for (k, v) in [
            ("sim.control_period", 1e-4),
            ("sim.delay", 1.0),
            ("plant.ap", 4.9087e-4),
            ("plant.aa", 4.9087e-4),
            ("plant.ab", 2.8981e-4),
            ("plant.va0", 3.4544e-5),
            ("plant.vb0", 2.4491e-5),
            ("plant.vt", 5.9035e-5),
            ("plant.pt", 0.0),
            ("plant.cil", 1.65815e-14),
            ("plant.cel", 1.66e-14),
            ("plant.valve_wn", 942.5),
            ("plant.valve_zeta", 0.7),
            ("plant.u_max", 10.0),
            ("plant.fc", 60.0),
            ("plant.fs", 90.0),
            ("plant.vs", 5e-3),
            ("plant.v_eps", 1e-4),
            ("plant.x_min", -0.05),
            ("plant.x_max", 0.05),
            ("plant.stop_k", 1e9),
            ("plant.stop_b", 1e5),
            ("plant.stop_delta", 1e-4),
            ("controller.model.ap", 4.9087e-4),
            ("controller.model.vt", 5.9035e-5),
            ("noise.position_quant", 1.5259e-6),
        ] {
            cfg.set(k, v).expect("a lab-servo key");
        }
        cfg
    }

    pub fn paper() -> Self {
        Self {
            flow_disturbance: Disturbance {
                offset: 0.0,
                amplitude: 0.0,
                ..Disturbance::default()
            },
            ..Self::default()
        }
    }

    /// Sets a numeric parameter by its dotted key (`plant.m`, `controller.model.beta_e`, …).
    pub fn set(&mut self, key: &str, v: f64) -> Result<(), String> {
        let ok = if let Some(f) = key.strip_prefix("controller.model.") {
            self.model.set(f, v)
        } else if let Some((group, f)) = key.split_once('.') {
            match group {
                "plant" => self.plant.set(f, v),
                "controller" => match f {
                    "levant_order" => {
                        self.structure.levant_order = v as u8;
                        v == 1.0 || v == 2.0
                    }
                    _ => self.gains.set(f, v),
                },
                "reference" => self.reference.set(f, v),
                "disturbance" => self.disturbance.set(f, v),
                "flow_disturbance" => self.flow_disturbance.set(f, v),
                "noise" => match f {
                    "seed" => {
                        self.seed = v as u64;
                        v >= 0.0 && v.fract() == 0.0
                    }
                    _ => self.noise.set(f, v),
                },
                "pump" => self.pump.set(f, v),
                "sim" => match f {
                    "t_end" => {
                        self.sim.t_end = v;
                        true
                    }
                    "dt" => {
                        self.sim.dt = v;
                        true
                    }
                    "save_every" => {
                        self.sim.save_every = v as usize;
                        v >= 1.0 && v.fract() == 0.0
                    }
                    "control_period" => {
                        self.sim.control_period = v;
                        true
                    }
                    "t_skip" => {
                        self.sim.t_skip = v;
                        true
                    }
                    "delay" => {
                        self.structure.delay = v as usize;
                        v >= 0.0 && v.fract() == 0.0 && v <= MAX_DELAY as f64
                    }
                    _ => false,
                },
                _ => false,
            }
        } else {
            false
        };
        if ok {
            Ok(())
        } else {
            Err(format!("unknown or invalid numeric key {key} = {v}"))
        }
    }

    pub fn set_str(&mut self, key: &str, v: &str) -> Result<(), String> {
        let s = &mut self.structure;
        let bad = || Err(format!("invalid value {v:?} for {key}"));
        match key {
            "model" => match v {
                "servo" => s.supply = SupplyModel::Constant,
                "pump-fed" => s.supply = SupplyModel::Pump,
                _ => return bad(),
            },
            "sim.method" => {
                self.sim.method = match v {
                    "euler" => Method::Euler,
                    "rk4" => Method::Rk4,
                    "implicit" => Method::Implicit,
                    _ => return bad(),
                }
            }
            "plant.cylinder" => {
                s.cylinder = match v {
                    "load-pressure" => Cylinder::LoadPressure,
                    "two-chamber" => Cylinder::TwoChamber,
                    _ => return bad(),
                }
            }
            "plant.volume" => {
                s.volume_constant = match v {
                    "varying" => false,
                    "constant" => true,
                    _ => return bad(),
                }
            }
            "controller.kind" => {
                s.controller = match v {
                    "backstepping-dob" => ControllerKind::BacksteppingDob,
                    "backstepping" => ControllerKind::Backstepping,
                    "pid" => ControllerKind::Pid,
                    "none" => ControllerKind::None,
                    _ => return bad(),
                }
            }
            "controller.velocity" => {
                s.measured_velocity = match v {
                    "levant" => false,
                    "measured" => true,
                    _ => return bad(),
                }
            }
            "controller.supply" => {
                s.supply_measured = match v {
                    "nominal" => false,
                    "measured" => true,
                    _ => return bad(),
                }
            }
            "reference.kind" => {
                s.reference = match v {
                    "sine" => RefKind::Sine,
                    "smooth-step" => RefKind::SmoothStep,
                    "constant" => RefKind::Constant,
                    "filtered" => RefKind::Filtered,
                    _ => return bad(),
                }
            }
            _ => return Err(format!("unknown text key {key}")),
        }
        Ok(())
    }

    pub fn set_table(&mut self, key: &str, t: Vec<f64>, v: Vec<f64>) -> Result<(), String> {
        let tb = Table::new(t, v).map_err(|e| format!("{key}: {e}"))?;
        match key {
            "reference.table" => self.structure.reference_table = tb,
            "controller.u" => self.structure.u_table = tb,
            "pump.flow" => self.structure.pump_flow = tb,
            _ => return Err(format!("unknown table key {key}")),
        }
        Ok(())
    }

    /// Every numeric value by dotted key (for listing and for round trips).
    pub fn numeric_keys() -> Vec<String> {
        let mut keys = Vec::new();
        let groups: [(&str, &[&str]); 8] = [
            (Plant::PREFIX, Plant::FIELDS),
            (Model::PREFIX, Model::FIELDS),
            (Gains::PREFIX, Gains::FIELDS),
            (Reference::PREFIX, Reference::FIELDS),
            (Disturbance::PREFIX, Disturbance::FIELDS),
            ("flow_disturbance", Disturbance::FIELDS),
            (Noise::PREFIX, Noise::FIELDS),
            (Pump::PREFIX, Pump::FIELDS),
        ];
        for (p, fs) in groups {
            for f in fs {
                keys.push(format!("{p}.{f}"));
            }
        }
        keys.push("controller.levant_order".into());
        keys.extend(SIM_KEYS.iter().map(|s| s.to_string()));
        keys
    }

    /// Reads a numeric parameter by its dotted key (the keys of [`ServoConfig::numeric_keys`]).
    pub fn get(&self, key: &str) -> Option<f64> {
        if let Some(f) = key.strip_prefix("controller.model.") {
            return self.model.get(f);
        }
        let (group, f) = key.split_once('.')?;
        match (group, f) {
            ("plant", _) => self.plant.get(f),
            ("controller", "levant_order") => Some(self.structure.levant_order as f64),
            ("controller", _) => self.gains.get(f),
            ("reference", _) => self.reference.get(f),
            ("disturbance", _) => self.disturbance.get(f),
            ("flow_disturbance", _) => self.flow_disturbance.get(f),
            ("noise", "seed") => Some(self.seed as f64),
            ("noise", _) => self.noise.get(f),
            ("pump", _) => self.pump.get(f),
            ("sim", "t_end") => Some(self.sim.t_end),
            ("sim", "dt") => Some(self.sim.dt),
            ("sim", "save_every") => Some(self.sim.save_every as f64),
            ("sim", "control_period") => Some(self.sim.control_period),
            ("sim", "t_skip") => Some(self.sim.t_skip),
            ("sim", "delay") => Some(self.structure.delay as f64),
            _ => None,
        }
    }

    /// Every numeric key with its default (the paper's value), the lower bound [`set`] and
    /// [`validate`] enforce and whether it is an integer. The bounds are found by asking those
    /// two checks (under the paper's structure and the structures that check more keys), so the
    /// schema cannot disagree with them; bounds between keys (t_skip < t_end, …) are not listed.
    ///
    /// [`set`]: ServoConfig::set
    /// [`validate`]: ServoConfig::validate
    pub fn schema() -> Vec<KeySchema> {
        let paper = ServoConfig::paper();
        let mut bases = vec![paper.clone()];
        for (k, v) in [
            ("model", "pump-fed"),
            ("reference.kind", "smooth-step"),
            ("reference.kind", "filtered"),
        ] {
            let mut c = paper.clone();
            if c.set_str(k, v).is_ok() && c.validate().is_ok() {
                bases.push(c);
            }
        }
        let accepts = |key: &str, v: f64| {
            bases.iter().all(|b| {
                let mut c = b.clone();
                c.set(key, v).is_ok() && c.validate().is_ok()
            })
        };
        Self::numeric_keys()
            .into_iter()
            .map(|key| {
                let default = paper.get(&key).unwrap_or(f64::NAN);
                let integer = INTEGER_KEYS.contains(&key.as_str());
                let (lower, upper) = if integer {
                    let lo = (0..3).map(f64::from).find(|&v| accepts(&key, v));
                    let lo = lo.unwrap_or(f64::NAN);
                    // a delay needs a control period, which the paper's structure has not
                    let up = if key == "sim.delay" {
                        MAX_DELAY as f64
                    } else if accepts(&key, lo + 2.0) {
                        f64::INFINITY
                    } else {
                        lo + 1.0
                    };
                    (Bound::AtLeast(lo), up)
                } else if accepts(&key, -1.0) {
                    (Bound::None, f64::INFINITY)
                } else if accepts(&key, 0.0) {
                    (Bound::AtLeast(0.0), f64::INFINITY)
                } else {
                    (Bound::Above(0.0), f64::INFINITY)
                };
                KeySchema {
                    key,
                    default,
                    lower,
                    upper,
                    integer,
                }
            })
            .collect()
    }

    /// Checks what would make a run meaningless; the message names the key and the value.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |key: &str, v: f64| -> Result<(), String> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{key} = {v}: must be a finite number > 0"))
            }
        };
        let nonneg = |key: &str, v: f64| -> Result<(), String> {
            if v >= 0.0 && !v.is_nan() {
                Ok(())
            } else {
                Err(format!("{key} = {v}: must be >= 0"))
            }
        };
        let p = &self.plant;
        for (k, v) in p.values() {
            let inf_ok = match k {
                "u_max" | "xv_max" => v > 0.0,
                "x_max" => v > 0.0,
                "x_min" => v < 0.0,
                _ => false,
            };
            if v.is_nan() || (v.is_infinite() && !inf_ok) {
                return Err(format!("plant.{k} = {v}: must be a finite number"));
            }
        }
        self.validate_lab_plant()?;
        for (k, v) in [
            ("m", p.m),
            ("ap", p.ap),
            ("beta_e", p.beta_e),
            ("vt", p.vt),
            ("rho", p.rho),
            ("ps", p.ps),
        ] {
            pos(&format!("plant.{k}"), v)?;
        }
        if p.u_max.is_nan() || p.u_max <= 0.0 {
            return Err(format!(
                "plant.u_max = {}: must be > 0 (inf = no limit)",
                p.u_max
            ));
        }
        for (k, v) in [
            ("k", p.k),
            ("b", p.b),
            ("ctl", p.ctl),
            ("w", p.w),
            ("cd", p.cd),
            ("kv", p.kv),
            ("valve_tau", p.valve_tau),
        ] {
            nonneg(&format!("plant.{k}"), v)?;
        }
        let m = &self.model;
        for (k, v) in [
            ("m", m.m),
            ("ap", m.ap),
            ("beta_e", m.beta_e),
            ("vt", m.vt),
            ("rho", m.rho),
            ("ps", m.ps),
            ("cd", m.cd),
            ("w", m.w),
            ("kv", m.kv),
        ] {
            pos(&format!("controller.model.{k}"), v)?;
        }
        for (k, v) in self.gains.values() {
            if !v.is_finite() {
                return Err(format!("controller.{k} = {v}: must be a finite number"));
            }
        }
        for (k, v) in [
            ("levant_l", self.gains.levant_l),
            ("eps", self.gains.eps),
            ("tf", self.gains.tf),
        ] {
            pos(&format!("controller.{k}"), v)?;
        }
        for (k, v) in [
            ("k1", self.gains.k1),
            ("k2", self.gains.k2),
            ("k3", self.gains.k3),
            ("l0", self.gains.l0),
            ("l3", self.gains.l3),
        ] {
            nonneg(&format!("controller.{k}"), v)?;
        }
        for (g, vals) in [
            ("reference", self.reference.values().collect::<Vec<_>>()),
            ("disturbance", self.disturbance.values().collect()),
            ("flow_disturbance", self.flow_disturbance.values().collect()),
            ("noise", self.noise.values().collect()),
            ("pump", self.pump.values().collect()),
        ] {
            for (k, v) in vals {
                if !v.is_finite() {
                    return Err(format!("{g}.{k} = {v}: must be a finite number"));
                }
            }
        }
        nonneg("noise.position_std", self.noise.position_std)?;
        nonneg("noise.position_bound", self.noise.position_bound)?;
        nonneg("noise.position_quant", self.noise.position_quant)?;
        if self.structure.reference == RefKind::SmoothStep {
            pos("reference.duration", self.reference.duration)?;
        }
        if self.structure.reference == RefKind::Filtered {
            pos("reference.omega", self.reference.omega)?;
        }
        if self.structure.supply == SupplyModel::Pump {
            pos("pump.c2", self.pump.c2)?;
            pos("pump.beta", self.pump.beta)?;
            nonneg("pump.vs", self.pump.vs)?;
        }
        let s = &self.sim;
        pos("sim.dt", s.dt)?;
        pos("sim.t_end", s.t_end)?;
        nonneg("sim.control_period", s.control_period)?;
        nonneg("sim.t_skip", s.t_skip)?;
        s.validate_grid()?;
        if s.control_period > 0.0 {
            let c = s.control_period / s.dt;
            if c.round() < 1.0 || (c - c.round()).abs() > 1e-6 * c {
                return Err(format!(
                    "sim.control_period = {} is not a multiple of sim.dt = {}",
                    s.control_period, s.dt
                ));
            }
        }
        if self.structure.delay > 0 && s.control_period <= 0.0 {
            return Err(format!(
                "sim.delay = {}: a delay counts control periods; set sim.control_period > 0",
                self.structure.delay
            ));
        }
        let mut tables = vec![];
        if self.structure.reference == RefKind::Filtered {
            tables.push(("reference.table", &self.structure.reference_table));
        }
        if self.structure.controller == ControllerKind::None {
            tables.push(("controller.u", &self.structure.u_table));
        }
        if self.structure.supply == SupplyModel::Pump {
            tables.push(("pump.flow", &self.structure.pump_flow));
        }
        for (k, tb) in tables {
            if let Some(t) = crate::common::table::off_grid(tb.breakpoints(s.t_end), s.dt) {
                return Err(format!(
                    "{k}: breakpoint t = {t} is not on the time grid i·dt (dt = {}); move it or change sim.dt",
                    s.dt
                ));
            }
        }
        Ok(())
    }
}

impl Plant<f64> {
    /// The two-chamber keys with their derived defaults filled in (docs/model.md):
    /// (aa, ab, va0, vb0, pa0, pb0).
    pub fn chambers(&self) -> (f64, f64, f64, f64, f64, f64) {
        let or = |v: f64, d: f64| if v > 0.0 { v } else { d };
        let aa = or(self.aa, self.ap);
        let ab = or(self.ab, self.ap);
        let va0 = or(self.va0, 0.5 * self.vt);
        let vb0 = or(self.vb0, 0.5 * self.vt);
        let pb0 = if self.pb0 >= 0.0 {
            self.pb0
        } else {
            0.5 * self.ps
        };
        let pa0 = if self.pa0 >= 0.0 {
            self.pa0
        } else {
            ab / aa * pb0
        };
        (aa, ab, va0, vb0, pa0, pb0)
    }
}

impl ServoConfig {
    /// Checks of the richer plant's keys (two-chamber cylinder, friction, valve, stops).
    fn validate_lab_plant(&self) -> Result<(), String> {
        let p = &self.plant;
        let key = |k: &str, v: f64, ok: bool, what: &str| -> Result<(), String> {
            if ok {
                Ok(())
            } else {
                Err(format!("plant.{k} = {v}: {what}"))
            }
        };
        for (k, v) in [
            ("aa", p.aa),
            ("ab", p.ab),
            ("va0", p.va0),
            ("vb0", p.vb0),
            ("pt", p.pt),
            ("cil", p.cil),
            ("cel", p.cel),
            ("fc", p.fc),
            ("fs", p.fs),
            ("valve_wn", p.valve_wn),
            ("stop_k", p.stop_k),
            ("stop_b", p.stop_b),
        ] {
            key(k, v, v >= 0.0, "must be >= 0")?;
        }
        for (k, v) in [
            ("vs", p.vs),
            ("v_eps", p.v_eps),
            ("valve_zeta", p.valve_zeta),
            ("xv_max", p.xv_max),
            ("stop_delta", p.stop_delta),
        ] {
            key(k, v, v > 0.0, "must be > 0")?;
        }
        if p.valve_wn > 0.0 && p.valve_tau > 0.0 {
            return Err(format!(
                "plant.valve_wn = {}: the second-order valve excludes plant.valve_tau = {} (set one of them to 0)",
                p.valve_wn, p.valve_tau
            ));
        }
        if p.x_min >= p.x_max {
            return Err(format!(
                "plant.x_min = {}: must be below plant.x_max = {}",
                p.x_min, p.x_max
            ));
        }
        if self.structure.cylinder == Cylinder::TwoChamber {
            if self.structure.supply == SupplyModel::Pump {
                return Err(
                    "plant.cylinder = \"two-chamber\": not available with model = \"pump-fed\" (the supply model meters one load flow)"
                        .into(),
                );
            }
            let (aa, ab, va0, vb0, pa0, pb0) = p.chambers();
            key(
                "pt",
                p.pt,
                p.pt < p.ps,
                "the tank pressure must be below plant.ps",
            )?;
            if !self.structure.volume_constant {
                if p.x_max.is_finite() && vb0 - ab * p.x_max <= 0.0 {
                    return Err(format!(
                        "plant.x_max = {}: the rod-side volume vb0 − ab·x_max = {:.3e} m³ must stay > 0 up to the stop",
                        p.x_max,
                        vb0 - ab * p.x_max
                    ));
                }
                if p.x_min.is_finite() && va0 + aa * p.x_min <= 0.0 {
                    return Err(format!(
                        "plant.x_min = {}: the cap-side volume va0 + aa·x_min = {:.3e} m³ must stay > 0 down to the stop",
                        p.x_min,
                        va0 + aa * p.x_min
                    ));
                }
                let (va, vb) = (va0 + aa * p.x0_1, vb0 - ab * p.x0_1);
                if va <= 0.0 || vb <= 0.0 {
                    return Err(format!(
                        "plant.x0 = [{}, ..]: a chamber volume at the start is <= 0 (VA = {va:.3e}, VB = {vb:.3e} m³)",
                        p.x0_1
                    ));
                }
            }
            let load = pa0 - ab / aa * pb0;
            // 0 is x0 left out
            if p.x0_3 != 0.0 && (p.x0_3 - load).abs() > 1e-9 * p.ps.abs().max(1.0) {
                return Err(format!(
                    "plant.x0 = [.., .., {}]: with the two-chamber cylinder the load pressure at the start is pa0 − (ab/aa)·pb0 = {load}; set x0's third entry to it or to 0",
                    p.x0_3
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod schema_tests {
    use super::*;

    #[test]
    fn schema_lists_every_key_with_the_checks_bounds() {
        let sc = ServoConfig::schema();
        assert_eq!(sc.len(), ServoConfig::numeric_keys().len());
        let by = |k: &str| sc.iter().find(|s| s.key == k).unwrap().clone();
        assert_eq!(by("plant.m").lower, Bound::Above(0.0));
        assert_eq!(by("plant.k").lower, Bound::AtLeast(0.0));
        assert_eq!(by("reference.offset").lower, Bound::None);
        assert_eq!(by("pump.c2").lower, Bound::Above(0.0));
        let lo = by("controller.levant_order");
        assert!(lo.integer && lo.lower == Bound::AtLeast(1.0) && lo.upper == 2.0);
        assert_eq!(by("sim.save_every").lower, Bound::AtLeast(1.0));
        let d = by("sim.delay");
        assert!(d.integer && d.lower == Bound::AtLeast(0.0) && d.upper == MAX_DELAY as f64);
        let mut c = ServoConfig::lab_servo();
        assert!(c.set("sim.delay", MAX_DELAY as f64).is_ok());
        assert!(c.set("sim.delay", MAX_DELAY as f64 + 1.0).is_err());
        let paper = ServoConfig::paper();
        for s in &sc {
            assert_eq!(Some(s.default), paper.get(&s.key), "{}", s.key);
        }
    }
}
