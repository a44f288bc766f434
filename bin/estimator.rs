//! stabilizer-estimator: runs SF or SP online for one loop.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;

use stabilizer::cli::LoopArgs;
use stabilizer::roles::estimator::{EstimatorOptions, run_estimator};

#[derive(Parser)]
#[command(name = "stabilizer-estimator", version, about = "Estimator: schedules exploration gains, fits theta online, publishes L(theta_hat)")]
struct Args {
    #[command(flatten)]
    common: LoopArgs,
    /// Write the JSON report here at the end.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Pin this process to one CPU (default: let the scheduler place it).
    #[arg(long)]
    cpu: Option<usize>,
    /// Milliseconds between polls of the state buffer.
    #[arg(long, default_value_t = 1.0)]
    poll_ms: f64,
}

fn main() {
    if let Err(e) = run() {
        eprintln!("[estimator] error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let args = Args::parse();
    let cfg = args.common.resolve().context("reading the loop configuration")?;
    if let Some(cpu) = args.cpu {
        stabilizer::clock::pin_to_cpu(cpu).map_err(anyhow::Error::msg)?;
    }
    let system = cfg.system().context("loading the system (for Q and R)")?;
    let opts = EstimatorOptions {
        loop_name: cfg.loop_name.clone(),
        method: cfg.estimator.method,
        episodes: cfg.estimator.episodes,
        sigma: cfg.estimator.sigma,
        horizon: cfg.estimator.horizon,
        seed: cfg.seed,
        settle_steps: cfg.settle_steps,
        lead_steps: cfg.estimator.lead_steps,
        switch_delay_steps: cfg.estimator.switch_delay_steps,
        noise_floor: system.noise_std,
        q: system.q.clone(),
        r: system.r.clone(),
        poll: Duration::from_secs_f64(args.poll_ms.max(0.01) / 1e3),
        connect_timeout: Duration::from_secs_f64(cfg.connect_timeout_s),
        report: args.report,
    };
    let report = run_estimator(&opts)?;
    eprintln!(
        "[estimator] {}: {} samples, {} lost, estimated closed-loop rho {}",
        report.outcome,
        report.samples,
        report.lost_samples,
        report.estimated_rho.map(|r| format!("{r:.3}")).unwrap_or_else(|| "-".into())
    );
    if report.outcome == "fit_failed" {
        std::process::exit(3);
    }
    Ok(())
}
