//! The two-host loop, one command per host: `stabilizer run --plant remote`
//! (controller + estimator + service-side bridge; the plant is on another
//! host) and `stabilizer run --learner remote` (plant + plant-side bridge;
//! the controller and estimator are on another host). Both start
//! `stabilizer bridge` as a child process next to the loop's processes and
//! stop it with SIGTERM when the loop has ended.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::bridge::{BridgeReport, Side};
use crate::config::LoopConfig;
use crate::report::LatencySummary;

/// Where a bridge meets the other host's bridge.
#[derive(Debug, Clone, Default)]
pub struct Endpoints {
    pub connect: Vec<String>,
    pub listen: Vec<String>,
    pub zenoh_config: Option<PathBuf>,
    pub multicast_scouting: bool,
}

impl Endpoints {
    pub fn is_empty(&self) -> bool {
        self.connect.is_empty() && self.listen.is_empty() && self.zenoh_config.is_none()
    }
}

/// Errors of the two-host runners.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error(
        "no zenoh endpoint: give --listen tcp/0.0.0.0:7447 on one host and --connect tcp/THAT_HOST:7447 on the other (or --zenoh-config FILE)"
    )]
    NoEndpoint,
    #[error(
        "cannot find the `stabilizer` binary in {0} (it runs the bridge): build it with `cargo build --release --features zenoh`, or pass --bin-dir"
    )]
    MissingBinary(PathBuf),
    #[error("cannot start {what}: {source}")]
    Spawn {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("the bridge exited at start ({0}); its log above says why")]
    BridgeFailed(String),
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the plant wrote no readable report ({path}): {message}; its log above says why")]
    Report { path: PathBuf, message: String },
    #[error(transparent)]
    Launch(#[from] crate::launch::LaunchError),
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    RunDir(#[from] crate::files::PrivateDirError),
}

/// A running `stabilizer bridge` child.
pub struct BridgeChild {
    child: Child,
    report: PathBuf,
}

impl BridgeChild {
    /// Starts `stabilizer bridge` for `cfg`'s loop and domain on `side`.
    pub fn spawn(
        bin_dir: &Path,
        cfg: &LoopConfig,
        side: Side,
        endpoints: &Endpoints,
        report: &Path,
    ) -> Result<Self, RemoteError> {
        if endpoints.is_empty() {
            return Err(RemoteError::NoEndpoint);
        }
        let bin = bin_dir.join("stabilizer");
        if !bin.is_file() {
            return Err(RemoteError::MissingBinary(bin_dir.to_path_buf()));
        }
        let mut cmd = Command::new(&bin);
        cmd.args(["bridge", "--side", side.name(), "--loop", &cfg.loop_name]);
        if let Some(d) = &cfg.domain {
            cmd.args(["--domain", d]);
        }
        for c in &endpoints.connect {
            cmd.args(["--connect", c]);
        }
        for l in &endpoints.listen {
            cmd.args(["--listen", l]);
        }
        if let Some(f) = &endpoints.zenoh_config {
            cmd.arg("--zenoh-config").arg(f);
        }
        if endpoints.multicast_scouting {
            cmd.arg("--multicast-scouting");
        }
        if cfg.rt {
            cmd.args([
                "--rt-priority",
                &crate::bridge::BRIDGE_RT_PRIORITY.to_string(),
            ]);
        }
        cmd.arg("--quiet").arg("--report").arg(report);
        let _ = std::fs::remove_file(report);
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .map_err(|source| RemoteError::Spawn {
                what: format!("{} bridge", bin.display()),
                source,
            })?;
        // A bad endpoint or a missing feature shows at once.
        std::thread::sleep(Duration::from_millis(300));
        if let Ok(Some(s)) = child.try_wait() {
            return Err(RemoteError::BridgeFailed(s.to_string()));
        }
        Ok(BridgeChild {
            child,
            report: report.to_path_buf(),
        })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGTERM, up to 5 s for a clean exit (then SIGKILL); its last report.
    pub fn stop(mut self) -> Option<BridgeReport> {
        crate::child::stop(&mut self.child, Duration::from_secs(5));
        crate::child::read_report(&self.report)
    }
}

/// `stabilizer run --learner remote`: what the plant's host needs.
#[derive(Debug, Clone)]
pub struct PlantHostOptions {
    pub config: LoopConfig,
    pub bin_dir: PathBuf,
    pub run_dir: PathBuf,
    pub endpoints: Endpoints,
    pub record: Option<PathBuf>,
    pub timeout: Duration,
}

/// What the plant's host reports.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PlantHostReport {
    pub outcome: String,
    pub steps: u64,
    pub deadline_misses: u64,
    pub skipped_ticks: u64,
    pub latency_ns: LatencySummary,
    pub plant_exit_code: Option<i32>,
    /// The plant's own report, as it wrote it.
    pub plant: serde_json::Value,
    pub bridge: Option<BridgeReport>,
}

impl PlantHostReport {
    pub fn render(&self) -> String {
        let mut s = format!(
            "plant host: outcome {}   steps {}   deadline misses {}   skipped ticks {}   plant exit code {:?}\nstep latency (x published -> u received, across the bridge pair): {}\n",
            self.outcome,
            self.steps,
            self.deadline_misses,
            self.skipped_ticks,
            self.plant_exit_code,
            self.latency_ns.render()
        );
        match &self.bridge {
            Some(b) => {
                s.push_str(&b.render());
                if let Some(line) = b.share_line(self.latency_ns.p50) {
                    s.push_str(&line);
                    s.push('\n');
                }
            }
            None => s.push_str("bridge: wrote no report\n"),
        }
        s
    }
}

/// Runs the plant of a loop whose controller and estimator are on another
/// host: the plant (waiting for one subscriber, the bridge, which
/// subscribes once the other host's bridge is there) and the plant-side
/// bridge; returns when the plant has ended.
pub fn run_plant_host(opts: &PlantHostOptions) -> Result<PlantHostReport, RemoteError> {
    let cfg = &opts.config;
    cfg.validate()?;
    crate::files::ensure_private_dir(&opts.run_dir)?;
    let cfg_path = opts.run_dir.join("loop.toml");
    crate::files::write_private(&cfg_path, cfg.to_toml().as_bytes()).map_err(|source| {
        RemoteError::Io {
            path: cfg_path.clone(),
            source,
        }
    })?;
    let bridge = BridgeChild::spawn(
        &opts.bin_dir,
        cfg,
        Side::Plant,
        &opts.endpoints,
        &opts.run_dir.join("bridge.json"),
    )?;
    let plant_report = opts.run_dir.join("plant.json");
    let _ = std::fs::remove_file(&plant_report);
    let dedicated = opts.bin_dir.join("stabilizer-plant");
    let mut cmd = if dedicated.is_file() {
        Command::new(dedicated)
    } else {
        let mut c = Command::new(opts.bin_dir.join("stabilizer"));
        c.arg("plant");
        c
    };
    cmd.arg("--config")
        .arg(&cfg_path)
        .args(["--min-subscribers", "1"])
        .arg("--report")
        .arg(&plant_report);
    if let Some(r) = &opts.record {
        cmd.arg("--record").arg(r);
    }
    let mut plant = match cmd.stdin(Stdio::null()).stdout(Stdio::null()).spawn() {
        Ok(p) => p,
        Err(source) => {
            let _ = bridge.stop();
            return Err(RemoteError::Spawn {
                what: "the plant".into(),
                source,
            });
        }
    };
    let started = Instant::now();
    let mut termed = false;
    let status = loop {
        if let Ok(Some(s)) = plant.try_wait() {
            break Some(s);
        }
        if started.elapsed() > opts.timeout && !termed {
            eprintln!("[run] timeout: stopping the plant");
            // SAFETY: a signal to our own child.
            unsafe { libc::kill(plant.id() as i32, libc::SIGTERM) };
            termed = true;
        }
        if termed && started.elapsed() > opts.timeout + Duration::from_secs(5) {
            let _ = plant.kill();
            break plant.wait().ok();
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let bridge = bridge.stop();
    let text = std::fs::read_to_string(&plant_report).map_err(|e| RemoteError::Report {
        path: plant_report.clone(),
        message: e.to_string(),
    })?;
    let plant_json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| RemoteError::Report {
            path: plant_report.clone(),
            message: e.to_string(),
        })?;
    let u = |k: &str| plant_json.get(k).and_then(|v| v.as_u64()).unwrap_or(0);
    Ok(PlantHostReport {
        outcome: plant_json
            .get("outcome")
            .and_then(|v| v.as_str())
            .unwrap_or("unknown")
            .to_string(),
        steps: u("steps"),
        deadline_misses: u("deadline_misses"),
        skipped_ticks: u("skipped_ticks"),
        latency_ns: plant_json
            .get("latency_ns")
            .and_then(|v| serde_json::from_value(v.clone()).ok())
            .unwrap_or_default(),
        plant_exit_code: status.and_then(|s| s.code()),
        plant: plant_json,
        bridge,
    })
}
