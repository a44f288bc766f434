//! Human and JSON reports.

use nalgebra::DMatrix;

use crate::math::dare::DareSolution;

/// Row-major nested arrays.
pub fn matrix_rows(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    (0..m.nrows())
        .map(|i| m.row(i).iter().copied().collect())
        .collect()
}

/// `{"k": [[..]], "l": [[..]], "spectral_radius": x}`.
pub fn lqr_json(sol: &DareSolution) -> String {
    serde_json::json!({
        "k": matrix_rows(&sol.k),
        "l": matrix_rows(&sol.l),
        "spectral_radius": sol.closed_loop_rho,
        "residual": sol.residual,
        "residual_floor": sol.residual_floor,
        "condition": sol.condition,
        "iterations": sol.iterations,
        "refinements": sol.refinements,
    })
    .to_string()
}

/// A matrix as aligned text rows.
pub fn format_matrix(m: &DMatrix<f64>, indent: &str) -> String {
    let mut s = String::new();
    for i in 0..m.nrows() {
        s.push_str(indent);
        for j in 0..m.ncols() {
            s.push_str(&format!("{:>10.4}", m[(i, j)]));
        }
        s.push('\n');
    }
    s
}

/// K, L and the closed-loop spectral radius, for people.
pub fn lqr_text(sol: &DareSolution) -> String {
    format!(
        "K (stabilizing Riccati solution):\n{}L = -(B'KB + R)^-1 B'KA (apply u = L x):\n{}closed-loop spectral radius rho(A + B L) = {:.4}\n(relative residual {:.1e}, rounding level {:.1e}, condition estimate {:.1e}; {} doubling steps, {} Newton refinements)\n",
        format_matrix(&sol.k, "  "),
        format_matrix(&sol.l, "  "),
        sol.closed_loop_rho,
        sol.residual,
        sol.residual_floor,
        sol.condition,
        sol.iterations,
        sol.refinements
    )
}

/// Percentiles of a latency histogram, in nanoseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LatencySummary {
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub p999: u64,
    pub max: u64,
    pub mean: f64,
    pub count: u64,
}

/// A latency histogram in nanoseconds, 1 ns to 10 s, 3 significant digits.
pub struct LatencyHistogram {
    hist: hdrhistogram::Histogram<u64>,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistogram {
    pub fn new() -> Self {
        // 1 ns .. 10 s at 3 significant digits: bounds are valid constants.
        let hist = hdrhistogram::Histogram::new_with_bounds(1, 10_000_000_000, 3)
            .expect("constant histogram bounds are valid");
        LatencyHistogram { hist }
    }

    /// Records one value (clamped into the histogram's range).
    pub fn record(&mut self, ns: u64) {
        self.hist.saturating_record(ns.max(1));
    }

    pub fn len(&self) -> u64 {
        self.hist.len()
    }

    /// Adds every sample of `other` (the same bounds: always, both are
    /// [`LatencyHistogram::new`]'s).
    pub fn add(&mut self, other: &LatencyHistogram) {
        // Equal bounds cannot fail; a failure would lose `other`'s
        // samples from a report, never corrupt this one.
        let _ = self.hist.add(&other.hist);
    }

    /// Forgets every sample, keeping the allocation.
    pub fn reset(&mut self) {
        self.hist.reset();
    }

    pub fn is_empty(&self) -> bool {
        self.hist.is_empty()
    }

    pub fn summary(&self) -> LatencySummary {
        if self.hist.is_empty() {
            return LatencySummary::default();
        }
        let h = &self.hist;
        LatencySummary {
            p50: h.value_at_quantile(0.50),
            p90: h.value_at_quantile(0.90),
            p99: h.value_at_quantile(0.99),
            p999: h.value_at_quantile(0.999),
            max: h.max(),
            mean: h.mean(),
            count: h.len(),
        }
    }

    /// (value_ns, cumulative fraction) points for a CDF plot.
    pub fn cdf(&self) -> Vec<(u64, f64)> {
        let mut out = Vec::new();
        if self.hist.is_empty() {
            return out;
        }
        let n = self.hist.len() as f64;
        let mut acc = 0u64;
        for v in self.hist.iter_recorded() {
            acc += v.count_at_value();
            out.push((v.value_iterated_to(), acc as f64 / n));
        }
        out
    }
}

impl LatencySummary {
    /// `p50 1.4 us  p90 ...` for people.
    pub fn render(&self) -> String {
        format!(
            "p50 {}  p90 {}  p99 {}  p99.9 {}  max {}  ({} samples)",
            fmt_ns(self.p50),
            fmt_ns(self.p90),
            fmt_ns(self.p99),
            fmt_ns(self.p999),
            fmt_ns(self.max),
            self.count
        )
    }
}

/// Nanoseconds as `850 ns`, `1.42 us`, `3.1 ms`, `2.0 s`.
pub fn fmt_ns(ns: u64) -> String {
    let v = ns as f64;
    if ns < 1_000 {
        format!("{ns} ns")
    } else if ns < 1_000_000 {
        format!("{:.2} us", v / 1e3)
    } else if ns < 1_000_000_000 {
        format!("{:.2} ms", v / 1e6)
    } else {
        format!("{:.2} s", v / 1e9)
    }
}

/// Writes `value` as pretty JSON to `path` atomically and privately (a
/// fresh 0600 temp file + rename, [`crate::files::write_private`]), so a
/// reader never sees half a report, even if this process dies.
pub fn write_json_atomic<T: serde::Serialize>(
    path: &std::path::Path,
    value: &T,
) -> std::io::Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(std::io::Error::other)?;
    crate::files::write_private(path, text.as_bytes())
}
