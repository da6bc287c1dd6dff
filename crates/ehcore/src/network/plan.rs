//! The plan: a network as the front hands it over, flat and already defaulted. Names are
//! resolved to indices; every numeric parameter is given; every "number or table" parameter
//! is a [`Signal`].

use crate::common::table::Table;

/// A time signal: a constant, a piecewise-linear table (a repeated time is a step), or a sine.
#[derive(Clone, Debug, PartialEq)]
pub enum Signal {
    Const(f64),
    Table(Table),
    /// offset + amplitude·sin(2π·frequency·t), frequency in Hz
    Sine {
        amplitude: f64,
        frequency: f64,
        offset: f64,
    },
}

impl Signal {
    /// The value at t; a table's left limit when `left`.
    #[inline]
    pub fn at(&self, t: f64, left: bool) -> f64 {
        self.at_hint(t, left, &mut 0)
    }

    /// [`Signal::at`] with a table's search starting from the row `hint` (the value does not
    /// depend on it; the last row found is written back).
    #[inline]
    pub fn at_hint(&self, t: f64, left: bool, hint: &mut usize) -> f64 {
        match self {
            Signal::Const(v) => *v,
            Signal::Table(tb) => {
                if left {
                    tb.eval_left(t, hint)
                } else {
                    tb.eval_hint(t, hint)
                }
            }
            Signal::Sine {
                amplitude,
                frequency,
                offset,
            } => offset + amplitude * (2.0 * core::f64::consts::PI * frequency * t).sin(),
        }
    }

    /// Every value it can take is finite (a table's rows, a sine's terms).
    pub fn finite(&self) -> bool {
        match self {
            Signal::Const(v) => v.is_finite(),
            Signal::Table(tb) => tb.v.iter().chain(tb.t.iter()).all(|x| x.is_finite()),
            Signal::Sine {
                amplitude,
                frequency,
                offset,
            } => amplitude.is_finite() && frequency.is_finite() && offset.is_finite(),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NodeKind {
    Volume,
    Algebraic,
    Fixed,
}

#[derive(Clone, Debug, PartialEq)]
pub struct NodeSpec {
    pub name: String,
    /// as the front classified it; the core classifies again from the compliance it counts
    pub kind: NodeKind,
    /// the node's own volume [m³]
    pub volume: f64,
    pub p0: f64,
    pub beta_e: f64,
    /// fixed nodes only
    pub pressure: Option<Signal>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MechKind {
    Translation,
    Rotation,
}

#[derive(Clone, Debug, PartialEq)]
pub struct MechSpec {
    pub name: String,
    pub kind: MechKind,
}

#[derive(Clone, Debug, PartialEq)]
pub struct CompSpec {
    pub name: String,
    /// the component type (`orifice`, `servo-valve`, …)
    pub kind: String,
    /// port name → node index (hydraulic ports) or mechanical node index
    pub ports: Vec<(String, usize)>,
    pub num: Vec<(String, f64)>,
    pub sig: Vec<(String, Signal)>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fluid {
    pub beta_e: f64,
    pub rho: f64,
    pub p_ref: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NetMethod {
    Euler,
    Rk4,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NetSim {
    pub dt: f64,
    pub t_end: f64,
    pub method: NetMethod,
    pub save_every: usize,
    pub t_skip: f64,
    pub p_min: f64,
    pub p_max: f64,
}

impl NetSim {
    pub fn n_steps(&self) -> usize {
        (self.t_end / self.dt).round() as usize
    }
    pub fn n_saved(&self) -> usize {
        self.n_steps() / self.save_every + 1
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    pub fluid: Fluid,
    pub nodes: Vec<NodeSpec>,
    pub mech: Vec<MechSpec>,
    pub comps: Vec<CompSpec>,
    pub sim: NetSim,
}
