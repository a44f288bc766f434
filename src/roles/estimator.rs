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

use super::{RateLimitedLog, RoleError, log};
use crate::algorithm::{Learner, LearnerConfig, Method, Observation};
use crate::clock::{now_ns, set_timer_slack_ns};
use crate::math::scaled::ScaledVec;
use crate::protocol::{
    GAIN_KIND_EXPLORATION, GAIN_KIND_LEARNED, GainMsg, Header, STATE_FLAG_MISSED_INPUT,
    STATE_FLAG_STOP, StateMsg,
};
use crate::report::matrix_rows;
use crate::report::write_json_atomic;
use crate::transport::{Publisher, Role, STATE_BUFFER, Transport};

/// How the estimator runs.
#[derive(Debug, Clone)]
pub struct EstimatorOptions {
    pub loop_name: String,
    pub method: Method,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    pub seed: u64,
    pub settle_steps: u64,
    /// Steps between the first sample seen and the first episode (0: auto).
    pub lead_steps: u64,
    /// Steps between the last exploration sample and the step the learned
    /// gain is scheduled for (0: auto, 2 ms worth of steps, at least 1),
    /// so the fit has time to finish and the switch lands on schedule.
    pub switch_delay_steps: u64,
    pub noise_floor: f64,
    /// LQR cost of the learned gain (its size must match the plant's).
    pub q: DMatrix<f64>,
    pub r: DMatrix<f64>,
    /// Sleep between polls of the state buffer.
    pub poll: Duration,
    pub connect_timeout: Duration,
    pub report: Option<std::path::PathBuf>,
}

/// What the estimator learned; written as JSON.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct EstimatorReport {
    pub pid: u32,
    /// finished | stopped | fit_failed | error
    pub outcome: String,
    pub error: Option<String>,
    pub method: String,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    pub p: usize,
    pub r: usize,
    pub episode_len: usize,
    /// Plant step at which episode 0 starts.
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
    /// Step the learned gain was scheduled to apply from.
    pub learned_scheduled_step: Option<u64>,
    /// Publication time of the last exploration sample x(S + k n).
    pub last_sample_ns: Option<u64>,
    /// When the estimator saw that sample.
    pub last_sample_seen_ns: Option<u64>,
    /// When the learned gain was published.
    pub learned_published_ns: Option<u64>,
    /// Time to fit theta and solve the Riccati equation.
    pub fit_ns: Option<u64>,
    pub samples: u64,
    pub cpu_time_ns: u64,
    pub wall_time_ns: u64,
    pub cleaned_dead_nodes: u64,
}

/// Runs until the plant's final state or a signal.
pub fn run_estimator(opts: &EstimatorOptions) -> Result<EstimatorReport, RoleError> {
    set_timer_slack_ns(1);
    let transport = Transport::open(&opts.loop_name, Role::Estimator)?;
    let state_sub = transport.state_subscriber(STATE_BUFFER)?;
    let gain_pub = transport.gain_publisher()?;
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
    let result = estimate(opts, &transport, &state_sub, &gain_pub, &mut report);
    if let Err(e) = &result {
        report.outcome = "error".into();
        report.error = Some(e.to_string());
    }
    report.wall_time_ns = now_ns() - start;
    report.cpu_time_ns = crate::clock::cpu_time_ns() - cpu0;
    if let Some(path) = &opts.report {
        write_json_atomic(path, &report).map_err(|source| RoleError::Io {
            path: path.clone(),
            source,
        })?;
    }
    result.map(|_| report)
}

fn row_major(m: &DMatrix<f64>) -> Vec<f64> {
    let mut v = Vec::with_capacity(m.len());
    for i in 0..m.nrows() {
        for j in 0..m.ncols() {
            v.push(m[(i, j)]);
        }
    }
    v
}

fn estimate(
    opts: &EstimatorOptions,
    transport: &Transport,
    state_sub: &crate::transport::Subscriber<StateMsg>,
    gain_pub: &Publisher<GainMsg>,
    report: &mut EstimatorReport,
) -> Result<(), RoleError> {
    log(
        "estimator",
        &format!(
            "loop `{}`: {} with k = {}, sigma = {}, T = {}; waiting for the plant",
            opts.loop_name,
            opts.method.name().to_uppercase(),
            opts.episodes,
            opts.sigma,
            opts.horizon
        ),
    );
    // The first state gives the dimensions and the time base.
    let give_up = now_ns() + opts.connect_timeout.as_nanos() as u64;
    let first: StateMsg = loop {
        if let Some(s) = state_sub.receive()? {
            match s.validate(None) {
                Ok(_) => break *s,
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
                "no state arrived on loop `{}` within {:.0} s; start stabilizer-plant with --loop {}",
                opts.loop_name,
                opts.connect_timeout.as_secs_f64(),
                opts.loop_name
            )));
        }
        if !transport.sleep(Duration::from_millis(2)) {
            report.outcome = "stopped".into();
            return Ok(());
        }
    };
    let (p, r) = (first.header.p as usize, first.header.r as usize);
    report.p = p;
    report.r = r;
    if opts.q.nrows() != p || opts.r.nrows() != r {
        return Err(RoleError::Invalid(format!(
            "the plant has p = {p} states and r = {r} inputs but the configured cost has Q {}x{} and R {}x{}; give a [system] whose dimensions match the plant",
            opts.q.nrows(),
            opts.q.ncols(),
            opts.r.nrows(),
            opts.r.ncols()
        )));
    }
    let cfg = LearnerConfig {
        method: opts.method,
        episodes: opts.episodes,
        sigma: opts.sigma,
        horizon: opts.horizon,
        noise_floor: opts.noise_floor,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut learner = Learner::new(cfg, &opts.q, &opts.r, &mut rng)?;
    let n = learner.episode_len() as u64;
    let k = opts.episodes as u64;
    let period = first.period_ns.max(1);
    let lead = if opts.lead_steps > 0 {
        opts.lead_steps
    } else {
        (20_000_000 / period).max(10)
    };
    let s0 = first.header.step + lead;
    let switch_delay = if opts.switch_delay_steps > 0 {
        opts.switch_delay_steps
    } else {
        2_000_000_u64.div_ceil(period).max(1)
    };
    report.episode_len = n as usize;
    report.schedule_start = s0;
    report.sp_redraws = learner.redraws();
    report.exploration_gains = learner.gains().iter().map(matrix_rows).collect();
    log(
        "estimator",
        &format!(
            "plant has p = {p}, r = {r}; episodes of {n} steps from step {s0} (learned gain scheduled at step {})",
            s0 + k * n + switch_delay
        ),
    );
    let gains: Vec<Vec<f64>> = learner.gains().iter().map(row_major).collect();
    let send_gain = |i: usize| -> Result<(), RoleError> {
        let l = &gains[i];
        let msg = GainMsg::new(
            Header::new(p, r, s0 + i as u64 * n, now_ns(), 0),
            i as u64 + 1,
            GAIN_KIND_EXPLORATION,
            i as u32,
            0,
            l,
        );
        gain_pub.send(&msg)?;
        Ok(())
    };
    send_gain(0)?;
    let mut sent = 1usize;
    if opts.episodes > 1 {
        send_gain(1)?;
        sent = 2;
    }
    let last_step = s0 + k * n;
    let mut rejects = RateLimitedLog::default();
    let mut prev: Option<StateMsg> = None;
    let mut pending_first = Some(first);
    let mut learned = false;
    let mut latest_ts = first.header.timestamp_ns;
    let mut latest_step = first.header.step;
    loop {
        // Drain the buffer (the first state is processed like any other).
        let mut stop = false;
        loop {
            let msg = match pending_first.take() {
                Some(m) => m,
                None => match state_sub.receive()? {
                    Some(s) => *s,
                    None => break,
                },
            };
            report.samples += 1;
            if msg.header.flags & STATE_FLAG_STOP != 0 {
                stop = true;
            }
            if let Err(e) = msg.validate(Some((p, r))) {
                report.rejected_states += 1;
                rejects.log(
                    "estimator",
                    "invalid_state",
                    &format!("refused state {}: {e}", msg.header.step),
                );
                continue;
            }
            let s = msg.header.step;
            latest_ts = msg.header.timestamp_ns;
            latest_step = s;
            if let Some(pv) = &prev {
                let ps = pv.header.step;
                if s <= ps {
                    if !stop {
                        report.out_of_order += 1;
                        rejects.log(
                            "estimator",
                            "out_of_order",
                            &format!("state {s} after {ps}: ignored"),
                        );
                    }
                    continue;
                }
                if s > ps + 1 {
                    report.lost_samples += s - ps - 1;
                    rejects.log(
                        "estimator",
                        "lost_samples",
                        &format!(
                            "states {}..{} never arrived (gap not fitted)",
                            ps + 1,
                            s - 1
                        ),
                    );
                } else if ps >= s0 && ps < last_step {
                    // The pair (x(ps), x(ps + 1)): fitted only if u(ps) was the scheduled gain.
                    let t = ps - s0;
                    let episode = learner.episode_of(t).unwrap_or(0);
                    let expected_gain = episode as u64 + 1;
                    if msg.applied_gain_id != expected_gain
                        || msg.header.flags & STATE_FLAG_MISSED_INPUT != 0
                    {
                        report.off_schedule_pairs += 1;
                        rejects.log(
                            "estimator",
                            "off_schedule",
                            &format!(
                                "step {ps}: input used gain {} but episode {episode} scheduled gain {expected_gain}; pair not fitted",
                                msg.applied_gain_id
                            ),
                        );
                    } else {
                        let xa = ScaledVec::from_plain(&pv.x[..p]);
                        let xb = ScaledVec::from_plain(&msg.x[..p]);
                        if learner.observe(t, &xa, &xb) == Observation::DroppedNonFinite {
                            rejects.log(
                                "estimator",
                                "non_finite",
                                &format!("step {ps}: non-finite pair dropped"),
                            );
                        }
                    }
                }
            }
            prev = Some(msg);
            // Send the next exploration gain one episode ahead.
            while sent < opts.episodes && s + n >= s0 + sent as u64 * n {
                send_gain(sent)?;
                sent += 1;
            }
            if !learned && s >= last_step && !stop {
                learned = true;
                report.last_sample_seen_ns = Some(now_ns());
                report.last_sample_ns = Some(msg.header.timestamp_ns);
                finish_learning(
                    opts,
                    &learner,
                    gain_pub,
                    (p, r),
                    last_step + switch_delay,
                    report,
                )?;
            }
        }
        if stop {
            if !learned {
                let summaries = learner.episode_summaries();
                report.used_rows = summaries.iter().map(|e| e.used_rows).collect();
                report.outcome = "stopped".into();
                log(
                    "estimator",
                    "the plant stopped before the exploration ended",
                );
            } else if report.outcome.is_empty() {
                report.outcome = "finished".into();
            }
            break;
        }
        if transport.stop_requested() {
            report.outcome = "stopped".into();
            break;
        }
        gain_pub.update_connections();
        // Sleep; close to the last exploration sample, in short naps so the
        // learned gain follows it quickly.
        let now = now_ns();
        let nap = if !learned {
            let due = latest_ts + last_step.saturating_sub(latest_step) * period;
            if due > now + 3_000_000 {
                opts.poll.min(Duration::from_nanos(due - now - 2_000_000))
            } else {
                Duration::from_micros(20)
            }
        } else {
            opts.poll
        };
        if !transport.sleep(nap) {
            report.outcome = "stopped".into();
            break;
        }
    }
    let summaries = learner.episode_summaries();
    report.used_rows = summaries.iter().map(|e| e.used_rows).collect();
    report.dropped_rows = summaries
        .iter()
        .map(|e| e.dropped_growth + e.dropped_nonfinite)
        .sum();
    report.rejections = rejects.counts();
    Ok(())
}

fn finish_learning(
    opts: &EstimatorOptions,
    learner: &Learner,
    gain_pub: &Publisher<GainMsg>,
    (p, r): (usize, usize),
    apply_from: u64,
    report: &mut EstimatorReport,
) -> Result<(), RoleError> {
    let t = now_ns();
    match learner.finish() {
        Ok(learned) => {
            let l = row_major(learned.gain());
            let msg = GainMsg::new(
                Header::new(p, r, apply_from, now_ns(), 0),
                opts.episodes as u64 + 1,
                GAIN_KIND_LEARNED,
                u32::MAX,
                opts.settle_steps,
                &l,
            );
            gain_pub.send(&msg)?;
            let published = msg.header.timestamp_ns;
            report.fit_ns = Some(published - t);
            report.learned_published_ns = Some(published);
            report.learned_scheduled_step = Some(apply_from);
            report.theta_hat = Some(matrix_rows(&learned.theta_hat));
            report.learned_gain = Some(matrix_rows(learned.gain()));
            report.riccati_k = Some(matrix_rows(&learned.lqr.k));
            report.estimated_rho = Some(learned.estimated_rho);
            report.skipped_episodes = learned.skipped_episodes.clone();
            log(
                "estimator",
                &format!(
                    "learned gain published for step {apply_from} (estimated closed-loop rho {:.3}, fit {:.1} us)",
                    learned.estimated_rho,
                    (published - t) as f64 / 1e3
                ),
            );
            Ok(())
        }
        Err(e) => {
            report.outcome = "fit_failed".into();
            report.error = Some(e.to_string());
            log(
                "estimator",
                &format!("the fit failed: {e}; the controller keeps the last exploration gain"),
            );
            Ok(())
        }
    }
}
