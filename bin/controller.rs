//! stabilizer-controller: one process of the live loop (see `stabilizer controller --help`).

use clap::Parser;

#[path = "roles_main.rs"]
#[allow(dead_code)]
mod roles_main;

#[derive(Parser)]
#[command(
    name = "stabilizer-controller",
    version,
    about = "Controller: applies the scheduled gain u = L x to every state, at once"
)]
struct Args {
    #[command(flatten)]
    args: stabilizer::cli::ControllerArgs,
}

fn main() {
    std::process::exit(roles_main::controller_main(Args::parse().args));
}
