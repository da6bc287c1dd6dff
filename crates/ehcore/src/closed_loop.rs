//! The servo closed loop: plant, observers and controller stepped together on the grid i·dt.
//!
//! `Group<L>` holds L runs that share the structure and the grid; every number that may differ
//! between runs is a lane of a `V<L>`. The step loop allocates nothing.

use crate::backstepping::{Law, Refs};
use crate::config::{
    ControllerKind, Disturbance, Gains, Method, Model, Noise, Plant, Pump, RefKind, Reference,
    ServoConfig, Sim, Structure, SupplyModel,
};
use crate::implicit::{OdeSystem, Options, Sdirk};
use crate::lanes::{self, Slope, V};
use crate::metrics::{Accum, METRICS};
use crate::rng::Rng;
use crate::signals::{self, SineGen};
use crate::table::Table;
use crate::{dob, levant, servo};
use std::sync::atomic::{AtomicBool, Ordering};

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
}
pub const NX: usize = 16;
/// Observer and controller states: updated by Euler at the control period when sampled.
const CTRL_STATES: [usize; 7] = [ix::Z0, ix::Z1, ix::Z2, ix::P, ix::R, ix::PI, ix::PD];

/// Signals stored per saved sample, in this order (t is shared and stored apart).
pub const SIGNALS: [&str; 16] = [
    "x1", "x2", "x3", "xv", "yd", "e", "u", "v_hat", "d", "d_hat", "d3_hat", "V1", "V2", "V3",
    "ps", "qs",
];

pub type X<const L: usize> = [V<L>; NX];

/// What the controller produced at one evaluation.
#[derive(Clone, Copy, Debug, Default)]
pub struct Ctl<const L: usize> {
    pub u: V<L>,
    pub v_hat: V<L>,
    pub d_hat: V<L>,
    pub d3_hat: V<L>,
    /// u = phi_g / √head for backstepping (`Law::control`); phi_g = u, head = 1 otherwise.
    pub phi_g: V<L>,
    pub head: V<L>,
}

/// Outputs of one right-hand-side evaluation, recorded at grid points.
#[derive(Clone, Copy, Debug, Default)]
pub struct Aux<const L: usize> {
    pub ctl: Ctl<L>,
    pub refs: Refs<L>,
    pub d: V<L>,
    pub xv: V<L>,
    pub ps: V<L>,
    pub qs: V<L>,
    /// ẋ3 with the valve's root apart (`Slope`): RK4 adds the root to a stage state last
    pub dx3: Slope<L>,
}

/// Exogenous signals at one stage time.
#[derive(Clone, Copy, Debug, Default)]
pub struct Sig<const L: usize> {
    pub refs: Refs<L>,
    pub d: V<L>,
    pub qd: V<L>,
}

/// Where a stage sits in the step: the grid point, half a step on, or the step's end.
#[derive(Clone, Copy, PartialEq, Eq)]
enum At {
    Grid,
    Half,
    End,
}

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
    inv_tf: V<L>,
    aw: V<L>,
    vs_ratio: V<L>,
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

/// Sine generators for the exogenous signals, advanced along the grid.
struct Exo<const L: usize> {
    r: Option<SineGen<L>>,
    d: SineGen<L>,
    q: SineGen<L>,
}

/// The structural choices the step loop branches on. `Flags::FAST` is the paper's structure
/// (backstepping + DOB 1, Levant order 1, constant supply, no spool lag, no limit, no prefilter,
/// no flow disturbance): the loop is compiled once more with these as constants (`FAST` = 1,
/// and 2–4 for the variants below, see `Flags::fast`), so the hot path carries none of the
/// other branches.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Flags {
    kind: ControllerKind,
    measured: bool,
    order2: bool,
    supply_measured: bool,
    dob2: bool,
    pump: bool,
    filtered: bool,
    lag: bool,
    sat: bool,
    fdist: bool,
    /// a control period: the law is held between samples
    sampled: bool,
}

impl Flags {
    const FAST: Flags = Flags {
        kind: ControllerKind::BacksteppingDob,
        measured: false,
        order2: false,
        supply_measured: false,
        dob2: false,
        pump: false,
        filtered: false,
        lag: false,
        sat: false,
        fdist: false,
        sampled: false,
    };
    /// The paper's structure with an input limit, spool lag, or both (common studies), each
    /// compiled once more too.
    const FAST_LIMIT: Flags = Flags {
        sat: true,
        ..Flags::FAST
    };
    const FAST_LAG: Flags = Flags {
        lag: true,
        ..Flags::FAST
    };
    const FAST_LAG_LIMIT: Flags = Flags {
        lag: true,
        sat: true,
        ..Flags::FAST
    };
    /// The structures with a loop of their own; `FAST` = i + 1 selects `COMPILED[i]`.
    const COMPILED: [Flags; 4] = [
        Flags::FAST,
        Flags::FAST_LIMIT,
        Flags::FAST_LAG,
        Flags::FAST_LAG_LIMIT,
    ];
    /// The structure's number for `Group::run_on` (0: branches at run time).
    fn fast(self) -> u8 {
        Flags::COMPILED
            .iter()
            .position(|&f| f == self)
            .map_or(0, |i| i as u8 + 1)
    }
}

/// The closed loop as an ODE in the states the implicit stepper integrates; the others (the
/// Levant differentiator, or the sampled controller) stay frozen over the step.
struct ImplicitLoop<'a, const L: usize> {
    g: &'a Group<L>,
    x: X<L>,
    dx: X<L>,
    idx: [usize; NX],
    n: usize,
    noise: V<L>,
    held: Option<Ctl<L>>,
}

impl<const L: usize> ImplicitLoop<'_, L> {
    fn gather(&self, from: &X<L>, out: &mut [f64]) {
        for (k, &j) in self.idx[..self.n].iter().enumerate() {
            out[k * L..(k + 1) * L].copy_from_slice(&from[j].0);
        }
    }
    fn scatter(&mut self, xs: &[f64]) {
        for (k, &j) in self.idx[..self.n].iter().enumerate() {
            self.x[j].0.copy_from_slice(&xs[k * L..(k + 1) * L]);
        }
    }
}

impl<const L: usize> OdeSystem for ImplicitLoop<'_, L> {
    fn dim(&self) -> usize {
        self.n * L
    }
    fn rhs(&mut self, t: f64, left: bool, x: &[f64], dx: &mut [f64]) {
        self.scatter(x);
        let sig = self.g.sig_exact(t, &self.x);
        self.g.rhs::<0, true>(
            t,
            left,
            &self.x,
            &sig,
            self.noise,
            self.held.as_ref(),
            &mut self.dx,
        );
        for (k, &j) in self.idx[..self.n].iter().enumerate() {
            dx[k * L..(k + 1) * L].copy_from_slice(&self.dx[j].0);
        }
    }
}

/// The valve's flow term under the law's u = φ/g/√head_law, c·φ/g·ssqrt(head_valve/ρ)/√head_law,
/// as (c·φ/g/head_law·sgn h)·√|h| with h = head_valve/ρ·head_law (one root, one division, both
/// started as soon as x3 is known), returned as its two factors. `kp` = c·φ/g; `dir` is φ/g,
/// whose sign picks the head as the law's does.
#[inline(always)]
fn law_flow<const L: usize>(
    kp: V<L>,
    dir: V<L>,
    ps: V<L>,
    x3: V<L>,
    inv_rho: V<L>,
    head_law: V<L>,
) -> (V<L>, V<L>) {
    let hv = (ps - dir.sgn1() * x3) * inv_rho;
    (
        (kp * (1.0 / head_law)).mul_sgn(hv),
        (hv.abs() * head_law).sqrt(),
    )
}

fn cpu_has_avx() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A stage's state x + c·k, ẋ3's root added last (`Aux::dx3`).
#[inline(always)]
fn stage_state<const L: usize>(
    tmp: &mut X<L>,
    x: &X<L>,
    act: &[usize],
    c: V<L>,
    k: &X<L>,
    a: &Aux<L>,
) {
    for &j in act {
        tmp[j] = if j == ix::X3 {
            a.dx3.step(x[j], c)
        } else {
            k[j].mul_add(c, x[j])
        };
    }
}

/// `run_inner` compiled with a target feature enabled; callers check the CPU has it.
macro_rules! simd_variant {
    ($(#[$doc:meta])* $name:ident, $feature:literal) => {
        $(#[$doc])*
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feature)]
        unsafe fn $name<const FAST: u8>(
            &self,
            runs: [u64; L],
            traj: &mut [f64],
            metrics: &mut [f64],
            cancel: &AtomicBool,
        ) -> [Outcome; L] {
            self.run_inner::<FAST>(runs, traj, metrics, cancel)
        }
    };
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
            inv_tf: 1.0 / gains.tf,
            aw: V::select_pos(gains.ki, gains.kaw / gains.ki, V::splat(0.0)),
            vs_ratio: V::select_pos(pump.vs, pump.beta / pump.vs, V::splat(0.0)),
        };
        let mut active = [0usize; NX];
        let mut n_active = 0;
        let mut push = |i: usize| {
            active[n_active] = i;
            n_active += 1;
        };
        for i in [ix::X1, ix::X2, ix::X3, ix::Z0, ix::Z1] {
            push(i);
        }
        let lag_on = cfgs.iter().any(|c| c.plant.valve_tau > 0.0);
        let dob2_on = cfgs.iter().any(|c| c.gains.l3 > 0.0)
            && s.controller == ControllerKind::BacksteppingDob;
        if lag_on {
            push(ix::XV);
        }
        if s.levant_order == 2 {
            push(ix::Z2);
        }
        if s.controller == ControllerKind::BacksteppingDob {
            push(ix::P);
        }
        if dob2_on {
            push(ix::R);
        }
        if s.supply == SupplyModel::Pump && cfgs.iter().any(|c| c.pump.vs > 0.0) {
            push(ix::PS);
        }
        if s.reference == RefKind::Filtered {
            for j in 0..4 {
                push(ix::F0 + j);
            }
        }
        if s.controller == ControllerKind::Pid {
            push(ix::PI);
            push(ix::PD);
        }
        let sat_on = cfgs.iter().any(|c| c.plant.u_max.is_finite());
        let fdist_on = cfgs.iter().any(|c| {
            c.flow_disturbance
                != Disturbance {
                    offset: 0.0,
                    amplitude: 0.0,
                    step: 0.0,
                    ..c.flow_disturbance
                }
        });
        let flags = Flags {
            kind: s.controller,
            measured: s.measured_velocity,
            order2: s.levant_order == 2,
            supply_measured: s.supply_measured,
            dob2: dob2_on,
            pump: s.supply == SupplyModel::Pump,
            filtered: s.reference == RefKind::Filtered,
            lag: lag_on,
            sat: sat_on,
            fdist: fdist_on,
            sampled: cfgs[0].sim.control_steps() > 0,
        };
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

    #[inline(always)]
    fn fl<const FAST: u8>(&self) -> Flags {
        if FAST == 0 {
            self.flags
        } else {
            Flags::COMPILED[FAST as usize - 1]
        }
    }

    fn exo(&self) -> Exo<L> {
        let dt = self.sim.dt;
        Exo {
            r: (self.s.reference == RefKind::Sine)
                .then(|| SineGen::new(self.reference.frequency, self.reference.phase, dt)),
            d: SineGen::new(self.dist.frequency, self.dist.phase, dt),
            q: SineGen::new(self.fdist.frequency, self.fdist.phase, dt),
        }
    }

    #[inline(always)]
    fn dist_value(d: &Disturbance<V<L>>, sin: V<L>, t: f64) -> V<L> {
        let step = V::select_pos(
            V::splat(t) - d.step_time + V::splat(f64::MIN_POSITIVE),
            d.step,
            V::splat(0.0),
        );
        d.offset + d.amplitude * sin + step
    }

    /// Exogenous signals at grid point i (`at` Grid), i + ½ (Half) or i + 1 (End).
    #[inline(always)]
    fn sig<const FAST: u8>(&self, exo: &Exo<L>, t: f64, at: At, x: &X<L>) -> Sig<L> {
        let f = self.fl::<FAST>();
        let pick = |g: &SineGen<L>| match at {
            At::Grid => (g.s, g.c),
            At::Half => g.half(),
            At::End => g.full(),
        };
        let refs = match (&exo.r, self.s.reference) {
            (Some(g), _) => {
                let (s, c) = pick(g);
                let r = &self.reference;
                let w = g.omega();
                let aw = r.amplitude * w;
                let aw2 = aw * w;
                Refs {
                    yd: r.offset + r.amplitude * s,
                    yd1: aw * c,
                    yd2: -aw2 * s,
                    yd3: -(aw2 * w) * c,
                }
            }
            (None, RefKind::Filtered) => Refs {
                yd: x[ix::F0],
                yd1: x[ix::F0 + 1],
                yd2: x[ix::F0 + 2],
                yd3: x[ix::F0 + 3],
            },
            (None, kind) => {
                let mut out = [V::splat(0.0); 4];
                for l in 0..L {
                    let v = signals::reference(kind, &self.refs_lane[l], t);
                    for j in 0..4 {
                        out[j].0[l] = v[j];
                    }
                }
                Refs {
                    yd: out[0],
                    yd1: out[1],
                    yd2: out[2],
                    yd3: out[3],
                }
            }
        };
        let zero = V::splat(0.0);
        let ds = if self.dist_sine { pick(&exo.d).0 } else { zero };
        let d = Self::dist_value(&self.dist, ds, t);
        let qd = if f.fdist {
            Self::dist_value(&self.fdist, pick(&exo.q).0, t)
        } else {
            zero
        };
        Sig { refs, d, qd }
    }

    /// Exogenous signals at any time from libm (the implicit stepper's stage times are not on
    /// the grid the rotating generators follow).
    fn sig_exact(&self, t: f64, x: &X<L>) -> Sig<L> {
        let mut r = [V::splat(0.0); 4];
        if self.s.reference == RefKind::Filtered {
            r.copy_from_slice(&x[ix::F0..ix::F0 + 4]);
        } else {
            for l in 0..L {
                let v = signals::reference(self.s.reference, &self.refs_lane[l], t);
                for j in 0..4 {
                    r[j].0[l] = v[j];
                }
            }
        }
        let (mut d, mut qd) = (V::splat(0.0), V::splat(0.0));
        for l in 0..L {
            d.0[l] = signals::disturbance(&self.dist_lane[l], t);
            qd.0[l] = signals::disturbance(&self.fdist_lane[l], t);
        }
        Sig {
            refs: Refs {
                yd: r[0],
                yd1: r[1],
                yd2: r[2],
                yd3: r[3],
            },
            d,
            qd,
        }
    }

    #[inline(always)]
    fn table(tb: &Table, t: f64, left: bool) -> f64 {
        let mut h = 0;
        if left {
            tb.eval_left(t, &mut h)
        } else {
            tb.eval_hint(t, &mut h)
        }
    }

    /// Controller and observers at (t, measurements, observer states); writes observer
    /// derivatives into `dx`.
    #[inline(always)]
    fn controller<const FAST: u8>(
        &self,
        t: f64,
        left: bool,
        y: V<L>,
        x3: V<L>,
        ps_meas: V<L>,
        x: &X<L>,
        r: &Refs<L>,
        dx: &mut X<L>,
    ) -> Ctl<L> {
        let f = self.fl::<FAST>();
        let g = &self.gains;
        let m = &self.model;
        let k = &self.k;
        let zero = V::splat(0.0);
        let v_hat = x[ix::Z1];
        if f.order2 {
            let (a, b, c) = levant::order2(
                [x[ix::Z0], x[ix::Z1], x[ix::Z2]],
                y,
                g.levant_l,
                k.sqrt_l,
                k.cbrt_l,
            );
            dx[ix::Z0] = a;
            dx[ix::Z1] = b;
            dx[ix::Z2] = c;
        } else {
            let (a, b) = levant::order1(x[ix::Z0], x[ix::Z1], y, g.levant_l, k.sqrt_l);
            dx[ix::Z0] = a;
            dx[ix::Z1] = b;
        }
        let v = if f.measured { x[ix::X2] } else { v_hat };
        let ps_c = if f.supply_measured { ps_meas } else { m.ps };
        match f.kind {
            ControllerKind::BacksteppingDob | ControllerKind::Backstepping => {
                let with_dob = f.kind == ControllerKind::BacksteppingDob;
                let (d_hat, d3_hat) = if with_dob {
                    let (d_hat, dp) = dob::force(x[ix::P], g.l0, m.m, m.k, m.b, m.ap, y, v, x3);
                    dx[ix::P] = dp;
                    (d_hat, if f.dob2 { x[ix::R] + g.l3 * x3 } else { zero })
                } else {
                    (zero, zero)
                };
                let (phi_g, head) = k.law.control(r, y, v, x3, d_hat, d3_hat, ps_c);
                let u = phi_g * (1.0 / head.sqrt());
                if f.dob2 {
                    let xv_c = m.kv * u.sat(self.plant.u_max);
                    let ql = k.cdw_m * xv_c * ((ps_c - xv_c.sgn1() * x3) * k.inv_rho_m).ssqrt();
                    let f3 = k.c4m * (-m.ap * v - m.ctl * x3 + ql);
                    let (_, dr) = dob::pressure(x[ix::R], g.l3, x3, f3);
                    dx[ix::R] = dr;
                }
                Ctl {
                    u,
                    v_hat,
                    d_hat,
                    d3_hat,
                    phi_g,
                    head,
                }
            }
            ControllerKind::Pid => {
                let e = r.yd - y;
                let deriv = (e - x[ix::PD]) * k.inv_tf;
                let u = g.kp * e + g.ki * x[ix::PI] + g.kd * deriv;
                dx[ix::PI] = e + (u.sat(self.plant.u_max) - u) * k.aw;
                dx[ix::PD] = deriv;
                Ctl {
                    u,
                    v_hat,
                    d_hat: zero,
                    d3_hat: zero,
                    phi_g: u,
                    head: V::splat(1.0),
                }
            }
            ControllerKind::None => {
                let u = V::splat(Self::table(&self.s.u_table, t, left));
                Ctl {
                    u,
                    v_hat,
                    d_hat: zero,
                    d3_hat: zero,
                    phi_g: u,
                    head: V::splat(1.0),
                }
            }
        }
    }

    /// The supply pressure: Ps, or with the pump the state p1 or its algebraic value.
    #[inline(always)]
    fn supply(&self, pump: bool, q_pump: V<L>, xv: V<L>, x: &X<L>) -> V<L> {
        if !pump {
            self.plant.ps
        } else {
            let alg = servo::supply_pressure(&self.plant, self.pump.c2, q_pump, xv, x[ix::X3]);
            V::select_pos(self.pump.vs, x[ix::PS], alg)
        }
    }

    /// Closed-loop derivatives. `held` is Some(u) when the controller is sampled (ZOH); with
    /// `AUX` false only ẋ3's two terms of the returned `Aux` are filled in.
    #[inline(always)]
    fn rhs<const FAST: u8, const AUX: bool>(
        &self,
        t: f64,
        left: bool,
        x: &X<L>,
        sig: &Sig<L>,
        noise: V<L>,
        held: Option<&Ctl<L>>,
        dx: &mut X<L>,
    ) -> Aux<L> {
        let f = self.fl::<FAST>();
        // known at compile time on the fast path: the law's u is then needed only for the record
        let held = if f.sampled { held } else { None };
        let p = &self.plant;
        let k = &self.k;
        let zero = V::splat(0.0);
        let x3 = x[ix::X3];
        let pump = f.pump;
        let q_pump = if pump {
            self.pump.q_scale * Self::table(&self.s.pump_flow, t, left)
        } else {
            zero
        };
        let xv_state = x[ix::XV];
        let ctl = match held {
            Some(c) => *c,
            None => {
                // the measured supply uses the spool state (with no lag the algebraic p1 would
                // need xv, which needs u)
                let ps_meas = if f.supply_measured {
                    self.supply(pump, q_pump, xv_state, x)
                } else {
                    zero
                };
                self.controller::<FAST>(t, left, x[ix::X1] + noise, x3, ps_meas, x, &sig.refs, dx)
            }
        };
        if f.filtered {
            let w = self.reference.omega;
            let rt = Self::table(&self.s.reference_table, t, left);
            let [f0, f1, f2, f3] = [x[ix::F0], x[ix::F0 + 1], x[ix::F0 + 2], x[ix::F0 + 3]];
            let w2 = w * w;
            dx[ix::F0] = f1;
            dx[ix::F0 + 1] = f2;
            dx[ix::F0 + 2] = f3;
            dx[ix::F0 + 3] = w2 * w2 * (rt - f0) - 4.0 * w2 * w * f1 - 6.0 * w2 * f2 - 4.0 * w * f3;
        }
        let u_s = if f.sat { ctl.u.sat(p.u_max) } else { ctl.u };
        let xv_cmd = p.kv * u_s;
        let xv = if f.lag {
            dx[ix::XV] = (xv_cmd - xv_state) * k.inv_tau;
            V::select_pos(p.valve_tau, xv_state, xv_cmd)
        } else {
            xv_cmd
        };
        let ps = self.supply(pump, q_pump, xv, x);
        let x2 = x[ix::X2];
        dx[ix::X1] = x2;
        dx[ix::X2] = (p.ap * x3 - p.k * x[ix::X1] - p.b * x2 - sig.d) * k.inv_mp;
        let backstepping = matches!(
            f.kind,
            ControllerKind::BacksteppingDob | ControllerKind::Backstepping
        );
        let direct = backstepping && held.is_none() && !pump;
        // the flow term c4·Cd·w·xv·ssqrt(head/ρ) (SPEC §1) from the spool position; computed
        // only where it is used (no closure: one left out of line makes the compiler keep
        // every field of the law's output)
        let general = if !direct || f.lag || f.sat {
            let xv = if !direct {
                xv
            } else {
                // the lanes that leave the law's form: the spool state where it lags, else the
                // spool at its limit kv·u_max·sgn u (sgn u = sgn φ/g; the magnitude of u, a
                // root and a division away, is not waited for)
                let at_limit = (p.kv * p.u_max).mul_sgn(ctl.phi_g);
                if f.lag {
                    V::select_pos(p.valve_tau, xv_state, at_limit)
                } else {
                    at_limit
                }
            };
            // without spool lag sgn(xv) = sgn(u), known a few operations earlier
            let dir = if f.lag || pump || direct { xv } else { ctl.u };
            let root = if pump || L > 1 {
                ((ps - dir.sgn1() * x3) * k.inv_rho_p).ssqrt()
            } else {
                // one run: both directions' roots at once, before u is known
                let r = (V([(ps - x3).0[0], (ps + x3).0[0]]) * k.inv_rho_p.0[0]).ssqrt();
                V::select_pos(dir.sgn1(), V::splat(r.0[0]), V::splat(r.0[1]))
            };
            ((k.c4p * k.cdw_p) * xv, root)
        } else {
            (zero, zero)
        };
        let (coef, root) = if direct {
            // c4·Cd·w·kv · φ/g · ssqrt(head_valve/ρ) / √head_law
            //   = (c4·Cd·w·kv · φ/g / head_law · sgn h) · √|h|,  h = head_valve/ρ · head_law:
            // one root and one division, both started as soon as x3 is known
            let kp = k.c4_cdw_kv * ctl.phi_g;
            let (c, r) = if L == 1 && self.avx && !f.supply_measured {
                // one run: both signs at once, before φ is known; lane for lane the operations
                // of `law_flow`, so one run equals its batch row bit for bit
                let (x, ps1) = (x3.0[0], ps.0[0]);
                let hl = k.law.heads(x, self.model.ps.0[0]);
                let hv = V([ps1 - x, ps1 + x]) * k.inv_rho_p.0[0];
                let c = lanes::mul_sgn_pair(V::splat(kp.0[0]) * lanes::recip_pair(hl), hv);
                let r = lanes::sqrt_abs_mul_pair(hv, hl);
                let s = ctl.phi_g.0[0];
                // SAFETY: `avx` is set only where the CPU has AVX
                unsafe {
                    (
                        V::splat(lanes::pick_pair(s, c)),
                        V::splat(lanes::pick_pair(s, r)),
                    )
                }
            } else {
                law_flow(kp, ctl.phi_g, ps, x3, k.inv_rho_p, ctl.head)
            };
            if f.lag || f.sat {
                // the law's form where the spool follows u without lag and |u| ≤ u_max
                let within = V::select_pos(
                    k.no_lag,
                    k.u_max2 * ctl.head - ctl.phi_g * ctl.phi_g,
                    V::splat(-1.0),
                );
                (
                    V::select_pos(within, c, general.0),
                    V::select_pos(within, r, general.1),
                )
            } else {
                (c, r)
            }
        } else {
            general
        };
        let dx3 = Slope {
            rest: k.c4p * (-p.ap * x2 - p.ctl * x3 - sig.qd),
            coef,
            root,
        };
        dx[ix::X3] = dx3.value();
        let qs = if pump {
            let qs = k.cdw_p * xv.abs() * ((ps - xv.sgn1() * x3).max(zero) * k.inv_rho_p).sqrt();
            dx[ix::PS] = k.vs_ratio * (q_pump - self.pump.c2 * x[ix::PS] - qs);
            qs
        } else {
            zero
        };
        if !AUX {
            // between grid points only ẋ3's terms are used; the compiler does not drop the
            // rest of a wide Aux by itself (the law's u would cost a root and a division)
            return Aux {
                dx3,
                ..Aux::default()
            };
        }
        Aux {
            ctl: Ctl { u: u_s, ..ctl },
            refs: sig.refs,
            d: sig.d,
            xv,
            ps,
            qs,
            dx3,
        }
    }

    pub fn initial_state(&self) -> X<L> {
        let p = &self.plant;
        let mut x = [V::splat(0.0); NX];
        x[ix::X1] = p.x0_1;
        x[ix::X2] = p.x0_2;
        x[ix::X3] = p.x0_3;
        x[ix::Z0] = p.x0_1;
        let v0 = if self.s.measured_velocity {
            p.x0_2
        } else {
            V::splat(0.0)
        };
        // d̂(0) = 0 and D̂3(0) = 0
        x[ix::P] = self.gains.l0 * self.model.m * v0;
        x[ix::R] = -self.gains.l3 * p.x0_3;
        if self.s.supply == SupplyModel::Pump {
            let q0 = self.pump.q_scale * self.s.pump_flow.eval(0.0);
            x[ix::PS] = servo::supply_pressure(p, self.pump.c2, q0, V::splat(0.0), p.x0_3);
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

    #[inline(always)]
    fn draw_noise(&self, rng: &mut [Rng; L]) -> V<L> {
        let mut n = V::splat(0.0);
        for l in 0..L {
            let sd = self.noise.position_std.0[l];
            let bd = self.noise.position_bound.0[l];
            if sd > 0.0 {
                n.0[l] += sd * rng[l].normal();
            }
            if bd > 0.0 {
                n.0[l] += bd * (2.0 * rng[l].uniform() - 1.0);
            }
        }
        n
    }

    /// The closed loop's derivatives at (t, x) without noise, the law evaluated (never held),
    /// with the reference (yd, ẏd, ÿd, yd‴) and the load force d taken from `inputs` instead of
    /// their signals when given; returns them with the (limited) u. For the linear analysis,
    /// which checks its Jacobians against this.
    pub fn derivatives(&self, t: f64, x: &X<L>, inputs: Option<([V<L>; 4], V<L>)>) -> (X<L>, V<L>) {
        let mut sig = self.sig_exact(t, x);
        if let Some((r, d)) = inputs {
            sig.refs = Refs {
                yd: r[0],
                yd1: r[1],
                yd2: r[2],
                yd3: r[3],
            };
            sig.d = d;
        }
        let mut dx = [V::splat(0.0); NX];
        let a = self.rhs::<0, true>(t, false, x, &sig, V::splat(0.0), None, &mut dx);
        (dx, a.ctl.u)
    }

    /// V1, V2, V3 of SPEC §4 from the true states and the true d.
    #[inline(always)]
    pub fn lyapunov(&self, x: &X<L>, a: &Aux<L>) -> [V<L>; 3] {
        let (z1, z2, z3) = self
            .k
            .law
            .errors(&a.refs, x[ix::X1], x[ix::X2], x[ix::X3], a.ctl.d_hat);
        let dt = a.d - a.ctl.d_hat;
        let v1 = 0.5 * z1 * z1;
        let v2 = v1 + 0.5 * (z2 * z2 + dt * dt);
        [v1, v2, v2 + 0.5 * z3 * z3]
    }

    /// Runs the L lanes to t_end. `traj` is [lane][signal][sample] (empty for metrics only),
    /// `metrics` is [lane][metric].
    pub fn run(
        &self,
        runs: [u64; L],
        traj: &mut [f64],
        metrics: &mut [f64],
        cancel: &AtomicBool,
    ) -> [Outcome; L] {
        match self.flags.fast() {
            1 => self.run_on::<1>(runs, traj, metrics, cancel),
            2 => self.run_on::<2>(runs, traj, metrics, cancel),
            3 => self.run_on::<3>(runs, traj, metrics, cancel),
            4 => self.run_on::<4>(runs, traj, metrics, cancel),
            _ => self.run_on::<0>(runs, traj, metrics, cancel),
        }
    }

    fn run_on<const FAST: u8>(
        &self,
        runs: [u64; L],
        traj: &mut [f64],
        metrics: &mut [f64],
        cancel: &AtomicBool,
    ) -> [Outcome; L] {
        #[cfg(target_arch = "x86_64")]
        {
            let fma = std::is_x86_feature_detected!("fma");
            if L >= 8 && fma && std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F and FMA, checked just above.
                return unsafe { self.run_avx512::<FAST>(runs, traj, metrics, cancel) };
            }
            if fma && std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 and FMA, checked just above.
                return unsafe { self.run_avx2::<FAST>(runs, traj, metrics, cancel) };
            }
        }
        self.run_inner::<FAST>(runs, traj, metrics, cancel)
    }

    simd_variant!(
        /// The same loop compiled for AVX2 and FMA. Only `mul_add` fuses (the compiler never
        /// contracts), and it rounds once on every build: results stay bit-identical to the
        /// baseline build.
        run_avx2,
        "avx2,fma"
    );
    simd_variant!(
        /// Wide lanes on AVX-512 (FMA as in `run_avx2`).
        run_avx512,
        "avx512f,fma"
    );

    #[inline(always)]
    fn run_inner<const FAST: u8>(
        &self,
        runs: [u64; L],
        traj: &mut [f64],
        metrics: &mut [f64],
        cancel: &AtomicBool,
    ) -> [Outcome; L] {
        let f = self.fl::<FAST>();
        let sim = &self.sim;
        let (dt, n, se) = (sim.dt, sim.n_steps(), sim.save_every);
        let nsave = sim.n_saved();
        let ns = SIGNALS.len();
        let keep = !traj.is_empty();
        debug_assert!(!keep || traj.len() == L * ns * nsave);
        let nc = sim.control_steps();
        let mut rng: [Rng; L] = core::array::from_fn(|l| Rng::new(self.seeds[l], runs[l]));
        let mut x = self.initial_state();
        let mut noise = V::splat(0.0);
        let mut held = Ctl::<L>::default();
        let mut alive = [true; L];
        let mut out = [Outcome {
            status: 0,
            t_stop: sim.t_end,
        }; L];
        let mut acc = Accum::<L>::new();
        let z = [V::splat(0.0); NX];
        let (mut k1, mut k2, mut k3, mut k4, mut tmp) = (z, z, z, z, z);
        let h = dt;
        // the paper's structure integrates exactly these: a constant list lets the compiler keep
        // the state in registers
        const FAST_ACT: [usize; 6] = [ix::X1, ix::X2, ix::X3, ix::Z0, ix::Z1, ix::P];
        const LAG_ACT: [usize; 7] = [ix::X1, ix::X2, ix::X3, ix::Z0, ix::Z1, ix::XV, ix::P];
        let act: &[usize] = match FAST {
            0 => &self.active[..self.n_active],
            1 | 2 => &FAST_ACT,
            _ => &LAG_ACT,
        };
        debug_assert_eq!(&self.active[..self.n_active], act);
        let skip_from = (sim.t_skip / dt - 1e-9).ceil().max(0.0) as usize;
        let mut exo = self.exo();
        let inv_ps = 1.0 / self.plant.ps;
        let levant = [ix::Z0, ix::Z1, ix::Z2];
        let (mut save_count, mut ctl_count, mut saved) = (0usize, 0usize, 0usize);
        let (mut sdirk, mut xs, mut imp_idx, mut imp_n) = (None, Vec::new(), [0usize; NX], 0);
        if sim.method == Method::Implicit {
            // the stepper takes the smooth part; the sign-switching differentiator (or the
            // sampled controller) is advanced explicitly
            for &j in act {
                let frozen = if nc > 0 {
                    CTRL_STATES.contains(&j)
                } else {
                    levant.contains(&j)
                };
                if !frozen {
                    imp_idx[imp_n] = j;
                    imp_n += 1;
                }
            }
            let mut sd = Sdirk::new(imp_n * L, Options::default());
            let mut scale = vec![1.0; imp_n * L];
            for (k, &j) in imp_idx[..imp_n].iter().enumerate() {
                for l in 0..L {
                    let p = &self.plant;
                    let typical = match j {
                        ix::X1 | ix::X2 => 1e-2,
                        ix::X3 | ix::PS => p.ps.0[l],
                        ix::XV => p.kv.0[l],
                        ix::P => self.gains.l0.0[l] * self.model.m.0[l] * 1e-2 + 1e3,
                        ix::R => self.gains.l3.0[l] * p.ps.0[l] + 1e6,
                        _ => 1e-2,
                    };
                    scale[k * L + l] = typical.max(x[j].0[l].abs());
                }
            }
            sd.set_scale(&scale);
            sdirk = Some(sd);
            xs = vec![0.0; imp_n * L];
        }
        for i in 0..=n {
            let t = i as f64 * dt;
            if i > 0 {
                exo.r.iter_mut().for_each(|g| g.advance(i, dt));
                if self.dist_sine {
                    exo.d.advance(i, dt);
                }
                if f.fdist {
                    exo.q.advance(i, dt);
                }
            }
            if i & 4095 == 0 && cancel.load(Ordering::Relaxed) {
                for o in out.iter_mut() {
                    *o = Outcome {
                        status: 4,
                        t_stop: t,
                    };
                }
                return out;
            }
            if self.noise_on {
                noise = self.draw_noise(&mut rng);
            }
            let s0 = self.sig::<FAST>(&exo, t, At::Grid, &x);
            let sampled = if nc > 0 {
                if ctl_count == 0 {
                    // discrete controller: u_k from the estimates at t_k, then Euler on them
                    let ps_meas = if f.pump { x[ix::PS] } else { self.plant.ps };
                    let mut d = z;
                    held = self.controller::<FAST>(
                        t,
                        false,
                        x[ix::X1] + noise,
                        x[ix::X3],
                        ps_meas,
                        &x,
                        &s0.refs,
                        &mut d,
                    );
                    let tc = sim.control_period;
                    for j in CTRL_STATES {
                        x[j] = x[j] + tc * d[j];
                    }
                }
                Some(&held)
            } else {
                None
            };
            let aux = self.rhs::<FAST, true>(t, false, &x, &s0, noise, sampled, &mut k1);
            // record the grid point; v·0 is NaN exactly when v is not finite, so one sum of
            // such products tests every watched value at once
            let z0 = V::splat(0.0);
            let probe =
                (x[ix::X1] * z0 + x[ix::X2] * z0) + (x[ix::X3] * z0 + aux.ctl.u * z0) + aux.ps * z0;
            for l in 0..L {
                if !alive[l] {
                    continue;
                }
                if probe.0[l].is_nan() {
                    alive[l] = false;
                    out[l] = Outcome {
                        status: 1,
                        t_stop: t,
                    };
                    continue;
                }
                if x[ix::X3].0[l].abs() > aux.ps.0[l].abs() && out[l].status == 0 {
                    out[l].status = 2;
                }
            }
            let e = x[ix::X1] - aux.refs.yd;
            if i >= skip_from {
                let ps_inv = if f.pump { 1.0 / aux.ps } else { inv_ps };
                acc.add(e, &aux, x[ix::X2], x[ix::X3], ps_inv);
            }
            // countdowns instead of i % n: an integer division per step costs more than the record
            let save_now = save_count == 0;
            save_count = if save_now { se - 1 } else { save_count - 1 };
            if nc > 0 {
                ctl_count = if ctl_count == 0 {
                    nc - 1
                } else {
                    ctl_count - 1
                };
            }
            if keep && save_now {
                let kk = saved;
                saved += 1;
                let [v1, v2, v3] = self.lyapunov(&x, &aux);
                let sig: [V<L>; 16] = [
                    x[ix::X1],
                    x[ix::X2],
                    x[ix::X3],
                    aux.xv,
                    aux.refs.yd,
                    e,
                    aux.ctl.u,
                    aux.ctl.v_hat,
                    aux.d,
                    aux.ctl.d_hat,
                    aux.ctl.d3_hat,
                    v1,
                    v2,
                    v3,
                    aux.ps,
                    aux.qs,
                ];
                for l in 0..L {
                    if alive[l] {
                        let base = l * ns * nsave;
                        for (s, v) in sig.iter().enumerate() {
                            traj[base + s * nsave + kk] = v.0[l];
                        }
                    }
                }
            }
            if i == n || !alive.iter().any(|&a| a) {
                break;
            }
            match sim.method {
                Method::Euler => {
                    for &j in act {
                        x[j] = x[j] + h * k1[j];
                    }
                }
                Method::Implicit => {
                    let sd = sdirk
                        .as_mut()
                        .expect("stepper built for the implicit method");
                    let mut sys = ImplicitLoop {
                        g: self,
                        x,
                        dx: z,
                        idx: imp_idx,
                        n: imp_n,
                        noise,
                        held: sampled.copied(),
                    };
                    sys.gather(&x, &mut xs);
                    if sd.step(&mut sys, t, h, &mut xs).is_err() {
                        for l in 0..L {
                            if alive[l] {
                                alive[l] = false;
                                out[l] = Outcome {
                                    status: 1,
                                    t_stop: t,
                                };
                            }
                        }
                        break;
                    }
                    sys.scatter(&xs);
                    x = sys.x;
                    if nc == 0 {
                        for j in levant {
                            if act.contains(&j) {
                                x[j] = x[j] + h * k1[j];
                            }
                        }
                    }
                }
                Method::Rk4 => {
                    let t1 = (i + 1) as f64 * dt;
                    let th = t + 0.5 * h;
                    let sh = self.sig::<FAST>(&exo, th, At::Half, &x);
                    // fused: the stage sums are on the loop's critical path
                    let hh = V::splat(0.5 * h);
                    stage_state(&mut tmp, &x, act, hh, &k1, &aux);
                    let sh = if f.filtered {
                        self.sig::<FAST>(&exo, th, At::Half, &tmp)
                    } else {
                        sh
                    };
                    let a2 = self.rhs::<FAST, false>(th, false, &tmp, &sh, noise, sampled, &mut k2);
                    stage_state(&mut tmp, &x, act, hh, &k2, &a2);
                    let sh = if f.filtered {
                        self.sig::<FAST>(&exo, th, At::Half, &tmp)
                    } else {
                        sh
                    };
                    let a3 = self.rhs::<FAST, false>(th, false, &tmp, &sh, noise, sampled, &mut k3);
                    stage_state(&mut tmp, &x, act, V::splat(h), &k3, &a3);
                    let s1 = self.sig::<FAST>(&exo, t1, At::End, &tmp);
                    let a4 = self.rhs::<FAST, false>(t1, true, &tmp, &s1, noise, sampled, &mut k4);
                    let (two, w) = (V::splat(2.0), V::splat(h / 6.0));
                    for &j in act {
                        let s = k3[j].mul_add(two, k2[j].mul_add(two, k1[j]));
                        x[j] = if j == ix::X3 {
                            Slope {
                                rest: s + a4.dx3.rest,
                                ..a4.dx3
                            }
                            .step(x[j], w)
                        } else {
                            (s + k4[j]).mul_add(w, x[j])
                        };
                    }
                }
            }
        }
        for l in 0..L {
            let m = &mut metrics[l * METRICS.len()..(l + 1) * METRICS.len()];
            acc.write(l, dt, out[l], m);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fused flow equals the textbook c·φ/g·ssqrt(head_valve/ρ)/√head_law to rounding, for
    /// both signs of φ, for a floored law head, and past the valve's reversal (|x3| > Ps).
    #[test]
    fn law_flow_is_the_textbook_flow() {
        let (ps, rho, c) = (7e6, 850.0, 3.7e3);
        let floor = 0.01 * ps;
        let mut worst = 0.0f64;
        for i in 0..=400 {
            let x3 = -1.2 * ps + 2.4 * ps * i as f64 / 400.0;
            for phi_g in [2.5e-3, -2.5e-3, 1e-9, -7.0] {
                let s = if phi_g < 0.0 { -1.0 } else { 1.0 };
                let head_law = (ps - s * x3).max(floor);
                let hv = (ps - s * x3) / rho;
                let textbook = c * phi_g * hv.signum() * hv.abs().sqrt() / head_law.sqrt();
                let (coef, root) = law_flow(
                    V([c * phi_g]),
                    V([phi_g]),
                    V([ps]),
                    V([x3]),
                    V([1.0 / rho]),
                    V([head_law]),
                );
                let fused = coef.0[0] * root.0[0];
                let scale = (c * phi_g).abs() * (2.2 * ps / rho).sqrt() / floor.sqrt();
                worst = worst.max((fused - textbook).abs() / scale);
                assert_eq!(fused == 0.0, textbook == 0.0, "x3 {x3}, φ/g {phi_g}");
                assert!(fused.signum() == textbook.signum() || textbook == 0.0);
            }
        }
        assert!(worst < 4e-16, "largest error {worst:e} of the flow's scale");
    }
}
