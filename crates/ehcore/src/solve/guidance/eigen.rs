//! Eigenvalues of badly scaled loop matrices, and naming pressure modes by their eigenvectors.

use nalgebra::{Complex, DMatrix};

/// Names a circuit pressure mode by its eigenvector: the pump node when every cylinder moves
/// together, else the cylinder that dominates it (numbered from 1).
pub fn pressure_mode_name(v: &[f64], single: &str, cylinder: &str) -> String {
    if v.len() == 1 {
        return single.to_string();
    }
    let same_sign = v.iter().all(|&x| x >= -1e-12) || v.iter().all(|&x| x <= 1e-12);
    let dom = (0..v.len())
        .max_by(|&a, &b| v[a].abs().total_cmp(&v[b].abs()))
        .unwrap_or(0);
    if same_sign && v.iter().all(|x| x.abs() > 1e-3 * v[dom].abs()) {
        format!(
            "pump node C2 (all cylinders together, mostly cylinder {})",
            dom + 1
        )
    } else {
        format!("cylinder {} {cylinder}", dom + 1)
    }
}

/// Eigenvalues after diagonal balancing (Parlett–Reinsch, powers of 2): the loop matrices
/// mix entries from 1e-5 to 1e15, and without balancing the eigenvalues of the slower modes
/// are lost to rounding.
pub fn balanced_eigenvalues(a: &DMatrix<f64>) -> Vec<Complex<f64>> {
    eigenvalues(balance(a).0)
}

/// Eigenvalues by a bounded Schur iteration: NaN for a matrix with a non-finite entry or when
/// the iteration gives up (nalgebra's own `complex_eigenvalues` iterates without a bound).
pub(crate) fn eigenvalues(a: DMatrix<f64>) -> Vec<Complex<f64>> {
    let n = a.nrows();
    let nan = vec![Complex::new(f64::NAN, f64::NAN); n];
    if a.iter().any(|v| !v.is_finite()) {
        return nan;
    }
    match nalgebra::linalg::Schur::try_new(a, f64::EPSILON, 1000 * n.max(1)) {
        Some(s) => s.complex_eigenvalues().iter().copied().collect(),
        None => nan,
    }
}
/// Diagonal balancing (Parlett–Reinsch, powers of 2): returns D⁻¹·A·D and the diagonal of D.
pub(crate) fn balance(a: &DMatrix<f64>) -> (DMatrix<f64>, Vec<f64>) {
    let n = a.nrows();
    let mut b = a.clone();
    let mut d = vec![1.0; n];
    for _ in 0..100 {
        let mut done = true;
        for i in 0..n {
            let (mut c, mut r) = (0.0f64, 0.0f64);
            for j in 0..n {
                if j != i {
                    c += b[(j, i)].abs();
                    r += b[(i, j)].abs();
                }
            }
            // a non-finite sum would double forever (inf / 2 = inf): leave such a row alone
            if c == 0.0 || r == 0.0 || !c.is_finite() || !r.is_finite() {
                continue;
            }
            let s0 = c + r;
            let mut f = 1.0;
            // 2100 doublings span the f64 range: the bound only guards against rounding surprises
            let mut k = 0;
            while c < r / 2.0 && k < 2100 {
                k += 1;
                c *= 2.0;
                r /= 2.0;
                f *= 2.0;
            }
            while c >= 2.0 * r && k < 4200 {
                k += 1;
                c /= 2.0;
                r *= 2.0;
                f /= 2.0;
            }
            if (c + r) < 0.95 * s0 {
                done = false;
                d[i] *= f;
                for j in 0..n {
                    b[(i, j)] /= f;
                    b[(j, i)] *= f;
                }
            }
        }
        if done {
            break;
        }
    }
    (b, d)
}
