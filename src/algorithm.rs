//! SF and SP (the paper's Algorithms 1 and 2) as one online state machine.
//!
//! A [`Learner`] owns the episode schedule and the random gains drawn for
//! it. Whoever drives it (the offline sweep with a simulated plant, or the
//! live estimator process with samples from shared memory) asks which gain
//! applies at step `t`, feeds every consecutive pair `(x(t), x(t+1))` to
//! [`Learner::observe`], and calls [`Learner::finish`] after the last
//! episode. There is no other implementation of the algorithms.
//!
//! * Episode `i` (0-based) covers steps `i n .. (i + 1) n`, `n = floor(T / k)`;
//!   the pair `(x(t), x(t+1))` belongs to the episode of `t`.
//! * Per episode, `D_i` is fitted by online QR least squares (overflow-safe,
//!   see [`crate::math::lstsq`]). Once the episode's state has grown more
//!   than [`GROWTH_LIMIT`] times past its reference magnitude (the larger of
//!   its first state's norm and the noise floor), f64 can no longer resolve
//!   the noise-driven directions: such rows are left out and counted.
//! * `theta` solves `theta [I; L_i] = D_i`, i = 1..k, jointly in least
//!   squares (Frobenius norm), with a rank check.
//! * SP draws `theta_i` with i.i.d. `N(0, sigma^2)` entries and applies
//!   `L(theta_i)`; a draw whose Riccati equation has no stabilizing solution
//!   is redrawn, and the redraws are counted ([`Learner::redraws`]).

use nalgebra::DMatrix;
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::math::dare::{DareError, DareSolution, lqr_from_theta};
use crate::math::lstsq::{LsError, OnlineLs};
use crate::math::scaled::ScaledVec;
use crate::math::spectral_radius;

/// Rows whose regressor has grown this many times past the episode's
/// reference magnitude are left out of the fit (f64 keeps ~16 digits; the
/// noise-driven directions need the last few).
pub const GROWTH_LIMIT: f64 = 1e12;

/// Draws of `theta_i` at most per SP episode before giving up.
pub const MAX_REDRAWS: usize = 1000;

/// Which randomization.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Stochastic feedback: random Gaussian gains `L_i`.
    Sf,
    /// Stochastic parameter: LQR gains of random Gaussian parameters `theta_i`.
    Sp,
    /// Certainty equivalence, an offline baseline of the sweep: white-noise
    /// open-loop input `u ~ N(0, sigma^2 I)` for T steps, least squares of
    /// `x(t+1)` on `[x(t); u(t)]`, then the LQR gain of the estimate
    /// ([`crate::sim::run_ce_replication`]). Not a [`Learner`].
    Ce,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Sf => "sf",
            Method::Sp => "sp",
            Method::Ce => "ce",
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "sf" => Ok(Method::Sf),
            "sp" => Ok(Method::Sp),
            "ce" => Ok(Method::Ce),
            other => Err(format!(
                "unknown method `{other}`; use `sf` or `sp` (or `ce`, the sweep's certainty-equivalence baseline)"
            )),
        }
    }
}

/// Parameters of one run of SF or SP.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LearnerConfig {
    pub method: Method,
    /// Number of episodes k.
    pub episodes: usize,
    /// Standard deviation of the random gains (SF) or parameters (SP).
    pub sigma: f64,
    /// Time budget T; episodes are `floor(T / k)` steps long.
    pub horizon: usize,
    /// Magnitude below which a state counts as noise level, for the growth
    /// limit (use the noise standard deviation when known).
    pub noise_floor: f64,
}

impl LearnerConfig {
    /// A configuration read back from a checkpoint (`self`) is the run's
    /// `cfg` (method, k, sigma, T; `noise_floor` aside, but finite and
    /// positive). Both learners' checks start here.
    pub fn check_restored(&self, cfg: &LearnerConfig) -> Result<(), RestoreError> {
        let c = self;
        if (c.method, c.episodes, c.sigma, c.horizon)
            != (cfg.method, cfg.episodes, cfg.sigma, cfg.horizon)
        {
            return Err(RestoreError::Inconsistent(format!(
                "the learner is configured for {} with k = {}, sigma = {}, T = {}; this run has {} with k = {}, sigma = {}, T = {}",
                c.method,
                c.episodes,
                c.sigma,
                c.horizon,
                cfg.method,
                cfg.episodes,
                cfg.sigma,
                cfg.horizon
            )));
        }
        if !(c.noise_floor.is_finite() && c.noise_floor > 0.0) {
            return Err(RestoreError::NonFinite(
                "learner.cfg.noise_floor (or it is not positive)".into(),
            ));
        }
        Ok(())
    }

    /// Checks the settings: `T >= k`, `sigma` and the noise floor finite
    /// and positive, and, when the plant's dimensions are known, the
    /// paper's `k >= 1 + ceil(r/p)`. [`Learner::new`] calls it; the
    /// launcher calls it before it starts any process.
    pub fn validate(&self, dims: Option<(usize, usize)>) -> Result<(), AlgorithmError> {
        if let Some((p, r)) = dims {
            let min_k = min_episodes(p, r);
            if self.episodes < min_k {
                return Err(AlgorithmError::TooFewEpisodes {
                    k: self.episodes,
                    p,
                    r,
                    min_k,
                });
            }
        } else if self.episodes < 2 {
            // 1 + ceil(r/p) >= 2 for every plant.
            return Err(AlgorithmError::TooFewEpisodesForAnyPlant { k: self.episodes });
        }
        if self.horizon < self.episodes {
            return Err(AlgorithmError::HorizonTooShort {
                horizon: self.horizon,
                k: self.episodes,
            });
        }
        if !(self.sigma.is_finite() && self.sigma > 0.0) {
            return Err(AlgorithmError::BadSigma(self.sigma));
        }
        if !(self.noise_floor.is_finite() && self.noise_floor > 0.0) {
            return Err(AlgorithmError::BadNoiseFloor(self.noise_floor));
        }
        Ok(())
    }
}

/// Why a learner could not be built or could not produce an estimate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AlgorithmError {
    #[error(
        "k = {k} episodes cannot identify theta for p = {p} states and r = {r} inputs: the paper requires k >= 1 + ceil(r/p) = {min_k}; use at least {min_k} episodes"
    )]
    TooFewEpisodes {
        k: usize,
        p: usize,
        r: usize,
        min_k: usize,
    },
    #[error(
        "k = {k} episodes cannot identify theta for any plant: the paper requires k >= 1 + ceil(r/p), at least 2; use at least 2 episodes (more when the plant has more inputs than states)"
    )]
    TooFewEpisodesForAnyPlant { k: usize },
    #[error(
        "horizon T = {horizon} is shorter than k = {k} episodes; use T >= k (and T/k well above p for a useful fit)"
    )]
    HorizonTooShort { horizon: usize, k: usize },
    #[error("sigma = {0} is not a finite positive number; give sigma > 0")]
    BadSigma(f64),
    #[error("noise floor = {0} is not a finite positive number")]
    BadNoiseFloor(f64),
    #[error(
        "method `ce` (certainty equivalence with white-noise input) is an offline baseline of the sweep, not an online learner; use `sf` or `sp` here"
    )]
    NotALearner,
    #[error("{0}")]
    Strategy(String),
    #[error("dimensions disagree: {0}")]
    Dimension(String),
    #[error(
        "SP: {draws} random parameters in a row had no stabilizing Riccati solution for episode {episode}; sigma = {sigma} may be degenerate"
    )]
    NoStabilizableDraw {
        episode: usize,
        draws: usize,
        sigma: f64,
    },
    #[error(
        "episode {episode} cannot be fitted ({used} usable rows, {dropped} left out): {source}"
    )]
    EpisodeFit {
        episode: usize,
        used: usize,
        dropped: usize,
        #[source]
        source: LsError,
    },
    #[error(
        "the stacked regressors [I; L_i] have rank {rank} < {needed}: theta is not identifiable from these gains"
    )]
    JointRankDeficient { rank: usize, needed: usize },
    #[error("the estimate theta_hat has no stabilizing LQR gain: {0}")]
    LearnedGain(#[source] DareError),
    #[error(
        "the plant is not stabilizable from what the learner saw: the unstable mode(s) {modes} of the fitted {k}-dimensional unstable part (of {p} states) do not respond to the {r} inputs (the weakest input response is {stat:.2} standard errors from zero after {rows} rows), so no gain of these inputs can hold them; check that an input acts on those modes (B), or add an actuator that does"
    )]
    NotStabilizable {
        modes: String,
        k: usize,
        p: usize,
        r: usize,
        rows: usize,
        stat: f64,
    },
}

/// Why a learner read back from a checkpoint cannot be resumed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RestoreError {
    #[error("{0} holds a number that is not finite")]
    NonFinite(String),
    #[error("{0}")]
    Inconsistent(String),
}

/// How one observed pair was used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Observation {
    /// Added to the episode's fit.
    Used,
    /// Left out: the state had grown past [`GROWTH_LIMIT`] in its episode.
    DroppedGrowth,
    /// Left out: a non-finite number.
    DroppedNonFinite,
    /// The step is outside the exploration schedule; ignored.
    OutsideSchedule,
}

/// Bookkeeping of one episode's fit.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct Episode {
    ls: OnlineLs,
    ref_log2: Option<f64>,
    dropped_growth: usize,
    dropped_nonfinite: usize,
    /// The same fit over the pairs still near the noise level (both
    /// states within [`QUIET_LOG2`] of the noise floor): its residual is
    /// the plant's noise, not the rounding of states that grew to 1e70.
    /// Only the noise estimate ([`Learner::noise_variance`]) reads it.
    quiet: OnlineLs,
}

/// Pairs whose states are below `2^QUIET_LOG2` (about 1e6) times the
/// noise floor feed the noise estimate: rounding there is ~1e-10 of the
/// noise.
const QUIET_LOG2: f64 = 20.0;

/// Per-episode outcome, for reports.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSummary {
    pub used_rows: usize,
    pub dropped_growth: usize,
    pub dropped_nonfinite: usize,
}

/// What SF or SP learned.
#[derive(Debug, Clone)]
pub struct Learned {
    /// theta_hat = [A_hat, B_hat] (p x (p + r)).
    pub theta_hat: DMatrix<f64>,
    /// The fitted closed-loop matrices `D_i` of the episodes in `episodes_used`.
    pub closed_loops: Vec<DMatrix<f64>>,
    /// Episodes whose fit entered theta_hat.
    pub episodes_used: Vec<usize>,
    /// Episodes left out of the joint fit (their data could not identify `D_i`).
    pub skipped_episodes: Vec<usize>,
    /// The Riccati solution and gain `L(theta_hat)`.
    pub lqr: DareSolution,
    /// rho(A_hat + B_hat L(theta_hat)): the estimated closed loop.
    pub estimated_rho: f64,
    pub episodes: Vec<EpisodeSummary>,
}

impl Learned {
    /// The learned gain `L(theta_hat)` (r x p).
    pub fn gain(&self) -> &DMatrix<f64> {
        &self.lqr.l
    }
}

/// SF or SP as an online state machine; see the module docs. Serializable,
/// so the live estimator can checkpoint its progress and resume.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Learner {
    cfg: LearnerConfig,
    p: usize,
    r: usize,
    q_cost: DMatrix<f64>,
    r_cost: DMatrix<f64>,
    episode_len: usize,
    gains: Vec<DMatrix<f64>>,
    sp_params: Vec<DMatrix<f64>>,
    redraws: usize,
    episodes: Vec<Episode>,
    growth_log2: f64,
}

/// A matrix read back from a checkpoint is `rows x cols` and finite
/// (`what` names it in the error). Both learners' checks use it.
pub fn check_restored_matrix(
    what: &str,
    m: &DMatrix<f64>,
    rows: usize,
    cols: usize,
) -> Result<(), RestoreError> {
    if m.shape() != (rows, cols) {
        Err(RestoreError::Inconsistent(format!(
            "{what} is {}x{}, expected {rows}x{cols}",
            m.nrows(),
            m.ncols()
        )))
    } else if !m.iter().all(|v| v.is_finite()) {
        Err(RestoreError::NonFinite(what.to_string()))
    } else {
        Ok(())
    }
}

/// Smallest k the paper allows: `1 + ceil(r / p)`.
pub fn min_episodes(p: usize, r: usize) -> usize {
    1 + r.div_ceil(p.max(1))
}

impl Learner {
    /// Validates the configuration and draws the k exploration gains.
    pub fn new<R: Rng + ?Sized>(
        cfg: LearnerConfig,
        q_cost: &DMatrix<f64>,
        r_cost: &DMatrix<f64>,
        rng: &mut R,
    ) -> Result<Self, AlgorithmError> {
        let p = q_cost.nrows();
        let r = r_cost.nrows();
        if q_cost.ncols() != p || r_cost.ncols() != r || p == 0 || r == 0 {
            return Err(AlgorithmError::Dimension(format!(
                "Q is {:?} and R is {:?}; both must be square and non-empty",
                q_cost.shape(),
                r_cost.shape()
            )));
        }
        cfg.validate(Some((p, r)))?;
        let normal = |rng: &mut R| -> f64 {
            let z: f64 = StandardNormal.sample(rng);
            cfg.sigma * z
        };
        let mut gains = Vec::with_capacity(cfg.episodes);
        let mut sp_params = Vec::new();
        let mut redraws = 0;
        for episode in 0..cfg.episodes {
            match cfg.method {
                Method::Sf => {
                    // Column j of L_i ~ N(0, sigma^2 I_r), i.e. i.i.d. entries.
                    gains.push(DMatrix::from_fn(r, p, |_, _| normal(rng)));
                }
                Method::Ce => return Err(AlgorithmError::NotALearner),
                Method::Sp => {
                    let mut draws = 0;
                    loop {
                        draws += 1;
                        let theta = DMatrix::from_fn(p, p + r, |_, _| normal(rng));
                        match lqr_from_theta(&theta, q_cost, r_cost) {
                            Ok(sol) => {
                                gains.push(sol.l);
                                sp_params.push(theta);
                                break;
                            }
                            Err(_) if draws < MAX_REDRAWS => redraws += 1,
                            Err(_) => {
                                return Err(AlgorithmError::NoStabilizableDraw {
                                    episode,
                                    draws,
                                    sigma: cfg.sigma,
                                });
                            }
                        }
                    }
                }
            }
        }
        let episodes = (0..cfg.episodes)
            .map(|_| Episode {
                ls: OnlineLs::new(p, p),
                ref_log2: None,
                dropped_growth: 0,
                dropped_nonfinite: 0,
                quiet: OnlineLs::new(p, p),
            })
            .collect();
        Ok(Learner {
            cfg,
            p,
            r,
            q_cost: q_cost.clone(),
            r_cost: r_cost.clone(),
            episode_len: cfg.horizon / cfg.episodes,
            gains,
            sp_params,
            redraws,
            episodes,
            growth_log2: GROWTH_LIMIT.log2(),
        })
    }

    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }

    /// Number of states p.
    pub fn p(&self) -> usize {
        self.p
    }

    /// Number of inputs r.
    pub fn r(&self) -> usize {
        self.r
    }

    /// Steps per episode, `floor(T / k)`.
    pub fn episode_len(&self) -> usize {
        self.episode_len
    }

    /// Steps of exploration in all, `k floor(T / k)`.
    pub fn total_steps(&self) -> usize {
        self.episode_len * self.cfg.episodes
    }

    /// The exploration gains `L_1 .. L_k` (r x p each).
    pub fn gains(&self) -> &[DMatrix<f64>] {
        &self.gains
    }

    /// SP only: the random parameters `theta_i` whose LQR gains are applied.
    pub fn sp_params(&self) -> &[DMatrix<f64>] {
        &self.sp_params
    }

    /// SP only: draws of `theta_i` rejected because their Riccati equation
    /// had no stabilizing solution.
    pub fn redraws(&self) -> usize {
        self.redraws
    }

    /// The episode that step `t` belongs to, `None` past the schedule.
    pub fn episode_of(&self, t: u64) -> Option<usize> {
        let e = usize::try_from(t / self.episode_len as u64).ok()?;
        (e < self.cfg.episodes).then_some(e)
    }

    /// First step of episode `i`.
    pub fn episode_start(&self, i: usize) -> u64 {
        (i * self.episode_len) as u64
    }

    /// Feeds the consecutive pair `(x(t), x(t+1))`, where `u(t)` was the
    /// gain of `t`'s episode applied to `x(t)`.
    pub fn observe(&mut self, t: u64, x: &ScaledVec, x_next: &ScaledVec) -> Observation {
        let Some(e) = self.episode_of(t) else {
            return Observation::OutsideSchedule;
        };
        let ep = &mut self.episodes[e];
        if x.len() != self.p || x_next.len() != self.p || !x.is_finite() || !x_next.is_finite() {
            ep.dropped_nonfinite += 1;
            return Observation::DroppedNonFinite;
        }
        let lx = x.log2_norm();
        let quiet_limit = self.cfg.noise_floor.log2() + QUIET_LOG2;
        if lx <= quiet_limit && x_next.log2_norm() <= quiet_limit {
            if let (Some(a), Some(b)) = (x.to_plain(), x_next.to_plain()) {
                // A row that does not fit is only left out of the noise estimate.
                let _ = ep.quiet.add_row(&a, &b, 0);
            }
        }
        let reference = *ep
            .ref_log2
            .get_or_insert_with(|| lx.max(self.cfg.noise_floor.log2()));
        if lx > reference + self.growth_log2 {
            ep.dropped_growth += 1;
            return Observation::DroppedGrowth;
        }
        // Bring both vectors to x's exponent: row = 2^exp_x [m_x, m_next 2^(e_next - e_x)].
        let shift = x_next.exp() - x.exp();
        let y: Vec<f64>;
        let ys = if shift == 0 {
            x_next.mantissa()
        } else {
            y = x_next
                .mantissa()
                .iter()
                .map(|v| crate::math::scaled::scale_pow2(*v, shift))
                .collect();
            &y
        };
        match ep.ls.add_row(x.mantissa(), ys, x.exp()) {
            Ok(()) => Observation::Used,
            Err(_) => {
                ep.dropped_nonfinite += 1;
                Observation::DroppedNonFinite
            }
        }
    }

    /// The noise variance per state, from the residuals of the episodes'
    /// fits over their pairs near the noise level (row-weighted over the
    /// episodes with degrees of freedom), for the steady-state level the
    /// learned loop predicts ([`crate::settle`]). `None` when no episode
    /// has more than `p` such pairs: the paper's schedule can leave the
    /// noise level within a few steps, and the residual of states grown to
    /// 1e70 measures rounding, not noise.
    pub fn noise_variance(&self) -> Option<f64> {
        let (mut sum, mut w) = (0.0, 0.0);
        for e in &self.episodes {
            if let Some(v) = e.quiet.residual_variance() {
                sum += v * e.quiet.rows() as f64;
                w += e.quiet.rows() as f64;
            }
        }
        (w > 0.0).then(|| sum / w).filter(|v| v.is_finite())
    }

    /// Rows used so far, per episode.
    pub fn episode_summaries(&self) -> Vec<EpisodeSummary> {
        self.episodes
            .iter()
            .map(|e| EpisodeSummary {
                used_rows: e.ls.rows(),
                dropped_growth: e.dropped_growth,
                dropped_nonfinite: e.dropped_nonfinite,
            })
            .collect()
    }

    /// Checks a learner read back from a checkpoint before it is used: the
    /// configuration `cfg` (`noise_floor` aside) and dimensions `p`, `r`
    /// it must have, every matrix of the right shape, every number finite,
    /// every count in range. Indexing and exponent arithmetic cannot fail
    /// on a learner that passes.
    pub fn check_restored(
        &self,
        cfg: &LearnerConfig,
        p: usize,
        r: usize,
    ) -> Result<(), RestoreError> {
        use RestoreError::{Inconsistent, NonFinite};
        self.cfg.check_restored(cfg)?;
        let c = &self.cfg;
        if (self.p, self.r) != (p, r) || p == 0 || r == 0 {
            return Err(Inconsistent(format!(
                "the learner has p = {}, r = {}; the plant has p = {p}, r = {r}",
                self.p, self.r
            )));
        }
        let k = c.episodes;
        if k == 0 || self.episode_len != c.horizon / k {
            return Err(Inconsistent(format!(
                "episode length {} for T = {} and k = {k}",
                self.episode_len, c.horizon
            )));
        }
        let shape = crate::algorithm::check_restored_matrix;
        shape("learner.q_cost", &self.q_cost, p, p)?;
        shape("learner.r_cost", &self.r_cost, r, r)?;
        if self.gains.len() != k {
            return Err(Inconsistent(format!(
                "{} exploration gains for k = {k}",
                self.gains.len()
            )));
        }
        for (i, g) in self.gains.iter().enumerate() {
            shape(&format!("learner.gains[{i}]"), g, r, p)?;
        }
        let sp_expected = if c.method == Method::Sp { k } else { 0 };
        if self.sp_params.len() != sp_expected {
            return Err(Inconsistent(format!(
                "{} SP parameters, expected {sp_expected}",
                self.sp_params.len()
            )));
        }
        for (i, t) in self.sp_params.iter().enumerate() {
            shape(&format!("learner.sp_params[{i}]"), t, p, p + r)?;
        }
        if self.redraws > k * MAX_REDRAWS {
            return Err(Inconsistent(format!(
                "{} SP redraws (at most {})",
                self.redraws,
                k * MAX_REDRAWS
            )));
        }
        if self.episodes.len() != k {
            return Err(Inconsistent(format!(
                "{} episode fits for k = {k}",
                self.episodes.len()
            )));
        }
        for (i, ep) in self.episodes.iter().enumerate() {
            ep.ls
                .check_shape(p, p)
                .map_err(|e| Inconsistent(format!("learner.episodes[{i}]: {e}")))?;
            ep.quiet
                .check_shape(p, p)
                .map_err(|e| Inconsistent(format!("learner.episodes[{i}].quiet: {e}")))?;
            if ep.quiet.rows() > ep.ls.rows() + ep.dropped_growth {
                return Err(Inconsistent(format!(
                    "learner.episodes[{i}] has {} quiet pairs but {} pairs",
                    ep.quiet.rows(),
                    ep.ls.rows() + ep.dropped_growth
                )));
            }
            if !ep.ls.is_finite()
                || !ep.quiet.is_finite()
                || ep.ref_log2.is_some_and(|v| !v.is_finite())
            {
                return Err(NonFinite(format!("learner.episodes[{i}]")));
            }
            let rows = ep.ls.rows() + ep.dropped_growth + ep.dropped_nonfinite;
            if rows > self.episode_len {
                return Err(Inconsistent(format!(
                    "learner.episodes[{i}] counts {rows} pairs in an episode of {} steps",
                    self.episode_len
                )));
            }
        }
        if self.growth_log2 != GROWTH_LIMIT.log2() {
            return Err(Inconsistent(format!(
                "growth limit 2^{} instead of 2^{}",
                self.growth_log2,
                GROWTH_LIMIT.log2()
            )));
        }
        Ok(())
    }

    /// Fits every `D_i`, then `theta_hat`, then `L(theta_hat)`.
    pub fn finish(&self) -> Result<Learned, AlgorithmError> {
        let est = self.estimate_theta()?;
        let theta_hat = est.theta_hat;
        let lqr = lqr_from_theta(&theta_hat, &self.q_cost, &self.r_cost)
            .map_err(AlgorithmError::LearnedGain)?;
        let (p, r) = (self.p, self.r);
        let a_hat = theta_hat.columns(0, p);
        let b_hat = theta_hat.columns(p, r);
        let estimated_rho = spectral_radius(&(a_hat + b_hat * &lqr.l)).unwrap_or(f64::INFINITY);
        Ok(Learned {
            theta_hat,
            closed_loops: est.closed_loops,
            episodes_used: est.used,
            skipped_episodes: est.skipped.into_iter().map(|(i, _)| i).collect(),
            lqr,
            estimated_rho,
            episodes: self.episode_summaries(),
        })
    }

    /// Fits every `D_i` and then `theta_hat` (without the final Riccati
    /// solve). An episode whose data cannot identify its `D_i` (too few
    /// rows, or regressors that do not span R^p in f64) is left out of the
    /// joint fit and reported in [`ThetaEstimate::skipped`]; the fit fails
    /// only when the episodes left no longer identify theta.
    pub fn estimate_theta(&self) -> Result<ThetaEstimate, AlgorithmError> {
        let (p, r) = (self.p, self.r);
        let q = p + r;
        let mut closed_loops = Vec::with_capacity(self.cfg.episodes);
        let mut used = Vec::with_capacity(self.cfg.episodes);
        let mut skipped = Vec::new();
        let mut first_error = None;
        for (i, ep) in self.episodes.iter().enumerate() {
            match ep.ls.solve() {
                Ok(d) => {
                    closed_loops.push(d);
                    used.push(i);
                }
                Err(source) => {
                    let err = AlgorithmError::EpisodeFit {
                        episode: i,
                        used: ep.ls.rows(),
                        dropped: ep.dropped_growth + ep.dropped_nonfinite,
                        source,
                    };
                    first_error.get_or_insert_with(|| err.clone());
                    skipped.push((i, err));
                }
            }
        }
        let min_k = min_episodes(p, r);
        if used.len() < min_k {
            return Err(
                first_error.unwrap_or(AlgorithmError::JointRankDeficient { rank: 0, needed: q })
            );
        }
        let gains: Vec<&DMatrix<f64>> = used.iter().map(|&i| &self.gains[i]).collect();
        let theta_hat = joint_theta(&gains, &closed_loops, p, r)?;
        Ok(ThetaEstimate {
            theta_hat,
            closed_loops,
            used,
            skipped,
        })
    }
}

/// The joint fit of theta: solves `theta [I; L_i] = D_i` for all i in least
/// squares (an SVD of the stacked `[I; L_i]'`, with a rank check), given the
/// gains `L_i` (r x p) and the fitted closed loops `D_i` (p x p).
pub(crate) fn joint_theta(
    gains: &[&DMatrix<f64>],
    closed_loops: &[DMatrix<f64>],
    p: usize,
    r: usize,
) -> Result<DMatrix<f64>, AlgorithmError> {
    let q = p + r;
    let k = closed_loops.len();
    // theta M = D with M = [[I; L_1] .. [I; L_k]] (q x kp): solve M' theta' = D'.
    let mut mt = DMatrix::zeros(k * p, q);
    let mut dt = DMatrix::zeros(k * p, p);
    for (row, (g, d)) in gains.iter().zip(closed_loops).enumerate() {
        mt.view_mut((row * p, 0), (p, p)).fill_with_identity();
        mt.view_mut((row * p, p), (p, r)).copy_from(&g.transpose());
        dt.view_mut((row * p, 0), (p, p)).copy_from(&d.transpose());
    }
    let svd = nalgebra::linalg::SVD::try_new(mt, true, true, f64::EPSILON, 10_000)
        .ok_or(AlgorithmError::JointRankDeficient { rank: 0, needed: q })?;
    let smax = svd.singular_values.max();
    let tol = smax * (k * p) as f64 * f64::EPSILON * 16.0;
    let rank = svd.rank(tol);
    if rank < q {
        return Err(AlgorithmError::JointRankDeficient { rank, needed: q });
    }
    let theta_t = svd
        .solve(&dt, tol)
        .map_err(|_| AlgorithmError::JointRankDeficient { rank, needed: q })?;
    Ok(theta_t.transpose())
}

/// The joint fit of theta and what went into it.
#[derive(Debug, Clone)]
pub struct ThetaEstimate {
    /// theta_hat = [A_hat, B_hat].
    pub theta_hat: DMatrix<f64>,
    /// The fitted `D_i` of the episodes in `used`, in order.
    pub closed_loops: Vec<DMatrix<f64>>,
    /// Episodes whose `D_i` entered the joint fit.
    pub used: Vec<usize>,
    /// Episodes left out, with the reason.
    pub skipped: Vec<(usize, AlgorithmError)>,
}
