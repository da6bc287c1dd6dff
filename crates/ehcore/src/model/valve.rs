//! The servo valve's orifice flows, written once (see docs/model.md).
//!
//! A critically lapped four-way spool opening xv meters the load flow through the edge its
//! sign picks, across the head Ps − sgn(xv)·x3:
//!
//! ```text
//! QL = Cd·w·xv·ssqrt((Ps − sgn(xv)·x3)/ρ)        reversing past |x3| = Ps
//! Qs = Cd·w·|xv|·sqrt(max(Ps − sgn(xv)·x3, 0)/ρ)  drawn from the supply
//! ```
//!
//! Every function is generic over the lane count (`V<1>` is one run), takes the products the
//! step loop derives once (Cd·w, 1/ρ), and is what the one-run path, the lanes, the law's own
//! valve model and the observers all call, so their numbers agree bit for bit. The fused
//! form the backstepping law allows ([`law_flow`], [`law_flow_pair`]) and the linearisation
//! the step-size guidance uses ([`coefficients`]) live here too.

use crate::config::Plant;
use crate::lanes::{self, V};

/// The head over ρ across the edge that a spool of sign `dir` opens: (Ps − sgn(dir)·x3)/ρ.
#[inline(always)]
pub fn head<const L: usize>(ps: V<L>, dir: V<L>, x3: V<L>, inv_rho: V<L>) -> V<L> {
    (ps - dir.sgn1() * x3) * inv_rho
}

/// The orifice's root ssqrt((Ps − sgn(dir)·x3)/ρ): QL = Cd·w·xv·root.
#[inline(always)]
pub fn root<const L: usize>(ps: V<L>, dir: V<L>, x3: V<L>, inv_rho: V<L>) -> V<L> {
    head(ps, dir, x3, inv_rho).ssqrt()
}

/// One run's roots for both spool directions at once, (+, −) in lanes (0, 1), before the
/// sign is known; lane for lane the operations of [`root`].
#[inline(always)]
pub fn root_both_ways(ps: f64, x3: f64, inv_rho: f64) -> V<2> {
    (V([ps - x3, ps + x3]) * inv_rho).ssqrt()
}

/// Load flow QL = Cd·w·xv·ssqrt((Ps − sgn(xv)·x3)/ρ), `cdw` = Cd·w.
#[inline(always)]
pub fn load_flow<const L: usize>(cdw: V<L>, xv: V<L>, x3: V<L>, ps: V<L>, inv_rho: V<L>) -> V<L> {
    cdw * xv * root(ps, xv, x3, inv_rho)
}

/// Flow drawn from the supply Qs = Cd·w·|xv|·sqrt(max(Ps − sgn(xv)·x3, 0)/ρ), `cdw` = Cd·w.
#[inline(always)]
pub fn supply_flow<const L: usize>(cdw: V<L>, xv: V<L>, x3: V<L>, ps: V<L>, inv_rho: V<L>) -> V<L> {
    cdw * xv.abs() * ((ps - xv.sgn1() * x3).max(V::splat(0.0)) * inv_rho).sqrt()
}

/// The valve's flow term under the law's u = φ/g/√head_law, c·φ/g·ssqrt(head_valve/ρ)/√head_law,
/// as (c·φ/g/head_law·sgn h)·√|h| with h = head_valve/ρ·head_law (one root, one division, both
/// started as soon as x3 is known), returned as its two factors. `kp` = c·φ/g; `dir` is φ/g,
/// whose sign picks the head as the law's does.
#[inline(always)]
pub fn law_flow<const L: usize>(
    kp: V<L>,
    dir: V<L>,
    ps: V<L>,
    x3: V<L>,
    inv_rho: V<L>,
    head_law: V<L>,
) -> (V<L>, V<L>) {
    let hv = head(ps, dir, x3, inv_rho);
    (
        (kp * (1.0 / head_law)).mul_sgn(hv),
        (hv.abs() * head_law).sqrt(),
    )
}

/// [`law_flow`] for one run with both signs computed at once before φ is known (`heads_law`
/// the law's heads for (+, −), `phi_g` picks the pair's lane); lane for lane the operations of
/// `law_flow`, so one run equals its batch row bit for bit.
///
/// # Safety
/// The CPU must have AVX (the pick is a permute).
#[inline(always)]
pub unsafe fn law_flow_pair(
    kp: f64,
    phi_g: f64,
    ps: f64,
    x3: f64,
    inv_rho: f64,
    heads_law: V<2>,
) -> (f64, f64) {
    let hv = V([ps - x3, ps + x3]) * inv_rho;
    let c = lanes::mul_sgn_pair(V::splat(kp) * lanes::recip_pair(heads_law), hv);
    let r = lanes::sqrt_abs_mul_pair(hv, heads_law);
    // SAFETY: the caller guarantees AVX
    unsafe { (lanes::pick_pair(phi_g, c), lanes::pick_pair(phi_g, r)) }
}

/// Valve flow gain Kq = ∂QL/∂xv and flow-pressure coefficient Kc = −∂QL/∂x3 at (x3, xv), the
/// head floored at 1e-6·Ps (the linearisation of [`load_flow`]).
pub fn coefficients(p: &Plant, x3: f64, xv: f64) -> (f64, f64) {
    let sig = if xv < 0.0 { -1.0 } else { 1.0 };
    let head = (p.ps - sig * x3).max(HEAD_FLOOR * p.ps);
    let kq = p.cd * p.w * (head / p.rho).sqrt();
    let kc = p.cd * p.w * xv.abs() / (2.0 * (p.rho * head).sqrt());
    (kq, kc)
}

/// The head floor of [`coefficients`], as a fraction of Ps (keeps Kc finite at a closed edge).
const HEAD_FLOOR: f64 = 1e-6;

/// The critically lapped four-edge valve's chamber flows (QA into A, QB out of B), each edge
/// Cd·w·xv·ssqrt(2·Δp/ρ): xv ≥ 0 opens P→A and B→T, xv < 0 opens A→T and P→B.
/// `cdw` = Cd·w, `two_rho` = 2/ρ.
#[inline(always)]
pub fn chamber_flows<const L: usize>(
    cdw: V<L>,
    xv: V<L>,
    pa: V<L>,
    pb: V<L>,
    ps: V<L>,
    pt: V<L>,
    two_rho: V<L>,
) -> (V<L>, V<L>) {
    let s = xv.sgn1();
    let ha = V::select_pos(s, ps - pa, pa - pt);
    let hb = V::select_pos(s, pb - pt, ps - pb);
    let q = cdw * xv;
    (q * (ha * two_rho).ssqrt(), q * (hb * two_rho).ssqrt())
}

/// The second-order spool's acceleration xv'' = wn²·(kv·sat(u) − xv) − 2ζ·wn·xv'.
#[inline(always)]
pub fn spool_acceleration<const L: usize>(
    wn2: V<L>,
    two_zeta_wn: V<L>,
    cmd: V<L>,
    xv: V<L>,
    xvd: V<L>,
) -> V<L> {
    wn2 * (cmd - xv) - two_zeta_wn * xvd
}

/// Flow through a turbulent orifice (kq = Cd·A·sqrt(2/ρ)) in series with a laminar resistance
/// `r` [Pa·s/m³] under the pressure difference `d`, and its derivative dq/dd.
///
/// Solves |d| = r·|q| + q²/kq² in the cancellation-free form
/// |q| = 2·kq·|d|/(r·kq + sqrt(r²·kq² + 4|d|)); dq/dd = kq²/(r·kq² + 2|q|) (= 1/r at d = 0).
#[inline]
pub fn branch_flow(kq: f64, r: f64, d: f64) -> (f64, f64) {
    if kq <= 0.0 {
        return (0.0, 0.0);
    }
    let a = d.abs();
    let rk = r * kq;
    let qa = 2.0 * kq * a / (rk + (rk * rk + 4.0 * a).sqrt());
    let k2 = kq * kq;
    let dq = k2 / (r * k2 + 2.0 * qa);
    (if d < 0.0 { -qa } else { qa }, dq)
}

/// [`branch_flow`] over lanes, branch-free (the same operations: each lane's result is the
/// scalar function's, bit for bit, for any kq ≥ 0 and finite d).
#[inline(always)]
pub fn branch_flow_lanes<const L: usize>(kq: V<L>, r: V<L>, d: V<L>) -> (V<L>, V<L>) {
    let a = d.abs();
    let rk = r * kq;
    let qa = 2.0 * kq * a / (rk + (rk * rk + 4.0 * a).sqrt());
    let k2 = kq * kq;
    let dq = k2 / (r * k2 + 2.0 * qa);
    let z = V::splat(0.0);
    (
        V::select_pos(kq, qa.mul_sgn(d), z),
        V::select_pos(kq, dq, z),
    )
}

/// The orifice q = k·ssqrt(Δp), k = cd·A·sqrt(2/ρ), and dq/dΔp. With `p_lam` > 0 the flow is
/// linear for |Δp| < p_lam, k·Δp/sqrt(p_lam) (continuous at p_lam); with p_lam = 0 the slope
/// near Δp = 0 is the one at |Δp| = 1 Pa, so it stays finite for a Newton solve (a closed
/// orifice, k = 0, gives 0).
#[inline(always)]
pub fn orifice<const L: usize>(k: V<L>, dp: V<L>, p_lam: V<L>) -> (V<L>, V<L>) {
    let a = dp.abs();
    let one = V::splat(1.0);
    let lam = p_lam.max(V::splat(0.0));
    // turbulent unless |Δp| < p_lam
    let turb = (k * dp.ssqrt(), k * 0.5 / a.max(one).sqrt());
    let inv = 1.0 / lam.max(V::splat(f64::MIN_POSITIVE)).sqrt();
    let linear = (k * dp * inv, k * inv);
    let is_lam = lam - a; // > 0 inside the laminar region
    (
        V::select_pos(is_lam, linear.0, turb.0),
        V::select_pos(is_lam, linear.1, turb.1),
    )
}

/// A poppet's opening area_max·clamp((Δp − p_crack)/(p_full − p_crack), 0, 1) and its slope by
/// Δp (0 outside the band): the relief and check valves' law.
#[inline(always)]
pub fn poppet<const L: usize>(
    dp: V<L>,
    p_crack: V<L>,
    p_full: V<L>,
    area_max: V<L>,
) -> (V<L>, V<L>) {
    let z = V::splat(0.0);
    let gain = area_max / (p_full - p_crack);
    let over = dp - p_crack;
    let area = (over * gain).max(z).min(area_max);
    let slope = V::select_pos(over, V::select_pos(p_full - dp, gain, z), z);
    (area, slope)
}

/// An orifice whose area depends on its own pressure drop (a poppet): q = orifice(area(Δp), Δp)
/// and the whole dq/dΔp, the opening's part included (`k_area` = cd·sqrt(2/ρ)).
#[inline(always)]
pub fn poppet_flow<const L: usize>(
    k_area: V<L>,
    dp: V<L>,
    area: V<L>,
    darea: V<L>,
) -> (V<L>, V<L>) {
    let (q, dq) = orifice(k_area * area, dp, V::splat(0.0));
    (q, dq + k_area * darea * dp.ssqrt())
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
