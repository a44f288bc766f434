//! The merged report of one run ([`RunReport`]): built from the three
//! processes' reports ([`RunReport::merge`]), rendered for people or as
//! JSON. The launcher builds it; the live run's picture ([`crate::plots`])
//! reads it. It imports neither.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::config::LoopConfig;
use crate::outcome::{Outcome, ProcessEnd, RunEnds, run_outcome};
use crate::placement::Placement;
use crate::report::LatencySummary;
use crate::roles::controller::{ControllerReport, SwitchKind};
use crate::roles::estimator::EstimatorReport;
use crate::roles::plant::PlantReport;
use crate::system::System;
use crate::transport::Role;

/// One supervised restart.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RestartRecord {
    pub role: String,
    /// Milliseconds after the launch.
    pub after_ms: u64,
    /// Exit code of the dead child, or the signal that killed it.
    pub exit_code: Option<i32>,
    pub signal: Option<i32>,
    pub new_pid: u32,
}

/// Process ids of the three children.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Pids {
    pub plant: u32,
    pub controller: u32,
    pub estimator: u32,
}

/// Whether the learned gain stabilizes the plant, and why.
///
/// A plant whose truth is known (the built-in plant): `rho(A0 + B0 L_hat)
/// < 1`. Otherwise the verdict needs evidence from the plant's own data:
/// the run was not ended by the plant (terminated) or a safety bound, the
/// fit's own closed loop is stable, the state after the switch settled
/// both at the level the fit predicts and near the plant's level before
/// exploration ([`crate::settle::verdict`]), and a learner that makes a
/// confidence statement committed confidently. Missing evidence is
/// `unknown`, never `stabilized`.
fn stabilized_verdict(
    rep: &RunReport,
    estimator: Option<&EstimatorReport>,
) -> (&'static str, String) {
    if let Some(rho) = rep.true_rho {
        return if rho < 1.0 {
            (
                "stabilized",
                format!("rho(A0 + B0 L_hat) = {rho:.3} < 1 (the plant's truth)"),
            )
        } else {
            (
                "not_stabilized",
                format!("rho(A0 + B0 L_hat) = {rho:.3} >= 1 (the plant's truth)"),
            )
        };
    }
    let Some(e) = estimator else {
        return ("unknown", "no estimator report".into());
    };
    if let Some(why) = &e.terminated {
        return (
            "not_stabilized",
            format!("the plant terminated the run: {why}"),
        );
    }
    if rep.outcome == Outcome::Diverged {
        return (
            "not_stabilized",
            "the run diverged (a safety bound stopped it)".into(),
        );
    }
    let Some(rho) = rep.estimated_rho else {
        return ("unknown", "no gain was learned".into());
    };
    if rho.is_nan() || rho >= 1.0 {
        return (
            "not_stabilized",
            format!("the fit's own closed loop has rho {rho:.3} >= 1"),
        );
    }
    let Some(settle) = &rep.settle else {
        return ("unknown", "no state after the switch was seen".into());
    };
    match settle.verdict.as_str() {
        "settled" => {}
        "unknown" => return ("unknown", settle.reason.clone()),
        _ => return ("not_stabilized", settle.reason.clone()),
    }
    if e.confident == Some(false) {
        return (
            "unknown",
            format!(
                "the state settled ({}), but the learner committed at its budget without confidence that the gain stabilizes",
                settle.reason
            ),
        );
    }
    (
        "stabilized",
        format!("estimated rho {rho:.3} < 1 and {}", settle.reason),
    )
}

/// The merged report of one run.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RunReport {
    pub loop_name: String,
    pub method: String,
    /// The learner's `exploration/estimator/commit` (`paper/two-stage/schedule`: the paper's SF/SP).
    #[serde(default)]
    pub strategy: String,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    pub rate_hz: f64,
    pub wait: String,
    /// Where the processes ran (`--cpus`).
    pub placement: crate::placement::Placement,
    /// What idle CPUs did during the run (`--cpu-idle`; `None` in reports
    /// of older builds).
    #[serde(default)]
    pub cpu_idle: Option<crate::clock::IdleSetup>,
    /// How the run ended ([`run_outcome`] merges the processes' outcomes).
    pub outcome: Outcome,
    /// The learned gain stabilizes the plant: rho(A0 + B0 L_hat) < 1 when
    /// the plant's truth is known, else the estimated rho < 1 and the state
    /// settled at the steady-state level the fit predicts (`settle`).
    pub stabilized: bool,
    /// `stabilized`, `not_stabilized` or `unknown`: the verdict behind
    /// `stabilized`, with its evidence in `verdict_reason`.
    #[serde(default)]
    pub verdict: String,
    #[serde(default)]
    pub verdict_reason: String,
    /// Did the state settle at the level the learned closed loop and the
    /// fit's residual noise predict (the Lyapunov equation), over enough
    /// steps to tell? From the estimator's view of the states.
    pub settle: Option<crate::settle::SettleVerdict>,
    pub steps: u64,
    /// Steps whose input missed its deadline (late + censored).
    pub deadline_misses: u64,
    /// x(t) published -> u(t) received, for every published state that
    /// expected an answer: on time, late (its true arrival) and censored
    /// (never answered, recorded at the deadline). `count` is all of them.
    pub latency_ns: LatencySummary,
    /// The same split by kind (counts), with the late steps' distribution.
    pub step_latency: crate::latency::StepLatencyReport,
    /// Where the step latency comes from: `plant` (the built-in plant's own
    /// report), `telemetry` (an external plant's protocol 2 telemetry), or
    /// `none` (a protocol 1 plant reports no latency).
    pub latency_source: String,
    /// The controller's own time from receiving x(t) to publishing u(t).
    pub controller_compute_ns: LatencySummary,
    /// Ticks the plant skipped after stalls (`--overrun skip`).
    pub skipped_ticks: u64,
    /// Missed steps the plant served itself with the gain in force
    /// (`--miss-policy gain`): the built-in plant's count (skipped ticks
    /// included), else the states an external plant flagged so.
    #[serde(default)]
    pub fallback_steps: u64,
    pub tick_jitter_ns: LatencySummary,
    /// Last exploration sample x(S + k n) published -> learned gain
    /// published (in shared memory, ready for the controller's next state).
    pub gain_switch_latency_ns: Option<u64>,
    /// Last exploration sample published -> first input with the learned
    /// gain published (includes waiting for the next tick).
    pub gain_apply_latency_ns: Option<u64>,
    pub learned_scheduled_step: Option<u64>,
    pub learned_applied_step: Option<u64>,
    /// Every exploration switch on schedule: no state at or after its
    /// scheduled step was answered with the previous gain (a state the
    /// controller never saw, after a plant deadline miss, does not count).
    pub switches_on_schedule: bool,
    /// The same for the learned gain.
    pub learned_on_schedule: bool,
    pub true_rho: Option<f64>,
    pub estimated_rho: Option<f64>,
    pub theta_error: Option<f64>,
    pub learned_gain: Option<Vec<Vec<f64>>>,
    pub norm_at_switch: Option<f64>,
    pub settled_rms_norm: Option<f64>,
    pub exploration_rms_norm: Option<f64>,
    pub steps_to_settle: Option<u64>,
    pub lost_samples: u64,
    /// Of `lost_samples`, the states the plant published that the
    /// estimator never received (the rest are ticks the plant skipped
    /// unpublished after a stall, `skipped_ticks`): 0 unless a subscriber
    /// buffer overflowed or samples were lost on the way (a bridge).
    /// `None` when the plant's skipped ticks are unknown (a protocol 1
    /// plant sends no telemetry).
    #[serde(default)]
    pub lost_in_transport: Option<u64>,
    pub off_schedule_pairs: u64,
    pub used_rows: Vec<usize>,
    /// CPU time / wall time of each process.
    pub cpu_fraction: CpuFractions,
    pub pids: Pids,
    pub exit_codes: ExitCodes,
    /// The signal that ended each child, if one did (SIGTERM: the
    /// launcher stopped it).
    #[serde(default)]
    pub exit_signals: ExitCodes,
    /// Each child's first error line: why it failed.
    #[serde(default)]
    pub errors: ProcessErrors,
    pub plant: Option<PlantReport>,
    pub controller: Option<ControllerReport>,
    pub estimator: Option<EstimatorReport>,
    pub record: Option<PathBuf>,
    pub plot: Option<PathBuf>,
    /// The monitor's report (`run --monitor`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub monitor: Option<serde_json::Value>,
    /// Children restarted by the launcher (`--restart-on-crash`).
    pub restarts: Vec<RestartRecord>,
    /// Why a safety bound stopped the run, if one did.
    pub stop_reason: Option<String>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct CpuFractions {
    pub plant: f64,
    pub controller: f64,
    pub estimator: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ExitCodes {
    pub plant: Option<i32>,
    pub controller: Option<i32>,
    pub estimator: Option<i32>,
}

/// Each child's first error line on its stderr (what it said was wrong).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ProcessErrors {
    pub plant: Option<String>,
    pub controller: Option<String>,
    pub estimator: Option<String>,
}

impl ProcessErrors {
    pub fn set(&mut self, role: Role, line: Option<String>) {
        match role {
            Role::Plant => self.plant = line,
            Role::Controller => self.controller = line,
            Role::Estimator => self.estimator = line,
        }
    }

    /// (role, line) of every child that printed one.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, &str)> {
        [
            ("plant", &self.plant),
            ("controller", &self.controller),
            ("estimator", &self.estimator),
        ]
        .into_iter()
        .filter_map(|(r, l)| l.as_deref().map(|l| (r, l)))
    }
}

/// Everything the launcher knows at the end of a run.
#[derive(Debug, Clone)]
pub struct RunParts<'a> {
    pub config: &'a LoopConfig,
    pub placement: Placement,
    /// What the launcher's `cpu_idle` setup did.
    pub cpu_idle: Option<crate::clock::IdleSetup>,
    /// The plant's truth (the built-in plant's system), `None` for an
    /// external plant: then `true_rho` and `theta_error` stay unknown.
    pub truth: Option<&'a System>,
    /// The launcher's own outcome (interrupted, timeout), if any.
    pub launcher_outcome: Option<Outcome>,
    pub plant: Option<PlantReport>,
    pub controller: Option<ControllerReport>,
    pub estimator: Option<EstimatorReport>,
    pub pids: Pids,
    pub exit_codes: ExitCodes,
    pub exit_signals: ExitCodes,
    pub errors: ProcessErrors,
    pub restarts: Vec<RestartRecord>,
    pub record: Option<PathBuf>,
    /// The plant is the user's own process (no plant child, no truth).
    pub external_plant: bool,
}

impl ExitCodes {
    pub fn of(&self, role: Role) -> Option<i32> {
        match role {
            Role::Plant => self.plant,
            Role::Controller => self.controller,
            Role::Estimator => self.estimator,
        }
    }
}

impl Pids {
    pub fn set(&mut self, role: Role, pid: u32) {
        match role {
            Role::Plant => self.plant = pid,
            Role::Controller => self.controller = pid,
            Role::Estimator => self.estimator = pid,
        }
    }
}

impl ExitCodes {
    pub fn set(&mut self, role: Role, code: Option<i32>) {
        match role {
            Role::Plant => self.plant = code,
            Role::Controller => self.controller = code,
            Role::Estimator => self.estimator = code,
        }
    }
}

impl RunReport {
    /// Merges the processes' reports: latency and decay from the built-in
    /// plant (or, for an external plant, from the estimator's view of it),
    /// the fit from the estimator, switches and compute time from the
    /// controller, the truth's closed loop, and the run's outcome.
    pub fn merge(parts: RunParts<'_>) -> RunReport {
        let cfg = parts.config;
        let RunParts {
            plant,
            controller,
            estimator,
            ..
        } = parts.clone();
        let mut rep = RunReport {
            loop_name: cfg.loop_name.clone(),
            method: cfg.estimator.method.name().into(),
            strategy: cfg.estimator.strategy().label(),
            episodes: cfg.estimator.episodes,
            sigma: cfg.estimator.sigma,
            horizon: cfg.estimator.horizon,
            rate_hz: cfg.rate_hz,
            wait: cfg.wait.name().into(),
            placement: parts.placement.clone(),
            cpu_idle: parts.cpu_idle.clone(),
            pids: parts.pids.clone(),
            exit_codes: parts.exit_codes.clone(),
            exit_signals: parts.exit_signals.clone(),
            errors: parts.errors.clone(),
            record: parts.record.clone(),
            restarts: parts.restarts.clone(),
            latency_source: "none".into(),
            ..RunReport::default()
        };
        if let Some(p) = &plant {
            rep.take_plant(p);
        }
        if let (None, Some(e)) = (&plant, &estimator) {
            rep.take_external_plant(e);
        }
        if let Some(e) = &estimator {
            rep.take_estimator(e, parts.truth);
        }
        if let Some(c) = &controller {
            rep.take_controller(c, estimator.as_ref());
        }
        rep.lost_in_transport = (rep.latency_source != "none")
            .then(|| rep.lost_samples.saturating_sub(rep.skipped_ticks));
        rep.settle = estimator.as_ref().and_then(|e| e.settle.clone());
        let codes = &parts.exit_codes;
        rep.outcome = run_outcome(&RunEnds {
            launcher: parts.launcher_outcome,
            plant: (!parts.external_plant).then(|| ProcessEnd {
                outcome: plant.as_ref().map(|p| p.outcome),
                exit_code: codes.plant,
            }),
            controller: ProcessEnd {
                outcome: controller.as_ref().map(|c| c.outcome),
                exit_code: codes.controller,
            },
            estimator: ProcessEnd {
                outcome: estimator.as_ref().map(|e| e.outcome),
                exit_code: codes.estimator,
            },
        });
        let (verdict, reason) = stabilized_verdict(&rep, estimator.as_ref());
        rep.stabilized = verdict == "stabilized";
        rep.verdict = verdict.into();
        rep.verdict_reason = reason;
        rep.plant = plant;
        rep.controller = controller;
        rep.estimator = estimator;
        rep
    }
}

/// `v` with `d` decimals, or `-`.
fn fmt_opt(v: Option<f64>, d: usize) -> String {
    v.map(|x| format!("{x:.d$}")).unwrap_or_else(|| "-".into())
}

fn rows_to_matrix(rows: &[Vec<f64>]) -> nalgebra::DMatrix<f64> {
    let n = rows.len();
    let m = rows.first().map_or(0, Vec::len);
    nalgebra::DMatrix::from_fn(n, m, |i, j| rows[i].get(j).copied().unwrap_or(f64::NAN))
}

impl RunReport {
    /// The built-in plant's part: latency, decay, CPU.
    fn take_plant(&mut self, p: &PlantReport) {
        self.steps = p.steps;
        self.deadline_misses = p.deadline_misses;
        self.latency_ns = p.latency_ns;
        self.step_latency = p.step_latency;
        self.latency_source = "plant".into();
        self.skipped_ticks = p.skipped_ticks;
        self.fallback_steps = p.fallback_steps;
        self.tick_jitter_ns = p.tick_jitter_ns;
        self.norm_at_switch = p.norm_at_switch;
        self.settled_rms_norm = p.settled_rms_norm;
        self.exploration_rms_norm = p.exploration_rms_norm;
        self.steps_to_settle = p.steps_to_settle;
        self.cpu_fraction.plant = p.cpu_time_ns as f64 / p.wall_time_ns.max(1) as f64;
        self.learned_applied_step = p.switch_step;
    }

    /// An external plant: its steps, decay and timing as the estimator saw them.
    fn take_external_plant(&mut self, e: &EstimatorReport) {
        self.fallback_steps = e.fallback_pairs;
        self.steps = e.samples.saturating_sub(1);
        self.norm_at_switch = e.norm_at_switch;
        self.settled_rms_norm = e.settled_rms_norm;
        self.exploration_rms_norm = e.exploration_rms_norm;
        self.steps_to_settle = e.steps_to_settle;
        self.learned_applied_step = e.switch_step;
        let timing = &e.plant_timing;
        self.deadline_misses = timing.missed_input_flags;
        if let Some(lat) = timing.step_latency {
            self.latency_ns = lat.all;
            self.step_latency = lat;
            self.latency_source = "telemetry".into();
            self.deadline_misses = lat.counts.late + lat.counts.censored;
            self.skipped_ticks = timing.skipped_ticks;
        }
        if e.plant_period_ns > 0 {
            self.rate_hz = 1e9 / e.plant_period_ns as f64;
        }
    }

    /// The estimator's part: the fit, its counters, the truth's verdict.
    fn take_estimator(&mut self, e: &EstimatorReport, truth: Option<&System>) {
        self.estimated_rho = e.estimated_rho;
        self.learned_gain = e.learned_gain.clone();
        self.learned_scheduled_step = e.learned_scheduled_step;
        self.lost_samples = e.lost_samples;
        self.off_schedule_pairs = e.off_schedule_pairs;
        self.used_rows = e.used_rows.clone();
        self.cpu_fraction.estimator = e.cpu_time_ns as f64 / e.wall_time_ns.max(1) as f64;
        if let (Some(a), Some(b)) = (e.last_sample_ns, e.learned_published_ns) {
            self.gain_switch_latency_ns = Some(b.saturating_sub(a));
        }
        if let Some(truth) = truth {
            if let Some(theta) = &e.theta_hat {
                self.theta_error = truth.theta_error(&rows_to_matrix(theta));
            }
            if let Some(l) = &e.learned_gain {
                self.true_rho = truth.closed_loop_rho(&rows_to_matrix(l));
            }
        }
    }

    /// The controller's part: compute time, switches on schedule.
    fn take_controller(&mut self, c: &ControllerReport, estimator: Option<&EstimatorReport>) {
        self.controller_compute_ns = c.compute_ns;
        self.stop_reason = c.stop_reason.clone();
        self.cpu_fraction.controller = c.cpu_time_ns as f64 / c.wall_time_ns.max(1) as f64;
        self.switches_on_schedule = c
            .switches
            .iter()
            .filter(|s| s.kind == SwitchKind::Exploration)
            .all(|s| s.on_schedule)
            && !c.switches.is_empty();
        self.learned_on_schedule = c
            .switches
            .iter()
            .any(|s| s.kind == SwitchKind::Learned && s.on_schedule);
        if let (Some(sw), Some(e)) = (
            c.switches.iter().find(|s| s.kind == SwitchKind::Learned),
            estimator,
        ) {
            if let Some(last) = e.last_sample_ns {
                self.gain_apply_latency_ns = Some(sw.applied_ns.saturating_sub(last));
            }
        }
    }

    /// The report for people.
    pub fn render(&self) -> String {
        let mut s = String::new();
        self.render_setup(&mut s);
        self.render_verdict(&mut s);
        self.render_timing(&mut s);
        self.render_processes(&mut s);
        s
    }

    /// What ran, where, and the real-time setup.
    fn render_setup(&self, s: &mut String) {
        let f = fmt_opt;
        s.push_str(&format!(
            "run `{}`: {} {} with k = {}, sigma = {}, T = {}, at {:.0} Hz, wait {}\n",
            self.loop_name,
            self.method.to_uppercase(),
            self.strategy,
            self.episodes,
            self.sigma,
            self.horizon,
            self.rate_hz,
            self.wait
        ));
        s.push_str(&format!("placement: {}\n", self.placement.description));
        if let Some(idle) = &self.cpu_idle {
            s.push_str(&format!("cpu idle: {}\n", idle.render()));
        }
        if let Some(e) = self.estimator.as_ref().filter(|e| e.phase.is_some()) {
            s.push_str(&format!(
                "learner: {} exploration episodes, {} recoveries, {} refits, {} extensions; peak ||x|| {} while learning; confidence rho_q {}{}\n",
                e.exploration_episodes,
                e.recoveries,
                e.refits,
                e.extensions,
                e.peak_norm.map(|v| format!("{v:.3e}")).unwrap_or_else(|| "-".into()),
                f(e.confidence_rho, 3),
                match e.confident {
                    Some(true) => " (confident)",
                    Some(false) => " (not confident: committed at the budget)",
                    None => "",
                }
            ));
        }
        for (role, rt) in [
            ("plant", self.plant.as_ref().and_then(|p| p.rt.as_ref())),
            (
                "controller",
                self.controller.as_ref().and_then(|c| c.rt.as_ref()),
            ),
        ] {
            if let Some(rt) = rt {
                s.push_str(&format!(
                    "real-time ({role}): applied: {}; refused: {}\n",
                    if rt.applied.is_empty() {
                        "nothing".into()
                    } else {
                        rt.applied.join(", ")
                    },
                    if rt.refused.is_empty() {
                        "nothing".into()
                    } else {
                        rt.refused.join("; ")
                    }
                ));
            }
        }
    }

    /// The outcome, the learned gain and the settling.
    fn render_verdict(&self, s: &mut String) {
        let f = fmt_opt;
        if let Some(why) = &self.stop_reason {
            if self.outcome == Outcome::PlantTerminated {
                s.push_str(&format!("{why}\n"));
            } else {
                s.push_str(&format!("stopped by the safety supervisor: {why}\n"));
            }
        }
        s.push_str(&format!(
            "outcome: {}   learned gain stabilizes: {}\n",
            self.outcome,
            match self.verdict.as_str() {
                "stabilized" => "YES",
                "unknown" => "UNKNOWN",
                _ => "NO",
            }
        ));
        if !self.verdict_reason.is_empty() {
            s.push_str(&format!("  why: {}\n", self.verdict_reason));
        }
        for (role, line) in self.errors.iter() {
            s.push_str(&format!("  the {role} failed: {line}\n"));
        }
        s.push_str(&format!(
            "  rho(A0 + B0 L_hat) = {}   estimated rho(A_hat + B_hat L_hat) = {}   ||theta_hat - theta0|| = {}\n",
            f(self.true_rho, 3),
            f(self.estimated_rho, 3),
            f(self.theta_error, 3)
        ));
        s.push_str(&format!(
            "  state norm: {} at the switch (step {}), RMS {} during exploration -> RMS {} settled, {} steps to settle\n",
            self.norm_at_switch.map(|v| format!("{v:.3e}")).unwrap_or_else(|| "-".into()),
            self.learned_applied_step.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
            self.exploration_rms_norm.map(|v| format!("{v:.3e}")).unwrap_or_else(|| "-".into()),
            f(self.settled_rms_norm, 3),
            self.steps_to_settle.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
        ));
        if let Some(v) = &self.settle {
            s.push_str(&format!(
                "  settled: {} ({})\n",
                match v.verdict.as_str() {
                    "settled" => "yes",
                    "not_yet_settled" => "not yet settled",
                    "not_settled" => "no",
                    _ => "unknown",
                },
                v.reason
            ));
        }
    }

    /// Steps, latency, compute, jitter and the gain switch.
    fn render_timing(&self, s: &mut String) {
        let ns = |v: Option<u64>| v.map(crate::report::fmt_ns).unwrap_or_else(|| "-".into());
        s.push_str(&format!(
            "steps: {}   deadline misses: {}{}   lost samples: {}{}   pairs off schedule: {}   rows fitted per episode: {:?}\n",
            self.steps,
            self.deadline_misses,
            if self.fallback_steps > 0 {
                format!(" ({} served by the plant's fallback gain)", self.fallback_steps)
            } else {
                String::new()
            },
            self.lost_samples,
            match (self.lost_samples, self.lost_in_transport) {
                (0, _) => String::new(),
                (n, Some(t)) => format!(
                    " ({} ticks the plant skipped unpublished after stalls, {t} published but never received)",
                    n.saturating_sub(t)
                ),
                (_, None) => " (the plant sends no telemetry: skipped ticks and losses cannot be told apart)".into(),
            },
            self.off_schedule_pairs,
            self.used_rows
        ));
        let c = self.step_latency.counts;
        match self.latency_source.as_str() {
            "none" => {
                let version = self
                    .estimator
                    .as_ref()
                    .map_or(0, |e| e.plant_timing.protocol_version);
                if version == 0 {
                    s.push_str(
                        "step latency: not reported (no state of the plant reached the estimator)\n",
                    );
                } else {
                    s.push_str(&format!(
                        "step latency: not reported (the plant speaks protocol version {version}, which has no telemetry; version 2 and later plants report it); deadline misses from the plant's MISSED_INPUT flags\n"
                    ));
                }
            }
            source => {
                s.push_str(&format!(
                    "step latency (x published -> u received, every step{}): {}\n",
                    if source == "telemetry" {
                        ", as the plant reported it"
                    } else {
                        ""
                    },
                    self.latency_ns.render()
                ));
                s.push_str(&format!(
                    "  {} on time, {} late (counted at their true arrival: {}), {} censored (never answered: counted at the deadline), {} ticks skipped\n",
                    c.on_time,
                    c.late,
                    if c.late > 0 {
                        format!("p50 {}, max {}", crate::report::fmt_ns(self.step_latency.late_latency.p50), crate::report::fmt_ns(self.step_latency.late_latency.max))
                    } else {
                        "-".into()
                    },
                    c.censored,
                    self.skipped_ticks
                ));
            }
        }
        s.push_str(&format!(
            "controller compute (x received -> u published): {}\n",
            self.controller_compute_ns.render()
        ));
        if self.plant.is_some() {
            s.push_str(&format!("tick jitter: {}\n", self.tick_jitter_ns.render()));
        }
        s.push_str(&format!(
            "gain switch: scheduled step {}, applied step {} (on schedule: {}); exploration switches on schedule: {}\n",
            self.learned_scheduled_step.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
            self.learned_applied_step.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
            if self.learned_on_schedule { "yes" } else { "NO" },
            if self.switches_on_schedule { "yes" } else { "NO" }
        ));
        s.push_str(&format!(
            "  last exploration sample -> learned gain published {}, -> applied {}\n",
            ns(self.gain_switch_latency_ns),
            ns(self.gain_apply_latency_ns)
        ));
    }

    /// CPU, processes, restarts, files.
    fn render_processes(&self, s: &mut String) {
        s.push_str(&format!(
            "cpu: plant {:.0}%  controller {:.0}%  estimator {:.0}% of a core\n",
            100.0 * self.cpu_fraction.plant,
            100.0 * self.cpu_fraction.controller,
            100.0 * self.cpu_fraction.estimator
        ));
        if let Some(m) = &self.monitor {
            let n = |k: &str| m["counts"][k].as_u64().unwrap_or(0);
            s.push_str(&format!(
                "monitor: saw {} states from step {}, {} datagrams to {}, page {}, {:.1} % of a core\n",
                n("states"),
                m["counts"]["first_state_step"].as_u64().map_or("-".into(), |v| v.to_string()),
                m["datagrams_sent"].as_u64().unwrap_or(0),
                m["udp"].as_str().unwrap_or("no UDP feed"),
                m["http"].as_str().unwrap_or("off"),
                100.0 * m["cpu_fraction"].as_f64().unwrap_or(0.0)
            ));
        }
        let end = |code: Option<i32>, signal: Option<i32>| match (code, signal) {
            (Some(c), _) => c.to_string(),
            (None, Some(libc::SIGTERM)) => "SIGTERM (stopped by the launcher)".into(),
            (None, Some(libc::SIGKILL)) => "SIGKILL".into(),
            (None, Some(sig)) => format!("signal {sig}"),
            (None, None) => "-".into(),
        };
        s.push_str(&format!(
            "pids: plant {}  controller {}  estimator {}   exit: plant {}, controller {}, estimator {}\n",
            if self.pids.plant == 0 {
                "external".to_string()
            } else {
                self.pids.plant.to_string()
            },
            self.pids.controller,
            self.pids.estimator,
            if self.pids.plant == 0 {
                "external".to_string()
            } else {
                end(self.exit_codes.plant, self.exit_signals.plant)
            },
            end(self.exit_codes.controller, self.exit_signals.controller),
            end(self.exit_codes.estimator, self.exit_signals.estimator)
        ));
        for r in &self.restarts {
            s.push_str(&format!(
                "restarted: the {} after {} ms ({}), now pid {}\n",
                r.role,
                r.after_ms,
                match (r.exit_code, r.signal) {
                    (_, Some(sig)) => format!("killed by signal {sig}"),
                    (Some(c), _) => format!("exit code {c}"),
                    _ => "unknown".into(),
                },
                r.new_pid
            ));
        }
        if let Some(p) = &self.plot {
            s.push_str(&format!("plot: {}\n", p.display()));
        }
        if let Some(r) = &self.record {
            s.push_str(&format!("record: {}\n", r.display()));
        }
    }

    /// The JSON object of `stabilizer run --json`.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|e| {
            // A report that cannot be serialized (it holds only plain data,
            // so this is a bug) still prints valid JSON, with the message
            // escaped by serde_json.
            serde_json::json!({ "outcome": "error", "error": format!("cannot serialize the run report: {e}") })
                .to_string()
        })
    }
}
