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
    /// Servo plant of SPEC §1 (the truth being simulated).
    Plant, "plant" {
        m = 10.0, k = 50.0, b = 1000.0, ap = 4.812e-4, beta_e = 1.8e9, vt = 6.2e-5,
        ctl = 2.48815e-14, w = 5.2e-3, rho = 840.0, cd = 0.6, kv = 1.33e-5, ps = 12e6,
        u_max = f64::INFINITY, valve_tau = 0.0, x0_1 = 0.0, x0_2 = 0.0, x0_3 = 0.0,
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
    /// Reference signal parameters (SPEC §7.3); which are used depends on the kind.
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
    Noise, "noise" { position_std = 0.0, position_bound = 0.0 }
);

params!(
    /// Supply pump of the pump-fed servo (SPEC §6); flow from the table, scaled by q_scale.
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
pub const SIM_KEYS: &[&str] = &[
    "sim.t_end",
    "sim.dt",
    "sim.save_every",
    "sim.control_period",
    "sim.t_skip",
    "noise.seed",
];

impl ServoConfig {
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
            if v.is_nan() || (v.is_infinite() && k != "u_max") {
                return Err(format!("plant.{k} = {v}: must be a finite number"));
            }
        }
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
