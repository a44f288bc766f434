//! A plant of your own in a few lines: implement [`Plant`] (or pass a
//! closure to [`run_plant`]) and [`run`] does everything docs/PROTOCOL.md
//! asks of a plant process:
//!
//! - opens the loop's services ([`crate::transport`], the protocol's
//!   settings) and waits for a controller and an estimator;
//! - ticks on an absolute grid (sleep, then spin to the tick), publishes
//!   `x(t)` with a new random session per run and notifies `state.event`;
//! - collects `u(t)` until the deadline `tick + period - min(period/10,
//!   20 us)` (spin briefly, then ppoll on `input.event`), applies the miss
//!   policy after a miss and flags it on the next state;
//! - accounts every step ([`StepLatencies`]: on time, late, censored) and
//!   publishes it on the telemetry service (protocol 2);
//! - after an input flagged FINAL: applies it, publishes the telemetry of
//!   every step, one state flagged STOP, stays until the controller left
//!   (at most [`PlantConfig::linger`]) and returns a [`PlantRun`];
//! - on SIGINT/SIGTERM goes silent (no STOP), so the service continues
//!   with the next start of the plant (a new session).
//!
//! It is the one fixed-rate plant loop of the library: the built-in plant
//! ([`crate::roles::plant`]) is a [`Plant`] run by [`run`] too, with its
//! own settings ([`PlantConfig::wait`], `safety_bound`, `on_signal`, ...)
//! and what it adds to the loop heard through [`Plant::observe`]. The
//! loop's decisions are pure and unit-tested: [`StepInputs`] (which input
//! is `u(t)`), [`overrun_ticks`], [`apply_miss_policy`], [`end_of_step`].
//!
//! ```no_run
//! use stabilizer::plant_api::{run_plant, PlantConfig};
//! let cfg = PlantConfig::new("lab", 400.0);
//! let run = run_plant(1, 1, vec![0.0], |x, u| vec![1.1 * x[0] + u[0]], &cfg)?;
//! println!("{:?} after {} steps", run.outcome, run.steps);
//! # Ok::<(), stabilizer::plant_api::PlantApiError>(())
//! ```

use std::time::{Duration, Instant};

use crate::clock::{now_ns, set_timer_slack_ns, sleep_until_ns, spin_until_ns};
use crate::config::{MissPolicy, Overrun};
use crate::fallback::FallbackGains;
use crate::latency::{Resolved, StepCounts, StepLatencies, StepLatencyReport};
use crate::protocol::{
    Header, INPUT_FLAG_FINAL, INPUT_FLAG_LEARNED, InputMsg, LimitsMsg, MIN_PROTOCOL_VERSION,
    PROTOCOL_VERSION, STATE_FLAG_FALLBACK_INPUT, STATE_FLAG_MISSED_INPUT, STATE_FLAG_STOP,
    StateMsg, TelemetryMsg, max_dims,
};
use crate::report::{LatencyHistogram, LatencySummary};
use crate::transport::{
    GainReader, InputReader, LimitsWriter, Listener, Notifier, Publisher, Role, StateWriter,
    Transport, TransportError,
};
use crate::wait::{InputAction, InputWaiter};

/// A plant: its dimensions, its initial state, and one step.
pub trait Plant {
    /// `(p, r)`: states and inputs, 1..=4096 and 1..=512 (protocol 3;
    /// 1..=16 each for protocols 1 and 2).
    fn dims(&self) -> (usize, usize);
    /// `x(0)`.
    fn initial_state(&mut self) -> Vec<f64>;
    /// Applies `u` (r values) to the state `x` (p values) for one step;
    /// returns `x(t+1)` (p values). Noise is the plant's own business.
    fn step(&mut self, x: &[f64], u: &[f64]) -> Vec<f64>;
    /// Called before the state of `step` is published (for test plants
    /// that misbehave on purpose): what to do at this tick.
    fn before_tick(&mut self, _step: u64) -> BeforeTick {
        BeforeTick::Publish
    }
    /// Called with the state sample about to be published (test plants may
    /// corrupt it); returns how many times to publish it (normally 1).
    fn tamper(&mut self, _msg: &mut StateMsg) -> usize {
        1
    }
    /// What the runner did (for recorders, metrics and logs; the built-in
    /// plant records its CSV and settle metrics here). Ignored by default.
    fn observe(&mut self, _event: &Event<'_>) {}
    /// Checked after every step: `Some(code)` ends the run as the plant's
    /// own termination (it fell, it left its limits): the runner publishes
    /// the state with STOP and TERMINATED flags and reason `code` (0: the
    /// plant's own reason, `j + 1`: state coordinate `j` crossed its
    /// limit; docs/PROTOCOL.md) and returns [`PlantOutcome::Terminated`].
    /// The service then reports `plant_terminated`, never stabilized.
    fn terminated(&mut self, _x: &[f64]) -> Option<u16> {
        None
    }
}

/// What the runner tells [`Plant::observe`].
#[derive(Debug, Clone, PartialEq)]
pub enum Event<'a> {
    /// The peers are there: this run's session, and when its first tick is.
    Started { session: u64, first_tick_ns: u64 },
    /// A step is decided and the plant is about to step: the state `x(t)`,
    /// the input `u` it gets, and where `u` came from. `time_ns` is when
    /// `x(t)` was published (a skipped tick: when it was due).
    Step {
        step: u64,
        time_ns: u64,
        x: &'a [f64],
        u: &'a [f64],
        input: StepInput,
    },
    /// The plant was descheduled past `count` whole ticks (overrun `skip`):
    /// they are stepped unpublished from `first_step` on.
    Skipped { first_step: u64, count: u64 },
    /// An input was refused (counted in [`PlantRun::rejected_inputs`]).
    Refused { input_step: u64, reason: Refusal },
    /// An input of an earlier step that matched no missed step (a
    /// duplicate), discarded (counted in [`PlantRun::stale_inputs`]).
    Stale { input_step: u64 },
}

/// Where a step's input came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepInput {
    /// `u(t)` arrived before the deadline.
    OnTime {
        gain_id: u64,
        episode: u32,
        latency_ns: u64,
        /// The input carried the learned gain (`INPUT_FLAG_LEARNED`).
        learned: bool,
    },
    /// No `u(t)` by the deadline: the miss policy's input.
    Missed,
    /// No `u(t)` by the deadline, served by the plant itself under gain
    /// `gain_id` in force (miss policy `gain`): still a miss.
    Fallback { gain_id: u64 },
    /// A tick passed over after a stall (overrun `skip`), not published.
    Skipped,
}

/// Why an input was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum Refusal {
    /// It failed validation (the protocol error, as text).
    Invalid(String),
    /// It is for a step after the current one (`now`).
    Future { now: u64 },
}

/// What SIGINT/SIGTERM does to a running plant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnSignal {
    /// Go silent (no STOP): the service continues with the next start of
    /// the plant, a new session. External plants.
    GoSilent,
    /// Publish the telemetry and a STOP state, so the service ends too
    /// (the built-in plant, which the launcher stops with the run).
    PublishStop,
}

/// What [`Plant::before_tick`] asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BeforeTick {
    /// Publish as usual.
    Publish,
    /// Advance the step counter by this many first (never published: lost samples).
    SkipSteps(u64),
    /// Stay silent this long, then go on from a new tick grid.
    Pause(Duration),
}

/// How the plant runs.
#[derive(Debug, Clone)]
pub struct PlantConfig {
    pub loop_name: String,
    pub rate_hz: f64,
    /// The protocol version spoken: 3 (payloads sized by the plant), 2
    /// (16 slots, telemetry) or 1 (16 slots, no telemetry; old plants).
    pub protocol: u32,
    pub miss_policy: MissPolicy,
    /// After a stall past whole ticks: publish the owed ticks back to back
    /// (`CatchUp`, the default, as the built-in plant) or step through them
    /// unpublished with the miss policy's input (`Skip`, counted).
    pub overrun: Overrun,
    /// How long to wait for a controller and an estimator.
    pub connect_timeout: Duration,
    /// Stop (with a STOP state) after this many steps regardless.
    pub max_steps: Option<u64>,
    /// Stop when no controller has been connected this long.
    pub controller_timeout: Duration,
    /// After STOP, stay until the controller left, at most this long.
    pub linger: Duration,
    /// How to wait for `u(t)`, and whether each state is notified.
    pub wait: InputWaiter,
    /// Sleep until this long before each tick, then spin to it.
    pub wake_margin_ns: u64,
    /// State subscribers to wait for before the first tick (controller
    /// and estimator: 2).
    pub min_subscribers: usize,
    /// Stop as diverged (with a STOP of zeros) when `||x||` exceeds this;
    /// a non-finite state always does.
    pub safety_bound: f64,
    /// What SIGINT/SIGTERM does.
    pub on_signal: OnSignal,
    /// `--rt`'s setup so far ([`crate::clock::realtime_setup`]): a memory
    /// lock it left pending is finished once the plant's ports are open
    /// and its peers connected; the result is in [`PlantRun::rt`].
    pub rt: Option<crate::clock::RtSetup>,
    /// The plant's limits in its own units (0 or an empty list: none),
    /// announced to the controller and the estimator before the first
    /// state (protocol 3): exploration stays inside the state limits and
    /// the controller saturates at the input limits, unless the service's
    /// own `[limits]` say otherwise (they win).
    pub limits: crate::learn::Limits,
    /// The input limits the fallback (miss policy `gain`) clips to, when
    /// they are not the announced `limits`: the built-in plant's are the
    /// service's `[limits]`, which the controller clips to (it announces
    /// none). `None`: `limits`.
    pub fallback_limits: Option<crate::learn::Limits>,
}

impl PlantConfig {
    /// Protocol 3, miss policy `gain`, 60 s to connect, no step limit, a
    /// controller and an estimator, silent on a signal.
    pub fn new(loop_name: &str, rate_hz: f64) -> Self {
        PlantConfig {
            loop_name: loop_name.to_string(),
            rate_hz,
            protocol: PROTOCOL_VERSION,
            miss_policy: MissPolicy::Gain,
            overrun: Overrun::CatchUp,
            connect_timeout: Duration::from_secs(60),
            max_steps: None,
            controller_timeout: Duration::from_secs(2),
            linger: Duration::from_secs(1),
            wait: InputWaiter::external(),
            wake_margin_ns: 150_000,
            min_subscribers: 2,
            safety_bound: f64::INFINITY,
            on_signal: OnSignal::GoSilent,
            rt: None,
            limits: crate::learn::Limits::default(),
            fallback_limits: None,
        }
    }
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlantOutcome {
    /// An input flagged FINAL ended the run.
    Finished,
    /// [`PlantConfig::max_steps`] reached.
    MaxSteps,
    /// The plant returned a non-finite state (a STOP with zeros was sent).
    Diverged,
    /// SIGINT/SIGTERM: went silent, or published STOP
    /// ([`OnSignal::PublishStop`]).
    Interrupted,
    /// No controller for [`PlantConfig::controller_timeout`] (a
    /// `Duration::MAX` timeout never ends a run).
    ControllerGone,
    /// The plant ended the run itself ([`Plant::terminated`], reason code
    /// `code`); a terminated STOP state was sent.
    Terminated { code: u16 },
}

/// What happened in one run.
#[derive(Debug, Clone)]
pub struct PlantRun {
    pub outcome: PlantOutcome,
    /// Steps taken (published or skipped).
    pub steps: u64,
    pub session: u64,
    pub deadline_misses: u64,
    /// On time, late and censored steps (one per published state).
    pub counts: StepCounts,
    pub skipped_ticks: u64,
    /// Missed steps (published or skipped) whose input the plant computed
    /// itself under the gain in force (miss policy `gain`).
    pub fallback_steps: u64,
    /// Gain messages the fallback refused (wrong size, non-finite).
    pub fallback_refused_gains: u64,
    pub rejected_inputs: u64,
    /// Inputs of earlier steps that matched no missed step, discarded.
    pub stale_inputs: u64,
    /// Every published state's latency, by kind.
    pub step_latency: StepLatencyReport,
    /// (latency_ns, cumulative fraction) of every step.
    pub latency_cdf: Vec<(u64, f64)>,
    /// Actual minus scheduled tick time.
    pub tick_jitter_ns: LatencySummary,
    /// CLOCK_MONOTONIC time of the first tick (0 if none).
    pub start_ns: u64,
    /// Dead iceoryx2 nodes cleaned up when the plant joined the loop.
    pub cleaned_dead_nodes: u64,
    /// The last state (zeros if it was not finite).
    pub final_state: Vec<f64>,
    /// [`PlantConfig::rt`] with its memory lock finished.
    pub rt: Option<crate::clock::RtSetup>,
}

/// Why the plant could not run; every message says what to do.
#[derive(Debug, thiserror::Error)]
pub enum PlantApiError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(
        "no controller and estimator on loop `{loop_name}` within {secs:.0} s (input publishers: {publishers}, state subscribers: {subscribers} of {needed}); start `stabilizer run --plant external --loop {loop_name}` first, or raise connect_timeout"
    )]
    NoPeers {
        loop_name: String,
        secs: f64,
        publishers: usize,
        subscribers: usize,
        needed: usize,
    },
    #[error(
        "dimensions p = {p}, r = {r} are out of range: protocol {protocol} carries 1..={} states and 1..={} inputs{}",
        max_dims(*protocol).0,
        max_dims(*protocol).1,
        if *protocol < 3 { " (protocol 3 carries up to 4096 and 512)" } else { "" }
    )]
    Dimensions { p: usize, r: usize, protocol: u32 },
    #[error(
        "the plant returned {got} state values at step {step}; it must return p = {p}: check its step function"
    )]
    StateLength { step: u64, got: usize, p: usize },
    #[error("protocol {0} is not spoken: use {MIN_PROTOCOL_VERSION} to {PROTOCOL_VERSION}")]
    Protocol(u32),
    #[error("the plant's limits: {0}")]
    Limits(String),
    #[error("rate {0} Hz is not a positive tick rate: use e.g. 400")]
    Rate(f64),
}

/// What a received input means for the current step (pure; see [`classify_input`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputVerdict {
    /// u(step), before the deadline: apply it.
    OnTime,
    /// u(step), but seen after the deadline: a miss with its true latency.
    LateForCurrent,
    /// An input of an earlier step (late for a missed step, or stale).
    Past(u64),
    /// An input of a later step: refused.
    Future,
}

/// The deadline of the tick at `tick_ns`: `tick + period - min(period/10, 20 us)`.
pub fn deadline_ns(tick_ns: u64, period_ns: u64) -> u64 {
    tick_ns + period_ns - (period_ns / 10).min(20_000)
}

/// Classifies an input for step `input_step` received at `recv_ns` while
/// the plant is at `step` with deadline `deadline`.
pub fn classify_input(step: u64, deadline: u64, input_step: u64, recv_ns: u64) -> InputVerdict {
    use std::cmp::Ordering::*;
    match input_step.cmp(&step) {
        Equal if recv_ns <= deadline => InputVerdict::OnTime,
        Equal => InputVerdict::LateForCurrent,
        Less => InputVerdict::Past(input_step),
        Greater => InputVerdict::Future,
    }
}

/// The telemetry samples of `resolved` (drained): `resolved_steps` counts
/// up to `total`, the steps resolved so far this session.
pub fn telemetry_samples(
    resolved: &mut Vec<Resolved>,
    total: u64,
    (version, p, r): (u32, usize, usize),
    session: u64,
    skipped_ticks: u64,
    now: u64,
) -> Vec<TelemetryMsg> {
    let first = total + 1 - resolved.len() as u64;
    resolved
        .drain(..)
        .enumerate()
        .map(|(i, res)| {
            TelemetryMsg::new(
                Header::with_version(version, p, r, res.step, now, 0),
                session,
                res.latency_ns,
                res.status.code(),
                first + i as u64,
                skipped_ticks,
            )
        })
        .collect()
}

/// A random nonzero id for this plant run (time and pid mixed).
pub fn new_session_id() -> u64 {
    crate::math::splitmix64(now_ns() ^ (u64::from(std::process::id()) << 32)) | 1
}

/// Runs the closure plant `step(x, u) -> x(t+1)` from `x0`; see [`run`].
pub fn run_plant<F>(
    p: usize,
    r: usize,
    x0: Vec<f64>,
    step: F,
    cfg: &PlantConfig,
) -> Result<PlantRun, PlantApiError>
where
    F: FnMut(&[f64], &[f64]) -> Vec<f64>,
{
    struct Closure<F> {
        dims: (usize, usize),
        x0: Vec<f64>,
        f: F,
    }
    impl<F: FnMut(&[f64], &[f64]) -> Vec<f64>> Plant for Closure<F> {
        fn dims(&self) -> (usize, usize) {
            self.dims
        }
        fn initial_state(&mut self) -> Vec<f64> {
            self.x0.clone()
        }
        fn step(&mut self, x: &[f64], u: &[f64]) -> Vec<f64> {
            (self.f)(x, u)
        }
    }
    run(
        &mut Closure {
            dims: (p, r),
            x0,
            f: step,
        },
        cfg,
    )
}

fn checked_state(x: Vec<f64>, p: usize, step: u64) -> Result<Vec<f64>, PlantApiError> {
    if x.len() != p {
        return Err(PlantApiError::StateLength {
            step,
            got: x.len(),
            p,
        });
    }
    Ok(x)
}

/// How many whole ticks have passed unpublished at `now` for the tick due
/// at `tick` (pure): 0 unless the overrun policy is `skip`.
pub fn overrun_ticks(overrun: Overrun, now: u64, tick: u64, period: u64) -> u64 {
    match overrun {
        Overrun::Skip => now.saturating_sub(tick) / period.max(1),
        Overrun::CatchUp => 0,
    }
}

/// The miss policy's input after a step without `u(t)`: the last input
/// (`hold`) or zero (`zero`). (`gain` computes `L x` with the gain in
/// force, [`crate::fallback::FallbackGains::input`]; without a schedule it
/// holds.)
pub fn apply_miss_policy(policy: MissPolicy, u: &mut [f64]) {
    if policy == MissPolicy::Zero {
        u.iter_mut().for_each(|v| *v = 0.0);
    }
}

/// Whether the run ends after a step that left the state `x` (pure), and
/// how: divergence (a non-finite state, or `||x||` above `safety_bound`)
/// first, then an input flagged FINAL, a signal, the step limit.
pub fn end_of_step(
    x: &[f64],
    safety_bound: f64,
    final_seen: bool,
    signal: bool,
    steps: u64,
    max_steps: Option<u64>,
) -> Option<PlantOutcome> {
    let n = crate::math::norm2(x);
    if !x.iter().all(|v| v.is_finite()) || n.is_nan() || n > safety_bound {
        Some(PlantOutcome::Diverged)
    } else if final_seen {
        Some(PlantOutcome::Finished)
    } else if signal {
        Some(PlantOutcome::Interrupted)
    } else if max_steps.is_some_and(|m| steps >= m) {
        Some(PlantOutcome::MaxSteps)
    } else {
        None
    }
}

/// One step's inputs as they are received (pure): which one is `u(t)`,
/// whether `u(t)` came after the deadline, whether any input up to this
/// step asked to end the run (FINAL, however late it comes).
#[derive(Debug, Clone)]
pub struct StepInputs {
    step: u64,
    deadline: u64,
    dims: (usize, usize),
    on_time: Option<(u64, InputMsg)>,
    late_arrival: Option<u64>,
    final_seen: bool,
}

/// What became of one received input ([`StepInputs::offer`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Received {
    /// `u(t)` before the deadline: it is applied.
    OnTime,
    /// `u(t)` after the deadline: a miss, with this true arrival.
    LateForCurrent,
    /// An input of this earlier step (late for a missed step, or stale).
    Past(u64),
    /// Refused.
    Refused(Refusal),
}

impl StepInputs {
    /// The inputs of `step` (deadline `deadline`) of a `dims` = (p, r) plant.
    pub fn new(step: u64, deadline: u64, dims: (usize, usize)) -> Self {
        StepInputs {
            step,
            deadline,
            dims,
            on_time: None,
            late_arrival: None,
            final_seen: false,
        }
    }

    /// An input received at `recv`.
    pub fn offer(&mut self, msg: &InputMsg, recv: u64) -> Received {
        if let Err(e) = msg.validate(Some(self.dims)) {
            return Received::Refused(Refusal::Invalid(e.to_string()));
        }
        if msg.header.step <= self.step && msg.header.flags & INPUT_FLAG_FINAL != 0 {
            self.final_seen = true;
        }
        match classify_input(self.step, self.deadline, msg.header.step, recv) {
            InputVerdict::OnTime => {
                self.on_time = Some((recv, msg.clone()));
                Received::OnTime
            }
            InputVerdict::LateForCurrent => {
                self.late_arrival = Some(recv);
                Received::LateForCurrent
            }
            InputVerdict::Past(s) => Received::Past(s),
            InputVerdict::Future => Received::Refused(Refusal::Future { now: self.step }),
        }
    }

    /// Whether `u(t)` has been seen (on time or late): waiting is over.
    pub fn decided(&self) -> bool {
        self.on_time.is_some() || self.late_arrival.is_some()
    }

    /// Whether an input up to this step carried FINAL.
    pub fn final_seen(&self) -> bool {
        self.final_seen
    }

    /// `u(t)` with its arrival time, if it came on time.
    pub fn on_time(&self) -> Option<&(u64, InputMsg)> {
        self.on_time.as_ref()
    }

    /// When `u(t)` arrived after the deadline, if it did.
    pub fn late_arrival(&self) -> Option<u64> {
        self.late_arrival
    }
}

/// The limits to announce (each list empty or of the plant's length,
/// padded to it with zeros), or `None` when there are none.
fn announced_limits(
    cfg: &PlantConfig,
    p: usize,
    r: usize,
) -> Result<Option<LimitsMsg>, PlantApiError> {
    let l = &cfg.limits;
    l.check_values().map_err(PlantApiError::Limits)?;
    for (what, v, n) in [("state", &l.state, p), ("input", &l.input, r)] {
        if !(v.is_empty() || v.len() == n) {
            return Err(PlantApiError::Limits(format!(
                "{} {what} limits for a plant of {n} {what}s: give one per {what} (0: none), or none",
                v.len()
            )));
        }
    }
    if l.is_empty() {
        return Ok(None);
    }
    if cfg.protocol < 3 {
        return Err(PlantApiError::Limits(format!(
            "protocol {} cannot announce limits (protocol 3 can); use protocol 3, or give the service `[limits]`",
            cfg.protocol
        )));
    }
    let pad = |v: &[f64], n: usize| {
        let mut v = v.to_vec();
        v.resize(n, 0.0);
        v
    };
    Ok(Some(LimitsMsg {
        header: Header::default(),
        session: 0,
        state: pad(&l.state, p),
        input: pad(&l.input, r),
    }))
}

/// The loop's ports on the transport.
struct Ports {
    transport: Transport,
    state: StateWriter,
    limits: Option<LimitsWriter>,
    telemetry: Option<Publisher<TelemetryMsg>>,
    input: InputReader,
    /// The estimator's gains, for miss policy `gain`.
    gains: Option<GainReader>,
    notifier: Notifier,
    listener: Listener,
}

impl Ports {
    fn open(cfg: &PlantConfig, (p, r): (usize, usize)) -> Result<Self, PlantApiError> {
        let transport = Transport::open(&cfg.loop_name, Role::Plant)?;
        Ok(Ports {
            state: transport.state_publisher(cfg.protocol, p)?,
            limits: if cfg.protocol >= 3 && !cfg.limits.is_empty() {
                Some(transport.limits_publisher(p + r)?)
            } else {
                None
            },
            telemetry: if cfg.protocol >= 2 {
                Some(transport.telemetry_publisher()?)
            } else {
                None
            },
            input: transport.input_subscriber(Some(cfg.protocol))?,
            gains: if cfg.miss_policy == MissPolicy::Gain {
                Some(transport.gain_subscriber()?)
            } else {
                None
            },
            notifier: transport.state_notifier()?,
            listener: transport.input_listener()?,
            transport,
        })
    }

    /// Waits for a controller and `min_subscribers` state subscribers;
    /// `false` if a signal came first.
    fn wait_for_peers(&self, cfg: &PlantConfig) -> Result<bool, PlantApiError> {
        let t = &self.transport;
        let give_up = Instant::now() + cfg.connect_timeout;
        let v = cfg.protocol;
        while t.input_publishers_of(v) < 1 || t.state_subscribers_of(v) < cfg.min_subscribers {
            if Instant::now() > give_up {
                return Err(PlantApiError::NoPeers {
                    loop_name: cfg.loop_name.clone(),
                    secs: cfg.connect_timeout.as_secs_f64(),
                    publishers: t.input_publishers_of(v),
                    subscribers: t.state_subscribers_of(v),
                    needed: cfg.min_subscribers,
                });
            }
            if !t.sleep(Duration::from_millis(5)) {
                return Ok(false);
            }
        }
        Ok(true)
    }
}

/// The step accounting of one run: every published state's latency, the
/// telemetry still to send, the run's counters.
struct Accounts {
    steps: StepLatencies,
    resolved: Vec<Resolved>,
    jitter: LatencyHistogram,
    run: PlantRun,
}

impl Accounts {
    fn new(cfg: &PlantConfig, cleaned_dead_nodes: u64) -> Self {
        Accounts {
            steps: StepLatencies::new(),
            resolved: Vec::with_capacity(crate::latency::MAX_PENDING + 1),
            jitter: LatencyHistogram::new(),
            run: PlantRun {
                outcome: PlantOutcome::Interrupted,
                steps: 0,
                session: 0,
                deadline_misses: 0,
                counts: StepCounts::default(),
                skipped_ticks: 0,
                fallback_steps: 0,
                fallback_refused_gains: 0,
                rejected_inputs: 0,
                stale_inputs: 0,
                step_latency: StepLatencyReport::default(),
                latency_cdf: Vec::new(),
                tick_jitter_ns: LatencySummary::default(),
                start_ns: 0,
                cleaned_dead_nodes,
                final_state: Vec::new(),
                rt: cfg.rt.clone(),
            },
        }
    }
}

/// What the tick loop carries from one tick to the next.
struct Ticker {
    dims: (usize, usize),
    session: u64,
    period: u64,
    /// The time of tick 0 of the grid (moved by a pause).
    t0: u64,
    /// The next tick of the grid.
    tick_index: u64,
    /// The step of the next state.
    step: u64,
    x: Vec<f64>,
    /// The input held (the last one applied, or the miss policy's).
    u: Vec<f64>,
    /// The gain id of the input applied last (0: none).
    applied: u64,
    /// The last step had no input in time (the next state says so).
    missed: bool,
    /// ... and the plant applied the gain in force itself (`applied`).
    fell_back: bool,
    /// Miss policy `gain`: the gain schedule.
    fallback: Option<FallbackGains>,
    controller_gone_since: Option<Instant>,
    /// [`WARM_ENV`] = 1: warm the ports shortly before each tick.
    warm: bool,
}

/// `STABILIZER_WARM=1`: the plant touches its loaned state sample and its
/// input queue [`WARM_BEFORE_TICK_NS`] before each tick (a trial of the
/// latency bench; BENCHMARKS.md says what it measured).
pub const WARM_ENV: &str = "STABILIZER_WARM";

/// How long before the tick the warm-up runs.
pub const WARM_BEFORE_TICK_NS: u64 = 10_000;

impl Ticker {
    /// Steps through whole ticks the process was descheduled past, with
    /// the miss policy's input, unpublished, keeping the grid (counted);
    /// then waits for the next tick. Returns its time.
    fn next_tick(
        &mut self,
        plant: &mut dyn Plant,
        ports: &Ports,
        cfg: &PlantConfig,
        acct: &mut Accounts,
    ) -> Result<u64, PlantApiError> {
        let mut tick = self.t0 + self.tick_index * self.period;
        let passed = overrun_ticks(cfg.overrun, now_ns(), tick, self.period);
        if passed > 0 {
            plant.observe(&Event::Skipped {
                first_step: self.step,
                count: passed,
            });
            apply_miss_policy(cfg.miss_policy, &mut self.u);
            self.take_gains(ports, acct)?;
            for i in 0..passed {
                let due = self.t0 + (self.tick_index + i) * self.period;
                self.fallback_input(cfg, acct);
                self.act(plant, due, StepInput::Skipped)?;
            }
            self.tick_index += passed;
            acct.run.skipped_ticks += passed;
            self.applied = 0;
            self.missed = true;
            self.fell_back = false; // the next state follows a gap
            tick = self.t0 + self.tick_index * self.period;
        }
        sleep_until_ns(tick.saturating_sub(cfg.wake_margin_ns));
        if cfg.wait.notifies_before_tick() {
            ports.notifier.notify()?;
        }
        if self.warm {
            // The trial of issue 28: touch what the step's sends and
            // receive use, shortly before the tick.
            spin_until_ns(tick.saturating_sub(WARM_BEFORE_TICK_NS));
            ports.state.warm();
            std::hint::black_box(ports.input.warm());
        }
        spin_until_ns(tick);
        acct.jitter.record(now_ns().saturating_sub(tick));
        self.tick_index += 1;
        match plant.before_tick(self.step) {
            BeforeTick::Publish => {}
            BeforeTick::SkipSteps(n) => self.step += n,
            BeforeTick::Pause(d) => {
                std::thread::sleep(d);
                self.t0 = now_ns();
                self.tick_index = 1;
                tick = self.t0;
            }
        }
        Ok(tick)
    }

    /// Publishes `x(t)` (as many copies as [`Plant::tamper`] says);
    /// returns the publication time.
    fn publish(
        &self,
        plant: &mut dyn Plant,
        ports: &Ports,
        cfg: &PlantConfig,
    ) -> Result<u64, PlantApiError> {
        let (p, r) = self.dims;
        let pub_ts = now_ns();
        let flags = match (self.missed, self.fell_back) {
            (false, _) => 0,
            (true, false) => STATE_FLAG_MISSED_INPUT,
            (true, true) => STATE_FLAG_MISSED_INPUT | STATE_FLAG_FALLBACK_INPUT,
        };
        let mut msg = StateMsg::new(
            Header::with_version(cfg.protocol, p, r, self.step, pub_ts, flags),
            self.period,
            self.applied,
            self.session,
            &self.x,
        );
        for _ in 0..plant.tamper(&mut msg) {
            ports.state.send(&msg)?;
        }
        if cfg.wait.notifies_each_state() {
            ports.notifier.notify()?;
        }
        Ok(pub_ts)
    }

    /// True once no controller has published for `controller_timeout`
    /// and none answered this step.
    fn controller_gone(&mut self, inputs: &StepInputs, ports: &Ports, cfg: &PlantConfig) -> bool {
        if inputs.on_time().is_none() && ports.transport.input_publishers_of(cfg.protocol) == 0 {
            self.controller_gone_since
                .get_or_insert_with(Instant::now)
                .elapsed()
                > cfg.controller_timeout
        } else {
            self.controller_gone_since = None;
            false
        }
    }

    /// The input of this step: the controller's if it came in time, else
    /// the miss policy's (the step counted as missed, a late arrival
    /// resolving its latency).
    fn decide_input(
        &mut self,
        inputs: &StepInputs,
        (pub_ts, deadline): (u64, u64),
        cfg: &PlantConfig,
        acct: &mut Accounts,
    ) -> StepInput {
        let step = self.step;
        match inputs.on_time() {
            Some((recv, m)) => {
                let latency_ns = recv - pub_ts;
                acct.steps.on_time(step, latency_ns, &mut acct.resolved);
                self.u.copy_from_slice(&m.u[..self.dims.1]);
                self.applied = m.gain_id;
                self.missed = false;
                self.fell_back = false;
                StepInput::OnTime {
                    gain_id: m.gain_id,
                    episode: m.episode,
                    latency_ns,
                    learned: m.header.flags & INPUT_FLAG_LEARNED != 0,
                }
            }
            None => {
                acct.run.deadline_misses += 1;
                acct.steps
                    .missed(step, pub_ts, deadline, &mut acct.resolved);
                if let Some(arrival) = inputs.late_arrival() {
                    acct.steps.late_input(step, arrival, &mut acct.resolved);
                }
                apply_miss_policy(cfg.miss_policy, &mut self.u);
                self.applied = self.fallback_input(cfg, acct).unwrap_or(0);
                self.fell_back = self.applied != 0;
                self.missed = true;
                if self.fell_back {
                    StepInput::Fallback {
                        gain_id: self.applied,
                    }
                } else {
                    StepInput::Missed
                }
            }
        }
    }

    /// Miss policy `gain`: the input of this step computed by the plant
    /// itself, `L x + dither` with the gain in force (zero before the
    /// first), into `self.u`; returns the gain's id. `None` (and `u`
    /// untouched) under the other policies.
    fn fallback_input(&mut self, cfg: &PlantConfig, acct: &mut Accounts) -> Option<u64> {
        let f = self.fallback.as_mut()?;
        let limits = cfg.fallback_limits.as_ref().unwrap_or(&cfg.limits);
        let id = f.input(self.step, &self.x, limits, &mut self.u);
        if id.is_some() {
            acct.run.fallback_steps += 1;
        }
        id
    }

    /// Miss policy `gain`: takes every gain the estimator published since
    /// the last tick into the schedule (off the step's critical path).
    fn take_gains(&mut self, ports: &Ports, acct: &mut Accounts) -> Result<(), PlantApiError> {
        let (Some(reader), Some(f)) = (&ports.gains, self.fallback.as_mut()) else {
            return Ok(());
        };
        while let Some(g) = reader.receive()? {
            // A refused gain is counted (`fallback_refused_gains`); the
            // controller refuses and reports the same message.
            let _ = f.on_gain(&g);
        }
        acct.run.fallback_refused_gains = f.refused;
        Ok(())
    }

    /// Steps the plant with the input decided.
    fn act(
        &mut self,
        plant: &mut dyn Plant,
        time_ns: u64,
        input: StepInput,
    ) -> Result<(), PlantApiError> {
        plant.observe(&Event::Step {
            step: self.step,
            time_ns,
            x: &self.x,
            u: &self.u,
            input,
        });
        self.x = checked_state(plant.step(&self.x, &self.u), self.dims.0, self.step)?;
        self.step += 1;
        Ok(())
    }
}

/// Runs `plant` on loop `cfg.loop_name` until the service ends the run (see
/// the module docs). The loop of every tick: publish `x(t)`, receive
/// inputs until `u(t)` or the deadline, decide the input (on time or the
/// miss policy's), step the plant, report (telemetry, [`Plant::observe`]).
pub fn run(plant: &mut dyn Plant, cfg: &PlantConfig) -> Result<PlantRun, PlantApiError> {
    let (p, r) = plant.dims();
    if !(MIN_PROTOCOL_VERSION..=PROTOCOL_VERSION).contains(&cfg.protocol) {
        return Err(PlantApiError::Protocol(cfg.protocol));
    }
    let (max_p, max_r) = max_dims(cfg.protocol);
    if !(1..=max_p).contains(&p) || !(1..=max_r).contains(&r) {
        return Err(PlantApiError::Dimensions {
            p,
            r,
            protocol: cfg.protocol,
        });
    }
    if !(cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0) {
        return Err(PlantApiError::Rate(cfg.rate_hz));
    }
    let limits = announced_limits(cfg, p, r)?;
    let ports = Ports::open(cfg, (p, r))?;
    set_timer_slack_ns(1); // precise wake-ups
    let mut acct = Accounts::new(cfg, ports.transport.cleaned_dead_nodes());
    if !ports.wait_for_peers(cfg)? {
        acct.run.final_state = plant.initial_state();
        return Ok(acct.run);
    }
    // The plant's own segments are mapped; its peers' map as they connect
    // (a pending lock, under a finite memlock limit, leaves those unlocked).
    if let Some(rt) = acct.run.rt.as_mut() {
        crate::clock::finish_memory_lock(rt);
    }
    let period = ((1e9 / cfg.rate_hz) as u64).max(1);
    let mut s = Ticker {
        dims: (p, r),
        session: new_session_id(),
        period,
        t0: now_ns() + 2 * period.max(1_000_000),
        tick_index: 0,
        step: 0,
        x: checked_state(plant.initial_state(), p, 0)?,
        u: vec![0.0; r],
        applied: 0,
        missed: false,
        fell_back: false,
        fallback: None,
        controller_gone_since: None,
        warm: std::env::var_os(WARM_ENV).is_some_and(|v| v == "1"),
    };
    if cfg.miss_policy == MissPolicy::Gain {
        s.fallback = Some(FallbackGains::new(p, r, s.session));
    }
    acct.run.session = s.session;
    acct.run.start_ns = s.t0;
    if let (Some(w), Some(mut m)) = (&ports.limits, limits) {
        m.header = Header::with_version(cfg.protocol, p, r, 0, now_ns(), 0);
        m.session = s.session;
        w.send(&m)?;
    }
    plant.observe(&Event::Started {
        session: s.session,
        first_tick_ns: s.t0,
    });
    let mut probe = crate::probe::Probe::from_env(
        "plant",
        [
            "step",
            "tick_ns",
            "published_ns",
            "sent_ns",
            "input_sent_ns",
            "input_received_ns",
        ],
    );
    let outcome = loop {
        let tick = s.next_tick(plant, &ports, cfg, &mut acct)?;
        let pub_ts = s.publish(plant, &ports, cfg)?;
        let sent = if probe.is_some() { now_ns() } else { 0 };
        let deadline = deadline_ns(tick, period);
        let inputs = receive(
            &ports, plant, &cfg.wait, s.step, pub_ts, deadline, s.dims, &mut acct,
        )?;
        if let Some(probe) = probe.as_mut() {
            // input_sent_ns: the controller's clock read before its send
            // (the input's own timestamp); 0 and 0 for a missed step.
            let (recv, input_ts) = inputs
                .on_time()
                .map_or((0, 0), |(recv, m)| (*recv, m.header.timestamp_ns));
            probe.record([s.step, tick, pub_ts, sent, input_ts, recv]);
        }
        if s.controller_gone(&inputs, &ports, cfg) {
            break PlantOutcome::ControllerGone;
        }
        if inputs.on_time().is_none() {
            // A miss: the fallback needs every gain published by now (the
            // one due at this step came while the plant waited).
            s.take_gains(&ports, &mut acct)?;
        }
        let input = s.decide_input(&inputs, (pub_ts, deadline), cfg, &mut acct);
        s.act(plant, pub_ts, input)?;
        s.take_gains(&ports, &mut acct)?;
        send_telemetry(&ports, cfg.protocol, s.dims, s.session, &mut acct)?;
        if let Some(code) = plant.terminated(&s.x) {
            break PlantOutcome::Terminated { code };
        }
        let signal = ports.transport.stop_requested();
        if let Some(end) = end_of_step(
            &s.x,
            cfg.safety_bound,
            inputs.final_seen(),
            signal,
            s.step,
            cfg.max_steps,
        ) {
            break end;
        }
    };
    crate::probe::write_if_any("plant", &probe);
    finish(s, outcome, &ports, cfg, acct)
}

/// The end of a run: the telemetry of every step, then the STOP state
/// (unless the controller is gone, or a signal said not to), and the
/// report.
fn finish(
    mut s: Ticker,
    outcome: PlantOutcome,
    ports: &Ports,
    cfg: &PlantConfig,
    mut acct: Accounts,
) -> Result<PlantRun, PlantApiError> {
    let (p, r) = s.dims;
    // Pending steps will get no input now: their telemetry goes before
    // the STOP state, so the service has every step when it stops.
    acct.steps.finish(&mut acct.resolved);
    send_telemetry(ports, cfg.protocol, s.dims, s.session, &mut acct)?;
    if !s.x.iter().all(|v| v.is_finite()) {
        s.x = vec![0.0; p]; // the STOP state carries only finite values
    }
    let publish_stop = match outcome {
        PlantOutcome::ControllerGone => false,
        PlantOutcome::Interrupted => cfg.on_signal == OnSignal::PublishStop,
        _ => true,
    };
    if publish_stop {
        let flags = match outcome {
            PlantOutcome::Terminated { code } => crate::protocol::terminated_flags(code),
            _ => STATE_FLAG_STOP,
        };
        let stop = StateMsg::new(
            Header::with_version(cfg.protocol, p, r, s.step, now_ns(), flags),
            s.period,
            s.applied,
            s.session,
            &s.x,
        );
        ports.state.send(&stop)?;
        ports.notifier.notify()?;
        // Stay until the controller has read it and left (at most linger).
        let until = Instant::now() + cfg.linger;
        while ports.transport.input_publishers_of(cfg.protocol) > 0
            && Instant::now() < until
            && ports.transport.sleep(Duration::from_millis(10))
        {}
    }
    let mut run = acct.run;
    run.outcome = outcome;
    run.steps = s.step;
    run.counts = acct.steps.counts();
    run.step_latency = acct.steps.report();
    run.latency_cdf = acct.steps.cdf();
    run.tick_jitter_ns = acct.jitter.summary();
    run.final_state = s.x;
    Ok(run)
}

/// Receives inputs of step `step` until `u(t)` is seen or the deadline
/// passes, waiting as `waiter` says. Inputs of earlier steps resolve those
/// steps' late latencies; refused and stale inputs are counted and told
/// to the plant.
#[allow(clippy::too_many_arguments)]
fn receive(
    ports: &Ports,
    plant: &mut dyn Plant,
    waiter: &InputWaiter,
    step: u64,
    pub_ts: u64,
    deadline: u64,
    dims: (usize, usize),
    acct: &mut Accounts,
) -> Result<StepInputs, PlantApiError> {
    let mut inputs = StepInputs::new(step, deadline, dims);
    let mut msg = InputMsg::default();
    let mut wait = waiter.begin(pub_ts, deadline);
    loop {
        while ports.input.receive_into(&mut msg)? {
            let recv = now_ns();
            match inputs.offer(&msg, recv) {
                Received::OnTime | Received::LateForCurrent => return Ok(inputs),
                Received::Past(s) => {
                    if !acct.steps.late_input(s, recv, &mut acct.resolved) {
                        acct.run.stale_inputs += 1;
                        plant.observe(&Event::Stale { input_step: s });
                    }
                }
                Received::Refused(reason) => {
                    acct.run.rejected_inputs += 1;
                    plant.observe(&Event::Refused {
                        input_step: msg.header.step,
                        reason,
                    });
                }
            }
        }
        match wait.next(now_ns()) {
            InputAction::Expired => return Ok(inputs),
            InputAction::Spin => std::hint::spin_loop(),
            InputAction::WakeController => ports.notifier.notify()?,
            InputAction::BlockUntil(t) => {
                ports.listener.wait_until(t)?;
            }
        }
    }
}

/// Publishes the telemetry of the steps resolved since the last call
/// (protocol 2; nothing for protocol 1).
fn send_telemetry(
    ports: &Ports,
    version: u32,
    (p, r): (usize, usize),
    session: u64,
    acct: &mut Accounts,
) -> Result<(), PlantApiError> {
    let msgs = telemetry_samples(
        &mut acct.resolved,
        acct.steps.counts().total(),
        (version, p, r),
        session,
        acct.run.skipped_ticks,
        now_ns(),
    );
    if let Some(tp) = &ports.telemetry {
        for m in &msgs {
            tp.send(m)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::latency::StepStatus;

    #[test]
    fn the_deadline_leaves_a_tenth_of_the_period_up_to_20_us() {
        assert_eq!(deadline_ns(1_000, 2_500_000), 1_000 + 2_480_000);
        assert_eq!(deadline_ns(0, 100_000), 90_000);
    }

    #[test]
    fn inputs_are_classified_by_step_and_arrival() {
        assert_eq!(classify_input(5, 100, 5, 100), InputVerdict::OnTime);
        assert_eq!(classify_input(5, 100, 5, 101), InputVerdict::LateForCurrent);
        assert_eq!(classify_input(5, 100, 3, 50), InputVerdict::Past(3));
        assert_eq!(classify_input(5, 100, 6, 50), InputVerdict::Future);
    }

    #[test]
    fn telemetry_counts_resolved_steps_up_to_the_total() {
        let mut res = vec![
            Resolved {
                step: 7,
                latency_ns: 10,
                status: StepStatus::Censored,
            },
            Resolved {
                step: 8,
                latency_ns: 20,
                status: StepStatus::OnTime,
            },
        ];
        let msgs = telemetry_samples(&mut res, 9, (2, 3, 1), 42, 4, 99);
        assert!(res.is_empty());
        let got: Vec<_> = msgs
            .iter()
            .map(|m| (m.header.step, m.resolved_steps, m.status, m.skipped_ticks))
            .collect();
        assert_eq!(got, vec![(7, 8, 2, 4), (8, 9, 0, 4)]);
        assert!(msgs.iter().all(|m| m.validate(Some((3, 1))).is_ok()));
    }

    fn input(step: u64, flags: u32, u: f64) -> InputMsg {
        InputMsg::new(Header::new(2, 1, step, 0, flags), 0, 7, 3, &[u])
    }

    #[test]
    fn a_step_takes_its_own_input_and_hears_final_from_any_step_up_to_it() {
        let mut s = StepInputs::new(10, 1_000, (2, 1));
        assert_eq!(s.offer(&input(8, 0, 0.5), 100), Received::Past(8));
        assert!(!s.decided());
        assert_eq!(
            s.offer(&input(11, INPUT_FLAG_FINAL, 0.5), 100),
            Received::Refused(Refusal::Future { now: 10 }),
            "a future input is refused, and its FINAL does not count"
        );
        assert!(!s.final_seen());
        assert_eq!(
            s.offer(&input(9, INPUT_FLAG_FINAL, 0.5), 200),
            Received::Past(9)
        );
        assert!(s.final_seen(), "FINAL on a late input still ends the run");
        assert_eq!(s.offer(&input(10, 0, 0.25), 900), Received::OnTime);
        assert!(s.decided());
        let (recv, m) = s.on_time().cloned().unwrap();
        assert_eq!((recv, m.u[0], m.gain_id), (900, 0.25, 7));
        assert_eq!(s.late_arrival(), None);
    }

    #[test]
    fn an_input_after_the_deadline_is_a_miss_with_its_arrival_and_bad_ones_are_refused() {
        let mut s = StepInputs::new(10, 1_000, (2, 1));
        assert_eq!(s.offer(&input(10, 0, 0.5), 1_001), Received::LateForCurrent);
        assert!(s.decided() && s.on_time().is_none());
        assert_eq!(s.late_arrival(), Some(1_001));
        let mut s = StepInputs::new(10, 1_000, (2, 1));
        assert!(matches!(
            s.offer(&input(10, 0, f64::NAN), 10),
            Received::Refused(Refusal::Invalid(_))
        ));
        let wrong_dims = InputMsg::new(Header::new(3, 1, 10, 0, 0), 0, 1, 0, &[0.0]);
        assert!(matches!(
            s.offer(&wrong_dims, 10),
            Received::Refused(Refusal::Invalid(_))
        ));
        assert!(!s.decided());
    }

    #[test]
    fn only_the_skip_policy_passes_over_ticks_and_only_whole_ones() {
        assert_eq!(overrun_ticks(Overrun::Skip, 1_000, 1_000, 100), 0);
        assert_eq!(overrun_ticks(Overrun::Skip, 1_199, 1_000, 100), 1);
        assert_eq!(overrun_ticks(Overrun::Skip, 1_300, 1_000, 100), 3);
        assert_eq!(overrun_ticks(Overrun::Skip, 900, 1_000, 100), 0, "early");
        assert_eq!(overrun_ticks(Overrun::CatchUp, 9_000, 1_000, 100), 0);
    }

    #[test]
    fn the_miss_policy_holds_or_zeroes_the_input() {
        let mut u = vec![0.5, -1.0];
        apply_miss_policy(MissPolicy::Hold, &mut u);
        assert_eq!(u, vec![0.5, -1.0]);
        apply_miss_policy(MissPolicy::Zero, &mut u);
        assert_eq!(u, vec![0.0, 0.0]);
    }

    #[test]
    fn a_run_ends_on_divergence_first_then_final_signal_and_the_step_limit() {
        let ok = [1.0, 2.0];
        assert_eq!(end_of_step(&ok, 10.0, false, false, 5, Some(6)), None);
        assert_eq!(
            end_of_step(&ok, 2.0, true, true, 6, Some(6)),
            Some(PlantOutcome::Diverged),
            "||x|| = 2.24 is past the bound 2"
        );
        let inf = [f64::INFINITY, 0.0];
        assert_eq!(
            end_of_step(&inf, f64::INFINITY, false, false, 1, None),
            Some(PlantOutcome::Diverged),
            "a non-finite state diverges even without a bound"
        );
        assert_eq!(
            end_of_step(&[f64::NAN], f64::INFINITY, false, false, 1, None),
            Some(PlantOutcome::Diverged)
        );
        assert_eq!(
            end_of_step(&ok, 10.0, true, true, 6, Some(6)),
            Some(PlantOutcome::Finished)
        );
        assert_eq!(
            end_of_step(&ok, 10.0, false, true, 6, Some(6)),
            Some(PlantOutcome::Interrupted)
        );
        assert_eq!(
            end_of_step(&ok, 10.0, false, false, 6, Some(6)),
            Some(PlantOutcome::MaxSteps)
        );
    }

    #[test]
    fn bad_settings_are_refused_before_anything_opens() {
        let mut cfg = PlantConfig::new("unit-bad", 400.0);
        let f = |x: &[f64], _: &[f64]| x.to_vec();
        assert!(matches!(
            run_plant(4097, 1, vec![0.0; 4097], f, &cfg),
            Err(PlantApiError::Dimensions { p: 4097, r: 1, .. })
        ));
        cfg.protocol = 2;
        let e = run_plant(17, 1, vec![0.0; 17], f, &cfg).unwrap_err();
        assert!(matches!(e, PlantApiError::Dimensions { p: 17, .. }));
        assert!(e.to_string().contains("protocol 3 carries"), "{e}");
        cfg.protocol = 4;
        assert!(matches!(
            run_plant(1, 1, vec![0.0], f, &cfg),
            Err(PlantApiError::Protocol(4))
        ));
        cfg.protocol = 3;
        cfg.rate_hz = 0.0;
        assert!(matches!(
            run_plant(1, 1, vec![0.0], f, &cfg),
            Err(PlantApiError::Rate(_))
        ));
    }
}
