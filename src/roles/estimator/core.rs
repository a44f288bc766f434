//! What the estimator's loop and its cores share: the options, the
//! report (built once at the end), the tallies the loop keeps while it runs
//! ([`Counters`], saved in every checkpoint), and the trait both learners'
//! pure cores implement ([`EstimatorCore`]): the one loop
//! ([`super::drive`]) and the replay ([`crate::replay`]) drive either.

use std::time::Duration;

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::checkpoint::{Checkpoint, Restorable};
pub use super::counters::Counters;
use super::wire::{PairUse, Regime, WireGain};
use crate::algorithm::{LearnerConfig, Method};
use crate::outcome::Outcome;
use crate::protocol::StateMsg;
use crate::roles::{RateLimitedLog, RoleError};

/// How the estimator runs.
#[derive(Debug, Clone)]
pub struct EstimatorOptions {
    pub loop_name: String,
    pub method: Method,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    /// Exploration, estimator and commit rule; `paper/two-stage/schedule`
    /// runs this module's loop, bounded exploration [`super::bounded`].
    pub strategy: crate::learn::Strategy,
    pub seed: u64,
    pub settle_steps: u64,
    /// Steps between the first sample seen and the first episode (0: auto).
    pub lead_steps: u64,
    /// Steps between the last exploration sample and the step the learned
    /// gain is scheduled for (0: auto, 2 ms worth of steps, at least 1),
    /// so the fit has time to finish and the switch lands on schedule.
    pub switch_delay_steps: u64,
    /// The plant's noise level per coordinate; `None`: learned from its
    /// states before exploration (bounded learner; the paper's takes 1).
    pub noise_floor: Option<f64>,
    /// The plant's limits (bounded learner: episodes end before a state
    /// limit, saturated inputs are fitted clipped, as applied).
    pub limits: crate::learn::Limits,
    /// LQR cost `(Q, R)` of the learned gain. `explicit_cost`: it was
    /// configured, and a plant of other dimensions is an error; otherwise a
    /// mismatch falls back to `Q = I, R = I` of the plant's dimensions.
    pub cost: (DMatrix<f64>, DMatrix<f64>),
    pub explicit_cost: bool,
    /// Sleep between polls of the state buffer.
    pub poll: Duration,
    pub connect_timeout: Duration,
    /// A plant silent this long is reported; after `plant_timeout` the
    /// estimator gives up ("plant_lost"). Its data is kept meanwhile.
    pub silence: Duration,
    pub plant_timeout: Duration,
    /// Stop ("diverged") when a state's norm exceeds this.
    pub safety_bound: f64,
    pub report: Option<std::path::PathBuf>,
    /// Checkpoint file ([`super::checkpoint`]): progress (schedule, gains
    /// drawn, the fits' sufficient statistics) is written here atomically
    /// (mode 0600) at every episode boundary and every `checkpoint_every`;
    /// a restarted estimator resumes from it if it is this user's, not
    /// writable by others, valid, younger than `plant_timeout` and matches
    /// the run. Removed when the run ends normally.
    pub state_file: Option<std::path::PathBuf>,
    pub checkpoint_every: Duration,
}

/// What the estimator learned; written as JSON.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct EstimatorReport {
    pub pid: u32,
    /// finished | stopped | fit_failed | plant_lost | diverged | error
    pub outcome: Outcome,
    /// Where the plant's limits came from: `config` (`[limits]`), `plant`
    /// (announced by the plant, protocol 3) or `none`.
    #[serde(default)]
    pub limits_source: String,
    pub error: Option<String>,
    pub method: String,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    pub p: usize,
    pub r: usize,
    /// "configured" or "identity" (Q = I, R = I).
    pub cost: String,
    pub episode_len: usize,
    /// Plant step at which episode 0 starts (first plant session).
    pub schedule_start: u64,
    /// Exploration gains L_i (r x p each, row-major rows).
    pub exploration_gains: Vec<Vec<Vec<f64>>>,
    pub sp_redraws: usize,
    pub theta_hat: Option<Vec<Vec<f64>>>,
    pub learned_gain: Option<Vec<Vec<f64>>>,
    pub riccati_k: Option<Vec<Vec<f64>>>,
    /// rho(A_hat + B_hat L(theta_hat)).
    pub estimated_rho: Option<f64>,
    pub used_rows: Vec<usize>,
    pub dropped_rows: usize,
    pub skipped_episodes: Vec<usize>,
    /// States that never arrived (gaps in the step sequence).
    pub lost_samples: u64,
    /// States that repeated or went backwards (ignored).
    pub out_of_order: u64,
    /// Pairs not fitted because their input was not the scheduled gain
    /// (deadline miss, late gain, no gain).
    pub off_schedule_pairs: u64,
    /// States whose missed input the plant replaced with the gain in
    /// force (miss policy `gain`, `STATE_FLAG_FALLBACK_INPUT`).
    #[serde(default)]
    pub fallback_pairs: u64,
    /// Of those, the pairs fed to the fit.
    #[serde(default)]
    pub fallback_fitted: u64,
    pub rejected_states: u64,
    pub rejections: std::collections::BTreeMap<String, u64>,
    /// Times the plant went silent; times it came back as a new session.
    pub plant_silences: u64,
    pub plant_restarts: u64,
    /// Step the learned gain was scheduled to apply from (last session).
    pub learned_scheduled_step: Option<u64>,
    /// Publication time of the last exploration sample x(S + k n).
    pub last_sample_ns: Option<u64>,
    /// When the estimator saw that sample.
    pub last_sample_seen_ns: Option<u64>,
    /// When the learned gain was published.
    pub learned_published_ns: Option<u64>,
    /// Time to fit theta and solve the Riccati equation.
    pub fit_ns: Option<u64>,
    /// The step whose input first used the learned gain (the state after
    /// it is the first to report the gain as applied).
    pub switch_step: Option<u64>,
    /// State norm when the learned gain was first applied, then its decay,
    /// measured from the states the plant published with that gain applied.
    pub norm_at_switch: Option<f64>,
    pub exploration_rms_norm: Option<f64>,
    pub settled_rms_norm: Option<f64>,
    pub steps_to_settle: Option<u64>,
    /// The plant's tick period, from its samples.
    pub plant_period_ns: u64,
    /// This estimator resumed a checkpoint (rows fitted before the restart).
    pub resumed_from_checkpoint: bool,
    /// Why the checkpoint found at start was not resumed (the run started over).
    #[serde(default)]
    pub checkpoint_refused: Option<String>,
    pub resumed_rows: usize,
    pub checkpoints_written: u64,
    pub samples: u64,
    /// The plant's timing as the service sees it (telemetry, missed flags).
    #[serde(default)]
    pub plant_timing: crate::roles::telemetry::PlantTiming,
    pub cpu_time_ns: u64,
    pub wall_time_ns: u64,
    pub cleaned_dead_nodes: u64,
    /// `exploration/estimator/commit` of the learner.
    #[serde(default)]
    pub strategy: String,
    /// Bounded learner: its final phase (learned, fit_failed, exploring, recovering).
    #[serde(default)]
    pub phase: Option<String>,
    #[serde(default)]
    pub recoveries: usize,
    #[serde(default)]
    pub refits: usize,
    #[serde(default)]
    pub extensions: usize,
    #[serde(default)]
    pub exploration_episodes: usize,
    /// Largest state norm seen under exploration and recovery gains.
    #[serde(default)]
    pub peak_norm: Option<f64>,
    /// Pooled fit: the 99 % quantile of the sampled rho(A_s + B_s L_hat).
    #[serde(default)]
    pub confidence_rho: Option<f64>,
    /// It was below the margin (false: committed at the budget).
    #[serde(default)]
    pub confident: Option<bool>,
    /// The noise level per coordinate the learner's thresholds used, and
    /// where it came from (`configured`, `learned`).
    #[serde(default)]
    pub noise_floor: Option<f64>,
    #[serde(default)]
    pub noise_source: String,
    /// The learner's thresholds in the plant's units, in words.
    #[serde(default)]
    pub thresholds: Option<String>,
    /// Pairs whose input was at a limit (fitted with the clipped input).
    #[serde(default)]
    pub saturated_rows: usize,
    /// Exploration episodes ended early because a state limit was near.
    #[serde(default)]
    pub limit_stops: usize,
    /// The plant ended the run itself: why (`plant_terminated`).
    #[serde(default)]
    pub terminated: Option<String>,
    /// RMS of ||x|| over the states before the first exploration gain
    /// applied: the plant's own level, the settle verdict's reference.
    #[serde(default)]
    pub pre_exploration_rms_norm: Option<f64>,
    /// Did the state settle at the steady-state level the fit predicts
    /// (the Lyapunov equation of the learned closed loop and the fit's
    /// residual noise)? `None` before the switch.
    #[serde(default)]
    pub settle: Option<crate::settle::SettleVerdict>,
}

impl EstimatorOptions {
    /// The learner's configuration of these options.
    pub fn learner_config(&self) -> LearnerConfig {
        LearnerConfig {
            method: self.method,
            episodes: self.episodes,
            sigma: self.sigma,
            horizon: self.horizon,
            noise_floor: self.noise_floor.unwrap_or(1.0),
        }
    }
}

/// What one state meant, for the loop.
#[derive(Debug, Clone, PartialEq)]
pub struct Reaction {
    /// Gains to publish now, in order.
    pub send: Vec<WireGain>,
    /// A repeat or a step back: nothing else to do with it.
    pub ignored: bool,
    /// The pair ending at this state, if there was one.
    pub pair: Option<PairUse>,
    pub regime: Regime,
    /// Write a checkpoint now (a gain was decided that a restarted
    /// estimator must know).
    pub checkpoint: bool,
}

/// How a core starts: the run's settings and the plant's first state.
pub struct Start<'a> {
    pub opts: &'a EstimatorOptions,
    pub first: &'a StateMsg,
    /// The LQR cost `(Q, R)` of the learned gain.
    pub cost: (DMatrix<f64>, DMatrix<f64>),
    /// The plant's limits: the config's `[limits]`, else the ones the
    /// plant announced, else none.
    pub limits: crate::learn::Limits,
}

/// What a learner tells a monitor while it runs ([`EstimatorCore::live`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LiveStatus {
    /// A [`crate::protocol::StatusMsg`] phase code.
    pub phase: u32,
    pub episode: u32,
    pub rows: u64,
    pub confidence_rho: Option<f64>,
    pub estimated_rho: Option<f64>,
    pub predicted_rms_norm: Option<f64>,
}

/// The pure core of one learner, as the loop drives it: no I/O, no
/// sleeping; it may log and read the clock for the report's timestamps.
pub trait EstimatorCore: Sized {
    /// What its checkpoint holds.
    type Saved: Restorable;

    /// Its default lead: exploration starts this long after the first
    /// state (`--lead-steps` overrides it).
    const LEAD: super::wire::LeadDefault;

    /// A fresh run, or (`resumed`: a checkpoint of this run, already
    /// trusted) the run resumed, with the gains to send at once.
    fn start(
        s: &Start<'_>,
        resumed: Option<Checkpoint<Self::Saved>>,
        counters: &mut Counters,
    ) -> Result<(Self, Vec<WireGain>), RoleError>;

    /// Decides on one valid, non-final state within the safety bound:
    /// session changes, arrival, the pair, the gains to send. Counts and
    /// logs what it saw in `counters` and `log`.
    fn on_state(
        &mut self,
        msg: &StateMsg,
        counters: &mut Counters,
        log: &mut RateLimitedLog,
    ) -> Reaction;

    /// The outcome when the plant ends the run (its STOP state).
    fn stop_outcome(&self) -> Outcome;

    /// Whether a checkpoint is due for a reason of the core's own (the
    /// paper's schedule: an episode boundary); it remembers that it was
    /// asked.
    fn checkpoint_due(&mut self) -> bool;

    /// How long the loop sleeps between polls: `poll`, or shorter while a
    /// decision is near. `latest` is the (timestamp, step) of the last
    /// state, `period` the plant's tick, `silent` a plant gone quiet.
    fn nap(&self, poll: Duration, latest: (u64, u64), period: u64, silent: bool) -> Duration;

    /// What the checkpoint saves now.
    fn saved(&self) -> Self::Saved;

    /// Rows fitted so far (a resumed core's: the report's `resumed_rows`).
    fn fitted_rows(&self) -> usize;

    /// The learner's state as a monitor sees it (the status service):
    /// phase, episode, rows and the fit's figures so far.
    fn live(&self) -> LiveStatus;

    /// The learner's part of the report (phase, gains, fit), at the end;
    /// returns the steady-state RMS norm the fit predicts, if it has one.
    fn fill_report(&self, report: &mut EstimatorReport) -> Option<f64>;
}

impl EstimatorReport {
    /// The loop's tallies into the report (at the end of the run).
    pub fn take_counters(&mut self, c: &Counters) {
        self.samples = c.samples;
        self.lost_samples = c.lost_samples;
        self.out_of_order = c.out_of_order;
        self.off_schedule_pairs = c.off_schedule_pairs;
        self.fallback_pairs = c.fallback_pairs;
        self.fallback_fitted = c.fallback_fitted;
        self.rejected_states = c.rejected_states;
        self.plant_silences = c.plant_silences;
        self.plant_restarts = c.plant_restarts;
        self.checkpoints_written = c.checkpoints_written;
        self.schedule_start = c.schedule_start;
        self.switch_step = c.switch_step;
        self.learned_scheduled_step = c.learned_scheduled_step;
        self.last_sample_ns = c.last_sample_ns;
        self.last_sample_seen_ns = c.last_sample_seen_ns;
        self.learned_published_ns = c.learned_published_ns;
        self.fit_ns = c.fit_ns;
        self.peak_norm = (c.peak > 0.0).then_some(c.peak);
        self.terminated = c.terminated.clone();
    }
}
