//! The controller process: the real-time fast path. For each state it
//! applies the gain scheduled for that step, `u = L x`, and publishes `u` at
//! once. Gains come from the estimator tagged with the step from which they
//! apply; the controller never waits for them.

use std::time::Duration;

use glam::{DMat4, DVec4};
use serde::{Deserialize, Serialize};

use super::liveness::{Liveness, Silence};
use super::{RateLimitedLog, RoleError, log};
use crate::clock::{now_ns, set_timer_slack_ns};
use crate::config::WaitStrategy;
use crate::outcome::Outcome;
use crate::protocol::{
    GAIN_KIND_LEARNED, GainMsg, Header, INPUT_FLAG_FINAL, INPUT_FLAG_LEARNED, INPUT_FLAG_NO_GAIN,
    InputHead, InputMsg, STATE_FLAG_STOP, StateMsg,
};
use crate::report::{LatencyHistogram, LatencySummary};
use crate::transport::{
    DEFAULT_SLICE_HINT, GainReader, InputWriter, LimitsReader, Listener, Notifier, Role,
    StateReader, Transport,
};
use crate::wait::StateWaiter;

/// `u = L x`: a dense row-major loop (the default, fastest here) or glam's
/// fixed 4x4 for p, r <= 4; the `latency` bench compares both with nalgebra.
#[derive(Debug, Clone)]
pub enum GainKernel {
    Small { l: DMat4, r: usize },
    Dense { l: Vec<f64>, p: usize, r: usize },
}

impl GainKernel {
    /// `l` is r x p row-major. The dense loop: on this machine it beats
    /// glam's 4x4 (7.9 vs 17.8 ns for p = r = 3, `cargo bench --bench
    /// latency`, BENCHMARKS.md), so it is the kernel the controller uses.
    pub fn new(l: &[f64], p: usize, r: usize) -> Self {
        GainKernel::Dense {
            l: l.to_vec(),
            p,
            r,
        }
    }

    /// glam's fixed-size `DMat4` for p, r <= 4 (kept for the benchmark's
    /// comparison), the dense loop otherwise.
    pub fn glam(l: &[f64], p: usize, r: usize) -> Self {
        if p <= 4 && r <= 4 {
            let mut m = DMat4::ZERO;
            for i in 0..r {
                for j in 0..p {
                    // glam is column-major: column j, row i.
                    m.col_mut(j)[i] = l[i * p + j];
                }
            }
            GainKernel::Small { l: m, r }
        } else {
            GainKernel::Dense {
                l: l.to_vec(),
                p,
                r,
            }
        }
    }

    /// Writes `L x` into `u[..r]`.
    #[inline]
    pub fn apply(&self, x: &[f64], u: &mut [f64]) {
        match self {
            GainKernel::Small { l, r } => {
                let mut v = [0.0; 4];
                v[..x.len().min(4)].copy_from_slice(&x[..x.len().min(4)]);
                let out = *l * DVec4::from_array(v);
                u[..*r].copy_from_slice(&out.to_array()[..*r]);
            }
            GainKernel::Dense { l, p, r } => {
                for i in 0..*r {
                    let row = &l[i * p..(i + 1) * p];
                    u[i] = row.iter().zip(x).map(|(a, b)| a * b).sum();
                }
            }
        }
    }
}

#[derive(Debug, Clone)]
struct Gain {
    id: u64,
    kind: u32,
    /// Per input: the exploration dither (empty: none).
    dither_std: Vec<f64>,
    episode: u32,
    apply_from: u64,
    settle_steps: u64,
    kernel: GainKernel,
    dims: (usize, usize),
    session: u64,
    received_ns: u64,
    published_ns: u64,
}

/// Which kind of gain a switch applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SwitchKind {
    /// A random exploration gain of the schedule.
    Exploration,
    /// The learned gain `L(theta_hat)`.
    Learned,
}

/// One gain switch as it happened.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SwitchRecord {
    pub gain_id: u64,
    pub kind: SwitchKind,
    pub episode: u32,
    /// The step the estimator scheduled it for.
    pub scheduled_step: u64,
    /// The step at which it was first applied.
    pub applied_step: u64,
    /// No state at or after `scheduled_step` was answered with an older
    /// gain. `applied_step` can still be later than `scheduled_step` when
    /// the controller never saw the scheduled step's state (the plant
    /// moved on after a deadline miss and the newest state was answered).
    #[serde(default)]
    pub on_schedule: bool,
    /// When the controller received it (CLOCK_MONOTONIC ns).
    pub received_ns: u64,
    /// When the estimator published it.
    pub published_ns: u64,
    /// When the first input with it was published.
    pub applied_ns: u64,
}

/// How the controller runs.
#[derive(Debug, Clone)]
pub struct ControllerOptions {
    pub loop_name: String,
    pub wait: WaitStrategy,
    pub report: Option<std::path::PathBuf>,
    pub connect_timeout: Duration,
    /// Adaptive: wake this long before the next state is due.
    pub wake_margin_ns: u64,
    /// Adaptive: spin this long past the due time before an event wait.
    pub late_budget_ns: u64,
    /// A plant that published before and sends nothing for this long is
    /// reported silent (its dead iceoryx2 node, if any, is cleaned up).
    pub silence: Duration,
    /// Stop ("plant_lost") when a silent plant has not returned after this long.
    pub plant_timeout: Duration,
    /// Stop ("diverged", sending a final input) when ||x|| exceeds this.
    pub safety_bound: f64,
    /// Stop ("diverged", sending a final zero input) when ||u|| would exceed this.
    pub input_bound: f64,
    /// `|u_i| <= input_limits[i]` (0 or absent: none): the input is
    /// saturated there, as the plant would clip it (`[limits] input`).
    pub input_limits: Vec<f64>,
    /// Fault injection: delay the input of every `.1`-th state by `.0` ns.
    pub inject_delay: Option<(u64, u64)>,
    /// Fault injection: never publish the input of every n-th state (0:
    /// none; the final input always goes out).
    pub drop_every: u64,
    /// What `--rt` set up (applied before the loop started).
    pub rt: Option<crate::clock::RtSetup>,
}

/// What the controller did; written as JSON.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ControllerReport {
    pub pid: u32,
    /// finished | stopped | plant_lost | diverged | error
    pub outcome: Outcome,
    /// Why a safety bound stopped the run.
    pub stop_reason: Option<String>,
    pub error: Option<String>,
    pub wait: String,
    /// Where the input limits came from: `config`, `plant` (announced,
    /// protocol 3) or empty (none).
    #[serde(default)]
    pub limits_source: String,
    pub steps: u64,
    /// Inputs deliberately not published (`[faults] controller_drop_every`).
    #[serde(default)]
    pub dropped_inputs: u64,
    /// States answered with u = 0 because no gain applied yet.
    pub steps_without_gain: u64,
    /// Older states skipped because a newer one was already waiting.
    pub skipped_states: u64,
    pub rejected_states: u64,
    pub rejected_gains: u64,
    pub rejections: std::collections::BTreeMap<String, u64>,
    /// State received to input published.
    pub compute_ns: LatencySummary,
    pub switches: Vec<SwitchRecord>,
    pub final_step: Option<u64>,
    /// Times the plant went silent (stopped publishing) / came back as a new session.
    pub plant_silences: u64,
    pub plant_restarts: u64,
    pub cpu_time_ns: u64,
    pub wall_time_ns: u64,
    pub cleaned_dead_nodes: u64,
    /// What `--rt` applied and what the system refused.
    #[serde(default)]
    pub rt: Option<crate::clock::RtSetup>,
}

/// A plant that came back as a new session (for the log).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SessionChange {
    pub old: u64,
    pub new: u64,
    pub step: u64,
}

/// What the controller does with a received state ([`ControllerCore::on_state`]).
#[derive(Debug, Clone, PartialEq)]
pub enum StateDecision {
    /// Refused and counted (`kind` is the rejection's name); nothing is sent.
    Refuse { kind: &'static str, message: String },
    /// The plant's STOP state: the run is over.
    Finished,
    /// A safety bound was crossed: send this final zero input and stop.
    Diverge { reason: String, reply: Reply },
    /// Answer with this input.
    Answer(Reply),
}

/// An input to publish, before its timestamp is known.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub version: u32,
    pub p: usize,
    pub r: usize,
    pub step: u64,
    pub state_timestamp_ns: u64,
    pub gain_id: u64,
    pub episode: u32,
    pub flags: u32,
    /// `u[0..r]` (its buffer comes back through [`ControllerCore::recycle`]).
    pub u: Vec<f64>,
}

/// Why [`ControllerCore::admit`] lets a state go unanswered.
enum Unanswered {
    /// Refused (counted in `rejected_states`).
    Refused { kind: &'static str, message: String },
    /// The plant's STOP state.
    Stop,
}

impl Reply {
    /// The wire header, stamped `ts` (the values are `u`).
    pub fn head(&self, ts: u64) -> InputHead {
        InputHead {
            header: Header::with_version(self.version, self.p, self.r, self.step, ts, self.flags),
            state_timestamp_ns: self.state_timestamp_ns,
            gain_id: self.gain_id,
            episode: self.episode,
            reserved: 0,
        }
    }

    /// The wire message, stamped `ts`.
    pub fn message(&self, ts: u64) -> InputMsg {
        let mut m = InputMsg::default();
        m.fill(&self.head(ts), &self.u);
        m
    }

    /// This reply becomes the final zero input (no gain).
    fn make_final(&mut self) {
        self.u.iter_mut().for_each(|u| *u = 0.0);
        self.gain_id = 0;
        self.episode = u32::MAX;
        self.flags = INPUT_FLAG_FINAL;
    }

    pub fn is_final(&self) -> bool {
        self.flags & INPUT_FLAG_FINAL != 0
    }
}

/// The controller's decisions, without shared memory or clocks: the gain
/// schedule (gains arrive ahead, tagged with the step they apply from),
/// the plant session and step order, the safety bounds, and `u = L x`.
#[derive(Debug, Clone)]
pub struct ControllerCore {
    safety_bound: f64,
    input_bound: f64,
    /// The plant's input limits (`state` unused here).
    limits: crate::learn::Limits,
    pending: Vec<Gain>,
    current: Option<Gain>,
    dims: Option<(usize, usize)>,
    session: Option<u64>,
    last_step: Option<u64>,
    stop_after: Option<u64>,
    /// Every switch so far (the report's `switches`).
    pub switches: Vec<SwitchRecord>,
    pub steps_without_gain: u64,
    pub rejected_states: u64,
    pub rejected_gains: u64,
    pub plant_restarts: u64,
    pub final_step: Option<u64>,
    /// The buffer of the next reply's input ([`Self::recycle`]).
    spare_u: Vec<f64>,
}

impl ControllerCore {
    pub fn new(safety_bound: f64, input_bound: f64) -> Self {
        ControllerCore {
            safety_bound,
            input_bound,
            limits: crate::learn::Limits::default(),
            pending: Vec::new(),
            current: None,
            dims: None,
            session: None,
            last_step: None,
            stop_after: None,
            switches: Vec::new(),
            steps_without_gain: 0,
            rejected_states: 0,
            rejected_gains: 0,
            plant_restarts: 0,
            final_step: None,
            spare_u: Vec::new(),
        }
    }

    /// Takes back a sent reply's input buffer, so the next reply needs no
    /// allocation.
    pub fn recycle(&mut self, reply: Reply) {
        self.spare_u = reply.u;
    }

    /// Saturates every input at these limits (0: none).
    pub fn set_input_limits(&mut self, limits: Vec<f64>) {
        self.limits.input = limits;
    }

    /// Gains known and not yet applied.
    pub fn pending_gains(&self) -> usize {
        self.pending.len()
    }

    /// The (session, step) of the last state answered, if any.
    pub fn last(&self) -> Option<(u64, u64)> {
        self.session.zip(self.last_step)
    }

    pub fn last_step(&self) -> Option<u64> {
        self.last_step
    }

    /// Takes a gain from the estimator. `Err` says why it was refused
    /// (counted in `rejected_gains`); `Ok(false)`: already known (history
    /// replay) or meant for another plant session, ignored.
    pub fn on_gain(&mut self, g: &GainMsg, received_ns: u64) -> Result<bool, String> {
        let l = match g.validate(self.dims) {
            Ok(l) => l,
            Err(e) => {
                self.rejected_gains += 1;
                return Err(format!("refused gain {}: {e}", g.gain_id));
            }
        };
        if self.pending.iter().any(|p| p.id == g.gain_id)
            || self.switches.iter().any(|s| s.gain_id == g.gain_id)
        {
            return Ok(false); // history replay of a gain already known
        }
        if self.session.is_some_and(|s| g.session != s) {
            return Ok(false); // scheduled for another plant session
        }
        let (p, r) = (g.header.p as usize, g.header.r as usize);
        let dither_std = g.active_dither();
        self.pending.push(Gain {
            id: g.gain_id,
            kind: g.kind,
            dither_std,
            episode: g.episode,
            apply_from: g.header.step,
            settle_steps: g.settle_steps,
            kernel: GainKernel::new(l, p, r),
            dims: (p, r),
            session: g.session,
            received_ns,
            published_ns: g.header.timestamp_ns,
        });
        self.pending.sort_by_key(|g| (g.apply_from, g.id));
        Ok(true)
    }

    /// A state of another plant session than the last one: the controller
    /// keeps its current gain until the estimator reschedules, and forgets
    /// the old session's pending gains and step order.
    pub fn observe_session(&mut self, session: u64, step: u64) -> Option<SessionChange> {
        if self.session == Some(session) {
            return None;
        }
        let change = self.session.map(|old| SessionChange {
            old,
            new: session,
            step,
        });
        if change.is_some() {
            self.plant_restarts += 1;
            self.last_step = None;
        }
        self.session = Some(session);
        self.pending.retain(|g| g.session == session);
        change
    }

    /// A state that a newer one superseded before it was read (never
    /// answered): still checked, so a refused state is counted however
    /// late the controller woke. `Some` (kind, message) if it is invalid.
    pub fn on_superseded(&mut self, state: &StateMsg) -> Option<(&'static str, String)> {
        let e = state.validate(self.dims).err()?;
        self.rejected_states += 1;
        Some((
            "invalid_state",
            format!("refused state {}: {e}", state.header.step),
        ))
    }

    /// Decides what to do with the state `state` (of the session last
    /// given to [`Self::observe_session`]).
    pub fn on_state(&mut self, state: &StateMsg) -> StateDecision {
        let step = state.header.step;
        let (x, previous_step) = match self.admit(state) {
            Ok(admitted) => admitted,
            Err(Unanswered::Refused { kind, message }) => {
                self.rejected_states += 1;
                return StateDecision::Refuse { kind, message };
            }
            Err(Unanswered::Stop) => return StateDecision::Finished,
        };
        let (p, r) = self.dims.unwrap_or((0, 0));
        // The final zero input (the answer to a state that must not be
        // answered with feedback), in a reused buffer.
        let mut u = std::mem::take(&mut self.spare_u);
        u.clear();
        u.resize(r, 0.0);
        let mut reply = Reply {
            version: state.header.version,
            p,
            r,
            step,
            state_timestamp_ns: state.header.timestamp_ns,
            gain_id: 0,
            episode: u32::MAX,
            flags: INPUT_FLAG_FINAL,
            u,
        };
        let xnorm = crate::math::norm2(x);
        if xnorm.is_nan() || xnorm > self.safety_bound {
            return StateDecision::Diverge {
                reason: format!(
                    "state norm {xnorm:.3e} at step {step} exceeds the safety bound {:.1e}",
                    self.safety_bound
                ),
                reply,
            };
        }
        self.take_due_gains(step, previous_step);
        self.feedback(x, &mut reply);
        let unorm = crate::math::norm2(&reply.u);
        if unorm.is_nan() || unorm > self.input_bound {
            reply.make_final();
            return StateDecision::Diverge {
                reason: format!(
                    "input norm {unorm:.3e} at step {step} would exceed the input bound {:.1e}",
                    self.input_bound
                ),
                reply,
            };
        }
        if self.stop_after.is_some_and(|s| step >= s) {
            reply.flags |= INPUT_FLAG_FINAL;
            self.final_step = Some(step);
        }
        StateDecision::Answer(reply)
    }

    /// Checks a state: valid, after the last step answered (a STOP may
    /// repeat it), of the plant's size (the first state fixes it and
    /// refuses gains of another size). Returns `x` and the step before.
    fn admit<'s>(&mut self, state: &'s StateMsg) -> Result<(&'s [f64], Option<u64>), Unanswered> {
        let flags = state.header.flags;
        let step = state.header.step;
        let x = state.validate(self.dims).map_err(|e| Unanswered::Refused {
            kind: "invalid_state",
            message: format!("refused state {step}: {e}"),
        })?;
        if let Some(l) = self
            .last_step
            .filter(|l| step <= *l && flags & STATE_FLAG_STOP == 0)
        {
            return Err(Unanswered::Refused {
                kind: "step_not_increasing",
                message: format!("refused state for step {step}: not after step {l}"),
            });
        }
        let previous_step = self.last_step.replace(step);
        if self.dims.is_none() {
            let d = (state.header.p as usize, state.header.r as usize);
            self.dims = Some(d);
            // Gains that arrived before the first state must fit the plant.
            let before = self.pending.len();
            self.pending.retain(|g| g.dims == d);
            self.rejected_gains += (before - self.pending.len()) as u64;
        }
        if flags & STATE_FLAG_STOP != 0 {
            return Err(Unanswered::Stop);
        }
        Ok((x, previous_step))
    }

    /// Switches to every pending gain due at `step` (recorded: on schedule
    /// unless the step before was already past its start).
    fn take_due_gains(&mut self, step: u64, previous_step: Option<u64>) {
        while self.pending.first().is_some_and(|g| g.apply_from <= step) {
            let g = self.pending.remove(0);
            self.switches.push(SwitchRecord {
                gain_id: g.id,
                kind: if g.kind == GAIN_KIND_LEARNED {
                    SwitchKind::Learned
                } else {
                    SwitchKind::Exploration
                },
                episode: g.episode,
                scheduled_step: g.apply_from,
                applied_step: step,
                on_schedule: previous_step.is_none_or(|h| h < g.apply_from),
                received_ns: g.received_ns,
                published_ns: g.published_ns,
                applied_ns: 0,
            });
            if g.kind == GAIN_KIND_LEARNED {
                self.stop_after = Some(step + g.settle_steps);
            }
            self.current = Some(g);
        }
    }

    /// `u = L x` with the current gain into `reply` (zero and flagged
    /// when there is none yet).
    fn feedback(&mut self, x: &[f64], reply: &mut Reply) {
        reply.flags = 0;
        match &self.current {
            Some(g) => {
                g.kernel.apply(x, &mut reply.u[..reply.r]);
                for (u, d) in
                    reply
                        .u
                        .iter_mut()
                        .zip(crate::protocol::dither(&g.dither_std, g.id, reply.step))
                {
                    *u += d;
                }
                self.limits.clip_input(&mut reply.u[..reply.r]);
                reply.gain_id = g.id;
                if g.kind == GAIN_KIND_LEARNED {
                    reply.flags |= INPUT_FLAG_LEARNED;
                } else {
                    reply.episode = g.episode;
                }
            }
            None => {
                reply.flags |= INPUT_FLAG_NO_GAIN;
                self.steps_without_gain += 1;
            }
        }
    }

    /// The input of the newest switch was published at `ts`.
    pub fn mark_applied(&mut self, ts: u64) {
        if let Some(last) = self.switches.last_mut() {
            if last.applied_ns == 0 {
                last.applied_ns = ts;
            }
        }
    }

    /// The learned gain's switch, if it happened at this step.
    pub fn learned_switch_at(&self, step: u64) -> Option<&SwitchRecord> {
        self.switches
            .iter()
            .rev()
            .find(|s| s.kind == SwitchKind::Learned && s.applied_step == step)
    }
}

/// The controller's ports on one loop.
struct ControllerPorts {
    transport: Transport,
    gains: GainReader,
    states: StateReader,
    inputs: InputWriter,
    limits: LimitsReader,
    input_notifier: Notifier,
    state_listener: Listener,
}

impl ControllerPorts {
    fn open(loop_name: &str) -> Result<Self, RoleError> {
        let transport = Transport::open(loop_name, Role::Controller)?;
        Ok(ControllerPorts {
            gains: transport.gain_subscriber()?,
            states: transport.state_subscriber(16)?,
            inputs: transport.input_publisher(DEFAULT_SLICE_HINT)?,
            limits: transport.limits_subscriber()?,
            input_notifier: transport.input_notifier()?,
            state_listener: transport.state_listener()?,
            transport,
        })
    }

    /// Takes every gain waiting (refused ones are logged and counted).
    fn poll_gains(
        &self,
        core: &mut ControllerCore,
        rejects: &mut RateLimitedLog,
    ) -> Result<(), RoleError> {
        while let Some(sample) = self.gains.receive()? {
            if let Err(msg) = core.on_gain(&sample, now_ns()) {
                rejects.log("controller", "invalid_gain", &msg);
            }
        }
        Ok(())
    }

    /// Publishes input `reply` stamped `ts` (and wakes a plant that
    /// blocks for it).
    fn send(&self, reply: &Reply, ts: u64, wait: WaitStrategy) -> Result<(), RoleError> {
        self.inputs.send_parts(&reply.head(ts), &reply.u)?;
        if wait != WaitStrategy::Spin {
            self.input_notifier.notify()?;
        }
        Ok(())
    }
}

/// What the loop does with one state.
enum Turn {
    Answer(Reply),
    Refused,
    End,
}

/// What the controller's loop keeps between states.
struct ControllerLoop<'o> {
    opts: &'o ControllerOptions,
    ports: ControllerPorts,
    core: ControllerCore,
    report: ControllerReport,
    rejects: RateLimitedLog,
    waiter: StateWaiter,
    liveness: Liveness,
    bufs: StateBuffers,
    /// The plant session whose announced limits were looked for.
    limits_session: Option<u64>,
    /// The plant's first state, taken while waiting for the gain history
    /// ([`await_gain_history`]): answered before any other.
    held: Option<StateMsg>,
    /// When the last wait (sleep or block) returned (the probe's
    /// `woke_ns`; a state found while spinning keeps the one before).
    woke_ns: u64,
}

impl ControllerLoop<'_> {
    /// The next state to answer, waiting as the strategy says; `None`
    /// when the run ends first (a signal, the plant lost; the outcome is
    /// set).
    fn next_state(&mut self) -> Result<Option<StateMsg>, RoleError> {
        let opts = self.opts;
        if let Some(first) = self.held.take() {
            return Ok(Some(first));
        }
        let mut idle: u32 = 0;
        loop {
            let got = latest_state(
                &self.ports.states,
                &mut self.core,
                &mut self.report,
                &mut self.rejects,
                &mut self.bufs,
            )?;
            if got {
                return Ok(Some(std::mem::take(&mut self.bufs.latest)));
            }
            idle = idle.wrapping_add(1);
            if !self.waiter.housekeeping_due(idle) {
                std::hint::spin_loop();
                continue;
            }
            if self.ports.transport.stop_requested() {
                self.report.outcome = Outcome::Stopped;
                return Ok(None);
            }
            // Plant liveness: a plant that published before and is silent
            // for `silence` is reported; after `plant_timeout` we give up.
            match self.liveness.check(now_ns()) {
                Silence::Heard => {}
                Silence::WentSilent { quiet_ns } => {
                    self.report.plant_silences += 1;
                    log(
                        "controller",
                        &format!(
                            "the plant is silent (no state for {:.0} ms after step {}): holding the current gain, waiting up to {:.0} s for it to return",
                            quiet_ns as f64 / 1e6,
                            self.core.last_step().unwrap_or(0),
                            opts.plant_timeout.as_secs_f64()
                        ),
                    );
                    self.ports.transport.cleanup_dead_nodes();
                }
                Silence::Lost => {
                    log(
                        "controller",
                        "the plant did not return: stopping (plant_lost)",
                    );
                    self.report.outcome = Outcome::PlantLost;
                    return Ok(None);
                }
                Silence::NeverHeard { waited_ns } => {
                    if waited_ns > opts.connect_timeout.as_nanos() as u64 {
                        return Err(RoleError::Timeout(format!(
                            "no plant published on loop `{}` within {:.0} s; start stabilizer-plant (or your own plant) with --loop {}",
                            opts.loop_name,
                            opts.connect_timeout.as_secs_f64(),
                            opts.loop_name
                        )));
                    }
                }
            }
            self.ports.poll_gains(&mut self.core, &mut self.rejects)?;
            self.waiter.wait(&self.ports.state_listener)?;
            self.woke_ns = now_ns();
        }
    }

    /// A state received at `recv`: the plant back or restarted is logged.
    fn note_arrival(&mut self, state: &StateMsg, recv: u64) {
        if self.liveness.heard(recv) {
            log(
                "controller",
                &format!("the plant is back (state {})", state.header.step),
            );
        }
        if let Some(c) = self.core.observe_session(state.session, state.header.step) {
            log(
                "controller",
                &format!(
                    "plant restarted (session {:x} -> {:x}, step {}): keeping the current gain until the estimator reschedules",
                    c.old, c.new, c.step
                ),
            );
            self.waiter.forget_grid();
        }
    }

    /// The input limits the plant announced for `session` (protocol 3),
    /// looked for once per session: applied unless the config has its
    /// own (`[limits] input` wins).
    fn take_announced_limits(&mut self, session: u64) -> Result<(), RoleError> {
        if self.limits_session == Some(session) {
            return Ok(());
        }
        self.limits_session = Some(session);
        let announced = self.ports.limits.latest()?;
        if !self.opts.input_limits.is_empty() {
            self.report.limits_source = "config".into();
            return Ok(());
        }
        let Some(m) = announced.filter(|m| m.session == session) else {
            return Ok(());
        };
        match m.validate(None) {
            Ok(()) if m.input.iter().any(|v| *v > 0.0) => {
                log(
                    "controller",
                    &format!(
                        "the plant announced input limits {:?} (0: none): inputs are saturated there",
                        m.input
                    ),
                );
                self.core.set_input_limits(m.input);
                self.report.limits_source = "plant".into();
            }
            Ok(()) => {}
            Err(e) => log(
                "controller",
                &format!("refused the limits the plant announced: {e}"),
            ),
        }
        Ok(())
    }

    /// What to do with `state`: answer it, leave it (refused), or end the
    /// run (the outcome is set; a diverging state got its final zero
    /// input).
    fn decide(&mut self, state: &StateMsg) -> Result<Turn, RoleError> {
        match self.core.on_state(state) {
            StateDecision::Refuse { kind, message } => {
                self.rejects.log("controller", kind, &message);
                Ok(Turn::Refused)
            }
            StateDecision::Finished => {
                self.report.outcome = Outcome::Finished;
                if let Some(code) = crate::protocol::termination_code(state.header.flags) {
                    let reason = crate::protocol::termination_reason(code);
                    log(
                        "controller",
                        &format!(
                            "the plant terminated the run at step {}: {reason}",
                            state.header.step
                        ),
                    );
                    self.report.outcome = Outcome::PlantTerminated;
                    self.report.stop_reason =
                        Some(format!("the plant terminated the run: {reason}"));
                }
                Ok(Turn::End)
            }
            StateDecision::Diverge { reason, reply } => {
                log(
                    "controller",
                    &format!("{reason}: final zero input sent, stopping (diverged)"),
                );
                self.report.stop_reason = Some(reason);
                self.report.outcome = Outcome::Diverged;
                self.ports.send(&reply, now_ns(), self.opts.wait)?;
                Ok(Turn::End)
            }
            StateDecision::Answer(reply) => Ok(Turn::Answer(reply)),
        }
    }

    /// The report, from the core's counters, once at the end.
    fn into_report(self, compute: &LatencyHistogram, start: u64, cpu0: u64) -> ControllerReport {
        let core = self.core;
        ControllerReport {
            switches: core.switches,
            steps_without_gain: core.steps_without_gain,
            rejected_states: core.rejected_states,
            rejected_gains: core.rejected_gains,
            plant_restarts: core.plant_restarts,
            final_step: core.final_step,
            compute_ns: compute.summary(),
            rejections: self.rejects.counts(),
            wall_time_ns: now_ns() - start,
            cpu_time_ns: crate::clock::cpu_time_ns() - cpu0,
            ..self.report
        }
    }
}

/// Runs until the plant's final state, a signal, or the plant vanishing:
/// receive the newest state, [`ControllerCore::on_state`], publish, report.
pub fn run_controller(opts: &ControllerOptions) -> Result<ControllerReport, RoleError> {
    set_timer_slack_ns(1);
    let ports = ControllerPorts::open(&opts.loop_name)?;
    let mut rt = opts.rt.clone();
    if let Some(rt) = rt.as_mut() {
        // Its own segments are mapped; a pending lock (a finite memlock
        // limit) covers them, never a later mapping.
        crate::clock::finish_memory_lock(rt);
    }
    let mut report = ControllerReport {
        pid: std::process::id(),
        wait: opts.wait.name().into(),
        cleaned_dead_nodes: ports.transport.cleaned_dead_nodes(),
        rt,
        ..ControllerReport::default()
    };
    log(
        "controller",
        &format!(
            "loop `{}`: waiting for states ({})",
            opts.loop_name,
            opts.wait.name()
        ),
    );
    let mut core = ControllerCore::new(opts.safety_bound, opts.input_bound);
    core.set_input_limits(opts.input_limits.clone());
    let mut rejects = RateLimitedLog::default();
    let held = await_gain_history(&ports, &mut core, &mut rejects, &mut report)?;
    let start = now_ns();
    let cpu0 = crate::clock::cpu_time_ns();
    let mut c = ControllerLoop {
        opts,
        ports,
        core,
        report,
        rejects,
        waiter: StateWaiter::new(opts.wait, opts.wake_margin_ns, opts.late_budget_ns),
        liveness: Liveness::new(opts.silence, opts.plant_timeout, start),
        bufs: StateBuffers::default(),
        limits_session: None,
        held,
        woke_ns: 0,
    };
    let mut compute = LatencyHistogram::new();
    let mut probe = crate::probe::Probe::from_env(
        "controller",
        ["step", "woke_ns", "received_ns", "publish_ns", "sent_ns"],
    );
    // 1. Wait for the next state according to the strategy.
    while let Some(state) = c.next_state()? {
        let recv = now_ns();
        c.note_arrival(&state, recv);
        c.take_announced_limits(state.session)?;
        // 2. A process that slept or blocked until this state polls the
        // gains once more (one empty receive), so a gain that arrived
        // meanwhile applies at its scheduled step.
        if opts.wait != WaitStrategy::Spin {
            c.ports.poll_gains(&mut c.core, &mut c.rejects)?;
        }
        let reply = match c.decide(&state)? {
            Turn::Answer(reply) => reply,
            Turn::Refused => {
                c.bufs.latest = state; // its buffer, for the next state
                continue;
            }
            Turn::End => break,
        };
        c.waiter.on_state(
            state.header.step,
            state.header.timestamp_ns,
            state.period_ns,
            recv,
        );
        if let Some(sw) = c.core.learned_switch_at(reply.step) {
            log(
                "controller",
                &format!(
                    "learned gain {} applied at step {} (scheduled {})",
                    sw.gain_id, sw.applied_step, sw.scheduled_step
                ),
            );
        }
        // 3. u = L x, published at once.
        if let Some((delay, every)) = opts.inject_delay {
            if every > 0 && reply.step % every == every - 1 {
                // Deliberately slow (the `[faults]` config section).
                crate::clock::sleep_until_ns(now_ns() + delay);
            }
        }
        let ts = now_ns();
        let dropped = opts.drop_every > 0
            && reply.step % opts.drop_every == opts.drop_every - 1
            && reply.flags & crate::protocol::INPUT_FLAG_FINAL == 0;
        if dropped {
            // Deliberately lost (the `[faults]` config section).
            c.report.dropped_inputs += 1;
        } else {
            c.ports.send(&reply, ts, opts.wait)?;
        }
        if let Some(probe) = probe.as_mut() {
            probe.record([reply.step, c.woke_ns, recv, ts, now_ns()]);
        }
        compute.record(ts - recv);
        c.core.recycle(reply);
        c.ports.poll_gains(&mut c.core, &mut c.rejects)?;
        c.core.mark_applied(ts);
        c.report.steps += 1;
        c.bufs.latest = state;
    }
    crate::probe::write_if_any("controller", &probe);
    let report = c.into_report(&compute, start, cpu0);
    super::write_report(opts.report.as_deref(), &report)?;
    Ok(report)
}

/// How long a controller started while an estimator runs waits for the
/// estimator's gain history.
const GAIN_HISTORY_WAIT_NS: u64 = 200_000_000;

/// A controller (re)started while an estimator runs takes the gain schedule
/// from the gain history before it answers a state, so it never applies
/// none or a stale one (the plant's miss policy serves the steps meanwhile).
/// A plant that began less than the wait itself ago (its step times its
/// period under [`GAIN_HISTORY_WAIT_NS`]) has barely a schedule to wait
/// for: the estimator sees its states at the same moment, so the wait ends
/// at the first such state and the newest state waiting is returned, to be
/// answered first. (Waiting on would leave the plant's first steps
/// unanswered for as long as the estimator takes to publish its first
/// gain: 7 steps at 1 kHz on an idle machine, 125 in a loaded one. Ending
/// only at step 0 is not enough: a controller descheduled at the start
/// finds step 0 already overwritten in its buffer and waited the whole
/// 200 ms, 175 steps unanswered, in one CI run.) States of a plant running
/// for longer are skipped while waiting (their deadlines pass; counted as
/// skipped).
fn await_gain_history(
    ports: &ControllerPorts,
    core: &mut ControllerCore,
    rejects: &mut RateLimitedLog,
    report: &mut ControllerReport,
) -> Result<Option<StateMsg>, RoleError> {
    if ports.transport.gain_publishers() == 0 {
        return Ok(None);
    }
    let until = now_ns() + GAIN_HISTORY_WAIT_NS;
    let mut scratch = StateMsg::default();
    while core.pending_gains() == 0 && now_ns() < until {
        ports.poll_gains(core, rejects)?;
        let mut first: Option<StateMsg> = None;
        while ports.states.receive_into(&mut scratch)? {
            match first.as_mut() {
                Some(held) => {
                    report.skipped_states += 1;
                    std::mem::swap(held, &mut scratch);
                }
                None if just_started(&scratch) => first = Some(scratch.clone()),
                None => report.skipped_states += 1,
            }
        }
        if first.is_some() {
            return Ok(first);
        }
        if !ports.transport.sleep(Duration::from_micros(100)) {
            break;
        }
    }
    Ok(None)
}

/// The plant of state `s` began less than [`GAIN_HISTORY_WAIT_NS`] ago
/// (by its own step count and period; step 0 always, and only step 0 of
/// a plant that sends no period).
fn just_started(s: &StateMsg) -> bool {
    s.header.step == 0
        || (s.period_ns > 0 && s.header.step.saturating_mul(s.period_ns) < GAIN_HISTORY_WAIT_NS)
}

/// The newest waiting state (older ones are skipped: their deadline is
/// gone). A waiting state whose step does not advance past the last one
/// answered (same session) or past the states before it is refused here,
/// whether or not a newer one follows it.
fn latest_state(
    sub: &StateReader,
    core: &mut ControllerCore,
    report: &mut ControllerReport,
    rejects: &mut RateLimitedLog,
    bufs: &mut StateBuffers,
) -> Result<bool, RoleError> {
    let StateBuffers { latest, scratch } = bufs;
    let mut have = false;
    let mut newest = core.last();
    while sub.receive_into(scratch)? {
        let s = &*scratch;
        let stop = s.header.flags & STATE_FLAG_STOP != 0;
        if let Some((session, step)) = newest {
            if !stop && s.session == session && s.header.step <= step {
                core.rejected_states += 1;
                rejects.log(
                    "controller",
                    "step_not_increasing",
                    &format!(
                        "refused state for step {}: not after step {step}",
                        s.header.step
                    ),
                );
                continue;
            }
        }
        newest = Some((s.session, s.header.step));
        if have {
            if latest.header.flags & STATE_FLAG_STOP != 0 {
                break; // the STOP stays the one to answer
            }
            match core.on_superseded(latest) {
                Some((kind, message)) => rejects.log("controller", kind, &message),
                None => report.skipped_states += 1,
            }
        }
        std::mem::swap(latest, scratch);
        have = true;
    }
    Ok(have)
}

/// The newest state and a buffer to receive into (their values are reused
/// from state to state: no allocation per step).
#[derive(Default)]
struct StateBuffers {
    latest: StateMsg,
    scratch: StateMsg,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_superseded_invalid_state_is_still_refused_and_counted() {
        let mut core = ControllerCore::new(f64::INFINITY, f64::INFINITY);
        let good = StateMsg::new(Header::new(2, 1, 5, 1, 0), 1, 0, 9, &[0.1, 0.2]);
        assert_eq!(
            core.on_superseded(&good),
            None,
            "a valid one is only skipped"
        );
        let mut bad = good;
        bad.x[1] = f64::NAN;
        let (kind, message) = core.on_superseded(&bad).expect("refused");
        assert_eq!(kind, "invalid_state");
        assert!(message.contains("x[1] is NaN"), "{message}");
        assert_eq!(core.rejected_states, 1);
    }
    #[test]
    fn the_gain_history_wait_ends_at_any_state_of_a_plant_that_just_began() {
        // 1 kHz: the 200 ms wait covers steps 0..200.
        let at = |step| StateMsg::new(Header::new(2, 1, step, 1, 0), 1_000_000, 0, 9, &[0.0; 2]);
        assert!(just_started(&at(0)));
        assert!(just_started(&at(4)), "step 0 overwritten in the buffer");
        assert!(just_started(&at(199)));
        assert!(!just_started(&at(200)), "a plant running for 200 ms");
        assert!(!just_started(&at(u64::MAX)), "no overflow");
        // A plant that sends no period: only its step 0.
        let no_period = |step| StateMsg::new(Header::new(2, 1, step, 1, 0), 0, 0, 9, &[0.0; 2]);
        assert!(just_started(&no_period(0)));
        assert!(!just_started(&no_period(3)));
    }
    use crate::protocol::GAIN_KIND_EXPLORATION;

    const SESSION: u64 = 0x5e55;

    fn state(step: u64, x: &[f64], flags: u32) -> StateMsg {
        StateMsg::new(
            Header::new(2, 1, step, 1_000 + step, flags),
            1_000_000,
            0,
            SESSION,
            x,
        )
    }

    fn gain(id: u64, kind: u32, from: u64, l: &[f64]) -> GainMsg {
        GainMsg::new(Header::new(2, 1, from, 5, 0), id, kind, 0, 3, SESSION, l)
    }

    #[test]
    fn inputs_are_dithered_as_the_gain_says_and_saturated_at_the_limits() {
        let mut core = ControllerCore::new(f64::INFINITY, f64::INFINITY);
        core.set_input_limits(vec![0.5]);
        let mut g = gain(7, GAIN_KIND_EXPLORATION, 0, &[1.0, 0.0]);
        g.dither_std[0] = 0.1;
        assert_eq!(core.on_gain(&g, 1), Ok(true));
        let r = answer(&mut core, &state(0, &[0.2, 0.0], 0));
        let want = 0.2 + 0.1 * crate::protocol::dither_normal(7, 0, 0);
        assert!(
            (r.u[0] - want.clamp(-0.5, 0.5)).abs() < 1e-15,
            "{} vs {want}",
            r.u[0]
        );
        // Far past the limit: saturated.
        let r = answer(&mut core, &state(1, &[40.0, 0.0], 0));
        assert_eq!(r.u[0], 0.5);
        let r = answer(&mut core, &state(2, &[-40.0, 0.0], 0));
        assert_eq!(r.u[0], -0.5);
    }

    fn answer(core: &mut ControllerCore, s: &StateMsg) -> Reply {
        core.observe_session(s.session, s.header.step);
        match core.on_state(s) {
            StateDecision::Answer(r) => r,
            other => panic!("expected an answer, got {other:?}"),
        }
    }

    #[test]
    fn gains_apply_from_their_scheduled_step_and_the_learned_one_ends_the_run() {
        let mut core = ControllerCore::new(1e6, 1e6);
        let r = answer(&mut core, &state(0, &[1.0, 2.0], 0));
        assert_eq!(r.flags, INPUT_FLAG_NO_GAIN, "no gain yet: u = 0");
        assert_eq!(r.u[0], 0.0);
        assert_eq!(core.steps_without_gain, 1);
        assert_eq!(
            core.on_gain(&gain(1, GAIN_KIND_EXPLORATION, 2, &[1.0, 0.0]), 7),
            Ok(true)
        );
        assert_eq!(
            core.on_gain(&gain(1, GAIN_KIND_EXPLORATION, 2, &[1.0, 0.0]), 8),
            Ok(false),
            "a replay"
        );
        assert_eq!(
            core.on_gain(&gain(2, GAIN_KIND_LEARNED, 4, &[0.0, -1.0]), 9),
            Ok(true)
        );
        assert_eq!(
            answer(&mut core, &state(1, &[1.0, 2.0], 0)).gain_id,
            0,
            "not before step 2"
        );
        let r = answer(&mut core, &state(2, &[3.0, 2.0], 0));
        assert_eq!((r.gain_id, r.u[0], r.episode), (1, 3.0, 0));
        let r = answer(&mut core, &state(4, &[3.0, 2.0], 0));
        assert_eq!((r.gain_id, r.u[0]), (2, -2.0));
        assert_ne!(r.flags & INPUT_FLAG_LEARNED, 0);
        assert_eq!(r.episode, u32::MAX);
        assert!(core.switches.iter().all(|s| s.on_schedule));
        assert_eq!(core.learned_switch_at(4).map(|s| s.gain_id), Some(2));
        // settle_steps = 3 after the switch at step 4: FINAL at step 7.
        assert!(!answer(&mut core, &state(6, &[0.1, 0.1], 0)).is_final());
        assert!(answer(&mut core, &state(7, &[0.1, 0.1], 0)).is_final());
        assert_eq!(core.final_step, Some(7));
    }

    #[test]
    fn a_switch_whose_step_was_never_seen_is_late_not_on_schedule() {
        let mut core = ControllerCore::new(1e6, 1e6);
        answer(&mut core, &state(5, &[1.0, 1.0], 0));
        core.on_gain(&gain(1, GAIN_KIND_EXPLORATION, 5, &[1.0, 1.0]), 0)
            .unwrap();
        answer(&mut core, &state(6, &[1.0, 1.0], 0));
        assert_eq!(core.switches[0].applied_step, 6);
        assert!(
            !core.switches[0].on_schedule,
            "step 5 was answered with the old gain"
        );
    }

    #[test]
    fn bounds_stop_the_run_with_a_final_zero_input() {
        let mut core = ControllerCore::new(10.0, 5.0);
        core.observe_session(SESSION, 0);
        match core.on_state(&state(0, &[20.0, 0.0], 0)) {
            StateDecision::Diverge { reason, reply } => {
                assert!(reason.contains("safety bound"), "{reason}");
                assert!(reply.is_final() && reply.u[0] == 0.0);
            }
            other => panic!("{other:?}"),
        }
        let mut core = ControllerCore::new(10.0, 5.0);
        core.on_gain(&gain(1, GAIN_KIND_EXPLORATION, 0, &[1.0, 0.0]), 0)
            .unwrap();
        core.observe_session(SESSION, 0);
        match core.on_state(&state(0, &[6.0, 0.0], 0)) {
            StateDecision::Diverge { reason, reply } => {
                assert!(reason.contains("input bound"), "{reason}");
                assert!(reply.is_final() && reply.u[0] == 0.0 && reply.gain_id == 0);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn repeated_steps_are_refused_and_stop_ends_the_run() {
        let mut core = ControllerCore::new(1e6, 1e6);
        answer(&mut core, &state(3, &[1.0, 1.0], 0));
        core.observe_session(SESSION, 3);
        assert!(matches!(
            core.on_state(&state(3, &[1.0, 1.0], 0)),
            StateDecision::Refuse {
                kind: "step_not_increasing",
                ..
            }
        ));
        assert!(matches!(
            core.on_state(&state(2, &[f64::NAN, 1.0], 0)),
            StateDecision::Refuse {
                kind: "invalid_state",
                ..
            }
        ));
        assert_eq!(core.rejected_states, 2);
        assert_eq!(
            core.on_state(&state(3, &[0.0, 0.0], STATE_FLAG_STOP)),
            StateDecision::Finished,
            "STOP may repeat the last step"
        );
    }

    #[test]
    fn a_new_plant_session_drops_the_old_sessions_pending_gains() {
        let mut core = ControllerCore::new(1e6, 1e6);
        answer(&mut core, &state(0, &[1.0, 1.0], 0));
        core.on_gain(&gain(1, GAIN_KIND_EXPLORATION, 50, &[1.0, 1.0]), 0)
            .unwrap();
        let mut s = state(0, &[1.0, 1.0], 0);
        s.session = 99;
        let change = core.observe_session(s.session, 0);
        assert_eq!(
            change,
            Some(SessionChange {
                old: SESSION,
                new: 99,
                step: 0
            })
        );
        assert_eq!(core.plant_restarts, 1);
        assert_eq!(core.pending_gains(), 0);
        // Step 0 again is fine: a new session counts from scratch.
        assert!(matches!(core.on_state(&s), StateDecision::Answer(_)));
        assert_eq!(
            core.on_gain(&gain(2, GAIN_KIND_EXPLORATION, 9, &[1.0, 1.0]), 0),
            Ok(false),
            "old session"
        );
    }

    #[test]
    fn gains_of_other_dimensions_are_refused() {
        let mut core = ControllerCore::new(1e6, 1e6);
        let wrong = GainMsg::new(
            Header::new(3, 1, 0, 5, 0),
            1,
            GAIN_KIND_EXPLORATION,
            0,
            0,
            SESSION,
            &[1.0; 3],
        );
        assert_eq!(core.on_gain(&wrong, 0), Ok(true), "dimensions unknown yet");
        answer(&mut core, &state(0, &[1.0, 1.0], 0));
        assert_eq!(core.rejected_gains, 1, "dropped at the first state");
        assert!(core.on_gain(&wrong, 0).is_err(), "now known: refused");
    }

    #[test]
    fn small_and_dense_kernels_agree() {
        let l: Vec<f64> = (0..12).map(|i| i as f64 * 0.25 - 1.0).collect(); // 3 x 4
        let x = [1.0, -2.0, 0.5, 3.0];
        let small = GainKernel::glam(&l, 4, 3);
        let dense = GainKernel::Dense {
            l: l.clone(),
            p: 4,
            r: 3,
        };
        let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
        small.apply(&x, &mut a);
        dense.apply(&x, &mut b);
        assert!(matches!(small, GainKernel::Small { .. }));
        for i in 0..3 {
            let want: f64 = (0..4).map(|j| l[i * 4 + j] * x[j]).sum();
            assert!((a[i] - want).abs() < 1e-12 && (b[i] - want).abs() < 1e-12);
        }
    }
}
