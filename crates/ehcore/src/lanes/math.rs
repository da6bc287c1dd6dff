//! exp, tanh and round written branch-free in plain IEEE arithmetic, so a lane loop of them
//! vectorises (libm's are calls, one lane at a time) and every lane computes exactly what one
//! run computes. exp is within 1 ulp of libm, tanh within 3, round is exact, over the whole
//! input range (tests below).
//!
//! exp: x = n·ln2 + r with |r| ≤ ln2/2 (Cody–Waite, ln2 in two parts), e^r − 1 by its Taylor
//! series to r¹³ (truncation below 1e-17 relative, evaluated by Estrin's scheme), e^x = (1 + (e^r − 1))·2^n with 2^n applied
//! as two normal factors so subnormal results round once. tanh(x) = sgn x·m/(m + 2) with
//! m = e^(2|x|) − 1, which has no cancellation near 0 (|x| is clipped at [`TANH_ONE`], past
//! which tanh is 1 in double).

/// 1.5·2^52: (x + MAGIC) − MAGIC is x rounded to the nearest integer (ties to even), |x| < 2^51
const MAGIC: f64 = 6_755_399_441_055_744.0;
/// 2^52: every double at least this large is an integer
const TWO52: f64 = 4_503_599_627_370_496.0;
/// ln 2 split so that n·LN2_HI is exact for |n| < 2^11 (fdlibm's constants)
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
const SIGN: u64 = 1 << 63;

/// 1/k! for k = 2 to 13: e^r − 1 = r + r²·Σ C[i]·r^i.
const C: [f64; 12] = [
    0.5,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5_040.0,
    1.0 / 40_320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
    1.0 / 6_227_020_800.0,
];

/// `if c { a } else { b }`: in a lane loop a select (one blend, or a max/min when it clips),
/// never a branch.
#[inline(always)]
fn pick(c: bool, a: f64, b: f64) -> f64 {
    if c {
        a
    } else {
        b
    }
}

/// |a| with the sign of s.
#[inline(always)]
fn with_sign(a: f64, s: f64) -> f64 {
    f64::from_bits((a.to_bits() & !SIGN) | (s.to_bits() & SIGN))
}

/// x rounded to an integer, ties to even (|x| < 2^51).
#[inline(always)]
fn nearest(x: f64) -> f64 {
    (x + MAGIC) - MAGIC
}

/// 2^n for an integer n in [−1022, 1023], from the bits.
#[inline(always)]
fn pow2(n: f64) -> f64 {
    // n + MAGIC + 1023 holds n + 1023 in its low mantissa bits; shifted up they are the exponent
    f64::from_bits((n + (MAGIC + 1023.0)).to_bits() << 52)
}

/// (n, r) with x = n·ln2 + r, |r| ≤ ln2/2 (|x| ≤ 2^10).
#[inline(always)]
fn reduce(x: f64) -> (f64, f64) {
    let n = nearest(x * core::f64::consts::LOG2_E);
    (n, (-n).mul_add(LN2_LO, (-n).mul_add(LN2_HI, x)))
}

/// e^r − 1 for |r| ≤ ln2/2, as r + r²·q(r) with q by Estrin's scheme: five fused steps deep
/// instead of Horner's twelve (one run waits on this chain in every RK stage).
#[inline(always)]
fn expm1_reduced(r: f64) -> f64 {
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let p = |i: usize| C[i + 1].mul_add(r, C[i]);
    let q0 = p(2).mul_add(r2, p(0));
    let q1 = p(6).mul_add(r2, p(4));
    let q2 = p(10).mul_add(r2, p(8));
    let q = q2.mul_add(r8, q1.mul_add(r4, q0));
    q.mul_add(r2, r)
}

/// e^x (NaN for NaN, 0 below −745.2, inf above 709.8).
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    // clipped where the result is already 0 or inf; NaN passes both tests untouched
    let xc = pick(x < -746.0, -746.0, pick(x > 710.0, 710.0, x));
    let (n, r) = reduce(xc);
    let n1 = nearest(0.5 * n);
    (1.0 + expm1_reduced(r)) * pow2(n1) * pow2(n - n1)
}

/// e^y − 1 for y in [0, 40] (or NaN).
#[inline(always)]
fn expm1_small(y: f64) -> f64 {
    let (n, r) = reduce(y);
    let s = pow2(n);
    s.mul_add(expm1_reduced(r), s - 1.0)
}

/// From here on tanh is ±1 in double (1 − tanh 19.1 is below half an ulp of 1); `tanh`
/// clips its argument there.
pub const TANH_ONE: f64 = 20.0;

/// tanh x (±0 for ±0, ±1 for ±inf, NaN for NaN).
#[inline(always)]
pub fn tanh(x: f64) -> f64 {
    let a = x.abs();
    let a = pick(a > TANH_ONE, TANH_ONE, a);
    let m = expm1_small(a + a);
    with_sign(m / (m + 2.0), x)
}

/// x rounded to the nearest integer, ties away from zero (as `f64::round`).
#[inline(always)]
pub fn round(x: f64) -> f64 {
    let a = x.abs();
    // ties to even first; r − a is exact (|r − a| ≤ 1/2 and r, a within a factor 2 or r = 0)
    let r = (a + TWO52) - TWO52;
    let r = pick(r - a == -0.5, r + 1.0, r);
    with_sign(pick(a >= TWO52, a, r), x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in ulp between two doubles of the same sign (0 for equal bits or both NaN).
    fn ulps(a: f64, b: f64) -> u64 {
        if a.is_nan() && b.is_nan() {
            return 0;
        }
        assert!(!a.is_nan() && !b.is_nan(), "{a} vs {b}");
        let key = |v: f64| {
            let i = v.to_bits() as i64;
            if i < 0 {
                i64::MIN - i
            } else {
                i
            }
        };
        key(a).abs_diff(key(b))
    }

    /// Inputs spread over every binade of both signs (subnormals, ±0, ±inf, NaN included),
    /// plus a dense sweep of the range that matters.
    fn inputs(dense_lo: f64, dense_hi: f64) -> Vec<f64> {
        let specials = [0.0, -0.0, f64::INFINITY, f64::NEG_INFINITY, f64::NAN];
        let mut v = specials.to_vec();
        let mut s = 0x9E37_79B9_7F4A_7C15u64;
        for _ in 0..400_000 {
            // xorshift over the bit patterns: every exponent equally likely
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            v.push(f64::from_bits(s));
        }
        let n = 400_000;
        for i in 0..=n {
            v.push(dense_lo + (dense_hi - dense_lo) * i as f64 / n as f64);
        }
        for k in -1074..1024 {
            let p = 2f64.powi(k);
            v.extend([p, -p, p * 1.5, -p * 1.5]);
        }
        v
    }

    #[test]
    fn exp_is_within_one_ulp_of_libm() {
        let mut worst = 0;
        for x in inputs(-746.0, 710.0) {
            let (a, b) = (exp(x), x.exp());
            let d = ulps(a, b);
            assert!(d <= 1, "exp({x:e}) = {a:e}, libm {b:e}: {d} ulp");
            worst = worst.max(d);
        }
        // the edges: overflow, the smallest subnormal, underflow to 0
        assert_eq!(exp(709.782712893384), 709.782712893384f64.exp());
        assert_eq!(exp(709.79), f64::INFINITY);
        assert_eq!(exp(-745.1332191019411), f64::from_bits(1));
        assert_eq!(exp(-745.2), 0.0);
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-0.0), 1.0);
        assert!(exp(f64::NAN).is_nan());
        eprintln!("exp: worst {worst} ulp from libm");
    }

    #[test]
    fn tanh_is_within_three_ulp_of_libm() {
        let mut worst = 0;
        for x in inputs(-25.0, 25.0) {
            let (a, b) = (tanh(x), x.tanh());
            let d = ulps(a, b);
            assert!(d <= 3, "tanh({x:e}) = {a:e}, libm {b:e}: {d} ulp");
            worst = worst.max(d);
        }
        eprintln!("tanh: worst {worst} ulp from libm");
        assert_eq!(tanh(0.0).to_bits(), 0.0f64.to_bits());
        assert_eq!(tanh(-0.0).to_bits(), (-0.0f64).to_bits());
        // the lanes' shortcut past TANH_ONE gives the series' bits
        for x in [TANH_ONE, 20.5, 1e3, f64::MAX, f64::INFINITY] {
            assert_eq!(tanh(x).to_bits(), 1.0f64.to_bits());
            assert_eq!(tanh(-x).to_bits(), (-1.0f64).to_bits());
        }
        let v = crate::lanes::V([21.0, -30.0, 1e300, -20.0]);
        assert_eq!(v.tanh().0, [1.0, -1.0, 1.0, -1.0]);
        let w = crate::lanes::V([21.0, -0.5, 1e300, f64::NAN]);
        let t = w.tanh();
        assert_eq!(t.0[1], tanh(-0.5));
        assert!(t.0[3].is_nan());
        assert_eq!(tanh(f64::INFINITY), 1.0);
        assert_eq!(tanh(f64::NEG_INFINITY), -1.0);
        assert_eq!(tanh(f64::from_bits(1)), f64::from_bits(1));
        assert!(tanh(f64::NAN).is_nan());
    }

    #[test]
    fn round_is_libm_round_bit_for_bit() {
        let mut xs = inputs(-1e3, 1e3);
        for k in -3000..3000 {
            // the ties and their neighbours
            let h = k as f64 + 0.5;
            xs.extend([h, h.next_up(), h.next_down()]);
        }
        let below_half = 0.5f64.next_down();
        xs.extend([below_half, -below_half, TWO52 - 0.5, TWO52 + 1.0]);
        for x in xs {
            let (a, b) = (round(x), x.round());
            assert!(
                a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                "round({x:e}) = {a:e}, libm {b:e}"
            );
        }
    }
}
