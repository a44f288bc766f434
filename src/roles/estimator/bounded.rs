//! The estimator with bounded exploration ([`crate::learn::BoundedLearner`]):
//! a pure core ([`BoundedCore`]: what to send, how an incoming state is
//! classified (a new plant session, an arrival, a pair), what a pair means
//! for the fit, the last state and the gain schedule), driven by the
//! estimator's one loop ([`super::drive`]) through [`EstimatorCore`].
//!
//! Gains go out as soon as the learner decides, tagged with the step they
//! apply from (`step + switch_delay`); pairs are fitted under the gain the
//! plant reports as applied (`StateMsg.applied_gain_id`), so the few steps
//! between a decision and its application are fitted correctly. Wire gain
//! ids are `first_id + learner id`; a new plant session moves `first_id`
//! by [`SESSION_STRIDE`], so ids never repeat within a run.

use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::checkpoint::{Checkpoint, Restorable, RunIdentity, check_last_state, wall_ns};
use super::core::{Counters, EstimatorCore, EstimatorReport, Reaction, Start};
use super::wire::{
    self, Arrival, BOUNDED_LEAD, BOUNDED_SWITCH_DELAY_NS, LEARNING_NAP, LastState, LeadDefault,
    Regime, WireGain, arrival, lead_steps, row_major, switch_delay_steps,
};
use crate::algorithm::{LearnerConfig, RestoreError};
use crate::clock::now_ns;
use crate::learn::{BoundedLearner, Decision, GainKind, Phase, Strategy};
use crate::math::scaled::ScaledVec;
use crate::outcome::Outcome;
use crate::protocol::{
    GAIN_KIND_EXPLORATION, GAIN_KIND_LEARNED, STATE_FLAG_FALLBACK_INPUT, STATE_FLAG_MISSED_INPUT,
    StateMsg,
};
use crate::report::matrix_rows;
use crate::roles::{RateLimitedLog, RoleError, log};

/// Gain ids of one plant session span this many values.
pub const SESSION_STRIDE: u64 = 1 << 20;

/// What a pair meant for the fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairUse {
    /// Fed to the learner.
    Fitted,
    /// Its input missed the deadline (the plant applied its miss policy,
    /// not `L x`): not fitted.
    MissedInput,
    /// Before the first exploration gain, under the learned gain, or a
    /// gain of another session: not fitted.
    NotLearning,
}

/// The pure core of the bounded estimator. Serializable: it is what a
/// bounded checkpoint ([`Checkpoint<BoundedCore>`]) holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BoundedCore {
    learner: BoundedLearner,
    session: u64,
    first_id: u64,
    /// Learner time: steps since the first pair under an exploration gain
    /// (lost steps included).
    t: Option<u64>,
    switch_delay: u64,
    settle_steps: u64,
    /// Step the learned (or safe) gain is scheduled for.
    pub final_scheduled: Option<u64>,
    /// Steps between a new plant session's first state and its gain.
    lead: u64,
    /// The last state processed (the first half of the next pair).
    last: Option<LastState>,
    /// The noise level is learned: the states seen so far before the
    /// first exploration pair (`None` once it is set, or when it was
    /// configured).
    #[serde(default)]
    noise_states: Option<Vec<Vec<f64>>>,
    /// Where the learner's noise level came from: `configured`,
    /// `learned`, or `default` (learning found no noise to learn from).
    #[serde(default)]
    noise_source: String,
    /// How far behind the plant this estimator is (not saved: a resumed
    /// estimator measures it again).
    #[serde(skip)]
    lag: Lag,
}

/// How late the estimator is against the plant's ticks, in the plant's
/// own clock: `offset` is the least `local clock - state timestamp` seen
/// (the clocks' difference plus the quickest delivery, so it also holds
/// across a bridge, where the plant's clock is another host's), `tick` the
/// timestamp and period of the state being decided on. A state without a
/// timestamp (an offline replay, a unit test) says nothing.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Lag {
    offset: Option<i64>,
    tick: Option<(u64, u64)>,
}

impl Lag {
    /// The state stamped `ts` by a plant ticking every `period` is being
    /// decided on at local time `now`.
    pub fn note(&mut self, ts: u64, period: u64, now: u64) {
        if ts == 0 || period == 0 {
            self.tick = None;
            return;
        }
        let d = now as i64 - ts as i64;
        self.offset = Some(self.offset.map_or(d, |o| o.min(d)));
        self.tick = Some((ts, period));
    }

    /// A new plant session: its clock may be another's.
    pub fn reset(&mut self) {
        *self = Lag::default();
    }

    /// Whole periods the plant has ticked since the state being decided
    /// on, beyond the quickest delivery, at local time `now` (a tenth of a
    /// period of margin for the gain's own way to the controller).
    pub fn periods_behind(&self, now: u64) -> u64 {
        let (Some(offset), Some((ts, period))) = (self.offset, self.tick) else {
            return 0;
        };
        let age = now as i64 - ts as i64 - offset;
        if age <= 0 {
            return 0;
        }
        (age as u64 + period / 10) / period
    }
}

impl BoundedCore {
    /// The core, and the first exploration gain to send (from step `start`).
    /// Wire ids start at `first_id` (>= 1): the live estimator takes a
    /// base above every id an earlier incarnation of it can have sent
    /// (microseconds of wall time), so a restarted estimator's gains are
    /// never mistaken for the old ones (the controller ignores ids it knows)
    /// and the old ones' pairs are never fitted under the new gains.
    pub fn new(
        mut learner: BoundedLearner,
        session: u64,
        start: u64,
        switch_delay: u64,
        settle_steps: u64,
        first_id: u64,
    ) -> (Self, WireGain) {
        // A decision lands `switch_delay` steps after the state it follows:
        // the state runs on under the current gain that long, and the
        // learner's limit check looks that far ahead.
        learner.set_lookahead(1 + switch_delay.min(u64::from(u32::MAX - 1)) as u32);
        let core = BoundedCore {
            learner,
            session,
            first_id: first_id.max(1),
            t: None,
            switch_delay,
            settle_steps,
            final_scheduled: None,
            lead: BOUNDED_LEAD.min_steps,
            last: None,
            noise_states: None,
            noise_source: "configured".into(),
            lag: Lag::default(),
        };
        let g = core.wire(core.learner.current(), start);
        (core, g)
    }

    pub fn learner(&self) -> &BoundedLearner {
        &self.learner
    }

    /// A new plant session's gain applies `lead` steps after its first state.
    pub fn set_lead(&mut self, lead: u64) {
        self.lead = lead;
    }

    /// Learn the noise level from the states before the first exploration
    /// pair ([`crate::learn::estimate_noise_floor`]) instead of the
    /// configured one.
    pub fn learn_noise(&mut self) {
        self.noise_states = Some(Vec::new());
    }

    /// Before exploration: keeps the state for the noise estimate; at the
    /// first pair under a learner's gain, sets the learner's noise level
    /// from them and logs the thresholds it implies.
    fn note_for_noise(&mut self, msg: &StateMsg, p: usize) {
        let explored = self.learner_id(msg.applied_gain_id).is_some();
        let Some(states) = self.noise_states.as_mut() else {
            return;
        };
        if !explored {
            states.push(msg.x[..p].to_vec());
            return;
        }
        let n = states.len();
        let learned = crate::learn::estimate_noise_floor(states);
        self.noise_states = None;
        self.noise_source = "default".into();
        match learned.map(|v| self.learner.set_noise_floor(v)) {
            Some(Ok(())) => {
                self.noise_source = "learned".into();
                log("estimator", &self.thresholds(&format!("learned from the {n} states before exploration")));
            }
            _ => log(
                "estimator",
                &self.thresholds(&format!(
                    "the {n} states before exploration showed no noise to learn from: the configured level is kept"
                )),
            ),
        }
    }

    /// The learner's thresholds in the plant's units, in words.
    pub fn thresholds(&self, source: &str) -> String {
        let l = &self.learner;
        let nf = l.config().noise_floor;
        let lim = l.limits();
        let limits = if lim.is_empty() {
            "no state or input limits".to_string()
        } else {
            format!(
                "state limits {:?} (episodes end before {:.0} % of one is predicted), input limits {:?} (saturated inputs are fitted clipped, as applied)",
                lim.state,
                100.0 * crate::learn::EPISODE_LIMIT_FRACTION,
                lim.input
            )
        };
        let ceiling = l.limit_dither();
        let dither = if ceiling.is_empty() {
            String::new()
        } else {
            format!(
                "; exploration dither at most {} per input ({:.0} % of each input limit), less where the fit predicts it would move the state past {:.0} % of a state limit, off where the gains' own variety already excites the input",
                fmt_values(&ceiling),
                100.0 * crate::learn::DITHER_FRACTION,
                100.0 * crate::learn::DITHER_STATE_FRACTION
            )
        };
        format!(
            "noise level {nf:.3e} per coordinate ({source}): episodes end past ||x|| = {:.3e} (peak bound {:.0e} x noise), recovered below ||x|| = {:.3e}; {limits}{dither}",
            l.strategy().peak_bound * nf,
            l.strategy().peak_bound,
            l.recovery_level()
        )
    }

    /// Wire id of learner gain 0 in this session.
    pub fn first_id(&self) -> u64 {
        self.first_id
    }

    /// Checks a core read back from a checkpoint: the learner
    /// ([`BoundedLearner::check_restored`]) and every id and step below
    /// `max_count` (far from overflow in the id and step arithmetic).
    pub fn check_restored(
        &self,
        cfg: &LearnerConfig,
        strategy: &Strategy,
        p: usize,
        r: usize,
        max_count: u64,
    ) -> Result<(), RestoreError> {
        self.learner.check_restored(cfg, strategy, p, r)?;
        let ids = [
            ("core.first_id", self.first_id),
            ("core.t", self.t.unwrap_or(0)),
            ("core.switch_delay", self.switch_delay),
            ("core.settle_steps", self.settle_steps),
            ("core.final_scheduled", self.final_scheduled.unwrap_or(0)),
            ("core.lead", self.lead),
        ];
        if let Some((name, v)) = ids.iter().find(|(_, v)| *v >= max_count) {
            return Err(RestoreError::Inconsistent(format!(
                "{name} = {v} out of range"
            )));
        }
        if self.first_id == 0 {
            return Err(RestoreError::Inconsistent(
                "core.first_id = 0 (gain ids start at 1)".into(),
            ));
        }
        check_last_state(self.last.as_ref(), p, max_count)?;
        if self.final_scheduled.is_some() != self.learner.is_done() {
            return Err(RestoreError::Inconsistent(format!(
                "a final gain {} in phase {}",
                if self.final_scheduled.is_some() {
                    "scheduled"
                } else {
                    "not scheduled"
                },
                self.learner.phase().name()
            )));
        }
        Ok(())
    }

    /// What a restarted estimator sends on resuming this core (read back
    /// from a checkpoint) for plant session `session`, whose next state
    /// follows step `step`.
    ///
    /// * Learned (or failed safe): the final gain again, under its own id
    ///   and schedule. The controller already has it (the checkpoint was
    ///   written after it was sent) and ignores the repeat; a controller
    ///   that lost it takes it. Nothing is explored again.
    /// * Exploring or recovering: the old incarnation may have sent gains
    ///   after its last checkpoint, which this core never issued; so every
    ///   gain moves to ids above `id_floor` (and above every id the core
    ///   has used), and the current gain is sent again under its new id
    ///   from `step + 1 + switch_delay`. Pairs under the old ids are not
    ///   fitted (their gain may not be the one this core knows).
    ///
    /// A different `session` (the plant restarted too) is
    /// [`Self::on_new_session`]'s case.
    pub fn resume(&mut self, session: u64, step: u64, id_floor: u64) -> WireGain {
        if session != self.session {
            let from = step + 1 + self.switch_delay;
            return self.on_new_session(session, from);
        }
        if self.learner.is_done() {
            let from = self.final_scheduled.unwrap_or(step + 1);
            return self.wire(self.learner.current(), from);
        }
        let used = self.first_id + self.learner.gains().len() as u64;
        self.first_id = id_floor.max(used + 2 * SESSION_STRIDE);
        self.wire(self.learner.current(), step + 1 + self.switch_delay)
    }

    /// The wire message of learner gain `id`, applying from `apply_from`.
    pub fn wire(&self, id: usize, apply_from: u64) -> WireGain {
        let g = &self.learner.gains()[id];
        let final_gain = matches!(g.kind, GainKind::Learned | GainKind::Safe);
        WireGain {
            id: self.first_id + id as u64,
            kind: if final_gain {
                GAIN_KIND_LEARNED
            } else {
                GAIN_KIND_EXPLORATION
            },
            episode: g
                .episode
                .map_or(u32::MAX, |e| e.min(u32::MAX as usize - 1) as u32),
            apply_from,
            session: self.session,
            settle_steps: if final_gain { self.settle_steps } else { 0 },
            l: row_major(&g.gain),
            dither_std: g.dither_std.clone(),
        }
    }

    /// The learner id of wire id `wire`, if it is one of this session's.
    pub fn learner_id(&self, wire: u64) -> Option<usize> {
        let id = wire.checked_sub(self.first_id)?;
        (id < self.learner.gains().len() as u64).then_some(id as usize)
    }

    /// Wire id of the final (learned or safe) gain, once decided.
    pub fn final_wire_id(&self) -> Option<u64> {
        self.learner
            .is_done()
            .then(|| self.first_id + self.learner.current() as u64)
    }

    /// `n` states were lost: time passed, no pair.
    pub fn on_gap(&mut self, n: u64) {
        if let Some(t) = self.t.as_mut() {
            *t += n;
        }
    }

    /// The pair `(x(step), x(step + 1))` whose input used wire gain
    /// `applied` (`missed`: it missed its deadline). Returns what the pair
    /// was used for and the gain to send, if the learner decided on one.
    pub fn on_pair(
        &mut self,
        step: u64,
        x: &[f64],
        applied: u64,
        missed: bool,
        x_next: &[f64],
    ) -> (PairUse, Option<WireGain>) {
        let Some(id) = self.learner_id(applied) else {
            return (PairUse::NotLearning, None);
        };
        if matches!(
            self.learner.gains()[id].kind,
            GainKind::Learned | GainKind::Safe
        ) {
            return (PairUse::NotLearning, None);
        }
        let t = *self.t.get_or_insert(0);
        self.t = Some(t + 1);
        if missed {
            return (PairUse::MissedInput, None);
        }
        let xa = ScaledVec::from_plain(x);
        let xb = ScaledVec::from_plain(x_next);
        // The dither the controller added to u(step) under this gain.
        let dither: Vec<f64> =
            crate::protocol::dither(&self.learner.gains()[id].dither_std, applied, step).collect();
        match self.learner.observe_dithered(t, &xa, id, &dither, &xb) {
            Decision::Keep => (PairUse::Fitted, None),
            Decision::Apply(new) => {
                // `switch_delay` steps after the state that decided it, or
                // (an estimator running late: descheduled, or a slow fit)
                // the first step the controller can still have it for, so
                // the gain applies on the schedule it carries.
                let planned = step + 1 + self.switch_delay;
                let apply = planned.max(step + 2 + self.lag.periods_behind(now_ns()));
                if apply > planned {
                    log(
                        "estimator",
                        &format!(
                            "running {} step(s) behind the plant at step {}: the gain decided there applies from step {apply}, not {planned}",
                            apply - planned,
                            step + 1
                        ),
                    );
                }
                if self.learner.is_done() {
                    self.final_scheduled = Some(apply);
                }
                (PairUse::Fitted, Some(self.wire(new, apply)))
            }
        }
    }

    /// A new plant session starts at `step`: the current gain (exploration,
    /// recovery, or the final one) under new ids, applying from `apply_from`.
    pub fn on_new_session(&mut self, session: u64, apply_from: u64) -> WireGain {
        self.session = session;
        self.first_id += SESSION_STRIDE;
        if self.learner.is_done() {
            self.final_scheduled = Some(apply_from);
        }
        self.wire(self.learner.current(), apply_from)
    }
}

/// Logs a decision and records the final one in the tallies.
fn on_decision(core: &BoundedCore, g: &WireGain, counters: &mut Counters, msg: &StateMsg) {
    let l = core.learner();
    let kind = l.gains()[l.current()].kind;
    match kind {
        GainKind::Learned => {
            let c = l.commitment();
            counters.learned_scheduled_step = Some(g.apply_from);
            counters.last_sample_ns = Some(msg.header.timestamp_ns);
            counters.last_sample_seen_ns = Some(now_ns());
            counters.learned_published_ns = Some(now_ns());
            log(
                "estimator",
                &format!(
                    "learned gain published for step {} after {} exploration episodes and {} recoveries (estimated closed-loop rho {:.3}, confidence rho_q {}){}",
                    g.apply_from,
                    l.counts().episodes,
                    l.counts().recoveries,
                    c.map_or(f64::NAN, |c| c.estimated_rho),
                    c.and_then(|c| c.confidence_rho)
                        .map_or("-".into(), |q| format!("{q:.3}")),
                    if c.is_some_and(|c| !c.confident) {
                        " (not confident: committed at the budget)"
                    } else {
                        ""
                    }
                ),
            );
        }
        GainKind::Safe => {
            counters.learned_scheduled_step = Some(g.apply_from);
            log(
                "estimator",
                &format!(
                    "no gain could be learned ({}); applying the safe gain (the last recovery gain, or zero input) from step {}",
                    l.failure().unwrap_or("fit failed"),
                    g.apply_from
                ),
            );
        }
        GainKind::Recovery => log(
            "estimator",
            &format!(
                "recovery gain {} from step {} (LQR gain of the fit of {} rows)",
                g.id,
                g.apply_from,
                l.rows()
            ),
        ),
        GainKind::Exploration => log_exploration_gain(core, g),
    }
}

/// Logs an exploration gain that carries a dither, with the dither's size
/// (the first episode's included: a run may commit after it alone).
fn log_exploration_gain(core: &BoundedCore, g: &WireGain) {
    if g.dither_std.is_empty() {
        return;
    }
    let l = core.learner();
    log(
        "estimator",
        &format!(
            "exploration gain {} from step {} (episode {}), dither {} per input",
            g.id,
            g.apply_from,
            l.gains()
                .iter()
                .filter(|x| x.kind == GainKind::Exploration)
                .count()
                .saturating_sub(1),
            fmt_values(&g.dither_std)
        ),
    );
}

/// `[1.000e-1, 0]`: values as the logs print them.
fn fmt_values(v: &[f64]) -> String {
    let parts: Vec<String> = v
        .iter()
        .map(|x| {
            if *x == 0.0 {
                "0".into()
            } else {
                format!("{x:.3e}")
            }
        })
        .collect();
    format!("[{}]", parts.join(", "))
}

impl Restorable for BoundedCore {
    const VARIANT: &'static str = "bounded";
    const DESCRIPTION: &'static str = "bounded exploration (--exploration bounded)";

    fn check_restored(&self, run: &RunIdentity, max_count: u64) -> Result<(), RestoreError> {
        let cfg = run.learner_config(self.learner.config().noise_floor);
        BoundedCore::check_restored(self, &cfg, &run.strategy, run.p, run.r, max_count)
    }
}

impl EstimatorCore for BoundedCore {
    const LEAD: LeadDefault = BOUNDED_LEAD;
    type Saved = BoundedCore;

    fn start(
        s: &Start<'_>,
        resumed: Option<Checkpoint<BoundedCore>>,
        counters: &mut Counters,
    ) -> Result<(Self, Vec<WireGain>), RoleError> {
        let (o, first) = (s.opts, s.first);
        let (p, r) = (first.header.p, first.header.r);
        let period = first.period_ns.max(1);
        let lead = lead_steps(o.lead_steps, period, Self::LEAD);
        // Wire ids above every id an earlier incarnation can have sent.
        let base = (wall_ns() / 1000).max(1);
        if let Some(ck) = resumed {
            // Continue the tallies of the run so far.
            *counters = ck.counters;
            let mut core = ck.core;
            counters.learned_scheduled_step = core.final_scheduled;
            if core
                .last
                .as_ref()
                .is_some_and(|l| l.session != first.session)
            {
                // The plant restarted too: a new session.
                counters.plant_restarts += 1;
            }
            let last_step = core.last.as_ref().map(|l| l.step);
            let g = core.resume(first.session, first.header.step, base);
            log(
                "estimator",
                &format!(
                    "resumed from checkpoint {}: {} rows fitted, phase {}, last step {}; {} from step {}",
                    o.state_file
                        .as_ref()
                        .map(|f| f.display().to_string())
                        .unwrap_or_default(),
                    core.learner().rows(),
                    core.learner().phase().name(),
                    last_step.map_or("-".into(), |s| s.to_string()),
                    if core.learner().is_done() {
                        "the final gain is sent again (nothing is explored again)"
                    } else {
                        "the current gain is sent again under a new id"
                    },
                    g.apply_from
                ),
            );
            return Ok((core, vec![g]));
        }
        let mut cfg = o.learner_config();
        if o.noise_floor.is_none() {
            // Until the states before exploration tell the noise level
            // (the first exploration gain is drawn now): the first state's.
            let x0 = crate::math::norm2(&first.x[..p as usize]) / (p as f64).sqrt();
            if x0.is_finite() && x0 > 0.0 {
                cfg.noise_floor = x0;
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
        let mut learner = BoundedLearner::new(cfg, o.strategy, &s.cost.0, &s.cost.1, &mut rng)?;
        learner
            .set_limits(s.limits.clone())
            .map_err(|e| RoleError::Invalid(format!("the limits do not fit the plant: {e}")))?;
        let switch_delay =
            switch_delay_steps(o.switch_delay_steps, period, BOUNDED_SWITCH_DELAY_NS);
        let s0 = first.header.step + lead;
        counters.schedule_start = s0;
        log(
            "estimator",
            &format!(
                "plant has p = {p}, r = {r}; {} learner, exploring from step {s0}, budget T = {} steps",
                o.strategy.label(),
                o.horizon
            ),
        );
        let (mut core, g0) = BoundedCore::new(
            learner,
            first.session,
            s0,
            switch_delay,
            o.settle_steps,
            base,
        );
        core.set_lead(lead);
        if o.noise_floor.is_none() {
            core.learn_noise();
        } else {
            log("estimator", &core.thresholds("configured"));
        }
        let first_kind = core.learner().gains()[core.learner().current()].kind;
        if first_kind == GainKind::Exploration {
            log_exploration_gain(&core, &g0);
        }
        Ok((core, vec![g0]))
    }

    fn on_state(
        &mut self,
        msg: &StateMsg,
        c: &mut Counters,
        rejects: &mut RateLimitedLog,
    ) -> Reaction {
        let s = msg.header.step;
        let p = msg.header.p as usize;
        let mut send = Vec::new();
        if msg.session != self.session {
            c.plant_restarts += 1;
            self.last = None;
            self.lag.reset();
            let g = self.on_new_session(msg.session, s + self.lead);
            log(
                "estimator",
                &format!(
                    "plant restarted (new session at step {s}): keeping {} fitted rows; its current gain applies from step {}",
                    self.learner.rows(),
                    g.apply_from
                ),
            );
            send.push(g);
        }
        self.lag
            .note(msg.header.timestamp_ns, msg.period_ns, now_ns());
        self.note_for_noise(msg, p);
        let mut pair = None;
        match arrival(self.last.as_ref().map(|l| l.step), s) {
            Arrival::First => {}
            Arrival::OutOfOrder => {
                c.out_of_order += 1;
                rejects.log("estimator", "out_of_order", &format!("state {s}: ignored"));
                return Reaction {
                    checkpoint: !send.is_empty(),
                    send,
                    ignored: true,
                    pair: None,
                    regime: Regime::Other,
                };
            }
            Arrival::Gap(n) => {
                c.lost_samples += n;
                self.on_gap(n);
                rejects.log(
                    "estimator",
                    "lost_samples",
                    &format!("{n} states before {s} never arrived (gap not fitted)"),
                );
            }
            Arrival::Next => {
                let pv = self
                    .last
                    .as_ref()
                    .map_or_else(|| msg.x[..p].to_vec(), |l| l.x.clone());
                // A missed input the plant replaced with the gain in force
                // (miss policy `gain`) is that gain's input: fitted.
                let fell_back = msg.header.flags & STATE_FLAG_FALLBACK_INPUT != 0;
                let missed = msg.header.flags & STATE_FLAG_MISSED_INPUT != 0 && !fell_back;
                if fell_back {
                    c.fallback_pairs += 1;
                }
                let applied = msg.applied_gain_id;
                let (used, decided) = self.on_pair(s - 1, &pv, applied, missed, &msg.x[..p]);
                if fell_back && used == PairUse::Fitted {
                    c.fallback_fitted += 1;
                }
                pair = Some(match used {
                    PairUse::Fitted => wire::PairUse::Fitted {
                        gain: self.learner_id(applied).unwrap_or(0),
                    },
                    PairUse::MissedInput => {
                        c.off_schedule_pairs += 1;
                        wire::PairUse::OffSchedule
                    }
                    PairUse::NotLearning => wire::PairUse::NotLearning,
                });
                if let Some(g) = decided {
                    on_decision(self, &g, c, msg);
                    send.push(g);
                }
            }
        }
        let regime = if self.final_wire_id() == Some(msg.applied_gain_id) {
            Regime::AfterSwitch
        } else if self.learner_id(msg.applied_gain_id).is_some() {
            Regime::Exploration
        } else {
            Regime::Other
        };
        self.last = Some(LastState::of(msg, p));
        Reaction {
            // After every gain sent: a restarted estimator knows it.
            checkpoint: !send.is_empty(),
            send,
            ignored: false,
            pair,
            regime,
        }
    }

    fn stop_outcome(&self) -> Outcome {
        if !self.learner.is_done() {
            log("estimator", "the plant stopped before a gain was learned");
            Outcome::Stopped
        } else if self.learner.phase() == Phase::FitFailed {
            Outcome::FitFailed
        } else {
            Outcome::Finished
        }
    }

    fn checkpoint_due(&mut self) -> bool {
        false
    }

    fn nap(&self, poll: Duration, _latest: (u64, u64), _period: u64, _silent: bool) -> Duration {
        // Short naps while learning (a decision should follow its state
        // within the switch delay), the usual poll afterwards.
        if self.learner.is_done() {
            poll
        } else {
            poll.min(LEARNING_NAP)
        }
    }

    fn saved(&self) -> BoundedCore {
        self.clone()
    }

    fn live(&self) -> super::core::LiveStatus {
        use crate::protocol::*;
        let l = &self.learner;
        let (phase, episode) = match l.phase() {
            crate::learn::Phase::Exploring { episode } => (STATUS_PHASE_EXPLORING, episode as u32),
            crate::learn::Phase::Recovering => {
                (STATUS_PHASE_RECOVERING, l.counts().episodes as u32)
            }
            crate::learn::Phase::Learned => (STATUS_PHASE_LEARNED, 0),
            crate::learn::Phase::FitFailed => (STATUS_PHASE_FIT_FAILED, 0),
        };
        let c = l.commitment();
        super::core::LiveStatus {
            phase,
            episode,
            rows: l.rows() as u64,
            confidence_rho: c.and_then(|c| c.confidence_rho).or(l.last_confidence()),
            estimated_rho: c.map(|c| c.estimated_rho),
            predicted_rms_norm: c.and_then(|c| {
                crate::settle::predicted_rms(&c.theta_hat, &c.lqr.l, l.noise_variance())
            }),
        }
    }

    fn fill_report(&self, report: &mut EstimatorReport) -> Option<f64> {
        let l = &self.learner;
        let counts = l.counts();
        report.phase = Some(l.phase().name().into());
        report.exploration_gains = l
            .gains()
            .iter()
            .filter(|g| g.kind == GainKind::Exploration)
            .map(|g| matrix_rows(&g.gain))
            .collect();
        report.sp_redraws = counts.redraws;
        report.recoveries = counts.recoveries;
        report.refits = counts.refits;
        report.extensions = counts.extensions;
        report.exploration_episodes = counts.episodes;
        report.used_rows = vec![l.rows()];
        report.dropped_rows = counts.dropped_nonfinite;
        report.saturated_rows = counts.saturated;
        report.limit_stops = counts.limit_stops;
        report.noise_floor = Some(l.config().noise_floor);
        report.noise_source = self.noise_source.clone();
        report.thresholds = Some(self.thresholds(&self.noise_source));
        if let Some(c) = l.commitment() {
            report.theta_hat = Some(matrix_rows(&c.theta_hat));
            report.learned_gain = Some(matrix_rows(&c.lqr.l));
            report.riccati_k = Some(matrix_rows(&c.lqr.k));
            report.estimated_rho = Some(c.estimated_rho);
            report.confidence_rho = c.confidence_rho;
            report.confident = Some(c.confident);
        }
        if let Some(why) = l.failure() {
            report.error = Some(why.to_string());
        }
        l.commitment()
            .and_then(|c| crate::settle::predicted_rms(&c.theta_hat, &c.lqr.l, l.noise_variance()))
    }

    fn fitted_rows(&self) -> usize {
        self.learner.rows()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::math::norm2 as norm;
    use crate::sim::SimPlant;
    use crate::system::System;

    fn core(seed: u64) -> (BoundedCore, WireGain) {
        let sys = System::paper();
        let cfg = LearnerConfig {
            method: crate::algorithm::Method::Sf,
            episodes: 4,
            sigma: 1.0,
            horizon: 50,
            noise_floor: 1.0,
        };
        // Schedule commit: k = 4 episodes, so recoveries must happen.
        let strategy = Strategy {
            commit: crate::learn::Commit::Schedule,
            ..Strategy::safe()
        };
        let l = BoundedLearner::new(
            cfg,
            strategy,
            &sys.q,
            &sys.r,
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
        .unwrap();
        BoundedCore::new(l, 7, 10, 2, 100, 1)
    }

    #[test]
    fn a_learned_noise_level_comes_from_the_states_before_exploration() {
        let (mut learning, g0) = core(3);
        learning.learn_noise();
        let mut rej = RateLimitedLog::default();
        let mut c = Counters::default();
        let state = |step: u64, applied: u64, x: [f64; 3]| {
            StateMsg::new(
                crate::protocol::Header::new(3, 3, step, 0, 0),
                1,
                applied,
                7,
                &x,
            )
        };
        // Three quiet states under no gain, then the first under g0.
        for (s, x) in [[0.02, -0.01, 0.0], [0.01, 0.02, -0.01], [-0.01, 0.0, 0.02]]
            .into_iter()
            .enumerate()
        {
            learning.on_state(&state(s as u64, 0, x), &mut c, &mut rej);
            assert_eq!(
                learning.learner().config().noise_floor,
                1.0,
                "not before exploration"
            );
        }
        learning.on_state(&state(3, g0.id, [0.03, 0.0, 0.01]), &mut c, &mut rej);
        let nf = learning.learner().config().noise_floor;
        assert!(nf > 0.005 && nf < 0.02, "learned {nf}");
        assert_eq!(learning.noise_source, "learned");
        assert!(learning.thresholds("learned").contains("noise level"));
        // Configured (no learn_noise): kept.
        let (mut fixed, g0) = core(3);
        fixed.on_state(&state(0, 0, [0.02, 0.0, 0.0]), &mut c, &mut rej);
        fixed.on_state(&state(1, g0.id, [0.02, 0.0, 0.0]), &mut c, &mut rej);
        assert_eq!(fixed.learner().config().noise_floor, 1.0);
        assert_eq!(fixed.noise_source, "configured");
    }

    /// A plant with the controller's rule (a gain applies from its step,
    /// latest scheduled first) and a switch delay, driven by the core.
    fn run(
        seed: u64,
        restart_at: Option<u64>,
    ) -> (BoundedCore, Vec<WireGain>, Vec<(u64, u64)>, f64) {
        let sys = System::paper();
        let (mut core, g0) = core(seed);
        let mut plant = SimPlant::new(&sys);
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
        let mut sent = vec![g0];
        let mut applied_log = Vec::new();
        let mut x = vec![0.0; 3];
        let mut peak: f64 = 0.0;
        for step in 0..400u64 {
            // The gain the controller applies at `step`.
            let (u, id) =
                crate::roles::estimator::wire::controller_rule(&sent, step, core.session, &x, 3);
            applied_log.push((step, id));
            let next = plant.step_input(&u, &mut rng).unwrap();
            peak = peak.max(norm(&next));
            if restart_at == Some(step) {
                let g = core.on_new_session(8, step + 1 + 5);
                sent.push(g);
            } else {
                let (_, send) = core.on_pair(step, &x, id, false, &next);
                sent.extend(send);
            }
            x = next;
            if core.final_scheduled.is_some_and(|s| step > s + 20) {
                break;
            }
        }
        (core, sent, applied_log, peak)
    }

    #[test]
    fn the_core_explores_recovers_and_commits_with_a_switch_delay() {
        for seed in 0..5 {
            let (core, sent, applied, peak) = run(seed, None);
            assert_eq!(core.learner().phase(), Phase::Learned, "seed {seed}");
            let kinds: Vec<GainKind> = core.learner().gains().iter().map(|g| g.kind).collect();
            assert!(
                kinds.contains(&GainKind::Recovery),
                "seed {seed}: {kinds:?}"
            );
            // Ids unique and increasing; exactly one final gain, sent last.
            assert!(sent.windows(2).all(|w| w[0].id < w[1].id));
            assert_eq!(
                sent.iter().filter(|g| g.kind == GAIN_KIND_LEARNED).count(),
                1
            );
            assert_eq!(sent.last().unwrap().kind, GAIN_KIND_LEARNED);
            // After the learned gain applied, no other gain ever did.
            let learned = sent.last().unwrap().id;
            let first = applied.iter().position(|(_, id)| *id == learned).unwrap();
            assert!(applied[first..].iter().all(|(_, id)| *id == learned));
            // A switch delay of 2 steps lets the state grow past the bound
            // for 2 more steps: still far from the paper's 1e10.
            assert!(peak < 1e7, "seed {seed}: peak {peak:.3e}");
        }
    }

    #[test]
    fn a_late_estimator_counts_the_plants_ticks_it_is_behind_in_the_plants_own_clock() {
        const MS: u64 = 1_000_000;
        // The plant's clock is another host's: 5 000 s ahead of ours.
        let ahead = 5_000_000 * MS;
        let mut lag = Lag::default();
        assert_eq!(lag.periods_behind(10 * MS), 0, "nothing seen yet");
        // Delivered in 40 us (the quickest), then one 200 us late.
        lag.note(ahead + 10 * MS, MS, 10 * MS + 40_000);
        lag.note(ahead + 11 * MS, MS, 11 * MS + 240_000);
        // Decided on at once: not behind.
        assert_eq!(lag.periods_behind(11 * MS + 300_000), 0);
        // A state 1.05 ms older than its quickest delivery: one tick past.
        lag.note(ahead + 12 * MS, MS, 12 * MS + 40_000);
        assert_eq!(lag.periods_behind(13 * MS + 90_000), 1);
        // Within a tenth of a period of a tick counts as past it.
        assert_eq!(lag.periods_behind(14 * MS), 2);
        assert_eq!(lag.periods_behind(15 * MS + 40_000 + 500_000), 3);
        // A state without a timestamp (replay, tests) says nothing.
        lag.note(0, MS, 20 * MS);
        assert_eq!(lag.periods_behind(30 * MS), 0);
        // Another session, another clock: the offset is measured again.
        lag.reset();
        lag.note(7 * MS, MS, 9 * MS);
        assert_eq!(lag.periods_behind(9 * MS + 500_000), 0);
    }

    #[test]
    fn a_core_running_behind_the_plant_schedules_its_gains_where_they_can_still_apply() {
        // Every state is decided on 3.5 ticks after the quickest delivery
        // (a descheduled estimator): each gain applies from the first step
        // the controller can still have it for, not `switch_delay` (2)
        // steps after its state, and the run still learns.
        const MS: u64 = 1_000_000;
        let sys = System::paper();
        let (mut core, g0) = core(4);
        let mut plant = SimPlant::new(&sys);
        let mut rng = ChaCha8Rng::seed_from_u64(104);
        let mut sent = vec![g0];
        let mut x = vec![0.0; 3];
        let now = now_ns();
        core.lag.note(now, MS, now); // the quickest delivery
        let mut decided = 0;
        for step in 0..400u64 {
            let (u, id) =
                crate::roles::estimator::wire::controller_rule(&sent, step, core.session, &x, 3);
            let next = plant.step_input(&u, &mut rng).unwrap();
            let now = now_ns();
            core.lag.note(now - 3 * MS - MS / 2, MS, now);
            let (_, send) = core.on_pair(step, &x, id, false, &next);
            if let Some(g) = &send {
                decided += 1;
                assert!(
                    g.apply_from >= step + 2 + 3,
                    "decided at pair {step}, 3 ticks behind: applies from {}",
                    g.apply_from
                );
            }
            sent.extend(send);
            x = next;
            if core.final_scheduled.is_some_and(|s| step > s + 20) {
                break;
            }
        }
        assert!(decided >= 2, "{decided} decisions");
        assert_eq!(core.learner().phase(), Phase::Learned);
    }

    #[test]
    fn a_new_session_gets_the_current_gain_under_new_ids() {
        let (core, sent, _, _) = run(1, Some(3));
        let resent: Vec<&WireGain> = sent.iter().filter(|g| g.session == 8).collect();
        assert!(!resent.is_empty());
        assert!(resent.iter().all(|g| g.id > SESSION_STRIDE));
        // The resent gain is the one current when the plant restarted.
        assert_eq!(resent[0].l, sent[0].l);
        assert_eq!(core.learner().phase(), Phase::Learned);
    }

    #[test]
    fn a_restarted_estimators_ids_are_new_and_old_ids_are_not_fitted() {
        let (old, g_old) = core(3);
        let learner = old.learner().clone();
        let (mut new, g_new) = BoundedCore::new(learner, 7, 10, 2, 100, 1_000_000);
        assert!(g_new.id > g_old.id);
        let x = [1.0, 0.0, 0.0];
        // A pair the old incarnation's gain produced: not this learner's data.
        assert_eq!(
            new.on_pair(0, &x, g_old.id, false, &x).0,
            PairUse::NotLearning
        );
        assert_eq!(new.on_pair(1, &x, g_new.id, false, &x).0, PairUse::Fitted);
    }

    #[test]
    fn pairs_that_missed_their_deadline_or_precede_exploration_are_not_fitted() {
        let (mut c, g0) = core(3);
        let x = [1.0, 0.0, 0.0];
        assert_eq!(c.on_pair(0, &x, 0, false, &x).0, PairUse::NotLearning);
        assert_eq!(c.on_pair(1, &x, g0.id, true, &x).0, PairUse::MissedInput);
        assert_eq!(c.learner().rows(), 0);
        assert_eq!(c.on_pair(2, &x, g0.id, false, &x).0, PairUse::Fitted);
        assert_eq!(c.learner().rows(), 1);
    }

    /// A core through a JSON round trip, as a checkpoint stores it.
    fn through_json(c: &BoundedCore) -> BoundedCore {
        serde_json::from_str(&serde_json::to_string(c).unwrap()).unwrap()
    }

    #[test]
    fn a_resumed_core_continues_its_exploration_under_new_ids() {
        let sys = System::paper();
        let (mut core, g0) = core(4);
        let mut plant = SimPlant::new(&sys);
        let mut rng = ChaCha8Rng::seed_from_u64(104);
        let mut x = vec![0.0; 3];
        let mut current = g0;
        let mut step = 0u64;
        // Until the second exploration gain is out: mid-exploration.
        while core.learner().gains().len() < 2 {
            let u: Vec<f64> = (0..3)
                .map(|i| (0..3).map(|j| current.l[i * 3 + j] * x[j]).sum())
                .collect();
            let next = plant.step_input(&u, &mut rng).unwrap();
            if let (_, Some(g)) = core.on_pair(step, &x, current.id, false, &next) {
                current = g;
            }
            x = next;
            step += 1;
        }
        let rows = core.learner().rows();
        let used = core.wire(core.learner().current(), 0).id;
        let mut resumed = through_json(&core);
        assert_eq!(resumed.learner().rows(), rows, "the data survives");
        let g = resumed.resume(7, step, 5);
        // The current gain again, from the next step on, under a new id
        // above every id the old incarnation used.
        assert_eq!(g.l, current.l);
        assert_eq!(g.apply_from, step + 1 + 2);
        assert!(g.id > used + SESSION_STRIDE, "{} vs {used}", g.id);
        assert_eq!(g.kind, GAIN_KIND_EXPLORATION);
        // A pair under an old id is not fitted; under the new one it is.
        assert_eq!(
            resumed.on_pair(step, &x, current.id, false, &x).0,
            PairUse::NotLearning
        );
        assert_eq!(
            resumed.on_pair(step + 1, &x, g.id, false, &x).0,
            PairUse::Fitted
        );
        assert_eq!(resumed.learner().rows(), rows + 1);
    }

    #[test]
    fn a_resumed_learned_core_sends_the_final_gain_again_and_explores_nothing() {
        let (core, sent, _, _) = run(2, None);
        assert_eq!(core.learner().phase(), Phase::Learned);
        let learned = sent.last().unwrap().clone();
        let mut resumed = through_json(&core);
        let g = resumed.resume(7, learned.apply_from + 50, 1 << 40);
        // The same message: the controller ignores the repeat.
        assert_eq!(g, learned);
        assert_eq!(resumed.final_wire_id(), Some(learned.id));
        // Nothing it sees makes it issue another gain.
        let x = [1e3, 0.0, 0.0];
        assert_eq!(
            resumed.on_pair(learned.apply_from + 50, &x, learned.id, false, &x),
            (PairUse::NotLearning, None)
        );
        // A new plant session gets the learned gain, never an exploration one.
        let g = resumed.resume(8, 3, 1 << 40);
        assert_eq!(g.kind, GAIN_KIND_LEARNED);
        assert_eq!(g.l, learned.l);
    }
}
