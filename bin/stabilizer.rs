//! The `stabilizer` command-line tool: `run`, `replay`, `sweep`, `lqr`, `ipc-config`, `bridge`, and the three roles as subcommands (`plant`, `controller`, `estimator`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

#[path = "roles_main.rs"]
mod roles_main;
use indicatif::{ProgressBar, ProgressStyle};

use stabilizer::algorithm::Method;
use stabilizer::cli::LoopArgs;
use stabilizer::math::dare::solve_dare;
use stabilizer::system::System;
use stabilizer::{launch, plots, report, sweep};

#[derive(Parser)]
#[command(
    name = "stabilizer",
    version,
    about = "Learn to stabilize an unknown, unstable stochastic linear plant (SF / SP randomized algorithms)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print where this user's loops keep their iceoryx2 files (root path
    /// and file prefix of a domain), or with --toml the iceoryx2 config
    /// file a plant in another language loads to join them.
    IpcConfig {
        /// The domain (as --domain of the loop); the default one when omitted.
        #[arg(long)]
        domain: Option<String>,
        /// Print the whole iceoryx2 config file (TOML).
        #[arg(long)]
        toml: bool,
    },
    /// Solve the Riccati equation of the system and print K, L and rho(A + B L).
    Lqr {
        /// System file (TOML); the paper's system when omitted.
        #[arg(long)]
        system: Option<PathBuf>,
        /// Print one JSON object {k, l, spectral_radius}.
        #[arg(long)]
        json: bool,
    },
    /// Write a system file of a random unstable plant (the sweep's
    /// families): `stabilizer random-plant n=64,r=3,unstable=3 --seed 7
    /// --out plant.toml`, then `stabilizer run --system plant.toml`.
    RandomPlant {
        /// n=STATES,r=INPUTS,unstable=MODES (orthogonal eigenbasis,
        /// unstable |lambda| in 1.15-1.35, the rest in (-0.9, 0.9),
        /// Gaussian B, Q = I, R = I, noise 1).
        family: stabilizer::family::RandomFamily,
        /// The plant drawn (the same seed, the same plant).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Write it here (atomically); standard output when omitted.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Monte Carlo study of SF and SP (the paper's section IV): CSVs, summary and figures.
    /// `--shard I/N` runs one of N parts (on as many machines);
    /// `sweep merge DIR` makes the whole study's output from the parts.
    #[command(args_conflicts_with_subcommands = true)]
    Sweep {
        #[command(subcommand)]
        action: Option<SweepAction>,
        /// System file (TOML); the paper's system when omitted.
        #[arg(long, conflicts_with = "random_plants")]
        system: Option<PathBuf>,
        /// Instead of one system, a family of random plants, one drawn per
        /// replication from the seed: n=STATES,r=INPUTS,unstable=MODES
        /// (orthogonal eigenbasis, unstable |lambda| in 1.15-1.35, the rest
        /// in (-0.9, 0.9), Gaussian B, Q = I, R = I, noise 1).
        #[arg(long)]
        random_plants: Option<stabilizer::family::RandomFamily>,
        /// Methods, comma separated: sf, sp, and ce (the certainty-equivalence
        /// baseline: white-noise open-loop input, then LQR; ignores k).
        #[arg(long, value_delimiter = ',', default_value = "sf,sp")]
        methods: Vec<Method>,
        /// Exploration schedules, comma separated: paper (k equal episodes, the
        /// paper's figures), bounded (episodes end at --peak-bound, recovery in
        /// between), subspace (learns only the unstable subspace; --estimator pooled).
        #[arg(long, value_delimiter = ',', default_value = "paper")]
        exploration: Vec<stabilizer::learn::Exploration>,
        /// Estimators, comma separated: two-stage (the paper's) or pooled.
        #[arg(long, value_delimiter = ',', default_value = "two-stage")]
        estimator: Vec<stabilizer::learn::Estimator>,
        /// Commit rules, comma separated: schedule (after k episodes) or
        /// confidence (bounded + pooled only: once the fit is confident).
        #[arg(long, value_delimiter = ',', default_value = "schedule")]
        commit: Vec<stabilizer::learn::Commit>,
        /// Bounded exploration: peak bound P on ||x||, relative to the noise level.
        #[arg(long, default_value_t = stabilizer::learn::DEFAULT_PEAK_BOUND)]
        peak_bound: f64,
        /// Numbers of episodes k, comma separated.
        #[arg(long = "k", value_delimiter = ',', default_value = "2,3,4,5")]
        ks: Vec<usize>,
        /// Standard deviations of the random gains / parameters, comma separated.
        #[arg(long, value_delimiter = ',', default_value = "0.01,1,100")]
        sigma: Vec<f64>,
        /// Horizons T, comma separated.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "10,20,30,50,75,100,150,200,300,500,750,1000"
        )]
        horizons: Vec<usize>,
        /// Replications per combination.
        #[arg(long, default_value_t = 100)]
        reps: usize,
        /// Seed of the whole study (results do not depend on the thread count).
        #[arg(long, default_value_t = 2019)]
        seed: u64,
        /// Output directory for replications.csv, summary.csv and the
        /// figures (with --shard: for the shard's file, shard-I-of-N.shard).
        #[arg(long, default_value = "results")]
        out: PathBuf,
        /// Skip the figures.
        #[arg(long)]
        no_plots: bool,
        /// Run only part I of N (0 <= I < N; every N-th replication from
        /// the I-th) and write it to OUT/shard-I-of-N.shard; `stabilizer
        /// sweep merge` combines the N parts. For job arrays: Slurm
        /// `--shard $SLURM_ARRAY_TASK_ID/N`, Kubernetes `--shard
        /// $JOB_COMPLETION_INDEX/N`.
        #[arg(long)]
        shard: Option<sweep::shard::Shard>,
    },
    /// Feed a recorded live run (`run --record FILE.csv`) through the same
    /// bounded learner and print what it learned: the live theta_hat and
    /// learned gain, bit for bit. Give the run's flags or --config.
    Replay {
        /// The `--record` CSV of the run.
        file: PathBuf,
        #[command(flatten)]
        common: LoopArgs,
        /// A report of the same run (`run --json` output, or the estimator's
        /// report) to compare with, bit for bit (exit code 1 if they differ).
        #[arg(long)]
        compare: Option<PathBuf>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// One process of the live loop: the simulated plant (same as stabilizer-plant).
    Plant(stabilizer::cli::PlantArgs),
    /// One process of the live loop: the controller (same as stabilizer-controller).
    Controller(stabilizer::cli::ControllerArgs),
    /// One process of the live loop: the estimator (same as stabilizer-estimator).
    Estimator(stabilizer::cli::EstimatorArgs),
    /// Run the live loop: plant, controller and estimator as three processes over iceoryx2.
    Run(RunArgs),
    /// Watch a running loop live without slowing it: PlotJuggler's UDP
    /// feed (JSON batches to 127.0.0.1:9870) and, with --http, a page in
    /// the browser (||x||, latency, misses, the learner's phase and verdict).
    Monitor(MonitorArgs),
    /// Bare zenoh with the bridge's session and publisher settings: a
    /// ping-pong between two processes, back to back or paced (the
    /// latency bench's baseline for the bridge pair). Needs the `zenoh` feature.
    #[cfg(feature = "zenoh")]
    #[command(hide = true)]
    ZenohPing {
        /// ping (measures, prints a JSON report) or pong (answers until the ping side stops).
        #[arg(long)]
        side: String,
        /// Names the keys (stabilizer/LOOP/ping, .../pong).
        #[arg(long = "loop", default_value = "zping")]
        loop_name: String,
        #[command(flatten)]
        net: NetArgs,
        /// Round trips to measure.
        #[arg(long, default_value_t = 3000)]
        count: usize,
        /// Round trips before measuring.
        #[arg(long, default_value_t = 200)]
        warmup: usize,
        /// Pace the pings at this rate; 0: back to back.
        #[arg(long, default_value_t = 0.0)]
        rate_hz: f64,
        /// Payload bytes.
        #[arg(long, default_value_t = 80)]
        payload: usize,
        /// Pin this process to a CPU.
        #[arg(long)]
        cpu: Option<usize>,
        /// SCHED_FIFO at this priority (as the bridge's --rt-priority); 0: normal.
        #[arg(long, default_value_t = 0)]
        rt_priority: i32,
    },
    /// Forward one loop between this host's iceoryx2 domain and zenoh (the
    /// plant on one host, the controller and estimator on another).
    Bridge {
        /// plant: on the plant's host; service: on the controller's and estimator's host.
        #[arg(long)]
        side: stabilizer::bridge::Side,
        /// Loop name (as on the loop's processes).
        #[arg(long = "loop", default_value = "default")]
        loop_name: String,
        /// iceoryx2 domain of this host's processes (as their --domain).
        #[arg(long)]
        domain: Option<String>,
        #[command(flatten)]
        net: NetArgs,
        /// Service side: local subscribers of the state service (controller,
        /// estimator) to wait for before announcing itself to the plant side.
        #[arg(long, default_value_t = 2)]
        min_subscribers: usize,
        /// Write the JSON report here (rewritten every 500 ms and at the end).
        #[arg(long)]
        report: Option<PathBuf>,
        /// Do not print the summary at the end (a launcher prints it).
        #[arg(long)]
        quiet: bool,
        /// Run at SCHED_FIFO at this priority, zenoh's threads included
        /// (`run --rt`, the default where permitted, gives 81: above the
        /// plant's 80 and the controller's 79); 0: normal scheduling.
        #[arg(long, default_value_t = 0)]
        rt_priority: i32,
    },
}

/// `stabilizer monitor`'s arguments.
#[derive(Subcommand)]
enum SweepAction {
    /// Combine the shards of one study (`sweep --shard I/N`) into exactly
    /// the replications.csv, summary.csv and figures one machine makes.
    Merge {
        /// Shard files, or directories holding them (shard-I-of-N.shard).
        #[arg(required = true)]
        shards: Vec<PathBuf>,
        /// Output directory for replications.csv, summary.csv and the figures.
        #[arg(long, default_value = "results")]
        out: PathBuf,
        /// Skip the figures.
        #[arg(long)]
        no_plots: bool,
    },
}

#[derive(clap::Args)]
struct MonitorArgs {
    /// Loop name (as on the loop's processes).
    #[arg(long = "loop", default_value = "default")]
    loop_name: String,
    /// iceoryx2 domain of the loop (as its --domain).
    #[arg(long)]
    domain: Option<String>,
    /// PlotJuggler's UDP server (JSON batches; PlotJuggler 3.16 or later),
    /// HOST:PORT, or `off`.
    #[arg(long, default_value = stabilizer::monitor::DEFAULT_UDP)]
    udp: String,
    /// Serve the live page here: PORT (on 127.0.0.1) or HOST:PORT.
    #[arg(long)]
    http: Option<String>,
    /// Send what arrived every this many milliseconds (1-50; 20-40 suits PlotJuggler).
    #[arg(long, default_value_t = 25)]
    flush_ms: u64,
    /// Wait this long for the loop to run.
    #[arg(long, default_value_t = 60.0)]
    wait_s: f64,
    /// Stop after this many seconds (default: when the run ends).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Keep watching after the run ends (for the next run on the loop).
    #[arg(long)]
    follow: bool,
    /// Write the JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Print the report as JSON on stdout at the end.
    #[arg(long)]
    json: bool,
    /// Take the state subscriber at once (a launcher whose plant waits for
    /// the monitor too); by default it waits for the loop's first input.
    #[arg(long, hide = true)]
    states_at_start: bool,
}

impl MonitorArgs {
    fn options(&self) -> Result<stabilizer::monitor::MonitorOptions> {
        let addr = |s: &str, what: &str| {
            stabilizer::monitor::parse_addr(s).map_err(|e| anyhow::anyhow!("--{what}: {e}"))
        };
        let udp = if self.udp == "off" {
            None
        } else {
            Some(addr(&self.udp, "udp")?)
        };
        let http = self.http.as_deref().map(|h| addr(h, "http")).transpose()?;
        if let Some(h) = http {
            if !h.ip().is_loopback() {
                eprintln!(
                    "[monitor] the page listens on {h}: reachable from other hosts (give 127.0.0.1:PORT for this host only)"
                );
            }
        }
        if self.flush_ms == 0 || self.flush_ms > 50 {
            anyhow::bail!(
                "--flush-ms {}: give 1 to 50 (25 suits PlotJuggler; the monitor's input buffer holds 64 steps, 64 ms at 1 kHz)",
                self.flush_ms
            );
        }
        if !(self.wait_s > 0.0 && self.wait_s.is_finite()) {
            anyhow::bail!(
                "--wait-s {}: give a positive number of seconds",
                self.wait_s
            );
        }
        Ok(stabilizer::monitor::MonitorOptions {
            loop_name: self.loop_name.clone(),
            udp,
            http,
            flush_every: std::time::Duration::from_millis(self.flush_ms),
            wait: std::time::Duration::from_secs_f64(self.wait_s),
            duration: self
                .duration_s
                .filter(|d| *d > 0.0 && d.is_finite())
                .map(std::time::Duration::from_secs_f64),
            follow: self.follow,
            report: self.report.clone(),
            states_at_start: self.states_at_start,
        })
    }
}

/// Where the bridge meets the other host's (zenoh).
/// `stabilizer run`'s arguments.
#[derive(clap::Args)]
struct RunArgs {
    #[command(flatten)]
    common: LoopArgs,
    /// Start `stabilizer monitor` with the run (PlotJuggler's UDP feed to
    /// 127.0.0.1:9870; --monitor-http for the page).
    #[arg(long)]
    monitor: bool,
    /// With --monitor: serve the live page here, PORT (on 127.0.0.1) or
    /// HOST:PORT (implies --monitor).
    #[arg(long)]
    monitor_http: Option<String>,
    /// With --monitor: PlotJuggler's UDP server, HOST:PORT or `off`.
    #[arg(long)]
    monitor_udp: Option<String>,
    /// Print one JSON object instead of the human report.
    #[arg(long)]
    json: bool,
    /// Draw the state norm over time and the latency distribution to this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Write every step (step, time, x, u, gain, episode, latency) to this CSV.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Directory for the processes' reports, config and checkpoint; must be
    /// yours and not writable by others (default: run-LOOP-PID in
    /// $XDG_RUNTIME_DIR/stabilizer, else in $TMPDIR/stabilizer-UID).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 600.0)]
    timeout: f64,
    /// Directory of the stabilizer-* binaries (default: next to this one).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Where the processes run: auto (plant and controller on distinct
    /// CPUs, the estimator off the controller's CPU), none (the
    /// scheduler decides), or PLANT,CONTROLLER[,ESTIMATOR] CPU numbers.
    #[arg(long, default_value = "auto")]
    cpus: stabilizer::placement::CpuChoice,
    /// builtin: simulate the plant; external: start only the controller and
    /// estimator and wait for your own plant process (docs/PROTOCOL.md).
    #[arg(long, value_enum, default_value = "builtin")]
    plant: PlantKind,
    /// Supervise the children: restart one that dies (SIGKILL, crash).
    #[arg(long)]
    restart_on_crash: bool,
    /// remote: the controller and estimator are on another host; start
    /// only the plant and a plant-side bridge (needs --connect/--listen).
    #[arg(long, value_enum, default_value = "local")]
    learner: LearnerKind,
    #[command(flatten)]
    net: NetArgs,
}

#[derive(Debug, Clone, Default, clap::Args)]
struct NetArgs {
    /// zenoh endpoint to connect to, e.g. tcp/192.168.1.20:7447 (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// zenoh configuration file (JSON5); --connect/--listen add to it.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Allow zenoh's multicast scouting (off by default).
    #[arg(long)]
    multicast_scouting: bool,
}

impl NetArgs {
    fn endpoints(&self) -> stabilizer::remote::Endpoints {
        stabilizer::remote::Endpoints {
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            zenoh_config: self.zenoh_config.clone(),
            multicast_scouting: self.multicast_scouting,
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LearnerKind {
    Local,
    Remote,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum PlantKind {
    Builtin,
    External,
    /// On another host: start the controller, the estimator and a
    /// service-side bridge (needs --connect/--listen).
    Remote,
}

fn main() {
    if let Err(e) = real_main() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn real_main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::IpcConfig { domain, toml } => {
            if toml {
                print!(
                    "{}",
                    stabilizer::transport::user_config_toml(domain.as_deref())?
                );
            } else {
                let c = stabilizer::transport::user_config(domain.as_deref())?;
                println!("root path: {}", c.global.root_path());
                println!("prefix:    {}", c.global.prefix);
            }
            Ok(())
        }
        Command::Lqr { system, json } => lqr(system, json),
        Command::RandomPlant { family, seed, out } => {
            family.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
            let text = format!(
                "# stabilizer random-plant {family} --seed {seed}\n{}",
                family.draw(seed).to_toml()
            );
            match out {
                Some(path) => stabilizer::files::write_private(&path, text.as_bytes())
                    .with_context(|| format!("cannot write {}", path.display()))?,
                None => print!("{text}"),
            }
            Ok(())
        }
        Command::Sweep {
            action:
                Some(SweepAction::Merge {
                    shards,
                    out,
                    no_plots,
                }),
            ..
        } => merge_sweep(&shards, out, !no_plots),
        Command::Sweep {
            action: None,
            system,
            random_plants,
            methods,
            exploration,
            estimator,
            commit,
            peak_bound,
            ks,
            sigma,
            horizons,
            reps,
            seed,
            out,
            no_plots,
            shard,
        } => {
            let strategies = stabilizer::learn::Strategy::combinations(
                &exploration,
                &estimator,
                &commit,
                peak_bound,
                &mut |skipped, why| eprintln!("sweep: skipping {skipped}: {why}"),
            );
            let cfg = sweep::SweepConfig {
                methods,
                strategies,
                ks,
                sigmas: sigma,
                horizons,
                reps,
                seed,
                random_plants,
            };
            match shard {
                Some(part) => run_sweep_shard(system, cfg, part, out),
                None => run_sweep(system, cfg, out, !no_plots),
            }
        }
        Command::Replay {
            file,
            common,
            compare,
            json,
        } => replay(file, common, compare, json),
        Command::Plant(a) => std::process::exit(roles_main::plant_main(a)),
        Command::Controller(a) => std::process::exit(roles_main::controller_main(a)),
        Command::Estimator(a) => std::process::exit(roles_main::estimator_main(a)),
        Command::Run(args) => match (args.learner, args.plant) {
            (LearnerKind::Remote, PlantKind::Builtin) => run_plant_host(args),
            (LearnerKind::Remote, _) => anyhow::bail!(
                "--learner remote runs the built-in plant here; --plant external/remote means the plant is elsewhere: use one or the other"
            ),
            _ => run_loop(args),
        },
        Command::Monitor(args) => {
            stabilizer::protocol::validate_loop_name(&args.loop_name)?;
            stabilizer::transport::set_domain(args.domain.as_deref())?;
            let opts = args.options()?;
            let r = stabilizer::monitor::run_monitor(&opts)?;
            if args.json {
                println!("{}", serde_json::to_string(&r)?);
            }
            Ok(())
        }
        #[cfg(feature = "zenoh")]
        Command::ZenohPing {
            side,
            loop_name,
            net,
            count,
            warmup,
            rate_hz,
            payload,
            cpu,
            rt_priority,
        } => {
            let ping = match side.as_str() {
                "ping" => true,
                "pong" => false,
                other => anyhow::bail!("--side {other}: give ping or pong"),
            };
            let e = net.endpoints();
            let opts = stabilizer::bridge::ping::PingOptions {
                net: stabilizer::bridge::BridgeOptions {
                    loop_name,
                    side: stabilizer::bridge::Side::Plant,
                    connect: e.connect,
                    listen: e.listen,
                    zenoh_config: e.zenoh_config,
                    multicast_scouting: e.multicast_scouting,
                    min_subscribers: 0,
                    report: None,
                    rt_priority: (rt_priority > 0).then_some(rt_priority),
                },
                ping,
                count,
                warmup,
                rate_hz: (rate_hz > 0.0).then_some(rate_hz),
                payload,
                cpu,
            };
            if let Some(r) = stabilizer::bridge::ping::run_ping(&opts)? {
                println!("{}", serde_json::to_string(&r)?);
            }
            Ok(())
        }
        Command::Bridge {
            side,
            loop_name,
            domain,
            net,
            min_subscribers,
            report,
            quiet,
            rt_priority,
        } => {
            stabilizer::transport::set_domain(domain.as_deref())?;
            let e = net.endpoints();
            let opts = stabilizer::bridge::BridgeOptions {
                loop_name,
                side,
                connect: e.connect,
                listen: e.listen,
                zenoh_config: e.zenoh_config,
                multicast_scouting: e.multicast_scouting,
                min_subscribers,
                report,
                rt_priority: (rt_priority > 0).then_some(rt_priority),
            };
            let r = stabilizer::bridge::run_bridge(&opts)?;
            if !quiet {
                eprint!("{}", r.render());
            }
            Ok(())
        }
    }
}

#[allow(clippy::too_many_arguments)]
/// What both `run` paths make of the arguments: the configuration (in
/// its domain), the run directory, the binaries, the time limit.
struct RunSetup {
    config: stabilizer::config::LoopConfig,
    run_dir: PathBuf,
    bin_dir: PathBuf,
    timeout: std::time::Duration,
}

impl RunSetup {
    /// `human_peer`: a person starts the other side (an external plant, the
    /// other host) by hand, so the connect timeout is at least 120 s
    /// unless `--connect-timeout` says otherwise.
    fn new(args: &RunArgs, human_peer: bool) -> Result<Self> {
        let mut config = args
            .common
            .resolve()
            .context("reading the loop configuration")?;
        stabilizer::transport::set_domain(config.domain.as_deref())?;
        if human_peer && args.common.connect_timeout.is_none() {
            config.connect_timeout_s = config.connect_timeout_s.max(120.0);
        }
        let run_dir = match &args.run_dir {
            Some(dir) => dir.clone(),
            None => stabilizer::files::private_dir()
                .context("preparing the private directory for the run's files")?
                .join(format!("run-{}-{}", config.loop_name, std::process::id())),
        };
        Ok(RunSetup {
            config,
            run_dir,
            bin_dir: args.bin_dir.clone().unwrap_or_else(launch::default_bin_dir),
            timeout: std::time::Duration::from_secs_f64(args.timeout.max(1.0)),
        })
    }
}

fn run_loop(args: RunArgs) -> Result<()> {
    let external_plant = args.plant != PlantKind::Builtin;
    let remote = (args.plant == PlantKind::Remote).then(|| args.net.endpoints());
    let json = args.json;
    let setup = RunSetup::new(&args, external_plant)?;
    let opts = launch::RunOptions {
        config: setup.config,
        bin_dir: setup.bin_dir,
        run_dir: setup.run_dir,
        record: args.record,
        plot: args.plot,
        timeout: setup.timeout,
        cpus: args.cpus,
        external_plant,
        restart_on_crash: args.restart_on_crash,
        monitor: (args.monitor || args.monitor_http.is_some()).then(|| {
            let mut m = Vec::new();
            if let Some(h) = &args.monitor_http {
                m.extend(["--http".to_string(), h.clone()]);
            }
            if let Some(u) = &args.monitor_udp {
                m.extend(["--udp".to_string(), u.clone()]);
            }
            m
        }),
    };
    // Everything that can be checked is checked before anything starts: a
    // bad configuration is one line and exit code 2, like a bad command line.
    let prepared = match launch::prepare(&opts) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {e}; nothing was started");
            std::process::exit(2);
        }
    };
    let config = &opts.config;
    let bridge = match &remote {
        Some(endpoints) => {
            stabilizer::files::ensure_private_dir(&opts.run_dir)
                .context("preparing the run directory")?;
            let b = stabilizer::remote::BridgeChild::spawn(
                &opts.bin_dir,
                config,
                stabilizer::bridge::Side::Service,
                endpoints,
                &opts.run_dir.join("bridge.json"),
            )?;
            eprintln!(
                "loop `{}`: starting the controller and estimator here and a bridge (pid {}) to the plant's host over zenoh {:?} {:?}; waiting up to {:.0} s for the plant (there: stabilizer run --learner remote ...)",
                config.loop_name,
                b.pid(),
                endpoints.connect,
                endpoints.listen,
                config.connect_timeout_s
            );
            Some(b)
        }
        None => None,
    };
    if bridge.is_some() {
    } else if external_plant {
        eprintln!(
            "loop `{}`: starting the controller and estimator; waiting up to {:.0} s for an external plant on services stabilizer/{}/state and stabilizer/{}/input (docs/PROTOCOL.md), e.g.\n    python examples/external_plant.py --loop {}",
            config.loop_name,
            config.connect_timeout_s,
            config.loop_name,
            config.loop_name,
            config.loop_name
        );
    } else if !json {
        eprintln!(
            "starting loop `{}`: plant, controller and estimator as separate processes, {} {} learner (reports in {})",
            config.loop_name,
            config.estimator.method.name().to_uppercase(),
            config.estimator.strategy().label(),
            opts.run_dir.display()
        );
    }
    let report = launch::run_prepared(&opts, prepared);
    let bridge = bridge.map(|b| b.stop());
    let report = report?;
    if json {
        let mut v: serde_json::Value =
            serde_json::from_str(&report.to_json()).context("the run's JSON report")?;
        if let (Some(b), Some(obj)) = (&bridge, v.as_object_mut()) {
            obj.insert("bridge".into(), serde_json::to_value(b).unwrap_or_default());
        }
        println!("{v}");
    } else {
        print!("{}", report.render());
        match &bridge {
            Some(Some(b)) => print!("{}", b.render()),
            Some(None) => eprintln!("bridge: wrote no report"),
            None => {}
        }
    }
    let code = report.outcome.exit_code();
    if code != 0 {
        std::process::exit(code);
    }
    Ok(())
}

fn replay(file: PathBuf, common: LoopArgs, compare: Option<PathBuf>, json: bool) -> Result<()> {
    let cfg = common
        .resolve()
        .context("reading the run's configuration")?;
    let system = cfg.system().context("loading the run's system")?;
    let rec = stabilizer::replay::Record::load(&file)?;
    let mut out = stabilizer::replay::replay(
        &rec,
        cfg.learner_config(cfg.estimator.noise_std.unwrap_or(system.noise_std)),
        cfg.estimator.strategy(),
        (&system.q, &system.r),
        cfg.seed,
        stabilizer::roles::estimator::wire::lead_steps(
            cfg.estimator.lead_steps,
            (1e9 / cfg.rate_hz.max(1e-3)) as u64,
            stabilizer::roles::estimator::wire::PAPER_LEAD,
        ),
        &cfg.limits,
    )?;
    let same = match &compare {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading the report {}", path.display()))?;
            let live: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a JSON report", path.display()))?;
            stabilizer::replay::compare(&mut out, &live)
        }
        None => true,
    };
    if json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print!("{}", out.render());
    }
    if !same {
        std::process::exit(1);
    }
    Ok(())
}

fn run_plant_host(args: RunArgs) -> Result<()> {
    let setup = RunSetup::new(&args, true)?;
    eprintln!(
        "loop `{}`: starting the plant and a bridge to the controller's host over zenoh {:?} {:?}; the plant starts ticking when the other host (stabilizer run --plant remote ...) is ready, waiting up to {:.0} s",
        setup.config.loop_name, args.net.connect, args.net.listen, setup.config.connect_timeout_s
    );
    let json = args.json;
    let opts = stabilizer::remote::PlantHostOptions {
        config: setup.config,
        bin_dir: setup.bin_dir,
        run_dir: setup.run_dir,
        endpoints: args.net.endpoints(),
        record: args.record,
        timeout: setup.timeout,
    };
    let report = stabilizer::remote::run_plant_host(&opts)?;
    if json {
        println!(
            "{}",
            serde_json::to_string(&report).context("the plant host's JSON report")?
        );
    } else {
        print!("{}", report.render());
    }
    if report.outcome != "finished" {
        std::process::exit(2);
    }
    Ok(())
}

fn load_system(path: Option<PathBuf>) -> Result<System> {
    let shown = path.as_ref().map(|p| p.display().to_string());
    System::load_or_paper(path.as_deref()).with_context(|| {
        format!(
            "loading system {}",
            shown.unwrap_or_else(|| "(built-in paper system)".into())
        )
    })
}

fn lqr(system: Option<PathBuf>, json: bool) -> Result<()> {
    let sys = load_system(system)?;
    let sol = solve_dare(&sys.a, &sys.b, &sys.q, &sys.r).context("solving the Riccati equation")?;
    if json {
        println!("{}", report::lqr_json(&sol));
    } else {
        print!("{}", report::lqr_text(&sol));
    }
    Ok(())
}

/// The sweep's system: a random family's first plant, or the file (the
/// paper's when none), and where it came from in words.
fn sweep_system(system: Option<PathBuf>, cfg: &sweep::SweepConfig) -> Result<(System, String)> {
    Ok(match &cfg.random_plants {
        Some(f) => (
            f.draw(sweep::plant_seed(cfg.seed, 0)),
            format!("random plants {f}"),
        ),
        None => {
            let what = system.as_ref().map_or_else(
                || "the paper's system".to_string(),
                |p| p.display().to_string(),
            );
            (load_system(system)?, what)
        }
    })
}

/// Progress on stderr: a bar on a terminal; elsewhere (a batch job's log)
/// a line at every tenth of the work and at most every 30 s otherwise.
struct Progress {
    bar: Option<ProgressBar>,
    label: String,
    total: u64,
    done: std::sync::atomic::AtomicU64,
    start: Instant,
    last: std::sync::Mutex<(Instant, u64)>,
}

impl Progress {
    fn new(label: &str, total: u64) -> Result<Self> {
        use std::io::IsTerminal;
        let bar = if std::io::stderr().is_terminal() {
            let bar = ProgressBar::new(total);
            bar.set_style(
                ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} replications  {per_sec}  eta {eta}",
                )
                .context("progress bar template")?,
            );
            Some(bar)
        } else {
            None
        };
        let now = Instant::now();
        Ok(Progress {
            bar,
            label: label.to_string(),
            total,
            done: 0.into(),
            start: now,
            last: std::sync::Mutex::new((now, 0)),
        })
    }

    fn inc(&self) {
        if let Some(b) = &self.bar {
            b.inc(1);
            return;
        }
        let done = self.done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        let Ok(mut last) = self.last.lock() else {
            return;
        };
        let tenth = (self.total / 10).max(1);
        let now = Instant::now();
        if done / tenth > last.1 / tenth
            || done == self.total
            || now.duration_since(last.0).as_secs() >= 30
        {
            *last = (now, done);
            let secs = now.duration_since(self.start).as_secs_f64();
            let rate = done as f64 / secs.max(1e-9);
            eprintln!(
                "{}: {done}/{} replications ({:.0} %), {rate:.0} per second, eta {:.0} s",
                self.label,
                self.total,
                100.0 * done as f64 / self.total.max(1) as f64,
                (self.total - done) as f64 / rate.max(1e-9)
            );
        }
    }

    fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

fn run_sweep(
    system: Option<PathBuf>,
    cfg: sweep::SweepConfig,
    out: PathBuf,
    plots_on: bool,
) -> Result<()> {
    let (sys, _) = sweep_system(system, &cfg)?;
    cfg.validate(&sys)?;
    let total = cfg.total() as u64;
    eprintln!(
        "sweep: {} combinations x {} replications = {total} runs on {} threads",
        cfg.combos().len(),
        cfg.reps,
        rayon::current_num_threads()
    );
    let progress = Progress::new("sweep", total)?;
    let start = Instant::now();
    let result = sweep::run_sweep(&sys, &cfg, &|| progress.inc())?;
    progress.finish();
    let secs = start.elapsed().as_secs_f64();
    write_sweep(&result, &out, plots_on)?;
    println!(
        "{total} replications in {secs:.2} s ({:.0} per second)",
        total as f64 / secs.max(1e-9)
    );
    Ok(())
}

/// One shard of a study: its part, to OUT/shard-I-of-N.shard.
fn run_sweep_shard(
    system: Option<PathBuf>,
    cfg: sweep::SweepConfig,
    part: sweep::shard::Shard,
    out: PathBuf,
) -> Result<()> {
    let (sys, what) = sweep_system(system, &cfg)?;
    cfg.validate(&sys)?;
    let total = cfg.total();
    let mine = part.tasks(total);
    let label = format!("sweep shard {part}");
    eprintln!(
        "{label}: {mine} of the study's {total} replications ({} combinations x {}) on {} threads",
        cfg.combos().len(),
        cfg.reps,
        rayon::current_num_threads()
    );
    let progress = Progress::new(&label, mine as u64)?;
    let start = Instant::now();
    let records = sweep::run_part(&sys, &cfg, part, &|| progress.inc())?;
    progress.finish();
    let secs = start.elapsed().as_secs_f64();
    let header = sweep::shard::ShardHeader {
        format: sweep::shard::FORMAT.into(),
        version: sweep::shard::VERSION,
        stabilizer: env!("CARGO_PKG_VERSION").into(),
        shard: part.index,
        shards: part.count,
        study_id: sweep::shard::study_id(&cfg, &sys),
        system: what,
        config: cfg,
        tasks: records.len(),
        total,
        seconds: secs,
    };
    let path = sweep::shard::write(&out, &header, &records)?;
    println!(
        "shard {part}: {} replications in {secs:.2} s; wrote {}",
        records.len(),
        path.display()
    );
    println!(
        "when all {} shards are done: stabilizer sweep merge {} --out DIR",
        part.count,
        out.display()
    );
    Ok(())
}

/// `sweep merge`: the shards' study, written as one machine writes it.
fn merge_sweep(shards: &[PathBuf], out: PathBuf, plots_on: bool) -> Result<()> {
    let (result, files) = sweep::shard::merge(shards)?;
    let h = &files[0].header;
    let secs: f64 = files.iter().map(|f| f.header.seconds).sum();
    eprintln!(
        "sweep merge: {} shards of study {} ({}), {} replications, {secs:.1} s of shard time",
        files.len(),
        h.study_id,
        h.system,
        result.records.len()
    );
    write_sweep(&result, &out, plots_on)
}

/// The study's files and summary (the same for a sweep and a merge).
fn write_sweep(result: &sweep::SweepResult, out: &std::path::Path, plots_on: bool) -> Result<()> {
    result.write_csv(out)?;
    let figures = if plots_on {
        plots::write_figures(result, out)?
    } else {
        Vec::new()
    };
    println!("{}", result.render_summary());
    if result.summaries.len() <= 100 {
        println!("{}", result.render_methods());
    } else {
        println!(
            "(peaks and steps to the learned gain per combination: {}/summary.csv)",
            out.display()
        );
    }
    println!(
        "wrote {}/replications.csv and {}/summary.csv",
        out.display(),
        out.display()
    );
    for f in figures {
        println!("wrote {}", f.display());
    }
    Ok(())
}
