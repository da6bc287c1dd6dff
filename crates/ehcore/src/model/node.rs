//! The algebraic node: a pressure with no compliance, solving its flow balance g(p) = 0 at
//! every evaluation, where g (the net outflow) increases with p. A safeguarded Newton
//! iteration: a step that leaves the current bracket is replaced by bisection, so it
//! converges from any start inside the bracket, to machine precision.
//!
//! [`Root`] is the iteration as a state machine fed one (g, g') at a time, so that lanes of runs
//! can step it in lock-step, each lane on its own (a lane's iterates are what one run's are);
//! [`Bracketed`] first finds a bracket from a warm start. [`solve`] runs a [`Root`] to its end
//! (the pump circuit's p1).

const EPS: f64 = f64::EPSILON;
/// Iterations after which a root is taken as found (never reached in practice: bisection halves
/// the bracket at least every other step).
const MAX_IT: u32 = 300;

/// The safeguarded Newton iteration in [lo, hi] with g(lo) ≤ 0 ≤ g(hi), as a state machine:
/// evaluate g at [`Root::p`], [`Root::feed`] it, until [`Root::done`]. Stops when g = 0, when a
/// Newton step is below 4 ulp of p (the next iterate is then taken), or when the bracket has
/// shrunk to 4 ulp. A Newton step past an end of the initial bracket first tries that end (the
/// root can be an end exactly, e.g. p1 = p3 = 0 with Q = 0).
#[derive(Clone, Copy, Debug)]
pub struct Root {
    lo: f64,
    hi: f64,
    pub p: f64,
    pub it: u32,
    lo_seen: bool,
    hi_seen: bool,
    floor: f64,
    pub done: bool,
}

impl Root {
    pub fn new(lo: f64, hi: f64, p0: f64) -> Self {
        // absolute floor of the tolerance: far below any meaningful pressure, keeps a root at 0 finite
        let floor = 1e-30 * lo.abs().max(hi.abs()).max(f64::MIN_POSITIVE);
        let ok = lo <= hi;
        let p = if ok { p0.clamp(lo, hi) } else { f64::NAN };
        Self {
            lo,
            hi,
            p,
            it: 0,
            lo_seen: p == lo,
            hi_seen: p == hi,
            floor,
            done: !ok,
        }
    }

    /// Takes g(p) and g'(p) at the current p; moves p on or sets `done`.
    #[inline]
    pub fn feed(&mut self, g: f64, dg: f64) {
        self.it += 1;
        if g == 0.0 || self.it >= MAX_IT {
            self.done = true;
            return;
        }
        let (p, floor) = (self.p, self.floor);
        if g < 0.0 {
            self.lo = p;
        } else {
            self.hi = p;
        }
        let (lo, hi) = (self.lo, self.hi);
        let tol = 4.0 * EPS * p.abs() + floor;
        let step = g / dg;
        let newton = p - step;
        if step.abs() <= tol && newton >= lo && newton <= hi {
            self.p = newton;
            self.done = true;
            return;
        }
        if hi - lo <= 4.0 * EPS * lo.abs().max(hi.abs()) + floor {
            self.p = lo + 0.5 * (hi - lo);
            self.done = true;
            return;
        }
        self.p = if newton > lo && newton < hi {
            newton
        } else if newton <= lo && !self.lo_seen {
            self.lo_seen = true;
            lo
        } else if newton >= hi && !self.hi_seen {
            self.hi_seen = true;
            hi
        } else {
            lo + 0.5 * (hi - lo)
        };
    }
}

/// Root of the increasing `g` (returning (g, g')) in [lo, hi] from `p0`: (p, iterations).
#[inline]
pub fn solve(lo: f64, hi: f64, p0: f64, g: impl Fn(f64) -> (f64, f64)) -> (f64, u32) {
    let mut r = Root::new(lo, hi, p0);
    while !r.done {
        let (v, dv) = g(r.p);
        r.feed(v, dv);
    }
    (r.p, r.it)
}

/// One-sided steps of the bracket search before giving up (past the fourth each doubles).
const MAX_EXPAND: u32 = 60;

#[derive(Clone, Copy, Debug)]
enum Phase {
    /// the warm start's value is awaited
    Start,
    /// a trial on side `up` (true: above the known end) is awaited, after `n` one-sided steps
    Expand {
        up: bool,
        known: f64,
        n: u32,
    },
    Refine(Root),
}

/// An algebraic node's pressure from a warm start (the previous evaluation's root): Newton
/// steps from the start until one crosses the root (a bracket) or is below rounding; a run of
/// steps that stay on one side grows (doubling past the fourth), so a root far away is reached
/// too; then [`Root`] inside the bracket. The root is NaN when no bracket is found (no pressure
/// balances the node's flows).
#[derive(Clone, Copy, Debug)]
pub struct Bracketed {
    phase: Phase,
    pub p: f64,
    pub done: bool,
    pub it: u32,
}

impl Bracketed {
    pub fn new(p0: f64) -> Self {
        let done = !p0.is_finite();
        Self {
            phase: Phase::Start,
            p: if done { f64::NAN } else { p0 },
            done,
            it: 0,
        }
    }

    /// A lane that takes no part (its p stays as it is).
    pub fn idle(p: f64) -> Self {
        Self {
            phase: Phase::Start,
            p,
            done: true,
            it: 0,
        }
    }

    /// The one-sided step from p: Newton's, boosted after four, or a width when g' = 0.
    #[inline]
    fn step(&mut self, g: f64, dg: f64, known: f64, n: u32) {
        let p = self.p;
        // the search ran off to infinity: no pressure balances the flows
        if !p.is_finite() {
            self.p = f64::NAN;
            self.done = true;
            return;
        }
        let newton = if dg > 0.0 {
            g.abs() / dg
        } else {
            f64::INFINITY
        };
        if newton <= 4.0 * EPS * p.abs() + 1e-300 {
            self.p = p - g / dg;
            self.done = true;
            return;
        }
        let boost = if n > 4 {
            (2.0f64).powi(n as i32 - 4)
        } else {
            1.0
        };
        let s = if newton.is_finite() {
            newton * boost
        } else {
            (1e-9 * p.abs()).max(1.0) * 4.0f64.powi(n as i32 + 1)
        };
        let up = g < 0.0;
        let _ = known;
        self.phase = Phase::Expand { up, known: p, n };
        self.p = if up { p + s } else { p - s };
    }

    #[inline]
    pub fn feed(&mut self, g: f64, dg: f64) {
        self.it += 1;
        if !(g.is_finite() && dg.is_finite()) {
            self.p = f64::NAN;
            self.done = true;
            return;
        }
        match self.phase {
            Phase::Start => {
                if g == 0.0 {
                    self.done = true;
                    return;
                }
                self.step(g, dg, self.p, 0);
            }
            Phase::Expand { up, known, n } => {
                let p = self.p;
                let closed = if up { g >= 0.0 } else { g <= 0.0 };
                if closed {
                    let (lo, hi) = if up { (known, p) } else { (p, known) };
                    let mut r = Root::new(lo, hi, p);
                    r.feed(g, dg);
                    self.p = r.p;
                    self.done = r.done;
                    self.phase = Phase::Refine(r);
                    return;
                }
                if n + 1 > MAX_EXPAND {
                    self.p = f64::NAN;
                    self.done = true;
                    return;
                }
                self.step(g, dg, known, n + 1);
            }
            Phase::Refine(mut r) => {
                r.feed(g, dg);
                self.p = r.p;
                self.done = r.done;
                self.phase = Phase::Refine(r);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bracketed_finds_roots_from_far_starts() {
        // g(p) = c·p + k·ssqrt(p − 2e6) − q, increasing
        let (c, k, q) = (3e-9, 6e-7, 5e-3);
        let g = |p: f64| {
            let d: f64 = p - 2e6;
            (
                c * p + k * d.signum() * d.abs().sqrt() - q,
                c + 0.5 * k / d.abs().max(1.0).sqrt(),
            )
        };
        for p0 in [0.0, 2e6, 1e9, -3e8, 1.66e6] {
            let mut b = Bracketed::new(p0);
            while !b.done {
                let (v, dv) = g(b.p);
                b.feed(v, dv);
            }
            let (v, _) = g(b.p);
            assert!(v.abs() <= 1e-15 * q, "from {p0}: p {} g {v:e}", b.p);
            assert!(b.it < 80, "{}", b.it);
        }
        // no root: a constant outflow
        let mut b = Bracketed::new(1e5);
        while !b.done {
            b.feed(1e-3, 0.0);
        }
        assert!(b.p.is_nan());
    }
}
