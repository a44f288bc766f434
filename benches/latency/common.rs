//! Shared pieces of the latency bench: histograms, table rows, CPU
//! affinity, children and small formatting helpers.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;

/// CPU of the first process of a pinned pair (the plant, the pinger).
pub const CPU_A: usize = 0;

/// CPU of the second process of a pinned pair (controller, ponger).
pub fn cpu_b() -> usize {
    1 % online_cpus()
}

/// Online CPUs of the machine (not of this thread's affinity mask, which
/// `available_parallelism` would report once we pinned ourselves).
pub fn online_cpus() -> usize {
    // SAFETY: sysconf has no preconditions.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if n < 1 { 1 } else { n as usize }
}

/// Pins this thread to `cpu`, or (None) lets it run on every online CPU
/// again. Children inherit the mask, so this runs before every spawn.
pub fn set_affinity(cpu: Option<usize>) {
    match cpu {
        Some(c) => {
            if let Err(e) = stabilizer::clock::pin_to_cpu(c) {
                eprintln!("[latency] warning: {e}");
            }
        }
        None => {
            // SAFETY: cpu_set_t is plain data; CPU_SET is bounds checked.
            unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                for c in 0..online_cpus().min(libc::CPU_SETSIZE as usize) {
                    libc::CPU_SET(c, &mut set);
                }
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
            }
        }
    }
}

/// A latency histogram. Values are recorded in `unit`s of a nanosecond
/// (1 = ns, 1000 = picoseconds for the compute kernels) and read back in ns.
#[derive(Debug)]
pub struct Hist {
    pub h: Histogram<u64>,
    unit: f64,
}

impl Hist {
    pub fn ns() -> Self {
        Self::with_unit(1.0)
    }

    /// Picosecond resolution (for kernels of a few nanoseconds).
    pub fn ps() -> Self {
        Self::with_unit(1000.0)
    }

    fn with_unit(unit: f64) -> Self {
        Hist {
            h: Histogram::new_with_bounds(1, 3_600_000_000_000, 3).expect("valid constant bounds"),
            unit,
        }
    }

    pub fn record_ns(&mut self, ns: f64) {
        let v = (ns * self.unit).round().max(1.0) as u64;
        self.h.saturating_record(v);
    }

    pub fn len(&self) -> u64 {
        self.h.len()
    }

    /// p50, p90, p99, p99.9, max in ns (NaN when empty).
    pub fn quantiles(&self) -> [f64; 5] {
        if self.h.is_empty() {
            return [f64::NAN; 5];
        }
        let q = |x: f64| self.h.value_at_quantile(x) as f64 / self.unit;
        [
            q(0.5),
            q(0.9),
            q(0.99),
            q(0.999),
            self.h.max() as f64 / self.unit,
        ]
    }

    /// (value ns, cumulative fraction) for a CDF.
    pub fn cdf(&self) -> Vec<(f64, f64)> {
        let n = self.h.len().max(1) as f64;
        let mut acc = 0u64;
        self.h
            .iter_recorded()
            .map(|v| {
                acc += v.count_at_value();
                (v.value_iterated_to() as f64 / self.unit, acc as f64 / n)
            })
            .collect()
    }
}

/// One row of the table.
#[derive(Clone, Debug)]
pub struct Row {
    pub name: String,
    pub pinned: bool,
    /// f64 states per message (0: the floor carries a sequence number only).
    pub p: usize,
    /// p50, p90, p99, p99.9, max in ns.
    pub q: [f64; 5],
    pub samples: u64,
}

impl Row {
    pub fn from_hist(name: &str, pinned: bool, p: usize, h: &Hist) -> Self {
        Row {
            name: name.to_string(),
            pinned,
            p,
            q: h.quantiles(),
            samples: h.len(),
        }
    }

    /// From a plant/launcher `LatencySummary` (JSON object with p50, p90,
    /// p99, p999, max, count).
    pub fn from_summary(name: &str, pinned: bool, p: usize, s: &serde_json::Value) -> Self {
        let f = |k: &str| {
            s.get(k)
                .and_then(serde_json::Value::as_f64)
                .unwrap_or(f64::NAN)
        };
        let count = s
            .get("count")
            .and_then(serde_json::Value::as_u64)
            .unwrap_or(0);
        let q = if count == 0 {
            [f64::NAN; 5]
        } else {
            [f("p50"), f("p90"), f("p99"), f("p999"), f("max")]
        };
        Row {
            name: name.to_string(),
            pinned,
            p,
            q,
            samples: count,
        }
    }
}

/// `ns` as microseconds with about four significant digits, never in
/// exponent notation (the table must stay machine-readable).
pub fn fmt_us(ns: f64) -> String {
    if !ns.is_finite() {
        return "nan".into();
    }
    let us = ns / 1e3;
    let a = us.abs();
    if a >= 1000.0 {
        format!("{us:.0}")
    } else if a >= 100.0 {
        format!("{us:.1}")
    } else if a >= 10.0 {
        format!("{us:.2}")
    } else if a >= 1.0 {
        format!("{us:.3}")
    } else if a >= 0.1 {
        format!("{us:.4}")
    } else {
        format!("{us:.5}")
    }
}

/// A ratio with about three significant digits.
pub fn fmt_ratio(r: f64) -> String {
    if !r.is_finite() {
        "nan".into()
    } else if r >= 100.0 {
        format!("{r:.0}")
    } else if r >= 10.0 {
        format!("{r:.1}")
    } else if r >= 0.1 {
        format!("{r:.2}")
    } else {
        format!("{r:.4}")
    }
}

/// Progress on stderr, with the time since the bench started.
pub fn progress(start: Instant, msg: &str) {
    eprintln!("[latency {:>6.1} s] {msg}", start.elapsed().as_secs_f64());
}

/// A process-unique token for file and service names.
pub fn unique(tag: &str) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    format!(
        "{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// Re-executes this bench binary as the second process of a ping-pong
/// (`--child KIND ARGS...`), with `cpu` (or no pinning) for it.
pub fn spawn_self(kind: &str, args: &[String], cpu: Option<usize>) -> std::io::Result<Child> {
    set_affinity(None);
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(exe);
    cmd.arg("--child").arg(kind);
    cmd.arg(cpu.map_or_else(|| "-".to_string(), |c| c.to_string()));
    cmd.args(args);
    cmd.stdin(Stdio::null()).stdout(Stdio::null());
    cmd.spawn()
}

/// Waits for `child` up to `timeout`; kills it after that. `Some(success)`.
pub fn wait_child(child: &mut Child, timeout: Duration) -> Option<bool> {
    let end = Instant::now() + timeout;
    loop {
        match child.try_wait() {
            Ok(Some(s)) => return Some(s.success()),
            Ok(None) if Instant::now() < end => std::thread::sleep(Duration::from_millis(5)),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                return None;
            }
        }
    }
}

/// The last `n` lines of a log file (for error messages).
pub fn tail(path: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// Directory for this run's scratch files (reports, records, sockets).
pub fn scratch_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("stabilizer-latency-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&d);
    d
}

/// A spin-wait guard: `true` once `deadline` passed (checks the clock every
/// 1024 calls only, so the hot loop stays a load and a compare).
pub struct Guard {
    n: u32,
    deadline: Instant,
}

impl Guard {
    pub fn new(timeout: Duration) -> Self {
        Guard {
            n: 0,
            deadline: Instant::now() + timeout,
        }
    }

    #[inline]
    pub fn expired(&mut self) -> bool {
        self.n = self.n.wrapping_add(1);
        self.n & 1023 == 0 && Instant::now() > self.deadline
    }
}
