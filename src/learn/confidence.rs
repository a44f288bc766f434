//! The confident commit: draws of theta from the fit's error
//! distribution, the quantile of the closed loop's spectral radius.

use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::*;
use crate::math::splitmix64 as splitmix;

impl BoundedLearner {
    /// The `quantile` of rho(A_s + B_s L) over draws theta_s from the
    /// pooled fit's error distribution (deterministic: its own generator).
    pub fn confidence_rho(&mut self, theta: &DMatrix<f64>, l: &DMatrix<f64>) -> Option<f64> {
        let mut rng = self.confidence_rng();
        let q = rho_quantile(
            &self.pooled,
            self.p + self.r,
            &self.strategy,
            &mut rng,
            theta,
            |th| self.estimated_rho(th, l),
        )?;
        self.last_confidence = Some(q);
        Some(q)
    }

    /// The generator of the next confidence check (counted): the same
    /// draws for the same check, run after run.
    pub(super) fn confidence_rng(&mut self) -> ChaCha8Rng {
        self.counts.confidence_checks += 1;
        ChaCha8Rng::seed_from_u64(splitmix(
            self.seed ^ 0xc0f1_de00_0000_0000 ^ splitmix(self.counts.confidence_checks as u64),
        ))
    }

    pub(super) fn try_confident(&mut self, t: u64) -> Option<Decision> {
        // Enough rows for the error estimate to mean something.
        if self.pooled.rows() < 3 * (self.p + self.r) {
            return None;
        }
        let (theta, sol) = self.fit().ok()?;
        let q = self.confidence_rho(&theta, &sol.l)?;
        self.confident(q, &theta, &sol.l)
            .then(|| self.commit_with(t, theta, sol, Some(q)))
    }

    /// The margin the quantile must be below: the strategy's, or for a
    /// plant whose learned closed loop is itself slow (estimated rho above
    /// it: a slow mode the cost does not speed up, as a cart-pole's cart),
    /// three quarters of the way from the estimate to 1: the fit's
    /// uncertainty may use at most that much of the distance to
    /// instability, a quarter of it stays as margin.
    pub fn confidence_margin(&self, estimated_rho: f64) -> f64 {
        if estimated_rho.is_finite() && estimated_rho < 1.0 {
            self.strategy
                .margin
                .max(estimated_rho + 0.75 * (1.0 - estimated_rho))
        } else {
            self.strategy.margin
        }
    }

    /// The quantile `q` of the sampled rho is confident for gain `l` of
    /// the fit `theta`.
    pub(super) fn confident(&self, q: f64, theta: &DMatrix<f64>, l: &DMatrix<f64>) -> bool {
        q < self.confidence_margin(self.estimated_rho(theta, l))
    }
}

/// The strategy's `quantile` of `rho_of(theta + E_s)` over its `samples`
/// draws `E_s` from the error distribution of the fit `ls` (`unknowns`
/// per row). Each output's noise variance is itself estimated from `dof`
/// residuals: each draw scales that output's error by sqrt(dof /
/// chi2_dof), the posterior of its sigma^2 under a flat prior (Student-t
/// tails for few rows). The full fit's confidence and the subspace
/// learner's reduced one both use it.
pub(super) fn rho_quantile(
    ls: &OnlineLs,
    unknowns: usize,
    strategy: &Strategy,
    rng: &mut ChaCha8Rng,
    theta: &DMatrix<f64>,
    rho_of: impl Fn(&DMatrix<f64>) -> f64,
) -> Option<f64> {
    let dof = ls.rows().saturating_sub(unknowns).max(1);
    let chi2 = rand_distr::ChiSquared::new(dof as f64).ok()?;
    let mut rhos = Vec::with_capacity(strategy.samples);
    for _ in 0..strategy.samples {
        let mut normal = || -> f64 { StandardNormal.sample(rng) };
        let mut e = ls.error_draw(&mut normal)?;
        for mut row in e.row_iter_mut() {
            let c: f64 = chi2.sample(rng);
            row *= (dof as f64 / c.max(f64::MIN_POSITIVE)).sqrt();
        }
        rhos.push(rho_of(&(theta + e)));
    }
    rhos.sort_by(f64::total_cmp);
    let idx = ((strategy.quantile * rhos.len() as f64).ceil() as usize).clamp(1, rhos.len()) - 1;
    Some(rhos[idx])
}
