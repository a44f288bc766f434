//! External plants: the Python plant (examples/external_plant.py, on the
//! python/ package) and a deliberately misbehaving Rust plant
//! (examples/external_plant.rs) against the real controller and estimator,
//! started by `stabilizer run --plant external`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

fn unique(tag: &str) -> String {
    format!("x{}-{tag}", std::process::id())
}

fn example_plant() -> PathBuf {
    let p = Path::new(env!("CARGO_BIN_EXE_stabilizer"))
        .parent()
        .unwrap()
        .join("examples")
        .join("external_plant");
    assert!(
        p.is_file(),
        "{} is built by `cargo test` (examples)",
        p.display()
    );
    p
}

/// `stabilizer run --plant external` in the background.
fn start_service(name: &str, extra: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_stabilizer"))
        .args([
            "run",
            "--exploration",
            "paper",
            "--plant",
            "external",
            "--json",
            "--loop",
            name,
            "--connect-timeout",
            "30",
            // Event waits: robust on a loaded 2-vCPU machine, where a
            // sleeping (adaptive) controller can oversleep a tick by
            // milliseconds.
            "--wait",
            "event",
        ])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("stabilizer run starts")
}

fn finish_service(child: Child) -> (Value, String) {
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let v: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("stdout is one JSON object ({e}); stderr:\n{stderr}"));
    (v, stderr)
}

fn run_plant(cmd: &mut Command, timeout: Duration) {
    let mut child = cmd.stderr(Stdio::null()).spawn().expect("plant starts");
    let end = Instant::now() + timeout;
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            assert!(s.success(), "plant exit status {s}");
            return;
        }
        if Instant::now() > end {
            let _ = child.kill();
            panic!("plant did not finish within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn python() -> PathBuf {
    if let Ok(p) = std::env::var("STABILIZER_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(
        venv.is_file(),
        "the Python plant test needs the iceoryx2 package: run `bash scripts/test.sh` (it creates .venv), or set STABILIZER_PYTHON"
    );
    venv
}

#[test]
fn the_rust_service_stabilizes_the_python_plant() {
    let name = unique("py");
    let service = start_service(
        &name,
        &[
            "--episodes",
            "5",
            "--horizon",
            "400",
            "--settle-steps",
            "4000",
            "--seed",
            "1",
        ],
    );
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("pyplant.json");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/external_plant.py");
    run_plant(
        Command::new(python())
            .arg(&script)
            .args(["--loop", &name, "--rate-hz", "400", "--report"])
            .arg(&report),
        Duration::from_secs(90),
    );
    let (v, stderr) = finish_service(service);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_eq!(v["stabilized"], true, "{stderr}");
    assert_eq!(v["estimator"]["p"], 4);
    assert_eq!(v["estimator"]["r"], 2);
    assert_eq!(v["estimator"]["cost"], "identity");
    assert!(
        v["true_rho"].is_null(),
        "the truth of an external plant is unknown"
    );
    assert!(v["estimated_rho"].as_f64().unwrap() < 1.0);
    let py: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(py["finished"], true);
    // After the switch the state norm falls back to the noise level
    // (noise 0.01 per state: a stationary norm of a few hundredths).
    let fin = py["final_norm"].as_f64().unwrap();
    let peak = py["peak_norm"].as_f64().unwrap();
    assert!(
        fin < 0.5,
        "final norm {fin}; plant {py}; service: {}",
        v["estimator"]
    );
    assert!(
        peak > 1e3 * fin,
        "exploration grew the state ({peak}) and the learned gain brought it down"
    );
    let settled = v["settled_rms_norm"].as_f64().unwrap();
    assert!(settled < 0.5, "settled RMS {settled}");
    // The package speaks protocol 3: every step's latency reaches the
    // report through telemetry (the version 1 case: the Rust plant's
    // `--protocol 1` test below).
    assert_eq!(v["estimator"]["plant_timing"]["protocol_version"], 3);
    assert_eq!(v["latency_source"], "telemetry", "{stderr}");
    assert_eq!(v["estimator"]["plant_timing"]["telemetry_lost"], 0);
    assert_eq!(v["latency_ns"]["count"], v["steps"]);
}

/// Runs the service against the Rust example plant with `plant_args`.
fn misbehaving(tag: &str, plant_args: &[&str]) -> (Value, String) {
    let name = unique(tag);
    let service = start_service(&name, &["--settle-steps", "1500", "--seed", "3"]);
    let mut cmd = Command::new(example_plant());
    // 500 Hz: a 1.8 ms deadline leaves room for a late wake-up on a loaded
    // 2-vCPU machine, so the settled norm reflects the gain, not misses.
    cmd.args(["--loop", &name, "--rate-hz", "500"])
        .args(plant_args);
    run_plant(&mut cmd, Duration::from_secs(60));
    finish_service(service)
}

/// Finished, and stabilized by the service's verdict: a stable estimated
/// closed loop whose state came down to the noise level it predicts (the
/// median norm of the last quarter, which a stall of the loop inside it
/// does not move; the RMS of the last tenth, `settled_rms_norm`, it does).
fn assert_stabilized(v: &Value, stderr: &str) {
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_eq!(v["stabilized"], true, "{stderr}");
    assert_eq!(v["settle"]["verdict"], "settled", "{stderr}");
}

/// The controller answers the newest state only, but it checks every
/// state it drains (`ControllerCore::on_superseded`): the one bad state is
/// refused and counted even when the next state overtook it before the
/// controller woke (under load, or catch-up ticks published back to back).
fn assert_controller_refused_once(v: &Value, stderr: &str) {
    let refused = count(v, "controller", "invalid_state");
    let skipped = v["controller"]["skipped_states"].as_u64().unwrap_or(0);
    assert_eq!(
        refused, 1,
        "controller refused {refused}, skipped {skipped}; {stderr}"
    );
}

fn count(v: &Value, role: &str, kind: &str) -> u64 {
    v[role]["rejections"][kind].as_u64().unwrap_or(0)
}

/// A plant that stops 89 steps after the switch, its state still far
/// above the noise level (the paper's schedule leaves it near 1e70), has
/// not settled: the run is finished but not reported stabilized.
#[test]
fn a_plant_that_stops_before_it_settles_is_not_reported_stabilized() {
    // 500 Hz: exploration 20..220, the switch a step later; the plant
    // stops after 330 steps, about 110 steps of decay from ~1e70.
    let (v, stderr) = misbehaving("short", &["--max-steps", "330"]);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert!(v["estimated_rho"].as_f64().unwrap() < 1.0, "{stderr}");
    assert_eq!(v["stabilized"], false, "{stderr}");
    let settle = &v["settle"];
    assert_eq!(settle["verdict"], "not_yet_settled", "{settle}");
    assert!(
        settle["window_rms_norm"].as_f64().unwrap()
            > 1e6 * settle["predicted_rms_norm"].as_f64().unwrap(),
        "{settle}"
    );
    assert!(stderr.contains("not yet settled"), "{stderr}");
}

#[test]
fn the_rust_example_plant_is_stabilized() {
    let (v, stderr) = misbehaving("ok", &[]);
    assert_stabilized(&v, &stderr);
    assert_eq!(v["estimator"]["p"], 3);
    assert_eq!(v["estimator"]["r"], 2);
}

/// Every step the external plant published, with the latency it measured,
/// reaches the service's report through the telemetry service (protocol
/// 2), late inputs of a deliberately slow controller included.
#[test]
fn an_external_plants_latency_and_misses_reach_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("slow.toml");
    // Every 50th input 3 ms late at 500 Hz (a 1.98 ms deadline).
    std::fs::write(
        &cfg,
        "[faults]\ncontroller_delay_us = 3000\ncontroller_delay_every = 50\n",
    )
    .unwrap();
    let name = unique("lat");
    let service = start_service(
        &name,
        &[
            "--settle-steps",
            "1500",
            "--seed",
            "3",
            "--config",
            cfg.to_str().unwrap(),
        ],
    );
    let mut cmd = Command::new(example_plant());
    cmd.args(["--loop", &name, "--rate-hz", "500"]);
    run_plant(&mut cmd, Duration::from_secs(60));
    let (v, stderr) = finish_service(service);
    assert_stabilized(&v, &stderr);
    assert_eq!(v["latency_source"], "telemetry", "{stderr}");
    let t = &v["estimator"]["plant_timing"];
    assert_eq!(t["protocol_version"], 3);
    assert_eq!(t["telemetry_lost"], 0, "{t}");
    let c = &v["step_latency"];
    let (on_time, late, censored) = (
        c["on_time"].as_u64().unwrap(),
        c["late"].as_u64().unwrap(),
        c["censored"].as_u64().unwrap(),
    );
    let count = v["latency_ns"]["count"].as_u64().unwrap();
    assert_eq!(count, on_time + late + censored);
    // One value per state the plant published and the service saw.
    assert_eq!(count, v["steps"].as_u64().unwrap(), "{c}");
    assert_eq!(v["deadline_misses"].as_u64().unwrap(), late + censored);
    assert!(late >= count / 50 / 2, "{late} late of {count}: {c}");
    // The slow steps (2 % of all) are in the histogram at their true
    // latency, past 3 ms. (Not the late steps' median: a stall of the
    // machine makes the plant publish owed ticks back to back, whose
    // inputs are late against an almost spent deadline but only tens of
    // microseconds after their state.)
    assert!(c["all"]["p99"].as_u64().unwrap() >= 2_900_000, "{c}");
    assert!(
        c["late_latency"]["max"].as_u64().unwrap() >= 2_900_000,
        "{c}"
    );
    // The plant's MISSED_INPUT flags agree: each missed step flags the next state.
    // (a tick skipped after a stall flags the next state too).
    let flags = t["missed_input_flags"].as_u64().unwrap();
    let skipped = v["skipped_ticks"].as_u64().unwrap();
    assert!(
        flags + 1 >= late + censored && flags <= late + censored + skipped + 1,
        "{flags} flags, {late} late + {censored} censored, {skipped} skipped"
    );
}

/// A protocol version 1 plant is still accepted (and answered in version 1).
#[test]
fn a_protocol_1_plant_is_stabilized_without_telemetry() {
    let (v, stderr) = misbehaving("v1", &["--protocol", "1"]);
    assert_stabilized(&v, &stderr);
    assert_eq!(v["estimator"]["plant_timing"]["protocol_version"], 1);
    assert_eq!(v["latency_source"], "none");
    assert_eq!(v["latency_ns"]["count"], 0);
}

#[test]
fn non_finite_states_are_refused_and_counted() {
    let (v, stderr) = misbehaving("nan", &["--misbehave", "nan", "--at", "100"]);
    assert_stabilized(&v, &stderr);
    assert_controller_refused_once(&v, &stderr);
    assert_eq!(count(&v, "estimator", "invalid_state"), 1);
    assert!(stderr.contains("x[1] is NaN"), "{stderr}");
}

#[test]
fn a_dimension_change_mid_run_is_refused() {
    let (v, stderr) = misbehaving("dims", &["--misbehave", "dims", "--at", "100"]);
    assert_stabilized(&v, &stderr);
    assert_controller_refused_once(&v, &stderr);
    assert!(stderr.contains("dimensions changed"), "{stderr}");
}

#[test]
fn an_unknown_protocol_version_is_refused() {
    let (v, stderr) = misbehaving("ver", &["--misbehave", "version", "--at", "100"]);
    assert_stabilized(&v, &stderr);
    assert_eq!(count(&v, "estimator", "invalid_state"), 1);
    assert!(
        stderr.contains("protocol version 99 is not supported"),
        "{stderr}"
    );
}

#[test]
fn repeated_and_backward_steps_are_ignored() {
    let (v, stderr) = misbehaving("rep", &["--misbehave", "repeat", "--at", "100"]);
    assert_stabilized(&v, &stderr);
    assert!(
        v["estimator"]["out_of_order"].as_u64().unwrap() >= 1,
        "{stderr}"
    );
    let (v, stderr) = misbehaving("back", &["--misbehave", "backwards", "--at", "100"]);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert!(
        v["estimator"]["out_of_order"].as_u64().unwrap() >= 1,
        "{stderr}"
    );
    assert!(
        count(&v, "controller", "step_not_increasing") >= 1,
        "{stderr}"
    );
}

#[test]
fn skipped_steps_are_counted_as_lost_and_never_fitted_across() {
    let (v, stderr) = misbehaving("skip", &["--misbehave", "skip", "--at", "100"]);
    assert_stabilized(&v, &stderr);
    // The 10 steps the plant never published, plus any tick it skipped
    // after being descheduled (its overrun policy; reported by telemetry).
    let skipped = v["skipped_ticks"].as_u64().unwrap();
    assert_eq!(
        v["estimator"]["lost_samples"].as_u64().unwrap(),
        10 + skipped,
        "{stderr}"
    );
    assert!(
        stderr.contains("never arrived (gap not fitted)"),
        "{stderr}"
    );
}

#[test]
fn a_silent_plant_is_detected_and_the_run_continues_when_it_returns() {
    let (v, stderr) = misbehaving(
        "silent",
        &["--misbehave", "silent", "--at", "100", "--silent-ms", "800"],
    );
    assert_stabilized(&v, &stderr);
    assert_eq!(v["controller"]["plant_silences"], 1, "{stderr}");
    assert_eq!(v["estimator"]["plant_silences"], 1, "{stderr}");
    assert!(stderr.contains("the plant is silent"), "{stderr}");
}

#[test]
fn a_diverging_plant_stops_the_run_cleanly() {
    let (v, stderr) = misbehaving("div", &["--misbehave", "diverge", "--at", "50"]);
    assert_eq!(v["outcome"], "diverged", "{stderr}");
    assert!(stderr.contains("exceeds the safety bound"), "{stderr}");
    let text = v.to_string();
    assert!(
        !text.contains("NaN") && !text.contains("inf"),
        "no NaN in the report"
    );
}

#[test]
fn a_plant_restarted_after_the_switch_gets_the_learned_gain_only() {
    let name = unique("late");
    // The learned gain gets 20 steps (40 ms at 500 Hz) between the last
    // exploration sample and its step, so a loaded machine cannot make the
    // fit miss the switch; this test is about which gains, not sub-step timing.
    let service = start_service(
        &name,
        &[
            "--settle-steps",
            "1500",
            "--seed",
            "3",
            "--switch-delay-steps",
            "20",
        ],
    );
    // Dies after the learned gain was applied (exploration: steps 20..220).
    run_plant(
        Command::new(example_plant()).args([
            "--loop",
            &name,
            "--rate-hz",
            "500",
            "--misbehave",
            "exit",
            "--at",
            "400",
        ]),
        Duration::from_secs(30),
    );
    std::thread::sleep(Duration::from_millis(500));
    run_plant(
        Command::new(example_plant()).args(["--loop", &name, "--rate-hz", "500", "--seed", "5"]),
        Duration::from_secs(60),
    );
    let (v, stderr) = finish_service(service);
    assert_stabilized(&v, &stderr);
    assert_eq!(v["estimator"]["plant_restarts"], 1, "{stderr}");
    // Every switch the controller made: the exploration gains once, in the
    // first session, then the learned gain in each session; no exploration
    // gain is ever applied again after the learned one.
    let switches = v["controller"]["switches"].as_array().unwrap();
    let kinds: Vec<&str> = switches
        .iter()
        .map(|s| s["kind"].as_str().unwrap())
        .collect();
    let first_learned = kinds.iter().position(|k| *k == "learned").unwrap();
    assert!(
        kinds[first_learned..].iter().all(|k| *k == "learned"),
        "switches {kinds:?}; {stderr}"
    );
    assert_eq!(
        kinds.iter().filter(|k| **k == "learned").count(),
        2,
        "{kinds:?}"
    );
    assert!(
        switches.iter().all(|s| s["on_schedule"] == true),
        "{switches:?}"
    );
    assert_eq!(v["switches_on_schedule"], true);
}

#[test]
fn a_crashed_plant_that_is_started_again_continues_the_run() {
    let name = unique("crash");
    let service = start_service(&name, &["--settle-steps", "1500", "--seed", "3"]);
    // Dies without a word in the middle of the exploration (steps 20..220).
    run_plant(
        Command::new(example_plant()).args(["--loop", &name, "--misbehave", "exit", "--at", "120"]),
        Duration::from_secs(30),
    );
    std::thread::sleep(Duration::from_millis(500));
    run_plant(
        Command::new(example_plant()).args(["--loop", &name, "--seed", "5"]),
        Duration::from_secs(60),
    );
    let (v, stderr) = finish_service(service);
    assert_stabilized(&v, &stderr);
    assert_eq!(v["estimator"]["plant_restarts"], 1, "{stderr}");
    assert_eq!(v["controller"]["plant_restarts"], 1, "{stderr}");
    assert!(stderr.contains("resuming the schedule"), "{stderr}");
}
