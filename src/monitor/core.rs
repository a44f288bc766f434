//! The monitor's pure core: joins what it sees of each step (the state,
//! the input, the plant's telemetry) into one row, and turns the rows of
//! each flush into the PlotJuggler datagrams and the page's summary. No
//! I/O: [`super::run_monitor`] feeds it and sends what it returns.

use std::collections::{BTreeMap, HashMap};

use serde::Serialize;
use serde_json::{Map, Value};

use crate::protocol::{
    GAIN_KIND_LEARNED, GainMsg, InputMsg, STATE_FLAG_STOP, StateMsg, StatusMsg, TELEMETRY_ON_TIME,
    TelemetryMsg, status_phase_name, status_verdict_name,
};

/// A datagram stays below this many bytes (a UDP datagram holds 65 507;
/// PlotJuggler's server reads up to 64 KiB).
pub const MAX_DATAGRAM: usize = 60_000;

/// The page's ||x|| series keeps at most this many points per flush (the
/// largest norm of each bucket: a spike is never decimated away).
pub const PAGE_POINTS_PER_FLUSH: usize = 50;

/// A row waits at most this many flushes for its telemetry (a version 1
/// plant sends none), then goes out without it.
const ROW_PATIENCE: u32 = 2;

/// Gain kinds remembered (ids), the oldest forgotten first.
const GAINS_KEPT: usize = 4096;

/// One step as the monitor saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub step: u64,
    /// The state's timestamp, seconds of the loop's own clock
    /// (CLOCK_MONOTONIC of the plant's host).
    pub t: f64,
    pub x: Vec<f64>,
    pub norm: f64,
    /// The controller's input for this step, if the monitor saw it.
    pub u: Option<Vec<f64>>,
    /// The step's latency from the plant's telemetry, microseconds.
    pub latency_us: Option<f64>,
    /// `true`: the input missed its deadline (late or censored).
    pub missed: Option<bool>,
    /// The gain the plant's previous input came from (the state's
    /// `applied_gain_id`).
    pub gain_id: u64,
    waited: u32,
}

/// What the monitor counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    pub states: u64,
    pub inputs: u64,
    pub telemetry: u64,
    pub gains: u64,
    pub statuses: u64,
    /// Steps the monitor never saw (gaps in the state steps: its own
    /// buffer overflowed, or it attached late within a session).
    pub states_missed_by_monitor: u64,
    /// Deadline misses the telemetry reported (late or censored).
    pub deadline_misses: u64,
    /// Steps with telemetry (the denominator of the misses).
    pub resolved_steps: u64,
    pub rows_sent: u64,
    /// The first step the monitor saw a state of (it attaches to the
    /// states once the loop runs: the steps before are not in its feed).
    pub first_state_step: Option<u64>,
    /// The first step the monitor saw an input of.
    pub first_input_step: Option<u64>,
}

/// The monitor's view of one loop.
#[derive(Debug, Default)]
pub struct MonitorCore {
    session: Option<u64>,
    rows: BTreeMap<u64, Row>,
    last_step: Option<u64>,
    gain_kinds: HashMap<u64, u32>,
    gain_order: std::collections::VecDeque<u64>,
    status: Option<StatusMsg>,
    /// Time of the first state under a learned gain.
    switch_t: Option<f64>,
    /// Time of the first state seen (the page's zero).
    t0: Option<f64>,
    /// The plant's STOP state was seen.
    pub stopped: bool,
    pub counts: Counts,
}

impl MonitorCore {
    pub fn new() -> Self {
        Self::default()
    }

    /// A state of the plant (validated by the caller).
    pub fn on_state(&mut self, m: &StateMsg) {
        if self.session != Some(m.session) {
            // A new plant session counts its steps from 0 again.
            self.session = Some(m.session);
            self.last_step = None;
            self.rows.clear();
            self.switch_t = None;
            self.stopped = false;
        }
        if m.header.flags & STATE_FLAG_STOP != 0 {
            self.stopped = true;
            return;
        }
        self.counts.states += 1;
        let s = m.header.step;
        self.counts.first_state_step.get_or_insert(s);
        if let Some(last) = self.last_step {
            if s > last + 1 {
                self.counts.states_missed_by_monitor += s - last - 1;
            }
        }
        self.last_step = Some(self.last_step.map_or(s, |l| l.max(s)));
        let t = m.header.timestamp_ns as f64 * 1e-9;
        self.t0.get_or_insert(t);
        if self.switch_t.is_none()
            && self.gain_kinds.get(&m.applied_gain_id) == Some(&GAIN_KIND_LEARNED)
        {
            self.switch_t = Some(t);
        }
        let norm = crate::math::norm2(&m.x);
        self.rows.insert(
            s,
            Row {
                step: s,
                t,
                x: m.x.clone(),
                norm,
                u: None,
                latency_us: None,
                missed: None,
                gain_id: m.applied_gain_id,
                waited: 0,
            },
        );
    }

    /// An input of the controller.
    pub fn on_input(&mut self, m: &InputMsg) {
        self.counts.inputs += 1;
        self.counts.first_input_step.get_or_insert(m.header.step);
        if let Some(row) = self.rows.get_mut(&m.header.step) {
            row.u = Some(m.u.clone());
        }
    }

    /// The plant's telemetry of one step.
    pub fn on_telemetry(&mut self, t: &TelemetryMsg) {
        if self.session.is_some_and(|s| s != t.session) {
            return;
        }
        self.counts.telemetry += 1;
        self.counts.resolved_steps += 1;
        let missed = t.status != TELEMETRY_ON_TIME;
        if missed {
            self.counts.deadline_misses += 1;
        }
        if let Some(row) = self.rows.get_mut(&t.header.step) {
            row.latency_us = Some(t.latency_ns as f64 * 1e-3);
            row.missed = Some(missed);
        }
    }

    /// A gain of the estimator (its kind names the states it applies to).
    pub fn on_gain(&mut self, g: &GainMsg) {
        self.counts.gains += 1;
        if self.gain_kinds.insert(g.gain_id, g.kind).is_none() {
            self.gain_order.push_back(g.gain_id);
            if self.gain_order.len() > GAINS_KEPT {
                if let Some(old) = self.gain_order.pop_front() {
                    self.gain_kinds.remove(&old);
                }
            }
        }
    }

    /// The estimator's status.
    pub fn on_status(&mut self, s: &StatusMsg) {
        self.counts.statuses += 1;
        self.status = Some(*s);
    }

    pub fn status(&self) -> Option<&StatusMsg> {
        self.status.as_ref()
    }

    /// The run has ended: the plant stopped and the estimator said so.
    pub fn ended(&self) -> bool {
        self.stopped && self.status.is_some_and(|s| s.ended == 1)
    }

    /// The rows ready now, in step order: a row is ready with its
    /// telemetry, or once it waited [`ROW_PATIENCE`] flushes without it
    /// (`all`: every row). Rows go out in step order across flushes too: a
    /// ready row waits behind an earlier one still waiting for its
    /// telemetry (a late step's telemetry can come after the next step's),
    /// so a feed never goes back in time.
    pub fn flush(&mut self, all: bool) -> Vec<Row> {
        let mut out = Vec::new();
        let mut keep = BTreeMap::new();
        let mut blocked = false;
        for (s, mut row) in std::mem::take(&mut self.rows) {
            let ready = all || row.latency_us.is_some() || row.waited >= ROW_PATIENCE;
            if ready && !blocked {
                out.push(row);
            } else {
                if !ready {
                    row.waited += 1;
                }
                blocked = true;
                keep.insert(s, row);
            }
        }
        self.rows = keep;
        self.counts.rows_sent += out.len() as u64;
        out
    }

    /// One row as PlotJuggler's JSON: flat numeric fields, `t` the
    /// loop's time in seconds (PlotJuggler: "use field as timestamp").
    pub fn row_json(&self, row: &Row) -> Value {
        let mut o = Map::new();
        o.insert("t".into(), row.t.into());
        o.insert("step".into(), row.step.into());
        for (i, v) in row.x.iter().enumerate() {
            o.insert(format!("x{i}"), finite(*v));
        }
        if let Some(u) = &row.u {
            for (i, v) in u.iter().enumerate() {
                o.insert(format!("u{i}"), finite(*v));
            }
        }
        o.insert("norm".into(), finite(row.norm));
        if let Some(l) = row.latency_us {
            o.insert("latency_us".into(), l.into());
        }
        if let Some(m) = row.missed {
            o.insert("missed".into(), u8::from(m).into());
        }
        o.insert("misses".into(), self.counts.deadline_misses.into());
        o.insert("gain_id".into(), row.gain_id.into());
        if let Some(k) = self.gain_kinds.get(&row.gain_id) {
            o.insert("gain_kind".into(), (*k).into());
        }
        if let Some(s) = &self.status {
            o.insert("phase".into(), s.phase.into());
            o.insert("episode".into(), s.episode.into());
            for (k, v) in [
                ("confidence_rho", s.confidence_rho),
                ("estimated_rho", s.estimated_rho),
            ] {
                if v.is_finite() {
                    o.insert(k.into(), v.into());
                }
            }
        }
        Value::Object(o)
    }

    /// The rows as JSON arrays of at most [`MAX_DATAGRAM`] bytes each.
    pub fn datagrams(&self, rows: &[Row]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut cur: Vec<u8> = Vec::new();
        for row in rows {
            let text = self.row_json(row).to_string();
            if !cur.is_empty() && cur.len() + text.len() + 2 > MAX_DATAGRAM {
                cur.push(b']');
                out.push(std::mem::take(&mut cur));
            }
            cur.push(if cur.is_empty() { b'[' } else { b',' });
            cur.extend_from_slice(text.as_bytes());
        }
        if !cur.is_empty() {
            cur.push(b']');
            out.push(cur);
        }
        out
    }

    /// The page's update for the rows of one flush.
    pub fn page_update(&self, rows: &[Row]) -> PageUpdate {
        let t0 = self.t0.unwrap_or(0.0);
        let bucket = rows.len().div_ceil(PAGE_POINTS_PER_FLUSH).max(1);
        let (mut t, mut norm) = (Vec::new(), Vec::new());
        for chunk in rows.chunks(bucket) {
            if let Some(r) = chunk.iter().max_by(|a, b| a.norm.total_cmp(&b.norm)) {
                t.push(r.t - t0);
                norm.push(r.norm.is_finite().then_some(r.norm));
            }
        }
        let mut lat: Vec<f64> = rows.iter().filter_map(|r| r.latency_us).collect();
        lat.sort_by(f64::total_cmp);
        let q = |f: f64| (!lat.is_empty()).then(|| crate::math::quantile(&lat, f));
        let s = self.status.as_ref();
        let fin = |v: f64| v.is_finite().then_some(v);
        PageUpdate {
            t,
            norm,
            t_end: rows.last().map(|r| r.t - t0),
            latency_p50_us: q(0.5),
            latency_p99_us: q(0.99),
            latency_max_us: lat.last().copied(),
            deadline_misses: self.counts.deadline_misses,
            resolved_steps: self.counts.resolved_steps,
            last_step: self.last_step,
            phase: s.map_or("waiting", |s| status_phase_name(s.phase)),
            episode: s.map(|s| s.episode),
            gain_id: s.map(|s| s.gain_id),
            rows_fitted: s.map(|s| s.rows),
            confidence_rho: s.and_then(|s| fin(s.confidence_rho)),
            estimated_rho: s.and_then(|s| fin(s.estimated_rho)),
            predicted_rms_norm: s.and_then(|s| fin(s.predicted_rms_norm)),
            peak_norm: s.and_then(|s| fin(s.peak_norm)),
            switch_t: self.switch_t.map(|v| v - t0),
            verdict: s.map_or("none", |s| status_verdict_name(s.verdict)),
            ended: self.ended(),
            states_missed_by_monitor: self.counts.states_missed_by_monitor,
        }
    }
}

/// A number for JSON (a non-finite value is `null`: an exploding plant
/// is shown as a gap, never as invalid JSON).
fn finite(v: f64) -> Value {
    if v.is_finite() { v.into() } else { Value::Null }
}

/// One server-sent event of the page: the flush's ||x|| (decimated) and
/// latency figures, and the learner's state.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PageUpdate {
    /// Seconds since the first state the monitor saw.
    pub t: Vec<f64>,
    pub norm: Vec<Option<f64>>,
    pub t_end: Option<f64>,
    pub latency_p50_us: Option<f64>,
    pub latency_p99_us: Option<f64>,
    pub latency_max_us: Option<f64>,
    pub deadline_misses: u64,
    pub resolved_steps: u64,
    pub last_step: Option<u64>,
    pub phase: &'static str,
    pub episode: Option<u32>,
    pub gain_id: Option<u64>,
    pub rows_fitted: Option<u64>,
    pub confidence_rho: Option<f64>,
    pub estimated_rho: Option<f64>,
    pub predicted_rms_norm: Option<f64>,
    pub peak_norm: Option<f64>,
    pub switch_t: Option<f64>,
    pub verdict: &'static str,
    pub ended: bool,
    pub states_missed_by_monitor: u64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{GAIN_KIND_EXPLORATION, Header, TELEMETRY_LATE};

    fn state(step: u64, x: &[f64], gain: u64) -> StateMsg {
        StateMsg {
            header: Header::new(x.len(), 1, step, 1_000_000_000 + step * 1_000_000, 0),
            period_ns: 1_000_000,
            applied_gain_id: gain,
            session: 7,
            x: x.to_vec(),
        }
    }

    fn telemetry(step: u64, latency_ns: u64, status: u32) -> TelemetryMsg {
        TelemetryMsg::new(
            Header::new(2, 1, step, 0, 0),
            7,
            latency_ns,
            status,
            step + 1,
            0,
        )
    }

    fn gain(id: u64, kind: u32) -> GainMsg {
        GainMsg {
            header: Header::new(2, 1, 0, 0, 0),
            gain_id: id,
            kind,
            session: 7,
            l: vec![0.0, 0.0],
            ..GainMsg::default()
        }
    }

    #[test]
    fn a_row_joins_its_state_input_and_telemetry_and_waits_for_the_telemetry() {
        let mut c = MonitorCore::new();
        c.on_gain(&gain(1, GAIN_KIND_EXPLORATION));
        c.on_state(&state(0, &[3.0, 4.0], 1));
        c.on_input(&InputMsg {
            header: Header::new(2, 1, 0, 0, 0),
            u: vec![-1.5],
            ..InputMsg::default()
        });
        // No telemetry yet: the row waits.
        assert!(c.flush(false).is_empty());
        c.on_telemetry(&telemetry(0, 12_000, TELEMETRY_ON_TIME));
        let rows = c.flush(false);
        assert_eq!(rows.len(), 1);
        let j = c.row_json(&rows[0]);
        assert_eq!(j["x0"], 3.0);
        assert_eq!(j["u0"], -1.5);
        assert_eq!(j["norm"], 5.0);
        assert_eq!(j["latency_us"], 12.0);
        assert_eq!(j["missed"], 0);
        assert_eq!(j["gain_kind"], GAIN_KIND_EXPLORATION);
        assert!((j["t"].as_f64().unwrap() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_row_without_telemetry_goes_out_after_its_patience_and_misses_count() {
        let mut c = MonitorCore::new();
        c.on_state(&state(0, &[1.0, 0.0], 1));
        c.on_state(&state(3, &[1.0, 0.0], 1));
        assert_eq!(c.counts.states_missed_by_monitor, 2);
        c.on_telemetry(&telemetry(3, 2_000_000, TELEMETRY_LATE));
        // Step 3 has its telemetry but waits behind step 0, which waits
        // for its own: the feed keeps step order.
        assert!(c.flush(false).is_empty(), "step 3 waits behind step 0");
        assert!(c.flush(false).is_empty());
        let rows = c.flush(false);
        let steps: Vec<u64> = rows.iter().map(|r| r.step).collect();
        assert_eq!(steps, [0, 3], "step 0 went out without it, then step 3");
        assert_eq!(rows[0].latency_us, None);
        assert_eq!(c.counts.deadline_misses, 1);
    }

    #[test]
    fn a_late_steps_telemetry_after_the_next_ones_keeps_the_rows_in_step_order() {
        // Seen under a busy loop: step 441 was late, its telemetry came
        // after step 442's, and the feed sent 442 first.
        let mut c = MonitorCore::new();
        for s in 0..4 {
            c.on_state(&state(s, &[1.0, 0.0], 1));
        }
        c.on_telemetry(&telemetry(0, 10_000, TELEMETRY_ON_TIME));
        c.on_telemetry(&telemetry(2, 10_000, TELEMETRY_ON_TIME));
        let first: Vec<u64> = c.flush(false).iter().map(|r| r.step).collect();
        assert_eq!(first, [0], "step 2 waits behind step 1");
        c.on_telemetry(&telemetry(1, 1_500_000, TELEMETRY_LATE));
        c.on_telemetry(&telemetry(3, 10_000, TELEMETRY_ON_TIME));
        let next: Vec<u64> = c.flush(false).iter().map(|r| r.step).collect();
        assert_eq!(next, [1, 2, 3]);
        assert_eq!(c.counts.rows_sent, 4);
    }

    #[test]
    fn the_switch_is_the_first_state_under_a_learned_gain_and_nan_is_null() {
        let mut c = MonitorCore::new();
        c.on_gain(&gain(1, GAIN_KIND_EXPLORATION));
        c.on_gain(&gain(2, GAIN_KIND_LEARNED));
        c.on_state(&state(0, &[f64::INFINITY, 0.0], 1));
        c.on_state(&state(1, &[1.0, 0.0], 2));
        c.on_state(&state(2, &[1.0, 0.0], 2));
        let rows = c.flush(true);
        let u = c.page_update(&rows);
        assert!((u.switch_t.unwrap() - 0.001).abs() < 1e-9);
        assert_eq!(u.norm[0], None);
        assert_eq!(c.row_json(&rows[0])["x0"], Value::Null);
        assert_eq!(u.phase, "waiting");
    }

    #[test]
    fn datagrams_are_json_arrays_below_the_size_limit_and_keep_every_row() {
        let mut c = MonitorCore::new();
        let x = vec![1.0 / 3.0; 200];
        for s in 0..100 {
            c.on_state(&state(s, &x, 1));
        }
        let rows = c.flush(true);
        let grams = c.datagrams(&rows);
        assert!(grams.len() > 1, "200 states x 100 rows need several");
        let mut steps = Vec::new();
        for g in &grams {
            assert!(g.len() <= MAX_DATAGRAM);
            let v: Vec<Value> = serde_json::from_slice(g).unwrap();
            steps.extend(v.iter().map(|r| r["step"].as_u64().unwrap()));
            // Exact values: the feed is the loop's own numbers.
            assert_eq!(v[0]["x5"].as_f64().unwrap(), 1.0 / 3.0);
        }
        assert_eq!(steps, (0..100).collect::<Vec<_>>());
    }

    #[test]
    fn the_page_keeps_the_largest_norm_of_each_bucket() {
        let mut c = MonitorCore::new();
        for s in 0..500 {
            let v = if s == 123 { 1e6 } else { 1.0 };
            c.on_state(&state(s, &[v, 0.0], 1));
        }
        let rows = c.flush(true);
        let u = c.page_update(&rows);
        assert!(u.norm.len() <= PAGE_POINTS_PER_FLUSH);
        assert!(u.norm.contains(&Some(1e6)));
    }
}
