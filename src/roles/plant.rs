//! The plant process: the simulated system as a [`Plant`] on
//! [`crate::plant_api::run`], the one fixed-rate plant loop (absolute
//! ticks, publish `x(t)`, collect `u(t)` until the deadline, step, account
//! every step's latency), with what the built-in plant adds: the safety
//! bound, the `--record` CSV, the settle metrics and the JSON report.

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{RateLimitedLog, RoleError, log};
use crate::clock::now_ns;
use crate::config::{MissPolicy, Overrun, WaitStrategy};
use crate::latency::StepLatencyReport;
use crate::math::norm2 as norm;
use crate::outcome::Outcome;
use crate::plant_api::{
    Event, OnSignal, Plant, PlantApiError, PlantConfig, PlantOutcome, Refusal, StepInput,
};
use crate::report::LatencySummary;
use crate::sim::SimPlant;
use crate::system::System;
use crate::wait::InputWaiter;

/// How the plant runs.
#[derive(Debug, Clone)]
pub struct PlantOptions {
    pub loop_name: String,
    pub period_ns: u64,
    pub wait: WaitStrategy,
    pub miss_policy: MissPolicy,
    pub overrun: Overrun,
    /// Stop after this many steps even if no final input came.
    pub max_steps: Option<u64>,
    /// Subscribers (controller + estimator) to wait for before the first tick.
    pub min_subscribers: usize,
    pub connect_timeout: Duration,
    pub seed: u64,
    /// Stop with outcome "diverged" when ||x|| exceeds this.
    pub safety_bound: f64,
    /// Write every step to this CSV.
    pub record: Option<PathBuf>,
    /// Write the JSON report here at the end.
    pub report: Option<PathBuf>,
    /// What `--rt` set up (applied before the loop started).
    pub rt: Option<crate::clock::RtSetup>,
    /// Sleep until this long before each tick, then spin.
    pub wake_margin_ns: u64,
    /// Adaptive: spin this long for u(t) before falling back to an event wait.
    pub spin_budget_ns: u64,
    /// The input limits the controller saturates at (`[limits] input`; empty:
    /// none): the fallback of miss policy `gain` clips to them too.
    pub input_limits: Vec<f64>,
}

/// What the plant saw; written as JSON.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct PlantReport {
    pub pid: u32,
    /// finished | stopped | diverged | error
    pub outcome: Outcome,
    pub error: Option<String>,
    pub p: usize,
    pub r: usize,
    pub rate_hz: f64,
    pub wait: String,
    pub miss_policy: String,
    #[serde(default)]
    pub overrun: String,
    pub steps: u64,
    /// Steps whose input did not arrive before the deadline (late + censored).
    pub deadline_misses: u64,
    /// Publication of x(t) to reception of u(t), for every published state
    /// that expected an answer: on time, late (true arrival) and censored
    /// (never answered: recorded at the deadline). `count` = all of them.
    pub latency_ns: LatencySummary,
    /// The same split by kind, with the late steps' own distribution.
    #[serde(default)]
    pub step_latency: StepLatencyReport,
    /// (latency_ns, cumulative fraction) of every step: the CDF the live
    /// run's picture draws.
    #[serde(default)]
    pub latency_cdf: Vec<(u64, f64)>,
    /// Ticks passed over after a stall (overrun policy `skip`): stepped with
    /// the miss policy's input, not published.
    #[serde(default)]
    pub skipped_ticks: u64,
    /// Missed steps whose input the plant computed itself under the gain
    /// in force (`--miss-policy gain`; published and skipped ones).
    #[serde(default)]
    pub fallback_steps: u64,
    /// Gain messages the fallback refused (wrong size, non-finite): the
    /// controller refuses and logs the same ones.
    #[serde(default)]
    pub fallback_refused_gains: u64,
    /// Actual minus scheduled tick time.
    pub tick_jitter_ns: LatencySummary,
    /// Inputs for an earlier step that matched no missed step (duplicates),
    /// discarded. A late input for a missed step is counted in
    /// `step_latency.late` instead.
    pub stale_inputs: u64,
    /// `--record` rows the writer could not keep up with (0 unless the disk
    /// fell 16 384 rows behind).
    #[serde(default)]
    pub record_rows_dropped: u64,
    /// Inputs refused by validation (see `rejections`).
    pub rejected_inputs: u64,
    pub rejections: std::collections::BTreeMap<String, u64>,
    /// First step whose input carried the learned gain.
    pub switch_step: Option<u64>,
    pub norm_at_switch: Option<f64>,
    /// RMS of ||x|| over the last tenth of the steps after the switch.
    pub settled_rms_norm: Option<f64>,
    /// RMS of ||x|| over the exploration (before the switch).
    pub exploration_rms_norm: Option<f64>,
    /// Steps after the switch until ||x|| first fell below 3x the settled RMS.
    pub steps_to_settle: Option<u64>,
    pub peak_norm: f64,
    pub final_norm: f64,
    pub cpu_time_ns: u64,
    pub wall_time_ns: u64,
    /// Timestamp (CLOCK_MONOTONIC ns) of the first tick.
    pub start_ns: u64,
    pub cleaned_dead_nodes: u64,
    /// What `--rt` applied and what the system refused.
    #[serde(default)]
    pub rt: Option<crate::clock::RtSetup>,
}

/// The built-in plant as a [`Plant`] of [`crate::plant_api::run`], the one
/// fixed-rate plant loop: the simulated system, and what its report needs
/// of the run (the norms of the settle metrics, the switch, the `--record`
/// CSV, the logs).
struct BuiltinPlant {
    sim: SimPlant,
    x0: Vec<f64>,
    rng: ChaCha8Rng,
    /// `||x(t)||` of every step, taken before it steps.
    norms: Vec<f64>,
    /// The last state the simulation returned (may be non-finite).
    last: Vec<f64>,
    first_tick_ns: u64,
    /// The first step whose input carried the learned gain, and `||x||` then.
    switch: Option<(u64, f64)>,
    misses: u64,
    skipped: u64,
    miss_policy: MissPolicy,
    rejects: RateLimitedLog,
    recorder: Option<Recorder>,
}

impl Plant for BuiltinPlant {
    fn dims(&self) -> (usize, usize) {
        (self.sim.p(), self.sim.r())
    }

    fn initial_state(&mut self) -> Vec<f64> {
        self.x0.clone()
    }

    /// One step of the simulation (it keeps the state itself); a
    /// non-finite result becomes infinity (the safety bound then stops the
    /// run as diverged).
    fn step(&mut self, x: &[f64], u: &[f64]) -> Vec<f64> {
        self.norms.push(norm(x));
        self.last = match self.sim.step_input(u, &mut self.rng) {
            Some(next) => next,
            None => vec![f64::INFINITY; x.len()],
        };
        self.last.clone()
    }

    fn observe(&mut self, event: &Event<'_>) {
        match event {
            Event::Started { first_tick_ns, .. } => self.first_tick_ns = *first_tick_ns,
            Event::Step {
                step,
                time_ns,
                x,
                u,
                input,
            } => {
                let t = time_ns.saturating_sub(self.first_tick_ns);
                self.on_step(*step, t, x, u, *input);
            }
            Event::Skipped { first_step, count } => {
                if self.skipped == 0 {
                    log(
                        "plant",
                        &format!(
                            "descheduled past {count} tick(s): skipped them (overrun skip), next state at step {}",
                            first_step + count
                        ),
                    );
                }
                self.skipped += count;
            }
            Event::Refused {
                input_step,
                reason: Refusal::Invalid(e),
            } => self.rejects.log(
                "plant",
                "invalid_input",
                &format!("refused input for step {input_step}: {e}"),
            ),
            Event::Refused {
                input_step,
                reason: Refusal::Future { now },
            } => self.rejects.log(
                "plant",
                "future_input",
                &format!("refused input for future step {input_step} (now at {now})"),
            ),
            Event::Stale { .. } => {}
        }
    }
}

impl BuiltinPlant {
    fn new(system: &System, opts: &PlantOptions, recorder: Option<Recorder>) -> Self {
        BuiltinPlant {
            sim: SimPlant::new(system),
            x0: system.x0.as_slice().to_vec(),
            rng: ChaCha8Rng::seed_from_u64(opts.seed ^ 0x0070_6c61_6e74),
            norms: Vec::new(),
            last: system.x0.as_slice().to_vec(),
            first_tick_ns: 0,
            switch: None,
            misses: 0,
            skipped: 0,
            miss_policy: opts.miss_policy,
            rejects: RateLimitedLog::default(),
            recorder,
        }
    }

    /// One decided step: its `--record` row, the switch, the miss log.
    fn on_step(&mut self, step: u64, t: u64, x: &[f64], u: &[f64], input: StepInput) {
        // The row's gain id, episode, latency and kind (0 on time, 1 missed,
        // 2 skipped, 3 missed and served by the fallback under `gain_id`).
        let (gain_id, episode, lat, kind) = match input {
            StepInput::OnTime {
                gain_id,
                episode,
                latency_ns,
                learned,
            } => {
                if learned && self.switch.is_none() {
                    self.switch = Some((step, norm(x)));
                    log("plant", &format!("learned gain applied from step {step}"));
                }
                (gain_id, episode, latency_ns, 0)
            }
            StepInput::Missed => {
                self.misses += 1;
                if self.misses <= 5 {
                    log(
                        "plant",
                        &format!(
                            "deadline miss at step {step} ({:?} policy)",
                            self.miss_policy
                        ),
                    );
                }
                (0, u32::MAX, 0, 1)
            }
            StepInput::Fallback { gain_id } => {
                self.misses += 1;
                if self.misses <= 5 {
                    log(
                        "plant",
                        &format!(
                            "deadline miss at step {step}: served with gain {gain_id} in force (gain policy)"
                        ),
                    );
                }
                (gain_id, u32::MAX, 0, 3)
            }
            StepInput::Skipped => (0, u32::MAX, 0, 2),
        };
        if let Some(rec) = self.recorder.as_mut() {
            rec.push(step, t, x, u, gain_id, episode, lat, kind);
        }
    }
}

/// Runs the plant until the final input, a signal, `max_steps`, or
/// divergence, on [`crate::plant_api::run`]; writes its report.
pub fn run_plant(system: &System, opts: &PlantOptions) -> Result<PlantReport, RoleError> {
    let (p, r) = (system.p(), system.r_dim());
    crate::protocol::check_dims(p, r)
        .map_err(|e| RoleError::Invalid(format!("the system does not fit the wire: {e}")))?;
    let recorder = match &opts.record {
        Some(path) => Some(Recorder::start(path, p, r)?),
        None => None,
    };
    let mut plant = BuiltinPlant::new(system, opts, recorder);
    log(
        "plant",
        &format!(
            "loop `{}`: waiting up to {:.0} s for a controller and {} subscriber(s)",
            opts.loop_name,
            opts.connect_timeout.as_secs_f64(),
            opts.min_subscribers
        ),
    );
    let cpu0 = crate::clock::cpu_time_ns();
    let run =
        crate::plant_api::run(&mut plant, &runner_config(opts)).map_err(|e| role_error(e, opts))?;
    let outcome = match run.outcome {
        PlantOutcome::Finished | PlantOutcome::MaxSteps => Outcome::Finished,
        PlantOutcome::Diverged => Outcome::Diverged,
        PlantOutcome::Interrupted | PlantOutcome::ControllerGone => Outcome::Stopped,
        PlantOutcome::Terminated { .. } => Outcome::PlantTerminated,
    };
    let settings = PlantReport {
        pid: std::process::id(),
        outcome,
        p,
        r,
        rate_hz: 1e9 / opts.period_ns as f64,
        wait: opts.wait.name().into(),
        miss_policy: format!("{:?}", opts.miss_policy).to_lowercase(),
        overrun: opts.overrun.name().into(),
        rt: run.rt.clone(),
        cleaned_dead_nodes: run.cleaned_dead_nodes,
        ..PlantReport::default()
    };
    if run.start_ns == 0 {
        return finish(settings, opts); // stopped before the peers came
    }
    let final_norm = norm(&plant.last);
    if run.outcome == PlantOutcome::Diverged {
        log(
            "plant",
            &format!(
                "state norm {final_norm:.3e} exceeds the safety bound {:.1e} at step {}: stopping (diverged)",
                opts.safety_bound, run.steps
            ),
        );
    }
    let mut report = PlantReport {
        steps: run.steps,
        deadline_misses: run.deadline_misses,
        latency_ns: run.step_latency.all,
        step_latency: run.step_latency,
        latency_cdf: run.latency_cdf,
        skipped_ticks: run.skipped_ticks,
        fallback_steps: run.fallback_steps,
        fallback_refused_gains: run.fallback_refused_gains,
        tick_jitter_ns: run.tick_jitter_ns,
        stale_inputs: run.stale_inputs,
        rejected_inputs: run.rejected_inputs,
        rejections: plant.rejects.counts(),
        switch_step: plant.switch.map(|(step, _)| step),
        norm_at_switch: plant.switch.map(|(_, n)| n),
        peak_norm: plant.norms.iter().copied().fold(0.0, f64::max),
        final_norm,
        cpu_time_ns: crate::clock::cpu_time_ns() - cpu0,
        wall_time_ns: now_ns() - run.start_ns,
        start_ns: run.start_ns,
        ..settings
    };
    settle_metrics(&mut report, &plant.norms);
    if let Some(rec) = plant.recorder.take() {
        report.record_rows_dropped = rec.finish()?;
    }
    finish(report, opts)
}

/// The runner's settings for the built-in plant: its wait strategy and
/// wake margin, the safety bound, a STOP on a signal (the launcher ends
/// the run with one), no controller timeout and no linger (the launcher
/// supervises the processes).
fn runner_config(opts: &PlantOptions) -> PlantConfig {
    let mut cfg = PlantConfig::new(&opts.loop_name, 1e9 / opts.period_ns.max(1) as f64);
    cfg.miss_policy = opts.miss_policy;
    cfg.overrun = opts.overrun;
    cfg.connect_timeout = opts.connect_timeout;
    cfg.max_steps = opts.max_steps;
    cfg.controller_timeout = Duration::MAX;
    cfg.linger = Duration::ZERO;
    cfg.wait = InputWaiter::builtin(opts.wait, opts.spin_budget_ns);
    cfg.wake_margin_ns = opts.wake_margin_ns;
    cfg.min_subscribers = opts.min_subscribers;
    cfg.safety_bound = opts.safety_bound;
    cfg.on_signal = OnSignal::PublishStop;
    cfg.rt = opts.rt.clone();
    cfg.fallback_limits = Some(crate::learn::Limits {
        state: Vec::new(),
        input: opts.input_limits.clone(),
    });
    cfg
}

/// The runner's errors as the plant process reports them.
fn role_error(e: PlantApiError, opts: &PlantOptions) -> RoleError {
    match e {
        PlantApiError::Transport(e) => RoleError::Transport(e),
        PlantApiError::NoPeers {
            publishers,
            subscribers,
            ..
        } => RoleError::Timeout(format!(
            "no controller/estimator connected to loop `{}` within {:.0} s (input publishers: {publishers}, state subscribers: {subscribers} of {}); start stabilizer-controller and stabilizer-estimator with --loop {}",
            opts.loop_name,
            opts.connect_timeout.as_secs_f64(),
            opts.min_subscribers,
            opts.loop_name
        )),
        other => RoleError::Invalid(other.to_string()),
    }
}

fn finish(report: PlantReport, opts: &PlantOptions) -> Result<PlantReport, RoleError> {
    super::write_report(opts.report.as_deref(), &report)?;
    Ok(report)
}

/// One step of the `--record` CSV, as the real-time loop hands it over.
struct RecordRow {
    step: u64,
    t: u64,
    /// `x[0..p]` then `u[0..r]`.
    values: Vec<f64>,
    gain_id: u64,
    episode: u32,
    lat: u64,
    /// 0: input on time; 1: input missed its deadline; 2: tick skipped
    /// (not published, `--overrun skip`).
    missed: u8,
}

/// Writes the `--record` CSV on a thread of its own: the tick loop only
/// copies a row into a bounded queue (no formatting, no syscall), so disk
/// writeback can never stall a tick. Rows are flushed every 8 KiB; a row
/// the queue cannot take (the disk fell 16 384 rows behind) is counted in
/// `record_rows_dropped`, and a write error ends the run's record with an
/// error at the end instead of a silently short file.
struct Recorder {
    tx: std::sync::mpsc::SyncSender<RecordRow>,
    writer: std::thread::JoinHandle<std::io::Result<()>>,
    path: PathBuf,
    p: usize,
    r: usize,
    dropped: u64,
}

impl Recorder {
    fn start(path: &std::path::Path, p: usize, r: usize) -> Result<Self, RoleError> {
        let io = |source| RoleError::Io {
            path: path.to_path_buf(),
            source,
        };
        let f = crate::files::create_private(path).map_err(io)?;
        let mut w = std::io::BufWriter::new(f);
        let xs: Vec<String> = (0..p).map(|i| format!("x{i}")).collect();
        let us: Vec<String> = (0..r).map(|i| format!("u{i}")).collect();
        writeln!(
            w,
            "step,time_ns,{},{},gain_id,episode,latency_ns,missed",
            xs.join(","),
            us.join(",")
        )
        .map_err(io)?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<RecordRow>(1 << 14);
        let writer = std::thread::Builder::new()
            .name("plant-record".into())
            .spawn(move || -> std::io::Result<()> {
                let mut line = String::with_capacity(512);
                for row in rx {
                    use std::fmt::Write as _;
                    line.clear();
                    let _ = write!(line, "{},{}", row.step, row.t);
                    for v in &row.values {
                        let _ = write!(line, ",{v}");
                    }
                    let _ = write!(line, ",{},", row.gain_id);
                    if row.episode == u32::MAX {
                        line.push_str("learned_or_none");
                    } else {
                        let _ = write!(line, "{}", row.episode);
                    }
                    let _ = writeln!(line, ",{},{}", row.lat, row.missed);
                    w.write_all(line.as_bytes())?;
                }
                w.flush()
            })
            .map_err(io)?;
        Ok(Recorder {
            tx,
            writer,
            path: path.to_path_buf(),
            p,
            r,
            dropped: 0,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        step: u64,
        t: u64,
        x: &[f64],
        u: &[f64],
        gain_id: u64,
        episode: u32,
        lat: u64,
        missed: u8,
    ) {
        let mut values = Vec::with_capacity(self.p + self.r);
        values.extend_from_slice(&x[..self.p]);
        values.extend_from_slice(&u[..self.r]);
        let row = RecordRow {
            step,
            t,
            values,
            gain_id,
            episode,
            lat,
            missed,
        };
        if self.tx.try_send(row).is_err() {
            self.dropped += 1;
        }
    }

    /// Waits for the writer to drain the queue; the rows it had to drop.
    fn finish(self) -> Result<u64, RoleError> {
        drop(self.tx);
        let io = |source| RoleError::Io {
            path: self.path.clone(),
            source,
        };
        match self.writer.join() {
            Ok(res) => res.map_err(io)?,
            Err(_) => {
                return Err(io(std::io::Error::other(
                    "the record writer thread panicked",
                )));
            }
        }
        Ok(self.dropped)
    }
}

/// Decay of the state norm after the learned gain was switched in (the
/// rule of [`crate::settle`], the estimator's too); `norm_at_switch` is the
/// switch's own record.
fn settle_metrics(report: &mut PlantReport, norms: &[f64]) {
    let Some(s) = report.switch_step else { return };
    let s = (s as usize).min(norms.len());
    let m = crate::settle::settle_metrics(&norms[..s], &norms[s..]);
    report.exploration_rms_norm = m.exploration_rms_norm;
    report.settled_rms_norm = m.settled_rms_norm;
    report.steps_to_settle = m.steps_to_settle;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options() -> PlantOptions {
        PlantOptions {
            loop_name: "unit".into(),
            period_ns: 2_000_000,
            wait: WaitStrategy::Adaptive,
            miss_policy: MissPolicy::Zero,
            overrun: Overrun::Skip,
            max_steps: None,
            min_subscribers: 2,
            connect_timeout: Duration::from_secs(1),
            seed: 1,
            safety_bound: 1e6,
            record: None,
            report: None,
            rt: None,
            wake_margin_ns: 100_000,
            spin_budget_ns: 30_000,
            input_limits: Vec::new(),
        }
    }

    fn on_time(gain_id: u64, learned: bool) -> StepInput {
        StepInput::OnTime {
            gain_id,
            episode: 0,
            latency_ns: 50_000,
            learned,
        }
    }

    #[test]
    fn the_builtin_plant_keeps_the_first_learned_step_and_every_norm() {
        let system = System::paper();
        let mut plant = BuiltinPlant::new(&system, &options(), None);
        let (p, r) = plant.dims();
        assert_eq!((p, r), (system.p(), system.r_dim()));
        let mut x = plant.initial_state();
        let u = vec![0.0; r];
        let inputs = [
            on_time(1, false),
            StepInput::Missed,
            on_time(2, true),
            on_time(2, true),
        ];
        for (step, input) in inputs.into_iter().enumerate() {
            plant.observe(&Event::Step {
                step: step as u64,
                time_ns: 0,
                x: &x,
                u: &u,
                input,
            });
            x = plant.step(&x, &u);
        }
        let first_learned_norm = plant.norms[2];
        assert_eq!(plant.switch, Some((2, first_learned_norm)));
        assert_eq!(plant.norms.len(), 4, "one norm per step, before it steps");
        assert_eq!(plant.misses, 1);
        assert_eq!(plant.last, x);
    }

    #[test]
    fn the_builtin_plant_counts_refusals_by_kind_and_skips() {
        let system = System::paper();
        let mut plant = BuiltinPlant::new(&system, &options(), None);
        for _ in 0..2 {
            plant.observe(&Event::Refused {
                input_step: 4,
                reason: Refusal::Future { now: 3 },
            });
        }
        plant.observe(&Event::Refused {
            input_step: 4,
            reason: Refusal::Invalid("u[0] is NaN".into()),
        });
        plant.observe(&Event::Skipped {
            first_step: 7,
            count: 3,
        });
        plant.observe(&Event::Skipped {
            first_step: 12,
            count: 1,
        });
        let counts = plant.rejects.counts();
        assert_eq!(counts.get("future_input"), Some(&2));
        assert_eq!(counts.get("invalid_input"), Some(&1));
        assert_eq!(plant.skipped, 4);
    }

    #[test]
    fn the_runner_gets_the_builtin_plants_settings() {
        let cfg = runner_config(&options());
        assert_eq!(cfg.rate_hz, 500.0);
        assert_eq!(
            cfg.wait,
            InputWaiter::builtin(WaitStrategy::Adaptive, 30_000)
        );
        assert_eq!(cfg.on_signal, OnSignal::PublishStop);
        assert_eq!(cfg.controller_timeout, Duration::MAX);
        assert_eq!(cfg.linger, Duration::ZERO);
        assert_eq!((cfg.safety_bound, cfg.wake_margin_ns), (1e6, 100_000));
        assert_eq!(
            (cfg.overrun, cfg.miss_policy),
            (Overrun::Skip, MissPolicy::Zero)
        );
    }
}
