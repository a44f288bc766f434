//! The live loop's configuration file (TOML), shared by the launcher and the
//! three processes. Every key is optional; command-line flags override it.
//!
//! ```toml
//! loop = "lab1"          # namespace of the loop's services
//! rate_hz = 1000.0       # plant tick rate
//! wait = "adaptive"      # spin | event | adaptive
//! miss_policy = "gain"   # gain | hold | zero: input used when u(t) misses its deadline
//! overrun = "catch-up"   # catch-up | skip: after a stall past whole ticks
//! rt = true              # plant and controller: mlockall + SCHED_FIFO (not for a busy-polling process)
//! cpu_idle = "poll"      # poll | sleep: idle CPUs poll while the loop runs (PM QoS 0 us)
//! settle_steps = 1000    # steps to keep running after the learned gain is applied
//! seed = 1
//! safety_bound = 1e100   # the plant stops ("diverged") when ||x|| exceeds it
//! input_bound = 1e100    # the controller stops ("diverged") when ||u|| would exceed it
//!
//! [estimator]
//! method = "sf"          # sf | sp
//! episodes = 4           # k
//! sigma = 1.0
//! horizon = 200          # T
//! exploration = "bounded" # bounded (episodes end at peak_bound, recovery between) | paper
//! fit = "pooled"         # pooled | two-stage (the --estimator flag)
//! commit = "confidence"  # confidence (bounded + pooled only) | schedule
//! peak_bound = 1000.0    # bounded: P, relative to the noise level
//!
//! [faults]               # deliberate faults, for testing the reports (off by default)
//! controller_delay_us = 0     # the controller delays its input by this much...
//! controller_delay_every = 0  # ...on every n-th state
//! controller_drop_every = 0   # the controller drops the input of every n-th state (2: half)
//!
//! [system]               # the simulated plant; same keys as a system file
//! a = [[...]]            # (or `system_file = "path.toml"` at top level)
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::algorithm::Method;
use crate::system::{System, SystemError};

/// How a process waits for its next sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum WaitStrategy {
    /// Busy-poll: lowest latency, one core per waiting process.
    Spin,
    /// Block on iceoryx2 events: no CPU while idle, a wake-up per hop.
    Event,
    /// Sleep until shortly before the sample is due, spin, then fall back to
    /// an event wait if it is late.
    Adaptive,
}

impl WaitStrategy {
    pub fn name(self) -> &'static str {
        match self {
            WaitStrategy::Spin => "spin",
            WaitStrategy::Event => "event",
            WaitStrategy::Adaptive => "adaptive",
        }
    }
}

/// What idle CPUs do while the loop runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum CpuIdle {
    /// Hold a PM QoS request of 0 us CPU wake-up latency: idle CPUs poll
    /// instead of halting, so the sleeping controller and plant wake on
    /// time (on a VM a halted CPU wakes hundreds of microseconds late in
    /// 1-3 % of wake-ups). Costs power, not process CPU time. Needs write
    /// access to /dev/cpu_dma_latency; refused is reported, not fatal.
    Poll,
    /// Leave the CPUs' idle states to the kernel.
    Sleep,
}

impl CpuIdle {
    pub fn name(self) -> &'static str {
        match self {
            CpuIdle::Poll => "poll",
            CpuIdle::Sleep => "sleep",
        }
    }
}

/// What the plant applies when `u(t)` misses its deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum MissPolicy {
    /// Hold the last input received.
    Hold,
    /// Apply u = 0.
    Zero,
    /// Apply the controller's rule itself: `u = L x(t) + dither` with the
    /// gain in force for the step (the plant keeps the estimator's gain
    /// schedule; [`crate::fallback`]); u = 0 before the first gain.
    Gain,
}

/// What the plant does after it was descheduled past whole ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Overrun {
    /// Keep the tick grid: the ticks that passed are stepped with the miss
    /// policy's input without publishing (the plant evolves as a physical
    /// one would), counted as skipped, and the next state is published on
    /// the next tick of the grid. No burst.
    Skip,
    /// Publish every owed tick back to back until the loop is on time again
    /// (a burst of states at the rate the loop can take).
    CatchUp,
}

impl Overrun {
    pub fn name(self) -> &'static str {
        match self {
            Overrun::Skip => "skip",
            Overrun::CatchUp => "catch-up",
        }
    }
}

/// `[estimator]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorSection {
    pub method: Method,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    /// Steps between the estimator's first sample and the first episode
    /// (0: automatic; bounded exploration: 10 ms worth of steps, at least
    /// 2, since an unstable plant drifts under the zero input of the lead;
    /// the paper's schedule: 20 ms worth, at least 10).
    pub lead_steps: u64,
    /// Steps from the last exploration sample to the learned gain's
    /// scheduled step (0: automatic, 2 ms worth of steps, at least 1).
    pub switch_delay_steps: u64,
    /// How the learner explores, fits and commits ([`crate::learn`]).
    pub exploration: crate::learn::Exploration,
    pub fit: crate::learn::Estimator,
    pub commit: crate::learn::Commit,
    pub peak_bound: f64,
    /// The plant's noise level (standard deviation of each component) the
    /// learner's thresholds scale with. Unset: the built-in plant's
    /// `noise_std`; for an external plant, learned from its states before
    /// exploration ([`crate::learn::estimate_noise_floor`]).
    pub noise_std: Option<f64>,
}

impl EstimatorSection {
    /// The learner's strategy.
    pub fn strategy(&self) -> crate::learn::Strategy {
        crate::learn::Strategy {
            exploration: self.exploration,
            estimator: self.fit,
            commit: self.commit,
            peak_bound: self.peak_bound,
            ..crate::learn::Strategy::paper()
        }
    }
}

impl Default for EstimatorSection {
    fn default() -> Self {
        EstimatorSection {
            method: Method::Sf,
            episodes: 4,
            sigma: 1.0,
            horizon: 200,
            lead_steps: 0,
            switch_delay_steps: 0,
            // The live default: the learner for real hardware (the sweep's
            // default stays the paper's).
            exploration: crate::learn::Exploration::Bounded,
            fit: crate::learn::Estimator::Pooled,
            commit: crate::learn::Commit::Confidence,
            peak_bound: crate::learn::DEFAULT_PEAK_BOUND,
            noise_std: None,
        }
    }
}

/// `[faults]` section: deliberate faults, for testing what the reports
/// say about them (timing accounting, miss policy). All off by default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultSection {
    /// The controller waits this many microseconds before publishing the
    /// input of every `controller_delay_every`-th state (0: never).
    pub controller_delay_us: u64,
    pub controller_delay_every: u64,
    /// The controller never publishes the input of every n-th state (2:
    /// half of them; 0: none): the plant misses those steps and applies
    /// its miss policy. The run's final input is never dropped.
    pub controller_drop_every: u64,
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    #[serde(rename = "loop")]
    pub loop_name: String,
    /// iceoryx2 domain (global prefix) of the loop's processes; `None`:
    /// iceoryx2's default domain.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub domain: Option<String>,
    pub rate_hz: f64,
    pub wait: WaitStrategy,
    pub miss_policy: MissPolicy,
    /// After a stall past whole ticks: skip them or catch up.
    pub overrun: Overrun,
    /// Real-time setup of the plant and the controller (default on):
    /// mlockall and SCHED_FIFO for a process that does not busy-poll (what
    /// the system refuses is reported, not fatal).
    pub rt: bool,
    /// What idle CPUs do while the loop runs.
    pub cpu_idle: CpuIdle,
    pub settle_steps: u64,
    pub seed: u64,
    pub safety_bound: f64,
    /// The controller stops ("diverged") when ||u|| would exceed it.
    pub input_bound: f64,
    /// Seconds a process waits for its peers before giving up.
    pub connect_timeout_s: f64,
    /// A plant that sends nothing for this many milliseconds is reported silent.
    pub silence_ms: f64,
    /// Seconds the controller and estimator wait for a silent plant to return.
    pub plant_timeout_s: f64,
    pub system_file: Option<PathBuf>,
    pub estimator: EstimatorSection,
    /// `[limits]`: the plant's limits in its own units ([`crate::learn::Limits`]).
    pub limits: crate::learn::Limits,
    pub faults: FaultSection,
    /// Inline system (same keys as a system file).
    pub system: Option<toml::Table>,
}

impl Default for LoopConfig {
    fn default() -> Self {
        LoopConfig {
            loop_name: "default".into(),
            domain: None,
            rate_hz: 1000.0,
            wait: WaitStrategy::Adaptive,
            miss_policy: MissPolicy::Gain,
            overrun: Overrun::CatchUp,
            rt: true,
            cpu_idle: CpuIdle::Poll,
            settle_steps: 1000,
            seed: 1,
            safety_bound: 1e100,
            input_bound: 1e100,
            connect_timeout_s: 10.0,
            silence_ms: 200.0,
            plant_timeout_s: 30.0,
            system_file: None,
            estimator: EstimatorSection::default(),
            limits: crate::learn::Limits::default(),
            faults: FaultSection::default(),
            system: None,
        }
    }
}

/// Errors of the configuration file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("config file {path} is not valid: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config: {0}")]
    Invalid(String),
    #[error("config: in the system: {0}")]
    System(#[from] SystemError),
    #[error("config: [estimator]: {0}")]
    Learner(#[from] crate::algorithm::AlgorithmError),
}

impl LoopConfig {
    /// Loads `path`, or the defaults when `None`.
    pub fn load(path: Option<&Path>) -> Result<Self, ConfigError> {
        let Some(path) = path else {
            return Ok(LoopConfig::default());
        };
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut cfg: LoopConfig = toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        // A relative system_file is relative to the config file.
        if let (Some(f), Some(dir)) = (&cfg.system_file, path.parent()) {
            if f.is_relative() {
                cfg.system_file = Some(dir.join(f));
            }
        }
        Ok(cfg)
    }

    /// Checks the values that do not need the system.
    pub fn validate(&self) -> Result<(), ConfigError> {
        crate::protocol::validate_loop_name(&self.loop_name)
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        if let Some(d) = &self.domain {
            crate::transport::validate_domain(d)
                .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0 && self.rate_hz <= 1e6) {
            return Err(ConfigError::Invalid(format!(
                "rate_hz = {} must be in (0, 1e6]",
                self.rate_hz
            )));
        }
        if !(self.input_bound.is_finite() && self.input_bound > 0.0) {
            return Err(ConfigError::Invalid(format!(
                "input_bound = {} must be a finite number > 0",
                self.input_bound
            )));
        }
        if !(self.safety_bound.is_finite() && self.safety_bound > 0.0) {
            return Err(ConfigError::Invalid(format!(
                "safety_bound = {} must be a finite number > 0",
                self.safety_bound
            )));
        }
        if !(self.connect_timeout_s.is_finite() && self.connect_timeout_s > 0.0) {
            return Err(ConfigError::Invalid(format!(
                "connect_timeout_s = {} must be > 0",
                self.connect_timeout_s
            )));
        }
        for (name, v) in [
            ("silence_ms", self.silence_ms),
            ("plant_timeout_s", self.plant_timeout_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::Invalid(format!("{name} = {v} must be > 0")));
            }
        }
        if self.system.is_some() && self.system_file.is_some() {
            return Err(ConfigError::Invalid(
                "give either [system] or system_file, not both".into(),
            ));
        }
        if let Some(v) = self.estimator.noise_std
            && !(v.is_finite() && v > 0.0)
        {
            return Err(ConfigError::Invalid(format!(
                "[estimator] noise_std = {v} must be a finite number > 0 (leave it out to learn it from the plant's data)"
            )));
        }
        self.limits
            .check_values()
            .map_err(|e| ConfigError::Invalid(format!("[limits] {e}")))?;
        Ok(())
    }

    /// The estimator's settings as the [`crate::algorithm::Learner`] takes
    /// them, with the noise level of `system`.
    pub fn learner_config(&self, noise_floor: f64) -> crate::algorithm::LearnerConfig {
        crate::algorithm::LearnerConfig {
            method: self.estimator.method,
            episodes: self.estimator.episodes,
            sigma: self.estimator.sigma,
            horizon: self.estimator.horizon,
            noise_floor,
        }
    }

    /// Everything a run can check before it starts a process: the values
    /// ([`Self::validate`]), the system (the file read and validated), and
    /// that the estimator can learn with these settings (`k >= 1 +
    /// ceil(r/p)`, `T >= k`, `sigma > 0`). With `dims_known = false` (an
    /// external plant and no configured system) the plant's dimensions are
    /// not known yet and only what holds for every plant is checked.
    /// Returns the system.
    pub fn validate_for_run(&self, dims_known: bool) -> Result<System, ConfigError> {
        self.validate()?;
        self.estimator
            .strategy()
            .validate()
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        if self.estimator.exploration == crate::learn::Exploration::Paper
            && self.estimator.fit == crate::learn::Estimator::Pooled
        {
            return Err(ConfigError::Invalid(
                "the live loop runs the paper's schedule with its two-stage fit; the pooled estimator needs exploration = \"bounded\" (--exploration bounded); `stabilizer sweep` compares paper + pooled offline".into(),
            ));
        }
        if self.estimator.method == Method::Ce {
            return Err(ConfigError::Invalid(
                "method = \"ce\" (certainty equivalence with white-noise input) is a baseline of `stabilizer sweep` only; the live loop runs `sf` or `sp`".into(),
            ));
        }

        let system = self.system()?;
        if dims_known {
            crate::protocol::check_dims(system.p(), system.r_dim()).map_err(|e| {
                ConfigError::Invalid(format!(
                    "the system does not fit the wire: {e}; reduce the model, or split it into loops"
                ))
            })?;
        }
        let dims = dims_known.then(|| (system.p(), system.r_dim()));
        self.learner_config(system.noise_std).validate(dims)?;
        Ok(system)
    }

    /// The plant's system: inline `[system]`, `system_file`, or the paper's.
    pub fn system(&self) -> Result<System, ConfigError> {
        if let Some(t) = &self.system {
            let text = toml::to_string(t).map_err(|e| ConfigError::Invalid(e.to_string()))?;
            return Ok(System::from_toml_str(&text)?);
        }
        Ok(System::load_or_paper(self.system_file.as_deref())?)
    }

    /// Whether a system was configured (inline or as a file), as opposed to
    /// the built-in paper system used by default.
    pub fn has_explicit_system(&self) -> bool {
        self.system.is_some() || self.system_file.is_some()
    }

    /// Tick period in nanoseconds.
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.rate_hz).round().max(1.0) as u64
    }

    /// Serializes back to TOML (the launcher hands one file to all children).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_rejects_unknown_keys() {
        let mut c = LoopConfig::default();
        c.estimator.method = Method::Sp;
        c.system = Some(toml::from_str(&System::paper().to_toml()).unwrap());
        let back: LoopConfig = toml::from_str(&c.to_toml()).unwrap();
        assert_eq!(back, c);
        assert_eq!(back.system().unwrap(), System::paper());
        assert!(toml::from_str::<LoopConfig>("bogus = 1").is_err());
        let bad = LoopConfig {
            rate_hz: -1.0,
            ..LoopConfig::default()
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn the_default_is_the_real_time_fast_path_and_each_part_can_be_turned_off() {
        let d = LoopConfig::default();
        assert!(d.rt, "mlockall + SCHED_FIFO by default");
        assert_eq!(d.cpu_idle, CpuIdle::Poll);
        assert_eq!(d.wait, WaitStrategy::Adaptive);
        let off: LoopConfig = toml::from_str("rt = false\ncpu_idle = \"sleep\"").unwrap();
        assert!(!off.rt);
        assert_eq!(off.cpu_idle, CpuIdle::Sleep);
        let err = toml::from_str::<LoopConfig>("cpu_idle = \"nap\"").unwrap_err();
        assert!(err.to_string().contains("poll"), "{err}");
    }
}
