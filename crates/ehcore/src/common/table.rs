//! Piecewise-linear tables with steps (a repeated time is a jump).

#[derive(Clone, Debug, PartialEq, Default)]
pub struct Table {
    pub t: Vec<f64>,
    pub v: Vec<f64>,
}

impl Table {
    pub fn new(t: Vec<f64>, v: Vec<f64>) -> Result<Self, String> {
        if t.is_empty() || t.len() != v.len() {
            return Err(format!(
                "table needs equally long non-empty t and values (got {} and {})",
                t.len(),
                v.len()
            ));
        }
        if t.iter().chain(v.iter()).any(|x| !x.is_finite()) {
            return Err("table holds a non-finite number".into());
        }
        for w in t.windows(2) {
            if w[1] < w[0] {
                return Err(format!(
                    "table times must not decrease ({} after {})",
                    w[1], w[0]
                ));
            }
        }
        for w in t.windows(3) {
            if w[0] == w[1] && w[1] == w[2] {
                return Err(format!("table time {} appears more than twice", w[0]));
            }
        }
        Ok(Self { t, v })
    }

    pub fn constant(v: f64) -> Self {
        Self {
            t: vec![0.0],
            v: vec![v],
        }
    }

    /// Value at `t`; at a step time the value after the step (right-continuous).
    /// `hint` is the last segment used, so a forward sweep costs O(1).
    #[inline]
    pub fn eval_hint(&self, t: f64, hint: &mut usize) -> f64 {
        let n = self.t.len();
        if t < self.t[0] {
            return self.v[0];
        }
        if t >= self.t[n - 1] {
            return self.v[n - 1];
        }
        let mut i = (*hint).min(n - 2);
        if self.t[i] > t {
            i = 0;
        }
        // a few steps on from the hint, then a binary search (a logged input table has
        // thousands of rows); the index found is the walk's
        let mut walked = 0;
        while i + 1 < n - 1 && self.t[i + 1] <= t {
            i += 1;
            walked += 1;
            if walked == 4 {
                i += self.t[i + 1..n - 1].partition_point(|&x| x <= t);
                break;
            }
        }
        *hint = i;
        let (t0, t1) = (self.t[i], self.t[i + 1]);
        if t1 == t0 {
            return self.v[i + 1];
        }
        let s = (t - t0) / (t1 - t0);
        self.v[i] + s * (self.v[i + 1] - self.v[i])
    }

    /// Value just before `t` (left limit), used for the stage of a step that ends at a jump.
    #[inline]
    pub fn eval_left(&self, t: f64, hint: &mut usize) -> f64 {
        let n = self.t.len();
        if t <= self.t[0] {
            return self.v[0];
        }
        if t > self.t[n - 1] {
            return self.v[n - 1];
        }
        // the first row from which the walk `while t[i + 1] < t` would stop
        let i = self.t[1..].partition_point(|&x| x < t);
        *hint = i;
        let (t0, t1) = (self.t[i], self.t[(i + 1).min(n - 1)]);
        if t1 <= t0 {
            return self.v[i];
        }
        let s = (t - t0) / (t1 - t0);
        self.v[i] + s * (self.v[i + 1] - self.v[i])
    }

    pub fn eval(&self, t: f64) -> f64 {
        let mut h = 0;
        self.eval_hint(t, &mut h)
    }

    /// Slope on the segment holding `t` (0 outside and on steps).
    pub fn slope(&self, t: f64) -> f64 {
        let n = self.t.len();
        for i in 0..n.saturating_sub(1) {
            if self.t[i] <= t && t < self.t[i + 1] {
                return (self.v[i + 1] - self.v[i]) / (self.t[i + 1] - self.t[i]);
            }
        }
        0.0
    }

    /// Moves the times in (0, t_end] onto the grid's own doubles k·dt, so that a grid point on a
    /// breakpoint compares equal to it: 0.05 and 5000·1e-5 can differ by an ulp, and a step
    /// starting an ulp before a jump would otherwise see the old value throughout.
    pub fn snap_to_grid(&mut self, dt: f64, t_end: f64) {
        for t in self.t.iter_mut() {
            if *t > 0.0 && *t <= t_end {
                *t = (*t / dt).round() * dt;
            }
        }
    }

    /// Breakpoints inside (0, t_end] that an integrator has to land on.
    pub fn breakpoints(&self, t_end: f64) -> impl Iterator<Item = f64> + '_ {
        self.t
            .iter()
            .copied()
            .filter(move |&t| t > 0.0 && t <= t_end)
    }
}

/// Checks that every breakpoint falls on the grid i·dt; returns the first that does not.
pub fn off_grid(points: impl Iterator<Item = f64>, dt: f64) -> Option<f64> {
    points.into_iter().find(|&t| {
        let k = t / dt;
        (k - k.round()).abs() > 1e-7 * k.abs().max(1.0)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lookups as they were (a walk from the hint or from the start): the binary search
    /// must find the same row, steps (repeated times) included.
    fn walk(tb: &Table, t: f64, left: bool) -> f64 {
        let n = tb.t.len();
        if left {
            if t <= tb.t[0] {
                return tb.v[0];
            }
            if t > tb.t[n - 1] {
                return tb.v[n - 1];
            }
            let mut i = 0;
            while i + 1 < n && tb.t[i + 1] < t {
                i += 1;
            }
            let (t0, t1) = (tb.t[i], tb.t[(i + 1).min(n - 1)]);
            if t1 <= t0 {
                return tb.v[i];
            }
            return tb.v[i] + (t - t0) / (t1 - t0) * (tb.v[i + 1] - tb.v[i]);
        }
        if t < tb.t[0] {
            return tb.v[0];
        }
        if t >= tb.t[n - 1] {
            return tb.v[n - 1];
        }
        let mut i = 0;
        while i + 1 < n - 1 && tb.t[i + 1] <= t {
            i += 1;
        }
        let (t0, t1) = (tb.t[i], tb.t[i + 1]);
        if t1 == t0 {
            return tb.v[i + 1];
        }
        tb.v[i] + (t - t0) / (t1 - t0) * (tb.v[i + 1] - tb.v[i])
    }

    #[test]
    fn binary_search_finds_the_walks_row() {
        let mut t = Vec::new();
        let mut v = Vec::new();
        for k in 0..200 {
            let tk = (k / 2) as f64 * 0.01; // every time twice: steps
            t.push(tk);
            v.push(((k * 37) % 11) as f64);
        }
        let tb = Table::new(t, v).unwrap();
        for j in 0..800 {
            let x = -0.01 + j as f64 * 0.00093;
            for left in [false, true] {
                let mut h = 0;
                let got = if left {
                    tb.eval_left(x, &mut h)
                } else {
                    tb.eval_hint(x, &mut h)
                };
                assert_eq!(
                    got.to_bits(),
                    walk(&tb, x, left).to_bits(),
                    "t = {x}, left = {left}"
                );
                // from a stale hint too
                let mut h = 150;
                if !left {
                    assert_eq!(
                        tb.eval_hint(x, &mut h).to_bits(),
                        walk(&tb, x, false).to_bits()
                    );
                }
            }
        }
    }

    #[test]
    fn steps_and_ramps() {
        let tb = Table::new(
            vec![0.0, 0.04, 0.04, 0.05, 0.05],
            vec![5.0, 5.0, 0.0, 0.0, 5.0],
        )
        .unwrap();
        assert_eq!(tb.eval(0.039), 5.0);
        assert_eq!(tb.eval(0.04), 0.0);
        assert_eq!(tb.eval(0.045), 0.0);
        assert_eq!(tb.eval(0.05), 5.0);
        assert_eq!(tb.eval_left(0.04, &mut 0), 5.0);
        let r = Table::new(vec![0.0, 1.0], vec![0.0, 2.0]).unwrap();
        assert_eq!(r.eval(0.25), 0.5);
        assert_eq!(r.eval(3.0), 2.0);
        assert!(Table::new(vec![1.0, 0.0], vec![0.0, 0.0]).is_err());
        assert_eq!(off_grid([0.04, 0.05].into_iter(), 1e-5), None);
        assert_eq!(off_grid([0.04001].into_iter(), 1e-5), None);
        assert_eq!(off_grid([0.040005].into_iter(), 1e-5), Some(0.040005));
    }
}
