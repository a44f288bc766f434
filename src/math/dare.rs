//! The discrete algebraic Riccati equation
//! `K = Q + A'KA - A'KB (B'KB + R)^-1 B'KA` by the structure-preserving
//! doubling algorithm (SDA; Chu, Fan, Lin 2005), and the LQR gain
//! `L = -(B'KB + R)^-1 B'KA`.
//!
//! SDA iterates `A_{j+1} = A_j W^-1 A_j`, `G_{j+1} = G_j + A_j W^-1 G_j A_j'`,
//! `H_{j+1} = H_j + A_j' H_j W^-1 A_j` with `W = I + G_j H_j`, from
//! `A_0 = A`, `G_0 = B R^-1 B'`, `H_0 = Q`. `H_j` converges quadratically to
//! the stabilizing solution when one exists. Every result is verified before
//! it is returned (finite, residual small, closed loop strictly stable), so a
//! failure is always a typed error, never a wrong answer.

use nalgebra::DMatrix;

use super::spectral_radius;

/// Why no stabilizing Riccati solution was returned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DareError {
    #[error("matrix dimensions disagree: {0}")]
    Dimension(String),
    #[error("{which} is not symmetric positive definite; the LQR cost needs Q > 0 and R > 0")]
    NotPositiveDefinite { which: &'static str },
    #[error(
        "input holds a non-finite number (NaN or infinity); check the system matrices"
    )]
    NonFiniteInput,
    #[error(
        "the doubling iteration broke down at step {iteration} (singular or non-finite iterate): the pair (A, B) is most likely not stabilizable"
    )]
    Breakdown { iteration: usize },
    #[error(
        "no convergence after {iterations} doubling steps (relative change {change:.3e}): the pair (A, B) is likely not stabilizable or has an uncontrollable mode on the unit circle"
    )]
    NoConvergence { iterations: usize, change: f64 },
    #[error(
        "the Riccati solution does not stabilize the system (closed-loop spectral radius {rho:.6}): there is no stabilizing solution (uncontrollable mode on or outside the unit circle)"
    )]
    NotStabilizing { rho: f64 },
    #[error(
        "the Riccati solution is inaccurate (relative residual {residual:.3e}): the problem is too ill-conditioned to solve reliably"
    )]
    Inaccurate { residual: f64 },
}

/// Tolerances of the doubling iteration.
#[derive(Debug, Clone, Copy)]
pub struct DareOptions {
    /// Stop when `||H_{j+1} - H_j||_F <= tol ||H_{j+1}||_F`.
    pub tol: f64,
    /// Doubling steps at most (each squares the closed loop, so 60 steps
    /// cover a closed-loop radius as close to one as `1 - 1e-17`).
    pub max_iter: usize,
    /// Largest accepted relative residual `||Res||_F / ||K||_F`.
    pub max_residual: f64,
}

impl Default for DareOptions {
    fn default() -> Self {
        DareOptions {
            tol: 1e-14,
            max_iter: 60,
            max_residual: 1e-8,
        }
    }
}

/// The stabilizing solution and what it implies.
#[derive(Debug, Clone)]
pub struct DareSolution {
    /// The stabilizing solution K (p x p, symmetric positive definite).
    pub k: DMatrix<f64>,
    /// The LQR gain `L = -(B'KB + R)^-1 B'KA` (r x p): apply `u = L x`.
    pub l: DMatrix<f64>,
    /// Spectral radius of `A + B L` (< 1).
    pub closed_loop_rho: f64,
    /// Relative residual `||Q + A'KA - A'KB(B'KB+R)^-1 B'KA - K||_F / ||K||_F`.
    pub residual: f64,
    /// Doubling steps taken.
    pub iterations: usize,
}

/// Solves the DARE for `(A, B, Q, R)` with default options.
pub fn solve_dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<DareSolution, DareError> {
    solve_dare_with(a, b, q, r, DareOptions::default())
}

/// `L(theta)` for `theta = [A, B]` (p x (p + r)): splits theta and solves.
pub fn lqr_from_theta(
    theta: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<DareSolution, DareError> {
    let p = theta.nrows();
    if theta.ncols() <= p {
        return Err(DareError::Dimension(format!(
            "theta is {} x {}; it must be p x (p + r) with r >= 1",
            p,
            theta.ncols()
        )));
    }
    let a = theta.columns(0, p).into_owned();
    let b = theta.columns(p, theta.ncols() - p).into_owned();
    solve_dare(&a, &b, q, r)
}

/// Solves the DARE with explicit options.
pub fn solve_dare_with(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    opts: DareOptions,
) -> Result<DareSolution, DareError> {
    let p = a.nrows();
    let m = b.ncols();
    if a.ncols() != p || b.nrows() != p || q.shape() != (p, p) || r.shape() != (m, m) {
        return Err(DareError::Dimension(format!(
            "A is {:?}, B is {:?}, Q is {:?}, R is {:?}; need A p x p, B p x r, Q p x p, R r x r",
            a.shape(),
            b.shape(),
            q.shape(),
            r.shape()
        )));
    }
    if ![a, b, q, r].iter().all(|m| m.iter().all(|x| x.is_finite())) {
        return Err(DareError::NonFiniteInput);
    }
    let r_chol = r
        .clone()
        .cholesky()
        .ok_or(DareError::NotPositiveDefinite { which: "R" })?;
    if q.clone().cholesky().is_none() {
        return Err(DareError::NotPositiveDefinite { which: "Q" });
    }

    // G = B R^-1 B'.
    let rinv_bt = r_chol.solve(&b.transpose());
    let mut g = b * rinv_bt;
    symmetrize(&mut g);
    let mut h = q.clone();
    let mut ak = a.clone();
    let eye = DMatrix::<f64>::identity(p, p);

    let mut iterations = 0;
    let mut change = f64::INFINITY;
    while iterations < opts.max_iter {
        iterations += 1;
        let w = &eye + &g * &h;
        let lu = w.lu();
        let wa = lu
            .solve(&ak)
            .ok_or(DareError::Breakdown { iteration: iterations })?;
        let wg = lu
            .solve(&g)
            .ok_or(DareError::Breakdown { iteration: iterations })?;
        let at = ak.transpose();
        let h_next = &h + &at * &h * &wa;
        let g_next = &g + &ak * &wg * &at;
        let a_next = &ak * &wa;
        let diff = (&h_next - &h).norm();
        let scale = h_next.norm();
        if !scale.is_finite() || !a_next.iter().all(|x| x.is_finite()) {
            return Err(DareError::Breakdown { iteration: iterations });
        }
        h = h_next;
        symmetrize(&mut h);
        g = g_next;
        symmetrize(&mut g);
        ak = a_next;
        change = diff / scale;
        if change <= opts.tol {
            break;
        }
    }
    if change > opts.tol {
        // Quadratic convergence stalls at rounding level; accept a change a
        // little above tol only if the verification below passes.
        if !(change <= 1e-10) {
            return Err(DareError::NoConvergence { iterations, change });
        }
    }
    let k = h;
    let (l, residual) = gain_and_residual(a, b, q, r, &k)?;
    let closed = a + b * &l;
    let rho = spectral_radius(&closed).ok_or(DareError::NonFiniteInput)?;
    if !(rho < 1.0 - 1e-10) {
        return Err(DareError::NotStabilizing { rho });
    }
    if !(residual <= opts.max_residual) {
        return Err(DareError::Inaccurate { residual });
    }
    Ok(DareSolution {
        k,
        l,
        closed_loop_rho: rho,
        residual,
        iterations,
    })
}

/// `L = -(B'KB + R)^-1 B'KA` and the relative DARE residual of `K`.
fn gain_and_residual(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    k: &DMatrix<f64>,
) -> Result<(DMatrix<f64>, f64), DareError> {
    let kb = k * b;
    let ka = k * a;
    let mut s = b.transpose() * &kb + r;
    symmetrize(&mut s);
    let s_chol = s
        .cholesky()
        .ok_or(DareError::NotPositiveDefinite { which: "B'KB + R" })?;
    let l = -s_chol.solve(&(b.transpose() * &ka));
    // Res = Q + A'KA + A'KB L - K.
    let res = q + a.transpose() * &ka + a.transpose() * &kb * &l - k;
    let knorm = k.norm();
    let residual = if knorm > 0.0 { res.norm() / knorm } else { f64::INFINITY };
    Ok((l, residual))
}

/// `m <- (m + m') / 2`.
fn symmetrize(m: &mut DMatrix<f64>) {
    let n = m.nrows();
    for i in 0..n {
        for j in (i + 1)..n {
            let v = 0.5 * (m[(i, j)] + m[(j, i)]);
            m[(i, j)] = v;
            m[(j, i)] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_dare_matches_closed_form() {
        // k = q + a^2 k - a^2 b^2 k^2 / (b^2 k + r), a = 2, b = 1, q = r = 1:
        // k^2 - 4k - 1 = 0 -> k = 2 + sqrt(5).
        let one = DMatrix::from_element(1, 1, 1.0);
        let a = DMatrix::from_element(1, 1, 2.0);
        let sol = solve_dare(&a, &one, &one, &one).unwrap();
        let k = 2.0 + 5.0_f64.sqrt();
        assert!((sol.k[(0, 0)] - k).abs() < 1e-12);
        assert!((sol.l[(0, 0)] + 2.0 * k / (k + 1.0)).abs() < 1e-12);
        assert!(sol.closed_loop_rho < 1.0);
    }

    #[test]
    fn unstabilizable_pair_is_an_error() {
        // Second state unstable (1.5) and untouched by the input.
        let a = DMatrix::from_row_slice(2, 2, &[0.5, 0.0, 0.0, 1.5]);
        let b = DMatrix::from_row_slice(2, 1, &[1.0, 0.0]);
        let q = DMatrix::identity(2, 2);
        let r = DMatrix::identity(1, 1);
        let err = solve_dare(&a, &b, &q, &r).unwrap_err();
        assert!(
            matches!(err, DareError::Breakdown { .. } | DareError::NoConvergence { .. } | DareError::NotStabilizing { .. }),
            "{err:?}"
        );
    }

    #[test]
    fn uncontrollable_unit_circle_mode_is_an_error() {
        let a = DMatrix::from_row_slice(2, 2, &[0.5, 0.0, 0.0, -1.0]);
        let b = DMatrix::from_row_slice(2, 1, &[1.0, 0.0]);
        let q = DMatrix::identity(2, 2);
        let r = DMatrix::identity(1, 1);
        assert!(solve_dare(&a, &b, &q, &r).is_err());
    }

    #[test]
    fn non_finite_input_is_an_error() {
        let a = DMatrix::from_element(1, 1, f64::NAN);
        let one = DMatrix::from_element(1, 1, 1.0);
        assert_eq!(solve_dare(&a, &one, &one, &one).unwrap_err(), DareError::NonFiniteInput);
    }
}
