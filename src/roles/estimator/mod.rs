//! The estimator process: learns a stabilizing gain online from the
//! plant's states, with either learner (`--exploration bounded`, the
//! default, or `paper`, the paper's SF/SP schedule), and publishes the
//! gains it decides (exploration, recovery, learned), each tagged with the
//! step it applies from. It sleeps between polls (never spins): samples
//! wait in its subscriber buffer ([`crate::transport::STATE_BUFFER`]).
//!
//! The modules form a chain, leaf first: [`wire`] (arrivals, gains on the
//! wire, timings) <- [`core`] (options, report, the loop's [`Counters`],
//! the [`EstimatorCore`] trait) <- [`checkpoint`] (one [`Checkpoint<S>`]
//! for both) <- the two pure cores, [`paper::PaperCore`] and
//! [`bounded::BoundedCore`] <- this module: [`drive`], the one I/O loop
//! over either core (receive, decide, act, report), with [`intake`]
//! (receiving, liveness). The replay ([`crate::replay`]) feeds a record to
//! the same cores through the same trait.

pub mod bounded;
pub mod checkpoint;
#[cfg(test)]
mod checkpoint_tests;
pub mod core;
pub mod counters;
pub(crate) mod intake;
pub mod paper;
pub mod wire;

use nalgebra::DMatrix;

use self::checkpoint::{Checkpoint, RunIdentity};
pub use self::core::{Counters, EstimatorCore, EstimatorOptions, EstimatorReport, Reaction, Start};
use self::intake::{Incoming, Intake, over_safety_bound};
use self::wire::{FIRST_STATE_POLL, Regime, lead_steps};
use crate::clock::{now_ns, set_timer_slack_ns};
use crate::learn::Exploration;
use crate::math::norm2 as norm;
use crate::outcome::Outcome;
use crate::protocol::{STATE_FLAG_STOP, StateMsg, StatusMsg};
use crate::roles::telemetry::TelemetryWatch;
use crate::roles::{RateLimitedLog, RoleError, log};
use crate::transport::{
    GainWriter, LimitsReader, Publisher, Role, STATE_BUFFER, StateReader, Transport,
};

/// Runs until the plant's final state or a signal.
pub fn run_estimator(opts: &EstimatorOptions) -> Result<EstimatorReport, RoleError> {
    set_timer_slack_ns(1);
    let transport = Transport::open(&opts.loop_name, Role::Estimator)?;
    // The telemetry subscriber and the gain publisher before the state
    // subscriber: a plant starts ticking once it counts its state
    // subscribers, and telemetry sent before the subscriber exists is lost.
    let telemetry = TelemetryWatch::new(transport.telemetry_subscriber()?);
    // Room for a 16-state, 16-input gain; a larger one grows the segment once.
    let gain_pub = transport.gain_publisher(16 * 16 + 16)?;
    let limits_sub = transport.limits_subscriber()?;
    let status_pub = transport.status_publisher()?;
    let state_sub = transport.state_subscriber(STATE_BUFFER)?;
    let mut report = EstimatorReport {
        pid: std::process::id(),
        method: opts.method.name().into(),
        episodes: opts.episodes,
        sigma: opts.sigma,
        horizon: opts.horizon,
        strategy: opts.strategy.label(),
        cleaned_dead_nodes: transport.cleaned_dead_nodes(),
        ..EstimatorReport::default()
    };
    let start = now_ns();
    let cpu0 = crate::clock::cpu_time_ns();
    let mut io = Io {
        opts,
        transport: &transport,
        state_sub: &state_sub,
        gain_pub: &gain_pub,
        limits_sub: &limits_sub,
        status_pub: &status_pub,
        telemetry,
    };
    let result = estimate(&mut io, &mut report);
    // Whatever the last pass of the loop left (a stop on divergence).
    let _ = io.telemetry.poll(None, &mut RateLimitedLog::default());
    report.plant_timing = io.telemetry.timing();
    if let Err(e) = &result {
        report.outcome = Outcome::Error;
        report.error = Some(e.to_string());
    }
    report.wall_time_ns = now_ns() - start;
    report.cpu_time_ns = crate::clock::cpu_time_ns() - cpu0;
    crate::roles::write_report(opts.report.as_deref(), &report)?;
    result.map(|_| report)
}

/// The estimator's ports and settings, for the loop.
struct Io<'a> {
    opts: &'a EstimatorOptions,
    transport: &'a Transport,
    state_sub: &'a StateReader,
    gain_pub: &'a GainWriter,
    limits_sub: &'a LimitsReader,
    /// The learner's status for monitors ([`StatusMsg`]).
    status_pub: &'a Publisher<StatusMsg>,
    telemetry: TelemetryWatch,
}

/// Waits for the plant's first state (dimensions, time base), settles the
/// LQR cost, and drives the configured learner's core.
fn estimate(io: &mut Io<'_>, report: &mut EstimatorReport) -> Result<(), RoleError> {
    let opts = io.opts;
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
    let mut counters = Counters::default();
    let Some(first) = first_state(io, &mut counters)? else {
        report.outcome = Outcome::Stopped;
        report.take_counters(&counters);
        return Ok(());
    };
    let (p, r) = (first.header.p as usize, first.header.r as usize);
    report.p = p;
    report.r = r;
    report.plant_period_ns = first.period_ns.max(1);
    let cost = cost_for(opts, p, r, report)?;
    let limits = limits_for(io, &first, report)?;
    let start = Start {
        opts,
        first: &first,
        cost,
        limits,
    };
    if opts.strategy.exploration != Exploration::Paper {
        drive::<bounded::BoundedCore>(io, &start, counters, report)
    } else {
        drive::<paper::PaperCore>(io, &start, counters, report)
    }
}

/// An estimator that starts afresh far behind the plant (descheduled
/// while its first state waited in the buffer) schedules from the newest
/// state there: a schedule counted from the oldest one would apply the
/// first gain after the step it was meant for, and the switch would be
/// late. Behind by less than half the lead (the usual poll's state or
/// two), it schedules from the first state as always, and a seed's run is
/// the same run. Returns the states to take, in order, the schedule's
/// first state first: from the newest on when behind (those passed over
/// are counted as received), otherwise all of them; the first other state
/// met (a STOP, a restarted plant's, an invalid one) comes last.
fn catch_up<C: EstimatorCore>(
    io: &Io<'_>,
    first: StateMsg,
    counters: &mut Counters,
) -> Result<Vec<StateMsg>, RoleError> {
    let lead = lead_steps(io.opts.lead_steps, first.period_ns.max(1), C::LEAD);
    let first_step = first.header.step;
    let mut queue = vec![first];
    let mut held = None;
    while let Some(s) = io.state_sub.receive()? {
        if !continues(&queue[queue.len() - 1], &s) {
            held = Some(s);
            break;
        }
        queue.push(s);
    }
    let behind = queue[queue.len() - 1].header.step - first_step;
    if 2 * behind >= lead.max(1) {
        let passed = queue.len() as u64 - 1;
        counters.samples += passed;
        queue.drain(..queue.len() - 1);
        log(
            "estimator",
            &format!(
                "started {passed} state(s) behind the plant: scheduling from its newest, step {}",
                queue[0].header.step
            ),
        );
    }
    queue.extend(held);
    Ok(queue)
}

/// `next` is a later state of the same plant session as `newest`, valid,
/// of its dimensions, and not a STOP: one the start may pass over.
fn continues(newest: &StateMsg, next: &StateMsg) -> bool {
    let dims = (newest.header.p as usize, newest.header.r as usize);
    next.validate(Some(dims)).is_ok()
        && next.header.flags & STATE_FLAG_STOP == 0
        && next.session == newest.session
        && next.header.step > newest.header.step
}

/// The plant's first valid state (refused ones counted); `None` after a
/// termination request.
fn first_state(io: &Io<'_>, counters: &mut Counters) -> Result<Option<StateMsg>, RoleError> {
    let opts = io.opts;
    let give_up = now_ns() + opts.connect_timeout.as_nanos() as u64;
    loop {
        if let Some(s) = io.state_sub.receive()? {
            match s.validate(None) {
                Ok(_) if s.header.flags & STATE_FLAG_STOP == 0 => return Ok(Some(s)),
                Ok(_) => continue,
                Err(e) => {
                    counters.rejected_states += 1;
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
        if !io.transport.sleep(FIRST_STATE_POLL) {
            return Ok(None);
        }
    }
}

/// The LQR cost for a plant of `p` states and `r` inputs: the configured
/// one, or `Q = I, R = I` when none was configured for these dimensions.
fn cost_for(
    opts: &EstimatorOptions,
    p: usize,
    r: usize,
    report: &mut EstimatorReport,
) -> Result<(DMatrix<f64>, DMatrix<f64>), RoleError> {
    if opts.cost.0.nrows() == p && opts.cost.1.nrows() == r {
        report.cost = "configured".into();
        return Ok(opts.cost.clone());
    }
    if opts.explicit_cost {
        return Err(RoleError::Invalid(format!(
            "the plant announces p = {p} states and r = {r} inputs but the configured system has Q {}x{} and R {}x{}; give a system whose dimensions match the plant, or none (then Q = I, R = I)",
            opts.cost.0.nrows(),
            opts.cost.0.ncols(),
            opts.cost.1.nrows(),
            opts.cost.1.ncols()
        )));
    }
    report.cost = "identity".into();
    log(
        "estimator",
        &format!("no cost configured for a {p}-state, {r}-input plant: Q = I, R = I"),
    );
    Ok((DMatrix::identity(p, p), DMatrix::identity(r, r)))
}

/// The plant's limits: the config's `[limits]` (they win), else the ones
/// the plant announced for the session of `first`, else none. Where they
/// came from is in the report (`limits_source`).
fn limits_for(
    io: &Io<'_>,
    first: &StateMsg,
    report: &mut EstimatorReport,
) -> Result<crate::learn::Limits, RoleError> {
    let dims = (first.header.p as usize, first.header.r as usize);
    let announced = io
        .limits_sub
        .latest()?
        .filter(|m| m.session == first.session);
    if !io.opts.limits.is_empty() {
        report.limits_source = "config".into();
        if announced.is_some() {
            log(
                "estimator",
                "the plant announced limits; the configured [limits] win",
            );
        }
        return Ok(io.opts.limits.clone());
    }
    let Some(m) = announced else {
        report.limits_source = "none".into();
        return Ok(crate::learn::Limits::default());
    };
    if let Err(e) = m.validate(Some(dims)) {
        log(
            "estimator",
            &format!("refused the limits the plant announced ({e}): learning without limits"),
        );
        report.limits_source = "none".into();
        return Ok(crate::learn::Limits::default());
    }
    report.limits_source = "plant".into();
    log(
        "estimator",
        &format!(
            "the plant announced its limits: state {:?}, input {:?} (0: none)",
            m.state, m.input
        ),
    );
    Ok(crate::learn::Limits {
        state: m.state,
        input: m.input,
    })
}

/// The run's identity, as its checkpoint must match it.
fn run_identity(opts: &EstimatorOptions, (p, r): (usize, usize)) -> RunIdentity {
    RunIdentity {
        loop_name: opts.loop_name.clone(),
        method: opts.method,
        episodes: opts.episodes,
        sigma: opts.sigma,
        horizon: opts.horizon,
        seed: opts.seed,
        p,
        r,
        strategy: opts.strategy,
    }
}

/// What the loop keeps besides the core: where it reads, what it counted,
/// what it measured, when it last saved.
struct LoopState {
    intake: Intake,
    counters: Counters,
    rejects: RateLimitedLog,
    decay: crate::settle::Decay,
    /// (timestamp, step) of the latest state.
    latest: (u64, u64),
    last_checkpoint: u64,
    /// The plant's limits ([`Start::limits`]).
    limits: crate::learn::Limits,
    /// The plant session of the latest state.
    session: u64,
    /// The newest gain sent (0: none).
    last_gain: u64,
    /// When the last status went out; one is due (a gain was sent).
    status_at: u64,
    status_due: bool,
}

/// The status goes out at least this often while the run lasts.
const STATUS_EVERY_NS: u64 = 50_000_000;

/// Publishes the learner's status (a monitor's view; best effort: a
/// failure here never touches the loop). `verdict`: the end's, with
/// `ended` set.
fn publish_status<C: EstimatorCore>(
    io: &Io<'_>,
    core: &C,
    ls: &mut LoopState,
    (p, r): (usize, usize),
    end: Option<u32>,
) {
    let live = core.live();
    let nan = |v: Option<f64>| v.unwrap_or(f64::NAN);
    let msg = StatusMsg {
        header: crate::protocol::Header::new(p, r, ls.latest.1, ls.latest.0, 0),
        session: ls.session,
        gain_id: ls.last_gain,
        phase: if ls.last_gain == 0 {
            crate::protocol::STATUS_PHASE_WAITING
        } else {
            live.phase
        },
        episode: live.episode,
        verdict: end.unwrap_or(crate::protocol::STATUS_VERDICT_NONE),
        ended: u32::from(end.is_some()),
        rows: live.rows,
        confidence_rho: nan(live.confidence_rho),
        estimated_rho: nan(live.estimated_rho),
        predicted_rms_norm: nan(live.predicted_rms_norm),
        peak_norm: ls.counters.peak,
    };
    let _ = io.status_pub.send(&msg);
    ls.status_at = now_ns();
    ls.status_due = false;
}

/// The one estimator loop, over either learner's core: receive each state,
/// let the core decide, publish what it decided, checkpoint, sleep; at the
/// end, the report from the counters and the core.
fn drive<C: EstimatorCore>(
    io: &mut Io<'_>,
    start: &Start<'_>,
    mut counters: Counters,
    report: &mut EstimatorReport,
) -> Result<(), RoleError> {
    let opts = io.opts;
    let (p, r) = (start.first.header.p as usize, start.first.header.r as usize);
    let id = run_identity(opts, (p, r));
    let resumed = load_checkpoint::<C>(opts, &id, report);
    // A fresh schedule starts from the newest state (a resumed one fits
    // the states waiting since its checkpoint, as they come).
    let queue = match resumed {
        None => catch_up::<C>(io, start.first.clone(), &mut counters)?,
        Some(_) => vec![start.first.clone()],
    };
    let first = &queue[0].clone();
    let start = &Start {
        opts: start.opts,
        first,
        cost: start.cost.clone(),
        limits: start.limits.clone(),
    };
    let mut ls = LoopState {
        intake: Intake::new(queue, opts),
        counters,
        rejects: RateLimitedLog::default(),
        decay: crate::settle::Decay::default(),
        latest: (first.header.timestamp_ns, first.header.step),
        last_checkpoint: now_ns(),
        limits: start.limits.clone(),
        session: first.session,
        last_gain: 0,
        status_at: 0,
        status_due: true,
    };
    report.resumed_from_checkpoint = resumed.is_some();
    let (mut core, send) = C::start(start, resumed, &mut ls.counters)?;
    if report.resumed_from_checkpoint {
        report.resumed_rows = core.fitted_rows();
    }
    for g in &send {
        let m = g.msg(p, r);
        ls.last_gain = ls.last_gain.max(m.gain_id);
        io.gain_pub.send(&m)?;
    }
    save_checkpoint(opts, &id, &core, &mut ls);
    publish_status(io, &core, &mut ls, (p, r), None);
    let outcome = loop {
        let taken = take_states(io, &mut core, &mut ls, &id)?;
        if ls.status_due || now_ns().saturating_sub(ls.status_at) >= STATUS_EVERY_NS {
            publish_status(io, &core, &mut ls, (p, r), None);
        }
        if let Some(outcome) = taken {
            break outcome;
        }
        if io.transport.stop_requested() {
            break Outcome::Stopped;
        }
        if ls.intake.lost(opts, io.transport, &mut ls.counters) {
            break Outcome::PlantLost;
        }
        io.gain_pub.update_connections();
        let every = opts.checkpoint_every.as_nanos() as u64;
        if core.checkpoint_due() || now_ns().saturating_sub(ls.last_checkpoint) >= every {
            save_checkpoint(opts, &id, &core, &mut ls);
        }
        let nap = core.nap(
            opts.poll,
            ls.latest,
            report.plant_period_ns,
            ls.intake.is_silent(),
        );
        if !io.transport.sleep(nap) {
            break Outcome::Stopped;
        }
    };
    report.outcome = outcome;
    report.take_counters(&ls.counters);
    report.rejections = ls.rejects.counts();
    let predicted = core.fill_report(report);
    record_settle(report, &ls.decay, predicted, &ls.counters);
    let verdict = report
        .settle
        .as_ref()
        .map_or(crate::protocol::STATUS_VERDICT_UNKNOWN, |v| {
            crate::protocol::status_verdict_code(&v.verdict)
        });
    publish_status(io, &core, &mut ls, (p, r), Some(verdict));
    if let Some(path) = &opts.state_file {
        // The run is over: nothing to resume.
        if matches!(
            outcome,
            Outcome::Finished | Outcome::Diverged | Outcome::FitFailed | Outcome::PlantTerminated
        ) {
            let _ = std::fs::remove_file(path);
        }
    }
    Ok(())
}

/// Everything in the buffer through the core; the run's outcome if the
/// plant ended it (its STOP state, or a state past the safety bound).
fn take_states<C: EstimatorCore>(
    io: &mut Io<'_>,
    core: &mut C,
    ls: &mut LoopState,
    id: &RunIdentity,
) -> Result<Option<Outcome>, RoleError> {
    let (p, r) = (id.p, id.r);
    let mut stop = None;
    while let Some(incoming) = ls.intake.next(
        io.state_sub,
        &mut io.telemetry,
        &mut ls.counters,
        &mut ls.rejects,
    )? {
        let msg = match incoming {
            Incoming::Stop { terminated: None } => {
                stop = Some(None);
                continue;
            }
            Incoming::Stop {
                terminated: Some(code),
            } => {
                let reason = crate::protocol::termination_reason(code);
                log(
                    "estimator",
                    &format!(
                        "the plant terminated the run at step {}: {reason}",
                        ls.latest.1
                    ),
                );
                ls.counters.terminated = Some(reason);
                stop = Some(Some(Outcome::PlantTerminated));
                continue;
            }
            Incoming::State(m) => m,
        };
        let s = msg.header.step;
        ls.latest = (msg.header.timestamp_ns, s);
        let xnorm = norm(&msg.x[..p]);
        if over_safety_bound(io.opts, xnorm, s) {
            stop = Some(Some(Outcome::Diverged));
            break;
        }
        ls.session = msg.session;
        let reaction = core.on_state(&msg, &mut ls.counters, &mut ls.rejects);
        for g in &reaction.send {
            let m = g.msg(p, r);
            ls.last_gain = ls.last_gain.max(m.gain_id);
            ls.status_due = true;
            io.gain_pub.send(&m)?;
        }
        if reaction.ignored {
            continue;
        }
        match reaction.regime {
            Regime::AfterSwitch => {
                ls.counters.switch_step.get_or_insert(s.saturating_sub(1));
                ls.decay
                    .after_switch(xnorm, ls.limits.state_fraction(&msg.x[..p]));
            }
            Regime::Exploration => {
                ls.decay.exploring(xnorm);
                ls.counters.peak = ls.counters.peak.max(xnorm);
                ls.counters.explored = true;
            }
            Regime::Other => {
                if !ls.counters.explored && ls.counters.switch_step.is_none() {
                    ls.counters.pre_exploration_states += 1;
                    ls.counters.pre_exploration_sum_sq += xnorm * xnorm;
                }
            }
        }
        if reaction.checkpoint {
            save_checkpoint(io.opts, id, core, ls);
        }
    }
    // The plant publishes a step's telemetry before its next state (and
    // all of it before its final state), so this poll has it.
    io.telemetry.poll(Some((p, r)), &mut ls.rejects)?;
    Ok(stop.map(|diverged| diverged.unwrap_or_else(|| core.stop_outcome())))
}

/// The checkpoint to resume, if `--state-file` names one this run may
/// resume; a refused one is logged and reported (the run starts over).
fn load_checkpoint<C: EstimatorCore>(
    opts: &EstimatorOptions,
    id: &RunIdentity,
    report: &mut EstimatorReport,
) -> Option<Checkpoint<C::Saved>> {
    let path = opts.state_file.as_ref()?;
    match Checkpoint::load(path, id, opts.plant_timeout) {
        Ok(ck) => ck,
        Err(e) => {
            log("estimator", &format!("refusing to resume: {e}"));
            report.checkpoint_refused = Some(e.to_string());
            None
        }
    }
}

/// Writes the checkpoint (if `--state-file` is given): the core's saved
/// state and the tallies so far.
fn save_checkpoint<C: EstimatorCore>(
    opts: &EstimatorOptions,
    id: &RunIdentity,
    core: &C,
    ls: &mut LoopState,
) {
    let Some(path) = &opts.state_file else {
        return;
    };
    ls.counters.checkpoints_written += 1;
    let ck = Checkpoint::new(id, core.saved(), &ls.counters);
    if let Err(e) = ck.save(path) {
        ls.counters.checkpoints_written -= 1;
        ls.rejects.log("estimator", "checkpoint", &e.to_string());
    }
    ls.last_checkpoint = now_ns();
}

/// The settle metrics of `decay` and the verdict against the steady state
/// `predicted` by the fit and the plant's level before exploration, into
/// the report (a run the plant terminated: never settled).
fn record_settle(
    report: &mut EstimatorReport,
    decay: &crate::settle::Decay,
    predicted: Option<f64>,
    counters: &Counters,
) {
    let m = decay.metrics();
    report.norm_at_switch = m.norm_at_switch;
    report.exploration_rms_norm = m.exploration_rms_norm;
    report.settled_rms_norm = m.settled_rms_norm;
    report.steps_to_settle = m.steps_to_settle;
    report.pre_exploration_rms_norm = counters.pre_exploration_rms();
    if let Some(reason) = &counters.terminated {
        report.settle = Some(crate::settle::terminated(decay.after(), reason));
    } else if m.norm_at_switch.is_some() {
        let v = crate::settle::verdict(
            decay.after(),
            predicted,
            counters.pre_exploration_rms(),
            decay.after_fraction(),
        );
        log(
            "estimator",
            &format!(
                "{}: {}",
                match v.verdict.as_str() {
                    "settled" => "settled",
                    "not_yet_settled" => "not yet settled",
                    "not_settled" => "not settled",
                    _ => "settling unknown",
                },
                v.reason
            ),
        );
        report.settle = Some(v);
    }
}
