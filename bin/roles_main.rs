//! The three role processes' entry points, shared by the thin binaries
//! (`stabilizer-plant`, ...) and the `stabilizer plant|controller|estimator`
//! subcommands (included with `#[path]`; not a binary of its own).

use std::time::Duration;

use anyhow::Context;

use stabilizer::cli::{ControllerArgs, EstimatorArgs, PlantArgs};
use stabilizer::roles::controller::{ControllerOptions, run_controller};
use stabilizer::roles::estimator::{EstimatorOptions, run_estimator};
use stabilizer::roles::plant::{PlantOptions, run_plant};

/// A loop process's setup before its loop: what idle CPUs do
/// (`cpu_idle`) and, with `rt`, mlockall and SCHED_FIFO at `priority`
/// (none for a process that busy-polls). Both are logged; the real-time
/// setup goes into the report.
fn realtime(
    role: &str,
    cfg: &stabilizer::config::LoopConfig,
    priority: i32,
) -> Option<stabilizer::clock::RtSetup> {
    let idle = stabilizer::clock::cpu_idle_setup(cfg.cpu_idle);
    eprintln!("[{role}] cpu idle: {}", idle.render());
    let busy_polls = cfg.wait == stabilizer::config::WaitStrategy::Spin;
    let rt = cfg
        .rt
        .then(|| stabilizer::clock::realtime_setup(priority, busy_polls))?;
    eprintln!(
        "[{role}] --rt: applied {:?}, refused {:?}",
        rt.applied, rt.refused
    );
    Some(rt)
}

/// Runs the plant process with these arguments (exit code: 0 ok, 1 error, 2 diverged, 3 fit failed, 4 plant lost).
pub fn plant_main(args: PlantArgs) -> i32 {
    match (|| -> anyhow::Result<i32> {
        let cfg = args
            .common
            .resolve()
            .context("reading the loop configuration")?;
        stabilizer::transport::set_domain(cfg.domain.as_deref())?;
        if let Some(cpu) = args.cpu {
            stabilizer::clock::pin_to_cpu(cpu).map_err(anyhow::Error::msg)?;
        }
        let system = cfg.system().context("loading the plant's system")?;
        // Real-time setup before the loop; the plant ticks at priority 80.
        let rt = realtime("plant", &cfg, 80);
        let opts = PlantOptions {
            loop_name: cfg.loop_name.clone(),
            period_ns: cfg.period_ns(),
            wait: cfg.wait,
            miss_policy: cfg.miss_policy,
            overrun: cfg.overrun,
            max_steps: args.max_steps,
            min_subscribers: args.min_subscribers,
            connect_timeout: Duration::from_secs_f64(cfg.connect_timeout_s),
            seed: cfg.seed,
            safety_bound: cfg.safety_bound,
            record: args.record,
            report: args.report,
            wake_margin_ns: args.wake_margin_us * 1000,
            spin_budget_ns: args.spin_budget_us * 1000,
            input_limits: cfg.limits.input.clone(),
            rt,
        };
        let report = run_plant(&system, &opts)?;
        eprintln!(
            "[plant] {}: {} steps, {} deadline misses, latency {}",
            report.outcome,
            report.steps,
            report.deadline_misses,
            report.latency_ns.render()
        );
        Ok(report.outcome.exit_code())
    })() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("[plant] error: {e:#}");
            1
        }
    }
}

/// Runs the controller process with these arguments (exit code: 0 ok, 1 error, 2 diverged, 3 fit failed, 4 plant lost).
pub fn controller_main(args: ControllerArgs) -> i32 {
    match (|| -> anyhow::Result<i32> {
        let cfg = args
            .common
            .resolve()
            .context("reading the loop configuration")?;
        stabilizer::transport::set_domain(cfg.domain.as_deref())?;
        if let Some(cpu) = args.cpu {
            stabilizer::clock::pin_to_cpu(cpu).map_err(anyhow::Error::msg)?;
        }
        // The controller answers at priority 79, below the plant's clock.
        let rt = realtime("controller", &cfg, 79);
        let opts = ControllerOptions {
            loop_name: cfg.loop_name.clone(),
            wait: cfg.wait,
            report: args.report,
            connect_timeout: Duration::from_secs_f64(cfg.connect_timeout_s),
            wake_margin_ns: args.wake_margin_us * 1000,
            late_budget_ns: args.late_budget_us * 1000,
            silence: Duration::from_secs_f64(cfg.silence_ms / 1e3),
            plant_timeout: Duration::from_secs_f64(cfg.plant_timeout_s),
            safety_bound: cfg.safety_bound,
            input_bound: cfg.input_bound,
            input_limits: cfg.limits.input.clone(),
            inject_delay: (cfg.faults.controller_delay_us > 0).then_some((
                cfg.faults.controller_delay_us * 1000,
                cfg.faults.controller_delay_every,
            )),
            drop_every: cfg.faults.controller_drop_every,
            rt,
        };
        let report = run_controller(&opts)?;
        eprintln!(
            "[controller] {}: {} steps, {} gain switches, compute {}",
            report.outcome,
            report.steps,
            report.switches.len(),
            report.compute_ns.render()
        );
        Ok(report.outcome.exit_code())
    })() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("[controller] error: {e:#}");
            1
        }
    }
}

/// Runs the estimator process with these arguments (exit code: 0 ok, 1 error, 2 diverged, 3 fit failed, 4 plant lost).
pub fn estimator_main(args: EstimatorArgs) -> i32 {
    match (|| -> anyhow::Result<i32> {
        let cfg = args
            .common
            .resolve()
            .context("reading the loop configuration")?;
        stabilizer::transport::set_domain(cfg.domain.as_deref())?;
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
            strategy: cfg.estimator.strategy(),
            seed: cfg.seed,
            settle_steps: cfg.settle_steps,
            lead_steps: cfg.estimator.lead_steps,
            switch_delay_steps: cfg.estimator.switch_delay_steps,
            // Unset for an external plant: learned from its own states.
            noise_floor: cfg.estimator.noise_std,
            limits: cfg.limits.clone(),
            cost: (system.q.clone(), system.r.clone()),
            explicit_cost: cfg.has_explicit_system(),
            silence: Duration::from_secs_f64(cfg.silence_ms / 1e3),
            plant_timeout: Duration::from_secs_f64(cfg.plant_timeout_s),
            safety_bound: cfg.safety_bound,
            state_file: Some(match args.state_file.clone() {
                Some(f) => f,
                None => stabilizer::files::private_dir()
                    .context("preparing the private directory for the checkpoint")?
                    .join(format!("{}.estimator-state.json", cfg.loop_name)),
            }),
            checkpoint_every: Duration::from_millis(100),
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
            report
                .estimated_rho
                .map(|r| format!("{r:.3}"))
                .unwrap_or_else(|| "-".into())
        );
        Ok(report.outcome.exit_code())
    })() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("[estimator] error: {e:#}");
            1
        }
    }
}
