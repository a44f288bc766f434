//! The estimator's wire-facing vocabulary, shared by both cores and the
//! loop (a leaf: it imports nothing of the estimator): how a state arrives
//! relative to the previous one, a gain to publish, what a pair meant, and
//! the loop's timings as named constants with their reasons.

use std::time::Duration;

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use crate::clock::now_ns;
use crate::protocol::{GainMsg, Header, StateMsg};

/// Where an incoming state stands relative to the previous one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arrival {
    /// No previous state (start, or a new session).
    First,
    /// A repeat or a step back: ignored.
    OutOfOrder,
    /// `n` states never arrived: no pair across the gap.
    Gap(u64),
    /// The next step: the pair `(prev, this)` exists.
    Next,
}

/// Classifies state `step` after the previous state `prev` (same session).
pub fn arrival(prev: Option<u64>, step: u64) -> Arrival {
    match prev {
        None => Arrival::First,
        Some(p) if step <= p => Arrival::OutOfOrder,
        Some(p) if step > p + 1 => Arrival::Gap(step - p - 1),
        Some(_) => Arrival::Next,
    }
}

/// The last state a core processed (the first half of the next pair).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LastState {
    pub step: u64,
    pub session: u64,
    pub applied_gain_id: u64,
    pub flags: u32,
    pub x: Vec<f64>,
}

impl LastState {
    /// Of a valid state of `p` states.
    pub fn of(msg: &StateMsg, p: usize) -> Self {
        LastState {
            step: msg.header.step,
            session: msg.session,
            applied_gain_id: msg.applied_gain_id,
            flags: msg.header.flags,
            x: msg.x[..p].to_vec(),
        }
    }
}

/// What a pair `(x(s-1), x(s))` meant for the fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairUse {
    /// Fed to the fit, under learner gain `gain` (the paper's episode).
    Fitted { gain: usize },
    /// Its input was not the gain the learner scheduled (a deadline miss:
    /// the plant applied its miss policy; a late gain; no gain): not fitted.
    OffSchedule,
    /// A pair with a non-finite number: dropped.
    NonFinite,
    /// Before the first exploration gain, under the final gain, or a gain
    /// of another session: not the learner's business.
    NotLearning,
}

/// Which part of the run a state belongs to, for the settle metrics and
/// the peak.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Regime {
    /// Produced under an exploration (or recovery) gain.
    Exploration,
    /// Produced under this session's final gain.
    AfterSwitch,
    /// Lead-in, the steps before a switch lands, other sessions' gains.
    Other,
}

/// A gain to publish.
#[derive(Debug, Clone, PartialEq)]
pub struct WireGain {
    pub id: u64,
    pub kind: u32,
    pub episode: u32,
    pub apply_from: u64,
    pub session: u64,
    pub settle_steps: u64,
    /// r x p, row-major.
    pub l: Vec<f64>,
    /// Per input: the exploration dither's standard deviation (empty:
    /// none; [`crate::protocol::dither_normal`]).
    pub dither_std: Vec<f64>,
}

impl WireGain {
    pub fn msg(&self, p: usize, r: usize) -> GainMsg {
        let mut m = GainMsg::new(
            Header::new(p, r, self.apply_from, now_ns(), 0),
            self.id,
            self.kind,
            self.episode,
            self.settle_steps,
            self.session,
            &self.l,
        );
        let n = self.dither_std.len().min(r);
        m.dither_std[..n].copy_from_slice(&self.dither_std[..n]);
        m
    }
}

/// A gain matrix as the wire carries it: row-major.
pub fn row_major(m: &DMatrix<f64>) -> Vec<f64> {
    m.transpose().as_slice().to_vec()
}

/// A default lead: exploration starts `ns` (in plant time) after the
/// first state seen, at least `min_steps` steps, so the controller and the
/// plant have the first gain before it applies (publishing it takes
/// microseconds; the rest is room for a loaded machine).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LeadDefault {
    pub ns: u64,
    pub min_steps: u64,
}

/// The bounded learner's: short, since the plant gets zero input
/// meanwhile and an unstable one drifts away; at least 2 steps, since the
/// states before exploration are the plant's own level, which the noise
/// estimate and the verdict's reference need more than one of.
pub const BOUNDED_LEAD: LeadDefault = LeadDefault {
    ns: 10_000_000,
    min_steps: 2,
};

/// The paper's schedule keeps its longer lead: its exploration grows the
/// state by up to 1e12 an episode whatever the lead, so the lead is only
/// room for the gain to arrive (a resumed schedule's among them), and its
/// runs stay as they were measured.
pub const PAPER_LEAD: LeadDefault = LeadDefault {
    ns: 20_000_000,
    min_steps: 10,
};

/// The lead in steps: `configured`, or (0) `default.ns` worth of steps of
/// a plant ticking every `period_ns`, at least `default.min_steps`.
pub fn lead_steps(configured: u64, period_ns: u64, default: LeadDefault) -> u64 {
    if configured > 0 {
        configured
    } else {
        (default.ns / period_ns.max(1)).max(default.min_steps)
    }
}

/// The paper's schedule: the learned gain applies this long after the last
/// exploration sample, room for the fit (tens of microseconds) and the
/// controller to take the gain on a loaded machine.
pub const PAPER_SWITCH_DELAY_NS: u64 = 2_000_000;
/// Bounded exploration: a decision applies this long after the state it
/// follows; every step past the peak bound grows the state, so as soon as
/// the controller can have it.
pub const BOUNDED_SWITCH_DELAY_NS: u64 = 1_000_000;

/// The switch delay in steps: `configured`, or (0) `default_ns` worth of
/// steps, at least 1.
pub fn switch_delay_steps(configured: u64, period_ns: u64, default_ns: u64) -> u64 {
    if configured > 0 {
        configured
    } else {
        default_ns.div_ceil(period_ns.max(1)).max(1)
    }
}

/// Between polls for the plant's first state.
pub const FIRST_STATE_POLL: Duration = Duration::from_millis(2);
/// The bounded learner's nap while it learns: a decision should follow its
/// state within the switch delay ([`BOUNDED_SWITCH_DELAY_NS`]).
pub const LEARNING_NAP: Duration = Duration::from_micros(200);
/// The paper's schedule naps this short once its last exploration sample
/// is due within [`FIT_WINDOW_NS`], so the learned gain follows it quickly
/// ...
pub const FIT_NAP: Duration = Duration::from_micros(20);
/// ... and before that sleeps at most until this long before it is due.
pub const FIT_WINDOW_NS: u64 = 3_000_000;
/// The wake-up before the last exploration sample is due.
pub const FIT_WAKE_EARLY_NS: u64 = 2_000_000;

/// The controller's rule, for the cores' unit tests: the latest gain of
/// plant session `session` whose step has come, applied to `x`; the input
/// and the gain's id (zeros and 0 without one).
#[cfg(test)]
pub(crate) fn controller_rule(
    sent: &[WireGain],
    step: u64,
    session: u64,
    x: &[f64],
    r: usize,
) -> (Vec<f64>, u64) {
    let p = x.len();
    let g = sent
        .iter()
        .filter(|g| g.apply_from <= step && g.session == session)
        .max_by_key(|g| (g.apply_from, g.id));
    match g {
        Some(g) => (
            (0..r)
                .map(|i| (0..p).map(|j| g.l[i * p + j] * x[j]).sum())
                .collect(),
            g.id,
        ),
        None => (vec![0.0; r], 0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrivals_are_classified_by_step() {
        assert_eq!(arrival(None, 5), Arrival::First);
        assert_eq!(arrival(Some(5), 6), Arrival::Next);
        assert_eq!(arrival(Some(5), 5), Arrival::OutOfOrder);
        assert_eq!(arrival(Some(5), 3), Arrival::OutOfOrder);
        assert_eq!(arrival(Some(5), 9), Arrival::Gap(3));
    }

    #[test]
    fn leads_and_delays_default_to_their_times_in_steps() {
        assert_eq!(lead_steps(0, 1_000_000, BOUNDED_LEAD), 10);
        assert_eq!(lead_steps(0, 10_000_000, BOUNDED_LEAD), 2);
        assert_eq!(lead_steps(7, 1_000_000, BOUNDED_LEAD), 7);
        assert_eq!(lead_steps(0, 1_000_000, PAPER_LEAD), 20);
        assert_eq!(lead_steps(0, 5_000_000, PAPER_LEAD), 10);
        assert_eq!(lead_steps(7, 1_000_000, PAPER_LEAD), 7);
        assert_eq!(switch_delay_steps(0, 1_000_000, PAPER_SWITCH_DELAY_NS), 2);
        assert_eq!(switch_delay_steps(0, 2_500_000, PAPER_SWITCH_DELAY_NS), 1);
        assert_eq!(switch_delay_steps(0, 400_000, BOUNDED_SWITCH_DELAY_NS), 3);
        assert_eq!(switch_delay_steps(5, 1_000_000, BOUNDED_SWITCH_DELAY_NS), 5);
    }
}
