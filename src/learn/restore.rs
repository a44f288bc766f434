//! The checks a learner read back from a checkpoint must pass.

use super::*;
use crate::algorithm::{LearnerConfig, MAX_REDRAWS, RestoreError};
use crate::math::lstsq::OnlineLs;

impl BoundedLearner {
    /// Checks a learner read back from a checkpoint: it was made for this
    /// run (configuration, strategy, the plant's dimensions), every stored
    /// number is finite, and every count and index is in range, so that
    /// resuming it can neither panic nor compute with garbage.
    pub fn check_restored(
        &self,
        cfg: &LearnerConfig,
        strategy: &Strategy,
        p: usize,
        r: usize,
    ) -> Result<(), RestoreError> {
        use RestoreError::Inconsistent;
        self.cfg.check_restored(cfg)?;
        let c = &self.cfg;
        if &self.strategy != strategy {
            return Err(Inconsistent(format!(
                "the learner runs {} (peak bound {}); this run has {} (peak bound {})",
                self.strategy.label(),
                self.strategy.peak_bound,
                strategy.label(),
                strategy.peak_bound
            )));
        }
        if (self.p, self.r) != (p, r) || p == 0 || r == 0 {
            return Err(Inconsistent(format!(
                "the learner has p = {}, r = {}; the plant has p = {p}, r = {r}",
                self.p, self.r
            )));
        }
        // A run of 2 T steps issues at most one gain per step, plus the first.
        let max_gains = 2 * c.horizon + 2;
        let explorations = self.check_gains(p, r, max_gains)?;
        self.check_phase(explorations)?;
        self.check_counts(max_gains)?;
        self.sub
            .check(p, r)
            .map_err(|e| Inconsistent(format!("learner.sub: {e}")))?;
        if let Some(ls) = &self.excite {
            ls.check_shape(p, r)
                .map_err(|e| Inconsistent(format!("learner.excite: {e}")))?;
            if !ls.is_finite() {
                return Err(RestoreError::NonFinite("learner.excite".into()));
            }
        }
        self.check_commitment(p, r)
    }

    /// The costs, the pooled fit and every issued gain: shapes, finite
    /// numbers, kinds in order; the number of exploration episodes.
    fn check_gains(&self, p: usize, r: usize, max_gains: usize) -> Result<usize, RestoreError> {
        use RestoreError::{Inconsistent, NonFinite};
        let c = &self.cfg;
        let shape = crate::algorithm::check_restored_matrix;
        let ls = |what: &str, f: &OnlineLs, n: usize| {
            f.check_shape(n, p)
                .map_err(|e| Inconsistent(format!("{what}: {e}")))?;
            if f.is_finite() {
                Ok(())
            } else {
                Err(NonFinite(what.to_string()))
            }
        };
        shape("learner.q_cost", &self.q_cost, p, p)?;
        shape("learner.r_cost", &self.r_cost, r, r)?;
        ls("learner.pooled", &self.pooled, p + r)?;
        if self.gains.is_empty() || self.gains.len() > max_gains {
            return Err(Inconsistent(format!(
                "{} gains issued, expected 1 to {max_gains} for T = {}",
                self.gains.len(),
                c.horizon
            )));
        }
        let mut explorations = 0;
        for (i, g) in self.gains.iter().enumerate() {
            shape(&format!("learner.gains[{i}].gain"), &g.gain, r, p)?;
            ls(&format!("learner.gains[{i}].fit"), &g.fit, p)?;
            let final_gain = matches!(g.kind, GainKind::Learned | GainKind::Safe);
            if final_gain != (i + 1 == self.gains.len() && self.is_done()) {
                return Err(Inconsistent(format!(
                    "learner.gains[{i}] is a {:?} gain in phase {}",
                    g.kind,
                    self.phase.name()
                )));
            }
            match (g.kind, g.episode) {
                (GainKind::Exploration, Some(e)) if e == explorations => explorations += 1,
                (GainKind::Exploration, e) => {
                    return Err(Inconsistent(format!(
                        "learner.gains[{i}] is exploration episode {e:?}, expected {explorations}"
                    )));
                }
                (_, None) => {}
                (kind, Some(e)) => {
                    return Err(Inconsistent(format!(
                        "learner.gains[{i}] is a {kind:?} gain with an episode number {e}"
                    )));
                }
            }
        }
        Ok(explorations)
    }

    /// The current gain is the last one, of the kind the phase says.
    fn check_phase(&self, explorations: usize) -> Result<(), RestoreError> {
        use RestoreError::Inconsistent;
        if self.current + 1 != self.gains.len() {
            return Err(Inconsistent(format!(
                "current gain {} of {} issued (the current gain is the last one)",
                self.current,
                self.gains.len()
            )));
        }
        let current = self.gains[self.current].kind;
        let phase_ok = match self.phase {
            Phase::Exploring { episode } => {
                current == GainKind::Exploration && episode + 1 == explorations
            }
            Phase::Recovering => current == GainKind::Recovery,
            Phase::Learned => current == GainKind::Learned && self.commitment.is_some(),
            Phase::FitFailed => current == GainKind::Safe && self.failure.is_some(),
        };
        if !phase_ok {
            return Err(Inconsistent(format!(
                "phase {} with a current {current:?} gain",
                self.phase.name()
            )));
        }
        Ok(())
    }

    /// The budget, the rows and the counts are in range.
    fn check_counts(&self, max_gains: usize) -> Result<(), RestoreError> {
        use RestoreError::{Inconsistent, NonFinite};
        let c = &self.cfg;
        let horizon = c.horizon as u64;
        if self.deadline != horizon && self.deadline != 2 * horizon {
            return Err(Inconsistent(format!(
                "deadline {} for T = {horizon} (T or 2 T)",
                self.deadline
            )));
        }
        if self.seg_rows > max_gains || self.pooled.rows() > max_gains {
            return Err(Inconsistent(format!(
                "{} rows under the current gain and {} in all, more than a run of 2 T = {} steps has",
                self.seg_rows,
                self.pooled.rows(),
                2 * horizon
            )));
        }
        if self.rec_min_log2.is_nan() || self.rec_min_log2 == f64::NEG_INFINITY {
            return Err(NonFinite("learner.rec_min_log2".into()));
        }
        if self.last_confidence.is_some_and(|v| v.is_nan()) {
            return Err(NonFinite("learner.last_confidence".into()));
        }
        let n = &self.counts;
        if [
            n.episodes,
            n.recoveries,
            n.refits,
            n.extensions,
            n.confidence_checks,
        ]
        .iter()
        .any(|v| *v > max_gains)
            || n.redraws > max_gains * MAX_REDRAWS
            || n.slow_draws > max_gains * MAX_SLOW_DRAWS
        {
            return Err(Inconsistent(format!(
                "counts out of range for T = {horizon}: {n:?}"
            )));
        }
        Ok(())
    }

    /// The commitment, if any: shapes, the current gain, finite numbers.
    fn check_commitment(&self, p: usize, r: usize) -> Result<(), RestoreError> {
        use RestoreError::{Inconsistent, NonFinite};
        let shape = crate::algorithm::check_restored_matrix;
        if let Some(cm) = &self.commitment {
            shape("learner.commitment.theta_hat", &cm.theta_hat, p, p + r)?;
            shape("learner.commitment.lqr.k", &cm.lqr.k, p, p)?;
            shape("learner.commitment.lqr.l", &cm.lqr.l, r, p)?;
            if cm.lqr.l != self.gains[self.current].gain {
                return Err(Inconsistent(
                    "the committed gain is not the current gain".into(),
                ));
            }
            if cm.estimated_rho.is_nan() || cm.confidence_rho.is_some_and(|v| v.is_nan()) {
                return Err(NonFinite("learner.commitment".into()));
            }
        }
        Ok(())
    }
}
