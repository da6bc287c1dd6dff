//! The components, one file each, and the one table that lists them ([`REGISTRY`]).
//!
//! A component is built once per network from its [`Inst`] (ports resolved, where its
//! parameters sit in the flat parameter row, its states allocated) and evaluated over lanes
//! through [`Component`]; its laws are the ones in `model/`.

use super::plan::Signal;
use super::{Component, Cx, Edges, GROUND};
use crate::lanes::V;

mod accumulator;
mod branch;
mod check_valve;
mod compensated_pump;
mod cylinder;
mod flow_source;
mod inertia;
mod laminar;
mod line;
mod lpa;
mod mass;
mod motor;
mod orifice;
mod pump;
mod relief_valve;
mod rod;
mod servo_valve;
mod spring_piston;

pub(crate) use branch::Branch;

macro_rules! registry {
    ($($m:ident :: $t:ident),* $(,)?) => {
        /// Every component type: the front's `type` names, their ports and parameters.
        pub const REGISTRY: &[Def] = &[$($m::DEF),*];

        /// A built component, one variant per type: a step dispatches by a match the compiler
        /// sees through, so every law inlines into the lane loop.
        pub(crate) enum AnyComp {
            Branch(Branch),
            $($t($m::$t)),*
        }

        impl From<Branch> for AnyComp {
            fn from(c: Branch) -> Self {
                AnyComp::Branch(c)
            }
        }
        $(impl From<$m::$t> for AnyComp {
            fn from(c: $m::$t) -> Self {
                AnyComp::$t(c)
            }
        })*

        macro_rules! each {
            ($s:expr, $c:ident => $e:expr) => {
                match $s {
                    AnyComp::Branch($c) => $e,
                    $(AnyComp::$t($c) => $e),*
                }
            };
        }

        impl<const L: usize> Component<L> for AnyComp {
            #[inline(always)]
            fn init(&self, prm: &[V<L>], x: &mut [V<L>]) {
                each!(self, c => Component::<L>::init(c, prm, x))
            }
            #[inline(always)]
            fn kinematics(&self, prm: &[V<L>], x: &[V<L>], mx: &mut [V<L>], mv: &mut [V<L>]) {
                each!(self, c => Component::<L>::kinematics(c, prm, x, mx, mv))
            }
            #[inline(always)]
            fn prepare(&self, cx: &Cx<L>, aux: &mut [V<L>]) {
                each!(self, c => c.prepare(cx, aux))
            }
            #[inline(always)]
            fn flows<E: Edges<L>>(&self, cx: &Cx<L>, e: &mut E) {
                each!(self, c => c.flows(cx, e))
            }
            #[inline(always)]
            fn settle(&self, cx: &Cx<L>) -> Option<(usize, V<L>)> {
                each!(self, c => c.settle(cx))
            }
            #[inline(always)]
            fn capacity(&self, cx: &Cx<L>, vol: &mut [V<L>], compl: &mut [V<L>], vmin: &mut V<L>) {
                each!(self, c => c.capacity(cx, vol, compl, vmin))
            }
            #[inline(always)]
            fn forces(&self, cx: &Cx<L>, force: &mut [V<L>], dx: &mut [V<L>]) {
                each!(self, c => c.forces(cx, force, dx))
            }
            #[inline(always)]
            fn mech(&self, cx: &Cx<L>, force: &[V<L>], dx: &mut [V<L>]) {
                each!(self, c => c.mech(cx, force, dx))
            }
            #[inline(always)]
            fn record(&self, cx: &Cx<L>, out: &mut [V<L>]) {
                each!(self, c => c.record(cx, out))
            }
        }
    };
}

// one line per component type
registry! {
    flow_source::FlowSource,
    pump::Pump,
    orifice::Orifice,
    laminar::Laminar,
    servo_valve::ServoValve,
    cylinder::Cylinder,
    lpa::Lpa,
    spring_piston::SpringPiston,
    mass::Mass,
    rod::Rod,
    relief_valve::Relief,
    check_valve::Check,
    accumulator::Accumulator,
    motor::Motor,
    inertia::Inertia,
    compensated_pump::CompensatedPump,
    line::Line,
}

/// A component type.
pub struct Def {
    pub name: &'static str,
    /// hydraulic ports, in order (flow positive from the first to the second)
    pub hports: &'static [&'static str],
    /// mechanical ports
    pub mports: &'static [&'static str],
    /// numeric parameters, in their order in the parameter row
    pub num: &'static [&'static str],
    /// "number or table" parameters (signals), after the numeric ones in the row
    pub sig: &'static [&'static str],
    pub(crate) make: fn(&mut Inst) -> Made,
}

/// What a component's constructor gives: its law and its structure, or a one-line error.
pub(crate) type Made = Result<(AnyComp, Info), String>;

/// What the network needs to know of a component's structure.
#[derive(Clone, Debug, Default)]
pub struct Info {
    /// hydraulic nodes it brings volume or compliance to (they are then not algebraic)
    pub cap_nodes: Vec<usize>,
    /// hydraulic nodes it brings a compliance that can vanish (an accumulator below its
    /// precharge): they need a volume of their own
    pub vanishing: Vec<usize>,
    /// pairs of nodes (or a node and [`GROUND`]) a flow joins that depends on their pressures:
    /// an algebraic node needs a path of them to a node whose pressure is known
    pub links: Vec<(usize, usize)>,
    /// hydraulic nodes its flows reach
    pub flow_nodes: Vec<usize>,
    /// mechanical nodes whose motion it carries
    pub owns: Vec<usize>,
    /// its recorded signals, in the order [`Component::record`] writes them
    pub signals: Vec<String>,
}

/// A component being built: its ports, where its parameters are, and the allocators of
/// states and auxiliary slots.
pub struct Inst<'a> {
    pub name: &'a str,
    /// hydraulic ports' nodes, in the type's order
    pub h: Vec<usize>,
    /// mechanical ports' nodes
    pub m: Vec<usize>,
    /// index of its first numeric parameter in the row
    pub k: usize,
    /// the base values of its numeric parameters
    pub num: &'a [f64],
    pub sig: &'a [Signal],
    pub states: &'a mut Vec<String>,
    pub n_aux: &'a mut usize,
}

impl Inst<'_> {
    /// A new state named `name`; its index in the state vector.
    pub fn state(&mut self, name: String) -> usize {
        self.states.push(name);
        self.states.len() - 1
    }
    /// `n` auxiliary slots (values computed before the flows); the first one's index.
    pub fn aux(&mut self, n: usize) -> usize {
        let a = *self.n_aux;
        *self.n_aux += n;
        a
    }
    /// Parameter `i`'s index in the row.
    pub fn p(&self, i: usize) -> usize {
        self.k + i
    }
    /// Signal `i`: its constant sits in the row after the numeric parameters.
    pub fn sig(&self, i: usize) -> Sig {
        Sig {
            slot: self.k + self.num.len() + i,
        }
    }
    /// The base value of numeric parameter `i`.
    pub fn v(&self, i: usize) -> f64 {
        self.num[i]
    }
    pub fn signal_name(&self, what: &str) -> String {
        format!("{what}_{}", self.name)
    }
}

/// A signal parameter: its slot in the row, which holds the constant (so a batch can vary it
/// per run) or, for a table or a sine, the value the evaluation wrote there.
#[derive(Clone, Debug)]
pub struct Sig {
    pub slot: usize,
}

impl Sig {
    #[inline(always)]
    pub fn at<const L: usize>(&self, cx: &super::Cx<'_, L>) -> crate::lanes::V<L> {
        cx.prm[self.slot]
    }
}

/// A link that counts only when `on` (a leakage that may be 0).
pub(crate) fn link_if(on: bool, a: usize, b: usize) -> Vec<(usize, usize)> {
    if on {
        vec![(a, b)]
    } else {
        vec![]
    }
}

#[allow(dead_code)]
pub(crate) const G: usize = GROUND;
