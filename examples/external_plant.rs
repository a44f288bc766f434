//! A minimal external plant in Rust on `stabilizer::plant_api` (the model
//! and a few lines; the protocol, deadlines, telemetry and STOP are the
//! library's). It simulates its own 3-state, 2-input unstable system at its
//! own rate, and can misbehave on purpose (for the robustness tests):
//!
//! ```sh
//! cargo run --release --example external_plant -- --loop lab
//! cargo run --release --example external_plant -- --loop lab --misbehave nan --at 100
//! ```
//!
//! Misbehaviours, from step `--at` on: `nan` (one state holds NaN), `dims`
//! (one state claims p = 2), `version` (one state with protocol version 99),
//! `repeat` (a step published twice), `backwards` (a step 5 back), `skip`
//! (10 steps never published), `silent` (no state for `--silent-ms`, then on
//! as before), `diverge` (the state is multiplied by 10 every step),
//! `exit` (the process ends without a word, like a crash).
//!
//! It speaks protocol version 3 (payloads sized by the plant, the
//! telemetry of every step, by `plant_api`); `--protocol 2` makes it an
//! old 16-slot plant, `--protocol 1` one that sends no telemetry.

use std::time::Duration;

use stabilizer::plant_api::{BeforeTick, Plant, PlantConfig, PlantOutcome, run};
use stabilizer::protocol::{PROTOCOL_VERSION, StateMsg};

const P: usize = 3;
const R: usize = 2;
const A: [[f64; P]; P] = [[1.2, 0.1, 0.0], [0.0, 0.9, 0.2], [0.3, 0.0, 1.1]];
const B: [[f64; R]; P] = [[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]];

struct Args {
    loop_name: String,
    rate_hz: f64,
    noise: f64,
    seed: u64,
    misbehave: Option<String>,
    at: u64,
    silent_ms: u64,
    max_steps: u64,
    protocol: u32,
    domain: Option<String>,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        loop_name: "default".into(),
        rate_hz: 1000.0,
        noise: 0.1,
        seed: 11,
        misbehave: None,
        at: 100,
        silent_ms: 500,
        max_steps: 1_000_000,
        protocol: PROTOCOL_VERSION,
        domain: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--loop" => a.loop_name = value()?,
            "--domain" => a.domain = Some(value()?),
            "--rate-hz" => a.rate_hz = value()?.parse().map_err(|e| format!("--rate-hz: {e}"))?,
            "--noise" => a.noise = value()?.parse().map_err(|e| format!("--noise: {e}"))?,
            "--seed" => a.seed = value()?.parse().map_err(|e| format!("--seed: {e}"))?,
            "--misbehave" => a.misbehave = Some(value()?),
            "--at" => a.at = value()?.parse().map_err(|e| format!("--at: {e}"))?,
            "--silent-ms" => {
                a.silent_ms = value()?.parse().map_err(|e| format!("--silent-ms: {e}"))?
            }
            "--max-steps" => {
                a.max_steps = value()?.parse().map_err(|e| format!("--max-steps: {e}"))?
            }
            "--protocol" => {
                a.protocol = value()?.parse().map_err(|e| format!("--protocol: {e}"))?;
                if !(1..=PROTOCOL_VERSION).contains(&a.protocol) {
                    return Err(format!("--protocol: 1 to {PROTOCOL_VERSION}"));
                }
            }
            "--help" | "-h" => {
                println!(
                    "usage: external_plant [--loop NAME] [--rate-hz HZ] [--noise STD] [--seed N] [--misbehave MODE --at STEP] [--silent-ms MS] [--max-steps N] [--protocol 1|2|3] [--domain NAME]"
                );
                std::process::exit(0);
            }
            other => return Err(format!("unknown argument {other}; see --help")),
        }
    }
    Ok(a)
}

/// xorshift64* and Box-Muller: a self-contained noise source.
struct Noise(u64);
impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn gauss(&mut self) -> f64 {
        (-2.0 * self.uniform().ln()).sqrt() * (std::f64::consts::TAU * self.uniform()).cos()
    }
}

/// The model, its noise, and the misbehaviour asked for.
struct Example {
    noise: Noise,
    std: f64,
    mode: String,
    at: u64,
    silent_ms: u64,
    step: u64,
}

impl Plant for Example {
    fn dims(&self) -> (usize, usize) {
        (P, R)
    }

    fn initial_state(&mut self) -> Vec<f64> {
        vec![0.0; P]
    }

    fn step(&mut self, x: &[f64], u: &[f64]) -> Vec<f64> {
        let mut next: Vec<f64> = (0..P)
            .map(|i| {
                (0..P).map(|j| A[i][j] * x[j]).sum::<f64>()
                    + (0..R).map(|j| B[i][j] * u[j]).sum::<f64>()
                    + self.std * self.noise.gauss()
            })
            .collect();
        if self.mode == "diverge" && self.step >= self.at {
            next.iter_mut().for_each(|v| *v *= 11.0);
        }
        next
    }

    fn before_tick(&mut self, step: u64) -> BeforeTick {
        self.step = step;
        if step != self.at {
            return BeforeTick::Publish;
        }
        match self.mode.as_str() {
            "exit" => {
                eprintln!(
                    "[external_plant] exiting at step {step} without a word (as a crash would)"
                );
                std::process::exit(0);
            }
            "silent" => {
                eprintln!(
                    "[external_plant] silent for {} ms at step {step}",
                    self.silent_ms
                );
                BeforeTick::Pause(Duration::from_millis(self.silent_ms))
            }
            "skip" => BeforeTick::SkipSteps(10),
            _ => BeforeTick::Publish,
        }
    }

    fn tamper(&mut self, msg: &mut StateMsg) -> usize {
        if self.step != self.at {
            return 1;
        }
        match self.mode.as_str() {
            "nan" => msg.x[1] = f64::NAN,
            "dims" => msg.header.p = 2,
            "version" => msg.header.version = 99,
            "backwards" => msg.header.step = msg.header.step.saturating_sub(5),
            "repeat" => return 2,
            _ => {}
        }
        1
    }
}

fn main() {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("[external_plant] error: {e}");
            std::process::exit(2);
        }
    };
    if let Err(e) = stabilizer::transport::set_domain(args.domain.as_deref()) {
        eprintln!("[external_plant] error: {e}");
        std::process::exit(2);
    }
    let mut cfg = PlantConfig::new(&args.loop_name, args.rate_hz);
    cfg.protocol = args.protocol;
    cfg.max_steps = Some(args.max_steps);
    let mut plant = Example {
        noise: Noise(args.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1),
        std: args.noise,
        mode: args.misbehave.unwrap_or_default(),
        at: args.at,
        silent_ms: args.silent_ms,
        step: 0,
    };
    eprintln!(
        "[external_plant] loop `{}`: waiting for a controller and an estimator",
        args.loop_name
    );
    match run(&mut plant, &cfg) {
        Ok(r) => {
            let norm = r.final_state.iter().map(|v| v * v).sum::<f64>().sqrt();
            eprintln!(
                "[external_plant] {:?} after {} steps ({} deadline misses), |x| = {norm:.3e}",
                r.outcome, r.steps, r.deadline_misses
            );
            if r.outcome == PlantOutcome::ControllerGone {
                eprintln!("[external_plant] the controller is gone: stopped");
            }
        }
        Err(e) => {
            eprintln!("[external_plant] error: {e}");
            std::process::exit(1);
        }
    }
}
