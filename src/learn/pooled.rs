//! The fits: theta_hat by the strategy's estimator (pooled or two-stage)
//! and its LQR gain, and the estimated closed-loop spectral radius.

use nalgebra::DMatrix;

use super::*;
use crate::algorithm::{AlgorithmError, min_episodes};
use crate::math::dare::{DareSolution, lqr_from_theta};
use crate::math::spectral_radius;

impl BoundedLearner {
    /// theta_hat by the strategy's estimator, and its LQR solution: the
    /// data's own estimate, for the commit and its confidence.
    pub fn fit(&self) -> Result<(DMatrix<f64>, DareSolution), AlgorithmError> {
        self.fit_with_prior(0.0)
    }

    /// The fit a recovery or anchored gain is the LQR gain of: the pooled
    /// fit under the prior of [`Self::prior_weight`] (two-stage: the
    /// plain fit). Only what the learner applies on the way uses the
    /// prior; the committed gain rests on the data alone, and data that
    /// cannot identify theta still fails the commit.
    pub fn recovery_fit(&self) -> Result<(DMatrix<f64>, DareSolution), AlgorithmError> {
        self.fit_with_prior(self.prior_weight())
    }

    fn fit_with_prior(&self, lambda: f64) -> Result<(DMatrix<f64>, DareSolution), AlgorithmError> {
        let (p, r) = (self.p, self.r);
        let theta = match self.strategy.estimator {
            Estimator::Pooled => self.pooled.solve_with_prior(lambda).map_err(|source| {
                AlgorithmError::EpisodeFit {
                    episode: 0,
                    used: self.pooled.rows(),
                    dropped: self.counts.dropped_nonfinite,
                    source,
                }
            })?,
            Estimator::TwoStage => {
                let mut gains = Vec::new();
                let mut loops = Vec::new();
                let mut first_error = None;
                for (i, g) in self.gains.iter().enumerate() {
                    if matches!(g.kind, GainKind::Learned | GainKind::Safe) {
                        continue;
                    }
                    match g.fit.solve() {
                        Ok(d) => {
                            gains.push(&g.gain);
                            loops.push(d);
                        }
                        Err(source) => {
                            first_error.get_or_insert(AlgorithmError::EpisodeFit {
                                episode: i,
                                used: g.fit.rows(),
                                dropped: 0,
                                source,
                            });
                        }
                    }
                }
                if loops.len() < min_episodes(p, r) {
                    return Err(first_error.unwrap_or(AlgorithmError::JointRankDeficient {
                        rank: 0,
                        needed: p + r,
                    }));
                }
                crate::algorithm::joint_theta(&gains, &loops, p, r)?
            }
        };
        if !theta.iter().all(|v| v.is_finite()) {
            return Err(AlgorithmError::JointRankDeficient {
                rank: 0,
                needed: p + r,
            });
        }
        let sol = lqr_from_theta(&theta, &self.q_cost, &self.r_cost)
            .map_err(AlgorithmError::LearnedGain)?;
        Ok((theta, sol))
    }

    /// The pooled fit's prior weight `lambda = noise_floor^2`: each entry
    /// of theta ~ N(0, 1) a priori, in the plant's units (the paper's
    /// sigma = 1 scale of a random theta). A handful of rows from a plant
    /// near its limits (a cart-pole's first episode, 6-10 rows for 5
    /// unknowns per row) would otherwise be fitted to their noise, and
    /// the LQR gain of such a fit pushes the wrong way; within a few
    /// dozen rows the prior is gone against the data.
    pub(super) fn prior_weight(&self) -> f64 {
        self.cfg.noise_floor * self.cfg.noise_floor
    }

    pub(super) fn estimated_rho(&self, theta: &DMatrix<f64>, l: &DMatrix<f64>) -> f64 {
        let (p, r) = (self.p, self.r);
        spectral_radius(&(theta.columns(0, p) + theta.columns(p, r) * l)).unwrap_or(f64::INFINITY)
    }
}
