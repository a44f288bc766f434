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

use super::checkpoint::{Checkpoint, FORMAT_VERSION, RunIdentity, wall_ns};
use super::{RateLimitedLog, RoleError, log};
use crate::algorithm::{Learner, LearnerConfig, Method, Observation};
use crate::clock::{now_ns, set_timer_slack_ns};
use crate::math::norm2 as norm;
use crate::math::scaled::ScaledVec;
use crate::protocol::{
    GAIN_KIND_EXPLORATION, GAIN_KIND_LEARNED, GainMsg, Header, STATE_FLAG_MISSED_INPUT,
    STATE_FLAG_STOP, StateMsg,
};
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
    pub outcome: String,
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
        report.outcome = "error".into();
        report.error = Some(e.to_string());
    }
    report.wall_time_ns = now_ns() - start;
    report.cpu_time_ns = crate::clock::cpu_time_ns() - cpu0;
    super::write_report(opts.report.as_deref(), &report)?;
    result.map(|_| report)
}

fn row_major(m: &DMatrix<f64>) -> Vec<f64> {
    // nalgebra stores column-major: the transpose's storage is m row-major.
    m.transpose().as_slice().to_vec()
}

/// The learned gain `l` (row-major) for session `sess`, applying from `apply`.
fn learned_gain_msg(
    opts: &EstimatorOptions,
    (p, r): (usize, usize),
    sess: &Session,
    apply: u64,
    l: &[f64],
) -> GainMsg {
    GainMsg::new(
        Header::new(p, r, apply, now_ns(), 0),
        sess.first_id + opts.episodes as u64,
        GAIN_KIND_LEARNED,
        u32::MAX,
        opts.settle_steps,
        sess.id,
        l,
    )
}

/// The schedule of one plant session: learner time `t = step - base`.
#[derive(Clone, Serialize, Deserialize)]
pub(crate) struct Session {
    pub(crate) id: u64,
    pub(crate) base: i64,
    /// Pairs with learner time below this were covered by an earlier
    /// session (or its lead-in) and are not fitted.
    pub(crate) t_floor: u64,
    /// Gain id of episode 0 in this session (episode e has `first_id + e`,
    /// the learned gain `first_id + k`).
    pub(crate) first_id: u64,
    /// Exploration episodes whose gain was published in this session.
    pub(crate) sent: usize,
    pub(crate) learned_sent: bool,
}

impl Session {
    fn t_of(&self, step: u64) -> Option<u64> {
        let t = step as i64 - self.base;
        (t >= 0).then_some(t as u64)
    }

    fn step_of(&self, t: u64) -> u64 {
        (self.base + t as i64).max(0) as u64
    }
}

/// Post-switch decay of the state norm, from the states the estimator sees.
#[derive(Default)]
struct Decay {
    explo_sq: f64,
    explo_n: u64,
    after: Vec<f64>,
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
            report.outcome = "stopped".into();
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
    if opts.strategy.exploration == crate::learn::Exploration::Bounded {
        // Bounded exploration: its own pure core and loop (and its own
        // checkpoint variant).
        return super::bounded::estimate_bounded(
            opts,
            transport,
            state_sub,
            gain_pub,
            telemetry,
            report,
            first,
            (q_cost, r_cost),
        );
    }
    report.strategy = opts.strategy.label();
    let cfg = LearnerConfig {
        method: opts.method,
        episodes: opts.episodes,
        sigma: opts.sigma,
        horizon: opts.horizon,
        noise_floor: opts.noise_floor,
    };
    let checkpoint = match &opts.state_file {
        None => None,
        Some(path) => {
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
            match Checkpoint::load(path, &id, opts.plant_timeout) {
                Ok(ck) => ck,
                Err(e) => {
                    log("estimator", &format!("refusing to resume: {e}"));
                    report.checkpoint_refused = Some(e.to_string());
                    None
                }
            }
        }
    };
    let mut learner = match &checkpoint {
        Some(ck) => ck.learner.clone(),
        None => {
            let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
            Learner::new(cfg, &q_cost, &r_cost, &mut rng)?
        }
    };
    let n = learner.episode_len() as u64;
    let k = opts.episodes as u64;
    let total = k * n;
    let period = first.period_ns.max(1);
    report.plant_period_ns = period;
    let lead = if opts.lead_steps > 0 {
        opts.lead_steps
    } else {
        (20_000_000 / period).max(10)
    };
    let switch_delay = if opts.switch_delay_steps > 0 {
        opts.switch_delay_steps
    } else {
        2_000_000_u64.div_ceil(period).max(1)
    };
    let s0 = first.header.step + lead;
    report.episode_len = n as usize;
    report.schedule_start = s0;
    if let Some(ck) = &checkpoint {
        // Keep the counters of the run so far; this process's own fields stay.
        let mine = (report.pid, report.cleaned_dead_nodes, report.cost.clone());
        *report = ck.report.clone();
        (report.pid, report.cleaned_dead_nodes, report.cost) = mine;
        report.resumed_from_checkpoint = true;
        report.resumed_rows = learner
            .episode_summaries()
            .iter()
            .map(|e| e.used_rows)
            .sum();
        report.outcome = String::new();
    }
    report.sp_redraws = learner.redraws();
    report.exploration_gains = learner.gains().iter().map(matrix_rows).collect();
    log(
        "estimator",
        &format!(
            "plant has p = {p}, r = {r}; episodes of {n} steps from step {s0} (learned gain scheduled at step {})",
            s0 + total + switch_delay
        ),
    );
    let gains: Vec<Vec<f64>> = learner.gains().iter().map(row_major).collect();
    let send_gain = |sess: &Session, episode: usize, apply: u64| -> Result<(), RoleError> {
        let msg = GainMsg::new(
            Header::new(p, r, apply, now_ns(), 0),
            sess.first_id + episode as u64,
            GAIN_KIND_EXPLORATION,
            episode as u32,
            0,
            sess.id,
            &gains[episode],
        );
        gain_pub.send(&msg)?;
        Ok(())
    };
    let mut learned: Option<Vec<f64>> = None;
    let mut prev: Option<StateMsg> = None;
    let mut sess = match checkpoint {
        Some(ck) => {
            learned = ck.learned;
            prev = ck.last_state.map(|(step, session, gain, flags, x)| {
                StateMsg::new(Header::new(p, r, step, 0, flags), period, gain, session, &x)
            });
            log(
                "estimator",
                &format!(
                    "resumed from checkpoint {}: {} rows fitted, last step {}; states since then are lost and not fitted across",
                    opts.state_file
                        .as_ref()
                        .map(|f| f.display().to_string())
                        .unwrap_or_default(),
                    report.resumed_rows,
                    prev.as_ref().map(|m| m.header.step).unwrap_or(0)
                ),
            );
            let sess = ck.session;
            // Re-send the schedule of this session (same ids: the
            // controller ignores what it already has).
            if sess.id == first.session {
                if let Some(l) = learned.as_ref().filter(|l| !l.is_empty()) {
                    let apply = report
                        .learned_scheduled_step
                        .unwrap_or(first.header.step + 1);
                    gain_pub.send(&learned_gain_msg(opts, (p, r), &sess, apply, l))?;
                } else {
                    let t_now = sess.t_of(first.header.step).unwrap_or(0);
                    let from = ((t_now / n.max(1)) as usize).min(sess.sent.saturating_sub(1));
                    for e in from..sess.sent {
                        send_gain(&sess, e, sess.step_of(e as u64 * n))?;
                    }
                }
            }
            sess
        }
        None => Session {
            id: first.session,
            base: s0 as i64,
            t_floor: 0,
            first_id: 1,
            sent: 0,
            learned_sent: false,
        },
    };
    // Episodes 0 and 1 at once, each later one an episode ahead.
    while sess.sent < opts.episodes.min(2) {
        send_gain(&sess, sess.sent, sess.step_of(sess.sent as u64 * n))?;
        sess.sent += 1;
    }
    let mut rejects = RateLimitedLog::default();
    let mut last_checkpoint = now_ns();
    let mut checkpoint_episode = prev
        .as_ref()
        .and_then(|m| sess.t_of(m.header.step))
        .map(|t| t / n.max(1));
    let mut pending_first = Some(first);
    let mut latest_ts = first.header.timestamp_ns;
    let mut latest_step = first.header.step;
    let mut last_rx = now_ns();
    let mut silent = false;
    let mut decay = Decay::default();
    loop {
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
            last_rx = now_ns();
            if silent {
                silent = false;
                log(
                    "estimator",
                    &format!("the plant is back (state {})", msg.header.step),
                );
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
            telemetry.saw_state(&msg);
            if msg.header.flags & STATE_FLAG_STOP != 0 {
                stop = true;
                continue;
            }
            let s = msg.header.step;
            if msg.session != sess.id {
                // The plant restarted: its steps start over. Keep every
                // fitted row; resume the schedule where the data stopped.
                report.plant_restarts += 1;
                let t_resume = prev
                    .as_ref()
                    .and_then(|pv| sess.t_of(pv.header.step))
                    .map_or(sess.t_floor, |t| (t + 1).max(sess.t_floor));
                let new_first_id = sess.first_id + k + 1;
                sess = Session {
                    id: msg.session,
                    base: (s + lead) as i64 - t_resume as i64,
                    t_floor: t_resume,
                    first_id: new_first_id,
                    sent: 0,
                    learned_sent: false,
                };
                prev = None;
                log(
                    "estimator",
                    &format!(
                        "plant restarted (new session at step {s}): keeping {} fitted rows, resuming the schedule at exploration step {t_resume} from plant step {}",
                        learner
                            .episode_summaries()
                            .iter()
                            .map(|e| e.used_rows)
                            .sum::<usize>(),
                        s + lead
                    ),
                );
                if learned.is_none() && t_resume < total {
                    let e = (t_resume / n) as usize;
                    send_gain(&sess, e, s + lead)?;
                    sess.sent = e + 1;
                } else {
                    // Exploration is over (or all its data is in and the fit
                    // follows at once): the new plant gets the learned gain
                    // only (none if the fit failed: the controller keeps its
                    // current gain), never an exploration gain again. It
                    // is scheduled `lead` steps ahead, as a resumed
                    // exploration gain is: the controller holds its current
                    // gain until then, and the switch lands on schedule.
                    if let Some(l) = learned.as_ref().filter(|l| !l.is_empty()) {
                        gain_pub.send(&learned_gain_msg(opts, (p, r), &sess, s + lead, l))?;
                        sess.learned_sent = true;
                    }
                    sess.sent = opts.episodes;
                }
            }
            latest_ts = msg.header.timestamp_ns;
            latest_step = s;
            let xnorm = norm(&msg.x[..p]);
            if xnorm > opts.safety_bound {
                log(
                    "estimator",
                    &format!(
                        "state norm {xnorm:.3e} at step {s} exceeds the safety bound {:.1e}: stopping (diverged)",
                        opts.safety_bound
                    ),
                );
                report.outcome = "diverged".into();
                stop = true;
                break;
            }
            if let Some(pv) = &prev {
                let ps = pv.header.step;
                if s <= ps {
                    report.out_of_order += 1;
                    rejects.log(
                        "estimator",
                        "out_of_order",
                        &format!("state {s} after {ps}: ignored"),
                    );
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
                } else if let Some(t) = sess.t_of(ps).filter(|t| *t >= sess.t_floor && *t < total) {
                    // The pair (x(ps), x(ps + 1)): fitted only if u(ps) was the scheduled gain.
                    let episode = t / n;
                    let expected_gain = sess.first_id + episode;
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
            // Norms for the report: during exploration and after the switch.
            let learned_id = sess.first_id + k;
            if learned.is_some() && msg.applied_gain_id == learned_id {
                if report.switch_step.is_none() {
                    report.switch_step = Some(s.saturating_sub(1));
                }
                decay.after.push(xnorm);
            } else if sess.t_of(s).is_some_and(|t| t < total) && learned.is_none() {
                decay.explo_sq += xnorm * xnorm;
                decay.explo_n += 1;
            }
            prev = Some(msg);
            // Send the next exploration gain one episode ahead.
            if let Some(t) = sess.t_of(s) {
                while sess.sent < opts.episodes && t + n >= sess.sent as u64 * n {
                    let apply = sess.step_of(sess.sent as u64 * n);
                    send_gain(&sess, sess.sent, apply)?;
                    sess.sent += 1;
                }
                if learned.is_none() && t >= total {
                    report.last_sample_seen_ns = Some(now_ns());
                    report.last_sample_ns = Some(msg.header.timestamp_ns);
                    let apply = s + switch_delay;
                    if let Some(l) =
                        finish_learning(opts, &learner, gain_pub, (p, r), apply, &sess, report)?
                    {
                        learned = Some(l);
                        sess.learned_sent = true;
                    } else {
                        // The fit failed: keep the last exploration gain; stop learning.
                        learned = Some(Vec::new());
                    }
                }
            }
        }
        // The plant publishes a step's telemetry before its next state (and
        // all of it before its final state), so this poll has it.
        telemetry.poll(Some((p, r)), &mut rejects)?;
        if stop {
            if report.outcome == "diverged" {
                // Reported above.
            } else if learned.is_none() {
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
        // A plant that published before and has gone quiet.
        let quiet = now_ns().saturating_sub(last_rx);
        if quiet > opts.silence.as_nanos() as u64 && !silent {
            silent = true;
            report.plant_silences += 1;
            log(
                "estimator",
                &format!(
                    "the plant is silent (no state for {:.0} ms after step {latest_step}): keeping the fitted data, waiting up to {:.0} s for it to return",
                    quiet as f64 / 1e6,
                    opts.plant_timeout.as_secs_f64()
                ),
            );
            transport.cleanup_dead_nodes();
        }
        if quiet > opts.plant_timeout.as_nanos() as u64 {
            log(
                "estimator",
                "the plant did not return: stopping (plant_lost)",
            );
            report.outcome = "plant_lost".into();
            break;
        }
        gain_pub.update_connections();
        // Checkpoint at every episode boundary and every `checkpoint_every`.
        if let Some(path) = &opts.state_file {
            let episode_now = prev
                .as_ref()
                .and_then(|m| sess.t_of(m.header.step))
                .map(|t| t / n.max(1));
            let due =
                now_ns().saturating_sub(last_checkpoint) >= opts.checkpoint_every.as_nanos() as u64;
            if due || episode_now != checkpoint_episode {
                let ck = Checkpoint {
                    format_version: FORMAT_VERSION,
                    loop_name: opts.loop_name.clone(),
                    method: opts.method,
                    episodes: opts.episodes,
                    sigma: opts.sigma,
                    horizon: opts.horizon,
                    seed: opts.seed,
                    p,
                    r,
                    learner: learner.clone(),
                    session: sess.clone(),
                    learned: learned.clone(),
                    last_state: prev.as_ref().map(|m| {
                        (
                            m.header.step,
                            m.session,
                            m.applied_gain_id,
                            m.header.flags,
                            m.x[..p].to_vec(),
                        )
                    }),
                    report: report.clone(),
                    written_ns: wall_ns(),
                };
                match ck.save(path) {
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
        let nap = if learned.is_none() && !silent {
            let due_t = sess.step_of(total);
            let due = latest_ts + due_t.saturating_sub(latest_step) * period;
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
    if let Some(path) = &opts.state_file {
        // The run is over: nothing to resume.
        if matches!(
            report.outcome.as_str(),
            "finished" | "diverged" | "fit_failed"
        ) {
            let _ = std::fs::remove_file(path);
        }
    }
    if decay.explo_n > 0 {
        report.exploration_rms_norm = Some((decay.explo_sq / decay.explo_n as f64).sqrt());
    }
    if let Some(&first_after) = decay.after.first() {
        report.norm_at_switch = Some(first_after);
        if decay.after.len() > 4 {
            let tail = &decay.after[decay.after.len() - (decay.after.len() / 10).max(4)..];
            let settled = (tail.iter().map(|x| x * x).sum::<f64>() / tail.len() as f64).sqrt();
            report.settled_rms_norm = Some(settled);
            report.steps_to_settle = decay
                .after
                .iter()
                .position(|x| *x <= 3.0 * settled)
                .map(|i| i as u64);
        }
    }
    Ok(())
}

/// Fits theta and publishes `L(theta_hat)`; the gain (row-major) on success.
fn finish_learning(
    opts: &EstimatorOptions,
    learner: &Learner,
    gain_pub: &Publisher<GainMsg>,
    (p, r): (usize, usize),
    apply_from: u64,
    sess: &Session,
    report: &mut EstimatorReport,
) -> Result<Option<Vec<f64>>, RoleError> {
    let t = now_ns();
    match learner.finish() {
        Ok(learned) => {
            let l = row_major(learned.gain());
            let msg = learned_gain_msg(opts, (p, r), sess, apply_from, &l);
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
            Ok(Some(l))
        }
        Err(e) => {
            // Never keep a random gain: the safe input is zero (the paper's
            // schedule has no estimate to recover with), sent as the final
            // gain so the run ends after its settle steps.
            let zero = vec![0.0; p * r];
            gain_pub.send(&learned_gain_msg(opts, (p, r), sess, apply_from, &zero))?;
            report.outcome = "fit_failed".into();
            report.error = Some(e.to_string());
            report.learned_scheduled_step = Some(apply_from);
            log(
                "estimator",
                &format!(
                    "the fit failed: {e}; applying zero input (the safe input) from step {apply_from}, never the last random exploration gain"
                ),
            );
            Ok(None)
        }
    }
}
