//! The one Jacobian of the servo's closed loop: central finite differences of the right-hand
//! side the runs integrate (its two halves, [`plant_rhs`] with u held and [`law_at_sample`]),
//! with a step per state scaled to the state's magnitude. Differences rather than dual numbers:
//! the right-hand side is generic over the lane type `V<L>` but not over the scalar (its
//! tables, clamps and `sat` are written for f64), and every plant and law then stays written
//! once. The step 1e-6·max(|x|, typical) sits near the optimum ε^(1/3) of a central
//! difference (truncation O(h²) against round-off O(ε/h)); the round-off of the large sums a
//! term sits in leaves ~1e-8 relative on the paper's plant (solve/jacobian/tests.rs).
//!
//! [`servo_linear`] is the loop in measurement form at a state: the plant x' = A·x + bu·u +
//! bd·d, what the law reads m = cm·x, the law u = km·m + ko·o + kr·r and its observers
//! o' = gm·m + go·o + gr·r. [`sampled_map`] is the sampled-data loop over one control period
//! built from it (the plant by zero-order hold, the law at the samples, the observers by Euler,
//! the DSP's delay as past samples), as the runs advance it. The step-size guidance and the
//! Python `ehpy.linearize` both take a lab loop's matrices from here.

use super::guidance::eigen::{balance, balanced_eigenvalues};
use super::linear::{law_at_sample, plant_rhs};
use crate::closed_loop::{ix, NX};
use crate::config::{ControllerKind, Cylinder, ServoConfig, SupplyModel};
use nalgebra::DMatrix;

/// Relative difference step.
pub const REL_STEP: f64 = 1e-6;

/// Central differences of `f` (m outputs) at `x0`, column j with the step
/// `REL_STEP·max(|x0_j|, scale_j)`.
pub fn central(
    x0: &[f64],
    scale: &[f64],
    m: usize,
    mut f: impl FnMut(&[f64], &mut [f64]),
) -> DMatrix<f64> {
    let n = x0.len();
    let mut j = DMatrix::zeros(m, n);
    let (mut fp, mut fm) = (vec![0.0; m], vec![0.0; m]);
    let mut x = x0.to_vec();
    for c in 0..n {
        let h = REL_STEP * x0[c].abs().max(scale[c]);
        x[c] = x0[c] + h;
        f(&x, &mut fp);
        x[c] = x0[c] - h;
        f(&x, &mut fm);
        x[c] = x0[c];
        for r in 0..m {
            j[(r, c)] = (fp[r] - fm[r]) / (2.0 * h);
        }
    }
    j
}

/// The loop in measurement form at one state (see the module notes). `plant` and `obs` are the
/// indices (in the closed loop's state, `solve::linear::STATES`) of the plant's states and the
/// law's observer states, in the order of the matrices' rows and columns; the measurements are
/// (y, the load pressure the law sees, x2).
#[derive(Clone, Debug)]
pub struct ServoLinear {
    pub plant: Vec<usize>,
    pub obs: Vec<usize>,
    pub a: DMatrix<f64>,
    pub bu: DMatrix<f64>,
    pub bd: DMatrix<f64>,
    pub cm: DMatrix<f64>,
    pub km: DMatrix<f64>,
    pub ko: DMatrix<f64>,
    pub kr: DMatrix<f64>,
    pub gm: DMatrix<f64>,
    pub go: DMatrix<f64>,
    pub gr: DMatrix<f64>,
}

/// Whether the friction is at rest at velocity x2 (|x2| < 3·v_eps): its tanh is a switch
/// there, not a slope, and the linearisation keeps only the viscous b.
pub fn friction_at_rest(c: &ServoConfig, x2: f64) -> bool {
    let p = &c.plant;
    (p.fc > 0.0 || p.fs > 0.0) && x2.abs() < 3.0 * p.v_eps
}

/// The configuration differentiated: v̂ = x2 for Levant's differentiator (no derivative at zero
/// error) and the friction's stick left out at rest.
fn fd_config(c: &ServoConfig, x2: f64) -> ServoConfig {
    let mut c = c.clone();
    if matches!(
        c.structure.controller,
        ControllerKind::Backstepping | ControllerKind::BacksteppingDob
    ) {
        c.structure.measured_velocity = true;
    }
    if friction_at_rest(&c, x2) {
        c.plant.fc = 0.0;
        c.plant.fs = 0.0;
    }
    c
}

/// The plant's states (indices) and their typical magnitudes.
fn plant_layout(c: &ServoConfig) -> (Vec<usize>, Vec<f64>) {
    let p = &c.plant;
    let mut idx = vec![ix::X1, ix::X2, ix::X3];
    let mut scale = vec![1e-2, 1e-2, p.ps];
    if c.structure.cylinder == Cylinder::TwoChamber {
        idx.push(ix::PB);
        scale.push(p.ps);
    }
    if pump_state(c) {
        idx.push(ix::PS);
        scale.push(p.ps);
    }
    if p.valve_tau > 0.0 {
        idx.push(ix::XV);
        scale.push(p.kv);
    } else if p.valve_wn > 0.0 {
        idx.extend([ix::XV, ix::XVD]);
        scale.extend([p.kv, p.kv * p.valve_wn]);
    }
    (idx, scale)
}

/// Whether the pump-fed supply pressure is a state (a supply volume; without, it is algebraic
/// and solved inside the right-hand side).
fn pump_state(c: &ServoConfig) -> bool {
    c.structure.supply == SupplyModel::Pump && c.pump.vs > 0.0
}

/// The law's observer states (indices) and their typical magnitudes.
fn observer_layout(c: &ServoConfig) -> (Vec<usize>, Vec<f64>) {
    match c.structure.controller {
        ControllerKind::BacksteppingDob if c.gains.l3 > 0.0 => {
            (vec![ix::P, ix::R], vec![1e3, c.plant.ps])
        }
        ControllerKind::BacksteppingDob => (vec![ix::P], vec![1e3]),
        ControllerKind::Pid => (vec![ix::PD, ix::PI], vec![1e-3, 1e-3]),
        _ => (vec![], vec![]),
    }
}

/// The loop in measurement form at (t, x) with u held at `u` and load force `d` (see
/// [`ServoLinear`]).
pub fn servo_linear(c: &ServoConfig, t: f64, x: &[f64; NX], u: f64, d: f64) -> ServoLinear {
    let c = fd_config(c, x[ix::X2]);
    let p = &c.plant;
    let (pidx, pscale) = plant_layout(&c);
    let np = pidx.len();
    let z0: Vec<f64> = pidx.iter().map(|&i| x[i]).collect();
    let plant = |z: &[f64], u: f64, d: f64, out: &mut [f64]| {
        let mut xx = *x;
        for (k, &i) in pidx.iter().enumerate() {
            xx[i] = z[k];
        }
        let dx = plant_rhs(&c, t, &xx, u, d);
        for (k, &i) in pidx.iter().enumerate() {
            out[k] = dx[i];
        }
    };
    let a = central(&z0, &pscale, np, |z, o| plant(z, u, d, o));
    let saturated = u.abs() >= p.u_max;
    let bu = if saturated {
        DMatrix::zeros(np, 1)
    } else {
        central(&[u], &[1.0], np, |v, o| plant(&z0, v[0], d, o))
    };
    let bd = central(&[d], &[100.0], np, |v, o| plant(&z0, u, v[0], o));
    let two = c.structure.cylinder == Cylinder::TwoChamber;
    let mut cm = DMatrix::zeros(3, np);
    cm[(0, 0)] = 1.0;
    cm[(1, 2)] = 1.0;
    cm[(2, 1)] = 1.0;
    if two {
        let (aa, ab, ..) = p.chambers();
        cm[(1, 3)] = -ab / aa;
    }
    // the law, from what it reads, its observers and the reference
    let (oidx, oscale) = observer_layout(&c);
    let no = oidx.len();
    let meas0: Vec<f64> = (0..3)
        .map(|r| (0..np).map(|k| cm[(r, k)] * z0[k]).sum())
        .collect();
    let (_, _, r0) = law_at_sample(&c, t, x, [meas0[0], meas0[1], meas0[2]], None);
    let mut w0 = meas0.clone();
    w0.extend(oidx.iter().map(|&i| x[i]));
    w0.extend(r0);
    let mut wscale = vec![1e-2, p.ps, 1e-2];
    wscale.extend(oscale);
    wscale.extend([1e-2, 1e-1, 1.0, 10.0]);
    let j = central(&w0, &wscale, 1 + no, |w, o| {
        let mut xx = *x;
        for (k, &i) in oidx.iter().enumerate() {
            xx[i] = w[3 + k];
        }
        let r = &w[3 + no..];
        let (u, rates, _) = law_at_sample(
            &c,
            t,
            &xx,
            [w[0], w[1], w[2]],
            Some([r[0], r[1], r[2], r[3]]),
        );
        o[0] = u;
        for (k, &i) in oidx.iter().enumerate() {
            o[1 + k] = rates[i];
        }
    });
    let cols = |r0: usize, nr: usize, c0: usize, nc: usize| j.view((r0, c0), (nr, nc)).into_owned();
    ServoLinear {
        plant: pidx,
        obs: oidx,
        a,
        bu,
        bd,
        cm,
        km: cols(0, 1, 0, 3),
        ko: cols(0, 1, 3, no),
        kr: cols(0, 1, 3 + no, 4),
        gm: cols(1, no, 0, 3),
        go: cols(1, no, 3, no),
        gr: cols(1, no, 3 + no, 4),
    }
}

/// The state the guidance linearises at, from the load pressure `x3` and the spool opening `xv`
/// of its operating point: at rest at x1 = 0, the observers at 0, the two chambers (when the
/// cylinder has them) about (Ps + Pt)/2 with pA − (aB/aA)·pB = x3, the spool (a state with
/// spool dynamics) at xv; and the held u that opens it (xv/kv).
pub fn bare_state(c: &ServoConfig, x3: f64, xv: f64) -> ([f64; NX], f64) {
    let p = &c.plant;
    let mut x = [0.0; NX];
    x[ix::XV] = xv;
    if c.structure.cylinder == Cylinder::TwoChamber {
        let (aa, ab, ..) = p.chambers();
        let pb = 0.5 * (p.ps + p.pt);
        x[ix::PB] = pb;
        x[ix::X3] = x3 + ab / aa * pb;
    } else {
        x[ix::X3] = x3;
    }
    let u = if p.kv > 0.0 { xv / p.kv } else { 0.0 };
    if pump_state(c) {
        x[ix::PS] = supply_at_rest(c, &x, u);
    }
    (x, u)
}

/// The pump-fed supply pressure at which the supply node is at rest (ṗs = 0) at state `x` with
/// u held: the pump's flow equals its leakage and what the valve draws. ṗs falls as ps rises,
/// so bisection on the right-hand side itself finds it (no second copy of the supply's law).
fn supply_at_rest(c: &ServoConfig, x: &[f64; NX], u: f64) -> f64 {
    let rate = |ps: f64| {
        let mut xx = *x;
        xx[ix::PS] = ps;
        plant_rhs(c, 0.0, &xx, u, 0.0)[ix::PS]
    };
    let (mut lo, mut hi) = (0.0, c.plant.ps.max(1.0));
    while rate(hi) > 0.0 && hi < 1e3 * c.plant.ps.max(1.0) {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if rate(mid) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The sampled-data loop's one-period map at period `t` (> 0) from the loop in measurement form
/// (module notes), in the plant's, the observers' and then the delay line's states (with
/// `sim.delay` = j, the j past samples of the measurements the law reads).
pub fn sampled_map(c: &ServoConfig, lin: &ServoLinear, t: f64) -> DMatrix<f64> {
    let (np, no) = (lin.a.nrows(), lin.go.nrows());
    // [[Φ, Γ], [0, 0]] = exp([[A, bu], [0, 0]]·T), in balanced coordinates (x1 in metres, the
    // pressures in pascals)
    let mut aug = DMatrix::zeros(np + 1, np + 1);
    aug.view_mut((0, 0), (np, np)).copy_from(&lin.a);
    aug.view_mut((0, np), (np, 1)).copy_from(&lin.bu);
    let (augb, dg) = balance(&aug);
    let eb = (augb * t).exp();
    let e = DMatrix::from_fn(np + 1, np + 1, |i, j| eb[(i, j)] * dg[i] / dg[j]);
    let j = c.structure.delay;
    let used: Vec<usize> = if j > 0 {
        (0..3)
            .filter(|&i| lin.km[(0, i)] != 0.0 || (0..no).any(|r| lin.gm[(r, i)] != 0.0))
            .collect()
    } else {
        vec![]
    };
    let nw = used.len();
    let n = np + no + j * nw;
    let mut sel = DMatrix::zeros(3, n);
    if j == 0 {
        sel.view_mut((0, 0), (3, np)).copy_from(&lin.cm);
    } else {
        let last = np + no + (j - 1) * nw;
        for (q, &i) in used.iter().enumerate() {
            sel[(i, last + q)] = 1.0;
        }
    }
    let mut a = DMatrix::zeros(n, n);
    a.view_mut((0, 0), (np, np))
        .copy_from(&e.view((0, 0), (np, np)));
    let gs = &lin.gm * &sel * t;
    a.view_mut((np, 0), (no, n)).copy_from(&gs);
    for r in 0..no {
        for k in 0..no {
            a[(np + r, np + k)] += f64::from(u8::from(r == k)) + t * lin.go[(r, k)];
        }
    }
    for (q, &i) in used.iter().enumerate() {
        for k in 0..np {
            a[(np + no + q, k)] = lin.cm[(i, k)];
        }
    }
    for dd in 1..j {
        let (r0, c0) = (np + no + dd * nw, np + no + (dd - 1) * nw);
        for q in 0..nw {
            a[(r0 + q, c0 + q)] = 1.0;
        }
    }
    let mut k = &lin.km * &sel;
    for q in 0..no {
        k[(0, np + q)] += lin.ko[(0, q)];
    }
    // the law's u through the held plant: a + Γ·k
    for r in 0..np {
        for cc in 0..n {
            a[(r, cc)] += e[(r, np)] * k[(0, cc)];
        }
    }
    drop_unused(a, np)
}

/// The map without the law's states that nothing reads (e.g. a PID's integral with ki = 0): such
/// a state only accumulates, and its eigenvalue 1 is no divergence of the loop.
pub(crate) fn drop_unused(mut m: DMatrix<f64>, from: usize) -> DMatrix<f64> {
    loop {
        let n = m.nrows();
        let unused = (from..n).find(|&j| (0..n).all(|i| i == j || m[(i, j)] == 0.0));
        match unused {
            Some(j) => m = m.remove_row(j).remove_column(j),
            None => return m,
        }
    }
}

/// Spectral radius of a map (NaN when an eigenvalue is: the analysis gave up).
pub fn spectral_radius(m: &DMatrix<f64>) -> f64 {
    balanced_eigenvalues(m)
        .iter()
        .map(|l| l.norm())
        .fold(0.0, |a, b| if b.is_nan() { f64::NAN } else { a.max(b) })
}

#[cfg(test)]
mod tests;
