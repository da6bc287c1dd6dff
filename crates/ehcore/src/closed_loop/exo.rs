//! Exogenous signals (reference, load force, flow disturbance) at the stages of a step: from
//! rotating sine generators on the grid, or from libm at any time for the implicit stepper.

use super::layout::{ix, X};
use super::Group;
use crate::common::signals::{self, SineGen};
use crate::config::{Disturbance, RefKind};
use crate::control::backstepping::Refs;
use crate::lanes::V;

/// Exogenous signals at one stage time.
#[derive(Clone, Copy, Debug, Default)]
pub struct Sig<const L: usize> {
    pub refs: Refs<L>,
    pub d: V<L>,
    pub qd: V<L>,
}

/// Where a stage sits in the step: the grid point, half a step on, or the step's end.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum At {
    Grid,
    Half,
    End,
}

/// Sine generators for the exogenous signals, advanced along the grid.
pub(crate) struct Exo<const L: usize> {
    pub(crate) r: Option<SineGen<L>>,
    pub(crate) d: SineGen<L>,
    pub(crate) q: SineGen<L>,
}

impl<const L: usize> Group<L> {
    pub(crate) fn exo(&self) -> Exo<L> {
        let dt = self.sim.dt;
        Exo {
            r: (self.s.reference == RefKind::Sine)
                .then(|| SineGen::new(self.reference.frequency, self.reference.phase, dt)),
            d: SineGen::new(self.dist.frequency, self.dist.phase, dt),
            q: SineGen::new(self.fdist.frequency, self.fdist.phase, dt),
        }
    }

    #[inline(always)]
    pub(crate) fn dist_value(d: &Disturbance<V<L>>, sin: V<L>, t: f64) -> V<L> {
        let step = V::select_pos(
            V::splat(t) - d.step_time + V::splat(f64::MIN_POSITIVE),
            d.step,
            V::splat(0.0),
        );
        d.offset + d.amplitude * sin + step
    }

    /// Exogenous signals at grid point i (`at` Grid), i + ½ (Half) or i + 1 (End).
    #[inline(always)]
    pub(crate) fn sig<const FAST: u8>(&self, exo: &Exo<L>, t: f64, at: At, x: &X<L>) -> Sig<L> {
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
        // a step acts from the step that starts on its grid point: decided at the middle of the
        // step this stage belongs to, so a step on t_(i+1) stays out of step i's last stage
        let half = 0.5 * self.sim.dt;
        let ts = match at {
            At::Grid => t + half,
            At::Half => t,
            At::End => t - half,
        };
        let d = Self::dist_value(&self.dist, ds, ts);
        let qd = if f.fdist {
            Self::dist_value(&self.fdist, pick(&exo.q).0, ts)
        } else {
            zero
        };
        Sig { refs, d, qd }
    }

    /// Exogenous signals at any time from libm (the implicit stepper's stage times are not on
    /// the grid the rotating generators follow).
    pub(crate) fn sig_exact(&self, t: f64, x: &X<L>) -> Sig<L> {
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
}
