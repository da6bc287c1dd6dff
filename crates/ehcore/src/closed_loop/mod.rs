//! The servo closed loop: plant, observers and controller stepped together on the grid i·dt.
//!
//! `Group<L>` holds L runs that share the structure and the grid; every number that may differ
//! between runs is a lane of a `V<L>`. The step loop allocates nothing.
//!
//! - [`layout`]: state indices, the active set, the initial state;
//! - [`exo`]: reference and disturbances at the stage times;
//! - [`rhs`]: the law and the plant's derivatives;
//! - [`run`]: stepping, probing, status, metrics and the record;
//! - [`external`]: a law outside the core, stepped one control period per call;
//! - [`variants`]: the structures compiled with constant flags, and the SIMD builds.

pub mod exo;
pub mod external;
pub mod lab;
pub mod layout;
pub mod rhs;
pub mod run;
pub mod variants;

pub use crate::control::law::Ctl;
pub use layout::{ix, NX, SIGNALS, X};
pub use rhs::Aux;

use crate::config::{
    Disturbance, Gains, Model, Noise, Plant, Pump, Reference, ServoConfig, Sim, Structure,
};
use crate::control::backstepping::Law;
use crate::control::pid::Pid;
use crate::lanes::V;
use variants::{cpu_has_avx, Flags};

/// Per-run constants derived once from the parameters (no divisions in the step loop).
struct Derived<const L: usize> {
    law: Law<L>,
    c4p: V<L>,
    /// 4βe/Vt · Cd·w · kv of the plant: the flow term of ẋ3 per unit φ/g·√head.
    c4_cdw_kv: V<L>,
    /// Positive where the spool follows u without lag: within the input limit ẋ3 then uses
    /// the law's factors.
    no_lag: V<L>,
    /// u_max² (∞ without a limit), for |u| ≤ u_max as φ/g² ≤ u_max²·head without the root.
    u_max2: V<L>,
    inv_mp: V<L>,
    cdw_p: V<L>,
    inv_rho_p: V<L>,
    c4m: V<L>,
    cdw_m: V<L>,
    inv_rho_m: V<L>,
    sqrt_l: V<L>,
    cbrt_l: V<L>,
    inv_tau: V<L>,
    pid: Pid<L>,
    vs_ratio: V<L>,
    /// the richer plant (docs/model.md): two-chamber areas, volumes, initial pressures
    lab: lab::Lab<L>,
    pa0: V<L>,
    pb0: V<L>,
    /// positive where the spool has neither second-order dynamics nor a stroke limit
    plain_valve: V<L>,
}

pub struct Group<const L: usize> {
    pub plant: Plant<V<L>>,
    pub model: Model<V<L>>,
    pub gains: Gains<V<L>>,
    pub reference: Reference<V<L>>,
    pub dist: Disturbance<V<L>>,
    pub fdist: Disturbance<V<L>>,
    pub noise: Noise<V<L>>,
    pub pump: Pump<V<L>>,
    pub s: Structure,
    pub sim: Sim,
    k: Derived<L>,
    refs_lane: [Reference; L],
    dist_lane: [Disturbance; L],
    fdist_lane: [Disturbance; L],
    noise_on: bool,
    dist_sine: bool,
    seeds: [u64; L],
    flags: Flags,
    /// the CPU has AVX (one run's flow pair uses a permute)
    avx: bool,
    active: [usize; NX],
    n_active: usize,
}

/// How a run ended, per lane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Outcome {
    pub status: u8,
    pub t_stop: f64,
}

impl<const L: usize> Group<L> {
    /// `cfgs` must share structure and grid (the batch runner guarantees it).
    pub fn new(cfgs: [&ServoConfig; L]) -> Self {
        let plant = Plant::gather(cfgs.map(|c| &c.plant));
        let model = Model::gather(cfgs.map(|c| &c.model));
        let gains = Gains::gather(cfgs.map(|c| &c.gains));
        let pump = Pump::gather(cfgs.map(|c| &c.pump));
        let mut s = cfgs[0].structure.clone();
        let (dt, t_end) = (cfgs[0].sim.dt, cfgs[0].sim.t_end);
        for tb in [&mut s.reference_table, &mut s.u_table, &mut s.pump_flow] {
            tb.snap_to_grid(dt, t_end);
        }
        let k = Derived {
            law: Law::new(&model, &gains),
            c4p: 4.0 * plant.beta_e / plant.vt,
            c4_cdw_kv: 4.0 * plant.beta_e / plant.vt * (plant.cd * plant.w) * plant.kv,
            no_lag: V::select_pos(plant.valve_tau, V::splat(-1.0), V::splat(1.0)),
            u_max2: plant.u_max * plant.u_max,
            inv_mp: 1.0 / plant.m,
            cdw_p: plant.cd * plant.w,
            inv_rho_p: 1.0 / plant.rho,
            c4m: 4.0 * model.beta_e / model.vt,
            cdw_m: model.cd * model.w,
            inv_rho_m: 1.0 / model.rho,
            sqrt_l: gains.levant_l.sqrt(),
            cbrt_l: gains.levant_l.map(f64::cbrt),
            inv_tau: V::select_pos(plant.valve_tau, 1.0 / plant.valve_tau, V::splat(0.0)),
            pid: Pid {
                kp: gains.kp,
                ki: gains.ki,
                kd: gains.kd,
                inv_tf: 1.0 / gains.tf,
                aw: V::select_pos(gains.ki, gains.kaw / gains.ki, V::splat(0.0)),
            },
            vs_ratio: V::select_pos(pump.vs, pump.beta / pump.vs, V::splat(0.0)),
            lab: lab::Lab::new(cfgs.map(|c| &c.plant)),
            pa0: V(core::array::from_fn(|i| cfgs[i].plant.chambers().4)),
            pb0: V(core::array::from_fn(|i| cfgs[i].plant.chambers().5)),
            plain_valve: V(core::array::from_fn(|i| {
                let p = &cfgs[i].plant;
                if p.valve_wn > 0.0 || p.xv_max.is_finite() {
                    -1.0
                } else {
                    1.0
                }
            })),
        };
        let flags = Flags::of(&cfgs, &s);
        let pump_volume = cfgs.iter().any(|c| c.pump.vs > 0.0);
        let (active, n_active) = layout::active_set(&flags, pump_volume);
        Self {
            reference: Reference::gather(cfgs.map(|c| &c.reference)),
            dist: Disturbance::gather(cfgs.map(|c| &c.disturbance)),
            fdist: Disturbance::gather(cfgs.map(|c| &c.flow_disturbance)),
            noise: Noise::gather(cfgs.map(|c| &c.noise)),
            refs_lane: core::array::from_fn(|i| cfgs[i].reference),
            dist_lane: core::array::from_fn(|i| cfgs[i].disturbance),
            fdist_lane: core::array::from_fn(|i| cfgs[i].flow_disturbance),
            noise_on: cfgs
                .iter()
                .any(|c| c.noise.position_std > 0.0 || c.noise.position_bound > 0.0),
            flags,
            avx: cpu_has_avx(),
            dist_sine: cfgs.iter().any(|c| c.disturbance.amplitude != 0.0),
            seeds: core::array::from_fn(|i| cfgs[i].seed),
            sim: cfgs[0].sim.clone(),
            plant,
            model,
            gains,
            pump,
            s,
            k,
            active,
            n_active,
        }
    }
}
