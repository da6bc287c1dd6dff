//! Reference signals (yd and three derivatives) and disturbances (docs/model.md)

use crate::config::{Disturbance, RefKind, Reference};
use core::f64::consts::PI;

/// yd, ẏd, ÿd, yd‴ of an analytic reference at t (the `filtered` kind lives in the state).
#[inline]
pub fn reference(kind: RefKind, r: &Reference, t: f64) -> [f64; 4] {
    match kind {
        RefKind::Sine => {
            let w = 2.0 * PI * r.frequency;
            let (s, c) = (w * t + r.phase).sin_cos();
            let a = r.amplitude;
            [
                r.offset + a * s,
                a * w * c,
                -a * w * w * s,
                -a * w * w * w * c,
            ]
        }
        RefKind::SmoothStep => {
            let tau = (t - r.t0) / r.duration;
            let h = r.to - r.from;
            if tau <= 0.0 {
                [r.from, 0.0, 0.0, 0.0]
            } else if tau >= 1.0 {
                [r.to, 0.0, 0.0, 0.0]
            } else {
                let (t2, t3) = (tau * tau, tau * tau * tau);
                let t4 = t2 * t2;
                let s = t4 * (35.0 - 84.0 * tau + 70.0 * t2 - 20.0 * t3);
                let s1 = t3 * (140.0 - 420.0 * tau + 420.0 * t2 - 140.0 * t3);
                let s2 = t2 * (420.0 - 1680.0 * tau + 2100.0 * t2 - 840.0 * t3);
                let s3 = tau * (840.0 - 5040.0 * tau + 8400.0 * t2 - 4200.0 * t3);
                let d = r.duration;
                [
                    r.from + h * s,
                    h * s1 / d,
                    h * s2 / (d * d),
                    h * s3 / (d * d * d),
                ]
            }
        }
        RefKind::Constant => [r.value, 0.0, 0.0, 0.0],
        RefKind::Filtered => [0.0; 4],
    }
}

/// offset + amplitude·sin(2πf·t + phase) + step for t ≥ step_time.
#[inline]
pub fn disturbance(d: &Disturbance, t: f64) -> f64 {
    let mut v = d.offset;
    if d.amplitude != 0.0 {
        v += d.amplitude * (2.0 * PI * d.frequency * t + d.phase).sin();
    }
    if d.step != 0.0 && t >= d.step_time {
        v += d.step;
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_derivatives(kind: RefKind, r: &Reference, ts: &[f64]) {
        let h = 1e-6;
        for &t in ts {
            let a = reference(kind, r, t);
            let p = reference(kind, r, t + h);
            let m = reference(kind, r, t - h);
            for k in 0..3 {
                let fd = (p[k] - m[k]) / (2.0 * h);
                let scale = a[k + 1].abs().max(1.0);
                assert!(
                    (fd - a[k + 1]).abs() < 1e-5 * scale,
                    "{kind:?} t={t} k={k}: {fd} vs {}",
                    a[k + 1]
                );
            }
        }
    }

    #[test]
    fn derivatives_are_consistent() {
        let r = Reference {
            amplitude: 0.02,
            frequency: 0.5,
            phase: 0.3,
            ..Reference::default()
        };
        check_derivatives(RefKind::Sine, &r, &[0.0, 0.3, 1.7]);
        let r = Reference {
            from: 0.0,
            to: 0.01,
            t0: 0.1,
            duration: 0.5,
            ..Reference::default()
        };
        check_derivatives(RefKind::SmoothStep, &r, &[0.15, 0.3, 0.55]);
        let end = reference(RefKind::SmoothStep, &r, 0.6);
        assert_eq!(end, [0.01, 0.0, 0.0, 0.0]);
        // C³ at the ends: the derivatives vanish as tau -> 0 and 1.
        let near = reference(RefKind::SmoothStep, &r, 0.1 + 1e-6);
        assert!(near[1].abs() < 1e-12 && near[3].abs() < 1e-3);
    }

    #[test]
    fn disturbance_shape() {
        let d = Disturbance {
            offset: 200.0,
            amplitude: 100.0,
            frequency: 1.0,
            phase: 0.0,
            step: 50.0,
            step_time: 1.0,
        };
        assert!((disturbance(&d, 0.25) - 300.0).abs() < 1e-9);
        assert!((disturbance(&d, 1.0) - 250.0).abs() < 1e-9);
    }
}

/// A sine advanced along the grid by rotation (two multiply-adds per evaluation instead of a
/// libm call), re-anchored exactly every `ANCHOR` steps so rounding cannot drift.
#[derive(Clone, Copy, Debug)]
pub struct SineGen<const L: usize> {
    w: crate::lanes::V<L>,
    ph: crate::lanes::V<L>,
    ch: crate::lanes::V<L>,
    sh: crate::lanes::V<L>,
    cf: crate::lanes::V<L>,
    sf: crate::lanes::V<L>,
    pub s: crate::lanes::V<L>,
    pub c: crate::lanes::V<L>,
}

pub const ANCHOR: usize = 1024;

impl<const L: usize> SineGen<L> {
    /// sin(2πf·t + phase) on the grid t = i·dt.
    pub fn new(freq: crate::lanes::V<L>, phase: crate::lanes::V<L>, dt: f64) -> Self {
        let w = 2.0 * PI * freq;
        let half = w * (0.5 * dt);
        let full = w * dt;
        let mut g = Self {
            w,
            ph: phase,
            ch: half.map(f64::cos),
            sh: half.map(f64::sin),
            cf: full.map(f64::cos),
            sf: full.map(f64::sin),
            s: crate::lanes::V::splat(0.0),
            c: crate::lanes::V::splat(1.0),
        };
        g.anchor(0.0);
        g
    }

    #[inline]
    pub fn anchor(&mut self, t: f64) {
        for l in 0..L {
            let (s, c) = (self.w.0[l] * t + self.ph.0[l]).sin_cos();
            self.s.0[l] = s;
            self.c.0[l] = c;
        }
    }

    /// (sin, cos) half a step ahead of the current grid point.
    #[inline(always)]
    pub fn half(&self) -> (crate::lanes::V<L>, crate::lanes::V<L>) {
        (
            self.s * self.ch + self.c * self.sh,
            self.c * self.ch - self.s * self.sh,
        )
    }

    /// (sin, cos) one step ahead.
    #[inline(always)]
    pub fn full(&self) -> (crate::lanes::V<L>, crate::lanes::V<L>) {
        (
            self.s * self.cf + self.c * self.sf,
            self.c * self.cf - self.s * self.sf,
        )
    }

    /// Moves to grid point i (exactly at anchors, by rotation otherwise).
    #[inline(always)]
    pub fn advance(&mut self, i: usize, dt: f64) {
        if i % ANCHOR == 0 {
            self.anchor(i as f64 * dt);
        } else {
            let (s, c) = self.full();
            self.s = s;
            self.c = c;
        }
    }

    pub fn omega(&self) -> crate::lanes::V<L> {
        self.w
    }
}

#[cfg(test)]
mod gen_tests {
    use super::*;
    use crate::lanes::V;

    #[test]
    fn rotation_tracks_libm() {
        let dt = 1e-5;
        let mut g = SineGen::<2>::new(V([0.5, 3.0]), V([0.0, 0.7]), dt);
        let mut worst: f64 = 0.0;
        for i in 1..50_000 {
            let (hs, _) = g.half();
            let th = 2.0 * PI * 3.0 * ((i - 1) as f64 + 0.5) * dt + 0.7;
            worst = worst.max((hs.0[1] - th.sin()).abs());
            g.advance(i, dt);
            let t = i as f64 * dt;
            worst = worst.max((g.s.0[0] - (PI * t).sin()).abs());
            worst = worst.max((g.c.0[1] - (6.0 * PI * t + 0.7).cos()).abs());
        }
        assert!(worst < 1e-12, "{worst}");
    }
}
