//! The numerical core: Riccati solve and LQR gain ([`dare`]), online
//! overflow-safe least squares ([`lstsq`]), the scaled state representation
//! ([`scaled`]) and small dense helpers. No I/O, no clocks, no randomness.

pub mod dare;
pub mod lstsq;
pub mod scaled;

use nalgebra::DMatrix;
use nalgebra::linalg::{SVD, Schur};

/// Iteration cap for the eigenvalue and singular value routines below.
const MAX_ITER: usize = 10_000;

/// Euclidean norm without overflow for huge entries (scaled by the largest
/// magnitude); infinite or NaN when an entry is.
pub fn norm2(x: &[f64]) -> f64 {
    let m = x.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    if m == 0.0 || !m.is_finite() {
        return if x.iter().any(|v| v.is_nan()) {
            f64::NAN
        } else {
            m
        };
    }
    m * x.iter().map(|v| (v / m) * (v / m)).sum::<f64>().sqrt()
}

/// Spectral radius `max |lambda_i(m)|`, or `None` when `m` holds a
/// non-finite entry or the Schur iteration does not converge.
pub fn spectral_radius(m: &DMatrix<f64>) -> Option<f64> {
    if m.nrows() != m.ncols() || !m.iter().all(|x| x.is_finite()) {
        return None;
    }
    if m.nrows() == 0 {
        return Some(0.0);
    }
    let schur = Schur::try_new(m.clone(), f64::EPSILON, MAX_ITER)?;
    let rho = schur
        .complex_eigenvalues()
        .iter()
        .map(|z| z.norm())
        .fold(0.0_f64, f64::max);
    rho.is_finite().then_some(rho)
}

/// Spectral norm (largest singular value), or `None` for non-finite input.
pub fn spectral_norm(m: &DMatrix<f64>) -> Option<f64> {
    if !m.iter().all(|x| x.is_finite()) {
        return None;
    }
    if m.is_empty() {
        return Some(0.0);
    }
    let svd = SVD::try_new(m.clone(), false, false, f64::EPSILON, MAX_ITER)?;
    Some(svd.singular_values.max())
}

/// Singular values of `m`, largest first, or `None` for non-finite input.
pub fn singular_values(m: &DMatrix<f64>) -> Option<Vec<f64>> {
    if !m.iter().all(|x| x.is_finite()) {
        return None;
    }
    let svd = SVD::try_new(m.clone(), false, false, f64::EPSILON, MAX_ITER)?;
    let mut s: Vec<f64> = svd.singular_values.iter().copied().collect();
    s.sort_by(|a, b| b.total_cmp(a));
    Some(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spectral_radius_of_rotation_and_jordan_block() {
        let rot = DMatrix::from_row_slice(2, 2, &[0.0, -2.0, 2.0, 0.0]);
        assert!((spectral_radius(&rot).unwrap() - 2.0).abs() < 1e-12);
        let j = DMatrix::from_row_slice(2, 2, &[0.5, 1.0, 0.0, 0.5]);
        assert!((spectral_radius(&j).unwrap() - 0.5).abs() < 1e-7);
        let bad = DMatrix::from_row_slice(1, 1, &[f64::NAN]);
        assert!(spectral_radius(&bad).is_none());
    }

    #[test]
    fn norm2_survives_huge_entries() {
        assert_eq!(norm2(&[3.0, 4.0]), 5.0);
        assert!((norm2(&[3e200, 4e200]) / 5e200 - 1.0).abs() < 1e-15);
        assert_eq!(norm2(&[]), 0.0);
        assert!(norm2(&[1.0, f64::NAN]).is_nan());
        assert_eq!(norm2(&[1.0, f64::INFINITY]), f64::INFINITY);
    }

    #[test]
    fn spectral_norm_matches_known_value() {
        let m = DMatrix::from_row_slice(2, 3, &[3.0, 0.0, 0.0, 0.0, -4.0, 0.0]);
        assert!((spectral_norm(&m).unwrap() - 4.0).abs() < 1e-12);
    }
}
