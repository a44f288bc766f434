//! stabilizer-controller: the real-time fast path of one loop, u = L x.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;

use stabilizer::cli::LoopArgs;
use stabilizer::roles::controller::{ControllerOptions, run_controller};

#[derive(Parser)]
#[command(name = "stabilizer-controller", version, about = "Controller: applies the scheduled gain u = L x to every state, at once")]
struct Args {
    #[command(flatten)]
    common: LoopArgs,
    /// Write the JSON report here at the end.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Pin this process to one CPU (default: let the scheduler place it).
    #[arg(long)]
    cpu: Option<usize>,
    /// Adaptive: wake this many microseconds before the next state is due.
    #[arg(long, default_value_t = 150)]
    wake_margin_us: u64,
    /// Adaptive: spin this many microseconds past the due time before an event wait.
    #[arg(long, default_value_t = 100)]
    late_budget_us: u64,
}

fn main() {
    if let Err(e) = run() {
        eprintln!("[controller] error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let args = Args::parse();
    let cfg = args.common.resolve().context("reading the loop configuration")?;
    if let Some(cpu) = args.cpu {
        stabilizer::clock::pin_to_cpu(cpu).map_err(anyhow::Error::msg)?;
    }
    let opts = ControllerOptions {
        loop_name: cfg.loop_name.clone(),
        wait: cfg.wait,
        report: args.report,
        connect_timeout: Duration::from_secs_f64(cfg.connect_timeout_s),
        wake_margin_ns: args.wake_margin_us * 1000,
        late_budget_ns: args.late_budget_us * 1000,
    };
    let report = run_controller(&opts)?;
    eprintln!(
        "[controller] {}: {} steps, {} gain switches, compute {}",
        report.outcome,
        report.steps,
        report.switches.len(),
        report.compute_ns.render()
    );
    Ok(())
}
