//! The launcher of `stabilizer run`, in three steps: [`prepare`] checks
//! everything that can be checked before a process starts (config, system,
//! estimator settings, CPUs, the private run directory); [`spawn`] builds
//! the children's command lines and [`supervise`] runs them by role; then
//! [`RunReport::merge`] joins their JSON reports.

pub mod spawn;
pub mod supervise;

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use crate::config::LoopConfig;
use crate::placement::Placement;
use crate::run_report::{RunParts, RunReport};
use crate::system::System;
use crate::transport::Role;
use spawn::RunFiles;

/// Errors of the launcher.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    #[error(
        "cannot find `{name}` next to {dir}: build all binaries (`cargo build --release`) or pass --bin-dir"
    )]
    MissingBinary { name: String, dir: PathBuf },
    #[error("cannot start {name}: {source}")]
    Spawn {
        name: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Placement(#[from] crate::placement::PlacementError),
    #[error("refusing the run directory: {0}")]
    RunDir(#[from] crate::files::PrivateDirError),
    #[error("the monitor: {0}")]
    Monitor(String),
    #[error("the {role} wrote no readable report ({path}): {message}; its log above says why")]
    Report {
        role: &'static str,
        path: PathBuf,
        message: String,
    },
}

/// How to launch a run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub config: LoopConfig,
    /// Directory holding the stabilizer-* binaries.
    pub bin_dir: PathBuf,
    /// Directory for the children's reports and the merged config: created
    /// with mode 0700, or an existing one owned by this user and not
    /// writable by group or others ([`crate::files::ensure_private_dir`]).
    pub run_dir: PathBuf,
    /// Per-step CSV of the plant (also used for `plot`).
    pub record: Option<PathBuf>,
    pub plot: Option<PathBuf>,
    /// Give up (terminate the children) after this long.
    pub timeout: Duration,
    /// Where the processes run (`--cpus`, default auto: plant and
    /// controller on distinct CPUs).
    pub cpus: crate::placement::CpuChoice,
    /// Start only the controller and estimator; an external plant process
    /// (any language, docs/PROTOCOL.md) joins the loop.
    pub external_plant: bool,
    /// Restart a child that died (killed by a signal or exit code 1), at
    /// most [`MAX_RESTARTS`] times per role; each restart is in the report.
    pub restart_on_crash: bool,
    /// Start `stabilizer monitor` with the run, with these arguments
    /// added (`--http ...`, `--udp ...`); `None`: no monitor.
    pub monitor: Option<Vec<String>>,
}

/// Restarts per role at most with `restart_on_crash`.
pub const MAX_RESTARTS: usize = 10;

/// A run checked and ready to start.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The plant's system (the built-in plant's truth; for an external
    /// plant only its cost and noise level matter).
    pub system: System,
    pub placement: Placement,
}

/// Checks everything that can be checked before anything is started or
/// written: the config's values, the system (file read and validated), the
/// estimator's settings against the system (`k >= 1 + ceil(r/p)`, `T >=
/// k`, ...), and the CPU placement. A failure here is a configuration
/// error: nothing ran.
pub fn prepare(opts: &RunOptions) -> Result<Prepared, LaunchError> {
    let cfg = &opts.config;
    // With an external plant and no configured system the plant's
    // dimensions are known only when it connects.
    let dims_known = !opts.external_plant || cfg.has_explicit_system();
    let system = cfg.validate_for_run(dims_known)?;
    let placement = opts.cpus.resolve(crate::clock::num_cpus())?;
    Ok(Prepared { system, placement })
}

/// Runs one loop to the end and returns the merged report.
pub fn run(opts: &RunOptions) -> Result<RunReport, LaunchError> {
    let prepared = prepare(opts)?;
    run_prepared(opts, prepared)
}

/// [`run`] after [`prepare`] (for a caller that reports configuration
/// errors apart from failures of the run).
pub fn run_prepared(opts: &RunOptions, prepared: Prepared) -> Result<RunReport, LaunchError> {
    let Prepared { system, placement } = prepared;
    eprintln!("[run] placement: {}", placement.description);
    let cfg = &opts.config;
    // Held by this process for the whole run (the children hold it too).
    let cpu_idle = crate::clock::cpu_idle_setup(cfg.cpu_idle);
    eprintln!("[run] cpu idle: {}", cpu_idle.render());
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| LaunchError::Io { path, source }
    };
    // Private: the children read the config back from it, and no one else
    // may swap it (or a checkpoint) in between.
    crate::files::ensure_private_dir(&opts.run_dir)?;
    // One config file for all three children: the same loop, system and seed.
    let mut child_cfg = cfg.clone();
    child_cfg.system_file = None;
    if !opts.external_plant && child_cfg.estimator.noise_std.is_none() {
        // The built-in plant's noise is its system's; an external plant's
        // is learned from its own states unless configured.
        child_cfg.estimator.noise_std = Some(system.noise_std);
    }
    child_cfg.system = if opts.external_plant && !cfg.has_explicit_system() {
        // The external plant's dimensions decide; the estimator uses Q = I, R = I.
        None
    } else {
        Some(
            toml::from_str(&system.to_toml())
                .map_err(|e| crate::config::ConfigError::Invalid(e.to_string()))?,
        )
    };
    let files = RunFiles {
        dir: opts.run_dir.clone(),
        config: opts.run_dir.join("loop.toml"),
        record: opts
            .record
            .clone()
            .or_else(|| opts.plot.as_ref().map(|_| opts.run_dir.join("record.csv"))),
    };
    crate::files::write_private(&files.config, child_cfg.to_toml().as_bytes())
        .map_err(io(&files.config))?;
    for role in [Role::Plant, Role::Controller, Role::Estimator] {
        let _ = std::fs::remove_file(files.report(role));
    }
    // The monitor first: the built-in plant then waits for it too (one
    // more state subscriber), so its feed has the run from step 0. An
    // external plant does not know of it: then the monitor attaches to
    // the states at the loop's first input.
    let monitor = match &opts.monitor {
        Some(args) => {
            let m = crate::monitor::MonitorChild::spawn(
                &opts.bin_dir,
                &cfg.loop_name,
                crate::transport::domain(),
                !opts.external_plant,
                args,
                &opts.run_dir.join("monitor.json"),
            )
            .map_err(|e| LaunchError::Monitor(e.to_string()))?;
            eprintln!("[run] monitor started (pid {})", m.pid());
            Some(m)
        }
        None => None,
    };
    let extra_subscribers = usize::from(monitor.is_some() && !opts.external_plant);
    let specs = spawn::child_specs(
        &opts.bin_dir,
        &files,
        &placement,
        opts.external_plant,
        extra_subscribers,
    )?;
    let ended = supervise::supervise(specs, opts.restart_on_crash, opts.timeout);
    let monitor = monitor.map(|m| m.finish(Duration::from_secs(5)));
    let ended = ended?;
    let plant = if opts.external_plant {
        None
    } else {
        read_report(Role::Plant, &files.report(Role::Plant)).ok()
    };
    let rep = RunReport::merge(RunParts {
        config: cfg,
        placement,
        cpu_idle: Some(cpu_idle),
        truth: (!opts.external_plant).then_some(&system),
        launcher_outcome: ended.launcher_outcome,
        plant,
        controller: read_report(Role::Controller, &files.report(Role::Controller)).ok(),
        estimator: read_report(Role::Estimator, &files.report(Role::Estimator)).ok(),
        pids: ended.pids,
        exit_codes: ended.exit_codes,
        exit_signals: ended.exit_signals,
        errors: ended.errors,
        restarts: ended.restarts,
        record: opts.record.clone(),
        external_plant: opts.external_plant,
    });
    let mut rep = rep;
    rep.monitor = monitor.flatten();
    if let (Some(plot), Some(record)) = (&opts.plot, &files.record) {
        match crate::plots::write_run_plot(&rep, record, plot) {
            Ok(()) => rep.plot = Some(plot.clone()),
            Err(e) => eprintln!("[run] could not draw {}: {e}", plot.display()),
        }
    }
    Ok(rep)
}

/// The directory of the running executable (where cargo puts all binaries).
pub fn default_bin_dir() -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."))
}

fn read_report<T: for<'de> Deserialize<'de>>(role: Role, path: &Path) -> Result<T, LaunchError> {
    let report_err = |message: String| LaunchError::Report {
        role: role.name(),
        path: path.to_path_buf(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| report_err(e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| report_err(e.to_string()))
}
