//! `V<L>`: L runs stepped in lock-step, one f64 per lane.
//!
//! Every operation is lane-wise IEEE arithmetic, so lane `i` of `V<L>` computes exactly what
//! `V<1>` computes for the same run: results do not depend on how runs are grouped.

use core::ops::{Add, AddAssign, Div, Mul, Neg, Sub};

const SIGN: u64 = 1 << 63;

/// All ones when `c`, else zero.
#[inline(always)]
fn mask(c: bool) -> u64 {
    (c as u64).wrapping_neg()
}

/// Cache-line aligned: a 16-lane value is two AVX-512 registers, and spilled or stored at an
/// 8-byte boundary half its loads and stores would split a line (10–15 % of the batch loop's
/// time, varying with the stack layout of unrelated code). Not in debug builds, where every
/// temporary lives on the stack and one-lane values eight times their size would overflow it.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(not(debug_assertions), repr(align(64)))]
pub struct V<const L: usize>(pub [f64; L]);

impl<const L: usize> Default for V<L> {
    #[inline(always)]
    fn default() -> Self {
        Self([0.0; L])
    }
}

impl<const L: usize> V<L> {
    #[inline(always)]
    pub fn splat(x: f64) -> Self {
        Self([x; L])
    }
    /// self·a + b rounded once (an FMA instruction where the build has one, else libm's fma:
    /// the same result on every build).
    #[inline(always)]
    pub fn mul_add(self, a: Self, b: Self) -> Self {
        let mut r = self.0;
        for i in 0..L {
            r[i] = r[i].mul_add(a.0[i], b.0[i]);
        }
        Self(r)
    }
    /// self·sgn(s) with sgn(±0) = +1, as a sign flip.
    #[inline(always)]
    pub fn mul_sgn(self, s: Self) -> Self {
        self.zip(s, |a, b| {
            f64::from_bits(a.to_bits() ^ (mask(b < 0.0) & SIGN))
        })
    }
    #[inline(always)]
    pub fn map(self, f: impl Fn(f64) -> f64) -> Self {
        let mut r = self.0;
        for v in r.iter_mut() {
            *v = f(*v);
        }
        Self(r)
    }
    #[inline(always)]
    pub fn zip(self, o: Self, f: impl Fn(f64, f64) -> f64) -> Self {
        let mut r = self.0;
        for i in 0..L {
            r[i] = f(r[i], o.0[i]);
        }
        Self(r)
    }
    #[inline(always)]
    pub fn sqrt(self) -> Self {
        self.map(f64::sqrt)
    }
    /// e^x lane by lane, vectorisable (see [`math`]).
    #[inline(always)]
    pub fn exp(self) -> Self {
        self.map(math::exp)
    }
    /// tanh x lane by lane, vectorisable (see [`math`]). Where every lane is at least
    /// [`math::TANH_ONE`] from 0 the result is ±1 and the series is skipped: the same bits
    /// either way (the friction's tanh(v/v_eps) sits there whenever the piston moves).
    #[inline(always)]
    pub fn tanh(self) -> Self {
        // one test for all lanes (a reduction, no early exit)
        let saturated = self
            .0
            .iter()
            .fold(true, |all, x| all & (x.abs() >= math::TANH_ONE));
        if saturated {
            self.map(|x| f64::from_bits(1.0f64.to_bits() | (x.to_bits() & SIGN)))
        } else {
            self.map(math::tanh)
        }
    }
    /// Rounded to integers, ties away from zero (`f64::round`), vectorisable.
    #[inline(always)]
    pub fn round(self) -> Self {
        self.map(math::round)
    }
    #[inline(always)]
    pub fn abs(self) -> Self {
        self.map(f64::abs)
    }
    /// sgn with sgn(0) = 0. Written with masks, not branches: the signs chatter (Levant,
    /// valve direction) and a mispredicted branch costs more than the arithmetic.
    #[inline(always)]
    pub fn sgn0(self) -> Self {
        self.map(|x| {
            let one = 1.0f64.to_bits();
            f64::from_bits(one & mask(x > 0.0)) - f64::from_bits(one & mask(x < 0.0))
        })
    }
    /// sgn with sgn(0) = +1.
    #[inline(always)]
    pub fn sgn1(self) -> Self {
        self.map(|x| f64::from_bits(1.0f64.to_bits() | (mask(x < 0.0) & SIGN)))
    }
    /// sgn(a)·sqrt(|a|).
    #[inline(always)]
    pub fn ssqrt(self) -> Self {
        self.map(|x| f64::from_bits(x.abs().sqrt().to_bits() | (mask(x < 0.0) & SIGN)))
    }
    #[inline(always)]
    pub fn max(self, o: Self) -> Self {
        self.zip(o, |a, b| if a > b { a } else { b })
    }
    #[inline(always)]
    pub fn min(self, o: Self) -> Self {
        self.zip(o, |a, b| if a < b { a } else { b })
    }
    /// Clip to [-lim, lim] lane-wise (lim may be +inf).
    #[inline(always)]
    pub fn sat(self, lim: Self) -> Self {
        self.max(-lim).min(lim)
    }
    /// Lane-wise `if c > 0 { a } else { b }`, without branches.
    #[inline(always)]
    pub fn select_pos(c: Self, a: Self, b: Self) -> Self {
        let mut r = b.0;
        for i in 0..L {
            let m = mask(c.0[i] > 0.0);
            r[i] = f64::from_bits((a.0[i].to_bits() & m) | (b.0[i].to_bits() & !m));
        }
        Self(r)
    }
    #[inline(always)]
    pub fn lane(&self, i: usize) -> f64 {
        self.0[i]
    }
}

macro_rules! binop {
    ($tr:ident, $f:ident, $op:tt) => {
        impl<const L: usize> $tr for V<L> {
            type Output = Self;
            #[inline(always)]
            fn $f(self, o: Self) -> Self {
                let mut r = self.0;
                for i in 0..L {
                    r[i] = r[i] $op o.0[i];
                }
                Self(r)
            }
        }
        impl<const L: usize> $tr<f64> for V<L> {
            type Output = Self;
            #[inline(always)]
            fn $f(self, o: f64) -> Self {
                let mut r = self.0;
                for v in r.iter_mut() {
                    *v = *v $op o;
                }
                Self(r)
            }
        }
        impl<const L: usize> $tr<V<L>> for f64 {
            type Output = V<L>;
            #[inline(always)]
            fn $f(self, o: V<L>) -> V<L> {
                let mut r = o.0;
                for v in r.iter_mut() {
                    *v = self $op *v;
                }
                V(r)
            }
        }
    };
}
binop!(Add, add, +);
binop!(Sub, sub, -);
binop!(Mul, mul, *);
binop!(Div, div, /);

impl<const L: usize> Neg for V<L> {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        self.map(|x| -x)
    }
}

impl<const L: usize> AddAssign for V<L> {
    #[inline(always)]
    fn add_assign(&mut self, o: Self) {
        *self = *self + o;
    }
}

/// A slope rest + coef·root whose root is the last operand to be ready (the valve's flow): a
/// stage adds it last, so the stage waits on one fused operation after the root.
#[derive(Clone, Copy, Debug, Default)]
pub struct Slope<const L: usize> {
    pub rest: V<L>,
    pub coef: V<L>,
    pub root: V<L>,
}

impl<const L: usize> Slope<L> {
    #[inline(always)]
    pub fn value(self) -> V<L> {
        self.root.mul_add(self.coef, self.rest)
    }
    /// x + c·slope, the root added last.
    #[inline(always)]
    pub fn step(self, x: V<L>, c: V<L>) -> V<L> {
        self.root.mul_add(self.coef * c, self.rest.mul_add(c, x))
    }
}

pub mod math;
mod pair;

pub use pair::{
    mul_sgn as mul_sgn_pair, pick as pick_pair, recip as recip_pair,
    sqrt_abs_mul as sqrt_abs_mul_pair,
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lanes_match_scalar() {
        let a = V([1.0, -2.0, 0.0, 9.0]);
        let b = V([3.0, 0.5, -1.0, 2.0]);
        let c = (a * b + a / b).sqrt();
        for i in 0..4 {
            let s = V([a.0[i]]) * V([b.0[i]]) + V([a.0[i]]) / V([b.0[i]]);
            assert_eq!(s.sqrt().0[0].to_bits(), c.0[i].to_bits());
        }
        assert_eq!(a.sgn0().0, [1.0, -1.0, 0.0, 1.0]);
        assert_eq!(a.sgn1().0, [1.0, -1.0, 1.0, 1.0]);
        assert_eq!(V([-4.0, 4.0]).ssqrt().0, [-2.0, 2.0]);
    }
}
