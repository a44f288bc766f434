//! Online least squares `min_D sum_t ||y_t - D x_t||^2` by Givens QR
//! updates: each row costs O(n (n + m)) flops and the normal equations are
//! never formed, so the conditioning is that of the data, not its square.
//!
//! Rows may be given with a power-of-two scale (`row = 2^exp [x, y]`, see
//! [`super::scaled`]). All rows are kept at one common scale `2^scale_exp`;
//! when a larger row arrives the accumulated factor is rescaled exactly by a
//! power of two. Unweighted least squares is invariant under a common scale,
//! so the estimate is the plain one, whatever the magnitude of the data.

use nalgebra::DMatrix;

use super::scaled::scale_pow2;

/// Why a least-squares solve failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LsError {
    #[error(
        "only {rows} usable rows for {unknowns} unknowns per output; collect more samples (a longer episode) before fitting"
    )]
    TooFewRows { rows: usize, unknowns: usize },
    #[error(
        "the regressors do not span all {unknowns} directions (condition number {condition:.3e}); the data cannot identify the matrix: excite the system more (more noise or a longer episode)"
    )]
    RankDeficient { unknowns: usize, condition: f64 },
    #[error("row has {got} entries, expected {expected}")]
    Dimension { expected: usize, got: usize },
    #[error("row holds a non-finite number; it was not added")]
    NonFinite,
}

/// An online QR factorisation of `[X | Y]`: `R` (n x n upper triangular) and
/// `Z = Q' Y` (n x m), both row-major, plus the residual sum of squares,
/// in all and per output.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct OnlineLs {
    n: usize,
    m: usize,
    r: Vec<f64>,
    z: Vec<f64>,
    rss: f64,
    /// Per output (empty in a checkpoint written before it was kept:
    /// then every output takes the pooled figure).
    #[serde(default)]
    rss_out: Vec<f64>,
    scale_exp: i32,
    rows: usize,
    work: Vec<f64>,
}

/// Singular values below this fraction of the largest (times the number of
/// unknowns) make the fit rank deficient: the usual numerical-rank cut.
const RANK_TOL: f64 = 8.0 * f64::EPSILON;

impl OnlineLs {
    /// For `n` regressors and `m` outputs.
    pub fn new(n: usize, m: usize) -> Self {
        OnlineLs {
            n,
            m,
            r: vec![0.0; n * n],
            z: vec![0.0; n * m],
            rss: 0.0,
            rss_out: vec![0.0; m],
            scale_exp: i32::MIN,
            rows: 0,
            work: vec![0.0; n + m],
        }
    }

    /// Number of rows added.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Adds the row `2^exp [x, y]` (regressor `x`, target `y`).
    // Givens rotations update R, Z and the work row in place, index by index.
    #[allow(clippy::needless_range_loop)]
    pub fn add_row(&mut self, x: &[f64], y: &[f64], exp: i32) -> Result<(), LsError> {
        let (n, m) = (self.n, self.m);
        if x.len() != n {
            return Err(LsError::Dimension {
                expected: n,
                got: x.len(),
            });
        }
        if y.len() != m {
            return Err(LsError::Dimension {
                expected: m,
                got: y.len(),
            });
        }
        if !x.iter().chain(y).all(|v| v.is_finite()) {
            return Err(LsError::NonFinite);
        }
        if exp > self.scale_exp {
            if self.rows > 0 {
                let shift = self.scale_exp - exp;
                for v in self.r.iter_mut().chain(self.z.iter_mut()) {
                    *v = scale_pow2(*v, shift);
                }
                self.rss = scale_pow2(self.rss, 2 * shift);
                for v in self.rss_out.iter_mut() {
                    *v = scale_pow2(*v, 2 * shift);
                }
            }
            self.scale_exp = exp;
        }
        let row_shift = exp - self.scale_exp;
        let w = &mut self.work;
        for (dst, src) in w.iter_mut().zip(x.iter().chain(y)) {
            *dst = scale_pow2(*src, row_shift);
        }
        let width = n + m;
        for i in 0..n {
            let b = w[i];
            if b == 0.0 {
                continue;
            }
            let a = self.r[i * n + i];
            let h = a.hypot(b);
            let (c, s) = (a / h, b / h);
            self.r[i * n + i] = h;
            w[i] = 0.0;
            for j in (i + 1)..n {
                let rij = self.r[i * n + j];
                let xj = w[j];
                self.r[i * n + j] = c * rij + s * xj;
                w[j] = c * xj - s * rij;
            }
            for j in 0..m {
                let zij = self.z[i * m + j];
                let yj = w[n + j];
                self.z[i * m + j] = c * zij + s * yj;
                w[n + j] = c * yj - s * zij;
            }
        }
        self.rss += w[n..width].iter().map(|v| v * v).sum::<f64>();
        for (acc, v) in self.rss_out.iter_mut().zip(&w[n..width]) {
            *acc += v * v;
        }
        self.rows += 1;
        Ok(())
    }

    /// The least-squares estimate `D` (m x n) with `y ~ D x`.
    pub fn solve(&self) -> Result<DMatrix<f64>, LsError> {
        let (n, m) = (self.n, self.m);
        if self.rows < n {
            return Err(LsError::TooFewRows {
                rows: self.rows,
                unknowns: n,
            });
        }
        let r = DMatrix::from_row_slice(n, n, &self.r);
        let sv = super::singular_values(&r).ok_or(LsError::NonFinite)?;
        let (smax, smin) = (sv[0], sv[n - 1]);
        if smin.is_nan() || smin <= smax * RANK_TOL * n as f64 {
            return Err(LsError::RankDeficient {
                unknowns: n,
                condition: if smin > 0.0 {
                    smax / smin
                } else {
                    f64::INFINITY
                },
            });
        }
        // Back substitution R W = Z, W = D' (n x m).
        let mut wmat = DMatrix::zeros(n, m);
        for col in 0..m {
            for i in (0..n).rev() {
                let mut s = self.z[i * m + col];
                for j in (i + 1)..n {
                    s -= self.r[i * n + j] * wmat[(j, col)];
                }
                wmat[(i, col)] = s / self.r[i * n + i];
            }
        }
        Ok(wmat.transpose())
    }

    /// The estimate under a Gaussian prior `D_ij ~ N(0, s^2 / lambda)`
    /// (`s^2` the noise variance): ridge regression, `min ||Y - D X||^2 +
    /// lambda ||D||^2`, solved as the least squares of the rows plus `n`
    /// prior rows `sqrt(lambda) e_j` with target 0 (on a copy; the
    /// normal equations are still never formed). With few rows, or
    /// directions the data did not excite, the prior keeps the estimate
    /// finite and small there instead of fitting the noise; with many
    /// rows it vanishes against the data. `lambda = 0` is [`Self::solve`].
    pub fn solve_with_prior(&self, lambda: f64) -> Result<DMatrix<f64>, LsError> {
        if !(lambda.is_finite() && lambda > 0.0) {
            return self.solve();
        }
        let mut with_prior = self.clone();
        let (x, y) = (vec![0.0; self.n], vec![0.0; self.m]);
        let w = lambda.sqrt();
        for j in 0..self.n {
            let mut e = x.clone();
            e[j] = w;
            with_prior.add_row(&e, &y, 0)?;
        }
        with_prior.solve()
    }

    /// One draw of the estimate's error, `E` (m x n) with rows
    /// `s_j R^-1 g_j`, `g_j ~ N(0, I)` from `normal`, `s_j^2 = rss_j /
    /// (rows - n)` the residual variance of output `j`: the sampling
    /// distribution of the least-squares estimate under Gaussian noise
    /// independent across outputs (`cov(row_j) = s_j^2 (X'X)^-1`, with
    /// `X'X = R'R`). Each output has its own level: a plant's kinematic
    /// rows (a position that integrates its velocity) are near exact
    /// while its force rows are noisy, and one pooled level would draw
    /// errors in the exact rows as large as in the noisy ones. The power-of-two scale of the rows cancels, so this
    /// is exact whatever the magnitude of the data. `None` without degrees
    /// of freedom or with a singular `R`.
    // Back substitution, index by index.
    #[allow(clippy::needless_range_loop)]
    pub fn error_draw(&self, normal: &mut dyn FnMut() -> f64) -> Option<DMatrix<f64>> {
        let (n, m) = (self.n, self.m);
        if self.rows <= n {
            return None;
        }
        let dof = (self.rows - n) as f64;
        let pooled = self.rss / (m as f64 * dof);
        let s: Vec<f64> = (0..m)
            .map(|j| self.rss_out.get(j).map_or(pooled, |v| v / dof).sqrt())
            .collect();
        if !s.iter().all(|v| v.is_finite()) || (0..n).any(|i| self.r[i * n + i] == 0.0) {
            return None;
        }
        let mut e = DMatrix::zeros(m, n);
        let mut w = vec![0.0; n];
        for j in 0..m {
            let g: Vec<f64> = (0..n).map(|_| normal()).collect();
            for i in (0..n).rev() {
                let mut acc = g[i];
                for c in (i + 1)..n {
                    acc -= self.r[i * n + c] * w[c];
                }
                w[i] = acc / self.r[i * n + i];
            }
            for i in 0..n {
                e[(j, i)] = s[j] * w[i];
            }
        }
        e.iter().all(|v| v.is_finite()).then_some(e)
    }

    /// Checks a factorisation read back from a checkpoint: `n` regressors,
    /// `m` outputs, buffers of matching lengths, a scale exponent in range.
    /// Finiteness is [`OnlineLs::is_finite`].
    pub fn check_shape(&self, n: usize, m: usize) -> Result<(), String> {
        if (self.n, self.m) != (n, m) {
            return Err(format!(
                "a fit for {} regressors and {} outputs, expected {n} and {m}",
                self.n, self.m
            ));
        }
        if self.r.len() != n * n || self.z.len() != n * m || self.work.len() != n + m {
            return Err(format!(
                "buffers of {}, {} and {} numbers, expected {}, {} and {}",
                self.r.len(),
                self.z.len(),
                self.work.len(),
                n * n,
                n * m,
                n + m
            ));
        }
        // Exponent arithmetic stays far from i32 overflow.
        if self.rows > 0 && self.scale_exp.unsigned_abs() > 1 << 24 {
            return Err(format!("scale exponent {} out of range", self.scale_exp));
        }
        if self.rss < 0.0 || self.rss_out.iter().any(|v| *v < 0.0) {
            return Err(format!("negative residual sum of squares {}", self.rss));
        }
        if !(self.rss_out.is_empty() || self.rss_out.len() == m) {
            return Err(format!(
                "{} per-output residual sums, expected {m}",
                self.rss_out.len()
            ));
        }
        Ok(())
    }

    /// Every stored number is finite.
    pub fn is_finite(&self) -> bool {
        self.r
            .iter()
            .chain(&self.z)
            .chain(&self.work)
            .chain(std::iter::once(&self.rss))
            .chain(&self.rss_out)
            .all(|v| v.is_finite())
    }

    /// Residual sum of squares of each output, in the units of the data
    /// (`None` when one does not fit in f64, or the factorisation predates
    /// the per-output sums).
    pub fn residual_ss_per_output(&self) -> Option<Vec<f64>> {
        if self.rss_out.len() != self.m {
            return None;
        }
        let v: Vec<f64> = self
            .rss_out
            .iter()
            .map(|v| {
                if self.rows == 0 {
                    0.0
                } else {
                    scale_pow2(*v, 2 * self.scale_exp)
                }
            })
            .collect();
        v.iter().all(|x| x.is_finite()).then_some(v)
    }

    /// Residual variance per output, `rss / (m (rows - n))`, in the units of
    /// the data (`None` when it does not fit in f64 or there are no
    /// degrees of freedom).
    pub fn residual_variance(&self) -> Option<f64> {
        if self.rows <= self.n {
            return None;
        }
        let v = scale_pow2(self.rss, 2 * self.scale_exp) / (self.m * (self.rows - self.n)) as f64;
        v.is_finite().then_some(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_prior_shrinks_an_unexcited_direction_and_fades_with_data() {
        // y = 2 x0 + 3 x1, but only x0 excited: plain least squares is
        // rank deficient, the prior fits x0 and leaves x1's coefficient 0.
        let mut ls = OnlineLs::new(2, 1);
        for i in 0..5 {
            let x0 = 1.0 + i as f64;
            ls.add_row(&[x0, 0.0], &[2.0 * x0], 0).unwrap();
        }
        assert!(ls.solve().is_err());
        let d = ls.solve_with_prior(1.0).unwrap();
        assert!((d[(0, 0)] - 2.0).abs() < 0.05 && d[(0, 1)] == 0.0, "{d}");
        // Excited in both, with many rows: the prior no longer matters.
        for i in 0..200 {
            let (x0, x1) = ((i as f64).sin(), (i as f64 * 0.7).cos());
            ls.add_row(&[x0, x1], &[2.0 * x0 + 3.0 * x1], 0).unwrap();
        }
        let d = ls.solve_with_prior(1.0).unwrap();
        assert!(
            (d[(0, 0)] - 2.0).abs() < 0.05 && (d[(0, 1)] - 3.0).abs() < 0.05,
            "{d}"
        );
        assert_eq!(ls.solve_with_prior(0.0).unwrap(), ls.solve().unwrap());
    }

    #[test]
    fn exact_data_is_recovered() {
        let d = DMatrix::from_row_slice(2, 3, &[1.0, 2.0, -1.0, 0.5, 0.0, 3.0]);
        let mut ls = OnlineLs::new(3, 2);
        let xs = [
            [1.0, 0.0, 2.0],
            [0.0, 1.0, 1.0],
            [3.0, -1.0, 0.0],
            [1.0, 1.0, 1.0],
        ];
        for x in xs {
            let y = &d * nalgebra::DVector::from_row_slice(&x);
            ls.add_row(&x, y.as_slice(), 0).unwrap();
        }
        let est = ls.solve().unwrap();
        assert!((est - d).amax() < 1e-12);
    }

    #[test]
    fn common_scale_does_not_change_the_estimate() {
        // The same rows at scale 2^0 and with huge exponents give one answer.
        let rows = [
            ([1.0, 2.0], [3.0]),
            ([2.0, -1.0], [0.5]),
            ([0.3, 0.7], [1.1]),
        ];
        let mut plain = OnlineLs::new(2, 1);
        let mut scaled = OnlineLs::new(2, 1);
        for (i, (x, y)) in rows.iter().enumerate() {
            plain.add_row(x, y, 0).unwrap();
            // Rows at 2^(2000 + i): far beyond f64's range as plain numbers;
            // scale the mantissa back so the true rows differ by 2^i only.
            let xs: Vec<f64> = x.iter().map(|v| v / f64::powi(2.0, i as i32)).collect();
            let ys: Vec<f64> = y.iter().map(|v| v / f64::powi(2.0, i as i32)).collect();
            scaled.add_row(&xs, &ys, 2000 + i as i32).unwrap();
        }
        let a = plain.solve().unwrap();
        let b = scaled.solve().unwrap();
        assert!((a - b).amax() < 1e-12);
    }

    #[test]
    fn rank_deficiency_is_reported() {
        let mut ls = OnlineLs::new(2, 1);
        for t in 0..5 {
            let x = [t as f64, 2.0 * t as f64];
            ls.add_row(&x, &[1.0], 0).unwrap();
        }
        assert!(matches!(ls.solve(), Err(LsError::RankDeficient { .. })));
        let mut few = OnlineLs::new(3, 1);
        few.add_row(&[1.0, 0.0, 0.0], &[1.0], 0).unwrap();
        assert!(matches!(
            few.solve(),
            Err(LsError::TooFewRows { rows: 1, .. })
        ));
    }

    #[test]
    fn non_finite_rows_are_refused() {
        let mut ls = OnlineLs::new(1, 1);
        assert_eq!(ls.add_row(&[f64::NAN], &[1.0], 0), Err(LsError::NonFinite));
        assert_eq!(ls.rows(), 0);
    }

    #[test]
    fn error_draws_match_the_least_squares_covariance() {
        // y = 2 x1 - x2 + noise(0.5): the spread of the draws of the
        // coefficient of x1 matches s^2 [(X'X)^-1]_11.
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut ls = OnlineLs::new(2, 1);
        let mut xtx = DMatrix::<f64>::zeros(2, 2);
        for _ in 0..400 {
            let x1: f64 = StandardNormal.sample(&mut rng);
            let x2: f64 = StandardNormal.sample(&mut rng);
            let w: f64 = StandardNormal.sample(&mut rng);
            ls.add_row(&[x1, x2], &[2.0 * x1 - x2 + 0.5 * w], 3)
                .unwrap();
            let v = nalgebra::DVector::from_vec(vec![x1, x2]);
            xtx += &v * v.transpose();
        }
        let inv = xtx.try_inverse().unwrap();
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let draws: Vec<f64> = (0..4000)
            .map(|_| ls.error_draw(&mut normal).unwrap()[(0, 0)])
            .collect();
        let var = draws.iter().map(|d| d * d).sum::<f64>() / draws.len() as f64;
        let expected = 0.25 * inv[(0, 0)];
        assert!(
            (var / expected - 1.0).abs() < 0.15,
            "draw variance {var:.3e}, expected {expected:.3e}"
        );
        assert!(OnlineLs::new(2, 1).error_draw(&mut normal).is_none());
    }
}
