//! The estimator's checkpoint: the progress of a run (the learner's pure
//! core, the loop's tallies), written while the run goes on so that a
//! restarted estimator resumes instead of starting over.
//!
//! One type for both learners, [`Checkpoint<S>`]: the run's identity
//! ([`RunIdentity`], once), the core's own saved state `S` (its serde lives
//! beside the core: [`Restorable`], the copper-rs `Freezable` idea), the
//! loop's [`Counters`] and the time it was written. The field `variant`
//! ([`Restorable::VARIANT`]: `paper` or `bounded`) tells the learners apart;
//! an estimator refuses the other's by name ([`CheckpointError::Foreign`]).
//!
//! * Format: one compact JSON object whose first field is
//!   `format_version` ([`FORMAT_VERSION`]); a file of another version (or
//!   none: an older build) is refused by name.
//! * Written with [`crate::files::write_private`]: a fresh 0600 file,
//!   created exclusively and never through a symbolic link, renamed over
//!   the old one.
//! * Loaded ([`Checkpoint::load`]) only when the file is a regular file (not
//!   a symbolic link), owned by this user and not writable by group or
//!   others (checked on the open descriptor), parses, has this format
//!   version and variant, belongs to this run (loop, method, k, sigma, T,
//!   seed, the learner's strategy, the plant's p and r), is younger than the
//!   plant timeout, and every value in it passes [`Checkpoint::validate`]
//!   (the core's [`Restorable::check_restored`]: finite numbers, matching
//!   dimensions, counts in range). Anything else is a [`CheckpointError`]
//!   that says why; the estimator logs it, reports it
//!   (`checkpoint_refused`) and starts over.

use std::io::Read as _;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::counters::Counters;
use super::wire::LastState;
use crate::algorithm::{LearnerConfig, Method, RestoreError};
use crate::learn::Strategy;

/// The checkpoint format this build writes and reads. Version 2: the
/// core's phase and the report's counters instead of the whole report.
/// Version 3: the bounded variant. Version 4: one format for both
/// learners (`variant`, `run`, `core`, `counters`), compact JSON.
pub const FORMAT_VERSION: u32 = 4;

/// Larger files are refused unread (a real checkpoint is a few KiB).
pub const MAX_CHECKPOINT_BYTES: u64 = 16 << 20;

/// Steps, ids and counters in a checkpoint stay below this, far from
/// overflow in the estimator's arithmetic.
pub const MAX_COUNT: u64 = 1 << 62;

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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunIdentity {
    pub loop_name: String,
    pub method: Method,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    pub seed: u64,
    pub p: usize,
    pub r: usize,
    /// The learner (exploration, estimator, commit rule, peak bound).
    pub strategy: Strategy,
}

impl RunIdentity {
    /// The learner's configuration of this run, with the noise floor the
    /// learner was made with.
    pub fn learner_config(&self, noise_floor: f64) -> LearnerConfig {
        LearnerConfig {
            method: self.method,
            episodes: self.episodes,
            sigma: self.sigma,
            horizon: self.horizon,
            noise_floor,
        }
    }

    /// Why `self` (the checkpoint's) is not `other` (this run's).
    fn mismatch(&self, other: &RunIdentity) -> String {
        if self.strategy != other.strategy {
            return format!(
                "written for the {} learner with peak bound {}; this run is {} with peak bound {}",
                self.strategy.label(),
                self.strategy.peak_bound,
                other.strategy.label(),
                other.strategy.peak_bound
            );
        }
        let show = |i: &RunIdentity| {
            format!(
                "loop `{}`, {} with k = {}, sigma = {}, T = {}, seed {}, p = {}, r = {}",
                i.loop_name, i.method, i.episodes, i.sigma, i.horizon, i.seed, i.p, i.r
            )
        };
        format!("written for {}; this run is {}", show(self), show(other))
    }
}

/// A core's saved state, as a checkpoint holds it: its own serde, and the
/// checks a state read back must pass before a core is built from it.
pub trait Restorable: Serialize + DeserializeOwned {
    /// The checkpoint's `variant` field.
    const VARIANT: &'static str;
    /// For people: which estimator writes this variant.
    const DESCRIPTION: &'static str;
    /// Every value is usable for run `run`: finite numbers, dimensions
    /// that match, ids and steps below `max_count`.
    fn check_restored(&self, run: &RunIdentity, max_count: u64) -> Result<(), RestoreError>;
}

/// What a checkpoint holds (JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Checkpoint<S> {
    pub format_version: u32,
    /// [`Restorable::VARIANT`] of `S`.
    pub variant: String,
    pub run: RunIdentity,
    pub core: S,
    pub counters: Counters,
    pub written_ns: u64,
}

/// Only the version and the variant, read first so that a file of another
/// format is refused as such, not as a parse error somewhere inside.
#[derive(Deserialize)]
struct VersionOnly {
    format_version: Option<u32>,
    variant: Option<String>,
}

/// Wall-clock nanoseconds since the epoch (the checkpoint's age).
pub(crate) fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// The last state a core processed has `p` finite entries and steps in range.
pub fn check_last_state(
    last: Option<&LastState>,
    p: usize,
    max_count: u64,
) -> Result<(), RestoreError> {
    if let Some(l) = last {
        if l.x.len() != p {
            return Err(RestoreError::Inconsistent(format!(
                "the last state has {} entries, expected p = {p}",
                l.x.len()
            )));
        }
        if !l.x.iter().all(|v| v.is_finite()) {
            return Err(RestoreError::NonFinite("the last state".into()));
        }
        if l.step >= max_count || l.applied_gain_id >= max_count {
            return Err(RestoreError::Inconsistent(format!(
                "the last state's step {} or gain id {} out of range",
                l.step, l.applied_gain_id
            )));
        }
    }
    Ok(())
}

/// The loop's tallies are in range.
fn check_counters(c: &Counters) -> Result<(), RestoreError> {
    let counters = [
        ("samples", c.samples),
        ("lost_samples", c.lost_samples),
        ("out_of_order", c.out_of_order),
        ("off_schedule_pairs", c.off_schedule_pairs),
        ("fallback_pairs", c.fallback_pairs),
        ("fallback_fitted", c.fallback_fitted),
        ("rejected_states", c.rejected_states),
        ("plant_silences", c.plant_silences),
        ("plant_restarts", c.plant_restarts),
        ("checkpoints_written", c.checkpoints_written),
        ("schedule_start", c.schedule_start),
        ("switch_step", c.switch_step.unwrap_or(0)),
        (
            "learned_scheduled_step",
            c.learned_scheduled_step.unwrap_or(0),
        ),
    ];
    if let Some((name, v)) = counters.iter().find(|(_, v)| *v >= MAX_COUNT) {
        return Err(RestoreError::Inconsistent(format!(
            "counters.{name} = {v} out of range"
        )));
    }
    if !(c.peak.is_finite() && c.peak >= 0.0) {
        return Err(RestoreError::NonFinite(
            "counters.peak (or it is negative)".into(),
        ));
    }
    Ok(())
}

impl<S: Restorable> Checkpoint<S> {
    /// The checkpoint of run `run` now: the core's saved state and the
    /// loop's tallies.
    pub fn new(run: &RunIdentity, core: S, counters: &Counters) -> Self {
        Checkpoint {
            format_version: FORMAT_VERSION,
            variant: S::VARIANT.into(),
            run: run.clone(),
            core,
            counters: counters.clone(),
            written_ns: wall_ns(),
        }
    }

    /// Writes the checkpoint to `path` (atomically, mode 0600, never
    /// through a symbolic link).
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let write = |source| CheckpointError::Write {
            path: path.to_path_buf(),
            source,
        };
        let text = serde_json::to_string(self).map_err(|e| write(std::io::Error::other(e)))?;
        crate::files::write_private(path, text.as_bytes()).map_err(write)
    }

    /// The checkpoint at `path` if there is one and it may be resumed by
    /// the run `run` (see the module docs); `Ok(None)` when there is no file.
    pub fn load(
        path: &Path,
        run: &RunIdentity,
        max_age: Duration,
    ) -> Result<Option<Self>, CheckpointError> {
        let Some(text) = read_versioned::<S>(path)? else {
            return Ok(None);
        };
        let ck: Self = serde_json::from_str(&text).map_err(|e| parse_error(path, &text, &e))?;
        if &ck.run != run {
            return Err(CheckpointError::Foreign {
                path: path.to_path_buf(),
                what: ck.run.mismatch(run),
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

    /// Every value is usable: the core's checks and the tallies in range.
    pub fn validate(&self, path: &Path) -> Result<(), CheckpointError> {
        self.core
            .check_restored(&self.run, MAX_COUNT)
            .and_then(|()| check_counters(&self.counters))
            .map_err(|e| match e {
                RestoreError::NonFinite(place) => CheckpointError::NonFinite {
                    path: path.to_path_buf(),
                    place,
                },
                RestoreError::Inconsistent(what) => CheckpointError::Invalid {
                    path: path.to_path_buf(),
                    what,
                },
            })
    }
}

/// Reads `path`'s text and checks its version and variant (`S`'s).
fn read_versioned<S: Restorable>(path: &Path) -> Result<Option<String>, CheckpointError> {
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
    let variant = version.variant.unwrap_or_default();
    if variant != S::VARIANT {
        let other = match variant.as_str() {
            "bounded" => "bounded exploration (--exploration bounded)".to_string(),
            "paper" => "the paper's schedule (--exploration paper)".to_string(),
            v => format!("an unknown learner `{v}`"),
        };
        return Err(CheckpointError::Foreign {
            path: path.to_path_buf(),
            what: format!(
                "written by an estimator running {other}; this one runs {}",
                S::DESCRIPTION
            ),
        });
    }
    Ok(Some(text))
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
