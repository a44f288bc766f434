//! The estimator's receiving step, one for both schedules (paper and
//! bounded): take the next state from the buffer, count it, notice that a
//! silent plant is back, refuse an invalid state, let telemetry see it,
//! tell the final (STOP) state apart; and, between polls, the silence
//! check ([`Liveness`]) and the safety bound.

use super::core::{Counters, EstimatorOptions};
use crate::clock::now_ns;
use crate::protocol::{STATE_FLAG_STOP, StateMsg};
use crate::roles::liveness::{Liveness, Silence};
use crate::roles::telemetry::TelemetryWatch;
use crate::roles::{RateLimitedLog, RoleError, log};
use crate::transport::{StateReader, Transport};

/// A state taken from the buffer.
pub(crate) enum Incoming {
    /// A valid state of the plant's dimensions.
    State(StateMsg),
    /// The plant's final state: the run is over (drain the rest);
    /// `terminated`: the plant ended it itself, with this reason code.
    Stop { terminated: Option<u16> },
}

/// Receives the plant's states for the estimator.
pub(crate) struct Intake {
    liveness: Liveness,
    pending: std::collections::VecDeque<StateMsg>,
    dims: (usize, usize),
}

impl Intake {
    /// Starting with the states received at the start (`queue`, not empty:
    /// its first, validated, sets the dimensions), in order, then the
    /// subscriber's.
    pub(crate) fn new(queue: Vec<StateMsg>, opts: &EstimatorOptions) -> Self {
        let dims = queue
            .first()
            .map_or((0, 0), |f| (f.header.p as usize, f.header.r as usize));
        Intake {
            liveness: Liveness::new(opts.silence, opts.plant_timeout, now_ns()),
            dims,
            pending: queue.into(),
        }
    }

    /// The next state; `None` when the buffer is empty. Invalid states
    /// are counted in `counters.rejected_states`, logged and skipped.
    pub(crate) fn next(
        &mut self,
        sub: &StateReader,
        telemetry: &mut TelemetryWatch,
        report: &mut Counters,
        rejects: &mut RateLimitedLog,
    ) -> Result<Option<Incoming>, RoleError> {
        loop {
            let msg = match self.pending.pop_front() {
                Some(m) => m,
                None => match sub.receive()? {
                    Some(s) => s,
                    None => return Ok(None),
                },
            };
            report.samples += 1;
            if self.liveness.heard(now_ns()) {
                log(
                    "estimator",
                    &format!("the plant is back (state {})", msg.header.step),
                );
            }
            if let Err(e) = msg.validate(Some(self.dims)) {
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
                return Ok(Some(Incoming::Stop {
                    terminated: crate::protocol::termination_code(msg.header.flags),
                }));
            }
            return Ok(Some(Incoming::State(msg)));
        }
    }

    pub(crate) fn is_silent(&self) -> bool {
        self.liveness.is_silent()
    }

    /// Between polls: reports a plant that went silent (once, and cleans
    /// up dead nodes); `true` when it stayed silent past the plant timeout.
    pub(crate) fn lost(
        &mut self,
        opts: &EstimatorOptions,
        transport: &Transport,
        report: &mut Counters,
    ) -> bool {
        match self.liveness.check(now_ns()) {
            Silence::WentSilent { quiet_ns } => {
                report.plant_silences += 1;
                log(
                    "estimator",
                    &format!(
                        "the plant is silent (no state for {:.0} ms): keeping the fitted data, waiting up to {:.0} s for it to return",
                        quiet_ns as f64 / 1e6,
                        opts.plant_timeout.as_secs_f64()
                    ),
                );
                transport.cleanup_dead_nodes();
                false
            }
            Silence::Lost => {
                log(
                    "estimator",
                    "the plant did not return: stopping (plant_lost)",
                );
                true
            }
            Silence::Heard | Silence::NeverHeard { .. } => false,
        }
    }
}

/// `true` (and logged) when state `step`'s norm exceeds the safety bound.
pub(crate) fn over_safety_bound(opts: &EstimatorOptions, xnorm: f64, step: u64) -> bool {
    let over = xnorm > opts.safety_bound;
    if over {
        log(
            "estimator",
            &format!(
                "state norm {xnorm:.3e} at step {step} exceeds the safety bound {:.1e}: stopping (diverged)",
                opts.safety_bound
            ),
        );
    }
    over
}
