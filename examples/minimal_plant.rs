//! The smallest external plant in Rust, on `stabilizer::plant_api`: one
//! unstable state, `x(t+1) = 1.1 x(t) + u(t)`. Start
//! `stabilizer run --plant external --loop lab`, then
//! `cargo run --release --example minimal_plant -- lab`.

use stabilizer::plant_api::{PlantConfig, run_plant};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let loop_name = std::env::args().nth(1).unwrap_or_else(|| "lab".into());
    let cfg = PlantConfig::new(&loop_name, 400.0);
    let run = run_plant(1, 1, vec![0.1], |x, u| vec![1.1 * x[0] + u[0]], &cfg)?;
    println!(
        "{:?} after {} steps, {:?}",
        run.outcome, run.steps, run.counts
    );
    Ok(())
}
