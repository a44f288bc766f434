//! stabilizer-estimator: one process of the live loop (see `stabilizer estimator --help`).

use clap::Parser;

#[path = "roles_main.rs"]
#[allow(dead_code)]
mod roles_main;

#[derive(Parser)]
#[command(
    name = "stabilizer-estimator",
    version,
    about = "Estimator: schedules exploration gains, fits theta online, publishes L(theta_hat)"
)]
struct Args {
    #[command(flatten)]
    args: stabilizer::cli::EstimatorArgs,
}

fn main() {
    std::process::exit(roles_main::estimator_main(Args::parse().args));
}
