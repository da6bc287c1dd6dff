//! Explicit stages over a state of lanes (Euler is x + h·k1; RK4 below). One state, `slope_at`,
//! has its derivative carried as a [`Slope`] whose valve root is added last, which keeps the
//! stage sums off the root's latency; `act` lists the states the structure integrates.

use crate::lanes::{Slope, V};

/// Euler: x ← x + h·k over the active states.
#[inline(always)]
pub fn euler<const L: usize, const N: usize>(
    x: &mut [V<L>; N],
    act: &[usize],
    h: V<L>,
    k: &[V<L>; N],
) {
    for &j in act {
        x[j] = x[j] + h * k[j];
    }
}

/// A stage's state x + c·k, the `slope_at` state's root added last.
#[inline(always)]
pub fn stage_state<const L: usize, const N: usize>(
    tmp: &mut [V<L>; N],
    x: &[V<L>; N],
    act: &[usize],
    c: V<L>,
    k: &[V<L>; N],
    slope_at: usize,
    slope: &Slope<L>,
) {
    for &j in act {
        tmp[j] = if j == slope_at {
            slope.step(x[j], c)
        } else {
            k[j].mul_add(c, x[j])
        };
    }
}

/// Classic RK4's update x ← x + h/6·(k1 + 2k2 + 2k3 + k4), the `slope_at` state's fourth-stage
/// root added last (`last` is that stage's slope).
#[inline(always)]
pub fn rk4_update<const L: usize, const N: usize>(
    x: &mut [V<L>; N],
    act: &[usize],
    h: f64,
    k: [&[V<L>; N]; 4],
    slope_at: usize,
    last: &Slope<L>,
) {
    let [k1, k2, k3, k4] = k;
    let (two, w) = (V::splat(2.0), V::splat(h / 6.0));
    for &j in act {
        let s = k3[j].mul_add(two, k2[j].mul_add(two, k1[j]));
        x[j] = if j == slope_at {
            Slope {
                rest: s + last.rest,
                ..*last
            }
            .step(x[j], w)
        } else {
            (s + k4[j]).mul_add(w, x[j])
        };
    }
}

/// A stage's state tmp = x + c·k over a state of any size (the networks').
#[inline(always)]
pub fn stage_slice<const L: usize>(tmp: &mut [V<L>], x: &[V<L>], c: f64, k: &[V<L>]) {
    for j in 0..x.len() {
        tmp[j] = x[j] + c * k[j];
    }
}

/// Euler x ← x + h·k over a state of any size.
#[inline(always)]
pub fn euler_slice<const L: usize>(x: &mut [V<L>], h: f64, k: &[V<L>]) {
    for j in 0..x.len() {
        x[j] = x[j] + h * k[j];
    }
}

/// Classic RK4's update x ← x + h/6·(k1 + 2k2 + 2k3 + k4) over a state of any size.
#[inline(always)]
pub fn rk4_slice<const L: usize>(x: &mut [V<L>], h: f64, k: [&[V<L>]; 4]) {
    let [k1, k2, k3, k4] = k;
    for j in 0..x.len() {
        x[j] = x[j] + (h / 6.0) * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
    }
}
