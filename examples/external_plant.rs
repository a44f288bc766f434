//! A minimal external plant in Rust: it depends only on iceoryx2 and the
//! published protocol types (`stabilizer::protocol`), not on the rest of the
//! service. It simulates its own 3-state, 2-input unstable system at its own
//! rate, and can misbehave on purpose (for the robustness tests):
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
//! It speaks protocol version 2: after each step it publishes the step's
//! latency on the telemetry service (late inputs matched to their step,
//! never-answered steps censored at the deadline, by
//! `stabilizer::latency::StepLatencies`). `--protocol 1` makes it an old
//! plant that sends no telemetry.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use stabilizer::latency::{Resolved, StepLatencies};
use stabilizer::protocol::{
    Header, INPUT_FLAG_FINAL, InputMsg, PROTOCOL_VERSION, STATE_FLAG_MISSED_INPUT, STATE_FLAG_STOP,
    ServiceNames, StateMsg, TelemetryMsg,
};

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
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--loop" => a.loop_name = value()?,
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
                    "usage: external_plant [--loop NAME] [--rate-hz HZ] [--noise STD] [--seed N] [--misbehave MODE --at STEP] [--silent-ms MS] [--max-steps N] [--protocol 1|2]"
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

fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer; CLOCK_MONOTONIC exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn main() {
    if let Err(e) = run() {
        eprintln!("[external_plant] error: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let args = parse_args()?;
    set_log_level(LogLevel::Error);
    let names = ServiceNames::new(&args.loop_name)?;
    let node = NodeBuilder::new()
        .name(&NodeName::new(&format!(
            "stabilizer-{}-rustplant",
            args.loop_name
        ))?)
        .create::<ipc::Service>()?;
    let _ = node.wait(Duration::ZERO); // install the SIGINT/SIGTERM handler now
    stabilizer::clock::set_timer_slack_ns(1); // precise wake-ups
    // The same service settings as docs/PROTOCOL.md, or opening fails.
    let state_svc = node
        .service_builder(&ServiceName::new(&names.state)?)
        .publish_subscribe::<StateMsg>()
        .max_publishers(1)
        .max_subscribers(8)
        .max_nodes(16)
        .subscriber_max_buffer_size(8192)
        .history_size(0)
        .open_or_create()?;
    let input_svc = node
        .service_builder(&ServiceName::new(&names.input)?)
        .publish_subscribe::<InputMsg>()
        .max_publishers(1)
        .max_subscribers(8)
        .max_nodes(16)
        .subscriber_max_buffer_size(64)
        .history_size(0)
        .open_or_create()?;
    let telemetry_svc = node
        .service_builder(&ServiceName::new(&names.telemetry)?)
        .publish_subscribe::<TelemetryMsg>()
        .max_publishers(1)
        .max_subscribers(8)
        .max_nodes(16)
        .subscriber_max_buffer_size(4096)
        .history_size(0)
        .open_or_create()?;
    let state_evt = node
        .service_builder(&ServiceName::new(&names.state_event)?)
        .event()
        .open_or_create()?;
    let input_evt = node
        .service_builder(&ServiceName::new(&names.input_event)?)
        .event()
        .open_or_create()?;
    let publisher = state_svc.publisher_builder().create()?;
    let telemetry = if args.protocol >= 2 {
        Some(telemetry_svc.publisher_builder().create()?)
    } else {
        None
    };
    let mut steps = StepLatencies::new();
    let mut resolved: Vec<Resolved> = Vec::new();
    // Publishes the steps resolved since the last call (protocol 2 only).
    let send_telemetry = |steps: &StepLatencies,
                          resolved: &mut Vec<Resolved>,
                          session: u64|
     -> Result<(), Box<dyn std::error::Error>> {
        let Some(tp) = &telemetry else {
            resolved.clear();
            return Ok(());
        };
        let total = steps.counts().total();
        let n = resolved.len() as u64;
        for (i, res) in resolved.drain(..).enumerate() {
            let msg = TelemetryMsg::new(
                Header::new(P, R, res.step, monotonic_ns(), 0),
                session,
                res.latency_ns,
                res.status.code(),
                total - n + 1 + i as u64,
                0,
            );
            tp.loan_uninit()?.write_payload(msg).send()?;
        }
        Ok(())
    };
    let subscriber = input_svc.subscriber_builder().create()?;
    let notifier = state_evt.notifier_builder().create()?;
    let listener = input_evt.listener_builder().create()?;

    eprintln!(
        "[external_plant] loop `{}`: waiting for a controller and an estimator",
        args.loop_name
    );
    let give_up = Instant::now() + Duration::from_secs(60);
    while input_svc.dynamic_config().number_of_publishers() < 1
        || state_svc.dynamic_config().number_of_subscribers() < 2
    {
        if Instant::now() > give_up {
            return Err("no controller/estimator connected within 60 s".into());
        }
        if node.wait(Duration::from_millis(5)).is_err() {
            return Ok(());
        }
    }
    let session = (monotonic_ns() ^ (u64::from(std::process::id()) << 40)) | 1;
    let mut noise = Noise(args.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    let period = (1e9 / args.rate_hz) as u64;
    let mut x = [0.0_f64; P];
    let mut u = [0.0_f64; R];
    let mut applied = 0_u64;
    let mut missed = false;
    let mut step = 0_u64;
    let mut t0 = monotonic_ns() + 5_000_000;
    let mode = args.misbehave.as_deref().unwrap_or("");
    let mut tick_index = 0_u64;
    let mut controller_gone_since: Option<Instant> = None;
    loop {
        let tick = t0 + tick_index * period;
        while monotonic_ns() < tick {
            let left = tick.saturating_sub(monotonic_ns());
            if left > 200_000 && node.wait(Duration::from_nanos(left - 150_000)).is_err() {
                return Ok(()); // Ctrl-C: go silent
            }
        }
        tick_index += 1;
        let at = step == args.at;
        if at && mode == "exit" {
            eprintln!("[external_plant] exiting at step {step} without a word (as a crash would)");
            std::process::exit(0);
        }
        if at && mode == "silent" {
            eprintln!(
                "[external_plant] silent for {} ms at step {step}",
                args.silent_ms
            );
            std::thread::sleep(Duration::from_millis(args.silent_ms));
            t0 = monotonic_ns();
            tick_index = 1;
        }
        if at && mode == "skip" {
            step += 10;
        }
        let pub_ts = monotonic_ns();
        let mut header = Header::with_version(
            args.protocol,
            P,
            R,
            step,
            pub_ts,
            if missed { STATE_FLAG_MISSED_INPUT } else { 0 },
        );
        let mut xs = x;
        if at && mode == "nan" {
            xs[1] = f64::NAN;
        }
        if at && mode == "dims" {
            header.p = 2;
        }
        if at && mode == "version" {
            header.version = 99;
        }
        if at && mode == "backwards" {
            header.step = step.saturating_sub(5);
        }
        let msg = StateMsg::new(header, period, applied, session, &xs);
        publisher.loan_uninit()?.write_payload(msg).send()?;
        if at && mode == "repeat" {
            publisher.loan_uninit()?.write_payload(msg).send()?;
        }
        notifier.notify()?;
        // Wait for u(step) until the deadline: spin 50 us (a spinning
        // controller answers within microseconds), then block on the input
        // event (an event-waiting controller notifies it), waking at least
        // every millisecond to poll in case nobody notifies.
        let deadline = tick + period - (period / 10).min(20_000);
        let spin_until = monotonic_ns() + 50_000;
        let mut got: Option<InputMsg> = None;
        let mut late_arrival = None;
        let mut final_seen = false;
        loop {
            while let Some(s) = subscriber.receive()? {
                let m: InputMsg = *s;
                let recv = monotonic_ns();
                if m.validate(Some((P, R))).is_err() {
                    continue;
                }
                if m.header.step <= step && m.header.flags & INPUT_FLAG_FINAL != 0 {
                    final_seen = true; // the run is over, however late the news
                }
                if m.header.step == step && recv <= deadline {
                    got = Some(m);
                    steps.on_time(step, recv - pub_ts, &mut resolved);
                } else if m.header.step == step {
                    // Seen only after the deadline: a miss with its true latency.
                    late_arrival = Some(recv);
                } else if m.header.step < step {
                    // A late input for a step that missed its deadline.
                    steps.late_input(m.header.step, recv, &mut resolved);
                }
            }
            let now = monotonic_ns();
            if got.is_some() || late_arrival.is_some() || now >= deadline {
                break;
            }
            if now < spin_until {
                std::hint::spin_loop();
            } else {
                // Until 100 us before the deadline (then spin), waking at
                // least every millisecond to poll in case nobody notifies.
                // iceoryx2's timed_wait oversleeps short timeouts by
                // milliseconds; this helper waits precisely (ppoll).
                let until = (deadline - 100_000.min(deadline - now)).min(now + 1_000_000);
                stabilizer::transport::wait_listener_until(&listener, until)?;
                if node.wait(Duration::ZERO).is_err() {
                    return Ok(()); // Ctrl-C: go silent
                }
            }
        }
        let mut final_input = final_seen;
        if got.is_none() && input_svc.dynamic_config().number_of_publishers() == 0 {
            if controller_gone_since
                .get_or_insert_with(Instant::now)
                .elapsed()
                > Duration::from_secs(2)
            {
                eprintln!("[external_plant] the controller is gone: stopping");
                return Ok(());
            }
        } else {
            controller_gone_since = None;
        }
        match got {
            Some(m) => {
                u.copy_from_slice(&m.u[..R]);
                applied = m.gain_id;
                missed = false;
                final_input |= m.header.flags & INPUT_FLAG_FINAL != 0;
            }
            None => {
                applied = 0;
                missed = true;
                steps.missed(step, pub_ts, deadline, &mut resolved);
                if let Some(arrival) = late_arrival {
                    steps.late_input(step, arrival, &mut resolved);
                }
            }
        }
        send_telemetry(&steps, &mut resolved, session)?;
        let mut next = [0.0; P];
        for i in 0..P {
            next[i] = (0..P).map(|j| A[i][j] * x[j]).sum::<f64>()
                + (0..R).map(|j| B[i][j] * u[j]).sum::<f64>()
                + args.noise * noise.gauss();
        }
        if mode == "diverge" && step >= args.at {
            next.iter_mut().for_each(|v| *v *= 10.0 + 1.0);
        }
        x = next;
        step += 1;
        if final_input || step >= args.max_steps {
            steps.finish(&mut resolved);
            send_telemetry(&steps, &mut resolved, session)?;
            let stop = StateMsg::new(
                Header::with_version(args.protocol, P, R, step, monotonic_ns(), STATE_FLAG_STOP),
                period,
                applied,
                session,
                &x,
            );
            publisher.loan_uninit()?.write_payload(stop).send()?;
            notifier.notify()?;
            eprintln!(
                "[external_plant] finished after {step} steps, |x| = {:.3e}",
                x.iter().map(|v| v * v).sum::<f64>().sqrt()
            );
            return Ok(());
        }
    }
}
