//! The closed loop's right-hand side: the law (or its held sample), the reference prefilter,
//! the spool, the supply and the plant, generic over the lane type.

use super::exo::Sig;
use super::layout::{ix, X};
use super::Group;
use crate::common::table::Table;
use crate::config::ControllerKind;
use crate::control::backstepping::Refs;
use crate::control::law::Ctl;
use crate::control::{dob, levant};
use crate::lanes::{Slope, V};
use crate::model::{cylinder, supply, valve};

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

impl<const L: usize> Group<L> {
    #[inline(always)]
    pub(crate) fn table(tb: &Table, t: f64, left: bool) -> f64 {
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
    pub(crate) fn controller<const FAST: u8>(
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
                    let ql = valve::load_flow(k.cdw_m, xv_c, x3, ps_c, k.inv_rho_m);
                    let f3 = cylinder::pressure_rate(k.c4m, m.ap, m.ctl, v, x3, ql);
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
                let (u, di, dd) = k
                    .pid
                    .control(r.yd - y, x[ix::PI], x[ix::PD], self.plant.u_max);
                dx[ix::PI] = di;
                dx[ix::PD] = dd;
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
    pub(crate) fn supply(&self, pump: bool, q_pump: V<L>, xv: V<L>, x: &X<L>) -> V<L> {
        if !pump {
            self.plant.ps
        } else {
            let alg = supply::supply_pressure(&self.plant, self.pump.c2, q_pump, xv, x[ix::X3]);
            V::select_pos(self.pump.vs, x[ix::PS], alg)
        }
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
        let mut dx = [V::splat(0.0); super::NX];
        let a = self.rhs::<0, true>(t, false, x, &sig, V::splat(0.0), None, &mut dx);
        (dx, a.ctl.u)
    }

    /// Closed-loop derivatives. `held` is Some(u) when the controller is sampled (ZOH); with
    /// `AUX` false only ẋ3's two terms of the returned `Aux` are filled in.
    #[inline(always)]
    pub(crate) fn rhs<const FAST: u8, const AUX: bool>(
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
        // the load pressure (what the controller sees); with two chambers x[X3] is pA
        let x3 = self.seen_pressure::<FAST>(x);
        let pump = f.pump;
        let q_pump = if pump {
            self.pump.q_scale * Self::table(&self.s.pump_flow, t, left)
        } else {
            zero
        };
        let xv_state = x[ix::XV];
        let ctl = match held {
            // between grid points only the held u is used: the rest of a wide Ctl is not copied
            Some(c) if !AUX => Ctl {
                u: c.u,
                ..Ctl::default()
            },
            Some(c) => *c,
            None => {
                // the measured supply uses the spool state (with no lag the algebraic p1 would
                // need xv, which needs u)
                let ps_meas = if f.supply_measured {
                    self.supply(pump, q_pump, xv_state, x)
                } else {
                    zero
                };
                let y = self.measure::<FAST>(x[ix::X1], noise);
                self.controller::<FAST>(t, left, y, x3, ps_meas, x, &sig.refs, dx)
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
        } else if f.valve2 {
            self.spool2(xv_cmd, x, dx)
        } else {
            xv_cmd
        };
        let xv = if f.xv_lim { xv.sat(p.xv_max) } else { xv };
        let ps = self.supply(pump, q_pump, xv, x);
        let x2 = x[ix::X2];
        dx[ix::X1] = x2;
        let fx = if f.friction || f.stops {
            self.extra_force::<FAST>(x[ix::X1], x2)
        } else {
            zero
        };
        if f.two_chamber {
            let (acc, dpa, dpb) = self.two_chamber(x, xv, ps, sig.d, sig.qd, fx);
            dx[ix::X2] = acc;
            dx[ix::X3] = dpa;
            dx[ix::PB] = dpb;
            let dx3 = Slope {
                rest: dpa,
                coef: zero,
                root: zero,
            };
            return if AUX {
                Aux {
                    ctl: Ctl { u: u_s, ..ctl },
                    refs: sig.refs,
                    d: sig.d,
                    xv,
                    ps,
                    qs: zero,
                    dx3,
                }
            } else {
                Aux {
                    dx3,
                    ..Aux::default()
                }
            };
        }
        dx[ix::X2] = cylinder::acceleration(p.ap, p.k, p.b, k.inv_mp, [x[ix::X1], x2, x3], sig.d);
        if f.friction || f.stops {
            dx[ix::X2] = dx[ix::X2] + fx * k.inv_mp;
        }
        let backstepping = matches!(
            f.kind,
            ControllerKind::BacksteppingDob | ControllerKind::Backstepping
        );
        let direct = backstepping && held.is_none() && !pump;
        // the flow term c4·Cd·w·xv·ssqrt(head/ρ) (docs/model.md) from the spool position; computed
        // only where it is used (no closure: one left out of line makes the compiler keep
        // every field of the law's output)
        let lab_valve = f.valve2 || f.xv_lim;
        let general = if !direct || f.lag || f.sat || lab_valve {
            let xv = if !direct || lab_valve {
                // the spool as it is (for the lanes that leave the law's form the same bits as
                // the shortcut below)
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
            let dir = if f.lag || pump || direct || f.valve2 || f.xv_lim {
                xv
            } else {
                ctl.u
            };
            let root = if pump || L > 1 {
                valve::root(ps, dir, x3, k.inv_rho_p)
            } else {
                // one run: both directions' roots at once, before u is known
                let r = valve::root_both_ways(ps.0[0], x3.0[0], k.inv_rho_p.0[0]);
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
                // one run: both signs at once, before φ is known
                let hl = k.law.heads(x3.0[0], self.model.ps.0[0]);
                // SAFETY: `avx` is set only where the CPU has AVX
                let (c, r) = unsafe {
                    valve::law_flow_pair(
                        kp.0[0],
                        ctl.phi_g.0[0],
                        ps.0[0],
                        x3.0[0],
                        k.inv_rho_p.0[0],
                        hl,
                    )
                };
                (V::splat(c), V::splat(r))
            } else {
                valve::law_flow(kp, ctl.phi_g, ps, x3, k.inv_rho_p, ctl.head)
            };
            if f.lag || f.sat || lab_valve {
                // the law's form where the spool follows u without lag and |u| ≤ u_max
                let within = V::select_pos(
                    k.no_lag,
                    k.u_max2 * ctl.head - ctl.phi_g * ctl.phi_g,
                    V::splat(-1.0),
                );
                let within = if lab_valve {
                    V::select_pos(k.plain_valve, within, V::splat(-1.0))
                } else {
                    within
                };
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
            rest: cylinder::pressure_rest(k.c4p, p.ap, p.ctl, x2, x3, sig.qd),
            coef,
            root,
        };
        dx[ix::X3] = dx3.value();
        let qs = if pump {
            let qs = valve::supply_flow(k.cdw_p, xv, x3, ps, k.inv_rho_p);
            dx[ix::PS] = supply::pressure_rate(k.vs_ratio, q_pump, self.pump.c2, x[ix::PS], qs);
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
}
