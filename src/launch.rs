//! The launcher: spawns the plant, controller and estimator binaries as
//! child processes of one loop, waits for them, and merges their JSON
//! reports into one [`RunReport`].

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::config::LoopConfig;
use crate::math::{spectral_norm, spectral_radius};
use crate::report::LatencySummary;
use crate::roles::controller::ControllerReport;
use crate::roles::estimator::EstimatorReport;
use crate::roles::plant::PlantReport;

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
}

/// Restarts per role at most with `restart_on_crash`.
pub const MAX_RESTARTS: usize = 10;

/// One supervised restart.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RestartRecord {
    pub role: String,
    /// Milliseconds after the launch.
    pub after_ms: u64,
    /// Exit code of the dead child, or the signal that killed it.
    pub exit_code: Option<i32>,
    pub signal: Option<i32>,
    pub new_pid: u32,
}

/// Exit status of one child.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ChildStatus {
    pub pid: u32,
    pub exit_code: Option<i32>,
}

/// Process ids of the three children.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Pids {
    pub plant: u32,
    pub controller: u32,
    pub estimator: u32,
}

/// The merged report of one run.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RunReport {
    pub loop_name: String,
    pub method: String,
    pub episodes: usize,
    pub sigma: f64,
    pub horizon: usize,
    pub rate_hz: f64,
    pub wait: String,
    /// Where the processes ran (`--cpus`).
    pub placement: crate::placement::Placement,
    /// finished | interrupted | diverged | fit_failed | plant_lost | timeout | error
    pub outcome: String,
    /// The learned gain stabilizes the plant: rho(A0 + B0 L_hat) < 1 when
    /// the plant's truth is known, else the estimated rho < 1 and the state
    /// norm settled after the switch.
    pub stabilized: bool,
    pub steps: u64,
    /// Steps whose input missed its deadline (late + censored).
    pub deadline_misses: u64,
    /// x(t) published -> u(t) received, for every published state that
    /// expected an answer: on time, late (its true arrival) and censored
    /// (never answered, recorded at the deadline). `count` is all of them.
    pub latency_ns: LatencySummary,
    /// The same split by kind (counts), with the late steps' distribution.
    pub step_latency: crate::latency::StepLatencyReport,
    /// Where the step latency comes from: `plant` (the built-in plant's own
    /// report), `telemetry` (an external plant's protocol 2 telemetry), or
    /// `none` (a protocol 1 plant reports no latency).
    pub latency_source: String,
    /// The controller's own time from receiving x(t) to publishing u(t).
    pub controller_compute_ns: LatencySummary,
    /// Ticks the plant skipped after stalls (`--overrun skip`).
    pub skipped_ticks: u64,
    pub tick_jitter_ns: LatencySummary,
    /// Last exploration sample x(S + k n) published -> learned gain
    /// published (in shared memory, ready for the controller's next state).
    pub gain_switch_latency_ns: Option<u64>,
    /// Last exploration sample published -> first input with the learned
    /// gain published (includes waiting for the next tick).
    pub gain_apply_latency_ns: Option<u64>,
    pub learned_scheduled_step: Option<u64>,
    pub learned_applied_step: Option<u64>,
    /// Every exploration switch on schedule: no state at or after its
    /// scheduled step was answered with the previous gain (a state the
    /// controller never saw, after a plant deadline miss, does not count).
    pub switches_on_schedule: bool,
    /// The same for the learned gain.
    pub learned_on_schedule: bool,
    pub true_rho: Option<f64>,
    pub estimated_rho: Option<f64>,
    pub theta_error: Option<f64>,
    pub learned_gain: Option<Vec<Vec<f64>>>,
    pub norm_at_switch: Option<f64>,
    pub settled_rms_norm: Option<f64>,
    pub exploration_rms_norm: Option<f64>,
    pub steps_to_settle: Option<u64>,
    pub lost_samples: u64,
    pub off_schedule_pairs: u64,
    pub used_rows: Vec<usize>,
    /// CPU time / wall time of each process.
    pub cpu_fraction: CpuFractions,
    pub pids: Pids,
    pub exit_codes: ExitCodes,
    pub plant: Option<PlantReport>,
    pub controller: Option<ControllerReport>,
    pub estimator: Option<EstimatorReport>,
    pub record: Option<PathBuf>,
    pub plot: Option<PathBuf>,
    /// Children restarted by the launcher (`--restart-on-crash`).
    pub restarts: Vec<RestartRecord>,
    /// Why a safety bound stopped the run, if one did.
    pub stop_reason: Option<String>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct CpuFractions {
    pub plant: f64,
    pub controller: f64,
    pub estimator: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ExitCodes {
    pub plant: Option<i32>,
    pub controller: Option<i32>,
    pub estimator: Option<i32>,
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// The directory of the running executable (where cargo puts all binaries).
pub fn default_bin_dir() -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."))
}

/// The program and leading arguments that start `role`: the dedicated
/// `stabilizer-ROLE` binary in `dir` when it exists, else the `stabilizer`
/// binary's `ROLE` subcommand (the same code; `cargo run` builds only that one).
fn role_command(dir: &Path, role: &str) -> Result<(PathBuf, Vec<String>), LaunchError> {
    let dedicated = dir.join(format!("stabilizer-{role}"));
    if dedicated.is_file() {
        return Ok((dedicated, Vec::new()));
    }
    let main = dir.join("stabilizer");
    if main.is_file() {
        return Ok((main, vec![role.to_string()]));
    }
    Err(LaunchError::MissingBinary {
        name: format!("stabilizer-{role}"),
        dir: dir.to_path_buf(),
    })
}

fn spawn(bin: &Path, args: &[String]) -> Result<Child, LaunchError> {
    Command::new(bin)
        .args(args)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .spawn()
        .map_err(|source| LaunchError::Spawn {
            name: bin.display().to_string(),
            source,
        })
}

fn read_report<T: for<'de> Deserialize<'de>>(
    role: &'static str,
    path: &Path,
) -> Result<T, LaunchError> {
    let text = std::fs::read_to_string(path).map_err(|e| LaunchError::Report {
        role,
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    serde_json::from_str(&text).map_err(|e| LaunchError::Report {
        role,
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Runs one loop to the end and returns the merged report.
pub fn run(opts: &RunOptions) -> Result<RunReport, LaunchError> {
    let cfg = &opts.config;
    cfg.validate()?;
    let placement = opts.cpus.resolve(crate::clock::num_cpus())?;
    eprintln!("[run] placement: {}", placement.description);
    let system = cfg.system()?;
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
    child_cfg.system = if opts.external_plant && !cfg.has_explicit_system() {
        // The external plant's dimensions decide; the estimator uses Q = I, R = I.
        None
    } else {
        Some(
            toml::from_str(&system.to_toml())
                .map_err(|e| crate::config::ConfigError::Invalid(e.to_string()))?,
        )
    };
    let truth_known = !opts.external_plant;
    let cfg_path = opts.run_dir.join("loop.toml");
    crate::files::write_private(&cfg_path, child_cfg.to_toml().as_bytes())
        .map_err(io(&cfg_path))?;
    let report_path = |role: &str| opts.run_dir.join(format!("{role}.json"));
    for role in ["plant", "controller", "estimator"] {
        let _ = std::fs::remove_file(report_path(role));
    }
    let common = vec!["--config".to_string(), cfg_path.display().to_string()];
    let with = |lead: &[String], role: &str, extra: &[String]| -> Vec<String> {
        let mut v = lead.to_vec();
        v.extend_from_slice(&common);
        v.push("--report".into());
        v.push(report_path(role).display().to_string());
        v.extend_from_slice(extra);
        v
    };
    let record = opts
        .record
        .clone()
        .or_else(|| opts.plot.as_ref().map(|_| opts.run_dir.join("record.csv")));
    let mut plant_extra = Vec::new();
    let mut controller_extra = Vec::new();
    let mut estimator_extra = Vec::new();
    for (cpu, extra) in [
        (placement.plant, &mut plant_extra),
        (placement.controller, &mut controller_extra),
        (placement.estimator, &mut estimator_extra),
    ] {
        if let Some(cpu) = cpu {
            extra.extend(["--cpu".to_string(), cpu.to_string()]);
        }
    }
    if let Some(r) = &record {
        plant_extra.push("--record".into());
        plant_extra.push(r.display().to_string());
    }
    type Role = (&'static str, (PathBuf, Vec<String>), Vec<String>);
    let mut roles: Vec<Role> = vec![
        (
            "estimator",
            role_command(&opts.bin_dir, "estimator")?,
            [
                "--state-file".to_string(),
                opts.run_dir
                    .join("estimator.state.json")
                    .display()
                    .to_string(),
            ]
            .into_iter()
            .chain(estimator_extra)
            .collect(),
        ),
        (
            "controller",
            role_command(&opts.bin_dir, "controller")?,
            controller_extra,
        ),
    ];
    if !opts.external_plant {
        roles.push(("plant", role_command(&opts.bin_dir, "plant")?, plant_extra));
    }
    INTERRUPTED.store(false, Ordering::SeqCst);
    // SAFETY: installs a handler that only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_sigint as *const () as libc::sighandler_t);
    }
    let mut children: Vec<(&'static str, Child)> = Vec::new();
    for (role, bin, extra) in &roles {
        match spawn(&bin.0, &with(&bin.1, role, extra)) {
            Ok(c) => children.push((role, c)),
            Err(e) => {
                terminate(&mut children);
                return Err(e);
            }
        }
    }
    let n = children.len();
    let started = Instant::now();
    let mut statuses: Vec<Option<ExitStatus>> = vec![None; n];
    let mut outcome_override = None;
    let mut term_sent = false;
    let mut plant_done_at: Option<Instant> = None;
    let mut restarts: Vec<RestartRecord> = Vec::new();
    loop {
        for (i, (role, c)) in children.iter_mut().enumerate() {
            if statuses[i].is_none() {
                if let Ok(Some(s)) = c.try_wait() {
                    use std::os::unix::process::ExitStatusExt;
                    let crashed = s.signal().is_some() || s.code() == Some(1);
                    let count = restarts.iter().filter(|r| r.role == *role).count();
                    if opts.restart_on_crash && crashed && !term_sent && count < MAX_RESTARTS {
                        let (_, bin, extra) = &roles[i];
                        match spawn(&bin.0, &with(&bin.1, role, extra)) {
                            Ok(new) => {
                                eprintln!(
                                    "[run] the {role} died ({}); restarted it as pid {} (restart {} of at most {MAX_RESTARTS})",
                                    match (s.code(), s.signal()) {
                                        (_, Some(sig)) => format!("signal {sig}"),
                                        (Some(code), _) => format!("exit code {code}"),
                                        _ => "unknown".into(),
                                    },
                                    new.id(),
                                    count + 1
                                );
                                restarts.push(RestartRecord {
                                    role: role.to_string(),
                                    after_ms: started.elapsed().as_millis() as u64,
                                    exit_code: s.code(),
                                    signal: s.signal(),
                                    new_pid: new.id(),
                                });
                                *c = new;
                                continue;
                            }
                            Err(e) => eprintln!("[run] could not restart the {role}: {e}"),
                        }
                    }
                    statuses[i] = Some(s);
                }
            }
        }
        if statuses.iter().all(Option::is_some) {
            break;
        }
        if n == 3 && statuses[2].is_some() && plant_done_at.is_none() {
            plant_done_at = Some(Instant::now());
        }
        let interrupted = INTERRUPTED.load(Ordering::SeqCst);
        let timed_out = started.elapsed() > opts.timeout;
        // The others follow the plant's final state within moments; a child
        // that failed stops the rest.
        let stragglers = plant_done_at.is_some_and(|t| t.elapsed() > Duration::from_secs(5));
        let any_failed = statuses.iter().flatten().any(|s| !s.success());
        if (interrupted || timed_out || stragglers || any_failed) && !term_sent {
            if interrupted {
                outcome_override = Some("interrupted");
            } else if timed_out {
                outcome_override = Some("timeout");
            }
            std::thread::sleep(Duration::from_millis(300));
            for (i, (_, c)) in children.iter().enumerate() {
                if statuses[i].is_none() {
                    // SAFETY: sending SIGTERM to our own child process.
                    unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
                }
            }
            term_sent = true;
        }
        if term_sent && started.elapsed() > opts.timeout + Duration::from_secs(10) {
            terminate(&mut children);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    if INTERRUPTED.load(Ordering::SeqCst) {
        outcome_override = Some("interrupted");
    }
    // SAFETY: restores the default SIGINT disposition.
    unsafe {
        libc::signal(libc::SIGINT, libc::SIG_DFL);
    }
    let code = |i: usize| statuses.get(i).copied().flatten().and_then(|s| s.code());
    let pids = Pids {
        estimator: children[0].1.id(),
        controller: children[1].1.id(),
        plant: children.get(2).map_or(0, |c| c.1.id()),
    };
    let exit_codes = ExitCodes {
        estimator: code(0),
        controller: code(1),
        plant: code(2),
    };
    let plant: Option<PlantReport> = if opts.external_plant {
        None
    } else {
        read_report("plant", &report_path("plant")).ok()
    };
    let controller: Option<ControllerReport> =
        read_report("controller", &report_path("controller")).ok();
    let estimator: Option<EstimatorReport> =
        read_report("estimator", &report_path("estimator")).ok();
    let mut rep = RunReport {
        loop_name: cfg.loop_name.clone(),
        method: cfg.estimator.method.name().into(),
        episodes: cfg.estimator.episodes,
        sigma: cfg.estimator.sigma,
        horizon: cfg.estimator.horizon,
        rate_hz: cfg.rate_hz,
        wait: cfg.wait.name().into(),
        placement: placement.clone(),
        pids,
        exit_codes,
        record: opts.record.clone(),
        restarts,
        ..RunReport::default()
    };
    rep.latency_source = "none".into();
    if let Some(p) = &plant {
        rep.steps = p.steps;
        rep.deadline_misses = p.deadline_misses;
        rep.latency_ns = p.latency_ns;
        rep.step_latency = p.step_latency;
        rep.latency_source = "plant".into();
        rep.skipped_ticks = p.skipped_ticks;
        rep.tick_jitter_ns = p.tick_jitter_ns;
        rep.norm_at_switch = p.norm_at_switch;
        rep.settled_rms_norm = p.settled_rms_norm;
        rep.exploration_rms_norm = p.exploration_rms_norm;
        rep.steps_to_settle = p.steps_to_settle;
        rep.cpu_fraction.plant = p.cpu_time_ns as f64 / p.wall_time_ns.max(1) as f64;
        rep.learned_applied_step = p.switch_step;
    }
    if let (None, Some(e)) = (&plant, &estimator) {
        // External plant: the decay as the estimator saw it.
        rep.steps = e.samples.saturating_sub(1);
        rep.norm_at_switch = e.norm_at_switch;
        rep.settled_rms_norm = e.settled_rms_norm;
        rep.exploration_rms_norm = e.exploration_rms_norm;
        rep.steps_to_settle = e.steps_to_settle;
        rep.learned_applied_step = e.switch_step;
        let timing = &e.plant_timing;
        rep.deadline_misses = timing.missed_input_flags;
        if let Some(lat) = timing.step_latency {
            rep.latency_ns = lat.all;
            rep.step_latency = lat;
            rep.latency_source = "telemetry".into();
            rep.deadline_misses = lat.counts.late + lat.counts.censored;
            rep.skipped_ticks = timing.skipped_ticks;
        }
        if e.plant_period_ns > 0 {
            rep.rate_hz = 1e9 / e.plant_period_ns as f64;
        }
    }
    if let Some(e) = &estimator {
        rep.estimated_rho = e.estimated_rho;
        rep.learned_gain = e.learned_gain.clone();
        rep.learned_scheduled_step = e.learned_scheduled_step;
        rep.lost_samples = e.lost_samples;
        rep.off_schedule_pairs = e.off_schedule_pairs;
        rep.used_rows = e.used_rows.clone();
        rep.cpu_fraction.estimator = e.cpu_time_ns as f64 / e.wall_time_ns.max(1) as f64;
        if let (Some(a), Some(b)) = (e.last_sample_ns, e.learned_published_ns) {
            rep.gain_switch_latency_ns = Some(b.saturating_sub(a));
        }
        if let Some(theta) = e.theta_hat.as_ref().filter(|_| truth_known) {
            let th = rows_to_matrix(theta);
            rep.theta_error = spectral_norm(&(th - system.theta()));
        }
        if let Some(l) = e.learned_gain.as_ref().filter(|_| truth_known) {
            let l = rows_to_matrix(l);
            if l.shape() == (system.r_dim(), system.p()) {
                rep.true_rho = spectral_radius(&(&system.a + &system.b * l));
            }
        }
    }
    if let Some(c) = &controller {
        rep.controller_compute_ns = c.compute_ns;
        rep.stop_reason = c.stop_reason.clone();
        rep.cpu_fraction.controller = c.cpu_time_ns as f64 / c.wall_time_ns.max(1) as f64;
        rep.switches_on_schedule = c
            .switches
            .iter()
            .filter(|s| s.kind == "exploration")
            .all(|s| s.on_schedule)
            && !c.switches.is_empty();
        rep.learned_on_schedule = c
            .switches
            .iter()
            .any(|s| s.kind == "learned" && s.on_schedule);
        if let (Some(sw), Some(e)) = (c.switches.iter().find(|s| s.kind == "learned"), &estimator) {
            if let Some(last) = e.last_sample_ns {
                rep.gain_apply_latency_ns = Some(sw.applied_ns.saturating_sub(last));
            }
        }
    }
    let settled = match (rep.settled_rms_norm, rep.exploration_rms_norm) {
        (Some(s), Some(x)) => s < x,
        _ => false,
    };
    rep.stabilized = match rep.true_rho {
        Some(rho) => rho < 1.0,
        None => rep.estimated_rho.is_some_and(|r| r < 1.0) && settled,
    };
    rep.outcome = if let Some(o) = outcome_override {
        o.into()
    } else if plant.as_ref().is_some_and(|p| p.outcome == "diverged")
        || controller.as_ref().is_some_and(|c| c.outcome == "diverged")
        || estimator.as_ref().is_some_and(|e| e.outcome == "diverged")
    {
        "diverged".into()
    } else if estimator
        .as_ref()
        .is_some_and(|e| e.outcome == "plant_lost")
        || controller
            .as_ref()
            .is_some_and(|c| c.outcome == "plant_lost")
    {
        "plant_lost".into()
    } else if estimator
        .as_ref()
        .is_some_and(|e| e.outcome == "fit_failed")
    {
        "fit_failed".into()
    } else if [rep.exit_codes.controller, rep.exit_codes.estimator]
        .iter()
        .all(|c| *c == Some(0))
        && (plant
            .as_ref()
            .is_some_and(|p| p.outcome == "finished" && rep.exit_codes.plant == Some(0))
            || (opts.external_plant && estimator.as_ref().is_some_and(|e| e.outcome == "finished")))
    {
        "finished".into()
    } else {
        "error".into()
    };
    rep.plant = plant;
    rep.controller = controller;
    rep.estimator = estimator;
    if let (Some(plot), Some(record)) = (&opts.plot, &record) {
        match crate::plots::write_run_plot(&rep, record, plot) {
            Ok(()) => rep.plot = Some(plot.clone()),
            Err(e) => eprintln!("[run] could not draw {}: {e}", plot.display()),
        }
    }
    Ok(rep)
}

fn terminate(children: &mut [(&'static str, Child)]) {
    for (_, c) in children.iter_mut() {
        let _ = c.kill();
        let _ = c.wait();
    }
}

fn rows_to_matrix(rows: &[Vec<f64>]) -> nalgebra::DMatrix<f64> {
    let n = rows.len();
    let m = rows.first().map_or(0, Vec::len);
    nalgebra::DMatrix::from_fn(n, m, |i, j| rows[i].get(j).copied().unwrap_or(f64::NAN))
}

impl RunReport {
    /// The report for people.
    pub fn render(&self) -> String {
        let f =
            |v: Option<f64>, d: usize| v.map(|x| format!("{x:.d$}")).unwrap_or_else(|| "-".into());
        let ns = |v: Option<u64>| v.map(crate::report::fmt_ns).unwrap_or_else(|| "-".into());
        let mut s = String::new();
        s.push_str(&format!(
            "run `{}`: {} with k = {}, sigma = {}, T = {}, at {:.0} Hz, wait {}\n",
            self.loop_name,
            self.method.to_uppercase(),
            self.episodes,
            self.sigma,
            self.horizon,
            self.rate_hz,
            self.wait
        ));
        s.push_str(&format!("placement: {}\n", self.placement.description));
        for (role, rt) in [
            ("plant", self.plant.as_ref().and_then(|p| p.rt.as_ref())),
            (
                "controller",
                self.controller.as_ref().and_then(|c| c.rt.as_ref()),
            ),
        ] {
            if let Some(rt) = rt {
                s.push_str(&format!(
                    "real-time ({role}): applied: {}; refused: {}\n",
                    if rt.applied.is_empty() {
                        "nothing".into()
                    } else {
                        rt.applied.join(", ")
                    },
                    if rt.refused.is_empty() {
                        "nothing".into()
                    } else {
                        rt.refused.join("; ")
                    }
                ));
            }
        }
        if let Some(why) = &self.stop_reason {
            s.push_str(&format!("stopped by the safety supervisor: {why}\n"));
        }
        s.push_str(&format!(
            "outcome: {}   learned gain stabilizes: {}\n",
            self.outcome,
            if self.stabilized { "YES" } else { "NO" }
        ));
        s.push_str(&format!(
            "  rho(A0 + B0 L_hat) = {}   estimated rho(A_hat + B_hat L_hat) = {}   ||theta_hat - theta0|| = {}\n",
            f(self.true_rho, 3),
            f(self.estimated_rho, 3),
            f(self.theta_error, 3)
        ));
        s.push_str(&format!(
            "  state norm: {} at the switch (step {}), RMS {} during exploration -> RMS {} settled, {} steps to settle\n",
            self.norm_at_switch.map(|v| format!("{v:.3e}")).unwrap_or_else(|| "-".into()),
            self.learned_applied_step.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
            self.exploration_rms_norm.map(|v| format!("{v:.3e}")).unwrap_or_else(|| "-".into()),
            f(self.settled_rms_norm, 3),
            self.steps_to_settle.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
        ));
        s.push_str(&format!(
            "steps: {}   deadline misses: {}   lost samples: {}   pairs off schedule: {}   rows fitted per episode: {:?}\n",
            self.steps, self.deadline_misses, self.lost_samples, self.off_schedule_pairs, self.used_rows
        ));
        let c = self.step_latency.counts;
        match self.latency_source.as_str() {
            "none" => {
                let version = self
                    .estimator
                    .as_ref()
                    .map_or(0, |e| e.plant_timing.protocol_version);
                s.push_str(&format!(
                    "step latency: not reported (the plant speaks protocol version {version}, which has no telemetry; version 2 plants report it); deadline misses from the plant's MISSED_INPUT flags\n"
                ));
            }
            source => {
                s.push_str(&format!(
                    "step latency (x published -> u received, every step{}): {}\n",
                    if source == "telemetry" {
                        ", as the plant reported it"
                    } else {
                        ""
                    },
                    self.latency_ns.render()
                ));
                s.push_str(&format!(
                    "  {} on time, {} late (counted at their true arrival: {}), {} censored (never answered: counted at the deadline), {} ticks skipped\n",
                    c.on_time,
                    c.late,
                    if c.late > 0 {
                        format!("p50 {}, max {}", crate::report::fmt_ns(self.step_latency.late_latency.p50), crate::report::fmt_ns(self.step_latency.late_latency.max))
                    } else {
                        "-".into()
                    },
                    c.censored,
                    self.skipped_ticks
                ));
            }
        }
        s.push_str(&format!(
            "controller compute (x received -> u published): {}\n",
            self.controller_compute_ns.render()
        ));
        if self.plant.is_some() {
            s.push_str(&format!("tick jitter: {}\n", self.tick_jitter_ns.render()));
        }
        s.push_str(&format!(
            "gain switch: scheduled step {}, applied step {} (on schedule: {}); exploration switches on schedule: {}\n",
            self.learned_scheduled_step.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
            self.learned_applied_step.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
            if self.learned_on_schedule { "yes" } else { "NO" },
            if self.switches_on_schedule { "yes" } else { "NO" }
        ));
        s.push_str(&format!(
            "  last exploration sample -> learned gain published {}, -> applied {}\n",
            ns(self.gain_switch_latency_ns),
            ns(self.gain_apply_latency_ns)
        ));
        s.push_str(&format!(
            "cpu: plant {:.0}%  controller {:.0}%  estimator {:.0}% of a core\n",
            100.0 * self.cpu_fraction.plant,
            100.0 * self.cpu_fraction.controller,
            100.0 * self.cpu_fraction.estimator
        ));
        s.push_str(&format!(
            "pids: plant {}  controller {}  estimator {}   exit codes: {:?} {:?} {:?}\n",
            if self.pids.plant == 0 {
                "external".to_string()
            } else {
                self.pids.plant.to_string()
            },
            self.pids.controller,
            self.pids.estimator,
            self.exit_codes.plant,
            self.exit_codes.controller,
            self.exit_codes.estimator
        ));
        for r in &self.restarts {
            s.push_str(&format!(
                "restarted: the {} after {} ms ({}), now pid {}\n",
                r.role,
                r.after_ms,
                match (r.exit_code, r.signal) {
                    (_, Some(sig)) => format!("killed by signal {sig}"),
                    (Some(c), _) => format!("exit code {c}"),
                    _ => "unknown".into(),
                },
                r.new_pid
            ));
        }
        if let Some(p) = &self.plot {
            s.push_str(&format!("plot: {}\n", p.display()));
        }
        if let Some(r) = &self.record {
            s.push_str(&format!("record: {}\n", r.display()));
        }
        s
    }

    /// The JSON object of `stabilizer run --json`.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }
}
