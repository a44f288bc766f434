//! The step-attribution probe: per-step CLOCK_MONOTONIC timestamps that
//! the plant and the controller take anyway (or one more, after a send),
//! kept in memory while the loop runs and written at its end, so the
//! latency bench can split a step into its stages (plant publish, hop to
//! the controller, compute, controller publish, hop back).
//!
//! Off unless the environment variable [`PROBE_DIR_ENV`] names a
//! directory: then each role writes `ROLE-probe.csv` there. A diagnostic,
//! like `RUST_LOG`: the loop's behaviour does not change; the cost is one
//! clock read after each send and a store into a buffer reserved at start
//! ([`PROBE_CAPACITY`] rows; later steps are counted, not kept).

use std::io::Write;
use std::path::{Path, PathBuf};

/// The directory the probe writes to (unset: no probe).
pub const PROBE_DIR_ENV: &str = "STABILIZER_PROBE_DIR";

/// Rows kept per role (about 10 MB for the plant's 6 columns).
pub const PROBE_CAPACITY: usize = 200_000;

/// One role's per-step timestamps: `N` columns, the first the step.
pub struct Probe<const N: usize> {
    path: PathBuf,
    columns: [&'static str; N],
    rows: Vec<[u64; N]>,
    dropped: u64,
}

impl<const N: usize> Probe<N> {
    /// The probe of `role` if [`PROBE_DIR_ENV`] is set.
    pub fn from_env(role: &str, columns: [&'static str; N]) -> Option<Self> {
        let dir = std::env::var_os(PROBE_DIR_ENV)?;
        Some(Self::new(
            &Path::new(&dir).join(format!("{role}-probe.csv")),
            columns,
        ))
    }

    pub fn new(path: &Path, columns: [&'static str; N]) -> Self {
        Probe {
            path: path.to_path_buf(),
            columns,
            rows: Vec::with_capacity(PROBE_CAPACITY),
            dropped: 0,
        }
    }

    /// Keeps one step's row (no allocation: past the capacity it is only
    /// counted).
    #[inline]
    pub fn record(&mut self, row: [u64; N]) {
        if self.rows.len() < self.rows.capacity() {
            self.rows.push(row);
        } else {
            self.dropped += 1;
        }
    }

    /// Writes the CSV (a header line, then a line per kept step; a last
    /// comment line counts the steps past the capacity), a private file
    /// like every file the loop writes ([`crate::files::create_private`]).
    pub fn write(&self) -> std::io::Result<()> {
        let mut f = std::io::BufWriter::new(crate::files::create_private(&self.path)?);
        writeln!(f, "{}", self.columns.join(","))?;
        for row in &self.rows {
            let line: Vec<String> = row.iter().map(u64::to_string).collect();
            writeln!(f, "{}", line.join(","))?;
        }
        if self.dropped > 0 {
            writeln!(f, "# {} later steps not kept", self.dropped)?;
        }
        f.flush()
    }
}

/// Writes `probe` if there is one; a failure is said on stderr (the run's
/// result does not depend on its diagnostics).
pub fn write_if_any<const N: usize>(role: &str, probe: &Option<Probe<N>>) {
    if let Some(p) = probe
        && let Err(e) = p.write()
    {
        eprintln!(
            "[{role}] the probe could not write {}: {e} (check {PROBE_DIR_ENV})",
            p.path.display()
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_written_with_their_header_and_the_overflow_is_counted() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x-probe.csv");
        let mut p = Probe::new(&path, ["step", "a"]);
        p.rows = Vec::with_capacity(2);
        for i in 0..3 {
            p.record([i, 10 * i]);
        }
        p.write().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text, "step,a\n0,0\n1,10\n# 1 later steps not kept\n");
    }
}
