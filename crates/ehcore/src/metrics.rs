//! Per-run metrics (docs/metrics.md), accumulated while the run steps (memory O(1) per run).

use crate::closed_loop::{Aux, Outcome};
use crate::lanes::V;
use crate::status::{ModelKind, Status};

pub const METRICS: [&str; 14] = [
    "rmse_e",
    "max_abs_e",
    "mean_abs_e",
    "std_abs_e",
    "iae",
    "ise",
    "rms_u",
    "max_abs_u",
    "tv_u",
    "max_abs_x3_over_ps",
    "rms_vhat_err",
    "rms_dhat_err",
    "status",
    "t_stop",
];

pub struct Accum<const L: usize> {
    n: f64,
    se2: V<L>,
    sae: V<L>,
    max_e: V<L>,
    su2: V<L>,
    max_u: V<L>,
    tv_u: V<L>,
    prev_u: V<L>,
    max_x3: V<L>,
    sv2: V<L>,
    sd2: V<L>,
}

impl<const L: usize> Default for Accum<L> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const L: usize> Accum<L> {
    pub fn new() -> Self {
        let z = V::splat(0.0);
        Self {
            n: 0.0,
            se2: z,
            sae: z,
            max_e: z,
            su2: z,
            max_u: z,
            tv_u: z,
            prev_u: z,
            max_x3: z,
            sv2: z,
            sd2: z,
        }
    }

    #[inline(always)]
    pub fn add(&mut self, e: V<L>, a: &Aux<L>, x2: V<L>, x3: V<L>, inv_ps: V<L>) {
        let ae = e.abs();
        let u = a.ctl.u;
        if self.n > 0.0 {
            self.tv_u += (u - self.prev_u).abs();
        }
        self.prev_u = u;
        self.n += 1.0;
        self.se2 += e * e;
        self.sae += ae;
        self.max_e = self.max_e.max(ae);
        self.su2 += u * u;
        self.max_u = self.max_u.max(u.abs());
        self.max_x3 = self.max_x3.max((x3 * inv_ps).abs());
        let ve = a.ctl.v_hat - x2;
        self.sv2 += ve * ve;
        let de = a.ctl.d_hat - a.d;
        self.sd2 += de * de;
    }

    /// Writes lane `l`'s metrics in METRICS order; NaN where the run did not finish.
    pub fn write(&self, l: usize, dt: f64, o: Outcome, m: &mut [f64]) {
        let n = self.n.max(1.0);
        let failed = Status::from_code(ModelKind::Servo, o.status).is_none_or(Status::failed);
        let mean_abs = self.sae.0[l] / n;
        let var = (self.se2.0[l] / n - mean_abs * mean_abs).max(0.0);
        let vals = [
            (self.se2.0[l] / n).sqrt(),
            self.max_e.0[l],
            mean_abs,
            var.sqrt(),
            self.sae.0[l] * dt,
            self.se2.0[l] * dt,
            (self.su2.0[l] / n).sqrt(),
            self.max_u.0[l],
            self.tv_u.0[l],
            self.max_x3.0[l],
            (self.sv2.0[l] / n).sqrt(),
            (self.sd2.0[l] / n).sqrt(),
        ];
        for (k, v) in vals.iter().enumerate() {
            m[k] = if failed || self.n == 0.0 {
                f64::NAN
            } else {
                *v
            };
        }
        m[12] = o.status as f64;
        m[13] = o.t_stop;
    }
}
