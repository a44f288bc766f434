//! The wire protocol: `#[repr(C)]` headers with explicit iceoryx2 type
//! names, the values as `f64` slices sized by the plant, service names, and
//! validation at the edge. docs/PROTOCOL.md is the normative description
//! for other languages; this module is its Rust form.
//!
//! Version 3 carries each sample as an iceoryx2 *user header* (the fixed
//! fields: [`StateHead`], [`InputHead`], [`GainHead`]) with a payload of
//! `f64` values whose length is the plant's own: `p` states, `r` inputs,
//! `r p + r` gain values, up to [`MAX_STATES`] and [`MAX_INPUTS`]. Versions
//! 1 and 2 carried fixed 16-slot structs ([`LegacyStateMsg`],
//! [`LegacyInputMsg`]) on services of their own; a plant of those versions
//! is still accepted where its dimensions fit.
//!
//! In the process, a sample is an owned [`StateMsg`], [`InputMsg`] or
//! [`GainMsg`] (the header fields and a `Vec` of values, reused from
//! sample to sample), whatever the version it came in.
//!
//! Knows nothing of iceoryx2 ports or nalgebra: plain values in, typed
//! errors out.

use iceoryx2::prelude::ZeroCopySend;

/// Version of this protocol. Version 3 sizes the state, input and gain
/// payloads by the plant (iceoryx2 slices after a user header, services
/// under `stabilizer/<loop>/v3/`); version 2 added the telemetry service;
/// version 1 is the fixed 16-slot layout without telemetry.
pub const PROTOCOL_VERSION: u32 = 3;
/// The oldest version still accepted: a version 1 plant publishes no
/// telemetry, so the service cannot report its per-step latency (and says so).
pub const MIN_PROTOCOL_VERSION: u32 = 1;
/// The first version with payloads sized by the plant.
pub const SIZED_VERSION: u32 = 3;

/// Largest state dimension p a loop carries (version 3).
pub const MAX_STATES: usize = 4096;
/// Largest input dimension r a loop carries (version 3).
pub const MAX_INPUTS: usize = 512;
/// Largest state dimension of a version 1 or 2 plant (its fixed payload).
pub const LEGACY_MAX_STATES: usize = 16;
/// Largest input dimension of a version 1 or 2 plant.
pub const LEGACY_MAX_INPUTS: usize = 16;

/// The dimensions a plant of protocol `version` may have.
pub fn max_dims(version: u32) -> (usize, usize) {
    if version >= SIZED_VERSION {
        (MAX_STATES, MAX_INPUTS)
    } else {
        (LEGACY_MAX_STATES, LEGACY_MAX_INPUTS)
    }
}

/// Checks that a plant of `p` states and `r` inputs fits the wire (this
/// version's), with a message that says what to do when it does not.
pub fn check_dims(p: usize, r: usize) -> Result<(), ProtocolError> {
    if (1..=MAX_STATES).contains(&p) && (1..=MAX_INPUTS).contains(&r) {
        Ok(())
    } else {
        Err(ProtocolError::DimensionRange {
            version: PROTOCOL_VERSION,
            p: p as u32,
            r: r as u32,
        })
    }
}

/// StateMsg flag: the plant's last sample; everyone stops after it.
pub const STATE_FLAG_STOP: u32 = 1;
/// InputMsg flag: the run is complete; the plant publishes one final state
/// (with [`STATE_FLAG_STOP`]) and stops.
pub const INPUT_FLAG_FINAL: u32 = 1;
/// InputMsg flag: the controller had no gain for this step and sent u = 0.
pub const INPUT_FLAG_NO_GAIN: u32 = 2;
/// InputMsg flag: the gain applied is the learned gain.
pub const INPUT_FLAG_LEARNED: u32 = 4;
/// StateMsg flag: the input of the previous step missed its deadline (the
/// plant applied its miss policy instead).
pub const STATE_FLAG_MISSED_INPUT: u32 = 2;
/// StateMsg flag, with [`STATE_FLAG_MISSED_INPUT`]: the missed input was
/// replaced by the plant itself with the controller's rule under the gain
/// in force for that step (`u = L x + dither`, clipped to the plant's
/// input limits; miss policy `gain`), and `applied_gain_id` names that
/// gain. (Before the first gain is in force a miss applies `u = 0`,
/// unflagged.) The estimator fits such a pair like any other.
pub const STATE_FLAG_FALLBACK_INPUT: u32 = 8;
/// StateMsg flag, with [`STATE_FLAG_STOP`]: the plant ended the run
/// itself (it fell, it left its limits, its episode terminated). The run's
/// outcome is `plant_terminated`, never `stabilized`. The reason is the
/// code in bits 16..32 of the flags ([`termination_code`]).
pub const STATE_FLAG_TERMINATED: u32 = 4;
/// Where a terminated state's reason code sits in its flags.
pub const TERMINATION_CODE_SHIFT: u32 = 16;

/// The flags of a STOP state that ends the run for reason `code`: 0 the
/// plant's own reason (its log says which), `j + 1` state coordinate `j`
/// crossed its limit.
pub fn terminated_flags(code: u16) -> u32 {
    STATE_FLAG_STOP | STATE_FLAG_TERMINATED | (u32::from(code) << TERMINATION_CODE_SHIFT)
}

/// The reason code of a state flagged [`STATE_FLAG_TERMINATED`], `None`
/// for any other state.
pub fn termination_code(flags: u32) -> Option<u16> {
    (flags & STATE_FLAG_TERMINATED != 0).then_some((flags >> TERMINATION_CODE_SHIFT) as u16)
}

/// The reason of termination code `code`, in words.
pub fn termination_reason(code: u16) -> String {
    match code {
        0 => "the plant ended the run itself (its own termination; its log says why)".into(),
        j => format!("state coordinate {} crossed its limit", j - 1),
    }
}

/// GainMsg kind: an exploration gain (episode `episode`).
pub const GAIN_KIND_EXPLORATION: u32 = 0;
/// GainMsg kind: the learned gain `L(theta_hat)`.
pub const GAIN_KIND_LEARNED: u32 = 1;

/// Common header of every sample (32 bytes).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("StabilizerHeader")]
pub struct Header {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// State dimension p (1..=[`MAX_STATES`]; 16 before version 3).
    pub p: u32,
    /// Input dimension r (1..=[`MAX_INPUTS`]; 16 before version 3).
    pub r: u32,
    /// Message-specific flags.
    pub flags: u32,
    /// Plant step this sample refers to (for a gain: the first step it applies to).
    pub step: u64,
    /// CLOCK_MONOTONIC nanoseconds when the sample was published.
    pub timestamp_ns: u64,
}

/// Version 3, plant -> controller, estimator: the fixed fields of a state
/// sample (its iceoryx2 user header; the payload is `x[0..p]`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("StabilizerStateHeader")]
pub struct StateHead {
    pub header: Header,
    /// The plant's tick period in nanoseconds (lets receivers predict the next sample).
    pub period_ns: u64,
    /// `gain_id` of the input applied in the step that produced this state
    /// (`u(step - 1)`); 0 when that input was missing (deadline miss) or
    /// carried no gain. The estimator fits only pairs whose input it scheduled.
    pub applied_gain_id: u64,
    /// Random nonzero id of this plant process run: a new value means the
    /// plant restarted (its steps start over).
    pub session: u64,
}

/// Version 3, controller -> plant: the fixed fields of an input sample
/// (the payload is `u[0..r]`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("StabilizerInputHeader")]
pub struct InputHead {
    pub header: Header,
    /// `timestamp_ns` of the state this input answers.
    pub state_timestamp_ns: u64,
    /// `gain_id` of the gain applied (0: none).
    pub gain_id: u64,
    /// Exploration episode of that gain, or `u32::MAX` (learned gain / none).
    pub episode: u32,
    /// Zero.
    pub reserved: u32,
}

/// Version 3, estimator -> controller: the fixed fields of a gain sample
/// (the payload is `L` (r x p, row-major) then `dither_std[0..r]`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("StabilizerGainHeader")]
pub struct GainHead {
    pub header: Header,
    /// Unique, increasing id of this gain within the run (>= 1).
    pub gain_id: u64,
    /// [`GAIN_KIND_EXPLORATION`] or [`GAIN_KIND_LEARNED`].
    pub kind: u32,
    /// Exploration episode index (0-based); unused for the learned gain.
    pub episode: u32,
    /// Learned gain only: steps to keep running after it is applied.
    pub settle_steps: u64,
    /// The plant session whose step numbers `header.step` refers to.
    pub session: u64,
}

/// Version 3, plant -> controller, estimator: the fixed fields of the
/// plant's limits, published once before its first state (the service
/// keeps the last one for late subscribers). The payload is the state
/// limits `|x_j| <= s_j` (p values) then the input limits `|u_i| <= u_i`
/// (r values), 0 for none.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("StabilizerLimitsHeader")]
pub struct LimitsHead {
    /// `step`: the first step the limits hold for (0); `p`, `r` the plant's.
    pub header: Header,
    /// The plant session they belong to.
    pub session: u64,
}

/// The limits a plant announced, owned.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LimitsMsg {
    pub header: Header,
    pub session: u64,
    /// Per state coordinate (0: none), p values.
    pub state: Vec<f64>,
    /// Per input (0: none), r values.
    pub input: Vec<f64>,
}

impl LimitsMsg {
    pub fn head(&self) -> LimitsHead {
        LimitsHead {
            header: self.header,
            session: self.session,
        }
    }

    /// This message becomes the sample `(head, values)`.
    pub fn fill(&mut self, head: &LimitsHead, values: &[f64]) {
        self.header = head.header;
        self.session = head.session;
        let n = (head.header.p as usize).min(values.len());
        refill(&mut self.state, &values[..n]);
        refill(&mut self.input, &values[n..]);
    }

    /// Validates: version 3, the dimensions, p + r values, each finite
    /// and >= 0.
    pub fn validate(&self, expect: Option<(usize, usize)>) -> Result<(), ProtocolError> {
        let (p, r) = self.header.validate(expect)?;
        if self.header.is_legacy() {
            return Err(ProtocolError::Version {
                got: self.header.version,
            });
        }
        check_len("limits", self.state.len() + self.input.len(), p + r)?;
        for (what, v) in [("state limit", &self.state), ("input limit", &self.input)] {
            if let Some((index, &value)) = v
                .iter()
                .enumerate()
                .find(|(_, x)| !(x.is_finite() && **x >= 0.0))
            {
                return Err(ProtocolError::NonFinite { what, index, value });
            }
        }
        Ok(())
    }
}

/// Versions 1 and 2, plant -> controller, estimator: [`StateHead`]'s
/// fields, then `x` in 16 slots (the rest zero).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("StabilizerState")]
pub struct LegacyStateMsg {
    pub header: Header,
    pub period_ns: u64,
    pub applied_gain_id: u64,
    pub session: u64,
    pub x: [f64; LEGACY_MAX_STATES],
}

/// Versions 1 and 2, controller -> plant: [`InputHead`]'s fields, then `u`
/// in 16 slots.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("StabilizerInput")]
pub struct LegacyInputMsg {
    pub header: Header,
    pub state_timestamp_ns: u64,
    pub gain_id: u64,
    pub episode: u32,
    pub reserved: u32,
    pub u: [f64; LEGACY_MAX_INPUTS],
}

/// The state `x(step)`, owned: the fields of [`StateHead`] and `x[0..p]`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StateMsg {
    pub header: Header,
    pub period_ns: u64,
    pub applied_gain_id: u64,
    pub session: u64,
    /// `x[0..p]` (after [`StateMsg::validate`]: exactly `p` values).
    pub x: Vec<f64>,
}

/// The input `u(step)`, owned: the fields of [`InputHead`] and `u[0..r]`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct InputMsg {
    pub header: Header,
    pub state_timestamp_ns: u64,
    pub gain_id: u64,
    pub episode: u32,
    pub reserved: u32,
    /// `u[0..r]`.
    pub u: Vec<f64>,
}

/// A gain `L` (r x p, row-major) to apply from `header.step` on, owned.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GainMsg {
    pub header: Header,
    pub gain_id: u64,
    pub kind: u32,
    pub episode: u32,
    pub settle_steps: u64,
    pub session: u64,
    /// `L[i][j]` at `l[i * p + j]`, i < r, j < p.
    pub l: Vec<f64>,
    /// Exploration dither: the controller adds `dither_std[i] *
    /// dither_normal(gain_id, step, i)` to input `i` (0: none). The
    /// estimator computes the same numbers, so the fit knows the input.
    pub dither_std: Vec<f64>,
}

/// The dither of each input at plant step `step` under gain `gain_id`:
/// `dither_std[i] * dither_normal(gain_id, step, i)`, what the controller
/// adds and the estimator fits with.
pub fn dither(dither_std: &[f64], gain_id: u64, step: u64) -> impl Iterator<Item = f64> + '_ {
    dither_std
        .iter()
        .enumerate()
        .map(move |(i, s)| s * dither_normal(gain_id, step, i))
}

/// The dither's standard normal number for input `i` at plant step
/// `step` under gain `gain_id`: the same on every host and in every
/// language. A doublet: steps `2j` and `2j + 1` take one draw `w_j` with
/// opposite signs (`w_j`, then `-w_j`), so the dither's push on the plant
/// cancels over each pair and an open-loop unstable plant is not driven
/// away by a random walk of its inputs, while every step's input still
/// differs from `L x` (`w_j`: splitmix64 of gain id, `j` and `i`, two
/// uniforms, Box-Muller's cosine).
pub fn dither_normal(gain_id: u64, step: u64, i: usize) -> f64 {
    let sign = if step % 2 == 0 { 1.0 } else { -1.0 };
    sign * dither_draw(gain_id, step / 2, i)
}

/// The standard normal number `w_j` of [`dither_normal`]'s pair `j`.
fn dither_draw(gain_id: u64, step: u64, i: usize) -> f64 {
    let mix = |z: u64| {
        let z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        let z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let a = mix(gain_id ^ mix(step ^ mix(i as u64)));
    let b = mix(a);
    // Uniforms in (0, 1] and [0, 1) from the top 53 bits.
    let u1 = ((a >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
    let u2 = (b >> 11) as f64 / (1u64 << 53) as f64;
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// TelemetryMsg status: the input arrived before the deadline.
pub const TELEMETRY_ON_TIME: u32 = 0;
/// TelemetryMsg status: the input arrived after the deadline (true latency).
pub const TELEMETRY_LATE: u32 = 1;
/// TelemetryMsg status: the input never arrived (latency = the deadline).
pub const TELEMETRY_CENSORED: u32 = 2;

/// Plant -> service (protocol version 2): the latency of one step, sent
/// once the step is resolved (at once when the input came in time; when
/// the late input arrives; when the step is given up as censored).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("StabilizerTelemetry")]
pub struct TelemetryMsg {
    /// `step`: the step described; `timestamp_ns`: when this was published.
    pub header: Header,
    /// The plant session (as in its states).
    pub session: u64,
    /// x(step) published -> u(step) received, or the deadline when censored.
    pub latency_ns: u64,
    /// [`TELEMETRY_ON_TIME`], [`TELEMETRY_LATE`] or [`TELEMETRY_CENSORED`].
    pub status: u32,
    /// Zero.
    pub reserved: u32,
    /// Steps resolved so far in this session, this one included (a gap
    /// tells the receiver that telemetry was lost).
    pub resolved_steps: u64,
    /// Ticks skipped so far in this session (overrun policy `skip`).
    pub skipped_ticks: u64,
}

/// StatusMsg phase: no gain sent yet.
pub const STATUS_PHASE_WAITING: u32 = 0;
/// StatusMsg phase: an exploration episode runs.
pub const STATUS_PHASE_EXPLORING: u32 = 1;
/// StatusMsg phase: a recovery between episodes (bounded learner).
pub const STATUS_PHASE_RECOVERING: u32 = 2;
/// StatusMsg phase: the learned gain was sent.
pub const STATUS_PHASE_LEARNED: u32 = 3;
/// StatusMsg phase: no gain could be learned; the safe gain was sent.
pub const STATUS_PHASE_FIT_FAILED: u32 = 4;

/// StatusMsg verdict: the run has not ended (no verdict yet).
pub const STATUS_VERDICT_NONE: u32 = 0;
/// StatusMsg verdict: settled at the predicted level.
pub const STATUS_VERDICT_SETTLED: u32 = 1;
/// StatusMsg verdict: coming down, not yet at its level.
pub const STATUS_VERDICT_NOT_YET_SETTLED: u32 = 2;
/// StatusMsg verdict: not settled.
pub const STATUS_VERDICT_NOT_SETTLED: u32 = 3;
/// StatusMsg verdict: the run ended without the evidence for one.
pub const STATUS_VERDICT_UNKNOWN: u32 = 4;

/// The name of a [`StatusMsg`] phase code (`unknown` for others).
pub fn status_phase_name(code: u32) -> &'static str {
    match code {
        STATUS_PHASE_WAITING => "waiting",
        STATUS_PHASE_EXPLORING => "exploring",
        STATUS_PHASE_RECOVERING => "recovering",
        STATUS_PHASE_LEARNED => "learned",
        STATUS_PHASE_FIT_FAILED => "fit_failed",
        _ => "unknown",
    }
}

/// The name of a [`StatusMsg`] verdict code (as the report's `settle.verdict`).
pub fn status_verdict_name(code: u32) -> &'static str {
    match code {
        STATUS_VERDICT_NONE => "none",
        STATUS_VERDICT_SETTLED => "settled",
        STATUS_VERDICT_NOT_YET_SETTLED => "not_yet_settled",
        STATUS_VERDICT_NOT_SETTLED => "not_settled",
        _ => "unknown",
    }
}

/// The verdict code of a report's `settle.verdict` name.
pub fn status_verdict_code(name: &str) -> u32 {
    match name {
        "settled" => STATUS_VERDICT_SETTLED,
        "not_yet_settled" => STATUS_VERDICT_NOT_YET_SETTLED,
        "not_settled" => STATUS_VERDICT_NOT_SETTLED,
        _ => STATUS_VERDICT_UNKNOWN,
    }
}

/// Estimator -> whoever watches (a monitor): the learner's state, about
/// every 50 ms, at each gain it sends, and once at the end with the
/// verdict. Not part of the control path: nothing in the loop reads it.
/// A value the learner does not have yet is NaN.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("StabilizerStatus")]
pub struct StatusMsg {
    /// `step`: the newest state the estimator took; `timestamp_ns`: that
    /// state's timestamp (the loop's own clock).
    pub header: Header,
    /// The plant session (as in its states).
    pub session: u64,
    /// The newest gain sent (0: none yet).
    pub gain_id: u64,
    /// [`STATUS_PHASE_WAITING`] .. [`STATUS_PHASE_FIT_FAILED`].
    pub phase: u32,
    /// The exploration episode (0-based) while exploring or recovering.
    pub episode: u32,
    /// [`STATUS_VERDICT_NONE`] while the run lasts; the end's verdict.
    pub verdict: u32,
    /// 1: the run has ended (this is the last status of the run).
    pub ended: u32,
    /// Rows (state pairs) fitted so far.
    pub rows: u64,
    /// The confident commit's quantile of rho over the fit's error
    /// distribution, from its latest check.
    pub confidence_rho: f64,
    /// rho(A_hat + B_hat L) of the learned gain under the fit.
    pub estimated_rho: f64,
    /// The steady-state RMS of ||x|| the fit predicts under the learned gain.
    pub predicted_rms_norm: f64,
    /// The largest ||x|| seen while exploring.
    pub peak_norm: f64,
}

impl StatusMsg {
    /// Validates the header (any version from 3; a status is new in 3).
    pub fn validate(&self) -> Result<(), ProtocolError> {
        self.header.validate(None)?;
        if self.header.version < SIZED_VERSION {
            return Err(ProtocolError::Version {
                got: self.header.version,
            });
        }
        Ok(())
    }
}

/// Service names of one loop, all under `stabilizer/<loop>/`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// Version 3 states (`v3/state`).
    pub state: String,
    /// Version 3 inputs (`v3/input`).
    pub input: String,
    /// Gains (`v3/gain`).
    pub gain: String,
    /// The plant's limits (`v3/limits`).
    pub limits: String,
    /// Versions 1 and 2: states in [`LegacyStateMsg`] (`state`).
    pub legacy_state: String,
    /// Versions 1 and 2: inputs in [`LegacyInputMsg`] (`input`).
    pub legacy_input: String,
    pub telemetry: String,
    /// The estimator's status, for monitors (`v3/status`).
    pub status: String,
    pub state_event: String,
    pub input_event: String,
}

/// Why a sample or a name was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    #[error(
        "protocol version {got} is not supported (this build speaks versions {MIN_PROTOCOL_VERSION} to {PROTOCOL_VERSION}); update the sender or this service"
    )]
    Version { got: u32 },
    #[error("telemetry status {0} is unknown (0 = on time, 1 = late, 2 = censored)")]
    TelemetryStatus(u32),
    #[error(
        "dimensions p = {p}, r = {r} do not fit protocol version {version} (1..={} states, 1..={} inputs){}",
        max_dims(*version).0,
        max_dims(*version).1,
        if *version < SIZED_VERSION { "; a larger plant needs version 3" } else { "" }
    )]
    DimensionRange { version: u32, p: u32, r: u32 },
    #[error(
        "dimensions changed: the loop runs with p = {want_p}, r = {want_r}, the sample says p = {p}, r = {r}"
    )]
    DimensionMismatch {
        want_p: u32,
        want_r: u32,
        p: u32,
        r: u32,
    },
    #[error(
        "the {what} payload carries {got} values, its header's dimensions need {want}; the sender writes a payload of the wrong length"
    )]
    PayloadLength {
        what: &'static str,
        got: usize,
        want: usize,
    },
    #[error("{what}[{index}] is {value}, not a finite number")]
    NonFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    #[error("gain kind {0} is unknown (0 = exploration, 1 = learned)")]
    GainKind(u32),
    #[error("loop name `{0}` is invalid: use 1 to 64 characters from A-Z, a-z, 0-9, '-' and '_'")]
    LoopName(String),
}

impl ServiceNames {
    /// The names of loop `name` (validated).
    pub fn new(name: &str) -> Result<Self, ProtocolError> {
        validate_loop_name(name)?;
        let base = format!("stabilizer/{name}");
        Ok(ServiceNames {
            state: format!("{base}/v3/state"),
            input: format!("{base}/v3/input"),
            gain: format!("{base}/v3/gain"),
            limits: format!("{base}/v3/limits"),
            legacy_state: format!("{base}/state"),
            legacy_input: format!("{base}/input"),
            telemetry: format!("{base}/telemetry"),
            status: format!("{base}/v3/status"),
            state_event: format!("{base}/state.event"),
            input_event: format!("{base}/input.event"),
        })
    }
}

/// 1 to 64 characters of `[A-Za-z0-9_-]`.
pub fn validate_loop_name(name: &str) -> Result<(), ProtocolError> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(ProtocolError::LoopName(name.to_string()))
    }
}

impl Header {
    pub fn new(p: usize, r: usize, step: u64, timestamp_ns: u64, flags: u32) -> Self {
        Self::with_version(PROTOCOL_VERSION, p, r, step, timestamp_ns, flags)
    }

    /// A header of protocol `version` (the controller answers a plant in
    /// the plant's own version).
    pub fn with_version(
        version: u32,
        p: usize,
        r: usize,
        step: u64,
        timestamp_ns: u64,
        flags: u32,
    ) -> Self {
        Header {
            version,
            p: p as u32,
            r: r as u32,
            flags,
            step,
            timestamp_ns,
        }
    }

    /// The sample travels on the version 1/2 services.
    pub fn is_legacy(&self) -> bool {
        self.version < SIZED_VERSION
    }

    /// Version and dimension range (that of the sample's version); with
    /// `expect = Some((p, r))` also equality.
    pub fn validate(
        &self,
        expect: Option<(usize, usize)>,
    ) -> Result<(usize, usize), ProtocolError> {
        if !(MIN_PROTOCOL_VERSION..=PROTOCOL_VERSION).contains(&self.version) {
            return Err(ProtocolError::Version { got: self.version });
        }
        let (p, r) = (self.p as usize, self.r as usize);
        let (max_p, max_r) = max_dims(self.version);
        if !(1..=max_p).contains(&p) || !(1..=max_r).contains(&r) {
            return Err(ProtocolError::DimensionRange {
                version: self.version,
                p: self.p,
                r: self.r,
            });
        }
        if let Some((wp, wr)) = expect {
            if (wp, wr) != (p, r) {
                return Err(ProtocolError::DimensionMismatch {
                    want_p: wp as u32,
                    want_r: wr as u32,
                    p: self.p,
                    r: self.r,
                });
            }
        }
        Ok((p, r))
    }
}

fn check_finite(what: &'static str, v: &[f64]) -> Result<(), ProtocolError> {
    match v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        Some((index, &value)) => Err(ProtocolError::NonFinite { what, index, value }),
        None => Ok(()),
    }
}

fn check_len(what: &'static str, got: usize, want: usize) -> Result<(), ProtocolError> {
    if got == want {
        Ok(())
    } else {
        Err(ProtocolError::PayloadLength { what, got, want })
    }
}

/// `v` replaced by `from`, keeping its allocation.
fn refill(v: &mut Vec<f64>, from: &[f64]) {
    v.clear();
    v.extend_from_slice(from);
}

/// The first `n` values of a legacy payload's slots (all of them when the
/// header claims more: validation then refuses the sample).
fn legacy_values(slots: &[f64], n: u32) -> &[f64] {
    &slots[..(n as usize).min(slots.len())]
}

impl StateMsg {
    pub fn new(
        header: Header,
        period_ns: u64,
        applied_gain_id: u64,
        session: u64,
        x: &[f64],
    ) -> Self {
        StateMsg {
            header,
            period_ns,
            applied_gain_id,
            session,
            x: x.to_vec(),
        }
    }

    /// The fixed fields, as the version 3 user header.
    pub fn head(&self) -> StateHead {
        StateHead {
            header: self.header,
            period_ns: self.period_ns,
            applied_gain_id: self.applied_gain_id,
            session: self.session,
        }
    }

    /// This message becomes the version 3 sample `(head, x)` (no
    /// allocation once `x` has room).
    pub fn fill(&mut self, head: &StateHead, x: &[f64]) {
        self.header = head.header;
        self.period_ns = head.period_ns;
        self.applied_gain_id = head.applied_gain_id;
        self.session = head.session;
        refill(&mut self.x, x);
    }

    /// This message becomes the version 1/2 sample `m`.
    pub fn fill_legacy(&mut self, m: &LegacyStateMsg) {
        self.header = m.header;
        self.period_ns = m.period_ns;
        self.applied_gain_id = m.applied_gain_id;
        self.session = m.session;
        refill(&mut self.x, legacy_values(&m.x, m.header.p));
    }

    /// The version 1/2 payload of this state (at most 16 values are kept).
    pub fn to_legacy(&self) -> LegacyStateMsg {
        let mut m = LegacyStateMsg {
            header: self.header,
            period_ns: self.period_ns,
            applied_gain_id: self.applied_gain_id,
            session: self.session,
            x: [0.0; LEGACY_MAX_STATES],
        };
        let n = self.x.len().min(LEGACY_MAX_STATES);
        m.x[..n].copy_from_slice(&self.x[..n]);
        m
    }

    /// Validates the header, the payload's length and the state values;
    /// returns `x[0..p]`.
    pub fn validate(&self, expect: Option<(usize, usize)>) -> Result<&[f64], ProtocolError> {
        let (p, _) = self.header.validate(expect)?;
        check_len("state", self.x.len(), p)?;
        check_finite("x", &self.x)?;
        Ok(&self.x)
    }

    /// The bytes of this state on a byte transport (the bridge): the
    /// [`StateHead`] then `x` as native `f64`, or the [`LegacyStateMsg`]
    /// of a version 1/2 state.
    pub fn to_bytes(&self) -> Vec<u8> {
        if self.header.is_legacy() {
            pod_bytes(&self.to_legacy()).to_vec()
        } else {
            head_and_values(&self.head(), &[&self.x])
        }
    }
}

impl InputMsg {
    pub fn new(
        header: Header,
        state_timestamp_ns: u64,
        gain_id: u64,
        episode: u32,
        u: &[f64],
    ) -> Self {
        InputMsg {
            header,
            state_timestamp_ns,
            gain_id,
            episode,
            reserved: 0,
            u: u.to_vec(),
        }
    }

    /// The fixed fields, as the version 3 user header.
    pub fn head(&self) -> InputHead {
        InputHead {
            header: self.header,
            state_timestamp_ns: self.state_timestamp_ns,
            gain_id: self.gain_id,
            episode: self.episode,
            reserved: self.reserved,
        }
    }

    /// This message becomes the version 3 sample `(head, u)`.
    pub fn fill(&mut self, head: &InputHead, u: &[f64]) {
        self.header = head.header;
        self.state_timestamp_ns = head.state_timestamp_ns;
        self.gain_id = head.gain_id;
        self.episode = head.episode;
        self.reserved = head.reserved;
        refill(&mut self.u, u);
    }

    /// This message becomes the version 1/2 sample `m`.
    pub fn fill_legacy(&mut self, m: &LegacyInputMsg) {
        self.header = m.header;
        self.state_timestamp_ns = m.state_timestamp_ns;
        self.gain_id = m.gain_id;
        self.episode = m.episode;
        self.reserved = m.reserved;
        refill(&mut self.u, legacy_values(&m.u, m.header.r));
    }

    /// Validates the header, the payload's length and the input values;
    /// returns `u[0..r]`.
    pub fn validate(&self, expect: Option<(usize, usize)>) -> Result<&[f64], ProtocolError> {
        let (_, r) = self.header.validate(expect)?;
        check_len("input", self.u.len(), r)?;
        check_finite("u", &self.u)?;
        Ok(&self.u)
    }

    /// The bytes of this input on a byte transport (see [`StateMsg::to_bytes`]).
    pub fn to_bytes(&self) -> Vec<u8> {
        if self.header.is_legacy() {
            pod_bytes(&legacy_input(&self.head(), &self.u)).to_vec()
        } else {
            head_and_values(&self.head(), &[&self.u])
        }
    }
}

/// The version 1/2 payload of input `(head, u)` (at most 16 values kept).
pub fn legacy_input(head: &InputHead, u: &[f64]) -> LegacyInputMsg {
    let mut m = LegacyInputMsg {
        header: head.header,
        state_timestamp_ns: head.state_timestamp_ns,
        gain_id: head.gain_id,
        episode: head.episode,
        reserved: head.reserved,
        u: [0.0; LEGACY_MAX_INPUTS],
    };
    let n = u.len().min(LEGACY_MAX_INPUTS);
    m.u[..n].copy_from_slice(&u[..n]);
    m
}

impl GainMsg {
    /// `l` is r x p row-major; no dither.
    pub fn new(
        header: Header,
        gain_id: u64,
        kind: u32,
        episode: u32,
        settle_steps: u64,
        session: u64,
        l: &[f64],
    ) -> Self {
        GainMsg {
            header,
            gain_id,
            kind,
            episode,
            settle_steps,
            session,
            l: l.to_vec(),
            dither_std: vec![0.0; header.r as usize],
        }
    }

    /// The fixed fields, as the version 3 user header.
    pub fn head(&self) -> GainHead {
        GainHead {
            header: self.header,
            gain_id: self.gain_id,
            kind: self.kind,
            episode: self.episode,
            settle_steps: self.settle_steps,
            session: self.session,
        }
    }

    /// This message becomes the sample `(head, values)`: `L` is the first
    /// `r p` values, the dither the rest.
    pub fn fill(&mut self, head: &GainHead, values: &[f64]) {
        self.header = head.header;
        self.gain_id = head.gain_id;
        self.kind = head.kind;
        self.episode = head.episode;
        self.settle_steps = head.settle_steps;
        self.session = head.session;
        let n = (head.header.p as usize)
            .saturating_mul(head.header.r as usize)
            .min(values.len());
        refill(&mut self.l, &values[..n]);
        refill(&mut self.dither_std, &values[n..]);
    }

    /// Validates; returns the r x p gain, row-major.
    pub fn validate(&self, expect: Option<(usize, usize)>) -> Result<&[f64], ProtocolError> {
        let (p, r) = self.header.validate(expect)?;
        if self.kind != GAIN_KIND_EXPLORATION && self.kind != GAIN_KIND_LEARNED {
            return Err(ProtocolError::GainKind(self.kind));
        }
        check_len("gain", self.l.len() + self.dither_std.len(), r * p + r)?;
        check_finite("l", &self.l)?;
        check_finite("dither_std", &self.dither_std)?;
        if let Some((index, &value)) = self.dither_std.iter().enumerate().find(|(_, d)| **d < 0.0) {
            return Err(ProtocolError::NonFinite {
                what: "dither_std (negative)",
                index,
                value,
            });
        }
        Ok(&self.l)
    }

    /// The dither to apply: `dither_std` when some input has one, empty
    /// (none) when every entry is 0.
    pub fn active_dither(&self) -> Vec<f64> {
        if self.dither_std.iter().any(|d| *d > 0.0) {
            self.dither_std.clone()
        } else {
            Vec::new()
        }
    }

    /// The bytes of this gain on a byte transport: the [`GainHead`], `L`,
    /// the dither.
    pub fn to_bytes(&self) -> Vec<u8> {
        head_and_values(&self.head(), &[&self.l, &self.dither_std])
    }
}

impl TelemetryMsg {
    pub fn new(
        header: Header,
        session: u64,
        latency_ns: u64,
        status: u32,
        resolved_steps: u64,
        skipped_ticks: u64,
    ) -> Self {
        TelemetryMsg {
            header,
            session,
            latency_ns,
            status,
            reserved: 0,
            resolved_steps,
            skipped_ticks,
        }
    }

    /// Validates the header (version 2 or later: telemetry is new in 2)
    /// and the status.
    pub fn validate(&self, expect: Option<(usize, usize)>) -> Result<(), ProtocolError> {
        self.header.validate(expect)?;
        if self.header.version < 2 {
            return Err(ProtocolError::Version {
                got: self.header.version,
            });
        }
        if self.status > TELEMETRY_CENSORED {
            return Err(ProtocolError::TelemetryStatus(self.status));
        }
        Ok(())
    }
}

/// The bytes of a plain `repr(C)` value.
fn pod_bytes<T: Copy>(v: &T) -> &[u8] {
    // SAFETY: T is a repr(C) struct of integers and f64 only, without
    // padding (the layout test checks the sizes); reading its bytes is sound.
    unsafe { std::slice::from_raw_parts((v as *const T).cast::<u8>(), std::mem::size_of::<T>()) }
}

/// A version 3 sample as bytes: the header, then the values as native f64.
fn head_and_values<H: Copy>(head: &H, parts: &[&[f64]]) -> Vec<u8> {
    let n: usize = parts.iter().map(|p| p.len()).sum();
    let mut out = Vec::with_capacity(std::mem::size_of::<H>() + 8 * n);
    out.extend_from_slice(pod_bytes(head));
    for v in parts.iter().flat_map(|p| p.iter()) {
        out.extend_from_slice(&v.to_ne_bytes());
    }
    out
}

/// The header and the values of a version 3 sample's bytes (`None`: too
/// short, or a tail that is not whole f64 values).
fn split_sample<H: Copy>(bytes: &[u8]) -> Option<(H, Vec<f64>)> {
    let hs = std::mem::size_of::<H>();
    if bytes.len() < hs || (bytes.len() - hs) % 8 != 0 {
        return None;
    }
    let head = from_bytes::<H>(&bytes[..hs])?;
    let values = bytes[hs..]
        .chunks_exact(8)
        .map(|c| {
            let mut b = [0u8; 8];
            b.copy_from_slice(c);
            f64::from_ne_bytes(b)
        })
        .collect();
    Some((head, values))
}

/// Decodes the bytes of [`StateMsg::to_bytes`] (or a foreign sender's):
/// `None` if they cannot be a state. The result still has to be validated.
pub fn state_from_bytes(bytes: &[u8]) -> Option<StateMsg> {
    let mut m = StateMsg::default();
    if bytes.len() == std::mem::size_of::<LegacyStateMsg>() {
        let legacy = from_bytes::<LegacyStateMsg>(bytes)?;
        if legacy.header.is_legacy() {
            m.fill_legacy(&legacy);
            return Some(m);
        }
    }
    let (head, x) = split_sample::<StateHead>(bytes)?;
    m.fill(&head, &x);
    Some(m)
}

/// See [`state_from_bytes`].
pub fn input_from_bytes(bytes: &[u8]) -> Option<InputMsg> {
    let mut m = InputMsg::default();
    if bytes.len() == std::mem::size_of::<LegacyInputMsg>() {
        let legacy = from_bytes::<LegacyInputMsg>(bytes)?;
        if legacy.header.is_legacy() {
            m.fill_legacy(&legacy);
            return Some(m);
        }
    }
    let (head, u) = split_sample::<InputHead>(bytes)?;
    m.fill(&head, &u);
    Some(m)
}

/// See [`state_from_bytes`].
pub fn gain_from_bytes(bytes: &[u8]) -> Option<GainMsg> {
    let (head, values) = split_sample::<GainHead>(bytes)?;
    let mut m = GainMsg::default();
    m.fill(&head, &values);
    Some(m)
}

/// See [`state_from_bytes`]: exactly one [`TelemetryMsg`].
pub fn telemetry_from_bytes(bytes: &[u8]) -> Option<TelemetryMsg> {
    from_bytes(bytes)
}

/// The bytes of a telemetry sample.
pub fn telemetry_bytes(t: &TelemetryMsg) -> Vec<u8> {
    pod_bytes(t).to_vec()
}

fn from_bytes<T: Copy>(bytes: &[u8]) -> Option<T> {
    if bytes.len() != std::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: T is a repr(C) struct of integers and f64 only (every bit
    // pattern is a valid value), the length matches, and read_unaligned
    // needs no alignment.
    Some(unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dither_is_a_reproducible_standard_normal() {
        assert_eq!(dither_normal(3, 10, 0), dither_normal(3, 10, 0));
        assert_ne!(dither_normal(3, 10, 0), dither_normal(3, 12, 0));
        // A doublet: the pair's two steps cancel.
        assert_eq!(dither_normal(3, 10, 0), -dither_normal(3, 11, 0));
        assert_ne!(dither_normal(3, 10, 0), dither_normal(4, 10, 0));
        assert_ne!(dither_normal(3, 10, 0), dither_normal(3, 10, 1));
        // The reference values docs/PROTOCOL.md gives for other languages
        // (the Python package's fallback computes the same).
        assert!((dither_normal(3, 10, 0) - 1.375247503789111).abs() < 1e-14);
        assert!((dither_normal(3, 11, 0) + 1.375247503789111).abs() < 1e-14);
        assert!((dither_normal(17, 5, 1) - 1.0888978633720496).abs() < 1e-14);
        let n = 40_000;
        let v: Vec<f64> = (0..n).map(|s| dither_normal(17, s, 0)).collect();
        let mean = v.iter().sum::<f64>() / n as f64;
        let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        // 4 standard errors: 0.02 for the mean, 0.028 for the variance.
        assert!(mean.abs() < 0.02, "mean {mean}");
        assert!((var - 1.0).abs() < 0.03, "variance {var}");
        assert!(v.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn a_terminated_state_carries_its_reason_code() {
        let f = terminated_flags(2);
        assert_eq!(f & STATE_FLAG_STOP, STATE_FLAG_STOP);
        assert_eq!(termination_code(f), Some(2));
        assert_eq!(termination_code(STATE_FLAG_STOP), None);
        assert_eq!(termination_code(terminated_flags(0)), Some(0));
        assert!(termination_reason(2).contains("coordinate 1"));
        assert!(termination_reason(0).contains("itself"));
    }

    #[test]
    fn layout_is_what_protocol_md_documents() {
        use std::mem::{align_of, size_of};
        assert_eq!(size_of::<Header>(), 32);
        assert_eq!(size_of::<StateHead>(), 56);
        assert_eq!(size_of::<InputHead>(), 56);
        assert_eq!(size_of::<GainHead>(), 64);
        assert_eq!(size_of::<LegacyStateMsg>(), 56 + 8 * LEGACY_MAX_STATES);
        assert_eq!(size_of::<LegacyInputMsg>(), 56 + 8 * LEGACY_MAX_INPUTS);
        assert_eq!(align_of::<StateHead>(), 8);
        assert_eq!(std::mem::offset_of!(LegacyStateMsg, x), 56);
        assert_eq!(std::mem::offset_of!(LegacyInputMsg, u), 56);
        assert_eq!(std::mem::offset_of!(StateHead, session), 48);
        assert_eq!(std::mem::offset_of!(GainHead, session), 56);
        assert_eq!(size_of::<LimitsHead>(), 40);
        assert_eq!(size_of::<TelemetryMsg>(), 32 + 8 + 8 + 4 + 4 + 8 + 8);
        assert_eq!(std::mem::offset_of!(TelemetryMsg, latency_ns), 40);
        assert_eq!(std::mem::offset_of!(TelemetryMsg, status), 48);
        assert_eq!(std::mem::offset_of!(TelemetryMsg, resolved_steps), 56);
    }

    #[test]
    fn version_1_samples_are_accepted_and_telemetry_needs_version_2() {
        let mut h = Header::new(3, 1, 0, 0, 0);
        h.version = 1;
        let s = StateMsg::new(h, 1000, 0, 1, &[0.0; 3]);
        assert!(s.validate(None).is_ok());
        let t = TelemetryMsg::new(h, 1, 10, TELEMETRY_ON_TIME, 1, 0);
        assert_eq!(t.validate(None), Err(ProtocolError::Version { got: 1 }));
        let t = TelemetryMsg::new(Header::new(3, 1, 0, 0, 0), 1, 10, 3, 1, 0);
        assert_eq!(t.validate(None), Err(ProtocolError::TelemetryStatus(3)));
        h.version = PROTOCOL_VERSION + 1;
        assert!(
            StateMsg::new(h, 1000, 0, 1, &[0.0; 3])
                .validate(None)
                .is_err()
        );
    }

    #[test]
    fn only_version_3_carries_more_than_16_states() {
        let x = vec![0.5; 300];
        let s = StateMsg::new(Header::new(300, 20, 0, 0, 0), 1000, 0, 1, &x);
        assert_eq!(s.validate(None).unwrap().len(), 300);
        let mut old = s.clone();
        old.header.version = 2;
        let e = old.validate(None).unwrap_err();
        assert!(matches!(
            e,
            ProtocolError::DimensionRange { version: 2, .. }
        ));
        assert!(e.to_string().contains("needs version 3"), "{e}");
        assert!(check_dims(MAX_STATES, MAX_INPUTS).is_ok());
        let e = check_dims(MAX_STATES + 1, 1).unwrap_err().to_string();
        assert!(e.contains("4096 states"), "{e}");
    }

    #[test]
    fn announced_limits_are_checked() {
        let mut m = LimitsMsg::default();
        m.fill(
            &LimitsHead {
                header: Header::new(2, 1, 0, 0, 0),
                session: 9,
            },
            &[0.5, 0.0, 3.0],
        );
        assert_eq!(
            (m.state.clone(), m.input.clone()),
            (vec![0.5, 0.0], vec![3.0])
        );
        assert!(m.validate(Some((2, 1))).is_ok());
        m.input[0] = -1.0;
        assert!(
            m.validate(None)
                .unwrap_err()
                .to_string()
                .contains("input limit")
        );
        m.input.clear();
        assert!(matches!(
            m.validate(None),
            Err(ProtocolError::PayloadLength { .. })
        ));
    }

    #[test]
    fn a_payload_of_the_wrong_length_is_refused() {
        let mut s = StateMsg::new(Header::new(3, 1, 0, 0, 0), 1000, 0, 1, &[1.0; 3]);
        s.x.push(2.0);
        assert_eq!(
            s.validate(None).unwrap_err(),
            ProtocolError::PayloadLength {
                what: "state",
                got: 4,
                want: 3
            }
        );
        let mut g = GainMsg::new(Header::new(3, 2, 0, 0, 0), 1, 0, 0, 0, 1, &[0.0; 6]);
        assert_eq!(g.validate(None).unwrap().len(), 6);
        g.dither_std.pop();
        assert!(matches!(
            g.validate(None),
            Err(ProtocolError::PayloadLength { what: "gain", .. })
        ));
    }

    #[test]
    fn validation_rejects_bad_samples() {
        let h = Header::new(3, 2, 7, 1, 0);
        let mut s = StateMsg::new(h, 1000, 0, 1, &[1.0, 2.0, 3.0]);
        assert_eq!(s.validate(Some((3, 2))).unwrap(), &[1.0, 2.0, 3.0]);
        assert!(matches!(
            s.validate(Some((4, 2))),
            Err(ProtocolError::DimensionMismatch { .. })
        ));
        s.x[1] = f64::NAN;
        assert!(matches!(
            s.validate(None),
            Err(ProtocolError::NonFinite {
                what: "x",
                index: 1,
                ..
            })
        ));
        let mut bad = StateMsg::new(h, 1000, 0, 1, &[0.0; 3]);
        bad.header.version = 9;
        assert_eq!(
            bad.validate(None).unwrap_err(),
            ProtocolError::Version { got: 9 }
        );
        bad.header = Header::new(0, 2, 0, 0, 0);
        assert!(matches!(
            bad.validate(None),
            Err(ProtocolError::DimensionRange { .. })
        ));
        let g = GainMsg::new(Header::new(3, 2, 0, 0, 0), 1, 7, 0, 0, 1, &[0.0; 6]);
        assert_eq!(g.validate(None).unwrap_err(), ProtocolError::GainKind(7));
    }

    #[test]
    fn loop_names_are_checked() {
        assert!(ServiceNames::new("lab-1_a").is_ok());
        for bad in ["", "a/b", "with space", &"x".repeat(65)] {
            assert!(ServiceNames::new(bad).is_err(), "{bad}");
        }
        let n = ServiceNames::new("x").unwrap();
        assert_eq!(n.state, "stabilizer/x/v3/state");
        assert_eq!(n.legacy_state, "stabilizer/x/state");
    }

    #[test]
    fn bytes_round_trip_in_both_layouts() {
        let s = StateMsg::new(Header::new(2, 1, 5, 9, 0), 10, 0, 1, &[1.5, -2.0]);
        let bytes = s.to_bytes();
        assert_eq!(bytes.len(), 56 + 16);
        assert_eq!(state_from_bytes(&bytes), Some(s.clone()));
        assert_eq!(state_from_bytes(&bytes[1..]), None);
        let mut old = s.clone();
        old.header.version = 2;
        let bytes = old.to_bytes();
        assert_eq!(bytes.len(), std::mem::size_of::<LegacyStateMsg>());
        assert_eq!(state_from_bytes(&bytes), Some(old));
        let big = StateMsg::new(Header::new(100, 1, 5, 9, 0), 10, 0, 1, &[0.25; 100]);
        assert_eq!(state_from_bytes(&big.to_bytes()), Some(big));
        let mut u = InputMsg::new(Header::new(2, 3, 5, 9, 0), 1, 2, 0, &[1.0, 2.0, 3.0]);
        assert_eq!(input_from_bytes(&u.to_bytes()), Some(u.clone()));
        u.header.version = 1;
        assert_eq!(input_from_bytes(&u.to_bytes()), Some(u));
        let mut g = GainMsg::new(Header::new(2, 1, 0, 0, 0), 3, 0, 1, 0, 7, &[0.5, -0.5]);
        g.dither_std[0] = 0.1;
        assert_eq!(gain_from_bytes(&g.to_bytes()), Some(g));
    }
}
