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
//!   With a dither (a plant with input limits) and the pooled fit, once a
//!   recovery gain exists, an episode is *anchored*: it applies the LQR
//!   gain of the current fit plus the dither, `2 (p + r)` rows, checked
//!   for confidence every `p + r` rows (see `BoundedLearner::anchored`).
//!   The dither is sized per gain from the data (`dither_for`): at most a
//!   tenth of each input limit, less where the fit's closed loop under the
//!   gain predicts it would move the state past a tenth of a state limit
//!   (one standard deviation), and off for an input that the gains' own
//!   variety (the feedback input left unexplained by the state) already
//!   excited four times the dither's variance per row.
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
//! **Subspace exploration** (`--exploration subspace`, pooled fit; see the
//! `subspace` module for the details) runs on the same state machine for
//! plants of many states with few unstable modes: the only exploration
//! episode is the free response (gain zero plus a dither: `sigma` noise
//! levels per input, or a tenth of each input limit), until `||x||` passes
//! `max(10 sqrt(p), P / 10)` noise levels; the directions that stand out
//! of a window of the latest states (singular values above 3 times the
//! window's median) span `Q` (p x k_hat; `Q = I` for p <= 6); the reduced
//! model `y(t+1) = M y + N u` on `y = Q' x` is fitted by the same
//! Givens-QR least squares (k_hat + r unknowns per row) and its LQR gain
//! applied as `L = K Q'` with the dither on (a `Recovery` gain). Growth
//! under it refits on a basis grown by the directions that now stand out;
//! the commit needs the reduced fit's confidence, a quiet complement and
//! at least half the free response's rows under the gain. Its
//! `Commitment` is the lifted reduced model (`theta_hat = [Q M Q', Q N]`,
//! `estimated_rho = rho(M + N K)`); a fitted unstable mode that no input
//! reaches ends in FitFailed with [`crate::algorithm::AlgorithmError::NotStabilizable`].
//! Per row it costs O(p (p + r)) (the pooled fit's update, kept for the
//! reports) plus O(p k_hat); the confidence draws are on the k_hat model.
//!
//! The gains applied on the way (recoveries, anchors) are the LQR gains of
//! the pooled fit under a weak prior (theta entries ~ N(0, 1) in the
//! plant's units, [`BoundedLearner::recovery_fit`]): a few rows near a
//! plant's limits would otherwise be fitted to their noise. The commit and
//! its confidence use the data alone ([`BoundedLearner::fit`]).
//!
//! Numerics: every fit is the Givens-QR least squares of
//! [`crate::math::lstsq`] on rows kept at a common power-of-two scale; the
//! normal equations are never formed. The pooled fit needs regressors that
//! span `[x; u]` well in f64: bounded exploration keeps every state within a
//! few decades of the noise, where it does. Under the paper's schedule the
//! states grow by up to 1e12 per episode (the growth limit) and the largest
//! episode dominates the pooled rows; there, `pooled` can lose rank where
//! `two-stage` does not (it is then a counted failure, not a wrong number).

mod confidence;
mod explore;
mod limits;
mod pooled;
mod restore;
mod strategy;
mod subspace;
#[cfg(test)]
mod tests;

pub use limits::{
    DITHER_FRACTION, DITHER_OFF_EXCITATION, DITHER_STATE_FRACTION, EPISODE_LIMIT_FRACTION,
    FIRST_EPISODES_LIMIT_FRACTION, Limits, estimate_noise_floor,
};
pub use strategy::{Commit, DEFAULT_PEAK_BOUND, Estimator, Exploration, Strategy};
pub use subspace::{
    DETECT_FACTOR, FULL_BASIS_MAX, SUBSPACE_GAP, SUBSPACE_WINDOW, UNSTABILIZABLE_T,
};

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use crate::algorithm::LearnerConfig;
use crate::math::dare::DareSolution;
use crate::math::lstsq::OnlineLs;

/// Slow exploration draws (see [`BoundedLearner::growth_floor`]) at most per
/// episode; then the fastest of them is taken.
const MAX_SLOW_DRAWS: usize = 50;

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
    /// Per input: the dither added on top of `gain x` (exploration only;
    /// empty: none): `dither_std[i] * protocol::dither_normal(..)`.
    #[serde(default)]
    pub dither_std: Vec<f64>,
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
    /// Pairs whose input was at an input limit: fitted with the clipped
    /// input the controller applied (left out of the gain's own
    /// closed-loop fit).
    #[serde(default)]
    pub saturated: usize,
    /// Exploration episodes ended early because a state limit was near.
    #[serde(default)]
    pub limit_stops: usize,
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
    /// The plant's limits ([`BoundedLearner::set_limits`]).
    #[serde(default)]
    limits: Limits,
    /// Steps the limit check looks ahead ([`BoundedLearner::set_lookahead`]).
    #[serde(default)]
    lookahead: u32,
    /// The noise level was learned (it follows the fit's residuals).
    #[serde(default)]
    noise_learned: bool,
    /// Subspace exploration's basis, rows and reduced fit.
    #[serde(default)]
    sub: subspace::SubspaceState,
    /// The feedback part of each fitted row's input (`gain x`, the dither
    /// apart) regressed on its state, with a dither only: what the gains'
    /// variety excited ([`BoundedLearner::gain_variety_excitation`]).
    #[serde(default)]
    excite: Option<OnlineLs>,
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
