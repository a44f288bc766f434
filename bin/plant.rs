//! stabilizer-plant: one process of the live loop (see `stabilizer plant --help`).

use clap::Parser;

#[path = "roles_main.rs"]
#[allow(dead_code)]
mod roles_main;

#[derive(Parser)]
#[command(
    name = "stabilizer-plant",
    version,
    about = "Simulated plant: publishes x(t), waits for u(t), steps at a fixed rate"
)]
struct Args {
    #[command(flatten)]
    args: stabilizer::cli::PlantArgs,
}

fn main() {
    std::process::exit(roles_main::plant_main(Args::parse().args));
}
