//! Command-line options shared by the launcher and the three processes
//! (clap): a config file plus flags that override it.

use std::path::PathBuf;

use crate::algorithm::Method;
use crate::config::{ConfigError, CpuIdle, LoopConfig, MissPolicy, Overrun, WaitStrategy};

/// A setting that is on or off (`--rt on|off`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Switch {
    On,
    Off,
}

/// Options every loop process and the launcher understand.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct LoopArgs {
    /// Loop name: the namespace of this loop's iceoryx2 services.
    #[arg(long = "loop")]
    pub loop_name: Option<String>,
    /// iceoryx2 domain: processes see only services of their own domain
    /// (iceoryx2's global prefix becomes `NAME_`); default: iceoryx2's own.
    #[arg(long)]
    pub domain: Option<String>,
    /// Loop configuration file (TOML); flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// System file for the simulated plant (instead of `[system]` in the config).
    #[arg(long)]
    pub system: Option<PathBuf>,
    /// Plant tick rate in Hz.
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// How processes wait for samples.
    #[arg(long, value_enum)]
    pub wait: Option<WaitStrategy>,
    /// Input the plant applies when u(t) misses its deadline: `gain` (the
    /// default) the controller's rule with the gain in force, computed by
    /// the plant itself; `hold` the last input; `zero`.
    #[arg(long, value_enum)]
    pub miss_policy: Option<MissPolicy>,
    /// After the plant was descheduled past whole ticks: skip them (keep
    /// the grid, count them) or catch up (publish the owed ticks back to back).
    #[arg(long, value_enum)]
    pub overrun: Option<Overrun>,
    /// Real-time setup for the plant and the controller (on by default):
    /// lock memory (mlockall) and SCHED_FIFO for a process that does not
    /// busy-poll; what the system refuses is reported, not fatal. `--rt`
    /// alone means on; `--rt off` runs them as ordinary processes.
    #[arg(long, value_enum, value_name = "on|off", num_args = 0..=1, default_missing_value = "on")]
    pub rt: Option<Switch>,
    /// What idle CPUs do while the loop runs: poll (a PM QoS request of
    /// 0 us wake-up latency, so sleeping processes wake on time; costs
    /// power) or sleep (the kernel's idle states).
    #[arg(long, value_enum)]
    pub cpu_idle: Option<CpuIdle>,
    /// Steps to keep running after the learned gain is applied.
    #[arg(long)]
    pub settle_steps: Option<u64>,
    /// Seed of the run (plant noise and exploration draws).
    #[arg(long)]
    pub seed: Option<u64>,
    /// SF or SP.
    #[arg(long)]
    pub method: Option<Method>,
    /// Number of episodes k.
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Standard deviation of the random gains (SF) or parameters (SP).
    #[arg(long)]
    pub sigma: Option<f64>,
    /// Exploration horizon T (episodes of floor(T/k) steps).
    #[arg(long)]
    pub horizon: Option<usize>,
    /// Exploration: paper (k equal episodes), bounded (episodes end at
    /// --peak-bound, recovery in between) or subspace (only the growing
    /// directions are learned: plants of many states, few unstable modes).
    #[arg(long)]
    pub exploration: Option<crate::learn::Exploration>,
    /// Estimator: two-stage (the paper's) or pooled.
    #[arg(long)]
    pub estimator: Option<crate::learn::Estimator>,
    /// Commit rule: schedule (after k episodes) or confidence (bounded + pooled).
    #[arg(long)]
    pub commit: Option<crate::learn::Commit>,
    /// Bounded exploration: peak bound P on ||x||, relative to the noise level.
    #[arg(long)]
    pub peak_bound: Option<f64>,
    /// Steps from the estimator's first sample to the first episode
    /// (default: 10 ms worth, at least 2; the paper's schedule 20 ms, at least 10): how far ahead gains are sent.
    #[arg(long)]
    pub lead_steps: Option<u64>,
    /// Steps from the last exploration sample to the learned gain's
    /// scheduled step (default: 2 ms worth, at least 1). Raise it on a
    /// loaded machine so the fit is published before its step comes.
    #[arg(long)]
    pub switch_delay_steps: Option<u64>,
    /// The plant stops ("diverged") when ||x|| exceeds this.
    #[arg(long)]
    pub safety_bound: Option<f64>,
    /// The controller stops ("diverged") when ||u|| would exceed this.
    #[arg(long)]
    pub input_bound: Option<f64>,
    /// Seconds to wait for peers.
    #[arg(long)]
    pub connect_timeout: Option<f64>,
    /// Seconds the controller and estimator wait for a silent plant to return.
    #[arg(long)]
    pub plant_timeout: Option<f64>,
}

impl LoopArgs {
    /// The config file (or defaults) with every given flag applied, validated.
    pub fn resolve(&self) -> Result<LoopConfig, ConfigError> {
        let mut c = LoopConfig::load(self.config.as_deref())?;
        if let Some(v) = &self.loop_name {
            c.loop_name = v.clone();
        }
        if let Some(v) = &self.domain {
            c.domain = Some(v.clone());
        }
        if let Some(v) = &self.system {
            c.system_file = Some(v.clone());
            c.system = None;
        }
        if let Some(v) = self.rate_hz {
            c.rate_hz = v;
        }
        if let Some(v) = self.wait {
            c.wait = v;
        }
        if let Some(v) = self.miss_policy {
            c.miss_policy = v;
        }
        if let Some(v) = self.overrun {
            c.overrun = v;
        }
        if let Some(v) = self.rt {
            c.rt = v == Switch::On;
        }
        if let Some(v) = self.cpu_idle {
            c.cpu_idle = v;
        }
        if let Some(v) = self.settle_steps {
            c.settle_steps = v;
        }
        if let Some(v) = self.seed {
            c.seed = v;
        }
        if let Some(v) = self.method {
            c.estimator.method = v;
        }
        if let Some(v) = self.episodes {
            c.estimator.episodes = v;
        }
        if let Some(v) = self.sigma {
            c.estimator.sigma = v;
        }
        if let Some(v) = self.horizon {
            c.estimator.horizon = v;
        }
        if let Some(v) = self.lead_steps {
            c.estimator.lead_steps = v;
        }
        if let Some(v) = self.exploration {
            c.estimator.exploration = v;
            if v == crate::learn::Exploration::Paper {
                // The paper's schedule goes with its fit and commit unless
                // those are given too.
                c.estimator.fit = crate::learn::Estimator::TwoStage;
                c.estimator.commit = crate::learn::Commit::Schedule;
            }
        }
        if let Some(v) = self.estimator {
            c.estimator.fit = v;
        }
        if let Some(v) = self.commit {
            c.estimator.commit = v;
        }
        if let Some(v) = self.peak_bound {
            c.estimator.peak_bound = v;
        }
        if let Some(v) = self.switch_delay_steps {
            c.estimator.switch_delay_steps = v;
        }
        if let Some(v) = self.safety_bound {
            c.safety_bound = v;
        }
        if let Some(v) = self.input_bound {
            c.input_bound = v;
        }
        if let Some(v) = self.connect_timeout {
            c.connect_timeout_s = v;
        }
        if let Some(v) = self.plant_timeout {
            c.plant_timeout_s = v;
        }
        c.validate()?;
        Ok(c)
    }
}

/// `stabilizer-plant` / `stabilizer plant`.
#[derive(Debug, Clone, clap::Args)]
pub struct PlantArgs {
    #[command(flatten)]
    pub common: LoopArgs,
    /// Stop after this many steps even without a final input.
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Subscribers (controller + estimator) to wait for before the first tick.
    #[arg(long, default_value_t = 2)]
    pub min_subscribers: usize,
    /// Write every step (step, time, x, u, gain, episode, latency) to this CSV.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Write the JSON report here at the end.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Pin this process to one CPU (default: let the scheduler place it).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Sleep until this many microseconds before each tick, then spin.
    #[arg(long, default_value_t = 150)]
    pub wake_margin_us: u64,
    /// Adaptive: spin this many microseconds for u(t) before an event wait.
    #[arg(long, default_value_t = 50)]
    pub spin_budget_us: u64,
}

/// `stabilizer-controller` / `stabilizer controller`.
#[derive(Debug, Clone, clap::Args)]
pub struct ControllerArgs {
    #[command(flatten)]
    pub common: LoopArgs,
    /// Write the JSON report here at the end.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Pin this process to one CPU (default: let the scheduler place it).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Adaptive: wake this many microseconds before the next state is due.
    #[arg(long, default_value_t = 150)]
    pub wake_margin_us: u64,
    /// Adaptive: spin this many microseconds past the due time before an event wait.
    #[arg(long, default_value_t = 100)]
    pub late_budget_us: u64,
}

/// `stabilizer-estimator` / `stabilizer estimator`.
#[derive(Debug, Clone, clap::Args)]
pub struct EstimatorArgs {
    #[command(flatten)]
    pub common: LoopArgs,
    /// Write the JSON report here at the end.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Pin this process to one CPU (default: let the scheduler place it).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Checkpoint file to write progress to and resume from (default:
    /// LOOP.estimator-state.json in $XDG_RUNTIME_DIR/stabilizer, else in
    /// $TMPDIR/stabilizer-UID). Resumed only if it is a regular file owned
    /// by you, not writable by group or others, and valid.
    #[arg(long)]
    pub state_file: Option<PathBuf>,
    /// Milliseconds between polls of the state buffer.
    #[arg(long, default_value_t = 1.0)]
    pub poll_ms: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        common: LoopArgs,
    }

    fn resolve(args: &[&str]) -> LoopConfig {
        let cli = Cli::try_parse_from(std::iter::once("t").chain(args.iter().copied())).unwrap();
        cli.common.resolve().unwrap()
    }

    #[test]
    fn rt_is_on_unless_turned_off_and_a_bare_flag_means_on() {
        assert!(resolve(&[]).rt);
        assert!(resolve(&["--rt"]).rt);
        assert!(resolve(&["--rt", "on"]).rt);
        assert!(!resolve(&["--rt", "off"]).rt);
        assert!(!resolve(&["--rt=off", "--cpu-idle", "sleep"]).rt);
        assert_eq!(resolve(&["--cpu-idle", "sleep"]).cpu_idle, CpuIdle::Sleep);
        assert!(Cli::try_parse_from(["t", "--rt", "maybe"]).is_err());
    }
}
