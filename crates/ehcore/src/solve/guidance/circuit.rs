//! The circuit's modes: the worst case over any run of the real circuit model's linearisation
//! (zero flow, every opening valve wide open, empty cylinders).

use super::eigen::{balanced_eigenvalues, pressure_mode_name};
use super::{assess, Guidance, Mode, ModeKind};
use crate::model::circuit::CircuitConfig;
use nalgebra::{Complex, DMatrix};

/// The circuit's modes in the worst case over any run, for step-size guidance: every valve
/// that ever opens conducts with zero flow (its orifice conductance is then unbounded, so only
/// the line C1 is left in series), the chambers at p3 = 0 (spring: the smallest capacitance
/// V30/β + Ac²/K) or at V3 = V30 with the rod at rest. This bounds the pressure modes of any
/// state of the spring model; with a rod a chamber compressed below V30 is stiffer still.
/// Modes are named from the eigenvectors of the pressure block (the cylinder that dominates a
/// mode, or the pump node C2 when all cylinders move together) and, with a rod, after the
/// rod's heave and pitch on the oil columns. Sorted by |λ|, fastest first.
pub fn worst_case_modes(cfg: &CircuitConfig) -> Vec<Mode> {
    let cyl = &cfg.cylinders;
    let n = cyl.len();
    let rod = cfg.rod.as_ref();
    let h = rod.map_or(0.0, |r| 0.5 * r.length);
    let y: Vec<f64> = cyl
        .iter()
        .map(|c| {
            let opens = c.cd > 0.0 && c.area.v.iter().any(|&a| a > 0.0);
            if opens {
                c.c1
            } else {
                0.0
            }
        })
        .collect();
    let sy = cfg.c2 + y.iter().sum::<f64>();
    // p3-block: J = D⁻¹·S with S symmetric (S_ij = Yi·Yj/ΣY − δij·Yi), D = diag(capacitance)
    let cap: Vec<f64> = cyl
        .iter()
        .map(|c| match rod {
            None => c.v30 / c.beta + c.ac * c.ac / c.k,
            Some(_) => c.v30 / c.beta,
        })
        .collect();
    let s_ij = |i: usize, j: usize| y[i] * (y[j] / sy - if i == j { 1.0 } else { 0.0 });
    let sym = DMatrix::from_fn(n, n, |a, b| s_ij(a, b) / (cap[a] * cap[b]).sqrt());
    let eig = sym.symmetric_eigen();
    let mut named: Vec<(String, Complex<f64>)> = Vec::with_capacity(n + 2);
    for k in 0..n {
        let v = eig.eigenvectors.column(k);
        let lam = eig.eigenvalues[k];
        let v: Vec<f64> = v.iter().copied().collect();
        let name = pressure_mode_name(
            &v,
            "cylinder pressure (line C1 and pump leakage C2 in series; valve open at zero flow)",
            "pressure (line C1; valve open at zero flow)",
        );
        named.push((name, Complex::new(lam, 0.0)));
    }
    let eigs: Vec<Complex<f64>> = match rod {
        None => named.iter().map(|(_, l)| *l).collect(),
        Some(r) => {
            let stiff: f64 = cyl.iter().map(|c| c.beta * c.ac * c.ac / c.v30).sum();
            named.push((
                "rod heave on the oil columns".into(),
                Complex::new(0.0, (stiff / r.m).sqrt()),
            ));
            named.push((
                "rod pitch on the oil columns".into(),
                Complex::new(0.0, (h * h * stiff / r.inertia).sqrt()),
            ));
            let m = n + 4;
            let mut a = DMatrix::zeros(m, m);
            for (i, c) in cyl.iter().enumerate() {
                let sgn = if i == 0 { -1.0 } else { 1.0 };
                for j in 0..n {
                    a[(i, j)] = c.beta * s_ij(i, j) / c.v30;
                }
                a[(i, n + 1)] = -c.beta * c.ac / c.v30;
                a[(i, n + 3)] = -c.beta * c.ac * sgn * h / c.v30;
                a[(n + 1, i)] = c.ac / r.m;
                a[(n + 3, i)] = sgn * h * c.ac / r.inertia;
            }
            a[(n, n + 1)] = 1.0;
            a[(n + 2, n + 3)] = 1.0;
            balanced_eigenvalues(&a)
        }
    };
    let mut modes = Vec::with_capacity(eigs.len());
    let fastest = eigs.iter().map(|l| l.norm()).fold(0.0f64, f64::max);
    for l in eigs {
        if l.im < 0.0 || l.norm() <= 1e-12 * fastest {
            continue; // one of a pair, or a neutral mode (rod position, a closed valve)
        }
        let best = named
            .iter()
            .map(|(nm, c)| (nm, (l - c).norm() / c.norm().max(f64::MIN_POSITIVE)))
            .min_by(|x, y| x.1.total_cmp(&y.1));
        let name = match best {
            Some((nm, d)) if d < 0.3 => nm.clone(),
            _ => format!(
                "rod on the oil columns, {} mode",
                if l.im > 0.0 { "oscillatory" } else { "real" }
            ),
        };
        let osc = l.im.abs() > 1e-9 * l.norm();
        // rounding: an undamped pair (closed valves, no leakage) must not read as Re λ > 0
        let re = if l.re.abs() <= 1e-9 * l.norm() {
            0.0
        } else {
            l.re
        };
        modes.push(Mode {
            name,
            lambda: Complex::new(re, if osc { l.im } else { 0.0 }),
            kind: if osc {
                ModeKind::Oscillatory
            } else {
                ModeKind::Real
            },
            sampled: None,
        });
    }
    modes.sort_by(|a, b| b.magnitude().total_cmp(&a.magnitude()));
    modes
}

/// Modes, limit dt per method and the verdict for a circuit run as configured
/// ([`worst_case_modes`] against `sim.method` at `sim.dt`).
pub fn guidance(cfg: &CircuitConfig) -> Guidance {
    assess(worst_case_modes(cfg), cfg.sim.method, cfg.sim.dt)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One cylinder at the worst case: p3' = −Y·p3/Cap(0) with the series conductance
    /// Y = 1/(1/C1 + 1/C2) of line and pump leakage, Cap(0) = V30/β + Ac²/K.
    #[test]
    fn one_cylinder_worst_case_is_the_closed_form() {
        let cfg = CircuitConfig::default();
        assert_eq!(cfg.cylinders.len(), 1);
        let c = &cfg.cylinders[0];
        let cap0 = c.v30 / c.beta + c.ac * c.ac / c.k;
        let lam = -1.0 / ((1.0 / c.c1 + 1.0 / cfg.c2) * cap0);
        let m = worst_case_modes(&cfg);
        assert_eq!(m.len(), 1);
        assert!(
            (m[0].lambda.re - lam).abs() < 1e-12 * lam.abs(),
            "{} vs {lam}",
            m[0].lambda.re
        );
    }
}
