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
    // nalgebra's Schur iteration occasionally fails to converge on a
    // harmless matrix (a 3 x 3 closed loop with eigenvalues 0.11 and
    // -0.27, found by the property tests, is one); the transpose and an
    // orthogonal similarity have the same eigenvalues and are tried next.
    let n = m.nrows();
    let v = nalgebra::DVector::from_fn(n, |i, _| 1.0 + i as f64);
    let house = DMatrix::identity(n, n) - &v * v.transpose() * (2.0 / v.norm_squared());
    let candidates = [m.clone(), m.transpose(), &house * m * &house];
    candidates.into_iter().find_map(|c| {
        let schur = Schur::try_new(c, f64::EPSILON, MAX_ITER)?;
        let rho = schur
            .complex_eigenvalues()
            .iter()
            .map(|z| z.norm())
            .fold(0.0_f64, f64::max);
        rho.is_finite().then_some(rho)
    })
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

/// Linear-interpolated quantile of sorted data (infinite values allowed).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    if lo == hi || sorted[lo] == sorted[hi] {
        return sorted[lo];
    }
    let w = pos - lo as f64;
    sorted[lo] * (1.0 - w) + sorted[hi] * w
}

/// SplitMix64's finalizer of `z + golden ratio`: a fast, well-mixed 64-bit
/// hash (per-replication seeds of the sweep, plant session ids).
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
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
    fn spectral_radius_survives_a_matrix_schur_does_not_converge_on() {
        // nalgebra's Schur iteration fails on this closed loop itself.
        let m = DMatrix::from_row_slice(
            3,
            3,
            &[
                1.4424120656547917e-1,
                -2.11337238766708e-1,
                5.705348239177621e-2,
                2.661524130306483e-1,
                -1.7238766194655863e-1,
                2.956855804174745e-1,
                -1.0952528727486022e-1,
                2.259672987852898e-1,
                -9.688933016054846e-2,
            ],
        );
        let rho = spectral_radius(&m).expect("eigenvalues of a finite 3 x 3 matrix");
        assert!((rho - 0.27044280741641524).abs() < 1e-12, "{rho}");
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
