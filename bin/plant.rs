//! stabilizer-plant: the simulated plant of one loop, at a fixed rate.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;

use stabilizer::cli::LoopArgs;
use stabilizer::roles::plant::{PlantOptions, run_plant};

#[derive(Parser)]
#[command(name = "stabilizer-plant", version, about = "Simulated plant: publishes x(t), waits for u(t), steps at a fixed rate")]
struct Args {
    #[command(flatten)]
    common: LoopArgs,
    /// Stop after this many steps even without a final input.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Subscribers (controller + estimator) to wait for before the first tick.
    #[arg(long, default_value_t = 2)]
    min_subscribers: usize,
    /// Write every step (step, time, x, u, gain, episode, latency) to this CSV.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Write the JSON report here at the end.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Pin this process to one CPU (default: let the scheduler place it).
    #[arg(long)]
    cpu: Option<usize>,
    /// Sleep until this many microseconds before each tick, then spin.
    #[arg(long, default_value_t = 150)]
    wake_margin_us: u64,
    /// Adaptive: spin this many microseconds for u(t) before an event wait.
    #[arg(long, default_value_t = 50)]
    spin_budget_us: u64,
}

fn main() {
    if let Err(e) = run() {
        eprintln!("[plant] error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let args = Args::parse();
    let cfg = args.common.resolve().context("reading the loop configuration")?;
    if let Some(cpu) = args.cpu {
        stabilizer::clock::pin_to_cpu(cpu).map_err(anyhow::Error::msg)?;
    }
    let system = cfg.system().context("loading the plant's system")?;
    let opts = PlantOptions {
        loop_name: cfg.loop_name.clone(),
        period_ns: cfg.period_ns(),
        wait: cfg.wait,
        miss_policy: cfg.miss_policy,
        max_steps: args.max_steps,
        min_subscribers: args.min_subscribers,
        connect_timeout: Duration::from_secs_f64(cfg.connect_timeout_s),
        seed: cfg.seed,
        safety_bound: cfg.safety_bound,
        record: args.record,
        report: args.report,
        wake_margin_ns: args.wake_margin_us * 1000,
        spin_budget_ns: args.spin_budget_us * 1000,
    };
    let report = run_plant(&system, &opts)?;
    eprintln!(
        "[plant] {}: {} steps, {} deadline misses, latency {}",
        report.outcome,
        report.steps,
        report.deadline_misses,
        report.latency_ns.render()
    );
    if report.outcome == "diverged" {
        std::process::exit(2);
    }
    Ok(())
}
