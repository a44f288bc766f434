//! The estimator's checkpoint: the progress of a run (schedule, gains
//! drawn, the fits' sufficient statistics, counters), written at every
//! episode boundary and every `checkpoint_every` so that a restarted
//! estimator resumes instead of starting over.
//!
//! Two variants share the file format: the paper's schedule
//! ([`Checkpoint`]) and bounded exploration ([`BoundedCheckpoint`]: the
//! bounded learner's whole state machine, written after every gain it
//! sends and every `checkpoint_every`). The field `exploration` tells them
//! apart (`"bounded"`; absent: the paper's schedule); an estimator refuses
//! the other variant by name ([`CheckpointError::Foreign`]).
//!
//! * Format: one JSON object whose first field is `format_version`
//!   ([`FORMAT_VERSION`]); a file of another version (or none: an older
//!   build) is refused by name.
//! * Written with [`crate::files::write_private`]: a fresh 0600 file,
//!   created exclusively and never through a symbolic link, renamed over
//!   the old one.
//! * Loaded ([`Checkpoint::load`]) only when the file is a regular file (not
//!   a symbolic link), owned by this user and not writable by group or
//!   others (checked on the open descriptor), parses, has this format
//!   version, belongs to this run (loop, method, k, sigma, T, seed, the
//!   plant's p and r), is younger than the plant timeout, and every value
//!   in it passes [`Checkpoint::validate`]: finite numbers, matching
//!   dimensions, counts in range. Anything else is a [`CheckpointError`]
//!   that says why; the estimator logs it, reports it
//!   (`checkpoint_refused`) and starts over.

use std::io::Read as _;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::bounded::BoundedCore;
use super::estimator::EstimatorReport;
use super::paper::{LastState, PaperState, Phase, Session};
use crate::algorithm::{Learner, LearnerConfig, Method, RestoreError};
use crate::learn::Strategy;

/// The checkpoint format this build writes and reads. Version 2: the
/// core's phase and the report's counters instead of the whole report.
/// Version 3: the bounded variant ([`BoundedCheckpoint`]; a version-2
/// build could not have read it).
pub const FORMAT_VERSION: u32 = 3;

/// The `exploration` field of a bounded checkpoint.
pub const BOUNDED_VARIANT: &str = "bounded";

/// Larger files are refused unread (a real checkpoint is a few KiB).
pub const MAX_CHECKPOINT_BYTES: u64 = 16 << 20;

/// Steps, ids and counters in a checkpoint stay below this, far from
/// overflow in the estimator's arithmetic.
const MAX_COUNT: u64 = 1 << 62;

/// Why a checkpoint was not written or not resumed.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error(
        "cannot read checkpoint {path}: {source}; check its permissions, or delete it (the run starts over)"
    )]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "cannot write checkpoint {path}: {source}; check that its directory exists and is writable by this user"
    )]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "checkpoint {path} is a symbolic link, not a file this estimator wrote; delete the link (the run starts over)"
    )]
    Symlink { path: PathBuf },
    #[error(
        "checkpoint {path} is not a regular file; remove it or give another --state-file (the run starts over)"
    )]
    NotRegular { path: PathBuf },
    #[error(
        "checkpoint {path} is owned by uid {owner}, not by this user (uid {me}): someone else may have planted it; delete it (the run starts over)"
    )]
    Owner { path: PathBuf, owner: u32, me: u32 },
    #[error(
        "checkpoint {path} has mode {mode:04o}: group or others can write to it, so its data cannot be trusted; delete it (this estimator writes checkpoints with mode 0600; the run starts over)"
    )]
    Writable { path: PathBuf, mode: u32 },
    #[error(
        "checkpoint {path} is {size} bytes, more than a checkpoint can be ({MAX_CHECKPOINT_BYTES}); delete it (the run starts over)"
    )]
    TooLarge { path: PathBuf, size: u64 },
    #[error(
        "checkpoint {path} has {found}, but this build reads format version {expected}: it was written by another build of stabilizer; delete it (the run starts over)"
    )]
    Version {
        path: PathBuf,
        found: String,
        expected: u32,
    },
    #[error(
        "checkpoint {path} is not a readable checkpoint: {message}; delete it (the run starts over)"
    )]
    Parse { path: PathBuf, message: String },
    #[error(
        "checkpoint {path} holds a number that is not finite (NaN or infinity) in {place}; delete it (the run starts over)"
    )]
    NonFinite { path: PathBuf, place: String },
    #[error("checkpoint {path} is inconsistent: {what}; delete it (the run starts over)")]
    Invalid { path: PathBuf, what: String },
    #[error(
        "checkpoint {path} belongs to another run ({what}); delete it or give this run another --state-file (the run starts over)"
    )]
    Foreign { path: PathBuf, what: String },
    #[error(
        "checkpoint {path} is {age_s:.0} s old, older than the plant timeout ({limit_s:.0} s): the plant has moved on; the run starts over"
    )]
    Stale {
        path: PathBuf,
        age_s: f64,
        limit_s: f64,
    },
}

/// What a checkpoint must match to be resumed: this run's configuration
/// and the plant's dimensions.
#[derive(Debug, Clone, PartialEq)]
pub struct RunIdentity {
    pub loop_name: String,
    pub method: Method,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    pub seed: u64,
    pub p: usize,
    pub r: usize,
}

/// What a checkpoint holds (JSON).
#[derive(Serialize, Deserialize)]
pub(crate) struct Checkpoint {
    pub format_version: u32,
    pub loop_name: String,
    pub method: Method,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    pub seed: u64,
    pub p: usize,
    pub r: usize,
    pub learner: Learner,
    pub session: Session,
    pub phase: Phase,
    /// Step the final gain was scheduled for.
    pub final_scheduled: Option<u64>,
    /// The last state processed: (step, session, applied gain, flags, x).
    pub last_state: Option<(u64, u64, u64, u32, Vec<f64>)>,
    pub counters: Counters,
    pub written_ns: u64,
}

/// The tallies of the run so far that a resumed estimator continues (the
/// report's counters and the switch's timing); nothing the estimator
/// decides on.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub(crate) struct Counters {
    pub samples: u64,
    pub lost_samples: u64,
    pub out_of_order: u64,
    pub off_schedule_pairs: u64,
    pub rejected_states: u64,
    pub plant_silences: u64,
    pub plant_restarts: u64,
    pub checkpoints_written: u64,
    pub schedule_start: u64,
    pub switch_step: Option<u64>,
    pub last_sample_ns: Option<u64>,
    pub last_sample_seen_ns: Option<u64>,
    pub learned_published_ns: Option<u64>,
    pub fit_ns: Option<u64>,
}

impl Counters {
    pub(crate) fn of(r: &EstimatorReport) -> Self {
        Counters {
            samples: r.samples,
            lost_samples: r.lost_samples,
            out_of_order: r.out_of_order,
            off_schedule_pairs: r.off_schedule_pairs,
            rejected_states: r.rejected_states,
            plant_silences: r.plant_silences,
            plant_restarts: r.plant_restarts,
            checkpoints_written: r.checkpoints_written,
            schedule_start: r.schedule_start,
            switch_step: r.switch_step,
            last_sample_ns: r.last_sample_ns,
            last_sample_seen_ns: r.last_sample_seen_ns,
            learned_published_ns: r.learned_published_ns,
            fit_ns: r.fit_ns,
        }
    }

    /// Continues these tallies in `r`.
    pub(crate) fn restore_into(&self, r: &mut EstimatorReport) {
        r.samples = self.samples;
        r.lost_samples = self.lost_samples;
        r.out_of_order = self.out_of_order;
        r.off_schedule_pairs = self.off_schedule_pairs;
        r.rejected_states = self.rejected_states;
        r.plant_silences = self.plant_silences;
        r.plant_restarts = self.plant_restarts;
        r.checkpoints_written = self.checkpoints_written;
        r.schedule_start = self.schedule_start;
        r.switch_step = self.switch_step;
        r.last_sample_ns = self.last_sample_ns;
        r.last_sample_seen_ns = self.last_sample_seen_ns;
        r.learned_published_ns = self.learned_published_ns;
        r.fit_ns = self.fit_ns;
    }
}

/// A bounded-exploration checkpoint (JSON): the run's identity, the
/// estimator's pure core ([`BoundedCore`]: the learner's data, phase and
/// gains, the wire-id base, learner time), the last state processed, the
/// report's tallies so far and the peak seen.
#[derive(Serialize, Deserialize)]
pub(crate) struct BoundedCheckpoint {
    pub format_version: u32,
    /// [`BOUNDED_VARIANT`].
    pub exploration: String,
    pub loop_name: String,
    pub method: Method,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    pub seed: u64,
    pub p: usize,
    pub r: usize,
    pub strategy: Strategy,
    pub core: BoundedCore,
    /// The last state processed: (step, session, applied gain, flags, x).
    pub last_state: Option<(u64, u64, u64, u32, Vec<f64>)>,
    /// Largest state norm seen under exploration and recovery gains.
    pub peak: f64,
    pub counters: Counters,
    pub written_ns: u64,
}

/// Only the version and the variant, read first so that a file of another
/// format is refused as such, not as a parse error somewhere inside.
#[derive(Deserialize)]
struct VersionOnly {
    format_version: Option<u32>,
    exploration: Option<String>,
}

/// Reads `path`'s text and checks its version and variant.
fn read_versioned(path: &Path, bounded: bool) -> Result<Option<String>, CheckpointError> {
    let Some(text) = read_trusted(path)? else {
        return Ok(None);
    };
    let version: VersionOnly =
        serde_json::from_str(&text).map_err(|e| parse_error(path, &text, &e))?;
    if version.format_version != Some(FORMAT_VERSION) {
        return Err(CheckpointError::Version {
            path: path.to_path_buf(),
            found: match version.format_version {
                Some(v) => format!("format version {v}"),
                None => "no format version (an older build)".into(),
            },
            expected: FORMAT_VERSION,
        });
    }
    let is_bounded = version.exploration.as_deref() == Some(BOUNDED_VARIANT);
    if is_bounded != bounded {
        let name = |b: bool| {
            if b {
                "bounded exploration (--exploration bounded)"
            } else {
                "the paper's schedule (--exploration paper)"
            }
        };
        return Err(CheckpointError::Foreign {
            path: path.to_path_buf(),
            what: format!(
                "written by an estimator running {}; this one runs {}",
                name(is_bounded),
                name(bounded)
            ),
        });
    }
    Ok(Some(text))
}

/// The identity mismatch message of two runs.
fn mismatch(mine: &RunIdentity, id: &RunIdentity) -> String {
    format!(
        "written for loop `{}`, {} with k = {}, sigma = {}, T = {}, seed {}, p = {}, r = {}; this run is loop `{}`, {} with k = {}, sigma = {}, T = {}, seed {}, p = {}, r = {}",
        mine.loop_name,
        mine.method,
        mine.episodes,
        mine.sigma,
        mine.horizon,
        mine.seed,
        mine.p,
        mine.r,
        id.loop_name,
        id.method,
        id.episodes,
        id.sigma,
        id.horizon,
        id.seed,
        id.p,
        id.r
    )
}

/// The report's tallies are in range.
fn check_counters(
    rep: &Counters,
    invalid: impl Fn(String) -> CheckpointError,
) -> Result<(), CheckpointError> {
    let counters = [
        ("samples", rep.samples),
        ("lost_samples", rep.lost_samples),
        ("out_of_order", rep.out_of_order),
        ("off_schedule_pairs", rep.off_schedule_pairs),
        ("rejected_states", rep.rejected_states),
        ("plant_silences", rep.plant_silences),
        ("plant_restarts", rep.plant_restarts),
        ("checkpoints_written", rep.checkpoints_written),
        ("schedule_start", rep.schedule_start),
        ("switch_step", rep.switch_step.unwrap_or(0)),
    ];
    if let Some((name, v)) = counters.iter().find(|(_, v)| *v >= MAX_COUNT) {
        return Err(invalid(format!("counters.{name} = {v} out of range")));
    }
    Ok(())
}

/// The last state processed has p finite entries and steps in range.
fn check_last_state(
    last: &Option<(u64, u64, u64, u32, Vec<f64>)>,
    p: usize,
    invalid: impl Fn(String) -> CheckpointError,
    non_finite: impl Fn(&str) -> CheckpointError,
) -> Result<(), CheckpointError> {
    if let Some((step, _, gain, _, x)) = last {
        if x.len() != p {
            return Err(invalid(format!(
                "the last state has {} entries, expected p = {p}",
                x.len()
            )));
        }
        if !x.iter().all(|v| v.is_finite()) {
            return Err(non_finite("last_state"));
        }
        if *step >= MAX_COUNT || *gain >= MAX_COUNT {
            return Err(invalid(format!(
                "the last state's step {step} or gain id {gain} out of range"
            )));
        }
    }
    Ok(())
}

impl BoundedCheckpoint {
    /// Writes the checkpoint to `path` (atomically, mode 0600, never
    /// through a symbolic link).
    pub(crate) fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let write = |source| CheckpointError::Write {
            path: path.to_path_buf(),
            source,
        };
        let text = serde_json::to_string(self).map_err(|e| write(std::io::Error::other(e)))?;
        crate::files::write_private(path, text.as_bytes()).map_err(write)
    }

    /// The bounded checkpoint at `path` if there is one and the run `id`
    /// with `strategy` may resume it (the same checks as
    /// [`Checkpoint::load`], plus the strategy); `Ok(None)`: no file.
    pub(crate) fn load(
        path: &Path,
        id: &RunIdentity,
        strategy: &Strategy,
        max_age: Duration,
    ) -> Result<Option<BoundedCheckpoint>, CheckpointError> {
        let Some(text) = read_versioned(path, true)? else {
            return Ok(None);
        };
        let ck: BoundedCheckpoint =
            serde_json::from_str(&text).map_err(|e| parse_error(path, &text, &e))?;
        let mine = RunIdentity {
            loop_name: ck.loop_name.clone(),
            method: ck.method,
            episodes: ck.episodes,
            sigma: ck.sigma,
            horizon: ck.horizon,
            seed: ck.seed,
            p: ck.p,
            r: ck.r,
        };
        if &mine != id {
            return Err(CheckpointError::Foreign {
                path: path.to_path_buf(),
                what: mismatch(&mine, id),
            });
        }
        if &ck.strategy != strategy {
            return Err(CheckpointError::Foreign {
                path: path.to_path_buf(),
                what: format!(
                    "written for the {} learner with peak bound {}; this run is {} with peak bound {}",
                    ck.strategy.label(),
                    ck.strategy.peak_bound,
                    strategy.label(),
                    strategy.peak_bound
                ),
            });
        }
        let age = wall_ns().saturating_sub(ck.written_ns);
        if age > max_age.as_nanos() as u64 {
            return Err(CheckpointError::Stale {
                path: path.to_path_buf(),
                age_s: age as f64 / 1e9,
                limit_s: max_age.as_secs_f64(),
            });
        }
        ck.validate(path)?;
        Ok(Some(ck))
    }

    /// Every value is usable (see [`BoundedCore::check_restored`]).
    pub(crate) fn validate(&self, path: &Path) -> Result<(), CheckpointError> {
        let invalid = |what: String| CheckpointError::Invalid {
            path: path.to_path_buf(),
            what,
        };
        let non_finite = |place: &str| CheckpointError::NonFinite {
            path: path.to_path_buf(),
            place: place.to_string(),
        };
        let cfg = LearnerConfig {
            method: self.method,
            episodes: self.episodes,
            sigma: self.sigma,
            horizon: self.horizon,
            noise_floor: self.core.learner().config().noise_floor,
        };
        self.core
            .check_restored(&cfg, &self.strategy, self.p, self.r, MAX_COUNT)
            .map_err(|e| match e {
                RestoreError::NonFinite(place) => non_finite(&place),
                RestoreError::Inconsistent(what) => invalid(what),
            })?;
        if !(self.peak.is_finite() && self.peak >= 0.0) {
            return Err(non_finite("peak (or it is negative)"));
        }
        check_last_state(&self.last_state, self.p, invalid, non_finite)?;
        check_counters(&self.counters, invalid)
    }
}

/// Wall-clock nanoseconds since the epoch (the checkpoint's age).
pub(crate) fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Checkpoint {
    /// The checkpoint of run `id` at this point: the core's state and the
    /// report's tallies.
    pub(crate) fn new(id: &RunIdentity, state: PaperState, report: &EstimatorReport) -> Self {
        Checkpoint {
            format_version: FORMAT_VERSION,
            loop_name: id.loop_name.clone(),
            method: id.method,
            episodes: id.episodes,
            sigma: id.sigma,
            horizon: id.horizon,
            seed: id.seed,
            p: id.p,
            r: id.r,
            learner: state.learner,
            session: state.session,
            phase: state.phase,
            final_scheduled: state.final_scheduled,
            last_state: state
                .last
                .map(|l| (l.step, l.session, l.applied_gain_id, l.flags, l.x)),
            counters: Counters::of(report),
            written_ns: wall_ns(),
        }
    }

    /// The core's state saved here.
    pub(crate) fn state(&self) -> PaperState {
        PaperState {
            learner: self.learner.clone(),
            session: self.session.clone(),
            phase: self.phase.clone(),
            last: self
                .last_state
                .clone()
                .map(|(step, session, applied_gain_id, flags, x)| LastState {
                    step,
                    session,
                    applied_gain_id,
                    flags,
                    x,
                }),
            final_scheduled: self.final_scheduled,
        }
    }

    /// Writes the checkpoint to `path` (atomically, mode 0600, never
    /// through a symbolic link).
    pub(crate) fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let write = |source| CheckpointError::Write {
            path: path.to_path_buf(),
            source,
        };
        let text =
            serde_json::to_string_pretty(self).map_err(|e| write(std::io::Error::other(e)))?;
        crate::files::write_private(path, text.as_bytes()).map_err(write)
    }

    /// The checkpoint at `path` if there is one and it may be resumed by
    /// the run `id` (see the module docs); `Ok(None)` when there is no file.
    pub(crate) fn load(
        path: &Path,
        id: &RunIdentity,
        max_age: Duration,
    ) -> Result<Option<Checkpoint>, CheckpointError> {
        let Some(text) = read_versioned(path, false)? else {
            return Ok(None);
        };
        let ck: Checkpoint =
            serde_json::from_str(&text).map_err(|e| parse_error(path, &text, &e))?;
        ck.matches(path, id)?;
        let age = wall_ns().saturating_sub(ck.written_ns);
        if age > max_age.as_nanos() as u64 {
            return Err(CheckpointError::Stale {
                path: path.to_path_buf(),
                age_s: age as f64 / 1e9,
                limit_s: max_age.as_secs_f64(),
            });
        }
        ck.validate(path)?;
        Ok(Some(ck))
    }

    /// The checkpoint belongs to the run `id`.
    fn matches(&self, path: &Path, id: &RunIdentity) -> Result<(), CheckpointError> {
        let mine = RunIdentity {
            loop_name: self.loop_name.clone(),
            method: self.method,
            episodes: self.episodes,
            sigma: self.sigma,
            horizon: self.horizon,
            seed: self.seed,
            p: self.p,
            r: self.r,
        };
        if &mine == id {
            return Ok(());
        }
        let what = mismatch(&mine, id);
        Err(CheckpointError::Foreign {
            path: path.to_path_buf(),
            what,
        })
    }

    /// Every value is usable: finite numbers, dimensions that match the
    /// run, counts in range.
    pub(crate) fn validate(&self, path: &Path) -> Result<(), CheckpointError> {
        let invalid = |what: String| CheckpointError::Invalid {
            path: path.to_path_buf(),
            what,
        };
        let non_finite = |place: &str| CheckpointError::NonFinite {
            path: path.to_path_buf(),
            place: place.to_string(),
        };
        let (p, r, k) = (self.p, self.r, self.episodes);
        let cfg = LearnerConfig {
            method: self.method,
            episodes: k,
            sigma: self.sigma,
            horizon: self.horizon,
            noise_floor: self.learner.config().noise_floor,
        };
        self.learner
            .check_restored(&cfg, p, r)
            .map_err(|e| match e {
                RestoreError::NonFinite(place) => non_finite(&place),
                RestoreError::Inconsistent(what) => invalid(what),
            })?;
        let s = &self.session;
        if s.sent > k {
            return Err(invalid(format!(
                "session.sent = {} exceeds k = {k}",
                s.sent
            )));
        }
        // t_floor passes the exploration when a plant restarts after it.
        if s.t_floor >= MAX_COUNT {
            return Err(invalid(format!(
                "session.t_floor = {} out of range",
                s.t_floor
            )));
        }
        // (Session ids are random 64-bit numbers, only ever compared.)
        if s.first_id == 0 || s.first_id >= MAX_COUNT || s.base.unsigned_abs() >= MAX_COUNT {
            return Err(invalid(format!(
                "session base {} or first gain id {} out of range",
                s.base, s.first_id
            )));
        }
        if let Phase::Learned(fit) = &self.phase {
            let l = &fit.gain;
            if l.len() != p * r {
                return Err(invalid(format!(
                    "the learned gain has {} entries, expected {} (r x p = {r} x {p})",
                    l.len(),
                    p * r
                )));
            }
            let numbers = l
                .iter()
                .chain(fit.theta_hat.iter().flatten())
                .chain(fit.learned_gain.iter().flatten())
                .chain(fit.riccati_k.iter().flatten())
                .chain(std::iter::once(&fit.estimated_rho))
                .chain(fit.predicted_rms_norm.iter());
            if !numbers.into_iter().all(|v| v.is_finite()) {
                return Err(non_finite("phase.Learned"));
            }
            if let Some(e) = fit.skipped_episodes.iter().find(|e| **e >= k) {
                return Err(invalid(format!(
                    "skipped episode {e} out of range for k = {k}"
                )));
            }
        }
        check_last_state(&self.last_state, p, invalid, non_finite)?;
        if let Some(v) = self.final_scheduled.filter(|v| *v >= MAX_COUNT) {
            return Err(invalid(format!("final_scheduled = {v} out of range")));
        }
        check_counters(&self.counters, invalid)
    }
}

/// The text of `path` if it is a regular file of this user that group and
/// others cannot write (checked on the open descriptor, so the file read is
/// the file checked); `None` if there is none.
fn read_trusted(path: &Path) -> Result<Option<String>, CheckpointError> {
    let p = || path.to_path_buf();
    let file = match std::fs::OpenOptions::new()
        .read(true)
        // No symbolic link; no blocking on a FIFO planted in its place.
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
    {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) if e.raw_os_error() == Some(libc::ELOOP) => {
            return Err(CheckpointError::Symlink { path: p() });
        }
        Err(source) => return Err(CheckpointError::Read { path: p(), source }),
    };
    let meta = file
        .metadata()
        .map_err(|source| CheckpointError::Read { path: p(), source })?;
    if !meta.is_file() {
        return Err(CheckpointError::NotRegular { path: p() });
    }
    let me = crate::files::current_uid();
    if meta.uid() != me {
        return Err(CheckpointError::Owner {
            path: p(),
            owner: meta.uid(),
            me,
        });
    }
    let mode = meta.mode() & 0o7777;
    if mode & 0o022 != 0 {
        return Err(CheckpointError::Writable { path: p(), mode });
    }
    if meta.len() > MAX_CHECKPOINT_BYTES {
        return Err(CheckpointError::TooLarge {
            path: p(),
            size: meta.len(),
        });
    }
    let mut text = String::new();
    file.take(MAX_CHECKPOINT_BYTES + 1)
        .read_to_string(&mut text)
        .map_err(|source| CheckpointError::Read { path: p(), source })?;
    Ok(Some(text))
}

/// A parse error, named as a non-finite number when that is what stopped
/// the parser: JSON has no NaN or infinity (serde_json writes them as
/// `null`), so a `NaN`, `Infinity`, `null` or out-of-range number where a
/// number belongs is one.
fn parse_error(path: &Path, text: &str, e: &serde_json::Error) -> CheckpointError {
    let msg = e.to_string();
    // The token at (or just before) the error position.
    let offset = text
        .split_inclusive('\n')
        .take(e.line().saturating_sub(1))
        .map(str::len)
        .sum::<usize>()
        + e.column().saturating_sub(1);
    let in_token = |c: char| c.is_ascii_alphanumeric() || matches!(c, '-' | '+' | '.');
    let head = text.get(..offset.min(text.len())).unwrap_or(text);
    let start = head
        .char_indices()
        .rev()
        .find(|(_, c)| !in_token(*c))
        .map_or(0, |(i, c)| i + c.len_utf8());
    let token: String = text
        .get(start..)
        .unwrap_or_default()
        .chars()
        .take_while(|c| in_token(*c))
        .collect();
    let lower = token.trim_start_matches(['-', '+']).to_ascii_lowercase();
    let non_finite_token = matches!(lower.as_str(), "nan" | "inf" | "infinity")
        || (lower == "null" && msg.contains("expected f64"))
        || msg.contains("number out of range");
    if non_finite_token {
        CheckpointError::NonFinite {
            path: path.to_path_buf(),
            place: format!("`{token}` at line {} column {}", e.line(), e.column()),
        }
    } else {
        CheckpointError::Parse {
            path: path.to_path_buf(),
            message: msg,
        }
    }
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt;

    use nalgebra::DMatrix;
    use rand::SeedableRng;

    use super::*;
    use crate::math::scaled::ScaledVec;

    const P: usize = 2;
    const R: usize = 1;

    fn identity() -> RunIdentity {
        RunIdentity {
            loop_name: "ck-test".into(),
            method: Method::Sf,
            episodes: 3,
            sigma: 1.0,
            horizon: 60,
            seed: 7,
            p: P,
            r: R,
        }
    }

    /// A checkpoint as the estimator writes it, with some rows fitted.
    fn checkpoint() -> Checkpoint {
        let id = identity();
        let cfg = LearnerConfig {
            method: id.method,
            episodes: id.episodes,
            sigma: id.sigma,
            horizon: id.horizon,
            noise_floor: 0.01,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(id.seed);
        let mut learner = Learner::new(
            cfg,
            &DMatrix::identity(P, P),
            &DMatrix::identity(R, R),
            &mut rng,
        )
        .unwrap();
        for t in 0..10u64 {
            let x = ScaledVec::from_plain(&[1.0 + t as f64, 0.5 * t as f64]);
            let y = ScaledVec::from_plain(&[2.0 - t as f64, 0.25]);
            learner.observe(t, &x, &y);
        }
        Checkpoint {
            format_version: FORMAT_VERSION,
            loop_name: id.loop_name,
            method: id.method,
            episodes: id.episodes,
            sigma: id.sigma,
            horizon: id.horizon,
            seed: id.seed,
            p: P,
            r: R,
            learner,
            session: Session {
                // Session ids are random 64-bit numbers.
                id: 0xF00D_0000_0000_0003,
                base: 40,
                t_floor: 0,
                first_id: 1,
                sent: 2,
                learned_sent: false,
            },
            phase: Phase::Exploring,
            final_scheduled: None,
            last_state: Some((50, 0xF00D_0000_0000_0003, 1, 0, vec![0.5, -0.25])),
            counters: Counters {
                samples: 11,
                ..Counters::default()
            },
            written_ns: wall_ns(),
        }
    }

    fn load(path: &Path) -> Result<Option<Checkpoint>, CheckpointError> {
        Checkpoint::load(path, &identity(), Duration::from_secs(60))
    }

    /// Writes `ck`, edits its JSON with `edit`, and loads it back.
    fn edited(ck: &Checkpoint, edit: impl FnOnce(&mut serde_json::Value)) -> CheckpointError {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.json");
        let mut v = serde_json::to_value(ck).unwrap();
        edit(&mut v);
        crate::files::write_private(&path, v.to_string().as_bytes()).unwrap();
        match load(&path) {
            Err(e) => e,
            Ok(_) => panic!("an edited checkpoint was accepted"),
        }
    }

    #[test]
    fn a_checkpoint_of_this_build_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.json");
        let ck = checkpoint();
        ck.save(&path).unwrap();
        let meta = std::fs::metadata(&path).unwrap();
        assert_eq!(meta.permissions().mode() & 0o777, 0o600);
        let back = load(&path).unwrap().expect("a checkpoint");
        assert_eq!(back.format_version, FORMAT_VERSION);
        assert_eq!(back.last_state, ck.last_state);
        assert_eq!(back.session.sent, 2);
        assert_eq!(back.counters.samples, 11);
        assert_eq!(back.state().last.map(|l| l.step), Some(50));
        // The fitted statistics survive exactly.
        assert_eq!(
            serde_json::to_string(&back.learner).unwrap(),
            serde_json::to_string(&ck.learner).unwrap()
        );
        assert_eq!(
            back.learner.episode_summaries()[0].used_rows,
            ck.learner.episode_summaries()[0].used_rows
        );
        // No file: nothing to resume, no error.
        assert!(load(&dir.path().join("none.json")).unwrap().is_none());
    }

    #[test]
    fn a_checkpoint_of_another_version_is_refused_by_name() {
        let ck = checkpoint();
        // 2: a build before the bounded variant; 4: a later build.
        for old in [1, 2, 4] {
            let e = edited(&ck, |v| v["format_version"] = old.into());
            assert!(
                matches!(&e, CheckpointError::Version { found, expected: FORMAT_VERSION, .. } if *found == format!("format version {old}")),
                "{e}"
            );
            assert!(e.to_string().contains("another build"), "{e}");
        }
        let e = edited(&ck, |v| {
            v.as_object_mut().unwrap().remove("format_version");
        });
        assert!(e.to_string().contains("no format version"), "{e}");
    }

    #[test]
    fn non_finite_numbers_wrong_dimensions_and_bad_counts_are_refused() {
        let ck = checkpoint();
        // JSON has no NaN: serde_json writes one as null, a hand-edited
        // file may hold the token itself.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.json");
        let mut v = serde_json::to_value(&ck).unwrap();
        v["last_state"][4][0] = "@NAN@".into();
        let text = v.to_string().replace("\"@NAN@\"", "NaN");
        crate::files::write_private(&path, text.as_bytes()).unwrap();
        let e = load(&path).err().expect("refused");
        assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
        assert!(e.to_string().contains("`NaN`"), "{e}");
        let e = edited(&ck, |v| v["last_state"][4][0] = serde_json::Value::Null);
        assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
        let text =
            serde_json::to_string(&ck)
                .unwrap()
                .replacen("\"sigma\":1.0", "\"sigma\":1e999", 1);
        crate::files::write_private(&path, text.as_bytes()).unwrap();
        let e = load(&path).err().expect("refused");
        assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
        // Dimensions.
        let e = edited(&ck, |v| {
            v["last_state"][4].as_array_mut().unwrap().push(1.0.into())
        });
        assert!(matches!(e, CheckpointError::Invalid { .. }), "{e}");
        assert!(e.to_string().contains("expected p = 2"), "{e}");
        let e = edited(&ck, |v| {
            v["phase"] = serde_json::json!({"Learned": {
                "gain": [1.0, 2.0, 3.0], "theta_hat": [], "learned_gain": [],
                "riccati_k": [], "estimated_rho": 0.5, "skipped_episodes": [],
                "predicted_rms_norm": null}})
        });
        assert!(e.to_string().contains("learned gain has 3 entries"), "{e}");
        let e = edited(&ck, |v| {
            v["learner"]["episodes"][1]["ls"]["r"]
                .as_array_mut()
                .unwrap()
                .pop();
        });
        assert!(e.to_string().contains("learner.episodes[1]"), "{e}");
        let e = edited(&ck, |v| {
            v["learner"]["gains"].as_array_mut().unwrap().pop();
        });
        assert!(
            e.to_string().contains("2 exploration gains for k = 3"),
            "{e}"
        );
        // Counts.
        let e = edited(&ck, |v| v["session"]["sent"] = 4.into());
        assert!(
            e.to_string().contains("session.sent = 4 exceeds k = 3"),
            "{e}"
        );
        let e = edited(&ck, |v| v["counters"]["lost_samples"] = u64::MAX.into());
        assert!(e.to_string().contains("counters.lost_samples"), "{e}");
        let e = edited(&ck, |v| {
            v["learner"]["episodes"][0]["ls"]["rows"] = 1000.into()
        });
        assert!(
            e.to_string().contains("1000 pairs in an episode of 20"),
            "{e}"
        );
    }

    #[test]
    fn another_run_or_an_old_checkpoint_is_refused() {
        let ck = checkpoint();
        let e = edited(&ck, |v| v["seed"] = 8.into());
        assert!(matches!(e, CheckpointError::Foreign { .. }), "{e}");
        let e = edited(&ck, |v| v["written_ns"] = 0.into());
        assert!(matches!(e, CheckpointError::Stale { .. }), "{e}");
        let e = edited(&ck, |v| v["learner"]["cfg"]["sigma"] = 2.0.into());
        assert!(e.to_string().contains("sigma = 2"), "{e}");
    }

    #[test]
    fn group_or_world_writable_links_and_foreign_owners_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.json");
        checkpoint().save(&path).unwrap();
        for mode in [0o620, 0o602, 0o666] {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
            let e = load(&path).err().expect("refused");
            assert!(
                matches!(e, CheckpointError::Writable { .. }),
                "{mode:o}: {e}"
            );
        }
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        assert!(load(&path).unwrap().is_some(), "readable by others is fine");
        let link = dir.path().join("link.json");
        std::os::unix::fs::symlink(&path, &link).unwrap();
        let e = load(&link).err().expect("refused");
        assert!(matches!(e, CheckpointError::Symlink { .. }), "{e}");
        let e = load(dir.path()).err().expect("refused");
        assert!(matches!(e, CheckpointError::NotRegular { .. }), "{e}");
        if crate::files::current_uid() == 0 {
            std::os::unix::fs::chown(&path, Some(65534), None).unwrap();
            let e = load(&path).err().expect("refused");
            assert!(
                matches!(e, CheckpointError::Owner { owner: 65534, .. }),
                "{e}"
            );
        }
    }

    #[test]
    fn a_link_at_the_temp_name_is_not_followed_when_saving() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.json");
        let victim = dir.path().join("victim");
        std::fs::write(&victim, "precious").unwrap();
        std::os::unix::fs::symlink(&victim, crate::files::temp_path_for(&path)).unwrap();
        checkpoint().save(&path).unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
        assert!(load(&path).unwrap().is_some());
    }

    /// A bounded checkpoint as the estimator writes it, mid-exploration.
    fn bounded() -> (BoundedCheckpoint, Strategy) {
        use crate::roles::bounded::BoundedCore;
        let id = identity();
        let cfg = LearnerConfig {
            method: id.method,
            episodes: id.episodes,
            sigma: id.sigma,
            horizon: id.horizon,
            noise_floor: 1.0,
        };
        let strategy = Strategy::safe();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(id.seed);
        let learner = crate::learn::BoundedLearner::new(
            cfg,
            strategy,
            &DMatrix::identity(P, P),
            &DMatrix::identity(R, R),
            &mut rng,
        )
        .unwrap();
        let (mut core, g0) = BoundedCore::new(learner, 0xF00D, 10, 1, 100, 1000);
        for t in 0..3u64 {
            let x = [1.0 + t as f64, 0.5];
            let y = [2.0 - t as f64, 0.25];
            core.on_pair(10 + t, &x, g0.id, false, &y);
        }
        let ck = BoundedCheckpoint {
            format_version: FORMAT_VERSION,
            exploration: BOUNDED_VARIANT.into(),
            loop_name: id.loop_name,
            method: id.method,
            episodes: id.episodes,
            sigma: id.sigma,
            horizon: id.horizon,
            seed: id.seed,
            p: P,
            r: R,
            strategy,
            core,
            last_state: Some((13, 0xF00D, g0.id, 0, vec![0.5, -0.25])),
            peak: 3.0,
            counters: Counters {
                samples: 4,
                ..Counters::default()
            },
            written_ns: wall_ns(),
        };
        (ck, strategy)
    }

    fn load_bounded(
        path: &Path,
        s: &Strategy,
    ) -> Result<Option<BoundedCheckpoint>, CheckpointError> {
        BoundedCheckpoint::load(path, &identity(), s, Duration::from_secs(60))
    }

    /// Writes the bounded `ck`, edits its JSON with `edit`, loads it back.
    fn bounded_edited(
        ck: &BoundedCheckpoint,
        s: &Strategy,
        edit: impl FnOnce(&mut serde_json::Value),
    ) -> CheckpointError {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.json");
        let mut v = serde_json::to_value(ck).unwrap();
        edit(&mut v);
        crate::files::write_private(&path, v.to_string().as_bytes()).unwrap();
        match load_bounded(&path, s) {
            Err(e) => e,
            Ok(_) => panic!("an edited bounded checkpoint was accepted"),
        }
    }

    #[test]
    fn a_bounded_checkpoint_round_trips_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.json");
        let (ck, s) = bounded();
        ck.save(&path).unwrap();
        let meta = std::fs::metadata(&path).unwrap();
        assert_eq!(meta.permissions().mode() & 0o777, 0o600);
        let back = load_bounded(&path, &s).unwrap().expect("a checkpoint");
        // The whole state machine survives exactly (an infinite minimum
        // of the recovery, written as null, included).
        assert_eq!(
            serde_json::to_string(&back.core).unwrap(),
            serde_json::to_string(&ck.core).unwrap()
        );
        assert_eq!(back.core.learner().rows(), 3);
        assert_eq!(back.last_state, ck.last_state);
        assert_eq!(back.peak, 3.0);
        // Each estimator refuses the other's variant by name.
        let e = load(&path).err().expect("the paper's estimator refuses it");
        assert!(matches!(e, CheckpointError::Foreign { .. }), "{e}");
        assert!(
            e.to_string()
                .contains("bounded exploration (--exploration bounded)"),
            "{e}"
        );
        checkpoint().save(&path).unwrap();
        let e = load_bounded(&path, &s).err().expect("refused");
        assert!(
            e.to_string()
                .contains("the paper's schedule (--exploration paper)"),
            "{e}"
        );
    }

    #[test]
    fn a_bounded_checkpoint_of_another_version_run_or_learner_is_refused() {
        let (ck, s) = bounded();
        for old in [1, 2, 4] {
            let e = bounded_edited(&ck, &s, |v| v["format_version"] = old.into());
            assert!(matches!(e, CheckpointError::Version { .. }), "{e}");
            assert!(
                e.to_string().contains(&format!("format version {old}")),
                "{e}"
            );
        }
        let e = bounded_edited(&ck, &s, |v| v["seed"] = 8.into());
        assert!(matches!(e, CheckpointError::Foreign { .. }), "{e}");
        let other = Strategy {
            commit: crate::learn::Commit::Schedule,
            ..s
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.json");
        ck.save(&path).unwrap();
        let e = load_bounded(&path, &other).err().expect("refused");
        assert!(
            e.to_string().contains("bounded/pooled/confidence learner"),
            "{e}"
        );
        let e = bounded_edited(&ck, &s, |v| v["written_ns"] = 0.into());
        assert!(matches!(e, CheckpointError::Stale { .. }), "{e}");
    }

    #[test]
    fn a_bounded_checkpoint_with_bad_numbers_or_indices_is_refused() {
        let (ck, s) = bounded();
        let e = bounded_edited(&ck, &s, |v| {
            v["core"]["learner"]["gains"][0]["gain"][0][0] = serde_json::Value::Null
        });
        assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
        let e = bounded_edited(&ck, &s, |v| v["core"]["learner"]["current"] = 5.into());
        assert!(matches!(e, CheckpointError::Invalid { .. }), "{e}");
        assert!(e.to_string().contains("current gain 5 of 1"), "{e}");
        let e = bounded_edited(&ck, &s, |v| {
            v["core"]["learner"]["phase"] = "learned".into()
        });
        assert!(e.to_string().contains("phase learned"), "{e}");
        let e = bounded_edited(&ck, &s, |v| {
            v["core"]["learner"]["pooled"]["r"]
                .as_array_mut()
                .unwrap()
                .pop();
        });
        assert!(e.to_string().contains("learner.pooled"), "{e}");
        let e = bounded_edited(&ck, &s, |v| v["core"]["learner"]["deadline"] = 7.into());
        assert!(e.to_string().contains("deadline 7"), "{e}");
        let e = bounded_edited(&ck, &s, |v| v["core"]["first_id"] = 0.into());
        assert!(e.to_string().contains("first_id = 0"), "{e}");
        let e = bounded_edited(&ck, &s, |v| v["core"]["first_id"] = u64::MAX.into());
        assert!(e.to_string().contains("out of range"), "{e}");
        let e = bounded_edited(&ck, &s, |v| v["peak"] = (-1.0).into());
        assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
        let e = bounded_edited(&ck, &s, |v| {
            v["last_state"][4].as_array_mut().unwrap().push(1.0.into())
        });
        assert!(e.to_string().contains("expected p = 2"), "{e}");
    }
}
