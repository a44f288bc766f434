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
        self.fit_with_prior(0.0, &self.q_cost, &self.r_cost)
    }

    /// The fit a recovery or anchored gain is the LQR gain of: the pooled
    /// fit under the prior of [`Self::prior_weight`] (two-stage: the
    /// plain fit). Only what the learner applies on the way uses the
    /// prior; the committed gain rests on the data alone, and data that
    /// cannot identify theta still fails the commit.
    ///
    /// Its gain is the LQR gain under [`Self::safety_cost`]: the plant's
    /// limits set how hard a recovery or an anchor pushes, not the learned
    /// gain's cost. (The anchors under the learned gain's cost instead,
    /// 80 cart-pole seeds: 75 up against 79.)
    pub fn recovery_fit(&self) -> Result<(DMatrix<f64>, DareSolution), AlgorithmError> {
        let (q, r) = self.safety_cost();
        self.fit_with_prior(self.prior_weight(), &q, &r)
    }

    /// The LQR cost of the gains applied on the way (recoveries and
    /// anchored episodes): the learned gain's `(Q, R)`
    /// with Bryson's rule where the plant has limits, `Q_jj >= 1 / s_j^2`
    /// for a state limit `s_j` and `R_ii = 1 / u_i^2` for an input limit
    /// `u_i`. A recovery then spends the input the plant allows on the
    /// coordinates that have a limit to keep (a cart-pole's angle, 0.2
    /// rad: weight 25 against the default 1; its force, 3 N: 1/9), instead
    /// of the gentle default cost under which the pole went on to
    /// 0.15-0.19 rad before it was caught. Without limits: the learned
    /// gain's cost.
    pub(super) fn safety_cost(&self) -> (DMatrix<f64>, DMatrix<f64>) {
        let (mut q, mut r) = (self.q_cost.clone(), self.r_cost.clone());
        for (j, s) in self.limits.state.iter().enumerate().take(self.p) {
            if *s > 0.0 {
                q[(j, j)] = q[(j, j)].max(1.0 / (s * s));
            }
        }
        for (i, u) in self.limits.input.iter().enumerate().take(self.r) {
            if *u > 0.0 {
                r[(i, i)] = 1.0 / (u * u);
            }
        }
        (q, r)
    }

    fn fit_with_prior(
        &self,
        lambda: f64,
        q_cost: &DMatrix<f64>,
        r_cost: &DMatrix<f64>,
    ) -> Result<(DMatrix<f64>, DareSolution), AlgorithmError> {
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
        let sol = lqr_from_theta(&theta, q_cost, r_cost).map_err(AlgorithmError::LearnedGain)?;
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
