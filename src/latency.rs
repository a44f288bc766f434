//! Per-step latency accounting that counts every step (no coordinated
//! omission).
//!
//! Every published state that expects an answer gets exactly one latency
//! value, whatever happened to its input:
//!
//! - **on time**: the input arrived before the step's deadline; its latency
//!   is arrival minus publication;
//! - **late**: the input arrived after the deadline (the plant had already
//!   applied its miss policy); it still gets its true arrival time, matched
//!   to its step when it finally comes in;
//! - **censored**: the input never arrived (the controller skipped the state
//!   or was gone); the step is recorded at its deadline, a lower bound of
//!   its true latency, and counted apart.
//!
//! So `all.count = on_time + late + censored` = the published states that
//! expected an answer. A missed step waits in a short queue for its late
//! input; it is censored when an input for a later step arrives (inputs of
//! one controller arrive in step order, so the missed one will not come),
//! when [`MAX_PENDING`] newer steps missed too, or when the run ends.
//!
//! Pure bookkeeping: no clock, no I/O. The plant feeds it; the report and
//! the telemetry to the service read it.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::report::{LatencyHistogram, LatencySummary};

/// Missed steps that wait for a late input at most.
pub const MAX_PENDING: usize = 64;

/// How one step's latency was determined.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepStatus {
    /// The input arrived before the deadline.
    OnTime,
    /// The input arrived after the deadline; the latency is its true arrival.
    Late,
    /// No input arrived; the latency is the deadline (a lower bound).
    Censored,
}

impl StepStatus {
    /// The wire code (`TelemetryMsg::status`, docs/PROTOCOL.md).
    pub fn code(self) -> u32 {
        match self {
            StepStatus::OnTime => 0,
            StepStatus::Late => 1,
            StepStatus::Censored => 2,
        }
    }

    /// The status of a wire code, if it is one.
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            0 => Some(StepStatus::OnTime),
            1 => Some(StepStatus::Late),
            2 => Some(StepStatus::Censored),
            _ => None,
        }
    }
}

/// One step whose latency became known.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resolved {
    pub step: u64,
    pub latency_ns: u64,
    pub status: StepStatus,
}

/// A missed step waiting for its late input.
#[derive(Debug, Clone, Copy)]
struct Pending {
    step: u64,
    published_ns: u64,
    /// Deadline minus publication: the censored value.
    budget_ns: u64,
}

/// The latency of every step, with the counts of each kind.
#[derive(Default)]
pub struct StepLatencies {
    all: LatencyHistogram,
    late_hist: LatencyHistogram,
    counts: StepCounts,
    pending: VecDeque<Pending>,
}

/// How many steps were on time, late and censored.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepCounts {
    pub on_time: u64,
    pub late: u64,
    pub censored: u64,
}

impl StepCounts {
    /// Every step counted.
    pub fn total(&self) -> u64 {
        self.on_time + self.late + self.censored
    }

    /// Counts one step of `status`.
    pub fn count(&mut self, status: StepStatus) {
        match status {
            StepStatus::OnTime => self.on_time += 1,
            StepStatus::Late => self.late += 1,
            StepStatus::Censored => self.censored += 1,
        }
    }
}

/// What a report shows of [`StepLatencies`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StepLatencyReport {
    /// Every step: on time, late (true arrival) and censored (at the deadline).
    pub all: LatencySummary,
    /// The late steps alone.
    pub late_latency: LatencySummary,
    #[serde(flatten)]
    pub counts: StepCounts,
}

impl StepLatencies {
    pub fn new() -> Self {
        Self::default()
    }

    /// Step `step`'s input arrived in time. Missed steps before it are
    /// censored (their inputs will not come); returned with this step.
    pub fn on_time(&mut self, step: u64, latency_ns: u64, out: &mut Vec<Resolved>) {
        self.censor_before(step, out);
        self.resolve(step, latency_ns, StepStatus::OnTime, out);
    }

    /// Step `step` reached its deadline without its input.
    pub fn missed(
        &mut self,
        step: u64,
        published_ns: u64,
        deadline_ns: u64,
        out: &mut Vec<Resolved>,
    ) {
        if self.pending.len() == MAX_PENDING {
            if let Some(old) = self.pending.pop_front() {
                self.resolve(old.step, old.budget_ns, StepStatus::Censored, out);
            }
        }
        self.pending.push_back(Pending {
            step,
            published_ns,
            budget_ns: deadline_ns.saturating_sub(published_ns),
        });
    }

    /// An input for the past step `step` arrived at `arrival_ns`: if that
    /// step is waiting, it is resolved as late (and earlier waiting steps
    /// are censored). `false` if no missed step matches (a duplicate or an
    /// input for a step already resolved).
    pub fn late_input(&mut self, step: u64, arrival_ns: u64, out: &mut Vec<Resolved>) -> bool {
        if !self.pending.iter().any(|p| p.step == step) {
            return false;
        }
        // Waiting steps are in step order: after the earlier ones are
        // censored, this one is at the front.
        self.censor_before(step, out);
        let Some(p) = self.pending.pop_front() else {
            return false;
        };
        let latency = arrival_ns.saturating_sub(p.published_ns).max(p.budget_ns);
        self.resolve(step, latency, StepStatus::Late, out);
        true
    }

    /// The run ended: every waiting step is censored.
    pub fn finish(&mut self, out: &mut Vec<Resolved>) {
        while let Some(p) = self.pending.pop_front() {
            self.resolve(p.step, p.budget_ns, StepStatus::Censored, out);
        }
    }

    /// Steps still waiting for a late input.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    pub fn counts(&self) -> StepCounts {
        self.counts
    }

    pub fn report(&self) -> StepLatencyReport {
        StepLatencyReport {
            all: self.all.summary(),
            late_latency: self.late_hist.summary(),
            counts: self.counts,
        }
    }

    /// The CDF of every step (for the live run's picture).
    pub fn cdf(&self) -> Vec<(u64, f64)> {
        self.all.cdf()
    }

    fn censor_before(&mut self, step: u64, out: &mut Vec<Resolved>) {
        while let Some(p) = self.pending.front().copied().filter(|p| p.step < step) {
            self.pending.pop_front();
            self.resolve(p.step, p.budget_ns, StepStatus::Censored, out);
        }
    }

    fn resolve(&mut self, step: u64, latency_ns: u64, status: StepStatus, out: &mut Vec<Resolved>) {
        self.all.record(latency_ns);
        if status == StepStatus::Late {
            self.late_hist.record(latency_ns);
        }
        self.counts.count(status);
        out.push(Resolved {
            step,
            latency_ns,
            status,
        });
    }
}

/// The service side's view of a plant's telemetry: the same figures,
/// rebuilt from the resolved steps the plant publishes.
#[derive(Default)]
pub struct TelemetryStats {
    all: LatencyHistogram,
    late_hist: LatencyHistogram,
    counts: StepCounts,
    /// Resolved steps received (one per telemetry sample).
    pub samples: u64,
    /// Telemetry samples lost (a gap in the plant's running total).
    pub lost: u64,
    /// The plant's own running total of skipped ticks (overrun policy).
    pub skipped_ticks: u64,
    last_total: Option<(u64, u64)>,
}

impl TelemetryStats {
    /// Adds one resolved step of session `session`; `plant_total` is the
    /// plant's running count of resolved steps including this one.
    pub fn absorb(
        &mut self,
        session: u64,
        latency_ns: u64,
        status: StepStatus,
        plant_total: u64,
        skipped_ticks: u64,
    ) {
        match self.last_total {
            Some((s, t)) if s == session && plant_total > t + 1 => self.lost += plant_total - t - 1,
            Some((s, _)) if s == session => {}
            _ if plant_total > 1 => self.lost += plant_total - 1,
            _ => {}
        }
        self.last_total = Some((session, plant_total));
        self.samples += 1;
        self.skipped_ticks = skipped_ticks;
        self.all.record(latency_ns);
        if status == StepStatus::Late {
            self.late_hist.record(latency_ns);
        }
        self.counts.count(status);
    }

    pub fn report(&self) -> StepLatencyReport {
        StepLatencyReport {
            all: self.all.summary(),
            late_latency: self.late_hist.summary(),
            counts: self.counts,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_step_is_counted_once_whatever_happened_to_its_input() {
        let mut acc = StepLatencies::new();
        let mut out = Vec::new();
        // Step 0 on time; 1 missed, its input arrives late; 2 missed and
        // never answered (3's input arrives: 2 is censored); 4 missed at
        // the end of the run.
        acc.on_time(0, 10_000, &mut out);
        acc.missed(1, 1_000_000, 1_900_000, &mut out);
        assert!(acc.late_input(1, 2_500_000, &mut out));
        acc.missed(2, 2_000_000, 2_900_000, &mut out);
        acc.on_time(3, 20_000, &mut out);
        acc.missed(4, 4_000_000, 4_900_000, &mut out);
        assert_eq!(acc.pending(), 1);
        acc.finish(&mut out);
        let c = acc.counts();
        assert_eq!((c.on_time, c.late, c.censored), (2, 1, 2));
        assert_eq!(c.total(), 5);
        let steps: Vec<u64> = out.iter().map(|r| r.step).collect();
        assert_eq!(steps, vec![0, 1, 2, 3, 4]);
        // The late step has its true latency, the censored ones their
        // deadline budget.
        assert_eq!(out[1].latency_ns, 1_500_000);
        assert_eq!(out[1].status, StepStatus::Late);
        assert_eq!(out[2].latency_ns, 900_000);
        assert_eq!(out[2].status, StepStatus::Censored);
        let rep = acc.report();
        assert_eq!(rep.all.count, 5);
        // The report survives its JSON form (the launcher reads it back).
        let back: StepLatencyReport =
            serde_json::from_str(&serde_json::to_string(&rep).unwrap()).unwrap();
        assert_eq!(back, rep);
        assert_eq!(rep.late_latency.count, 1);
        // The worst step is in the distribution, not dropped.
        assert!(rep.all.max >= 1_500_000);
    }

    #[test]
    fn an_input_for_a_resolved_step_matches_nothing() {
        let mut acc = StepLatencies::new();
        let mut out = Vec::new();
        acc.on_time(0, 5, &mut out);
        assert!(!acc.late_input(0, 100, &mut out));
        acc.missed(1, 0, 10, &mut out);
        assert!(acc.late_input(1, 50, &mut out));
        assert!(!acc.late_input(1, 60, &mut out));
        assert_eq!(acc.counts().total(), 2);
    }

    #[test]
    fn a_late_input_censors_the_missed_steps_before_it() {
        let mut acc = StepLatencies::new();
        let mut out = Vec::new();
        for s in 0..3 {
            acc.missed(s, s * 1000, s * 1000 + 900, &mut out);
        }
        assert!(acc.late_input(2, 5_000, &mut out));
        let c = acc.counts();
        assert_eq!((c.on_time, c.late, c.censored), (0, 1, 2));
    }

    #[test]
    fn the_waiting_queue_is_bounded() {
        let mut acc = StepLatencies::new();
        let mut out = Vec::new();
        for s in 0..(MAX_PENDING as u64 + 10) {
            acc.missed(s, 0, 1, &mut out);
        }
        assert_eq!(acc.pending(), MAX_PENDING);
        assert_eq!(acc.counts().censored, 10);
    }

    #[test]
    fn telemetry_stats_rebuild_the_plants_figures_and_count_gaps() {
        let mut t = TelemetryStats::default();
        t.absorb(7, 1000, StepStatus::OnTime, 1, 0);
        t.absorb(7, 2000, StepStatus::Late, 2, 0);
        // Two resolved steps lost in between.
        t.absorb(7, 3000, StepStatus::Censored, 5, 1);
        assert_eq!(t.lost, 2);
        assert_eq!(t.samples, 3);
        assert_eq!(t.skipped_ticks, 1);
        // A new session starts its totals over.
        t.absorb(8, 1000, StepStatus::OnTime, 1, 0);
        assert_eq!(t.lost, 2);
        let r = t.report();
        assert_eq!(
            (r.counts.on_time, r.counts.late, r.counts.censored),
            (2, 1, 1)
        );
        assert_eq!(r.all.count, 4);
    }
}
