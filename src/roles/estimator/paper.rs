//! The pure core of the estimator on the paper's schedule
//! (`--exploration paper`): `k` episodes of `n = floor(T/k)` steps, each
//! under its own random gain, then `L(theta_hat)`. [`PaperCore`] decides
//! everything: which gains to send and when, what an incoming state means
//! (a pair to fit, one off schedule, a gap, a new plant session), when the
//! fit is due, and what a restarted plant or estimator must be sent again.
//! It does no I/O; the estimator's one loop ([`super::drive`]) drives it
//! through [`EstimatorCore`], and a checkpoint saves its [`PaperState`].
//!
//! Time: the learner's time `t = step - base` of the current plant
//! session ([`Session`]); exploration covers `t` in `[0, k n)`. Wire gain
//! ids: episode `e` of a session is `first_id + e`, its final gain
//! `first_id + k`; a new session moves `first_id` by `k + 1`, so ids
//! never repeat within a run.

use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::checkpoint::{Checkpoint, Restorable, RunIdentity, check_last_state};
use super::core::{Counters, EstimatorCore, EstimatorReport, Reaction, Start};
use super::wire::{
    Arrival, FIT_NAP, FIT_WAKE_EARLY_NS, FIT_WINDOW_NS, LastState, LeadDefault, PAPER_LEAD,
    PAPER_SWITCH_DELAY_NS, PairUse, Regime, WireGain, arrival, lead_steps, row_major,
    switch_delay_steps,
};
use crate::algorithm::{Learner, Observation, RestoreError};
use crate::clock::now_ns;
use crate::math::scaled::ScaledVec;
use crate::outcome::Outcome;
use crate::protocol::{
    GAIN_KIND_EXPLORATION, GAIN_KIND_LEARNED, STATE_FLAG_FALLBACK_INPUT, STATE_FLAG_MISSED_INPUT,
    StateMsg,
};
use crate::report::matrix_rows;
use crate::roles::{RateLimitedLog, RoleError, log};

/// The schedule of one plant session: learner time `t = step - base`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Session {
    pub id: u64,
    pub base: i64,
    /// Pairs with learner time below this were covered by an earlier
    /// session (or its lead-in) and are not fitted.
    pub t_floor: u64,
    /// Gain id of episode 0 in this session (episode e has `first_id + e`,
    /// the learned gain `first_id + k`).
    pub first_id: u64,
    /// Exploration episodes whose gain was published in this session.
    pub sent: usize,
    pub learned_sent: bool,
}

impl Session {
    pub fn t_of(&self, step: u64) -> Option<u64> {
        let t = step as i64 - self.base;
        (t >= 0).then_some(t as u64)
    }

    pub fn step_of(&self, t: u64) -> u64 {
        (self.base + t as i64).max(0) as u64
    }
}

/// What the fit produced, kept for the report and for re-sending.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitSummary {
    /// `L(theta_hat)`, r x p row-major.
    pub gain: Vec<f64>,
    pub theta_hat: Vec<Vec<f64>>,
    pub learned_gain: Vec<Vec<f64>>,
    pub riccati_k: Vec<Vec<f64>>,
    pub estimated_rho: f64,
    pub skipped_episodes: Vec<usize>,
    /// The steady-state RMS of ||x|| the fit predicts under its gain
    /// ([`crate::settle::predicted_rms`]).
    pub predicted_rms_norm: Option<f64>,
}

/// Where the learning stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Phase {
    /// Episodes are running (or the lead-in before them).
    Exploring,
    /// `L(theta_hat)` was published as the final gain.
    Learned(FitSummary),
    /// The fit failed: the safe input (zero) was published as the final
    /// gain, never the last random exploration gain.
    FitFailed { error: String },
}

impl Phase {
    pub fn name(&self) -> &'static str {
        match self {
            Phase::Exploring => "exploring",
            Phase::Learned(_) => "learned",
            Phase::FitFailed { .. } => "fit_failed",
        }
    }
}

/// Everything a restarted estimator needs to resume (see [`super::checkpoint`]).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PaperState {
    pub learner: Learner,
    pub session: Session,
    pub phase: Phase,
    pub last: Option<LastState>,
    /// Step the final gain was scheduled for, in the session it was fitted in.
    pub final_scheduled: Option<u64>,
}

/// The schedule's timing, in plant steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Timing {
    /// Steps between the first state seen (or a new session's first state)
    /// and the gain that starts there.
    pub lead: u64,
    /// Steps between the last exploration sample and the final gain's step.
    pub switch_delay: u64,
    /// Steps the plant keeps running under the final gain.
    pub settle_steps: u64,
}

/// What a pair `(x(s-1), x(s))` inside the exploration meant for the fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PaperPair {
    /// Fed to episode `episode`'s fit.
    Fitted { episode: u64 },
    /// A pair with a non-finite number: dropped.
    NonFinite,
    /// Its input was not the scheduled gain (deadline miss, late gain,
    /// no gain): not fitted.
    OffSchedule {
        episode: u64,
        expected: u64,
        applied: u64,
    },
}

/// A new plant session began with the state just seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Restart {
    /// Learner time the schedule resumes at.
    pub t_resume: u64,
    /// Step the re-sent gain applies from.
    pub apply_from: u64,
}

/// The core's decision on one incoming state.
#[derive(Debug, Clone, PartialEq)]
pub struct StateStep {
    pub restart: Option<Restart>,
    pub arrival: Arrival,
    pub pair: Option<PaperPair>,
    pub regime: Regime,
    /// Gains to publish now, in order.
    pub send: Vec<WireGain>,
    /// The last exploration sample is in: call [`PaperCore::commit`].
    pub fit_due: bool,
}

/// The pure core of the paper-schedule estimator.
#[derive(Debug, Clone)]
pub struct PaperCore {
    learner: Learner,
    n: u64,
    k: u64,
    timing: Timing,
    session: Session,
    phase: Phase,
    last: Option<LastState>,
    final_scheduled: Option<u64>,
    /// Gains (row-major) of the k episodes.
    gains: Vec<Vec<f64>>,
    /// The episode of the last checkpoint ([`EstimatorCore::checkpoint_due`]).
    checkpoint_episode: Option<u64>,
}

impl PaperCore {
    fn build(state: PaperState, timing: Timing) -> Self {
        let n = state.learner.episode_len() as u64;
        let k = state.learner.config().episodes as u64;
        let gains = state.learner.gains().iter().map(row_major).collect();
        PaperCore {
            learner: state.learner,
            n: n.max(1),
            k,
            timing,
            session: state.session,
            phase: state.phase,
            last: state.last,
            final_scheduled: state.final_scheduled,
            gains,
            checkpoint_episode: None,
        }
    }

    /// A fresh run: episode 0 starts `lead` steps after `first_step` (the
    /// first state seen, of plant session `session`). Returns the core and
    /// the gains to send now (episodes 0 and 1; each later one goes out an
    /// episode ahead).
    pub fn new(
        learner: Learner,
        first_step: u64,
        session: u64,
        timing: Timing,
    ) -> (Self, Vec<WireGain>) {
        let state = PaperState {
            learner,
            session: Session {
                id: session,
                base: (first_step + timing.lead) as i64,
                t_floor: 0,
                first_id: 1,
                sent: 0,
                learned_sent: false,
            },
            phase: Phase::Exploring,
            last: None,
            final_scheduled: None,
        };
        let mut core = Self::build(state, timing);
        let send = core.top_up();
        (core, send)
    }

    /// A restarted estimator resuming `state`; `first_step` and `session`
    /// are the first state this incarnation saw. In the same plant session
    /// the schedule is sent again (same ids: the controller ignores what it
    /// already has): the final gain at its scheduled step, or the running
    /// and later episodes' gains. A different session is handled by the
    /// first [`PaperCore::on_state`] as a plant restart.
    pub fn resume(
        state: PaperState,
        first_step: u64,
        session: u64,
        timing: Timing,
    ) -> (Self, Vec<WireGain>) {
        let mut core = Self::build(state, timing);
        let mut send = Vec::new();
        if core.session.id == session {
            if core.phase == Phase::Exploring {
                let t_now = core.session.t_of(first_step).unwrap_or(0);
                let from = ((t_now / core.n) as usize).min(core.session.sent.saturating_sub(1));
                for e in from..core.session.sent {
                    send.push(core.exploration_gain(e, core.session.step_of(e as u64 * core.n)));
                }
            } else {
                let apply = core.final_scheduled.unwrap_or(first_step + 1);
                send.extend(core.final_gain(apply));
            }
        }
        send.extend(core.top_up());
        (core, send)
    }

    /// What a checkpoint saves.
    pub fn state(&self) -> PaperState {
        PaperState {
            learner: self.learner.clone(),
            session: self.session.clone(),
            phase: self.phase.clone(),
            last: self.last.clone(),
            final_scheduled: self.final_scheduled,
        }
    }

    pub fn learner(&self) -> &Learner {
        &self.learner
    }

    pub fn phase(&self) -> &Phase {
        &self.phase
    }

    pub fn episode_len(&self) -> u64 {
        self.n
    }

    /// Steps of exploration: `k n`.
    pub fn total(&self) -> u64 {
        self.k * self.n
    }

    /// Step the final gain was scheduled for (in the session it was fitted in).
    pub fn final_scheduled(&self) -> Option<u64> {
        self.final_scheduled
    }

    /// Plant step at which this session's learner time `t` falls.
    pub fn step_of(&self, t: u64) -> u64 {
        self.session.step_of(t)
    }

    /// Step of the last exploration sample while exploring.
    pub fn exploration_end(&self) -> Option<u64> {
        (self.phase == Phase::Exploring).then(|| self.session.step_of(self.total()))
    }

    /// Episode of the last state processed (a checkpoint is due when it changes).
    pub fn last_episode(&self) -> Option<u64> {
        let last = self.last.as_ref()?;
        self.session.t_of(last.step).map(|t| t / self.n)
    }

    /// Step of the last state processed.
    pub fn last_step(&self) -> Option<u64> {
        self.last.as_ref().map(|l| l.step)
    }

    /// Rows fitted so far over all episodes.
    pub fn rows(&self) -> usize {
        self.learner
            .episode_summaries()
            .iter()
            .map(|e| e.used_rows)
            .sum()
    }

    fn exploration_gain(&self, episode: usize, apply_from: u64) -> WireGain {
        WireGain {
            id: self.session.first_id + episode as u64,
            kind: GAIN_KIND_EXPLORATION,
            episode: episode as u32,
            apply_from,
            session: self.session.id,
            settle_steps: 0,
            l: self.gains[episode].clone(),
            dither_std: Vec::new(),
        }
    }

    /// The final gain (learned, or zero after a failed fit) for this session.
    fn final_gain(&self, apply_from: u64) -> Option<WireGain> {
        let l = match &self.phase {
            Phase::Exploring => return None,
            Phase::Learned(fit) => fit.gain.clone(),
            Phase::FitFailed { .. } => vec![0.0; self.learner.p() * self.learner.r()],
        };
        Some(WireGain {
            id: self.session.first_id + self.k,
            kind: GAIN_KIND_LEARNED,
            episode: u32::MAX,
            apply_from,
            session: self.session.id,
            settle_steps: self.timing.settle_steps,
            l,
            dither_std: Vec::new(),
        })
    }

    /// Episodes 0 and 1 at once.
    fn top_up(&mut self) -> Vec<WireGain> {
        let mut send = Vec::new();
        if self.phase != Phase::Exploring {
            return send;
        }
        while self.session.sent < (self.k as usize).min(2) {
            let e = self.session.sent;
            send.push(self.exploration_gain(e, self.session.step_of(e as u64 * self.n)));
            self.session.sent += 1;
        }
        send
    }

    /// A state of a new plant session at `step`: keep every fitted row and
    /// resume the schedule where the data stopped, `lead` steps ahead. After
    /// the exploration the new plant gets the final gain only, never an
    /// exploration gain again.
    fn new_session(&mut self, session: u64, step: u64) -> (Restart, Vec<WireGain>) {
        let t_resume = self
            .last
            .as_ref()
            .and_then(|l| self.session.t_of(l.step))
            .map_or(self.session.t_floor, |t| (t + 1).max(self.session.t_floor));
        let apply_from = step + self.timing.lead;
        self.session = Session {
            id: session,
            base: apply_from as i64 - t_resume as i64,
            t_floor: t_resume,
            first_id: self.session.first_id + self.k + 1,
            sent: 0,
            learned_sent: false,
        };
        self.last = None;
        let mut send = Vec::new();
        if self.phase == Phase::Exploring && t_resume < self.total() {
            let e = (t_resume / self.n) as usize;
            send.push(self.exploration_gain(e, apply_from));
            self.session.sent = e + 1;
        } else {
            // Exploration is over (or all its data is in and the fit follows
            // at once): the final gain, `lead` steps ahead as a resumed
            // exploration gain is; the controller holds its gain until then.
            if let Some(g) = self.final_gain(apply_from) {
                send.push(g);
                self.session.learned_sent = true;
            }
            self.session.sent = self.k as usize;
        }
        (
            Restart {
                t_resume,
                apply_from,
            },
            send,
        )
    }

    /// Decides on one valid, non-final state (already checked against the
    /// plant's dimensions and the safety bound).
    pub fn decide(&mut self, msg: &StateMsg) -> StateStep {
        let s = msg.header.step;
        let p = self.learner.p();
        let mut send = Vec::new();
        let restart = (msg.session != self.session.id).then(|| {
            let (restart, gains) = self.new_session(msg.session, s);
            send.extend(gains);
            restart
        });
        let total = self.total();
        let arrival = arrival(self.last.as_ref().map(|l| l.step), s);
        let mut pair = None;
        match arrival {
            Arrival::OutOfOrder => {
                return StateStep {
                    restart,
                    arrival,
                    pair,
                    regime: Regime::Other,
                    send,
                    fit_due: false,
                };
            }
            Arrival::Next => {
                let ps = s - 1;
                if let (Some(last), Some(t)) = (
                    self.last.as_ref(),
                    self.session
                        .t_of(ps)
                        .filter(|t| *t >= self.session.t_floor && *t < total),
                ) {
                    // The pair (x(ps), x(ps + 1)): fitted only if u(ps) was the scheduled gain.
                    let episode = t / self.n;
                    let expected = self.session.first_id + episode;
                    // A missed input the plant replaced with the scheduled
                    // gain itself (miss policy `gain`) is that gain's input.
                    let fell_back = msg.header.flags & STATE_FLAG_FALLBACK_INPUT != 0;
                    pair = Some(
                        if msg.applied_gain_id != expected
                            || (msg.header.flags & STATE_FLAG_MISSED_INPUT != 0 && !fell_back)
                        {
                            PaperPair::OffSchedule {
                                episode,
                                expected,
                                applied: msg.applied_gain_id,
                            }
                        } else {
                            let xa = ScaledVec::from_plain(&last.x);
                            let xb = ScaledVec::from_plain(&msg.x[..p]);
                            match self.learner.observe(t, &xa, &xb) {
                                Observation::DroppedNonFinite => PaperPair::NonFinite,
                                _ => PaperPair::Fitted { episode },
                            }
                        },
                    );
                }
            }
            Arrival::First | Arrival::Gap(_) => {}
        }
        let exploring = self.phase == Phase::Exploring;
        let regime = if !exploring && msg.applied_gain_id == self.session.first_id + self.k {
            Regime::AfterSwitch
        } else if exploring && self.session.t_of(s).is_some_and(|t| t < total) {
            Regime::Exploration
        } else {
            Regime::Other
        };
        self.last = Some(LastState::of(msg, p));
        // The next exploration gain one episode ahead; the fit at the end.
        let mut fit_due = false;
        if let Some(t) = self.session.t_of(s) {
            while exploring
                && self.session.sent < self.k as usize
                && t + self.n >= self.session.sent as u64 * self.n
            {
                let e = self.session.sent;
                send.push(self.exploration_gain(e, self.session.step_of(e as u64 * self.n)));
                self.session.sent += 1;
            }
            fit_due = exploring && t >= total;
        }
        StateStep {
            restart,
            arrival,
            pair,
            regime,
            send,
            fit_due,
        }
    }

    /// Fits theta_hat and decides the final gain, applying from
    /// `apply_from`: `L(theta_hat)`, or zero input (the safe input: the
    /// paper's schedule has no estimate to recover with) when the fit
    /// fails, never the last random exploration gain.
    pub fn commit(&mut self, apply_from: u64) -> WireGain {
        self.phase = match self.learner.finish() {
            Ok(learned) => {
                let predicted = crate::settle::predicted_rms(
                    &learned.theta_hat,
                    learned.gain(),
                    self.learner.noise_variance(),
                );
                Phase::Learned(FitSummary {
                    gain: row_major(learned.gain()),
                    theta_hat: matrix_rows(&learned.theta_hat),
                    learned_gain: matrix_rows(learned.gain()),
                    riccati_k: matrix_rows(&learned.lqr.k),
                    estimated_rho: learned.estimated_rho,
                    skipped_episodes: learned.skipped_episodes.clone(),
                    predicted_rms_norm: predicted,
                })
            }
            Err(e) => Phase::FitFailed {
                error: e.to_string(),
            },
        };
        self.final_scheduled = Some(apply_from);
        self.session.learned_sent = true;
        self.final_gain(apply_from)
            .expect("the phase was just set to a final one")
    }
}

/// The paper schedule's timing for a plant ticking every `period` ns: the
/// configured lead and switch delay, or their defaults
/// ([`lead_steps`] of [`PAPER_LEAD`], [`PAPER_SWITCH_DELAY_NS`]).
pub fn timing(lead: u64, switch_delay: u64, settle_steps: u64, period: u64) -> Timing {
    Timing {
        lead: lead_steps(lead, period, PAPER_LEAD),
        switch_delay: switch_delay_steps(switch_delay, period, PAPER_SWITCH_DELAY_NS),
        settle_steps,
    }
}

impl Restorable for PaperState {
    const VARIANT: &'static str = "paper";
    const DESCRIPTION: &'static str = "the paper's schedule (--exploration paper)";

    fn check_restored(&self, run: &RunIdentity, max_count: u64) -> Result<(), RestoreError> {
        let invalid = |what: String| Err(RestoreError::Inconsistent(what));
        let (p, r, k) = (run.p, run.r, run.episodes);
        let cfg = run.learner_config(self.learner.config().noise_floor);
        self.learner.check_restored(&cfg, p, r)?;
        let s = &self.session;
        if s.sent > k {
            return invalid(format!("session.sent = {} exceeds k = {k}", s.sent));
        }
        // t_floor passes the exploration when a plant restarts after it.
        if s.t_floor >= max_count {
            return invalid(format!("session.t_floor = {} out of range", s.t_floor));
        }
        // (Session ids are random 64-bit numbers, only ever compared.)
        if s.first_id == 0 || s.first_id >= max_count || s.base.unsigned_abs() >= max_count {
            return invalid(format!(
                "session base {} or first gain id {} out of range",
                s.base, s.first_id
            ));
        }
        if let Phase::Learned(fit) = &self.phase {
            if fit.gain.len() != p * r {
                return invalid(format!(
                    "the learned gain has {} entries, expected {} (r x p = {r} x {p})",
                    fit.gain.len(),
                    p * r
                ));
            }
            let numbers = fit
                .gain
                .iter()
                .chain(fit.theta_hat.iter().flatten())
                .chain(fit.learned_gain.iter().flatten())
                .chain(fit.riccati_k.iter().flatten())
                .chain(std::iter::once(&fit.estimated_rho))
                .chain(fit.predicted_rms_norm.iter());
            if !numbers.into_iter().all(|v| v.is_finite()) {
                return Err(RestoreError::NonFinite("phase.Learned".into()));
            }
            if let Some(e) = fit.skipped_episodes.iter().find(|e| **e >= k) {
                return invalid(format!("skipped episode {e} out of range for k = {k}"));
            }
        }
        check_last_state(self.last.as_ref(), p, max_count)?;
        if let Some(v) = self.final_scheduled.filter(|v| *v >= max_count) {
            return invalid(format!("final_scheduled = {v} out of range"));
        }
        Ok(())
    }
}

impl EstimatorCore for PaperCore {
    const LEAD: LeadDefault = PAPER_LEAD;
    type Saved = PaperState;

    fn start(
        s: &Start<'_>,
        resumed: Option<Checkpoint<PaperState>>,
        counters: &mut Counters,
    ) -> Result<(Self, Vec<WireGain>), RoleError> {
        let (o, first) = (s.opts, s.first);
        let timing = timing(
            o.lead_steps,
            o.switch_delay_steps,
            o.settle_steps,
            first.period_ns.max(1),
        );
        let (core, send) = match resumed {
            Some(ck) => {
                *counters = ck.counters;
                let (core, send) =
                    PaperCore::resume(ck.core, first.header.step, first.session, timing);
                log(
                    "estimator",
                    &format!(
                        "resumed from checkpoint {}: {} rows fitted, last step {}; states since then are lost and not fitted across",
                        o.state_file
                            .as_ref()
                            .map(|f| f.display().to_string())
                            .unwrap_or_default(),
                        core.rows(),
                        core.last_step().unwrap_or(0)
                    ),
                );
                (core, send)
            }
            None => {
                let cfg = o.learner_config();
                let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
                let learner = Learner::new(cfg, &s.cost.0, &s.cost.1, &mut rng)?;
                counters.schedule_start = first.header.step + timing.lead;
                PaperCore::new(learner, first.header.step, first.session, timing)
            }
        };
        log(
            "estimator",
            &format!(
                "plant has p = {}, r = {}; episodes of {} steps from step {} (learned gain scheduled at step {})",
                first.header.p,
                first.header.r,
                core.episode_len(),
                counters.schedule_start,
                counters.schedule_start + core.total() + timing.switch_delay
            ),
        );
        Ok((core, send))
    }

    fn on_state(
        &mut self,
        msg: &StateMsg,
        c: &mut Counters,
        rejects: &mut RateLimitedLog,
    ) -> Reaction {
        let s = msg.header.step;
        let d = self.decide(msg);
        if let Some(rs) = d.restart {
            c.plant_restarts += 1;
            log(
                "estimator",
                &format!(
                    "plant restarted (new session at step {s}): keeping {} fitted rows, resuming the schedule at exploration step {} from plant step {}",
                    self.rows(),
                    rs.t_resume,
                    rs.apply_from
                ),
            );
        }
        let mut send = d.send;
        match d.arrival {
            Arrival::OutOfOrder => {
                c.out_of_order += 1;
                rejects.log("estimator", "out_of_order", &format!("state {s}: ignored"));
                return Reaction {
                    send,
                    ignored: true,
                    pair: None,
                    regime: Regime::Other,
                    checkpoint: false,
                };
            }
            Arrival::Gap(lost) => {
                c.lost_samples += lost;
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
            Arrival::Next if msg.header.flags & STATE_FLAG_FALLBACK_INPUT != 0 => {
                c.fallback_pairs += 1;
            }
            Arrival::First | Arrival::Next => {}
        }
        let pair = d.pair.map(|pair| match pair {
            PaperPair::OffSchedule {
                episode,
                expected,
                applied,
            } => {
                c.off_schedule_pairs += 1;
                rejects.log(
                    "estimator",
                    "off_schedule",
                    &format!(
                        "step {}: input used gain {applied} but episode {episode} scheduled gain {expected}; pair not fitted",
                        s - 1
                    ),
                );
                PairUse::OffSchedule
            }
            PaperPair::NonFinite => {
                rejects.log(
                    "estimator",
                    "non_finite",
                    &format!("step {}: non-finite pair dropped", s - 1),
                );
                PairUse::NonFinite
            }
            PaperPair::Fitted { episode } => {
                if msg.header.flags & STATE_FLAG_FALLBACK_INPUT != 0 {
                    c.fallback_fitted += 1;
                }
                PairUse::Fitted {
                    gain: episode as usize,
                }
            }
        });
        if d.fit_due {
            c.last_sample_seen_ns = Some(now_ns());
            c.last_sample_ns = Some(msg.header.timestamp_ns);
            let t0 = now_ns();
            let g = self.commit(s + self.timing.switch_delay);
            let fit_ns = now_ns() - t0;
            c.fit_ns = Some(fit_ns);
            c.learned_published_ns = Some(now_ns());
            c.learned_scheduled_step = Some(g.apply_from);
            log_commit(&self.phase, g.apply_from, fit_ns);
            send.push(g);
        }
        Reaction {
            send,
            ignored: false,
            pair,
            regime: d.regime,
            checkpoint: d.fit_due,
        }
    }

    fn stop_outcome(&self) -> Outcome {
        match &self.phase {
            Phase::Exploring => {
                log(
                    "estimator",
                    "the plant stopped before the exploration ended",
                );
                Outcome::Stopped
            }
            Phase::FitFailed { .. } => Outcome::FitFailed,
            Phase::Learned(_) => Outcome::Finished,
        }
    }

    fn checkpoint_due(&mut self) -> bool {
        let now = self.last_episode();
        let due = now != self.checkpoint_episode;
        self.checkpoint_episode = now;
        due
    }

    fn nap(&self, poll: Duration, (ts, step): (u64, u64), period: u64, silent: bool) -> Duration {
        let now = now_ns();
        match self.exploration_end() {
            Some(end) if !silent => {
                let due = ts + end.saturating_sub(step) * period;
                if due > now + FIT_WINDOW_NS {
                    poll.min(Duration::from_nanos(due - now - FIT_WAKE_EARLY_NS))
                } else {
                    FIT_NAP
                }
            }
            _ => poll,
        }
    }

    fn saved(&self) -> PaperState {
        self.state()
    }

    fn live(&self) -> super::core::LiveStatus {
        use crate::protocol::*;
        let episode = self
            .last
            .as_ref()
            .and_then(|l| self.session.t_of(l.step))
            .map_or(0, |t| (t / self.n).min(self.k.saturating_sub(1)) as u32);
        let (phase, fit) = match &self.phase {
            Phase::Exploring if self.session.sent == 0 => (STATUS_PHASE_WAITING, None),
            Phase::Exploring => (STATUS_PHASE_EXPLORING, None),
            Phase::Learned(fit) => (STATUS_PHASE_LEARNED, Some(fit)),
            Phase::FitFailed { .. } => (STATUS_PHASE_FIT_FAILED, None),
        };
        super::core::LiveStatus {
            phase,
            episode,
            rows: self.rows() as u64,
            confidence_rho: None,
            estimated_rho: fit.map(|f| f.estimated_rho),
            predicted_rms_norm: fit.and_then(|f| f.predicted_rms_norm),
        }
    }

    fn fill_report(&self, report: &mut EstimatorReport) -> Option<f64> {
        report.episode_len = self.episode_len() as usize;
        report.sp_redraws = self.learner.redraws();
        report.exploration_gains = self.learner.gains().iter().map(matrix_rows).collect();
        let summaries = self.learner.episode_summaries();
        report.used_rows = summaries.iter().map(|e| e.used_rows).collect();
        report.dropped_rows = summaries
            .iter()
            .map(|e| e.dropped_growth + e.dropped_nonfinite)
            .sum();
        report.phase = Some(self.phase.name().into());
        match &self.phase {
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
        }
    }

    fn fitted_rows(&self) -> usize {
        self.rows()
    }
}

/// Logs the final gain just decided.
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithm::{LearnerConfig, Method};
    use crate::protocol::Header;
    use crate::sim::SimPlant;
    use crate::system::System;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const TIMING: Timing = Timing {
        lead: 10,
        switch_delay: 2,
        settle_steps: 50,
    };

    fn learner(seed: u64) -> Learner {
        let sys = System::paper();
        let cfg = LearnerConfig {
            method: Method::Sf,
            episodes: 4,
            sigma: 1.0,
            horizon: 200,
            noise_floor: 1.0,
        };
        Learner::new(cfg, &sys.q, &sys.r, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap()
    }

    fn state(step: u64, session: u64, applied: u64, x: &[f64]) -> StateMsg {
        StateMsg::new(
            Header::new(3, 3, step, 0, 0),
            1_000_000,
            applied,
            session,
            x,
        )
    }

    /// A plant and a controller with the controller's rule (the latest
    /// gain whose step has come, of the plant's session), driven by the
    /// core; `restart_at`: the plant restarts (new session, steps from 0)
    /// after that step. Returns the core, every gain sent, and the
    /// (step, applied id) of every step.
    fn run(seed: u64, mut restart_at: Option<u64>) -> (PaperCore, Vec<WireGain>, Vec<(u64, u64)>) {
        let sys = System::paper();
        let (mut core, mut sent) = PaperCore::new(learner(seed), 0, 1, TIMING);
        let mut plant = SimPlant::new(&sys);
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
        let mut applied_log = Vec::new();
        let (mut x, mut applied, mut session, mut step) = (vec![0.0; 3], 0, 1, 0u64);
        for _ in 0..600 {
            let st = state(step, session, applied, &x);
            let d = core.decide(&st);
            sent.extend(d.send);
            if d.fit_due {
                sent.push(core.commit(step + TIMING.switch_delay));
            }
            let (u, id) =
                crate::roles::estimator::wire::controller_rule(&sent, step, session, &x, 3);
            applied_log.push((step, id));
            x = plant.step_input(&u, &mut rng).unwrap();
            applied = id;
            step += 1;
            if restart_at == Some(step) {
                restart_at = None;
                session = 2;
                step = 0;
                applied = 0;
                plant = SimPlant::new(&sys);
                x = vec![0.0; 3];
            }
        }
        (core, sent, applied_log)
    }

    #[test]
    fn the_schedule_explores_k_episodes_then_switches_to_the_learned_gain() {
        let (core, sent, applied) = run(1, None);
        let Phase::Learned(fit) = core.phase() else {
            panic!("phase {:?}", core.phase())
        };
        assert!(fit.estimated_rho < 1.0);
        // The noise estimate comes from the pairs near the noise level,
        // not from the rounding of the states that grew large.
        let sys = System::paper();
        let v = core.learner().noise_variance().unwrap();
        let truth = sys.noise_std * sys.noise_std;
        assert!(
            v > 0.3 * truth && v < 3.0 * truth,
            "noise variance {v}, truth {truth}"
        );
        assert!(
            fit.predicted_rms_norm
                .is_some_and(|l| l > 0.0 && l < 10.0 * sys.noise_std)
        );
        // Episodes 0..3 sent once each, each before its first step, then the learned gain.
        let kinds: Vec<(u32, u64)> = sent.iter().map(|g| (g.episode, g.apply_from)).collect();
        assert_eq!(
            kinds,
            vec![(0, 10), (1, 60), (2, 110), (3, 160), (u32::MAX, 212)],
            "{kinds:?}"
        );
        // Every pair of the 200 exploration steps went to the fit (used, or
        // dropped by the growth limit), none before or after.
        let rows: usize = core
            .learner()
            .episode_summaries()
            .iter()
            .map(|e| e.used_rows + e.dropped_growth + e.dropped_nonfinite)
            .sum();
        assert_eq!(rows, 200);
        // On schedule: each episode's gain applies from its first step.
        for (step, id) in &applied {
            let expect = match step {
                0..10 => 0,
                10..210 => 1 + (step - 10) / 50,
                210..212 => 4,
                _ => 5,
            };
            assert_eq!(*id, expect, "step {step}");
        }
    }

    #[test]
    fn a_plant_restarted_mid_exploration_resumes_where_the_data_stopped() {
        let (core, sent, _) = run(2, Some(100));
        assert!(
            matches!(core.phase(), Phase::Learned(_)),
            "{:?}",
            core.phase()
        );
        let resent: Vec<&WireGain> = sent.iter().filter(|g| g.session == 2).collect();
        // Learner time 90 (step 100 of session 1) is episode 1: resumed from
        // step 0 + lead under new ids, then episodes 2 and 3, then learned.
        assert_eq!(resent[0].episode, 1);
        assert_eq!(resent[0].apply_from, 10);
        assert!(resent.iter().all(|g| g.id > 5));
        assert_eq!(resent.last().unwrap().kind, GAIN_KIND_LEARNED);
        assert_eq!(resent.iter().filter(|g| g.episode == 0).count(), 0);
    }

    #[test]
    fn a_plant_restarted_after_the_switch_gets_the_final_gain_only() {
        let (core, sent, applied) = run(3, Some(300));
        let resent: Vec<&WireGain> = sent.iter().filter(|g| g.session == 2).collect();
        assert_eq!(resent.len(), 1, "{resent:?}");
        assert_eq!(resent[0].kind, GAIN_KIND_LEARNED);
        assert_eq!(resent[0].apply_from, TIMING.lead);
        let Phase::Learned(fit) = core.phase() else {
            panic!()
        };
        assert_eq!(resent[0].l, fit.gain);
        // After the learned gain applied, only final gains ever did.
        let first = applied.iter().position(|(_, id)| *id == 5).unwrap();
        assert!(
            applied[first..]
                .iter()
                .all(|(_, id)| *id == 5 || *id == 0 || *id == 10)
        );
    }

    #[test]
    fn off_schedule_pairs_and_gaps_are_not_fitted() {
        let (mut core, sent) = PaperCore::new(learner(4), 0, 1, TIMING);
        let g0 = sent[0].id;
        let x = [1.0, 0.5, -0.5];
        core.decide(&state(10, 1, 0, &x));
        // Input of step 10 used no gain: off schedule.
        let d = core.decide(&state(11, 1, 0, &x));
        assert_eq!(
            d.pair,
            Some(PaperPair::OffSchedule {
                episode: 0,
                expected: g0,
                applied: 0
            })
        );
        let d = core.decide(&state(12, 1, g0, &x));
        assert_eq!(d.pair, Some(PaperPair::Fitted { episode: 0 }));
        assert_eq!(d.regime, Regime::Exploration);
        // A gap: no pair across it; a repeat: ignored.
        let d = core.decide(&state(15, 1, g0, &x));
        assert_eq!((d.arrival, d.pair), (Arrival::Gap(2), None));
        let d = core.decide(&state(15, 1, g0, &x));
        assert_eq!(d.arrival, Arrival::OutOfOrder);
        // A missed input (the plant applied its miss policy): off schedule.
        let mut m = state(16, 1, g0, &x);
        m.header.flags |= STATE_FLAG_MISSED_INPUT;
        assert!(matches!(
            core.decide(&m).pair,
            Some(PaperPair::OffSchedule { .. })
        ));
        assert_eq!(core.rows(), 1);
    }

    #[test]
    fn a_failed_fit_applies_zero_input_never_an_exploration_gain() {
        // No data at all: the fit must fail.
        let (mut core, _) = PaperCore::new(learner(5), 0, 1, TIMING);
        let g = core.commit(300);
        assert!(matches!(core.phase(), Phase::FitFailed { .. }));
        assert_eq!(g.kind, GAIN_KIND_LEARNED);
        assert!(g.l.iter().all(|v| *v == 0.0));
        assert_eq!(core.final_scheduled(), Some(300));
        // A restarted plant gets the zero gain again.
        let d = core.decide(&state(0, 9, 0, &[0.0; 3]));
        assert_eq!(d.send.len(), 1);
        assert!(d.send[0].l.iter().all(|v| *v == 0.0));
        assert!(!d.fit_due);
    }

    #[test]
    fn a_resumed_core_resends_its_schedule_with_the_same_ids() {
        let (mut core, sent) = PaperCore::new(learner(6), 0, 1, TIMING);
        let x = [0.1, 0.2, 0.3];
        for s in 10..70 {
            let d = core.decide(&state(s, 1, 1 + (s >= 61) as u64, &x));
            assert!(!d.fit_due);
        }
        let st = core.state();
        let (again, resend) = PaperCore::resume(st.clone(), 80, 1, TIMING);
        // Episode 1 runs (t = 70): episodes 1 and 2 again, same ids and steps.
        let ids: Vec<u64> = resend.iter().map(|g| g.id).collect();
        assert_eq!(ids, vec![2, 3], "{resend:?}");
        assert_eq!(resend[0], sent[1]);
        assert_eq!(again.rows(), core.rows());
        // Another session: nothing now; the first state restarts it.
        let (_, resend) = PaperCore::resume(st, 0, 77, TIMING);
        assert!(resend.is_empty());
        // After the commit, a resume re-sends the final gain at its step.
        let g = core.commit(500);
        let (_, resend) = PaperCore::resume(core.state(), 90, 1, TIMING);
        assert_eq!(resend, vec![g]);
    }
}
