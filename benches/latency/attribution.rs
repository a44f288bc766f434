//! Where a step's time goes: the stages of the loop's round trip from the
//! plant's and the controller's probes (`STABILIZER_PROBE_DIR`,
//! src/probe.rs), the same stages of bare iceoryx2 paced, the kernel's
//! software counters per step (`perf stat`; this VM exposes no hardware
//! PMU, so cache and dTLB misses cannot be counted here), and a bare
//! sleeper's late wake-ups in the same window as a live run (the
//! machine's own misses).

use std::collections::HashMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use stabilizer::clock::now_ns;

/// Signed durations of one stage, in ns.
#[derive(Default, Clone)]
pub struct Stage {
    pub name: &'static str,
    pub ns: Vec<i64>,
}

impl Stage {
    pub fn new(name: &'static str) -> Self {
        Stage {
            name,
            ns: Vec::new(),
        }
    }

    /// Quantile `q` (0..=1) of the samples; NaN without any.
    pub fn q(&self, q: f64) -> f64 {
        if self.ns.is_empty() {
            return f64::NAN;
        }
        let mut v = self.ns.clone();
        v.sort_unstable();
        let i = ((v.len() - 1) as f64 * q).round() as usize;
        v[i] as f64
    }
}

fn read_probe(path: &Path) -> Result<(Vec<String>, Vec<Vec<u64>>), String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .ok_or_else(|| format!("{}: empty", path.display()))?
        .split(',')
        .map(str::to_string)
        .collect();
    let mut rows = Vec::new();
    for l in lines.filter(|l| !l.starts_with('#')) {
        let row: Result<Vec<u64>, _> = l.split(',').map(str::parse::<u64>).collect();
        rows.push(row.map_err(|e| format!("{}: {e} in `{l}`", path.display()))?);
    }
    Ok((header, rows))
}

/// The loop's stages from `dir`'s plant and controller probes, joined by
/// step; steps before `skip` (start-up) and missed ones are left out.
pub fn loop_stages(dir: &Path, skip: u64) -> Result<(Vec<Stage>, usize), String> {
    let (ph, prow) = read_probe(&dir.join("plant-probe.csv"))?;
    let (ch, crow) = read_probe(&dir.join("controller-probe.csv"))?;
    let col = |h: &[String], n: &str| {
        h.iter()
            .position(|c| c == n)
            .ok_or_else(|| format!("probe column {n} missing"))
    };
    let (p_tick, p_pub, p_sent, p_in_rx) = (
        col(&ph, "tick_ns")?,
        col(&ph, "published_ns")?,
        col(&ph, "sent_ns")?,
        col(&ph, "input_received_ns")?,
    );
    let (c_woke, c_rx, c_pub, c_sent) = (
        col(&ch, "woke_ns")?,
        col(&ch, "received_ns")?,
        col(&ch, "publish_ns")?,
        col(&ch, "sent_ns")?,
    );
    let ctl: HashMap<u64, &Vec<u64>> = crow.iter().map(|r| (r[0], r)).collect();
    let mut st = [
        Stage::new("plant: tick -> state published (wake, spin, step)"),
        Stage::new("plant: send the state (loan, write, send, notify)"),
        Stage::new("hop: plant's send done -> controller has the state"),
        Stage::new("controller: compute (u = L x, checks)"),
        Stage::new("controller: send the input"),
        Stage::new("hop: controller's send done -> plant has the input"),
        Stage::new("total: state published -> input received"),
        Stage::new("controller awake before the state was sent"),
    ];
    let mut joined = 0;
    for p in &prow {
        let Some(c) = ctl.get(&p[0]) else { continue };
        if p[0] < skip || p[p_in_rx] == 0 {
            continue;
        }
        joined += 1;
        let d = |a: u64, b: u64| b as i64 - a as i64;
        st[0].ns.push(d(p[p_tick], p[p_pub]));
        st[1].ns.push(d(p[p_pub], p[p_sent]));
        st[2].ns.push(d(p[p_sent], c[c_rx]));
        st[3].ns.push(d(c[c_rx], c[c_pub]));
        st[4].ns.push(d(c[c_pub], c[c_sent]));
        st[5].ns.push(d(c[c_sent], p[p_in_rx]));
        st[6].ns.push(d(p[p_pub], p[p_in_rx]));
        st[7].ns.push(d(c[c_woke], p[p_sent]));
    }
    Ok((st.to_vec(), joined))
}

/// `stages` as table lines (microseconds).
pub fn stage_table(stages: &[Stage], steps: usize) -> String {
    let mut out = vec![format!(
        "    {:<56} {:>9} {:>9} {:>9}   ({steps} steps)",
        "stage", "p50 us", "p90 us", "p99 us"
    )];
    for s in stages {
        out.push(format!(
            "    {:<56} {:>9} {:>9} {:>9}",
            s.name,
            super::common::fmt_us(s.q(0.5)),
            super::common::fmt_us(s.q(0.9)),
            super::common::fmt_us(s.q(0.99))
        ));
    }
    out.join("\n")
}

/// `perf stat`'s counts: (event, value), or why there are none.
pub type PerfResult = Result<Vec<(String, f64)>, String>;

/// The software counters `perf stat` reads (the kernel's; no PMU here).
pub const PERF_EVENTS: &str = "task-clock,context-switches,cpu-migrations,page-faults";

/// `perf stat` attached to `pids` for `window`, started after `delay`
/// (a thread; `join` gives event -> count). `None` if perf is missing.
pub struct PerfWindow {
    handle: std::thread::JoinHandle<PerfResult>,
    pub window: Duration,
}

impl PerfWindow {
    pub fn start(pids: Vec<u32>, delay: Duration, window: Duration, out: &Path) -> Option<Self> {
        if Command::new("perf")
            .arg("--version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .map(|s| !s.success())
            .unwrap_or(true)
        {
            return None;
        }
        let out = out.to_path_buf();
        let handle = std::thread::spawn(move || {
            std::thread::sleep(delay);
            let list: Vec<String> = pids.iter().map(u32::to_string).collect();
            let mut child: Child = Command::new("perf")
                .args([
                    "stat",
                    "-x",
                    ",",
                    "-e",
                    PERF_EVENTS,
                    "-p",
                    &list.join(","),
                    "-o",
                ])
                .arg(&out)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .map_err(|e| format!("perf: {e}"))?;
            std::thread::sleep(window);
            // SAFETY: SIGINT to our own child: perf prints its counts and exits.
            unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
            let _ = child.wait();
            let text = std::fs::read_to_string(&out).map_err(|e| format!("perf output: {e}"))?;
            let _ = std::fs::remove_file(&out);
            Ok(text
                .lines()
                .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
                .filter_map(|l| {
                    let f: Vec<&str> = l.split(',').collect();
                    let v = f.first()?.trim().parse::<f64>().ok()?;
                    Some((f.get(2)?.trim().to_string(), v))
                })
                .collect())
        });
        Some(PerfWindow { handle, window })
    }

    pub fn join(self) -> PerfResult {
        self.handle
            .join()
            .map_err(|_| "perf thread panicked".to_string())?
    }
}

/// Counts per step (`steps` in the window) as one line.
pub fn perf_line(counts: &[(String, f64)], steps: f64) -> String {
    counts
        .iter()
        .map(|(e, v)| {
            if e == "task-clock" {
                // msec of CPU time in the window -> us per step.
                format!("CPU {:.2} us/step", v * 1e3 / steps)
            } else {
                format!("{e} {:.3}/step", v / steps)
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// A bare sleeper beside a live run (a thread at SCHED_FIFO 1 where
/// allowed): wakes every `period` at mid-period
/// (when the loop's processes sleep), sleeping to `margin` before its
/// target and spinning the rest, as the plant does; a wake-up that comes
/// after its target is one the machine lost (timer lateness, a VM stall).
pub struct Sleeper {
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<(u64, u64, u64)>,
}

impl Sleeper {
    pub fn start(period_ns: u64, margin_ns: u64) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let s = Arc::clone(&stop);
        let handle = std::thread::spawn(move || {
            // Real-time like the loop's processes (below their priorities;
            // it wakes when they sleep), where the system allows it.
            let _ = stabilizer::clock::set_fifo(1);
            let t0 = now_ns() + period_ns / 2;
            let (mut wakes, mut late, mut worst) = (0u64, 0u64, 0u64);
            let mut i = 0u64;
            while !s.load(Ordering::Relaxed) {
                let target = t0 + i * period_ns;
                i += 1;
                stabilizer::clock::sleep_until_ns(target.saturating_sub(margin_ns));
                let woke = now_ns();
                wakes += 1;
                if woke > target {
                    late += 1;
                    worst = worst.max(woke - target);
                } else {
                    stabilizer::clock::spin_until_ns(target);
                }
                if now_ns() > target + period_ns {
                    // A stall longer than a period: go on from now.
                    i = (now_ns() - t0) / period_ns + 1;
                }
            }
            (wakes, late, worst)
        });
        Sleeper { stop, handle }
    }

    /// (wake-ups, late ones, the latest in ns).
    pub fn stop(self) -> (u64, u64, u64) {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.join().unwrap_or((0, 0, 0))
    }
}
