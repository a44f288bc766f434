//! The three process loops: plant, controller and estimator. Each joins
//! [`crate::transport`] to a pure stage ([`crate::sim`], a gain kernel, the
//! [`crate::algorithm::Learner`]) and writes a JSON report when it ends.

pub mod controller;
pub mod estimator;
pub mod liveness;
pub mod plant;
pub mod telemetry;

pub use estimator::{bounded, checkpoint, paper};

use std::path::PathBuf;

use crate::algorithm::AlgorithmError;
use crate::config::ConfigError;
use crate::transport::TransportError;

/// Errors that end a process loop.
#[derive(Debug, thiserror::Error)]
pub enum RoleError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Algorithm(#[from] AlgorithmError),
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Timeout(String),
    #[error("{0}")]
    Invalid(String),
}

/// Writes a role's JSON report to `path` (if given) atomically and
/// privately ([`crate::report::write_json_atomic`]).
pub fn write_report<T: serde::Serialize>(
    path: Option<&std::path::Path>,
    report: &T,
) -> Result<(), RoleError> {
    if let Some(path) = path {
        crate::report::write_json_atomic(path, report).map_err(|source| RoleError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    }
    Ok(())
}

/// A log line on stderr, prefixed with the role (stdout stays free for reports).
pub fn log(role: &str, msg: &str) {
    eprintln!("[{role}] {msg}");
}

/// Prints at most `limit` lines per kind of problem, then a summary count.
#[derive(Debug, Default)]
pub struct RateLimitedLog {
    counts: std::collections::BTreeMap<&'static str, u64>,
}

impl RateLimitedLog {
    /// Logs `msg` under `kind` unless that kind was logged `limit` times already.
    pub fn log(&mut self, role: &str, kind: &'static str, msg: &str) {
        let n = self.counts.entry(kind).or_insert(0);
        *n += 1;
        if *n <= 5 {
            log(role, msg);
        } else if *n == 6 {
            log(
                role,
                &format!("(further `{kind}` messages suppressed; counted in the report)"),
            );
        }
    }

    pub fn counts(&self) -> std::collections::BTreeMap<String, u64> {
        self.counts
            .iter()
            .map(|(k, v)| (k.to_string(), *v))
            .collect()
    }
}
