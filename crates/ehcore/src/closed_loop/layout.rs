//! The closed loop's state vector: which index holds what, which states a structure
//! integrates, and the initial state.

use super::variants::Flags;
use super::Group;
use crate::common::signals;
use crate::config::{ControllerKind, RefKind, SupplyModel};
use crate::lanes::V;
use crate::model::supply;

/// State layout of the closed loop.
pub mod ix {
    pub const X1: usize = 0;
    pub const X2: usize = 1;
    pub const X3: usize = 2;
    pub const XV: usize = 3;
    pub const Z0: usize = 4;
    pub const Z1: usize = 5;
    pub const Z2: usize = 6;
    pub const P: usize = 7;
    pub const R: usize = 8;
    pub const PS: usize = 9;
    pub const F0: usize = 10;
    pub const PI: usize = 14;
    pub const PD: usize = 15;
    /// rod-side pressure pB of the two-chamber cylinder (X3 then holds the cap side pA)
    pub const PB: usize = 16;
    /// spool velocity of the second-order valve
    pub const XVD: usize = 17;
}
pub const NX: usize = 18;
/// Observer and controller states: updated by Euler at the control period when sampled.
pub(crate) const CTRL_STATES: [usize; 7] = [ix::Z0, ix::Z1, ix::Z2, ix::P, ix::R, ix::PI, ix::PD];

/// Signals stored per saved sample, in this order (t is shared and stored apart).
/// `pa`, `pb` are the two-chamber cylinder's chamber pressures (0 with the load-pressure
/// cylinder, whose x3 is then the only pressure; the Python front drops them there).
pub const SIGNALS: [&str; 18] = [
    "x1", "x2", "x3", "xv", "yd", "e", "u", "v_hat", "d", "d_hat", "d3_hat", "V1", "V2", "V3",
    "ps", "qs", "pa", "pb",
];

pub type X<const L: usize> = [V<L>; NX];

/// The states a structure integrates, in a fixed order: (indices, count).
pub(crate) fn active_set(f: &Flags, pump_volume: bool) -> ([usize; NX], usize) {
    let mut active = [0usize; NX];
    let mut n_active = 0;
    let mut push = |i: usize| {
        active[n_active] = i;
        n_active += 1;
    };
    for i in [ix::X1, ix::X2, ix::X3, ix::Z0, ix::Z1] {
        push(i);
    }
    let backstepping_dob = f.kind == ControllerKind::BacksteppingDob;
    if f.lag {
        push(ix::XV);
    }
    if f.valve2 {
        push(ix::XV);
        push(ix::XVD);
    }
    if f.two_chamber {
        push(ix::PB);
    }
    if f.order2 {
        push(ix::Z2);
    }
    if backstepping_dob {
        push(ix::P);
    }
    if f.dob2 {
        push(ix::R);
    }
    if f.pump && pump_volume {
        push(ix::PS);
    }
    if f.filtered {
        for j in 0..4 {
            push(ix::F0 + j);
        }
    }
    if f.kind == ControllerKind::Pid {
        push(ix::PI);
        push(ix::PD);
    }
    (active, n_active)
}

impl<const L: usize> Group<L> {
    pub fn initial_state(&self) -> X<L> {
        let p = &self.plant;
        let mut x = [V::splat(0.0); NX];
        x[ix::X1] = p.x0_1;
        x[ix::X2] = p.x0_2;
        x[ix::X3] = p.x0_3;
        let mut x3_load = p.x0_3;
        if self.flags.two_chamber {
            x[ix::X3] = self.k.pa0;
            x[ix::PB] = self.k.pb0;
            x3_load = self.load_pressure(&x);
        }
        x[ix::Z0] = if self.flags.quant {
            self.quantise(p.x0_1)
        } else {
            p.x0_1
        };
        let v0 = if self.s.measured_velocity {
            p.x0_2
        } else {
            V::splat(0.0)
        };
        // d̂(0) = 0 and D̂3(0) = 0
        x[ix::P] = self.gains.l0 * self.model.m * v0;
        x[ix::R] = -self.gains.l3 * x3_load;
        if self.s.supply == SupplyModel::Pump {
            let q0 = self.pump.q_scale * self.s.pump_flow.eval(0.0);
            x[ix::PS] = supply::supply_pressure(p, self.pump.c2, q0, V::splat(0.0), p.x0_3);
        }
        if self.s.reference == RefKind::Filtered {
            x[ix::F0] = V::splat(self.s.reference_table.eval(0.0));
        }
        if self.s.controller == ControllerKind::Pid {
            let mut yd = V::splat(0.0);
            for l in 0..L {
                yd.0[l] = signals::reference(self.s.reference, &self.refs_lane[l], 0.0)[0];
            }
            if self.s.reference == RefKind::Filtered {
                yd = x[ix::F0];
            }
            x[ix::PD] = yd - p.x0_1;
        }
        x
    }
}
