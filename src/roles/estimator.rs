//! The estimator process: runs SF or SP online. It owns the episode
//! schedule, sends each exploration gain ahead of time (tagged with the
//! step it applies from), feeds every consecutive state pair to the
//! [`Learner`], and at the end of the last episode computes theta_hat and
//! `L(theta_hat)` and publishes it. It sleeps between polls (never spins):
//! samples wait in its subscriber buffer ([`crate::transport::STATE_BUFFER`]).

use std::time::Duration;

use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::bounded::Arrival;
use super::bounded::WireGain;
use super::checkpoint::{Checkpoint, RunIdentity};
use super::intake::{Incoming, Intake, over_safety_bound};
use super::paper::{PaperCore, PaperPair, Phase, Regime, StateStep, Timing};
use super::{RateLimitedLog, RoleError, log};
use crate::algorithm::{Learner, LearnerConfig, Method};
use crate::clock::{now_ns, set_timer_slack_ns};
use crate::math::norm2 as norm;
use crate::outcome::Outcome;
use crate::protocol::{GainMsg, STATE_FLAG_STOP, StateMsg};
use crate::report::matrix_rows;
use crate::transport::{Publisher, Role, STATE_BUFFER, Transport};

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
    pub noise_floor: f64,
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
    pub plant_timing: super::telemetry::PlantTiming,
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
    /// Did the state settle at the steady-state level the fit predicts
    /// (the Lyapunov equation of the learned closed loop and the fit's
    /// residual noise)? `None` before the switch.
    #[serde(default)]
    pub settle: Option<crate::settle::SettleVerdict>,
}

/// Runs until the plant's final state or a signal.
pub fn run_estimator(opts: &EstimatorOptions) -> Result<EstimatorReport, RoleError> {
    set_timer_slack_ns(1);
    let transport = Transport::open(&opts.loop_name, Role::Estimator)?;
    // The telemetry subscriber and the gain publisher before the state
    // subscriber: a plant starts ticking once it counts its state
    // subscribers, and telemetry sent before the subscriber exists is lost.
    let mut telemetry = super::telemetry::TelemetryWatch::new(transport.telemetry_subscriber()?);
    let gain_pub = transport.gain_publisher()?;
    let state_sub = transport.state_subscriber(STATE_BUFFER)?;
    let mut report = EstimatorReport {
        pid: std::process::id(),
        method: opts.method.name().into(),
        episodes: opts.episodes,
        sigma: opts.sigma,
        horizon: opts.horizon,
        cleaned_dead_nodes: transport.cleaned_dead_nodes(),
        ..EstimatorReport::default()
    };
    let start = now_ns();
    let cpu0 = crate::clock::cpu_time_ns();
    let result = estimate(
        opts,
        &transport,
        &state_sub,
        &gain_pub,
        &mut telemetry,
        &mut report,
    );
    // Whatever the last pass of the loop left (a stop on divergence).
    let _ = telemetry.poll(None, &mut super::RateLimitedLog::default());
    report.plant_timing = telemetry.timing();
    if let Err(e) = &result {
        report.outcome = Outcome::Error;
        report.error = Some(e.to_string());
    }
    report.wall_time_ns = now_ns() - start;
    report.cpu_time_ns = crate::clock::cpu_time_ns() - cpu0;
    super::write_report(opts.report.as_deref(), &report)?;
    result.map(|_| report)
}

fn estimate(
    opts: &EstimatorOptions,
    transport: &Transport,
    state_sub: &crate::transport::Subscriber<StateMsg>,
    gain_pub: &Publisher<GainMsg>,
    telemetry: &mut super::telemetry::TelemetryWatch,
    report: &mut EstimatorReport,
) -> Result<(), RoleError> {
    log(
        "estimator",
        &format!(
            "loop `{}`: {} {} with k = {}, sigma = {}, T = {}; waiting up to {:.0} s for the plant",
            opts.loop_name,
            opts.method.name().to_uppercase(),
            opts.strategy.label(),
            opts.episodes,
            opts.sigma,
            opts.horizon,
            opts.connect_timeout.as_secs_f64()
        ),
    );
    // The first state gives the dimensions and the time base.
    let give_up = now_ns() + opts.connect_timeout.as_nanos() as u64;
    let first: StateMsg = loop {
        if let Some(s) = state_sub.receive()? {
            match s.validate(None) {
                Ok(_) if s.header.flags & STATE_FLAG_STOP == 0 => break *s,
                Ok(_) => continue,
                Err(e) => {
                    report.rejected_states += 1;
                    log(
                        "estimator",
                        &format!("refused state {}: {e}", s.header.step),
                    );
                    continue;
                }
            }
        }
        if now_ns() > give_up {
            return Err(RoleError::Timeout(format!(
                "no state arrived on loop `{}` within {:.0} s; start stabilizer-plant (or your own plant) with --loop {}",
                opts.loop_name,
                opts.connect_timeout.as_secs_f64(),
                opts.loop_name
            )));
        }
        if !transport.sleep(Duration::from_millis(2)) {
            report.outcome = Outcome::Stopped;
            return Ok(());
        }
    };
    let (p, r) = (first.header.p as usize, first.header.r as usize);
    report.p = p;
    report.r = r;
    let (q_cost, r_cost) = if opts.cost.0.nrows() == p && opts.cost.1.nrows() == r {
        report.cost = "configured".into();
        opts.cost.clone()
    } else if opts.explicit_cost {
        return Err(RoleError::Invalid(format!(
            "the plant announces p = {p} states and r = {r} inputs but the configured system has Q {}x{} and R {}x{}; give a system whose dimensions match the plant, or none (then Q = I, R = I)",
            opts.cost.0.nrows(),
            opts.cost.0.ncols(),
            opts.cost.1.nrows(),
            opts.cost.1.ncols()
        )));
    } else {
        report.cost = "identity".into();
        log(
            "estimator",
            &format!("no cost configured for a {p}-state, {r}-input plant: Q = I, R = I"),
        );
        (DMatrix::identity(p, p), DMatrix::identity(r, r))
    };
    // Bounded exploration has its own pure core and loop (and its own
    // checkpoint variant); the paper's schedule is `estimate_paper`.
    let schedule = if opts.strategy.exploration == crate::learn::Exploration::Bounded {
        super::bounded::estimate_bounded
    } else {
        estimate_paper
    };
    schedule(
        opts,
        transport,
        state_sub,
        gain_pub,
        telemetry,
        report,
        first,
        (q_cost, r_cost),
    )
}

/// The settle metrics of `decay` and the verdict against the steady state
/// `predicted` by the fit, into the report (both schedules).
pub(crate) fn record_settle(
    report: &mut EstimatorReport,
    decay: &crate::settle::Decay,
    predicted: Option<f64>,
) {
    let m = decay.metrics();
    report.norm_at_switch = m.norm_at_switch;
    report.exploration_rms_norm = m.exploration_rms_norm;
    report.settled_rms_norm = m.settled_rms_norm;
    report.steps_to_settle = m.steps_to_settle;
    if m.norm_at_switch.is_some() {
        let v = crate::settle::verdict(decay.after(), predicted);
        log(
            "estimator",
            &format!(
                "{}: {}",
                match v.verdict.as_str() {
                    "settled" => "settled",
                    "not_yet_settled" => "not yet settled",
                    _ => "settling unknown",
                },
                v.reason
            ),
        );
        report.settle = Some(v);
    }
}

/// The I/O loop of the paper's schedule around [`PaperCore`]: receive,
/// decide, act (publish gains, checkpoint), report. `first` is the
/// plant's first state, `(q_cost, r_cost)` the LQR cost.
#[allow(clippy::too_many_arguments)]
fn estimate_paper(
    opts: &EstimatorOptions,
    transport: &Transport,
    state_sub: &crate::transport::Subscriber<StateMsg>,
    gain_pub: &Publisher<GainMsg>,
    telemetry: &mut super::telemetry::TelemetryWatch,
    report: &mut EstimatorReport,
    first: StateMsg,
    (q_cost, r_cost): (DMatrix<f64>, DMatrix<f64>),
) -> Result<(), RoleError> {
    let (p, r) = (first.header.p as usize, first.header.r as usize);
    report.strategy = opts.strategy.label();
    let id = RunIdentity {
        loop_name: opts.loop_name.clone(),
        method: opts.method,
        episodes: opts.episodes,
        sigma: opts.sigma,
        horizon: opts.horizon,
        seed: opts.seed,
        p,
        r,
    };
    let period = first.period_ns.max(1);
    report.plant_period_ns = period;
    let timing = paper_timing(opts, period);
    let (mut core, send) = start_or_resume(opts, &id, &first, timing, (q_cost, r_cost), report)?;
    let n = core.episode_len();
    report.episode_len = n as usize;
    report.sp_redraws = core.learner().redraws();
    report.exploration_gains = core.learner().gains().iter().map(matrix_rows).collect();
    log(
        "estimator",
        &format!(
            "plant has p = {p}, r = {r}; episodes of {n} steps from step {} (learned gain scheduled at step {})",
            report.schedule_start,
            report.schedule_start + core.total() + timing.switch_delay
        ),
    );
    for g in &send {
        gain_pub.send(&g.msg(p, r))?;
    }
    let mut intake = Intake::new(first, opts);
    let mut rejects = RateLimitedLog::default();
    let mut last_checkpoint = now_ns();
    let mut checkpoint_episode = core.last_episode();
    let (mut latest_ts, mut latest_step) = (first.header.timestamp_ns, first.header.step);
    let mut decay = crate::settle::Decay::default();
    let outcome = loop {
        let mut stop = false;
        let mut diverged = false;
        while let Some(incoming) = intake.next(state_sub, telemetry, report, &mut rejects)? {
            let msg = match incoming {
                Incoming::Stop => {
                    stop = true;
                    continue;
                }
                Incoming::State(m) => m,
            };
            let s = msg.header.step;
            (latest_ts, latest_step) = (msg.header.timestamp_ns, s);
            let xnorm = norm(&msg.x[..p]);
            if over_safety_bound(opts, xnorm, s) {
                (stop, diverged) = (true, true);
                break;
            }
            let d = core.on_state(&msg);
            for g in &d.send {
                gain_pub.send(&g.msg(p, r))?;
            }
            if !account(&d, s, xnorm, &core, report, &mut rejects, &mut decay) {
                continue;
            }
            if d.fit_due {
                report.last_sample_seen_ns = Some(now_ns());
                report.last_sample_ns = Some(msg.header.timestamp_ns);
                let t0 = now_ns();
                let g = core.commit(s + timing.switch_delay);
                let msg = g.msg(p, r);
                gain_pub.send(&msg)?;
                let published = msg.header.timestamp_ns;
                report.fit_ns = Some(published - t0);
                report.learned_published_ns = Some(published);
                log_commit(core.phase(), g.apply_from, published - t0);
            }
        }
        // The plant publishes a step's telemetry before its next state (and
        // all of it before its final state), so this poll has it.
        telemetry.poll(Some((p, r)), &mut rejects)?;
        if stop {
            break match (diverged, core.phase()) {
                (true, _) => Outcome::Diverged,
                (false, Phase::Exploring) => {
                    log(
                        "estimator",
                        "the plant stopped before the exploration ended",
                    );
                    Outcome::Stopped
                }
                (false, Phase::FitFailed { .. }) => Outcome::FitFailed,
                (false, Phase::Learned(_)) => Outcome::Finished,
            };
        }
        if transport.stop_requested() {
            break Outcome::Stopped;
        }
        if intake.lost(opts, transport, report) {
            break Outcome::PlantLost;
        }
        gain_pub.update_connections();
        // Checkpoint at every episode boundary and every `checkpoint_every`.
        if let Some(path) = &opts.state_file {
            let episode_now = core.last_episode();
            let due =
                now_ns().saturating_sub(last_checkpoint) >= opts.checkpoint_every.as_nanos() as u64;
            if due || episode_now != checkpoint_episode {
                match Checkpoint::new(&id, core.state(), report).save(path) {
                    Ok(()) => report.checkpoints_written += 1,
                    Err(e) => rejects.log("estimator", "checkpoint", &e.to_string()),
                }
                last_checkpoint = now_ns();
                checkpoint_episode = episode_now;
            }
        }
        // Sleep; close to the last exploration sample, in short naps so the
        // learned gain follows it quickly.
        let now = now_ns();
        let nap = match core.exploration_end() {
            Some(end) if !intake.is_silent() => {
                let due = latest_ts + end.saturating_sub(latest_step) * period;
                if due > now + 3_000_000 {
                    opts.poll.min(Duration::from_nanos(due - now - 2_000_000))
                } else {
                    Duration::from_micros(20)
                }
            }
            _ => opts.poll,
        };
        if !transport.sleep(nap) {
            break Outcome::Stopped;
        }
    };
    finish_report(opts, &core, outcome, &decay, &rejects, report);
    Ok(())
}

/// The lead and switch delay of the paper's schedule (0 in the options:
/// 20 ms worth of steps, at least 10; 2 ms worth, at least 1).
fn paper_timing(opts: &EstimatorOptions, period: u64) -> Timing {
    Timing {
        lead: super::paper::lead_steps(opts.lead_steps, period),
        switch_delay: if opts.switch_delay_steps > 0 {
            opts.switch_delay_steps
        } else {
            2_000_000_u64.div_ceil(period).max(1)
        },
        settle_steps: opts.settle_steps,
    }
}

/// The core of a fresh run, or of the checkpoint of this run if there is a
/// valid one (its counters continue in `report`), and the gains to send now.
fn start_or_resume(
    opts: &EstimatorOptions,
    id: &RunIdentity,
    first: &StateMsg,
    timing: Timing,
    (q_cost, r_cost): (DMatrix<f64>, DMatrix<f64>),
    report: &mut EstimatorReport,
) -> Result<(PaperCore, Vec<WireGain>), RoleError> {
    let checkpoint = opts.state_file.as_ref().and_then(|path| {
        Checkpoint::load(path, id, opts.plant_timeout).unwrap_or_else(|e| {
            log("estimator", &format!("refusing to resume: {e}"));
            report.checkpoint_refused = Some(e.to_string());
            None
        })
    });
    Ok(match checkpoint {
        Some(ck) => {
            ck.counters.restore_into(report);
            report.resumed_from_checkpoint = true;
            let (core, send) =
                PaperCore::resume(ck.state(), first.header.step, first.session, timing);
            report.resumed_rows = core.rows();
            log(
                "estimator",
                &format!(
                    "resumed from checkpoint {}: {} rows fitted, last step {}; states since then are lost and not fitted across",
                    opts.state_file
                        .as_ref()
                        .map(|f| f.display().to_string())
                        .unwrap_or_default(),
                    report.resumed_rows,
                    core.last_step().unwrap_or(0)
                ),
            );
            (core, send)
        }
        None => {
            let cfg = LearnerConfig {
                method: opts.method,
                episodes: opts.episodes,
                sigma: opts.sigma,
                horizon: opts.horizon,
                noise_floor: opts.noise_floor,
            };
            let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
            let learner = Learner::new(cfg, &q_cost, &r_cost, &mut rng)?;
            report.schedule_start = first.header.step + timing.lead;
            PaperCore::new(learner, first.header.step, first.session, timing)
        }
    })
}

/// Counts and logs the core's decision on state `s` (norm `xnorm`) and
/// feeds the settle metrics; `false` for a state to ignore (out of order).
fn account(
    d: &StateStep,
    s: u64,
    xnorm: f64,
    core: &PaperCore,
    report: &mut EstimatorReport,
    rejects: &mut RateLimitedLog,
    decay: &mut crate::settle::Decay,
) -> bool {
    if let Some(rs) = d.restart {
        report.plant_restarts += 1;
        log(
            "estimator",
            &format!(
                "plant restarted (new session at step {s}): keeping {} fitted rows, resuming the schedule at exploration step {} from plant step {}",
                core.rows(),
                rs.t_resume,
                rs.apply_from
            ),
        );
    }
    match d.arrival {
        Arrival::OutOfOrder => {
            report.out_of_order += 1;
            rejects.log("estimator", "out_of_order", &format!("state {s}: ignored"));
            return false;
        }
        Arrival::Gap(lost) => {
            report.lost_samples += lost;
            rejects.log(
                "estimator",
                "lost_samples",
                &format!(
                    "states {}..{} never arrived (gap not fitted)",
                    s - lost,
                    s - 1
                ),
            );
        }
        Arrival::First | Arrival::Next => {}
    }
    match d.pair {
        Some(PaperPair::OffSchedule {
            episode,
            expected,
            applied,
        }) => {
            report.off_schedule_pairs += 1;
            rejects.log(
                "estimator",
                "off_schedule",
                &format!(
                    "step {}: input used gain {applied} but episode {episode} scheduled gain {expected}; pair not fitted",
                    s - 1
                ),
            );
        }
        Some(PaperPair::NonFinite) => rejects.log(
            "estimator",
            "non_finite",
            &format!("step {}: non-finite pair dropped", s - 1),
        ),
        Some(PaperPair::Fitted { .. }) | None => {}
    }
    match d.regime {
        Regime::AfterSwitch => {
            report.switch_step.get_or_insert(s.saturating_sub(1));
            decay.after_switch(xnorm);
        }
        Regime::Exploration => decay.exploring(xnorm),
        Regime::Other => {}
    }
    true
}

/// The report of a finished loop, from the core's state; the checkpoint
/// of a run that is over is removed.
fn finish_report(
    opts: &EstimatorOptions,
    core: &PaperCore,
    outcome: Outcome,
    decay: &crate::settle::Decay,
    rejects: &RateLimitedLog,
    report: &mut EstimatorReport,
) {
    report.outcome = outcome;
    if let Some(path) = &opts.state_file {
        // The run is over: nothing to resume.
        if matches!(
            outcome,
            Outcome::Finished | Outcome::Diverged | Outcome::FitFailed
        ) {
            let _ = std::fs::remove_file(path);
        }
    }
    let summaries = core.learner().episode_summaries();
    report.used_rows = summaries.iter().map(|e| e.used_rows).collect();
    report.dropped_rows = summaries
        .iter()
        .map(|e| e.dropped_growth + e.dropped_nonfinite)
        .sum();
    report.rejections = rejects.counts();
    report.phase = Some(core.phase().name().into());
    report.learned_scheduled_step = core.final_scheduled();
    let predicted = match core.phase() {
        Phase::Learned(fit) => {
            report.theta_hat = Some(fit.theta_hat.clone());
            report.learned_gain = Some(fit.learned_gain.clone());
            report.riccati_k = Some(fit.riccati_k.clone());
            report.estimated_rho = Some(fit.estimated_rho);
            report.skipped_episodes = fit.skipped_episodes.clone();
            fit.predicted_rms_norm
        }
        Phase::FitFailed { error } => {
            report.error = Some(error.clone());
            None
        }
        Phase::Exploring => None,
    };
    record_settle(report, decay, predicted);
}

/// Logs the final gain just published.
fn log_commit(phase: &Phase, apply_from: u64, fit_ns: u64) {
    match phase {
        Phase::Learned(fit) => log(
            "estimator",
            &format!(
                "learned gain published for step {apply_from} (estimated closed-loop rho {:.3}, fit {:.1} us)",
                fit.estimated_rho,
                fit_ns as f64 / 1e3
            ),
        ),
        Phase::FitFailed { error } => log(
            "estimator",
            &format!(
                "the fit failed: {error}; applying zero input (the safe input) from step {apply_from}, never the last random exploration gain"
            ),
        ),
        Phase::Exploring => {}
    }
}
