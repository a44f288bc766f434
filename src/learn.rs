//! Learning without wrecking the plant: bounded exploration with recovery
//! phases, the pooled estimator, the confident commit, and the
//! certainty-equivalence baseline.
//!
//! A [`Strategy`] says how a learner explores (`paper`: the paper's fixed
//! schedule of k equal episodes, [`crate::algorithm::Learner`], unchanged;
//! `bounded`: [`BoundedLearner`]), how it estimates theta (`two-stage`: the
//! paper's per-episode `D_i` then the joint solve; `pooled`: least squares
//! of `x(t+1)` on `[x(t); u(t)]` over every kept row) and when it commits to
//! the learned gain (`schedule`: after k episodes, or at the budget T;
//! `confidence`: once the fit is confident the gain stabilizes).
//!
//! [`BoundedLearner`] is a pure state machine over observed pairs: whoever
//! drives it (the sweep's simulation, the live estimator, `replay`) feeds
//! `(t, x(t), id of the gain applied at t, x(t+1))` and gets back a
//! [`Decision`]: keep the current gain, or apply another one from the next
//! step on. Its [`Phase`] is `Exploring`, `Recovering`, `Learned` or
//! `FitFailed`:
//!
//! * **Exploring** episode i applies a random gain (SF: Gaussian `L_i`; SP:
//!   LQR of a Gaussian `theta_i`). The episode ends once `||x||` exceeds the
//!   peak bound `P * noise_floor` after at least `m = p + 1` rows under its
//!   gain, or after `max(m, floor(T / k))` rows. The first `1 + ceil(r/p)`
//!   episodes, which follow each other with no recovery in between (there
//!   is no estimate yet), end at the lower bound `P^(1/(1 + ceil(r/p)))`.
//! * **Recovering** applies the LQR gain of the current estimate until the
//!   state is back near the noise level (`||x|| <= 3 sqrt(p) noise_floor`).
//!   If the state doubles past its smallest value in the recovery, the fit
//!   is redone *including the recovery data* (a retry on the same data
//!   would give the same bad gain) and recovery goes on with the new gain.
//! * **Learned**: the commit. `schedule` commits after k exploration
//!   episodes; `confidence` after any episode or recovery step once the
//!   `quantile` (0.99) of `rho(A_s + B_s L_hat)` over `samples` (200) draws
//!   `theta_s` from the fit's error distribution is below `margin` (0.95).
//!   Both commit at the budget T (exploration and recovery steps count) if
//!   not before.
//! * A fit that fails at the commit never leaves a random gain applied:
//!   exploration goes on (one more episode at a time) up to a second T
//!   steps; past that the phase is **FitFailed** and the learner applies
//!   its *safe gain*: the last recovery gain (the LQR gain of a fitted
//!   estimate) if there was one, otherwise zero input.
//!
//! Numerics: every fit is the Givens-QR least squares of
//! [`crate::math::lstsq`] on rows kept at a common power-of-two scale; the
//! normal equations are never formed. The pooled fit needs regressors that
//! span `[x; u]` well in f64: bounded exploration keeps every state within a
//! few decades of the noise, where it does. Under the paper's schedule the
//! states grow by up to 1e12 per episode (the growth limit) and the largest
//! episode dominates the pooled rows; there, `pooled` can lose rank where
//! `two-stage` does not (it is then a counted failure, not a wrong number).

use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::algorithm::{
    AlgorithmError, LearnerConfig, MAX_REDRAWS, Method, RestoreError, min_episodes,
};
use crate::math::dare::{DareSolution, lqr_from_theta};
use crate::math::lstsq::OnlineLs;
use crate::math::scaled::{ScaledVec, scale_pow2};
use crate::math::spectral_radius;

/// How the learner explores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Exploration {
    /// The paper's k equal episodes of `floor(T / k)` steps, whatever the state does.
    Paper,
    /// Episodes end at a peak bound; recovery phases in between.
    Bounded,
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
    Bounded = "bounded"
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

/// What a gain issued by a [`BoundedLearner`] is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainKind {
    Exploration,
    Recovery,
    Learned,
    /// Applied after a final fit failure: a recovery gain or zero input.
    Safe,
}

/// One gain the learner asked for, with the fit of its own closed loop.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IssuedGain {
    pub kind: GainKind,
    /// r x p.
    pub gain: DMatrix<f64>,
    /// Exploration episode number (Exploration only).
    pub episode: Option<usize>,
    /// `D = A + B L` of this gain, for the two-stage estimator.
    fit: OnlineLs,
}

impl IssuedGain {
    /// Rows fitted under this gain.
    pub fn rows(&self) -> usize {
        self.fit.rows()
    }
}

/// Where the learner is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Exploring {
        episode: usize,
    },
    Recovering,
    /// Committed: the learned gain is [`BoundedLearner::current`].
    Learned,
    /// No gain could be learned within the budget: the safe gain applies.
    FitFailed,
}

impl Phase {
    /// `exploring`, `recovering`, `learned`, `fit_failed`.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Exploring { .. } => "exploring",
            Phase::Recovering => "recovering",
            Phase::Learned => "learned",
            Phase::FitFailed => "fit_failed",
        }
    }
}

/// What the driver does after an observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// Keep applying the current gain.
    Keep,
    /// Apply gain `id` ([`BoundedLearner::gain`]) from the next step on.
    Apply(usize),
}

/// The committed estimate.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Commitment {
    /// theta_hat = [A_hat, B_hat] (p x (p + r)).
    pub theta_hat: DMatrix<f64>,
    /// The Riccati solution of theta_hat; `lqr.l` is the learned gain.
    pub lqr: DareSolution,
    /// rho(A_hat + B_hat L_hat) (infinite when it could not be computed;
    /// JSON has no infinity: written as `null`).
    #[serde(with = "inf_as_null")]
    pub estimated_rho: f64,
    /// The `quantile` of rho(A_s + B_s L_hat) at the commit (pooled only).
    pub confidence_rho: Option<f64>,
    /// It was below the margin (false: committed at the budget).
    pub confident: bool,
    /// Learner time t of the last pair before the commit.
    pub step: u64,
    /// Pooled rows (all kept pairs) at the commit.
    pub rows: usize,
}

/// Counters, for reports and the sweep.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    pub episodes: usize,
    pub recoveries: usize,
    /// Refits during a recovery whose state grew.
    pub refits: usize,
    /// Episodes added after a failed fit at the commit.
    pub extensions: usize,
    pub redraws: usize,
    /// Exploration draws redrawn because the estimate predicted they would
    /// not grow to the bound within an episode
    /// ([`BoundedLearner::growth_floor`]).
    #[serde(default)]
    pub slow_draws: usize,
    pub dropped_nonfinite: usize,
    /// Pairs whose gain id the learner never issued (not fitted).
    pub unknown_gain: usize,
    pub confidence_checks: usize,
}

/// Bounded exploration as an online state machine; see the module docs.
/// Serializable, for checkpoints.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BoundedLearner {
    cfg: LearnerConfig,
    strategy: Strategy,
    p: usize,
    r: usize,
    q_cost: DMatrix<f64>,
    r_cost: DMatrix<f64>,
    seed: u64,
    gains: Vec<IssuedGain>,
    pooled: OnlineLs,
    phase: Phase,
    current: usize,
    /// Rows under the current gain since it was issued.
    seg_rows: usize,
    /// Smallest log2 ||x|| under the current recovery gain (infinite
    /// before its first row: `null` in JSON).
    #[serde(with = "inf_as_null")]
    rec_min_log2: f64,
    /// Learner time by which the learner commits or fails.
    deadline: u64,
    counts: Counts,
    last_confidence: Option<f64>,
    commitment: Option<Commitment>,
    failure: Option<String>,
}

/// An `f64` that may be `+inf` in JSON (which has no infinity): written as
/// `null`, read back as `+inf`. Any other non-finite value is also written
/// as `null` (the checkpoint's checks refuse what cannot be meant).
mod inf_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_some(v)
        } else {
            s.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}

/// Slow exploration draws (see [`BoundedLearner::growth_floor`]) at most per
/// episode; then the fastest of them is taken.
const MAX_SLOW_DRAWS: usize = 50;

/// SplitMix64 finalizer.
pub(crate) fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

impl BoundedLearner {
    /// Validates the configuration and draws the first exploration gain.
    pub fn new<R: Rng + ?Sized>(
        cfg: LearnerConfig,
        strategy: Strategy,
        q_cost: &DMatrix<f64>,
        r_cost: &DMatrix<f64>,
        rng: &mut R,
    ) -> Result<Self, AlgorithmError> {
        strategy.validate()?;
        if strategy.exploration != Exploration::Bounded {
            return Err(AlgorithmError::Strategy(
                "BoundedLearner runs bounded exploration; the paper's schedule is algorithm::Learner".into(),
            ));
        }
        let (p, r) = (q_cost.nrows(), r_cost.nrows());
        if q_cost.ncols() != p || r_cost.ncols() != r || p == 0 || r == 0 {
            return Err(AlgorithmError::Dimension(format!(
                "Q is {:?} and R is {:?}; both must be square and non-empty",
                q_cost.shape(),
                r_cost.shape()
            )));
        }
        if cfg.method == Method::Ce {
            return Err(AlgorithmError::NotALearner);
        }
        let min_k = min_episodes(p, r);
        if cfg.episodes < min_k {
            return Err(AlgorithmError::TooFewEpisodes {
                k: cfg.episodes,
                p,
                r,
                min_k,
            });
        }
        if cfg.horizon < cfg.episodes {
            return Err(AlgorithmError::HorizonTooShort {
                horizon: cfg.horizon,
                k: cfg.episodes,
            });
        }
        if !(cfg.sigma.is_finite() && cfg.sigma > 0.0) {
            return Err(AlgorithmError::BadSigma(cfg.sigma));
        }
        if !(cfg.noise_floor.is_finite() && cfg.noise_floor > 0.0) {
            return Err(AlgorithmError::BadNoiseFloor(cfg.noise_floor));
        }
        let mut me = BoundedLearner {
            cfg,
            strategy,
            p,
            r,
            q_cost: q_cost.clone(),
            r_cost: r_cost.clone(),
            seed: rng.next_u64(),
            gains: Vec::new(),
            pooled: OnlineLs::new(p + r, p),
            phase: Phase::Exploring { episode: 0 },
            current: 0,
            seg_rows: 0,
            rec_min_log2: f64::INFINITY,
            deadline: cfg.horizon as u64,
            counts: Counts::default(),
            last_confidence: None,
            commitment: None,
            failure: None,
        };
        match me.start_episode() {
            Decision::Apply(_) if me.phase != Phase::FitFailed => Ok(me),
            _ => Err(AlgorithmError::NoStabilizableDraw {
                episode: 0,
                draws: MAX_REDRAWS,
                sigma: cfg.sigma,
            }),
        }
    }

    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }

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
        use RestoreError::{Inconsistent, NonFinite};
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
        // A run of 2 T steps issues at most one gain per step, plus the first.
        let max_gains = 2 * c.horizon + 2;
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

    pub fn strategy(&self) -> &Strategy {
        &self.strategy
    }

    pub fn p(&self) -> usize {
        self.p
    }

    pub fn r(&self) -> usize {
        self.r
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Learned or FitFailed: nothing more to decide.
    pub fn is_done(&self) -> bool {
        matches!(self.phase, Phase::Learned | Phase::FitFailed)
    }

    /// The id of the gain the learner wants applied now.
    pub fn current(&self) -> usize {
        self.current
    }

    /// Every gain issued so far, by id.
    pub fn gains(&self) -> &[IssuedGain] {
        &self.gains
    }

    /// Gain `id` (r x p); `None` if never issued.
    pub fn gain(&self, id: usize) -> Option<&DMatrix<f64>> {
        self.gains.get(id).map(|g| &g.gain)
    }

    pub fn counts(&self) -> Counts {
        self.counts
    }

    pub fn commitment(&self) -> Option<&Commitment> {
        self.commitment.as_ref()
    }

    /// Why the learner ended in FitFailed.
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    /// The last confidence figure computed (quantile of the sampled rho).
    pub fn last_confidence(&self) -> Option<f64> {
        self.last_confidence
    }

    /// The noise variance per state the fit leaves as residual (pooled:
    /// its residuals; two-stage: row-weighted over the gains' fits), for
    /// the steady-state level the learned loop predicts ([`crate::settle`]).
    pub fn noise_variance(&self) -> Option<f64> {
        if self.strategy.estimator == Estimator::Pooled {
            return self.pooled.residual_variance();
        }
        let (mut sum, mut w) = (0.0, 0.0);
        for g in &self.gains {
            if let Some(v) = g.fit.residual_variance() {
                sum += v * g.fit.rows() as f64;
                w += g.fit.rows() as f64;
            }
        }
        (w > 0.0).then(|| sum / w).filter(|v| v.is_finite())
    }

    /// Pairs in the pooled fit.
    pub fn rows(&self) -> usize {
        self.pooled.rows()
    }

    /// Rows of the peak bound's definition: `m = p + 1`.
    fn min_rows(&self) -> usize {
        self.p + 1
    }

    /// Rows after which a recovery that has not reached the recovery
    /// level is re-judged: `2 (p + r)`, enough new rows to move the fit.
    fn recovery_stall(&self) -> usize {
        2 * (self.p + self.r)
    }

    fn episode_cap(&self) -> usize {
        (self.cfg.horizon / self.cfg.episodes).max(self.min_rows())
    }

    fn bound_log2(&self) -> f64 {
        let min_k = min_episodes(self.p, self.r);
        let p = if self.counts.episodes + 1 < min_k {
            self.strategy.peak_bound.powf(1.0 / min_k as f64)
        } else {
            self.strategy.peak_bound
        };
        (p * self.cfg.noise_floor).log2()
    }

    /// The per-step growth an exploration gain needs to take the state
    /// from the recovery level to the peak bound within an episode's row
    /// cap: `(P noise / recovery level)^(1 / cap)` (>= 1).
    pub fn growth_floor(&self) -> f64 {
        let ratio = self.strategy.peak_bound * self.cfg.noise_floor / self.recovery_level();
        ratio.max(1.0).powf(1.0 / self.episode_cap() as f64)
    }

    /// The recovery target, `3 sqrt(p) noise_floor`.
    pub fn recovery_level(&self) -> f64 {
        3.0 * (self.p as f64).sqrt() * self.cfg.noise_floor
    }

    /// Feeds the pair `(x(t), x(t+1))` whose input was `u(t) = G x(t)` with
    /// `G` = gain `applied`. Rows under any issued exploration or recovery
    /// gain are fitted; decisions look only at rows under the current gain
    /// (in a live loop the previous gain may still apply for a few steps).
    pub fn observe(
        &mut self,
        t: u64,
        x: &ScaledVec,
        applied: usize,
        x_next: &ScaledVec,
    ) -> Decision {
        let p = self.p;
        let Some(g) = self.gains.get_mut(applied) else {
            self.counts.unknown_gain += 1;
            return Decision::Keep;
        };
        if matches!(g.kind, GainKind::Learned | GainKind::Safe) {
            return Decision::Keep;
        }
        if x.len() != p || x_next.len() != p || !x.is_finite() || !x_next.is_finite() {
            self.counts.dropped_nonfinite += 1;
            return Decision::Keep;
        }
        // Row 2^e [x_m, u_m | y_m] with e = x's exponent.
        let e = x.exp();
        let shift = x_next.exp() - e;
        let y: Vec<f64> = x_next
            .mantissa()
            .iter()
            .map(|v| scale_pow2(*v, shift))
            .collect();
        let xm = x.mantissa();
        let mut z = Vec::with_capacity(p + self.r);
        z.extend_from_slice(xm);
        for i in 0..self.r {
            z.push((0..p).map(|j| g.gain[(i, j)] * xm[j]).sum());
        }
        if self.pooled.add_row(&z, &y, e).is_err() || g.fit.add_row(xm, &y, e).is_err() {
            self.counts.dropped_nonfinite += 1;
            return Decision::Keep;
        }
        if applied != self.current || self.is_done() {
            return Decision::Keep;
        }
        self.seg_rows += 1;
        let lx = x_next.log2_norm();
        match self.phase {
            Phase::Exploring { .. } => {
                let end = (self.seg_rows >= self.min_rows() && lx > self.bound_log2())
                    || self.seg_rows >= self.episode_cap()
                    || t + 1 >= self.deadline;
                if !end {
                    return Decision::Keep;
                }
                self.counts.episodes += 1;
                self.after_episode(t)
            }
            Phase::Recovering => {
                if t + 1 >= self.deadline {
                    return self.commit(t);
                }
                if lx <= self.recovery_level().log2() {
                    // Recovered: the moment to check the confidence (once
                    // per recovery, so the checks are few and each has the
                    // recovery's data in).
                    if self.strategy.commit == Commit::Confidence
                        && let Some(d) = self.try_confident(t)
                    {
                        return d;
                    }
                    return self.start_episode();
                }
                if self.seg_rows >= 2 && lx > self.rec_min_log2 + 1.0 {
                    // The state doubled under this recovery gain: refit with
                    // the recovery data in and retry with the new gain.
                    self.counts.refits += 1;
                    if let Ok((_, sol)) = self.fit() {
                        return self.issue_recovery(sol.l);
                    }
                }
                if self.seg_rows % self.recovery_stall() == 0 {
                    // The gain holds the state but has not brought it down
                    // to the recovery level: its rows are in the fit now.
                    // The confident commit checks again; otherwise refit
                    // with them and retry (the same gain would hover on).
                    if self.strategy.commit == Commit::Confidence
                        && let Some(d) = self.try_confident(t)
                    {
                        return d;
                    }
                    self.counts.refits += 1;
                    if let Ok((_, sol)) = self.fit() {
                        return self.issue_recovery(sol.l);
                    }
                }
                self.rec_min_log2 = self.rec_min_log2.min(lx);
                Decision::Keep
            }
            Phase::Learned | Phase::FitFailed => Decision::Keep,
        }
    }

    fn after_episode(&mut self, t: u64) -> Decision {
        let at_deadline = t + 1 >= self.deadline;
        match self.strategy.commit {
            Commit::Schedule if self.counts.episodes >= self.cfg.episodes || at_deadline => {
                return self.commit(t);
            }
            Commit::Confidence if at_deadline => return self.commit(t),
            Commit::Confidence => {
                if let Some(d) = self.try_confident(t) {
                    return d;
                }
            }
            Commit::Schedule => {}
        }
        if self.counts.episodes >= min_episodes(self.p, self.r)
            && let Ok((_, sol)) = self.fit()
        {
            self.counts.recoveries += 1;
            return self.issue_recovery(sol.l);
        }
        self.start_episode()
    }

    fn issue(&mut self, kind: GainKind, gain: DMatrix<f64>, episode: Option<usize>) -> Decision {
        self.gains.push(IssuedGain {
            kind,
            gain,
            episode,
            fit: OnlineLs::new(self.p, self.p),
        });
        self.current = self.gains.len() - 1;
        self.seg_rows = 0;
        Decision::Apply(self.current)
    }

    fn issue_recovery(&mut self, l: DMatrix<f64>) -> Decision {
        self.phase = Phase::Recovering;
        self.rec_min_log2 = f64::INFINITY;
        self.issue(GainKind::Recovery, l, None)
    }

    /// Draws the next exploration gain from its own generator (seeded by
    /// the learner's seed and the episode number).
    fn start_episode(&mut self) -> Decision {
        let episode = self
            .gains
            .iter()
            .filter(|g| g.kind == GainKind::Exploration)
            .count();
        let mut rng = ChaCha8Rng::seed_from_u64(splitmix(self.seed ^ splitmix(episode as u64)));
        let sigma = self.cfg.sigma;
        let (p, r) = (self.p, self.r);
        let mut normal = || -> f64 {
            let z: f64 = StandardNormal.sample(&mut rng);
            sigma * z
        };
        // With an estimate, a draw predicted not to grow fast enough to
        // reach the bound within the episode would spend its episode at the
        // noise level, where its rows carry little information: redraw it.
        let est = (self.counts.episodes >= min_episodes(p, r))
            .then(|| self.fit().ok().map(|(th, _)| th))
            .flatten();
        let grow = self.growth_floor();
        let mut best: Option<(f64, DMatrix<f64>)> = None;
        let mut slow = 0;
        let gain = loop {
            let gain = match self.cfg.method {
                Method::Sf | Method::Ce => DMatrix::from_fn(r, p, |_, _| normal()),
                Method::Sp => {
                    let mut found = None;
                    for _ in 0..MAX_REDRAWS {
                        let theta = DMatrix::from_fn(p, p + r, |_, _| normal());
                        match lqr_from_theta(&theta, &self.q_cost, &self.r_cost) {
                            Ok(sol) => {
                                found = Some(sol.l);
                                break;
                            }
                            Err(_) => self.counts.redraws += 1,
                        }
                    }
                    match found {
                        Some(l) => l,
                        None => {
                            return self.fail(format!(
                            "SP: {MAX_REDRAWS} random parameters in a row had no stabilizing Riccati solution for episode {episode}; sigma = {sigma} may be degenerate"
                        ));
                        }
                    }
                }
            };
            let Some(th) = &est else {
                break gain;
            };
            let rho =
                spectral_radius(&(th.columns(0, p) + th.columns(p, r) * &gain)).unwrap_or(0.0);
            if rho >= grow {
                break gain;
            }
            self.counts.slow_draws += 1;
            slow += 1;
            if best.as_ref().is_none_or(|(b, _)| rho > *b) {
                best = Some((rho, gain));
            }
            if slow >= MAX_SLOW_DRAWS {
                // None grows fast enough: the fastest of them.
                break best.map(|(_, g)| g).unwrap_or_else(|| DMatrix::zeros(r, p));
            }
        };
        self.phase = Phase::Exploring { episode };
        self.issue(GainKind::Exploration, gain, Some(episode))
    }

    /// theta_hat by the strategy's estimator, and its LQR solution.
    pub fn fit(&self) -> Result<(DMatrix<f64>, DareSolution), AlgorithmError> {
        let (p, r) = (self.p, self.r);
        let theta = match self.strategy.estimator {
            Estimator::Pooled => {
                self.pooled
                    .solve()
                    .map_err(|source| AlgorithmError::EpisodeFit {
                        episode: 0,
                        used: self.pooled.rows(),
                        dropped: self.counts.dropped_nonfinite,
                        source,
                    })?
            }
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

    fn estimated_rho(&self, theta: &DMatrix<f64>, l: &DMatrix<f64>) -> f64 {
        let (p, r) = (self.p, self.r);
        spectral_radius(&(theta.columns(0, p) + theta.columns(p, r) * l)).unwrap_or(f64::INFINITY)
    }

    /// The `quantile` of rho(A_s + B_s L) over draws theta_s from the
    /// pooled fit's error distribution (deterministic: its own generator).
    pub fn confidence_rho(&mut self, theta: &DMatrix<f64>, l: &DMatrix<f64>) -> Option<f64> {
        self.counts.confidence_checks += 1;
        let mut rng = ChaCha8Rng::seed_from_u64(splitmix(
            self.seed ^ 0xc0f1_de00_0000_0000 ^ splitmix(self.counts.confidence_checks as u64),
        ));
        // The noise variance is itself estimated from `dof` residuals: each
        // draw scales the error by sqrt(dof / chi2_dof), the posterior of
        // sigma^2 under a flat prior (Student-t tails for few rows).
        let dof = (self.p * self.pooled.rows().saturating_sub(self.p + self.r)).max(1);
        let chi2 = rand_distr::ChiSquared::new(dof as f64).ok()?;
        let mut rhos = Vec::with_capacity(self.strategy.samples);
        for _ in 0..self.strategy.samples {
            let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
            let e = self.pooled.error_draw(&mut normal)?;
            let c: f64 = chi2.sample(&mut rng);
            let scale = (dof as f64 / c.max(f64::MIN_POSITIVE)).sqrt();
            rhos.push(self.estimated_rho(&(theta + e * scale), l));
        }
        rhos.sort_by(f64::total_cmp);
        let idx =
            ((self.strategy.quantile * rhos.len() as f64).ceil() as usize).clamp(1, rhos.len()) - 1;
        let q = rhos[idx];
        self.last_confidence = Some(q);
        Some(q)
    }

    fn try_confident(&mut self, t: u64) -> Option<Decision> {
        // Enough rows for the error estimate to mean something.
        if self.pooled.rows() < 3 * (self.p + self.r) {
            return None;
        }
        let (theta, sol) = self.fit().ok()?;
        let q = self.confidence_rho(&theta, &sol.l)?;
        (q < self.strategy.margin).then(|| self.commit_with(t, theta, sol, Some(q)))
    }

    fn commit_with(
        &mut self,
        t: u64,
        theta: DMatrix<f64>,
        sol: DareSolution,
        confidence: Option<f64>,
    ) -> Decision {
        let estimated_rho = self.estimated_rho(&theta, &sol.l);
        let l = sol.l.clone();
        self.commitment = Some(Commitment {
            theta_hat: theta,
            lqr: sol,
            estimated_rho,
            confidence_rho: confidence,
            confident: confidence.is_some_and(|q| q < self.strategy.margin),
            step: t,
            rows: self.pooled.rows(),
        });
        self.phase = Phase::Learned;
        self.issue(GainKind::Learned, l, None)
    }

    /// Commits to the current fit at the deadline. A fit that fails, or
    /// (confidence commit) is not confident, means more exploration up to
    /// a second budget T; at its end a confidence commit takes the fit as
    /// it is (`confident: false`) and a failed fit fails safe.
    fn commit(&mut self, t: u64) -> Decision {
        let can_extend = t + 1 < 2 * self.cfg.horizon as u64;
        match self.fit() {
            Ok((theta, sol)) => {
                let confidence = match self.strategy.estimator {
                    Estimator::Pooled => self.confidence_rho(&theta, &sol.l),
                    Estimator::TwoStage => None,
                };
                let confident = confidence.is_some_and(|q| q < self.strategy.margin);
                if self.strategy.commit == Commit::Confidence && !confident && can_extend {
                    return self.extend();
                }
                self.commit_with(t, theta, sol, confidence)
            }
            Err(_) if can_extend => self.extend(),
            Err(e) => self.fail(e.to_string()),
        }
    }

    fn extend(&mut self) -> Decision {
        self.deadline = 2 * self.cfg.horizon as u64;
        self.counts.extensions += 1;
        if self.phase == Phase::Recovering {
            // Recover first; exploration resumes once the state is back.
            return Decision::Keep;
        }
        match self.fit() {
            Ok((_, sol)) => {
                self.counts.recoveries += 1;
                self.issue_recovery(sol.l)
            }
            Err(_) => self.start_episode(),
        }
    }

    /// FitFailed: the safe gain is the last recovery gain (the LQR gain of
    /// an estimate), or zero input if there was none. Never a random gain.
    fn fail(&mut self, why: String) -> Decision {
        let safe = self
            .gains
            .iter()
            .rev()
            .find(|g| g.kind == GainKind::Recovery)
            .map(|g| g.gain.clone())
            .unwrap_or_else(|| DMatrix::zeros(self.r, self.p));
        self.failure = Some(why);
        self.phase = Phase::FitFailed;
        self.issue(GainKind::Safe, safe, None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::SimPlant;
    use crate::system::System;

    fn cfg(horizon: usize) -> LearnerConfig {
        LearnerConfig {
            method: Method::Sf,
            episodes: 4,
            sigma: 1.0,
            horizon,
            noise_floor: 1.0,
        }
    }

    /// Drives a learner against the simulated paper plant; returns the
    /// learner, the largest log2 ||x|| and the kinds of gains applied, in order.
    fn drive(
        strategy: Strategy,
        horizon: usize,
        seed: u64,
    ) -> (BoundedLearner, f64, Vec<GainKind>) {
        let sys = System::paper();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut l = BoundedLearner::new(cfg(horizon), strategy, &sys.q, &sys.r, &mut rng).unwrap();
        let mut plant = SimPlant::new(&sys);
        let mut id = l.current();
        let mut d = plant.closed_loop(l.gain(id).unwrap());
        let mut prev = plant.state().clone();
        let mut peak = f64::NEG_INFINITY;
        let mut kinds = vec![l.gains()[id].kind];
        for t in 0..(3 * horizon) as u64 {
            plant.step_closed_loop(&d, &mut rng);
            let next = plant.state().clone();
            peak = peak.max(next.log2_norm());
            if let Decision::Apply(new) = l.observe(t, &prev, id, &next) {
                id = new;
                d = plant.closed_loop(l.gain(id).unwrap());
                kinds.push(l.gains()[id].kind);
            }
            prev = next;
            if l.is_done() {
                break;
            }
        }
        (l, peak, kinds)
    }

    #[test]
    fn exploration_gains_drawn_with_an_estimate_are_predicted_to_reach_the_bound() {
        let sys = System::paper();
        let s = Strategy {
            commit: Commit::Schedule,
            ..Strategy::safe()
        };
        let mut checked = 0;
        let mut redrawn = 0;
        for seed in 0..20 {
            let cfg = LearnerConfig {
                method: Method::Sp,
                ..cfg(50)
            };
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut l = BoundedLearner::new(cfg, s, &sys.q, &sys.r, &mut rng).unwrap();
            // Episode cap 12 rows: from 3 sqrt(3) to 1e3 is a factor of 1.55
            // per step.
            let floor = l.growth_floor();
            assert!((floor - (1e3 / (3.0 * 3f64.sqrt())).powf(1.0 / 12.0)).abs() < 1e-12);
            let mut plant = SimPlant::new(&sys);
            let mut id = l.current();
            let mut d = plant.closed_loop(l.gain(id).unwrap());
            let mut prev = plant.state().clone();
            for t in 0..150u64 {
                plant.step_closed_loop(&d, &mut rng);
                let next = plant.state().clone();
                let slow_before = l.counts().slow_draws;
                if let Decision::Apply(new) = l.observe(t, &prev, id, &next) {
                    id = new;
                    d = plant.closed_loop(l.gain(id).unwrap());
                    let slow = l.counts().slow_draws - slow_before;
                    redrawn += slow;
                    if l.gains()[id].kind == GainKind::Exploration
                        && l.counts().episodes >= min_episodes(3, 3)
                        && slow < MAX_SLOW_DRAWS
                    {
                        // The draw was made from exactly this fit.
                        let (th, _) = l.fit().unwrap();
                        let g = l.gain(id).unwrap();
                        let rho =
                            spectral_radius(&(th.columns(0, 3) + th.columns(3, 3) * g)).unwrap();
                        assert!(rho >= floor, "seed {seed}: rho {rho} < {floor}");
                        checked += 1;
                    }
                }
                prev = next;
                if l.is_done() {
                    break;
                }
            }
            assert_eq!(l.phase(), Phase::Learned, "seed {seed}");
        }
        assert!(checked >= 20, "{checked} draws checked");
        assert!(redrawn > 0, "some SP draws were too slow and redrawn");
    }

    #[test]
    fn bounded_exploration_respects_its_bound_and_recovers() {
        let s = Strategy {
            commit: Commit::Schedule,
            ..Strategy::safe()
        };
        for seed in 0..20 {
            let (l, peak, kinds) = drive(s, 50, seed);
            assert_eq!(l.phase(), Phase::Learned, "seed {seed}: {:?}", l.failure());
            assert!(
                kinds.contains(&GainKind::Recovery),
                "seed {seed}: {kinds:?}"
            );
            // An episode ends on its first row past the bound; one growth
            // step past 1e3 (here a factor below 1e3) is the worst case.
            assert!(peak < (1e6f64).log2(), "seed {seed}: peak 2^{peak}");
            // Schedule: k episodes, or the budget T ran out first.
            let c = l.commitment().unwrap();
            assert!(l.counts().episodes >= 4 || c.step + 1 >= 50, "seed {seed}");
        }
    }

    #[test]
    fn the_first_episodes_use_the_lower_bound() {
        let l = BoundedLearner::new(
            cfg(50),
            Strategy::safe(),
            &System::paper().q,
            &System::paper().r,
            &mut ChaCha8Rng::seed_from_u64(1),
        )
        .unwrap();
        // p = r = 3: 1 + ceil(r/p) = 2 episodes before recovery: P^(1/2).
        assert!((l.bound_log2() - (1e3f64).sqrt().log2()).abs() < 1e-12);
    }

    #[test]
    fn a_failed_fit_never_leaves_a_random_gain_applied() {
        // T = 8 with k = 4: far too short to identify theta.
        let s = Strategy {
            commit: Commit::Schedule,
            estimator: Estimator::TwoStage,
            ..Strategy::safe()
        };
        for seed in 0..40 {
            let (l, _, kinds) = drive(s, 8, seed);
            let last = *kinds.last().unwrap();
            assert!(l.is_done(), "seed {seed}");
            assert_ne!(last, GainKind::Exploration, "seed {seed}: {kinds:?}");
            if l.phase() == Phase::FitFailed {
                assert_eq!(last, GainKind::Safe);
                let safe = l.gain(l.current()).unwrap();
                let is_recovery = l
                    .gains()
                    .iter()
                    .any(|g| g.kind == GainKind::Recovery && g.gain == *safe);
                assert!(is_recovery || safe.iter().all(|v| *v == 0.0));
                assert!(l.failure().is_some());
            }
            assert!(l.counts().extensions > 0 || l.phase() == Phase::Learned);
        }
    }

    #[test]
    fn data_that_cannot_identify_theta_ends_in_zero_input_not_a_random_gain() {
        // A state that never moves spans one direction: no fit can succeed.
        let sys = System::paper();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut l =
            BoundedLearner::new(cfg(8), Strategy::safe(), &sys.q, &sys.r, &mut rng).unwrap();
        let x = ScaledVec::from_plain(&[1.0, 0.0, 0.0]);
        let mut t = 0;
        while !l.is_done() && t < 100 {
            let _ = l.observe(t, &x, l.current(), &x);
            t += 1;
        }
        assert_eq!(l.phase(), Phase::FitFailed);
        // Explored on past T = 8 (extensions), then gave up at 2 T.
        assert_eq!(t, 16);
        assert!(l.counts().extensions > 0);
        let g = &l.gains()[l.current()];
        assert_eq!(g.kind, GainKind::Safe);
        assert!(
            g.gain.iter().all(|v| *v == 0.0),
            "no recovery gain existed: zero input"
        );
        assert!(l.failure().unwrap().contains("rows") || l.failure().unwrap().contains("span"));
    }

    #[test]
    fn the_confident_commit_reports_its_confidence() {
        let (l, _, _) = drive(Strategy::safe(), 50, 3);
        let c = l.commitment().expect("committed");
        let q = c.confidence_rho.expect("pooled: a confidence figure");
        assert_eq!(c.confident, q < 0.95);
        assert!(c.step < 50);
    }

    #[test]
    fn a_recovery_whose_state_grows_refits_with_the_recovery_data() {
        // Feed a learner synthetic data: two exploration episodes, then a
        // recovery during which the state doubles: the learner refits and
        // issues a new recovery gain whose fit includes the recovery rows.
        let sys = System::paper();
        let s = Strategy {
            commit: Commit::Schedule,
            ..Strategy::safe()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut l = BoundedLearner::new(cfg(400), s, &sys.q, &sys.r, &mut rng).unwrap();
        let mut plant = SimPlant::new(&sys);
        let mut id = l.current();
        let mut d = plant.closed_loop(l.gain(id).unwrap());
        let mut prev = plant.state().clone();
        let mut t = 0;
        while l.phase() != Phase::Recovering {
            plant.step_closed_loop(&d, &mut rng);
            let next = plant.state().clone();
            if let Decision::Apply(new) = l.observe(t, &prev, id, &next) {
                id = new;
                d = plant.closed_loop(l.gain(id).unwrap());
            }
            prev = next;
            t += 1;
        }
        let rows_before = l.rows();
        let rec = l.current();
        // Two rows under the recovery gain, the second twice the first's norm.
        let x1 = ScaledVec::from_plain(&[100.0, 0.0, 0.0]);
        let x2 = ScaledVec::from_plain(&[0.0, 100.0, 0.0]);
        let x3 = ScaledVec::from_plain(&[0.0, 0.0, 400.0]);
        assert_eq!(l.observe(t, &prev, rec, &x1), Decision::Keep);
        assert_eq!(l.observe(t + 1, &x1, rec, &x2), Decision::Keep);
        let d = l.observe(t + 2, &x2, rec, &x3);
        assert_eq!(d, Decision::Apply(rec + 1));
        assert_eq!(l.gains()[rec + 1].kind, GainKind::Recovery);
        assert_eq!(l.counts().refits, 1);
        assert_eq!(l.rows(), rows_before + 3);
        assert_ne!(l.gains()[rec + 1].gain, l.gains()[rec].gain);
    }

    #[test]
    fn a_recovery_that_hovers_above_its_level_is_rejudged_after_2_p_plus_r_rows() {
        // A recovery gain that holds the state (never doubling) but above
        // the recovery level: after 2 (p + r) of its rows the learner
        // refits with them and retries, instead of waiting for the budget.
        let sys = System::paper();
        let s = Strategy {
            commit: Commit::Schedule,
            ..Strategy::safe()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut l = BoundedLearner::new(cfg(400), s, &sys.q, &sys.r, &mut rng).unwrap();
        let mut plant = SimPlant::new(&sys);
        let mut id = l.current();
        let mut d = plant.closed_loop(l.gain(id).unwrap());
        let mut prev = plant.state().clone();
        let mut t = 0;
        while l.phase() != Phase::Recovering {
            plant.step_closed_loop(&d, &mut rng);
            let next = plant.state().clone();
            if let Decision::Apply(new) = l.observe(t, &prev, id, &next) {
                id = new;
                d = plant.closed_loop(l.gain(id).unwrap());
            }
            prev = next;
            t += 1;
        }
        let rec = l.current();
        let level = l.recovery_level();
        let stall = 2 * (3 + 3);
        // Norms between 10 and 12 times the level, never doubling.
        let hover = |i: usize| {
            let a = 10.0 * level * (1.0 + 0.02 * (i % 10) as f64);
            ScaledVec::from_plain(&[a * 0.6, -a * 0.8, 0.0])
        };
        let mut x = hover(0);
        assert_eq!(l.observe(t, &prev, rec, &x), Decision::Keep);
        for i in 1..stall - 1 {
            let next = hover(i);
            assert_eq!(
                l.observe(t + i as u64, &x, rec, &next),
                Decision::Keep,
                "row {i}"
            );
            x = next;
        }
        let refits = l.counts().refits;
        let d = l.observe(t + stall as u64, &x, rec, &hover(stall));
        assert_eq!(d, Decision::Apply(rec + 1));
        assert_eq!(l.gains()[rec + 1].kind, GainKind::Recovery);
        assert_eq!(l.counts().refits, refits + 1);
        assert_ne!(l.gains()[rec + 1].gain, l.gains()[rec].gain);
    }

    #[test]
    fn rows_under_a_previous_gain_are_fitted_but_do_not_decide() {
        let sys = System::paper();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut l =
            BoundedLearner::new(cfg(50), Strategy::safe(), &sys.q, &sys.r, &mut rng).unwrap();
        let big = ScaledVec::from_plain(&[1e9, 0.0, 0.0]);
        let small = ScaledVec::from_plain(&[1.0, 0.0, 0.0]);
        // Gain 0 is current: 4 rows past the bound end the episode.
        for t in 0..3 {
            assert_eq!(l.observe(t, &small, 0, &big), Decision::Keep);
        }
        assert!(matches!(l.observe(3, &small, 0, &big), Decision::Apply(1)));
        // Late rows under gain 0 (the new gain not applied yet): fitted, no decision.
        let rows = l.rows();
        for t in 4..20 {
            assert_eq!(l.observe(t, &small, 0, &big), Decision::Keep);
        }
        assert_eq!(l.rows(), rows + 16);
        assert_eq!(l.phase(), Phase::Exploring { episode: 1 });
        // An id never issued is not fitted.
        assert_eq!(l.observe(20, &small, 99, &big), Decision::Keep);
        assert_eq!(l.counts().unknown_gain, 1);
    }

    #[test]
    fn strategies_parse_and_invalid_combinations_are_refused() {
        assert_eq!("bounded".parse::<Exploration>(), Ok(Exploration::Bounded));
        assert_eq!("two-stage".parse::<Estimator>(), Ok(Estimator::TwoStage));
        let e = "fast".parse::<Commit>().unwrap_err();
        assert!(e.contains("`schedule` or `confidence`"), "{e}");
        let bad = Strategy {
            exploration: Exploration::Paper,
            ..Strategy::safe()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("bounded"));
        assert!(Strategy::safe().validate().is_ok());
        assert!(Strategy::paper().validate().is_ok());
    }
}
