//! One run's pairs (the two signs of a flow, evaluated before the sign is known) in single SSE2
//! instructions: the loop of one run waits on these, the divider takes a pair as fast as one,
//! and left to itself the compiler splits a `V<2>` into scalars and selects through integer
//! registers. Lane for lane the same IEEE operations as the `V<L>` ones.

#[cfg(target_arch = "x86_64")]
mod imp {
    use crate::lanes::{SIGN, V};
    use core::arch::x86_64::*;

    // SAFETY (every block below): SSE2 is part of every x86_64 target.
    #[inline(always)]
    fn load(a: V<2>) -> __m128d {
        unsafe { _mm_set_pd(a.0[1], a.0[0]) }
    }
    #[inline(always)]
    fn store(r: __m128d) -> V<2> {
        unsafe { V([_mm_cvtsd_f64(r), _mm_cvtsd_f64(_mm_unpackhi_pd(r, r))]) }
    }
    /// √(|a|·b)
    #[inline(always)]
    pub fn sqrt_abs_mul(a: V<2>, b: V<2>) -> V<2> {
        unsafe {
            let abs = _mm_andnot_pd(_mm_set1_pd(f64::from_bits(SIGN)), load(a));
            store(_mm_sqrt_pd(_mm_mul_pd(abs, load(b))))
        }
    }
    #[inline(always)]
    pub fn recip(a: V<2>) -> V<2> {
        unsafe { store(_mm_div_pd(_mm_set1_pd(1.0), load(a))) }
    }
    /// a·sgn(s), sgn(±0) = +1
    #[inline(always)]
    pub fn mul_sgn(a: V<2>, s: V<2>) -> V<2> {
        unsafe {
            let neg = _mm_cmplt_pd(load(s), _mm_setzero_pd());
            store(_mm_xor_pd(
                load(a),
                _mm_and_pd(neg, _mm_set1_pd(f64::from_bits(SIGN))),
            ))
        }
    }
    /// a[1] where s < 0, else a[0] (the lane `V::select_pos(s.sgn1(), ..)` picks) with one
    /// AVX permute, whose control is ready long before `a`.
    ///
    /// # Safety
    /// The CPU must have AVX.
    #[inline(always)]
    pub unsafe fn pick(s: f64, a: V<2>) -> f64 {
        // SAFETY: SSE2, and AVX by the caller's promise
        unsafe {
            // bit 1 of lane 0's control selects the source lane: 2 where s < 0
            let ctl = _mm_and_si128(
                _mm_castpd_si128(_mm_cmplt_sd(_mm_set_sd(s), _mm_setzero_pd())),
                _mm_set_epi64x(0, 2),
            );
            _mm_cvtsd_f64(_mm_permutevar_pd(load(a), ctl))
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    use crate::lanes::V;
    #[inline(always)]
    pub fn sqrt_abs_mul(a: V<2>, b: V<2>) -> V<2> {
        (a.abs() * b).sqrt()
    }
    #[inline(always)]
    pub fn recip(a: V<2>) -> V<2> {
        1.0 / a
    }
    #[inline(always)]
    pub fn mul_sgn(a: V<2>, s: V<2>) -> V<2> {
        a.mul_sgn(s)
    }
    /// # Safety
    /// None needed here.
    #[inline(always)]
    pub unsafe fn pick(s: f64, a: V<2>) -> f64 {
        if s < 0.0 {
            a.0[1]
        } else {
            a.0[0]
        }
    }
}

pub use imp::*;
