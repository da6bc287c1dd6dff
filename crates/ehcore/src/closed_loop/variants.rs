//! The structures compiled with their flags as constants, and the CPU-feature builds of the
//! step loop.

use super::layout::ix;
use super::{Group, Outcome};
use crate::config::{
    ControllerKind, Cylinder, Disturbance, RefKind, ServoConfig, Structure, SupplyModel,
};
#[cfg(target_arch = "x86_64")]
use crate::cpu::{simd_path, SimdPath};
use std::sync::atomic::AtomicBool;

/// The structural choices the step loop branches on. `Flags::FAST` is the paper's structure
/// (backstepping + DOB 1, Levant order 1, constant supply, no spool lag, no limit, no prefilter,
/// no flow disturbance): the loop is compiled once more with these as constants (`FAST` = 1,
/// and 2–4 for the variants below, see `Flags::fast`), so the hot path carries none of the
/// other branches.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Flags {
    pub(crate) kind: ControllerKind,
    pub(crate) measured: bool,
    pub(crate) order2: bool,
    pub(crate) supply_measured: bool,
    pub(crate) dob2: bool,
    pub(crate) pump: bool,
    pub(crate) filtered: bool,
    pub(crate) lag: bool,
    pub(crate) sat: bool,
    pub(crate) fdist: bool,
    /// a control period: the law is held between samples
    pub(crate) sampled: bool,
    /// the richer plant (docs/model.md): two-chamber cylinder, Stribeck friction, second-order
    /// valve, spool stroke limit, end stops, quantised position, delayed measurements
    pub(crate) two_chamber: bool,
    pub(crate) friction: bool,
    pub(crate) valve2: bool,
    pub(crate) xv_lim: bool,
    pub(crate) stops: bool,
    pub(crate) quant: bool,
    pub(crate) delay: bool,
}

impl Flags {
    /// The structure of a lane group: what its runs share and which options any lane uses.
    pub(crate) fn of(cfgs: &[&ServoConfig], s: &Structure) -> Flags {
        let fdist_on = cfgs.iter().any(|c| {
            c.flow_disturbance
                != Disturbance {
                    offset: 0.0,
                    amplitude: 0.0,
                    step: 0.0,
                    ..c.flow_disturbance
                }
        });
        Flags {
            kind: s.controller,
            measured: s.measured_velocity,
            order2: s.levant_order == 2,
            supply_measured: s.supply_measured,
            dob2: cfgs.iter().any(|c| c.gains.l3 > 0.0)
                && s.controller == ControllerKind::BacksteppingDob,
            pump: s.supply == SupplyModel::Pump,
            filtered: s.reference == RefKind::Filtered,
            lag: cfgs.iter().any(|c| c.plant.valve_tau > 0.0),
            sat: cfgs.iter().any(|c| c.plant.u_max.is_finite()),
            fdist: fdist_on,
            sampled: cfgs[0].sim.control_steps() > 0,
            two_chamber: s.cylinder == Cylinder::TwoChamber,
            friction: cfgs.iter().any(|c| c.plant.fc != 0.0 || c.plant.fs != 0.0),
            valve2: cfgs.iter().any(|c| c.plant.valve_wn > 0.0),
            xv_lim: cfgs.iter().any(|c| c.plant.xv_max.is_finite()),
            stops: cfgs
                .iter()
                .any(|c| c.plant.x_min.is_finite() || c.plant.x_max.is_finite()),
            quant: cfgs.iter().any(|c| c.noise.position_quant > 0.0),
            delay: s.delay > 0 && cfgs[0].sim.control_steps() > 0,
        }
    }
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
        two_chamber: false,
        friction: false,
        valve2: false,
        xv_lim: false,
        stops: false,
        quant: false,
        delay: false,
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
    /// The built-in `lab-servo` structure (docs/model.md, "Plants labs have"): the paper's law
    /// sampled with a delay on a quantised position, a two-chamber cylinder with friction, a
    /// second-order valve behind an input limit, and end stops.
    const LAB: Flags = Flags {
        sat: true,
        sampled: true,
        two_chamber: true,
        friction: true,
        valve2: true,
        stops: true,
        quant: true,
        delay: true,
        ..Flags::FAST
    };
    /// `LAB` with DOB 2 on (the robustness study's "backstepping-dob2").
    const LAB_DOB2: Flags = Flags {
        dob2: true,
        ..Flags::LAB
    };
    /// The structures with a loop of their own; `FAST` = i + 1 selects `COMPILED[i]`.
    const COMPILED: [Flags; 6] = [
        Flags::FAST,
        Flags::FAST_LIMIT,
        Flags::FAST_LAG,
        Flags::FAST_LAG_LIMIT,
        Flags::LAB,
        Flags::LAB_DOB2,
    ];
    /// The states `COMPILED[i]` integrates (what `active_set` gives for it), as constants:
    /// a constant list lets the compiler keep the state in registers.
    pub(crate) const COMPILED_ACTIVE: [&'static [usize]; 6] = {
        use ix::{P, PB, R, X1, X2, X3, XV, XVD, Z0, Z1};
        [
            &[X1, X2, X3, Z0, Z1, P],
            &[X1, X2, X3, Z0, Z1, P],
            &[X1, X2, X3, Z0, Z1, XV, P],
            &[X1, X2, X3, Z0, Z1, XV, P],
            &[X1, X2, X3, Z0, Z1, XV, XVD, PB, P],
            &[X1, X2, X3, Z0, Z1, XV, XVD, PB, P, R],
        ]
    };
    /// The structure's number for `Group::run_on` (0: branches at run time).
    pub(crate) fn fast(self) -> u8 {
        Flags::COMPILED
            .iter()
            .position(|&f| f == self)
            .map_or(0, |i| i as u8 + 1)
    }
}

pub(crate) fn cpu_has_avx() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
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
    #[inline(always)]
    pub(crate) fn fl<const FAST: u8>(&self) -> Flags {
        if FAST == 0 {
            self.flags
        } else {
            Flags::COMPILED[FAST as usize - 1]
        }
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
            5 => self.run_on::<5>(runs, traj, metrics, cancel),
            6 => self.run_on::<6>(runs, traj, metrics, cancel),
            _ => self.run_on::<0>(runs, traj, metrics, cancel),
        }
    }

    pub(crate) fn run_on<const FAST: u8>(
        &self,
        runs: [u64; L],
        traj: &mut [f64],
        metrics: &mut [f64],
        cancel: &AtomicBool,
    ) -> [Outcome; L] {
        #[cfg(target_arch = "x86_64")]
        match simd_path(L) {
            // SAFETY: `simd_path` gives Avx512 only on a CPU with AVX-512F and FMA
            SimdPath::Avx512 => {
                return unsafe { self.run_avx512::<FAST>(runs, traj, metrics, cancel) }
            }
            // SAFETY: `simd_path` gives Avx2 only on a CPU with AVX2 and FMA
            SimdPath::Avx2 => return unsafe { self.run_avx2::<FAST>(runs, traj, metrics, cancel) },
            SimdPath::Portable => {}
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closed_loop::layout::SIGNALS;
    use crate::metrics::METRICS;

    /// The built-in `lab-servo` plant on a short run, with DOB 2's gain, the mass and the
    /// breakaway force of a lane.
    fn lab_servo(l3: f64, m: f64, fs: f64) -> ServoConfig {
        let mut cfg = ServoConfig::lab_servo();
        for (k, v) in [
            ("sim.t_end", 0.03),
            ("sim.t_skip", 0.0),
            ("plant.m", m),
            ("plant.fs", fs),
            ("controller.l3", l3),
        ] {
            cfg.set(k, v).unwrap();
        }
        cfg
    }

    /// The compiled lab loops run exactly what the general loop runs, lane for lane.
    fn compiled_equals_general<const L: usize>(l3: f64, fast: u8) {
        let cfgs: [ServoConfig; L] =
            core::array::from_fn(|i| lab_servo(l3, 8.0 + 2.0 * i as f64, 90.0 - 5.0 * i as f64));
        let g = Group::<L>::new(core::array::from_fn(|i| &cfgs[i]));
        assert_eq!(g.flags.fast(), fast);
        let n = L * SIGNALS.len() * cfgs[0].sim.n_saved();
        let cancel = AtomicBool::new(false);
        let runs = [0u64; L];
        let (mut t0, mut m0) = (vec![0.0; n], vec![0.0; L * METRICS.len()]);
        let (mut t1, mut m1) = (t0.clone(), m0.clone());
        let o0 = g.run_on::<0>(runs, &mut t0, &mut m0, &cancel);
        let o1 = g.run(runs, &mut t1, &mut m1, &cancel);
        assert_eq!(o0, o1);
        assert!(o0.iter().all(|o| o.status == 0), "{o0:?}");
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&t0), bits(&t1));
        assert_eq!(bits(&m0), bits(&m1));
    }

    #[test]
    fn lab_servo_loops_equal_the_general_loop() {
        compiled_equals_general::<1>(0.0, 5);
        compiled_equals_general::<4>(0.0, 5);
        compiled_equals_general::<1>(300.0, 6);
        compiled_equals_general::<4>(300.0, 6);
    }
}
