//! L-stable fixed-step implicit integration (docs/numerics.md, `method = "implicit"`).
//!
//! # Method
//!
//! The default scheme is the 2-stage SDIRK of order 2 with γ = 1 − 1/√2 (Alexander 1977;
//! Hairer & Wanner, *Solving ODEs II*, IV.6, Table 6.5):
//!
//! ```text
//!   γ   | γ     0
//!   1   | 1−γ   γ
//!   ----+----------
//!       | 1−γ   γ
//! ```
//!
//! It is L-stable (R(∞) = 0) and stiffly accurate (the result is the last stage, so no extra
//! right-hand-side evaluation and no loss of stiff decay), and both stages share one diagonal γ,
//! hence one LU of I − hγJ per Jacobian. It was chosen over Radau IIA(5) because the models it
//! serves are not smooth: valve flows have sgn and √|·| (infinite slope at zero pressure drop),
//! Levant's differentiator has sign terms, the circuit clamps p3 ≥ 0. Across such points no
//! method achieves more than order 1–2 per step, so Radau's order 5 would buy nothing while
//! costing a 3N×3N (or complex N×N) Newton system that is harder to make converge on a kink.
//! A 3-stage L-stable stiffly accurate SDIRK of order 3 ([`Scheme::Sdirk3`], same LU reuse) is
//! offered for smooth stiff problems where the extra accuracy per step pays.
//!
//! # Newton iteration
//!
//! Each stage solves Y = ψ + hγ f(t + c h, Y) by simplified Newton with M = I − hγJ. J comes
//! from the system ([`OdeSystem::jacobian`]) or from differences: two adjacent one-sided
//! differences per column, of which the smaller slope is kept, so that a jump of f inside one
//! increment (sgn(e) at e = 0) does not put a 1/δ entry into J. J and the LU of M are kept
//! across steps and refreshed only when convergence slows (contraction rate θ >
//! `refresh_rate`) or fails. The stopping rule is Hairer's, η‖ΔY‖ ≤ 1 in the norm weighted by
//! `rtol·(scale_i + |x_i|)` with η = θ/(1 − θ); the η carried into a new solve is floored at
//! 0.1 so that a first increment is never accepted on the strength of a smooth past.
//!
//! # Discontinuous right-hand sides
//!
//! With a jump in f (sgn terms) the stage equation may have no root at all: inside a band of
//! width O(hγ·jump) around a switching surface Newton cycles between the two sides. The
//! solution that does exist there is the set-valued (Filippov) one, with the jump replaced by a
//! convex combination. When Newton stalls on such a cycle (an increment that reverses the one
//! before, without contraction) the stepper bisects the segment between the two iterates for
//! the sign change of the projected Newton increment (which the reversal guarantees), lands on
//! the switching surface and takes the convex combination of the two one-sided increments
//! whose component along the segment vanishes. The point is accepted when that combination is
//! within the Newton tolerance, or within 1e-3 of the jump of the increment across the
//! surface (the error an explicit method makes at such a point); otherwise Newton restarts
//! from the corrected point, for at most 4 rounds. For a piecewise-linear f this is exactly
//! the set-valued implicit solution. It is robust but not cheap: on x' = −sgn(x) − 100x,
//! sliding at x = 0, a step costs ~27 evaluations of f; on a first-order Levant differentiator
//! in its sliding mode ~40–50 (RK4: 4), with the accuracy of explicit Euler at small steps
//! and 5× better at large ones (no chattering).
//!
//! Anything that fails (divergence, a non-finite f, a stalled cycle) is retried: with J fresh
//! at the step start, then with J at the last Newton iterate (a Jacobian taken at a kink, e.g.
//! √|e| at e = 0, can be far off the one at the root), then with the step split into 2, 4 and 8
//! equal substeps (still ending exactly at t + h), and then reported as a [`StepError`] with
//! the state left at its value at t. No path panics or loops unboundedly: every loop has a
//! fixed cap.
//!
//! # Allocation
//!
//! All scratch is allocated in [`Sdirk::new`]. A step allocates nothing, except that a
//! refactorisation of M (after a Jacobian refresh or a change of h) hands a copy of M to
//! nalgebra's `LU`, which owns its storage.

use nalgebra::{DMatrix, DVector, Dyn, LU};
use std::fmt;

/// A system x' = f(t, x) of fixed dimension.
pub trait OdeSystem {
    /// Number of states.
    fn dim(&self) -> usize;

    /// Writes f(t, x) into `dx`. `left` is true for stage times equal to the end of the step:
    /// tables should then return their left limit at a jump, so that a step ending on a
    /// breakpoint sees the input as it was during the step.
    fn rhs(&mut self, t: f64, left: bool, x: &[f64], dx: &mut [f64]);

    /// Writes ∂f/∂x at (t, x) into `jac` (dim × dim) and returns true, or returns false to let
    /// the stepper use forward differences (the default).
    fn jacobian(&mut self, _t: f64, _left: bool, _x: &[f64], _jac: &mut DMatrix<f64>) -> bool {
        false
    }
}

/// Adapter: a closure `f(t, left, x, dx)` as an [`OdeSystem`] of dimension `n`.
pub struct FnSystem<F> {
    pub n: usize,
    pub f: F,
}

impl<F: FnMut(f64, bool, &[f64], &mut [f64])> OdeSystem for FnSystem<F> {
    fn dim(&self) -> usize {
        self.n
    }
    fn rhs(&mut self, t: f64, left: bool, x: &[f64], dx: &mut [f64]) {
        (self.f)(t, left, x, dx)
    }
}

/// Which SDIRK tableau.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Scheme {
    /// 2 stages, order 2, γ = 1 − 1/√2; L-stable, stiffly accurate (the default).
    #[default]
    Sdirk2,
    /// 3 stages, order 3, γ ≈ 0.4358665 (Alexander); L-stable, stiffly accurate.
    Sdirk3,
}

impl Scheme {
    pub fn order(self) -> u32 {
        match self {
            Scheme::Sdirk2 => 2,
            Scheme::Sdirk3 => 3,
        }
    }
    pub fn stages(self) -> usize {
        self.tableau().s
    }
    fn tableau(self) -> Tableau {
        match self {
            Scheme::Sdirk2 => {
                let g = 1.0 - std::f64::consts::FRAC_1_SQRT_2;
                Tableau {
                    s: 2,
                    gamma: g,
                    a: [[g, 0.0, 0.0], [1.0 - g, g, 0.0], [0.0; 3]],
                    c: [g, 1.0, 0.0],
                }
            }
            Scheme::Sdirk3 => {
                // γ: the root in (1/6, 1/2) of γ³ − 3γ² + 3γ/2 − 1/6 = 0
                let g = 0.435_866_521_508_458_97;
                let t2 = 0.5 * (1.0 + g);
                let b1 = -(6.0 * g * g - 16.0 * g + 1.0) / 4.0;
                let b2 = (6.0 * g * g - 20.0 * g + 5.0) / 4.0;
                Tableau {
                    s: 3,
                    gamma: g,
                    a: [[g, 0.0, 0.0], [t2 - g, g, 0.0], [b1, b2, g]],
                    c: [g, t2, 1.0],
                }
            }
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Tableau {
    s: usize,
    gamma: f64,
    a: [[f64; 3]; 3],
    c: [f64; 3],
}

/// Tuning of the stepper. The defaults suit the servo and circuit models.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Options {
    pub scheme: Scheme,
    /// Newton tolerance, relative to `scale_i + |x_i|` (see [`Sdirk::set_scale`]).
    pub rtol: f64,
    /// Newton iterations per stage before the attempt counts as failed.
    pub max_newton: usize,
    /// A converged Newton with contraction rate above this marks J for refresh.
    pub refresh_rate: f64,
    /// Substep levels tried after a failure: 2, 4, … 2^max_split substeps.
    pub max_split: u32,
    /// Bisection steps at most in the switching-surface fallback.
    pub max_bisect: usize,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            scheme: Scheme::Sdirk2,
            rtol: 1e-8,
            max_newton: 10,
            refresh_rate: 0.5,
            max_split: 3,
            max_bisect: 60,
        }
    }
}

/// Work done by one call of [`Sdirk::step`] (or, summed, by many: see [`Sdirk::totals`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StepStats {
    /// Newton iterations over all stages and attempts.
    pub newton_iters: u64,
    /// Right-hand-side evaluations, Jacobian differences included.
    pub rhs_evals: u64,
    /// Jacobian evaluations (analytic or by differences).
    pub jac_evals: u64,
    /// LU factorisations of I − hγJ.
    pub lu_factorisations: u64,
    /// Substeps the accepted result used (1 = the whole step at once).
    pub substeps: u64,
    /// Stage solves accepted on a switching surface (the set-valued fallback).
    pub surface_solves: u64,
    /// Attempts (full step or substep sequence) that failed and were retried.
    pub retries: u64,
}

impl std::ops::AddAssign for StepStats {
    fn add_assign(&mut self, o: Self) {
        self.newton_iters += o.newton_iters;
        self.rhs_evals += o.rhs_evals;
        self.jac_evals += o.jac_evals;
        self.lu_factorisations += o.lu_factorisations;
        self.substeps += o.substeps;
        self.surface_solves += o.surface_solves;
        self.retries += o.retries;
    }
}

/// Why a step failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepErrorKind {
    /// Newton did not converge even on the finest substeps.
    NoConvergence,
    /// The right-hand side (or the Jacobian) returned a non-finite number.
    NonFinite,
    /// t, h or the state were not finite, h ≤ 0, or x has the wrong length.
    InvalidInput,
}

/// A failed step: the state is left as it was at `t`; the caller sets status 1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepError {
    pub kind: StepErrorKind,
    /// Start of the step that failed.
    pub t: f64,
    /// Its length.
    pub h: f64,
}

impl fmt::Display for StepError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let what = match self.kind {
            StepErrorKind::NoConvergence => "Newton iteration did not converge, even on 8 substeps",
            StepErrorKind::NonFinite => "the right-hand side became non-finite",
            StepErrorKind::InvalidInput => "invalid input (non-finite t, h or state, or h <= 0)",
        };
        write!(
            f,
            "implicit step from t = {} (h = {}) failed: {what}",
            self.t, self.h
        )
    }
}

impl std::error::Error for StepError {}

/// Outcome of one stage solve.
enum Solve {
    Converged { surface: bool },
    Failed { non_finite: bool },
}

/// The SDIRK stepper with all scratch preallocated for one dimension.
pub struct Sdirk {
    n: usize,
    opts: Options,
    tab: Tableau,
    /// ∂f/∂x, valid when `jac_ok`.
    jac: DMatrix<f64>,
    jac_ok: bool,
    /// J should be recomputed before the next stage solve.
    jac_stale: bool,
    /// J was computed at the start of the current attempt (a retry would not improve it).
    jac_fresh: bool,
    /// Scratch for M = I − hγJ before factorisation.
    mbuf: DMatrix<f64>,
    lu: Option<LU<f64, Dyn, Dyn>>,
    /// hγ the current LU was built for.
    lu_hg: f64,
    scale: Vec<f64>,
    /// 1 / (rtol·(scale_i + |x_i|)) for the current (sub)step.
    wt: Vec<f64>,
    /// State at the start of the step, to restore on failure.
    x0: Vec<f64>,
    /// State at the start of the current substep.
    xs: Vec<f64>,
    /// Stage slopes.
    k: [Vec<f64>; 3],
    psi: Vec<f64>,
    z: Vec<f64>,
    /// Scratch: f values, and the previous iterate / bisection points.
    f: Vec<f64>,
    f0: Vec<f64>,
    f1: Vec<f64>,
    za: Vec<f64>,
    zb: Vec<f64>,
    zm: Vec<f64>,
    dz: DVector<f64>,
    da: DVector<f64>,
    db: DVector<f64>,
    dp: DVector<f64>,
    /// η carried between Newton solves (Hairer's FACCON).
    eta: f64,
    /// Stage time (and `left`) of the last stage solve, for a Jacobian at its iterate.
    fail_at: (f64, bool),
    totals: StepStats,
}

impl Sdirk {
    /// A stepper for systems of dimension `n`.
    pub fn new(n: usize, opts: Options) -> Self {
        let v = || vec![0.0; n];
        Self {
            n,
            opts,
            tab: opts.scheme.tableau(),
            jac: DMatrix::zeros(n, n),
            jac_ok: false,
            jac_stale: true,
            jac_fresh: false,
            mbuf: DMatrix::zeros(n, n),
            lu: None,
            lu_hg: f64::NAN,
            scale: vec![1.0; n],
            wt: v(),
            x0: v(),
            xs: v(),
            k: [v(), v(), v()],
            psi: v(),
            z: v(),
            f: v(),
            f0: v(),
            f1: v(),
            za: v(),
            zb: v(),
            zm: v(),
            dz: DVector::zeros(n),
            da: DVector::zeros(n),
            db: DVector::zeros(n),
            dp: DVector::zeros(n),
            eta: 1.0,
            fail_at: (0.0, false),
            totals: StepStats::default(),
        }
    }

    pub fn dim(&self) -> usize {
        self.n
    }

    pub fn options(&self) -> &Options {
        &self.opts
    }

    /// Typical magnitude of each state (default 1): sets the Newton tolerance
    /// `rtol·(scale_i + |x_i|)` and the difference increment of the Jacobian. Give the servo
    /// e.g. 0.01 m for x1, 1e6 Pa for x3. Non-positive or non-finite entries are taken as 1.
    pub fn set_scale(&mut self, scale: &[f64]) {
        for (s, &v) in self.scale.iter_mut().zip(scale) {
            *s = if v.is_finite() && v > 0.0 { v } else { 1.0 };
        }
    }

    /// Forces a Jacobian refresh before the next step (e.g. after a jump in parameters).
    pub fn invalidate_jacobian(&mut self) {
        self.jac_stale = true;
    }

    /// The Jacobian last used (valid after the first step).
    pub fn jacobian(&self) -> &DMatrix<f64> {
        &self.jac
    }

    /// Statistics summed over every step since construction.
    pub fn totals(&self) -> StepStats {
        self.totals
    }

    /// Advances `x` from `t` to `t + h`. On error `x` keeps its value at `t`.
    pub fn step<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        t: f64,
        h: f64,
        x: &mut [f64],
    ) -> Result<StepStats, StepError> {
        let mut st = StepStats::default();
        let r = self.step_inner(sys, t, h, x, &mut st);
        self.totals += st;
        r.map(|()| st)
    }

    fn step_inner<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        t: f64,
        h: f64,
        x: &mut [f64],
        st: &mut StepStats,
    ) -> Result<(), StepError> {
        let n = self.n;
        let err = |kind| StepError { kind, t, h };
        if x.len() != n
            || sys.dim() != n
            || !t.is_finite()
            || !h.is_finite()
            || h <= 0.0
            || x.iter().any(|v| !v.is_finite())
        {
            return Err(err(StepErrorKind::InvalidInput));
        }
        if n == 0 {
            st.substeps = 1;
            return Ok(());
        }
        self.x0.copy_from_slice(x);
        let mut non_finite = false;
        for level in 0..=self.opts.max_split {
            let nsub = 1usize << level;
            let hk = h / nsub as f64;
            self.xs.copy_from_slice(&self.x0);
            let mut ok = true;
            for kk in 0..nsub {
                let ta = if kk == 0 { t } else { t + kk as f64 * hk };
                let tb = if kk + 1 == nsub {
                    t + h
                } else {
                    t + (kk + 1) as f64 * hk
                };
                match self.attempt(sys, ta, tb, hk, st) {
                    Ok(()) => {}
                    Err(nf) => {
                        non_finite |= nf;
                        ok = false;
                        break;
                    }
                }
            }
            if ok {
                x.copy_from_slice(&self.xs);
                st.substeps = nsub as u64;
                return Ok(());
            }
            st.retries += 1;
        }
        x.copy_from_slice(&self.x0);
        // the next step starts from a clean Jacobian
        self.jac_stale = true;
        Err(err(if non_finite {
            StepErrorKind::NonFinite
        } else {
            StepErrorKind::NoConvergence
        }))
    }

    /// One step of length `h` from `self.xs` at `ta` (ending at `tb`). On failure it is retried
    /// with J fresh at the step start, then with J at the last Newton iterate of the failed stage
    /// (a Jacobian taken at a kink, e.g. √|e| at e = 0, can be far off the one at the root).
    /// Err(true) when a non-finite value was met.
    fn attempt<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        ta: f64,
        tb: f64,
        h: f64,
        st: &mut StepStats,
    ) -> Result<(), bool> {
        self.jac_fresh = false;
        if (self.jac_stale || !self.jac_ok) && !self.refresh_jacobian(sys, ta, false, false, st) {
            return Err(true);
        }
        let mut nf = match self.stages(sys, ta, tb, h, st) {
            Ok(()) => return Ok(()),
            Err(nf) => nf,
        };
        if !self.jac_fresh {
            st.retries += 1;
            if !self.refresh_jacobian(sys, ta, false, false, st) {
                return Err(true);
            }
            nf = match self.stages(sys, ta, tb, h, st) {
                Ok(()) => return Ok(()),
                Err(nf2) => nf | nf2,
            };
        }
        if self.z.iter().all(|v| v.is_finite()) && self.z != self.xs {
            st.retries += 1;
            let (tf, lf) = self.fail_at;
            if self.refresh_jacobian(sys, tf, lf, true, st) {
                return self.stages(sys, ta, tb, h, st).map_err(|e| e | nf);
            }
        }
        Err(nf)
    }

    /// J at (t, xs), or at (t, z) when `at_iterate`; false when it is not finite.
    fn refresh_jacobian<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        t: f64,
        left: bool,
        at_iterate: bool,
        st: &mut StepStats,
    ) -> bool {
        st.jac_evals += 1;
        self.jac_ok = false;
        self.lu = None;
        self.lu_hg = f64::NAN;
        if at_iterate {
            self.zb.copy_from_slice(&self.z);
        } else {
            self.zb.copy_from_slice(&self.xs);
        }
        if !sys.jacobian(t, left, &self.zb, &mut self.jac) {
            sys.rhs(t, left, &self.zb, &mut self.f0);
            st.rhs_evals += 1;
            if self.f0.iter().any(|v| !v.is_finite()) {
                return false;
            }
            self.za.copy_from_slice(&self.zb);
            let sq = f64::EPSILON.sqrt();
            for j in 0..self.n {
                let xj = self.zb[j];
                let step = sq * xj.abs().max(self.scale[j]);
                // representable increments, in the direction away from zero
                let (x1, x2) = if xj < 0.0 {
                    (xj - step, xj - 2.0 * step)
                } else {
                    (xj + step, xj + 2.0 * step)
                };
                let (d1, d2) = (x1 - xj, x2 - x1);
                self.za[j] = x1;
                sys.rhs(t, left, &self.za, &mut self.f);
                self.za[j] = x2;
                sys.rhs(t, left, &self.za, &mut self.f1);
                st.rhs_evals += 2;
                self.za[j] = xj;
                for i in 0..self.n {
                    // two adjacent one-sided slopes; a jump of f (sgn terms) can sit in one of
                    // the intervals only, and it shows as the far larger slope: take the smaller
                    let s1 = (self.f[i] - self.f0[i]) / d1;
                    let s2 = (self.f1[i] - self.f[i]) / d2;
                    self.jac[(i, j)] = if s1.abs() <= s2.abs() { s1 } else { s2 };
                }
            }
        }
        if self.jac.iter().any(|v| !v.is_finite()) {
            return false;
        }
        self.jac_ok = true;
        self.jac_stale = false;
        self.jac_fresh = true;
        true
    }

    /// LU of I − hγJ for this hγ (kept while hγ and J are unchanged).
    fn factor(&mut self, hg: f64, st: &mut StepStats) -> bool {
        if self.lu.is_some() && self.lu_hg == hg {
            return true;
        }
        self.mbuf.copy_from(&self.jac);
        self.mbuf *= -hg;
        for i in 0..self.n {
            self.mbuf[(i, i)] += 1.0;
        }
        st.lu_factorisations += 1;
        let lu = LU::new(self.mbuf.clone());
        if !lu.is_invertible() {
            self.lu = None;
            self.lu_hg = f64::NAN;
            return false;
        }
        self.lu = Some(lu);
        self.lu_hg = hg;
        true
    }

    /// All stages of one step from xs; on success xs holds the new state.
    fn stages<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        ta: f64,
        tb: f64,
        h: f64,
        st: &mut StepStats,
    ) -> Result<(), bool> {
        let tab = self.tab;
        let hg = h * tab.gamma;
        if !self.factor(hg, st) {
            return Err(false);
        }
        let rtol = self.opts.rtol;
        for i in 0..self.n {
            self.wt[i] = 1.0 / (rtol * (self.scale[i] + self.xs[i].abs()));
        }
        self.z.copy_from_slice(&self.xs);
        for s in 0..tab.s {
            for i in 0..self.n {
                let mut acc = 0.0;
                for j in 0..s {
                    acc += tab.a[s][j] * self.k[j][i];
                }
                self.psi[i] = self.xs[i] + h * acc;
            }
            // guess: the previous stage value (robust for stiff components)
            let (ts, left) = if tab.c[s] == 1.0 {
                (tb, true)
            } else {
                (ta + tab.c[s] * h, false)
            };
            self.fail_at = (ts, left);
            match self.newton(sys, ts, left, hg, st) {
                Solve::Converged { surface } => {
                    if surface {
                        st.surface_solves += 1;
                    }
                }
                Solve::Failed { non_finite } => return Err(non_finite),
            }
            for i in 0..self.n {
                self.k[s][i] = (self.z[i] - self.psi[i]) / hg;
            }
        }
        // stiffly accurate: the last stage is the result
        self.xs.copy_from_slice(&self.z);
        Ok(())
    }

    /// Weighted RMS norm of a vector.
    fn wnorm(&self, v: &DVector<f64>) -> f64 {
        let mut s = 0.0;
        for i in 0..self.n {
            let a = v[i] * self.wt[i];
            s += a * a;
        }
        (s / self.n.max(1) as f64).sqrt()
    }

    fn wdot(&self, a: &DVector<f64>, b: &DVector<f64>) -> f64 {
        let mut s = 0.0;
        for i in 0..self.n {
            s += a[i] * b[i] * self.wt[i] * self.wt[i];
        }
        s
    }

    /// Newton increment at `z`: solves M·Δ = ψ + hγ f(t, z) − z into `out`. None when f or Δ
    /// is not finite.
    fn increment<S: OdeSystem + ?Sized>(
        sys: &mut S,
        lu: &LU<f64, Dyn, Dyn>,
        t: f64,
        left: bool,
        hg: f64,
        z: &[f64],
        psi: &[f64],
        f: &mut [f64],
        out: &mut DVector<f64>,
        st: &mut StepStats,
    ) -> Option<()> {
        sys.rhs(t, left, z, f);
        st.rhs_evals += 1;
        for i in 0..z.len() {
            out[i] = psi[i] + hg * f[i] - z[i];
        }
        if out.iter().any(|v| !v.is_finite()) {
            return None;
        }
        if !lu.solve_mut(out) || out.iter().any(|v| !v.is_finite()) {
            return None;
        }
        Some(())
    }

    /// Simplified Newton for the stage value in `self.z`.
    fn newton<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        t: f64,
        left: bool,
        hg: f64,
        st: &mut StepStats,
    ) -> Solve {
        let Some(lu) = self.lu.take() else {
            return Solve::Failed { non_finite: false };
        };
        let r = self.newton_with(sys, &lu, t, left, hg, st);
        self.lu = Some(lu);
        r
    }

    fn newton_with<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        lu: &LU<f64, Dyn, Dyn>,
        t: f64,
        left: bool,
        hg: f64,
        st: &mut StepStats,
    ) -> Solve {
        let mut last = Solve::Failed { non_finite: false };
        for round in 0..SURFACE_ROUNDS {
            match self.newton_round(sys, lu, t, left, hg, st) {
                Round::Converged => return Solve::Converged { surface: round > 0 },
                Round::Failed { non_finite } => return Solve::Failed { non_finite },
                Round::Cycle => {}
            }
            match self.surface(sys, lu, t, left, hg, round + 1 == SURFACE_ROUNDS, st) {
                Surface::Accepted => return Solve::Converged { surface: true },
                // z now holds the surface point corrected off the segment: iterate from there
                Surface::Improved => last = Solve::Failed { non_finite: false },
                Surface::Failed { non_finite } => return Solve::Failed { non_finite },
            }
        }
        last
    }

    /// Plain simplified Newton from `self.z`. On a stall it reports a two-cycle when the last
    /// increment reversed the one before (the segment [za, zb] brackets a switching surface).
    fn newton_round<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        lu: &LU<f64, Dyn, Dyn>,
        t: f64,
        left: bool,
        hg: f64,
        st: &mut StepStats,
    ) -> Round {
        let n = self.n;
        // Hairer carries η from the last solve; the floor keeps a first increment from being
        // accepted on the strength of a smooth past (a jump in f breaks that premise)
        let mut eta = self.eta.max(0.1).powf(0.8);
        let mut prev = f64::NAN;
        let mut theta_max: f64 = 0.0;
        let mut have_seg = false;
        let max_it = self.opts.max_newton.max(2);
        for it in 0..max_it {
            st.newton_iters += 1;
            if Self::increment(
                sys,
                lu,
                t,
                left,
                hg,
                &self.z,
                &self.psi,
                &mut self.f,
                &mut self.dz,
                st,
            )
            .is_none()
            {
                return Round::Failed { non_finite: true };
            }
            let nrm = self.wnorm(&self.dz);
            if it > 0 && self.wdot(&self.dz, &self.dp) < 0.0 {
                // the increment at z points back along the previous one: bracket [z − Δprev, z]
                for i in 0..n {
                    self.za[i] = self.z[i] - self.dp[i];
                }
                self.zb.copy_from_slice(&self.z);
                have_seg = true;
            }
            for i in 0..n {
                self.z[i] += self.dz[i];
            }
            if it > 0 {
                let theta = nrm / prev;
                theta_max = theta_max.max(theta);
                if theta.is_nan() || theta >= 0.99 {
                    // no contraction: a cycle across a jump of f (once an increment has
                    // reversed), or divergence
                    if have_seg {
                        return Round::Cycle;
                    }
                    // divergence (a cycle can start with a growth of the increment: its
                    // amplitude is set by the jump, not by the first increment)
                    if theta.is_nan() || theta >= 1e3 || (theta >= 4.0 && it >= 3) {
                        return Round::Failed {
                            non_finite: !theta.is_finite(),
                        };
                    }
                    // a cycle may still be forming (e.g. the smooth part settling first)
                    prev = nrm;
                    self.dp.copy_from(&self.dz);
                    continue;
                }
                // predicted not to converge in the iterations left
                let left_it = (max_it - 1 - it) as i32;
                if theta.powi(left_it) / (1.0 - theta) * nrm > 1.0 {
                    return if have_seg {
                        Round::Cycle
                    } else {
                        Round::Failed { non_finite: false }
                    };
                }
                eta = theta / (1.0 - theta);
            }
            if eta * nrm <= 1.0 || nrm <= 1e-3 {
                // converged (nrm ≤ 1e-3: the increment is far below the tolerance whatever η)
                self.eta = eta;
                if theta_max > self.opts.refresh_rate {
                    self.jac_stale = true;
                }
                return Round::Converged;
            }
            prev = nrm;
            self.dp.copy_from(&self.dz);
        }
        if have_seg {
            Round::Cycle
        } else {
            Round::Failed { non_finite: false }
        }
    }

    /// Newton stalled on a two-cycle across [za, zb]: bisect for the sign change of the
    /// projected increment φ(s) = <Δ(za + s·d), d>, d = zb − za (φ(0) > 0 > φ(1) by
    /// construction), then take the convex combination of the one-sided increments whose
    /// component along d vanishes. Accepted when that combination is within the tolerance, or
    /// within 1e-3 of the jump of the increment across the surface (the error an explicit
    /// method makes there); otherwise z is moved to the corrected point for another round.
    fn surface<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        lu: &LU<f64, Dyn, Dyn>,
        t: f64,
        left: bool,
        hg: f64,
        last: bool,
        st: &mut StepStats,
    ) -> Surface {
        let n = self.n;
        for i in 0..n {
            self.db[i] = self.zb[i] - self.za[i];
        }
        let dd = self.wdot(&self.db, &self.db);
        if !(dd.is_finite() && dd > 0.0) {
            return Surface::Failed {
                non_finite: !dd.is_finite(),
            };
        }
        // one-sided increments at the bracket ends: low end in `dp`, high end in `dz`
        if Self::increment(
            sys,
            lu,
            t,
            left,
            hg,
            &self.za,
            &self.psi,
            &mut self.f,
            &mut self.dp,
            st,
        )
        .is_none()
        {
            return Surface::Failed { non_finite: true };
        }
        if Self::increment(
            sys,
            lu,
            t,
            left,
            hg,
            &self.zb,
            &self.psi,
            &mut self.f,
            &mut self.dz,
            st,
        )
        .is_none()
        {
            return Surface::Failed { non_finite: true };
        }
        let mut phi_lo = self.wdot(&self.dp, &self.db);
        let mut phi_hi = self.wdot(&self.dz, &self.db);
        if !(phi_lo > 0.0 && phi_hi < 0.0) {
            return Surface::Failed { non_finite: false };
        }
        let (mut s_lo, mut s_hi) = (0.0f64, 1.0f64);
        // the surface to 0.5 tolerance units, or to 1e-3 of the cycle (far below the O(h·jump)
        // that an explicit method is off by at the same point)
        let seg = (dd / n.max(1) as f64).sqrt();
        let tol = (0.5 / seg).max(1e-3);
        let mut it = 0;
        while s_hi - s_lo > tol && it < self.opts.max_bisect {
            it += 1;
            let s = 0.5 * (s_lo + s_hi);
            for i in 0..n {
                self.zm[i] = self.za[i] + s * self.db[i];
            }
            if Self::increment(
                sys,
                lu,
                t,
                left,
                hg,
                &self.zm,
                &self.psi,
                &mut self.f,
                &mut self.da,
                st,
            )
            .is_none()
            {
                return Surface::Failed { non_finite: true };
            }
            let phi = self.wdot(&self.da, &self.db);
            if phi > 0.0 {
                s_lo = s;
                phi_lo = phi;
                self.dp.copy_from(&self.da);
            } else {
                s_hi = s;
                phi_hi = phi;
                self.dz.copy_from(&self.da);
            }
        }
        // μ·Δ_lo + (1 − μ)·Δ_hi has no component along d
        let mu = phi_hi / (phi_hi - phi_lo);
        let s = 0.5 * (s_lo + s_hi);
        for i in 0..n {
            self.da[i] = mu * self.dp[i] + (1.0 - mu) * self.dz[i];
        }
        let res = self.wnorm(&self.da);
        // the jump of the Newton increment across the surface: the error scale that the
        // discontinuity itself sets (an explicit method is off by about this much here)
        for i in 0..n {
            self.dp[i] = self.dz[i] - self.dp[i];
        }
        let jump = self.wnorm(&self.dp);
        for i in 0..n {
            self.z[i] = self.za[i] + s * self.db[i] + self.da[i];
        }
        if !res.is_finite() {
            return Surface::Failed { non_finite: true };
        }
        if res <= 1.0 || res <= 1e-3 * jump {
            Surface::Accepted
        } else if last {
            Surface::Failed { non_finite: false }
        } else {
            Surface::Improved
        }
    }
}

/// Newton + switching-surface rounds per stage solve.
const SURFACE_ROUNDS: usize = 4;

enum Round {
    Converged,
    Cycle,
    Failed { non_finite: bool },
}

enum Surface {
    Accepted,
    Improved,
    Failed { non_finite: bool },
}

#[cfg(test)]
mod tests {
    use super::*;

    type Rhs<'a> = &'a mut dyn FnMut(f64, &[f64], &mut [f64]);

    /// Classic RK4 with a fine step, as the reference for smooth problems.
    fn rk4_ref(f: Rhs<'_>, x: &mut [f64], t0: f64, t1: f64, n: usize) {
        let m = x.len();
        let h = (t1 - t0) / n as f64;
        let (mut k1, mut k2, mut k3, mut k4, mut tmp) = (
            vec![0.0; m],
            vec![0.0; m],
            vec![0.0; m],
            vec![0.0; m],
            vec![0.0; m],
        );
        for i in 0..n {
            let t = t0 + i as f64 * h;
            f(t, x, &mut k1);
            for j in 0..m {
                tmp[j] = x[j] + 0.5 * h * k1[j];
            }
            f(t + 0.5 * h, &tmp, &mut k2);
            for j in 0..m {
                tmp[j] = x[j] + 0.5 * h * k2[j];
            }
            f(t + 0.5 * h, &tmp, &mut k3);
            for j in 0..m {
                tmp[j] = x[j] + h * k3[j];
            }
            f(t + h, &tmp, &mut k4);
            for j in 0..m {
                x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
            }
        }
    }

    /// Van der Pol (μ = 2) with a periodic forcing, so the time argument matters too.
    fn vdp(t: f64, x: &[f64], dx: &mut [f64]) {
        let mu = 2.0;
        dx[0] = x[1];
        dx[1] = mu * (1.0 - x[0] * x[0]) * x[1] - x[0] + 0.5 * (3.0 * t).cos();
    }

    fn integrate(scheme: Scheme, steps: usize, t1: f64, x: &mut [f64]) -> StepStats {
        let mut sys = FnSystem {
            n: 2,
            f: |t: f64, _l: bool, x: &[f64], dx: &mut [f64]| vdp(t, x, dx),
        };
        let mut st = Sdirk::new(
            2,
            Options {
                scheme,
                rtol: 1e-13,
                ..Options::default()
            },
        );
        let h = t1 / steps as f64;
        for i in 0..steps {
            st.step(&mut sys, i as f64 * h, h, x).unwrap();
        }
        st.totals()
    }

    fn observed_orders(scheme: Scheme) -> Vec<f64> {
        let t1 = 2.0;
        let mut xr = [2.0, 0.0];
        rk4_ref(&mut vdp, &mut xr, 0.0, t1, 200_000);
        let errs: Vec<f64> = [20usize, 40, 80, 160]
            .iter()
            .map(|&n| {
                let mut x = [2.0, 0.0];
                integrate(scheme, n, t1, &mut x);
                ((x[0] - xr[0]).powi(2) + (x[1] - xr[1]).powi(2)).sqrt()
            })
            .collect();
        errs.windows(2).map(|w| (w[0] / w[1]).log2()).collect()
    }

    #[test]
    fn observed_orders_on_forced_van_der_pol() {
        for (scheme, order, tol) in [(Scheme::Sdirk2, 2.0, 0.15), (Scheme::Sdirk3, 3.0, 0.25)] {
            let p = observed_orders(scheme);
            eprintln!("{scheme:?} observed orders on forced Van der Pol: {p:?}");
            for q in &p[1..] {
                assert!((q - order).abs() < tol, "{scheme:?} orders {p:?}");
            }
        }
    }

    #[test]
    fn linear_system_against_matrix_exponential() {
        // x' = A x, lightly damped oscillator plus a fast real mode
        let a = DMatrix::from_row_slice(3, 3, &[0.0, 1.0, 0.0, -100.0, -2.0, 5.0, 0.0, 0.0, -50.0]);
        let x0 = DVector::from_vec(vec![1.0, 0.0, 1.0]);
        let t1 = 0.5;
        let exact = (&a * t1).exp() * &x0;
        let mut errs = vec![];
        for steps in [100usize, 200, 400] {
            let am = a.clone();
            let mut sys = FnSystem {
                n: 3,
                f: move |_t: f64, _l: bool, x: &[f64], dx: &mut [f64]| {
                    for i in 0..3 {
                        dx[i] = (0..3).map(|j| am[(i, j)] * x[j]).sum();
                    }
                },
            };
            let mut st = Sdirk::new(
                3,
                Options {
                    rtol: 1e-13,
                    ..Options::default()
                },
            );
            let mut x = x0.as_slice().to_vec();
            let h = t1 / steps as f64;
            for i in 0..steps {
                st.step(&mut sys, i as f64 * h, h, &mut x).unwrap();
            }
            // linear problem: one Jacobian, one LU for the whole run
            assert_eq!(st.totals().jac_evals, 1);
            assert_eq!(st.totals().lu_factorisations, 1);
            errs.push((DVector::from_vec(x) - &exact).norm());
        }
        let p: Vec<f64> = errs.windows(2).map(|w| (w[0] / w[1]).log2()).collect();
        eprintln!("linear system vs expm: errors {errs:?}, orders {p:?}");
        for q in p {
            assert!((q - 2.0).abs() < 0.1);
        }
    }

    #[test]
    fn l_stable_on_a_very_stiff_problem() {
        // x' = −1e6 (x − cos t) at h = 1e-3 (|λh| = 1000; RK4 would blow up at once)
        let lam = 1e6;
        for scheme in [Scheme::Sdirk2, Scheme::Sdirk3] {
            let mut sys = FnSystem {
                n: 1,
                f: move |t: f64, _l: bool, x: &[f64], dx: &mut [f64]| {
                    dx[0] = -lam * (x[0] - t.cos())
                },
            };
            let mut st = Sdirk::new(
                1,
                Options {
                    scheme,
                    ..Options::default()
                },
            );
            let mut x = [0.0]; // starts off the slow manifold: an initial layer of width 1e-6 s
            let h = 1e-3;
            let mut max_err: f64 = 0.0;
            let mut max_exact_err: f64 = 0.0;
            for i in 0..10_000 {
                let t1 = (i + 1) as f64 * h;
                st.step(&mut sys, i as f64 * h, h, &mut x).unwrap();
                // the first step crosses the initial layer (x: 0 → cos t) and may overshoot a bit
                assert!(x[0].abs() <= 1.01, "bounded: {}", x[0]);
                // exact slow solution (λ² cos t + λ sin t)/(λ² + 1), the transient long gone
                let exact = (lam * lam * t1.cos() + lam * t1.sin()) / (lam * lam + 1.0);
                // after the initial layer, which L-stability damps by R(−1000) ≈ 5e-3 per step
                if i >= 3 {
                    max_err = max_err.max((x[0] - t1.cos()).abs());
                    max_exact_err = max_exact_err.max((x[0] - exact).abs());
                }
            }
            eprintln!("{scheme:?} on x' = -1e6 (x - cos t), h = 1e-3, t = 0..10: max |x - cos t| = {max_err:.3e}, max |x - x_exact| = {max_exact_err:.3e}, {:?}", st.totals());
            assert!(max_err < 2e-6, "{max_err}");
            assert!(max_exact_err < 1e-6, "{max_exact_err}");
        }
    }

    fn sgn0(x: f64) -> f64 {
        if x > 0.0 {
            1.0
        } else if x < 0.0 {
            -1.0
        } else {
            0.0
        }
    }

    #[test]
    fn discontinuous_rhs_neither_fails_nor_hangs() {
        // x' = −sgn(x) − 100x: reaches 0 in finite time and slides there
        for &h in &[1e-4, 1e-3, 1e-2, 0.1] {
            let mut sys = FnSystem {
                n: 1,
                f: |_t: f64, _l: bool, x: &[f64], dx: &mut [f64]| {
                    dx[0] = -sgn0(x[0]) - 100.0 * x[0]
                },
            };
            let mut st = Sdirk::new(1, Options::default());
            let mut x = [1.0];
            let n = (1.0 / h) as usize;
            let mut tail: f64 = 0.0;
            for i in 0..n {
                st.step(&mut sys, i as f64 * h, h, &mut x).unwrap();
                assert!(x[0].is_finite());
                if (i as f64 + 1.0) * h > 0.2 {
                    tail = tail.max(x[0].abs());
                }
            }
            let tot = st.totals();
            eprintln!("sgn test h = {h}: max |x| on [0.2, 1] = {tail:.2e}, {tot:?}");
            // the exact solution is 0 after t = ln(101)/100 ≈ 0.046
            if h <= 0.01 {
                // explicit Euler chatters here with amplitude ~h; this stays on the surface
                assert!(tail < 1e-3 * h, "h = {h}: {tail}");
            } else {
                // h = 10 time constants: one stage-2 overshoot before it settles
                assert!(
                    tail < 0.02 && x[0].abs() < 1e-3 * h,
                    "h = {h}: {tail}, {}",
                    x[0]
                );
            }
            // bounded work: at most a few Newton iterations per step on average
            assert!(tot.newton_iters < 30 * n as u64);
        }
    }

    #[test]
    fn levant_differentiator_slides_without_chattering_failures() {
        // first-order Levant differentiator on y = sin t (|ÿ| ≤ 1, L = 2): z1 → cos t
        let l: f64 = 2.0;
        let mut sys = FnSystem {
            n: 2,
            f: move |t: f64, _lft: bool, z: &[f64], dz: &mut [f64]| {
                let e = z[0] - t.sin();
                dz[0] = -1.5 * l.sqrt() * sgn0(e) * e.abs().sqrt() + z[1];
                dz[1] = -1.1 * l * sgn0(e);
            },
        };
        for h in [1e-3, 1e-2] {
            let mut st = Sdirk::new(2, Options::default());
            let mut z = [0.0, 0.0];
            let n = (10.0 / h) as usize;
            let mut err: f64 = 0.0;
            for i in 0..n {
                st.step(&mut sys, i as f64 * h, h, &mut z).unwrap();
                let t1 = (i + 1) as f64 * h;
                if t1 > 5.0 {
                    err = err.max((z[1] - t1.cos()).abs());
                }
            }
            // the same differentiator by explicit Euler (how it is usually discretised)
            let mut ze = [0.0, 0.0];
            let mut err_euler: f64 = 0.0;
            let mut d = [0.0; 2];
            for i in 0..n {
                let t = i as f64 * h;
                (sys.f)(t, false, &ze, &mut d);
                ze[0] += h * d[0];
                ze[1] += h * d[1];
                if t + h > 5.0 {
                    err_euler = err_euler.max((ze[1] - (t + h).cos()).abs());
                }
            }
            eprintln!("Levant h = {h}: max |z1 - cos t| on [5, 10] = {err:.2e} (explicit Euler: {err_euler:.2e}), {:?}", st.totals());
            assert!(err < 20.0 * h, "h = {h}: {err}");
        }
    }

    #[test]
    fn jump_inputs_use_the_left_limit_at_the_end_of_the_step() {
        // x' = u(t), u = 1 before t = 0.5 and 0 from then on; steps land on 0.5
        let mut sys = FnSystem {
            n: 1,
            f: |t: f64, left: bool, _x: &[f64], dx: &mut [f64]| {
                dx[0] = if t < 0.5 || (left && t == 0.5) {
                    1.0
                } else {
                    0.0
                }
            },
        };
        let mut st = Sdirk::new(1, Options::default());
        let mut x = [0.0];
        let h = 0.1;
        for i in 0..10 {
            let t = i as f64 * h;
            st.step(&mut sys, t, if i == 9 { 1.0 - t } else { h }, &mut x)
                .unwrap();
        }
        assert!((x[0] - 0.5).abs() < 1e-12, "{}", x[0]);
    }

    #[test]
    fn failure_is_reported_not_hung() {
        // blows up in finite time: x' = x² from 1 reaches ∞ at t = 1
        let mut sys = FnSystem {
            n: 1,
            f: |_t: f64, _l: bool, x: &[f64], dx: &mut [f64]| dx[0] = x[0] * x[0],
        };
        let mut st = Sdirk::new(1, Options::default());
        let mut x = [1.0];
        let h = 0.05;
        let mut failed = None;
        for i in 0..40 {
            match st.step(&mut sys, i as f64 * h, h, &mut x) {
                Ok(_) => {}
                Err(e) => {
                    failed = Some((i, e, x[0]));
                    break;
                }
            }
        }
        let (i, e, x_at) = failed.expect("the step across the singularity must fail");
        eprintln!("blow-up reported at step {i}: {e} (x left at {x_at})");
        // the implicit solution lags the exact one (x = 1/(1 − t)), so it fails somewhat later
        assert!(e.t > 0.5 && e.t < 2.0, "{e}");
        assert!(x_at.is_finite() && x_at > 10.0);
        // a NaN-producing rhs fails cleanly too
        let mut bad = FnSystem {
            n: 1,
            f: |_t: f64, _l: bool, x: &[f64], dx: &mut [f64]| dx[0] = (x[0] - 2.0).sqrt(),
        };
        let mut x = [1.0];
        let e = st.step(&mut bad, 0.0, 0.1, &mut x).unwrap_err();
        assert_eq!(e.kind, StepErrorKind::NonFinite);
        assert_eq!(x[0], 1.0);
        assert_eq!(
            st.step(&mut bad, 0.0, -1.0, &mut x).unwrap_err().kind,
            StepErrorKind::InvalidInput
        );
    }

    #[test]
    fn analytic_jacobian_is_used() {
        struct Lin;
        impl OdeSystem for Lin {
            fn dim(&self) -> usize {
                1
            }
            fn rhs(&mut self, _t: f64, _l: bool, x: &[f64], dx: &mut [f64]) {
                dx[0] = -1e4 * x[0];
            }
            fn jacobian(&mut self, _t: f64, _l: bool, _x: &[f64], j: &mut DMatrix<f64>) -> bool {
                j[(0, 0)] = -1e4;
                true
            }
        }
        let mut st = Sdirk::new(1, Options::default());
        let mut x = [1.0];
        for i in 0..100 {
            let s = st.step(&mut Lin, i as f64 * 0.01, 0.01, &mut x).unwrap();
            // exact J: the linear stage equation is solved by the first Newton increment
            assert!(s.newton_iters <= 4, "{s:?}");
        }
        assert_eq!(st.totals().jac_evals, 1);
        assert!(x[0].abs() < 1e-12);
    }
}
