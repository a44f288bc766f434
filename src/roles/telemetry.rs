//! The service side of the plant's telemetry (protocol version 2): the
//! estimator collects the latency of every step the plant resolved, so a
//! run with any plant, built in or external, reports its step latency and
//! deadline misses. A version 1 plant sends none; then only the
//! `STATE_FLAG_MISSED_INPUT` flags of its states are counted.

use serde::{Deserialize, Serialize};

use super::{RateLimitedLog, RoleError};
use crate::latency::{StepLatencyReport, StepStatus, TelemetryStats};
use crate::protocol::{STATE_FLAG_MISSED_INPUT, StateMsg, TelemetryMsg};
use crate::transport::Subscriber;

/// What the service knows of the plant's timing; part of the estimator's report.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct PlantTiming {
    /// Highest protocol version seen in the plant's states (0: none yet).
    pub protocol_version: u32,
    /// Every step's latency as the plant measured it (version 2 plants;
    /// `None` when the plant sent no telemetry).
    pub step_latency: Option<StepLatencyReport>,
    /// States that said the previous step's input missed its deadline.
    pub missed_input_flags: u64,
    /// Telemetry samples lost on the way (gaps in the plant's count).
    pub telemetry_lost: u64,
    /// Ticks the plant skipped after stalls (its overrun policy).
    pub skipped_ticks: u64,
    /// Telemetry samples refused by validation.
    pub rejected: u64,
}

/// Collects the telemetry while the estimator runs.
pub struct TelemetryWatch {
    sub: Subscriber<TelemetryMsg>,
    stats: TelemetryStats,
    timing: PlantTiming,
}

impl TelemetryWatch {
    pub fn new(sub: Subscriber<TelemetryMsg>) -> Self {
        TelemetryWatch {
            sub,
            stats: TelemetryStats::default(),
            timing: PlantTiming::default(),
        }
    }

    /// Notes a (valid) state of the plant: its version and missed-input flag.
    pub fn saw_state(&mut self, msg: &StateMsg) {
        self.timing.protocol_version = self.timing.protocol_version.max(msg.header.version);
        if msg.header.flags & STATE_FLAG_MISSED_INPUT != 0 {
            self.timing.missed_input_flags += 1;
        }
    }

    /// Takes every telemetry sample waiting.
    pub fn poll(
        &mut self,
        dims: Option<(usize, usize)>,
        rejects: &mut RateLimitedLog,
    ) -> Result<(), RoleError> {
        while let Some(sample) = self.sub.receive()? {
            let msg: TelemetryMsg = *sample;
            drop(sample);
            let status = msg
                .validate(dims)
                .ok()
                .and_then(|()| StepStatus::from_code(msg.status));
            match status {
                Some(status) => self.stats.absorb(
                    msg.session,
                    msg.latency_ns,
                    status,
                    msg.resolved_steps,
                    msg.skipped_ticks,
                ),
                None => {
                    self.timing.rejected += 1;
                    let why = msg
                        .validate(dims)
                        .err()
                        .map_or_else(|| format!("status {}", msg.status), |e| e.to_string());
                    rejects.log(
                        "estimator",
                        "invalid_telemetry",
                        &format!("refused telemetry for step {}: {why}", msg.header.step),
                    );
                }
            }
        }
        Ok(())
    }

    /// The figures so far.
    pub fn timing(&self) -> PlantTiming {
        let mut t = self.timing.clone();
        if self.stats.samples > 0 {
            t.step_latency = Some(self.stats.report());
            t.telemetry_lost = self.stats.lost;
            t.skipped_ticks = self.stats.skipped_ticks;
        }
        t
    }
}
