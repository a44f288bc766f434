//! The strategy: how a learner explores, estimates and commits, with its
//! parameters, parsed and validated.

use serde::{Deserialize, Serialize};

use crate::algorithm::AlgorithmError;

/// How the learner explores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Exploration {
    /// The paper's k equal episodes of `floor(T / k)` steps, whatever the state does.
    Paper,
    /// Episodes end at a peak bound; recovery phases in between.
    Bounded,
    /// Learns only the unstable subspace: the free response under zero
    /// gain (plus a dither) shows the growing directions, the reduced
    /// model on them is fitted and stabilized (see `learn` module docs).
    Subspace,
}

/// How theta is estimated from the exploration data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Estimator {
    /// The paper's: `D_i` per episode, then `theta [I; L_i] = D_i` jointly.
    TwoStage,
    /// Least squares of `x(t+1)` on `[x(t); u(t)]` over every kept row.
    Pooled,
}

/// When the learner commits to the learned gain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Commit {
    /// After the k episodes (or at the budget T).
    Schedule,
    /// Once the fit is confident the learned gain stabilizes (or at T).
    Confidence,
}

macro_rules! names {
    ($t:ty, $what:literal, $( $v:ident = $s:literal ),+) => {
        impl $t {
            pub fn name(self) -> &'static str {
                match self { $( <$t>::$v => $s ),+ }
            }
        }
        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
        impl std::str::FromStr for $t {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                match s.trim().to_ascii_lowercase().as_str() {
                    $( $s => Ok(<$t>::$v), )+
                    other => Err(format!(
                        concat!("unknown ", $what, " `{}`; use {}"),
                        other,
                        [$( concat!("`", $s, "`") ),+].join(" or ")
                    )),
                }
            }
        }
    };
}
names!(
    Exploration,
    "exploration",
    Paper = "paper",
    Bounded = "bounded",
    Subspace = "subspace"
);
names!(
    Estimator,
    "estimator",
    TwoStage = "two-stage",
    Pooled = "pooled"
);
names!(
    Commit,
    "commit rule",
    Schedule = "schedule",
    Confidence = "confidence"
);

/// Default peak bound P, relative to the noise level.
pub const DEFAULT_PEAK_BOUND: f64 = 1e3;

/// Exploration, estimator and commit rule, with their parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Strategy {
    pub exploration: Exploration,
    pub estimator: Estimator,
    pub commit: Commit,
    /// Bounded: an episode ends once `||x|| > peak_bound * noise_floor`.
    pub peak_bound: f64,
    /// Confidence: commit when this quantile of `rho(A_s + B_s L_hat)` ...
    pub quantile: f64,
    /// ... is below this margin ...
    pub margin: f64,
    /// ... over this many draws `theta_s`.
    pub samples: usize,
}

impl Default for Strategy {
    fn default() -> Self {
        Strategy::paper()
    }
}

impl Strategy {
    /// The paper's SF/SP: fixed schedule, two-stage fit.
    pub fn paper() -> Self {
        Strategy {
            exploration: Exploration::Paper,
            estimator: Estimator::TwoStage,
            commit: Commit::Schedule,
            peak_bound: DEFAULT_PEAK_BOUND,
            quantile: 0.99,
            margin: 0.95,
            samples: 200,
        }
    }

    /// The learner for real hardware: bounded exploration, pooled fit,
    /// confident commit (the live loop's default).
    pub fn safe() -> Self {
        Strategy {
            exploration: Exploration::Bounded,
            estimator: Estimator::Pooled,
            commit: Commit::Confidence,
            ..Strategy::paper()
        }
    }

    /// Every valid combination of the lists (with the given peak bound);
    /// an invalid one is reported to `skipped` with the reason and left out.
    pub fn combinations(
        explorations: &[Exploration],
        estimators: &[Estimator],
        commits: &[Commit],
        peak_bound: f64,
        skipped: &mut dyn FnMut(String, String),
    ) -> Vec<Strategy> {
        let mut out = Vec::new();
        for &exploration in explorations {
            for &estimator in estimators {
                for &commit in commits {
                    let s = Strategy {
                        exploration,
                        estimator,
                        commit,
                        peak_bound,
                        ..Strategy::paper()
                    };
                    match s.validate() {
                        Ok(()) => out.push(s),
                        Err(e) => skipped(s.label(), e.to_string()),
                    }
                }
            }
        }
        out
    }

    /// `exploration/estimator/commit`, e.g. `bounded/pooled/confidence`.
    pub fn label(&self) -> String {
        format!("{}/{}/{}", self.exploration, self.estimator, self.commit)
    }

    pub fn is_paper(&self) -> bool {
        self.exploration == Exploration::Paper
            && self.estimator == Estimator::TwoStage
            && self.commit == Commit::Schedule
    }

    /// Checks the combination and the parameters.
    pub fn validate(&self) -> Result<(), AlgorithmError> {
        let bad = |m: String| Err(AlgorithmError::Strategy(m));
        if self.commit == Commit::Confidence && self.exploration == Exploration::Paper {
            return bad(
                "the confidence commit needs bounded exploration (the paper's schedule fixes when to commit); use --exploration bounded or --commit schedule".into(),
            );
        }
        if self.commit == Commit::Confidence && self.estimator == Estimator::TwoStage {
            return bad(
                "the confidence commit samples the pooled fit's error distribution; use --estimator pooled or --commit schedule".into(),
            );
        }
        if self.exploration == Exploration::Subspace && self.estimator == Estimator::TwoStage {
            return bad(
                "subspace exploration fits the reduced model by pooled least squares (there are no per-episode gains to stack); use --estimator pooled".into(),
            );
        }
        if !(self.peak_bound.is_finite() && self.peak_bound > 1.0) {
            return bad(format!(
                "peak bound {} must be a finite number > 1 (it is relative to the noise level; 1e3 is a good start)",
                self.peak_bound
            ));
        }
        if !(self.quantile > 0.0 && self.quantile < 1.0) {
            return bad(format!(
                "confidence quantile {} must be in (0, 1)",
                self.quantile
            ));
        }
        if !(self.margin > 0.0 && self.margin < 1.0) {
            return bad(format!(
                "confidence margin {} must be in (0, 1)",
                self.margin
            ));
        }
        if !(10..=100_000).contains(&self.samples) {
            return bad(format!(
                "{} confidence samples; use 10 to 100000",
                self.samples
            ));
        }
        Ok(())
    }
}
