//! The real control loop: stabilizer-plant and stabilizer-controller (no
//! estimator: the controller answers u = 0) on a unique loop name, and
//! `stabilizer run` for the gain-switch latency.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use super::common::{CPU_A, Hist, cpu_b, set_affinity, tail, unique, wait_child};

pub const STRATEGIES: [&str; 3] = ["spin", "event", "adaptive"];

/// The first steps of a run, whose round trips include setting up the
/// iceoryx2 connections (the first one takes 0.1 to 1 ms); their misses are
/// counted apart in the rate search.
pub const STARTUP_STEPS: u64 = 10;

/// A stable 3-state plant (A = 0.5 I, B = I): with u = 0 the paper's
/// unstable system would leave f64's range long before 100 000 steps.
const STABLE_SYSTEM: &str = "a = [[0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5]]
b = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
q = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
noise_std = 1.0
";

#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub struct LiveKey {
    pub wait: &'static str,
    pub rate_hz: u64,
    pub steps: u64,
    pub pinned: bool,
    /// The plant's states p (3 inputs; [`stable_system`]).
    pub states: usize,
    /// `stabilizer monitor` attached from step 0 (UDP feed to a local
    /// sink, the page served, no browser open).
    pub monitor: bool,
}

/// A stable plant of `p` states and 3 inputs (A = 0.5 I, B = the first 3
/// columns of I): the size rows of the live loop.
pub fn stable_system(p: usize) -> String {
    let mat = |rows: usize, cols: usize, d: f64| -> String {
        let rs: Vec<String> = (0..rows)
            .map(|i| {
                let c: Vec<&str> = (0..cols)
                    .map(|j| {
                        if i == j {
                            if d == 1.0 { "1.0" } else { "0.5" }
                        } else {
                            "0.0"
                        }
                    })
                    .collect();
                format!("[{}]", c.join(", "))
            })
            .collect();
        format!("[{}]", rs.join(", "))
    };
    format!(
        "a = {}\nb = {}\nq = {}\nr = {}\nnoise_std = 1.0\n",
        mat(p, p, 0.5),
        mat(p, 3, 1.0),
        mat(p, p, 1.0),
        mat(3, 3, 1.0)
    )
}

/// What one plant + controller run reported.
#[derive(Clone, Debug)]
pub struct LiveResult {
    /// The bare sleeper's (wake-ups, late ones, latest ns) in the run's window.
    pub sleeper: Option<(u64, u64, u64)>,
    /// `perf stat`'s window and counts (event, value) on both processes.
    pub perf: Option<(Duration, super::attribution::PerfResult)>,
    pub plant: Value,
    pub controller: Value,
    /// Per-step latency from the plant's record CSV (when recorded).
    pub record: Option<std::sync::Arc<Hist>>,
    /// From the record: misses in the first STARTUP_STEPS steps, misses
    /// after them, and the first of the latter.
    pub startup_misses: Option<u64>,
    pub steady_misses: Option<u64>,
    pub first_steady_miss: Option<u64>,
    /// Stopped (SIGTERM) at a deadline miss after the start-up steps.
    pub aborted: bool,
    /// CPUs' worth of time the rest of the machine (neither the plant nor
    /// the controller, nor a monitor) used during the run, from /proc/stat.
    pub foreign_cpus: f64,
    /// The monitor's report ([`LiveKey::monitor`]).
    pub monitor: Option<Value>,
}

impl LiveResult {
    pub fn misses(&self) -> u64 {
        self.plant["deadline_misses"].as_u64().unwrap_or(u64::MAX)
    }

    pub fn steps(&self) -> u64 {
        self.plant["steps"].as_u64().unwrap_or(0)
    }

    pub fn finished(&self) -> bool {
        self.plant["outcome"].as_str() == Some("finished")
    }

    pub fn latency(&self) -> &Value {
        &self.plant["latency_ns"]
    }

    pub fn jitter(&self) -> &Value {
        &self.plant["tick_jitter_ns"]
    }

    pub fn lat(&self, q: &str) -> f64 {
        self.plant["latency_ns"][q].as_f64().unwrap_or(f64::NAN)
    }

    pub fn jit(&self, q: &str) -> f64 {
        self.plant["tick_jitter_ns"][q].as_f64().unwrap_or(f64::NAN)
    }

    /// CPU time / wall time of the plant and of the controller.
    pub fn cpu(&self) -> (f64, f64) {
        let f = |v: &Value| {
            v["cpu_time_ns"].as_f64().unwrap_or(f64::NAN)
                / v["wall_time_ns"].as_f64().unwrap_or(f64::NAN)
        };
        (f(&self.plant), f(&self.controller))
    }
}

pub struct Live {
    dir: PathBuf,
    system: PathBuf,
    plant_bin: PathBuf,
    controller_bin: PathBuf,
    launcher_bin: PathBuf,
    cache: HashMap<LiveKey, LiveResult>,
    /// Runs actually executed (for the log).
    pub runs: usize,
    /// Before each run, wait up to this long for the machine to be quiet.
    pub quiet_wait: Duration,
    /// Environment given to the plant and the controller (the probe).
    pub env: Vec<(String, PathBuf)>,
    /// `perf stat` on both processes: (delay after the start, window, scratch file).
    pub perf: Option<(Duration, Duration, PathBuf)>,
    /// A bare sleeper beside the run: (period, margin) in ns.
    pub sleeper: Option<(u64, u64)>,
    /// Extra flags for both the plant and the controller (the trials).
    pub extra: Vec<String>,
}

impl Live {
    pub fn new(dir: &Path) -> Result<Self, String> {
        let system = dir.join("stable_system.toml");
        std::fs::write(&system, STABLE_SYSTEM).map_err(|e| format!("{}: {e}", system.display()))?;
        Ok(Live {
            dir: dir.to_path_buf(),
            system,
            plant_bin: PathBuf::from(env!("CARGO_BIN_EXE_stabilizer-plant")),
            controller_bin: PathBuf::from(env!("CARGO_BIN_EXE_stabilizer-controller")),
            launcher_bin: PathBuf::from(env!("CARGO_BIN_EXE_stabilizer")),
            cache: HashMap::new(),
            runs: 0,
            quiet_wait: Duration::ZERO,
            env: Vec::new(),
            perf: None,
            sleeper: None,
            extra: Vec::new(),
        })
    }

    pub fn cached(&self, key: &LiveKey) -> Option<&LiveResult> {
        self.cache.get(key)
    }

    /// One plant + controller run (cached by key). `record`: also read the
    /// per-step latencies from the plant's CSV.
    pub fn run(&mut self, key: LiveKey, record: bool) -> Result<LiveResult, String> {
        if let Some(r) = self.cache.get(&key) {
            if !record || r.record.is_some() {
                return Ok(r.clone());
            }
        }
        let r = self.run_uncached(key, record, false)?;
        self.cache.insert(key, r.clone());
        Ok(r)
    }

    /// Like [`Live::run`] (recorded), but stops the plant (SIGTERM: it ends
    /// cleanly and writes its report) as soon as its record shows a
    /// deadline miss after the first STARTUP_STEPS steps: for the rate
    /// search only zero or not-zero matters. A cached complete run is
    /// reused; an aborted run is not cached.
    pub fn run_until_miss(&mut self, key: LiveKey) -> Result<LiveResult, String> {
        if let Some(r) = self.cache.get(&key) {
            return Ok(r.clone());
        }
        let r = self.run_uncached(key, true, true)?;
        if !r.aborted {
            self.cache.insert(key, r.clone());
        }
        Ok(r)
    }

    /// One run, never from the cache (`record`: read its CSV;
    /// `abort_on_miss`: stop at its first steady miss).
    pub fn run_uncached(
        &mut self,
        key: LiveKey,
        record: bool,
        abort_on_miss: bool,
    ) -> Result<LiveResult, String> {
        self.runs += 1;
        let name = unique("lat").replace('/', "_");
        let plant_json = self.dir.join(format!("{name}-plant.json"));
        let ctrl_json = self.dir.join(format!("{name}-controller.json"));
        let csv = self.dir.join(format!("{name}-record.csv"));
        let log_p = self.dir.join(format!("{name}-plant.log"));
        let log_c = self.dir.join(format!("{name}-controller.log"));
        let system = if key.states == 3 {
            self.system.clone()
        } else {
            let f = self.dir.join(format!("stable_system_{}.toml", key.states));
            if !f.exists() {
                std::fs::write(&f, stable_system(key.states))
                    .map_err(|e| format!("{}: {e}", f.display()))?;
            }
            f
        };
        let common = |report: &Path| -> Vec<String> {
            vec![
                "--loop".into(),
                name.clone(),
                "--wait".into(),
                key.wait.into(),
                "--rate-hz".into(),
                key.rate_hz.to_string(),
                "--system".into(),
                system.display().to_string(),
                "--connect-timeout".into(),
                "20".into(),
                "--report".into(),
                report.display().to_string(),
            ]
        };
        let mut cargs = common(&ctrl_json);
        let mut pargs = common(&plant_json);
        cargs.extend(self.extra.iter().cloned());
        pargs.extend(self.extra.iter().cloned());
        pargs.extend([
            "--min-subscribers".into(),
            if key.monitor { "2" } else { "1" }.into(),
            "--max-steps".into(),
            key.steps.to_string(),
        ]);
        if record {
            pargs.extend(["--record".into(), csv.display().to_string()]);
        }
        if key.pinned {
            pargs.extend(["--cpu".into(), CPU_A.to_string()]);
            cargs.extend(["--cpu".into(), cpu_b().to_string()]);
        }
        set_affinity(None);
        let spawn = |bin: &Path, args: &[String], log: &Path| {
            let f = std::fs::File::create(log).map_err(|e| e.to_string())?;
            Command::new(bin)
                .args(args)
                .envs(self.env.iter().map(|(k, v)| (k, v)))
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(f)
                .spawn()
                .map_err(|e| format!("{}: {e}", bin.display()))
        };
        // The 1 kHz rows (recorded) may wait the whole quiet_wait; the
        // many short rate-search runs only a little.
        let w = if record {
            self.quiet_wait
        } else {
            self.quiet_wait.min(Duration::from_secs(3))
        };
        if !w.is_zero() {
            wait_quiet(w);
        }
        let mon_json = self.dir.join(format!("{name}-monitor.json"));
        let log_m = self.dir.join(format!("{name}-monitor.log"));
        // PlotJuggler's place: a socket that takes the datagrams.
        let sink = std::net::UdpSocket::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
        let sink_addr = sink.local_addr().map_err(|e| e.to_string())?;
        let sink_done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut monitor = if key.monitor {
            let args: Vec<String> = [
                "monitor",
                "--loop",
                &name,
                "--states-at-start",
                "--udp",
                &sink_addr.to_string(),
                "--http",
                "127.0.0.1:0",
                "--wait-s",
                "30",
                "--report",
                &mon_json.display().to_string(),
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            let f = std::fs::File::create(&log_m).map_err(|e| e.to_string())?;
            let m = Command::new(&self.launcher_bin)
                .args(&args)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(f)
                .spawn()
                .map_err(|e| format!("monitor: {e}"))?;
            let _ = sink.set_read_timeout(Some(Duration::from_millis(100)));
            let done = std::sync::Arc::clone(&sink_done);
            std::thread::spawn(move || {
                let mut buf = vec![0u8; 65_536];
                while !done.load(std::sync::atomic::Ordering::Relaxed) {
                    let _ = sink.recv(&mut buf);
                }
            });
            Some(m)
        } else {
            None
        };
        let busy0 = busy_ns();
        let wall0 = Instant::now();
        let mut ctrl = spawn(&self.controller_bin, &cargs, &log_c)?;
        let mut plant = match spawn(&self.plant_bin, &pargs, &log_p) {
            Ok(p) => p,
            Err(e) => {
                let _ = ctrl.kill();
                let _ = ctrl.wait();
                return Err(e);
            }
        };
        let perf = self.perf.as_ref().and_then(|(delay, window, out)| {
            super::attribution::PerfWindow::start(vec![plant.id(), ctrl.id()], *delay, *window, out)
        });
        let sleeper = self
            .sleeper
            .map(|(period, margin)| super::attribution::Sleeper::start(period, margin));
        let budget = Duration::from_secs_f64(key.steps as f64 / key.rate_hz as f64 * 1.5 + 40.0);
        let mut aborted = false;
        if abort_on_miss {
            // Follow the plant's record (flushed every 8 KiB, so a miss shows
            // up within about a hundred steps).
            let end = Instant::now() + budget;
            let mut tail = CsvTail::default();
            while matches!(plant.try_wait(), Ok(None)) && Instant::now() < end {
                std::thread::sleep(Duration::from_millis(10));
                if tail.poll(&csv).is_some() {
                    aborted = true;
                    // SAFETY: SIGTERM to our own child; it stops at the next step.
                    unsafe { libc::kill(plant.id() as libc::pid_t, libc::SIGTERM) };
                    break;
                }
            }
        }
        let ok_p = wait_child(&mut plant, budget);
        let sleeper = sleeper.map(super::attribution::Sleeper::stop);
        let perf = perf.map(|p| (p.window, p.join()));
        let ok_c = wait_child(&mut ctrl, Duration::from_secs(15));
        let monitor_v = match monitor.as_mut() {
            Some(m) => {
                // It ends with the run (killed if it did not within 10 s).
                wait_child(m, Duration::from_secs(10));
                sink_done.store(true, std::sync::atomic::Ordering::Relaxed);
                std::fs::read_to_string(&mon_json)
                    .ok()
                    .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            }
            None => None,
        };
        let (busy1, wall) = (busy_ns(), wall0.elapsed().as_nanos() as f64);
        let read = |p: &Path| -> Result<Value, String> {
            let t = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            serde_json::from_str(&t).map_err(|e| format!("{}: {e}", p.display()))
        };
        let (plant_v, ctrl_v) = match (read(&plant_json), read(&ctrl_json)) {
            (Ok(a), Ok(b)) => (a, b),
            (a, b) => {
                return Err(format!(
                    "{} {} Hz {} steps ({}): plant exit {ok_p:?}, controller exit {ok_c:?}; {:?} {:?}\nplant log:\n{}\ncontroller log:\n{}",
                    key.wait,
                    key.rate_hz,
                    key.steps,
                    if key.pinned { "pinned" } else { "unpinned" },
                    a.err(),
                    b.err(),
                    tail(&log_p, 8),
                    tail(&log_c, 8)
                ));
            }
        };
        let (rec, startup_misses, steady_misses, first_steady_miss) = if record {
            let r = read_record(&csv)?;
            (Some(std::sync::Arc::new(r.0)), Some(r.1), Some(r.2), r.3)
        } else {
            (None, None, None, None)
        };
        let own = |v: &Value| v["cpu_time_ns"].as_f64().unwrap_or(0.0);
        let own_m = monitor_v.as_ref().map_or(0.0, own);
        let foreign_cpus = ((busy1 - busy0) - own(&plant_v) - own(&ctrl_v) - own_m).max(0.0) / wall;
        for f in [
            &plant_json,
            &ctrl_json,
            &csv,
            &log_p,
            &log_c,
            &mon_json,
            &log_m,
        ] {
            let _ = std::fs::remove_file(f);
        }
        Ok(LiveResult {
            plant: plant_v,
            controller: ctrl_v,
            record: rec,
            startup_misses,
            steady_misses,
            first_steady_miss,
            aborted,
            foreign_cpus,
            monitor: monitor_v,
            sleeper,
            perf,
        })
    }

    /// `stabilizer run --json --rate-hz 1000 --cpus auto|none` (the whole learning
    /// loop with the paper's system): gain_switch_latency_ns and
    /// gain_apply_latency_ns.
    pub fn gain_switch(
        &mut self,
        pinned: bool,
    ) -> Result<(Option<u64>, Option<u64>, Value), String> {
        self.runs += 1;
        let name = unique("gs").replace('/', "_");
        let run_dir = self.dir.join(&name);
        let mut args: Vec<String> = vec![
            "run".into(),
            "--json".into(),
            "--rate-hz".into(),
            "1000".into(),
            "--loop".into(),
            name.clone(),
            "--run-dir".into(),
            run_dir.display().to_string(),
            "--timeout".into(),
            "60".into(),
        ];
        args.push("--cpus".into());
        args.push(if pinned { "auto" } else { "none" }.into());
        set_affinity(None);
        let out = Command::new(&self.launcher_bin)
            .args(&args)
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .output()
            .map_err(|e| format!("{}: {e}", self.launcher_bin.display()))?;
        let _ = std::fs::remove_dir_all(&run_dir);
        let text = String::from_utf8_lossy(&out.stdout);
        let v: Value = serde_json::from_str(&text).map_err(|e| {
            format!(
                "stabilizer run printed no JSON ({e}); exit {:?}",
                out.status.code()
            )
        })?;
        let g = v["gain_switch_latency_ns"].as_u64();
        let a = v["gain_apply_latency_ns"].as_u64();
        Ok((g, a, v))
    }
}

/// Waits (up to `max`) until the rest of the machine is quiet: less than
/// 0.15 CPUs busy over half a second. Returns the load last seen.
pub fn wait_quiet(max: Duration) -> f64 {
    let end = Instant::now() + max;
    loop {
        let b0 = busy_ns();
        std::thread::sleep(Duration::from_millis(500));
        let load = (busy_ns() - b0) / 0.5e9;
        if load < 0.15 || Instant::now() >= end {
            return load;
        }
    }
}

/// CPU time of the whole machine so far (user + nice + system + irq +
/// softirq of /proc/stat), in ns.
pub fn busy_ns() -> f64 {
    let text = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let Some(line) = text.lines().next() else {
        return 0.0;
    };
    let f: Vec<f64> = line
        .split_whitespace()
        .skip(1)
        .filter_map(|v| v.parse().ok())
        .collect();
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let busy: f64 = [0, 1, 2, 5, 6].iter().filter_map(|&i| f.get(i)).sum();
    busy / hz * 1e9
}

/// Incremental reader of a growing plant record: finds the first deadline
/// miss at or after STARTUP_STEPS.
#[derive(Default)]
struct CsvTail {
    offset: u64,
    partial: String,
    header_seen: bool,
}

impl CsvTail {
    fn poll(&mut self, path: &Path) -> Option<u64> {
        use std::io::{Read, Seek, SeekFrom};
        let mut f = std::fs::File::open(path).ok()?;
        f.seek(SeekFrom::Start(self.offset)).ok()?;
        let mut buf = Vec::new();
        f.read_to_end(&mut buf).ok()?;
        self.offset += buf.len() as u64;
        self.partial.push_str(&String::from_utf8_lossy(&buf));
        let complete = self.partial.rfind('\n').map_or(0, |i| i + 1);
        let text: String = self.partial.drain(..complete).collect();
        for line in text.lines() {
            if !self.header_seen {
                self.header_seen = true;
                continue;
            }
            // step is the first column, missed the last.
            let step = line.split(',').next().and_then(|v| v.parse::<u64>().ok());
            if line.ends_with(",1") {
                if let Some(s) = step.filter(|s| *s >= STARTUP_STEPS) {
                    return Some(s);
                }
            }
        }
        None
    }
}

/// From the plant's CSV: the latencies of the steps that got their input,
/// misses before and from STARTUP_STEPS, and the first miss from it.
fn read_record(path: &Path) -> Result<(Hist, u64, u64, Option<u64>), String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n);
    let (Some(cs), Some(cl), Some(cm)) = (col("step"), col("latency_ns"), col("missed")) else {
        return Err(format!(
            "{}: no step/latency_ns/missed columns",
            path.display()
        ));
    };
    let mut h = Hist::ns();
    let (mut early, mut late, mut first) = (0, 0, None);
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        match f.get(cm) {
            Some(&"0") => {
                if let Some(v) = f.get(cl).and_then(|v| v.parse::<f64>().ok()) {
                    h.record_ns(v);
                }
            }
            Some(&"1") => {
                let step = f.get(cs).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
                if step < STARTUP_STEPS {
                    early += 1;
                } else {
                    late += 1;
                    first.get_or_insert(step);
                }
            }
            _ => {}
        }
    }
    Ok((h, early, late, first))
}

/// One rung of the rate search.
#[derive(Clone, Debug)]
pub enum Try {
    /// All steps ran with no miss after the start-up steps; `startup`
    /// misses within them.
    Ok {
        startup: u64,
    },
    /// A miss after the start-up steps, at this step (the run was stopped
    /// there, or it ran to the end with `total` misses).
    Miss {
        first: u64,
        total: Option<u64>,
    },
    Error,
}

impl Try {
    pub fn render(&self, rate: u64) -> String {
        match self {
            Try::Ok { startup: 0 } => format!("{rate} ok"),
            Try::Ok { startup } => format!("{rate} ok+{startup} startup"),
            Try::Miss { first, total: None } => format!("{rate} miss@{first}"),
            Try::Miss {
                first,
                total: Some(t),
            } => format!("{rate} {t} misses (first @{first})"),
            Try::Error => format!("{rate} error"),
        }
    }
}

/// Highest rate of `ladder` (descending search, first success wins) that
/// ran `steps` steps with zero deadline misses after the first
/// STARTUP_STEPS; 0 when none did. A run is stopped at its first such miss.
pub fn highest_rate(
    live: &mut Live,
    wait: &'static str,
    pinned: bool,
    ladder: &[u64],
    steps: u64,
    log: &dyn Fn(&str),
) -> (u64, Vec<(u64, Try)>) {
    let mut tried = Vec::new();
    let mut rates = ladder.to_vec();
    rates.sort_unstable_by(|a, b| b.cmp(a));
    for rate in rates {
        let key = LiveKey {
            states: 3,
            wait,
            rate_hz: rate,
            steps,
            pinned,
            monitor: false,
        };
        let started = Instant::now();
        let t = match live.run_until_miss(key) {
            Ok(r) => {
                let steady = r.steady_misses.unwrap_or(r.misses());
                if !r.aborted && steady == 0 && r.finished() && r.steps() >= steps {
                    Try::Ok {
                        startup: r.startup_misses.unwrap_or(0),
                    }
                } else {
                    Try::Miss {
                        first: r.first_steady_miss.unwrap_or(r.steps()),
                        total: (!r.aborted).then_some(r.misses()),
                    }
                }
            }
            Err(e) => {
                log(&format!("rate {wait} {rate} Hz failed: {e}"));
                Try::Error
            }
        };
        log(&format!(
            "rate {wait} {} {}: ({:.1} s)",
            if pinned { "pinned" } else { "unpinned" },
            t.render(rate),
            started.elapsed().as_secs_f64()
        ));
        let pass = matches!(t, Try::Ok { .. });
        tried.push((rate, t));
        if pass {
            return (rate, tried);
        }
    }
    (0, tried)
}
