//! The live loop as real processes over real iceoryx2 shared memory: the
//! launcher, the three binaries started by hand, two loops side by side,
//! and a second controller refused.

mod support;

use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Files iceoryx2 keeps on purpose (a global counter) are ignored. The
/// loop's iceoryx2 directory is this user's own (`ipc-config`).
/// The iceoryx2 files of this user's default domain (the tests' loops);
/// other domains' (a developer's own loops) are not the tests' business.
fn ipc_files() -> BTreeSet<String> {
    let root = stabilizer::transport::iceoryx2_root().expect("this user's iceoryx2 directory");
    let prefix = stabilizer::transport::domain_prefix(None, stabilizer::files::current_uid());
    let mut out = BTreeSet::new();
    for dir in [
        "/dev/shm".to_string(),
        root.display().to_string(),
        root.join("nodes").display().to_string(),
        root.join("services").display().to_string(),
    ] {
        if let Ok(rd) = std::fs::read_dir(&dir) {
            for e in rd.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                let is_dir = e.file_type().map(|t| t.is_dir()).unwrap_or(false);
                if name.starts_with(&prefix) && !name.ends_with(".global_mgmt") && !is_dir {
                    out.insert(format!("{dir}/{name}"));
                }
            }
        }
    }
    out
}

fn unique(tag: &str) -> String {
    format!("t{}-{tag}", std::process::id())
}

/// `stabilizer run --json ARGS`; event waits unless ARGS choose: the exact
/// switch steps asserted below must not depend on a sleeping process
/// waking in time on a loaded 2-vCPU machine.
fn run_json(args: &[&str]) -> (Value, String) {
    let wait: &[&str] = if args.contains(&"--wait") {
        &[]
    } else {
        &["--wait", "event"]
    };
    // The learned gain is scheduled 20 steps after the last exploration
    // sample (default 2 ms): room for the fit on a loaded machine.
    let delay: &[&str] = if args.contains(&"--switch-delay-steps") {
        &[]
    } else {
        &["--switch-delay-steps", "20"]
    };
    let out = Command::new(env!("CARGO_BIN_EXE_stabilizer"))
        .arg("run")
        .arg("--json")
        // The paper's schedule: these tests check its switch steps.
        .args(["--exploration", "paper"])
        .args(args)
        .args(wait)
        .args(delay)
        .output()
        .expect("stabilizer run starts");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let v: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("stdout is one JSON object ({e}); stderr:\n{stderr}"));
    assert!(
        out.status.success(),
        "run failed: {}\n{stderr}",
        v["outcome"]
    );
    (v, stderr)
}

/// The plant applies the learned gain at its scheduled step, later only by
/// steps whose input missed its deadline (each one a counted miss).
fn assert_applied_on_schedule(scheduled: u64, applied: u64, misses: u64, ctx: &str) {
    assert!(
        applied >= scheduled && applied - scheduled <= misses,
        "learned gain scheduled {scheduled}, applied by the plant at {applied}, {misses} misses; {ctx}"
    );
}

/// The counting rule: `latency_ns.count` = on time + late + censored, and
/// the deadline misses are the late and the censored steps.
fn assert_every_step_counted(v: &Value) {
    let c = &v["step_latency"];
    let (on_time, late, censored) = (
        c["on_time"].as_u64().unwrap(),
        c["late"].as_u64().unwrap(),
        c["censored"].as_u64().unwrap(),
    );
    assert_eq!(
        v["latency_ns"]["count"].as_u64().unwrap(),
        on_time + late + censored,
        "{c}"
    );
    assert_eq!(
        v["deadline_misses"].as_u64().unwrap(),
        late + censored,
        "{c}"
    );
    assert_eq!(c["all"]["count"], v["latency_ns"]["count"]);
    assert_eq!(c["late_latency"]["count"].as_u64().unwrap(), late);
}

fn assert_learned_run(v: &Value, stderr: &str) {
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_eq!(v["stabilized"], true, "{stderr}");
    assert!(v["true_rho"].as_f64().unwrap() < 1.0);
    assert!(v["estimated_rho"].as_f64().unwrap() < 1.0);
    // Every published state has exactly one latency value: on time, late
    // (true arrival) or censored (never answered). Skipped ticks (a stall
    // past whole ticks, `--overrun skip`) were not published.
    let steps = v["steps"].as_u64().unwrap();
    let count = v["latency_ns"]["count"].as_u64().unwrap();
    let misses = v["deadline_misses"].as_u64().unwrap();
    let skipped = v["skipped_ticks"].as_u64().unwrap();
    assert!(steps > 700, "steps {steps}");
    assert_eq!(
        count,
        steps - skipped,
        "every published state has a latency value"
    );
    assert_every_step_counted(v);
    let misses = misses + skipped;
    for k in ["p50", "p99", "p999", "max"] {
        assert!(v["latency_ns"][k].as_u64().unwrap() > 0, "{k}");
    }
    assert!(v["gain_switch_latency_ns"].as_u64().is_some());
    // Every gain switch is on schedule: no state at or after a gain's
    // scheduled step is answered with the previous gain.
    assert_eq!(v["switches_on_schedule"], true, "{stderr}");
    assert_eq!(v["learned_on_schedule"], true, "{stderr}");
    assert_applied_on_schedule(
        v["learned_scheduled_step"].as_u64().unwrap(),
        v["learned_applied_step"].as_u64().unwrap(),
        misses,
        stderr,
    );
    // The state settled after the switch.
    let settled = v["settled_rms_norm"].as_f64().unwrap();
    let explo = v["exploration_rms_norm"].as_f64().unwrap();
    assert!(
        settled < 10.0 && settled < explo,
        "settled {settled}, exploration {explo}"
    );
    // Three distinct processes, all exited 0.
    let pids: BTreeSet<u64> = ["plant", "controller", "estimator"]
        .iter()
        .map(|r| v["pids"][r].as_u64().unwrap())
        .collect();
    assert_eq!(pids.len(), 3);
    assert!(!pids.contains(&(std::process::id() as u64)));
    for r in ["plant", "controller", "estimator"] {
        assert_eq!(v["exit_codes"][r], 0, "{r} exit code; {stderr}");
    }
}

/// A deliberately slow controller (every 40th input 1.5 ms late at 1 kHz):
/// the late steps are in the distribution with their real latency, not
/// dropped, and the service's telemetry view agrees with the plant's.
#[test]
fn late_inputs_are_counted_at_their_true_latency() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("slow.toml");
    std::fs::write(
        &cfg,
        "[faults]\ncontroller_delay_us = 1500\ncontroller_delay_every = 40\n",
    )
    .unwrap();
    let name = unique("slow");
    let (v, stderr) = run_json(&[
        "--loop",
        &name,
        "--config",
        cfg.to_str().unwrap(),
        "--settle-steps",
        "400",
    ]);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_every_step_counted(&v);
    let published = v["steps"].as_u64().unwrap() - v["skipped_ticks"].as_u64().unwrap();
    assert_eq!(v["latency_ns"]["count"].as_u64().unwrap(), published);
    let late = v["step_latency"]["late"].as_u64().unwrap();
    // About one step in 40 is delayed; a delayed input arrives after the
    // deadline and is matched to its step.
    assert!(
        late >= published / 40 / 2,
        "{late} late steps of {published}; {}",
        v["step_latency"]
    );
    let late_p50 = v["step_latency"]["late_latency"]["p50"].as_u64().unwrap();
    assert!(
        late_p50 >= 1_400_000,
        "late steps carry their true latency (>= the 1.5 ms delay): p50 {late_p50}"
    );
    assert!(v["latency_ns"]["max"].as_u64().unwrap() >= 1_400_000);
    assert!(
        v["latency_ns"]["p99"].as_u64().unwrap() >= 900_000,
        "{}",
        v["latency_ns"]
    );
    // The controller's own time includes the injected delay.
    assert!(v["controller_compute_ns"]["max"].as_u64().unwrap() >= 1_400_000);
    // The estimator's view from the telemetry counts the same steps.
    let t = &v["estimator"]["plant_timing"];
    assert_eq!(t["protocol_version"], 3);
    assert_eq!(t["telemetry_lost"], 0);
    assert_eq!(t["step_latency"]["late"].as_u64().unwrap(), late, "{t}");
    assert_eq!(
        t["step_latency"]["all"]["count"].as_u64().unwrap(),
        published,
        "{t}"
    );
}

#[test]
fn sf_run_learns_a_stabilizing_gain_and_leaves_nothing_behind() {
    let before = ipc_files();
    let name = unique("sf");
    let (v, stderr) = run_json(&[
        "--loop",
        &name,
        "--rate-hz",
        "1000",
        "--settle-steps",
        "800",
        "--method",
        "sf",
    ]);
    assert_learned_run(&v, &stderr);
    assert_eq!(v["method"], "sf");
    let leftover: Vec<_> = ipc_files().difference(&before).cloned().collect();
    assert!(
        leftover.is_empty(),
        "left behind in shared memory: {leftover:?}"
    );
}

#[test]
fn sp_run_learns_a_stabilizing_gain() {
    let before = ipc_files();
    let name = unique("sp");
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("run.csv");
    let png = dir.path().join("run.png");
    let (v, stderr) = run_json(&[
        "--loop",
        &name,
        "--rate-hz",
        "1000",
        "--settle-steps",
        "800",
        "--method",
        "sp",
        "--record",
        csv.to_str().unwrap(),
        "--plot",
        png.to_str().unwrap(),
    ]);
    assert_learned_run(&v, &stderr);
    assert_eq!(v["method"], "sp");
    // --record: one row per step, in order, the misses flagged, none dropped.
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "step,time_ns,x0,x1,x2,u0,u1,u2,gain_id,episode,latency_ns,missed"
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len() as u64, v["steps"].as_u64().unwrap());
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row.len(), 12, "row {i}: {row:?}");
        assert_eq!(row[0].parse::<u64>().unwrap(), i as u64);
        assert!(
            row[2..8]
                .iter()
                .all(|c| c.parse::<f64>().unwrap().is_finite())
        );
    }
    // A miss is kind 1, or 3 when the plant served it with the gain in
    // force (miss policy `gain`, the default): that row names the gain.
    let missed = rows.iter().filter(|r| r[11] == "1" || r[11] == "3").count() as u64;
    assert_eq!(missed, v["deadline_misses"].as_u64().unwrap());
    let served: Vec<_> = rows.iter().filter(|r| r[11] == "3").collect();
    assert_eq!(
        served.len() as u64,
        v["plant"]["fallback_steps"].as_u64().unwrap()
    );
    assert!(served.iter().all(|r| r[8].parse::<u64>().unwrap() > 0));
    let skipped = rows.iter().filter(|r| r[11] == "2").count() as u64;
    assert_eq!(skipped, v["skipped_ticks"].as_u64().unwrap());
    assert_eq!(v["plant"]["record_rows_dropped"], 0);
    // --plot: a PNG.
    let head = std::fs::read(&png).unwrap();
    assert_eq!(&head[..8], b"\x89PNG\r\n\x1a\n");
    let leftover: Vec<_> = ipc_files().difference(&before).cloned().collect();
    assert!(
        leftover.is_empty(),
        "left behind in shared memory: {leftover:?}"
    );
}

#[test]
fn two_loops_with_different_names_run_side_by_side() {
    let spawn = |name: &str, seed: &str| {
        Command::new(env!("CARGO_BIN_EXE_stabilizer"))
            .args([
                "run",
                "--json",
                "--exploration",
                "paper",
                "--loop",
                name,
                "--rate-hz",
                "1000",
                "--settle-steps",
                "800",
                "--seed",
                seed,
                "--wait",
                "event",
                "--switch-delay-steps",
                "20",
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let a = spawn(&unique("a"), "1");
    let b = spawn(&unique("b"), "2");
    let mut reports = Vec::new();
    for child in [a, b] {
        let out = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        let v: Value =
            serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {stderr}"));
        assert!(out.status.success(), "{stderr}");
        assert_learned_run(&v, &stderr);
        reports.push(v);
    }
    // No cross-talk: each estimator saw its own plant's samples only.
    for v in &reports {
        let samples = v["estimator"]["samples"].as_u64().unwrap();
        // Skipped ticks (a stall past whole ticks) were never published.
        let steps = v["steps"].as_u64().unwrap() - v["skipped_ticks"].as_u64().unwrap();
        assert_eq!(
            samples,
            steps + 1,
            "estimator samples = plant states (incl. the final one)"
        );
        // The only states lost are ticks the plant skipped after a stall.
        assert_eq!(v["lost_samples"], v["skipped_ticks"]);
    }
    assert_ne!(
        reports[0]["learned_gain"], reports[1]["learned_gain"],
        "different seeds, different loops"
    );
}

/// Waits up to 60 s for each child to exit, and asserts it succeeded.
fn wait_all_succeed<const N: usize>(children: [&mut std::process::Child; N]) {
    let deadline = Instant::now() + Duration::from_secs(60);
    for c in children {
        loop {
            if let Some(s) = c.try_wait().unwrap() {
                assert!(s.success(), "exit status {s}");
                break;
            }
            assert!(Instant::now() < deadline, "processes did not finish");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn bin(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_BIN_EXE_stabilizer")).with_file_name(name)
}

#[test]
fn the_three_binaries_started_by_hand_complete_a_run() {
    let dir = tempfile::tempdir().unwrap();
    let name = unique("hand");
    let report = |r: &str| dir.path().join(format!("{r}.json"));
    let common = [
        "--exploration",
        "paper",
        "--loop",
        name.as_str(),
        "--rate-hz",
        "1000",
        "--settle-steps",
        "800",
        "--wait",
        "event",
        "--switch-delay-steps",
        "20",
    ];
    let start = |b: &str, role: &str| {
        Command::new(bin(b))
            .args(common)
            .arg("--report")
            .arg(report(role))
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    };
    // Start order does not matter: plant first here.
    let mut plant = start("stabilizer-plant", "plant");
    std::thread::sleep(Duration::from_millis(200));
    let mut controller = start("stabilizer-controller", "controller");
    let mut estimator = start("stabilizer-estimator", "estimator");
    wait_all_succeed([&mut plant, &mut controller, &mut estimator]);
    let read = |r: &str| -> Value {
        serde_json::from_str(&std::fs::read_to_string(report(r)).unwrap()).unwrap()
    };
    let (p, c, e) = (read("plant"), read("controller"), read("estimator"));
    assert_eq!(p["outcome"], "finished");
    assert_eq!(c["outcome"], "finished");
    assert_eq!(e["outcome"], "finished");
    assert!(e["estimated_rho"].as_f64().unwrap() < 1.0);
    assert_applied_on_schedule(
        e["learned_scheduled_step"].as_u64().unwrap(),
        p["switch_step"].as_u64().unwrap(),
        p["deadline_misses"].as_u64().unwrap(),
        "three binaries by hand",
    );
    assert!(p["settled_rms_norm"].as_f64().unwrap() < 10.0);
}

/// An estimator descheduled at its start (stopped with SIGSTOP once it is
/// subscribed, so the plant's first states wait in its buffer) still
/// applies every gain on schedule: it schedules from the newest state it
/// finds there, not from the oldest, and says so. (Seen in a clean-clone
/// run under a busy loop: two gains applied 2 steps late.)
#[test]
fn an_estimator_that_starts_behind_the_plant_still_switches_on_schedule() {
    let dir = tempfile::tempdir().unwrap();
    let name = unique("behind");
    let report = |r: &str| dir.path().join(format!("{r}.json"));
    let log = dir.path().join("estimator.log");
    let common = [
        "--loop",
        name.as_str(),
        "--rate-hz",
        "1000",
        "--settle-steps",
        "600",
        "--wait",
        "event",
    ];
    let start = |b: &str, role: &str, stderr: Stdio| {
        Command::new(bin(b))
            .args(common)
            .arg("--report")
            .arg(report(role))
            .stderr(stderr)
            .spawn()
            .unwrap()
    };
    let mut estimator = start(
        "stabilizer-estimator",
        "estimator",
        std::fs::File::create(&log).unwrap().into(),
    );
    // Subscribed once it says it waits for the plant.
    let deadline = Instant::now() + Duration::from_secs(20);
    while !std::fs::read_to_string(&log)
        .unwrap_or_default()
        .contains("waiting up to")
    {
        assert!(Instant::now() < deadline, "the estimator did not start");
        std::thread::sleep(Duration::from_millis(5));
    }
    let pid = estimator.id() as i32;
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    let record = dir.path().join("plant.csv");
    let mut plant = Command::new(bin("stabilizer-plant"))
        .args(common)
        .arg("--report")
        .arg(report("plant"))
        .arg("--record")
        .arg(&record)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut controller = start("stabilizer-controller", "controller", Stdio::null());
    // The plant ticks once the controller is there (its record gets rows);
    // then 60 ms more of its states (at 1 kHz, zero input to the paper's
    // slowly unstable plant) wait in the stopped estimator's buffer, far
    // past the default lead (10 steps).
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::fs::read_to_string(&record)
        .unwrap_or_default()
        .lines()
        .count()
        < 2
    {
        assert!(Instant::now() < deadline, "the plant did not start");
        std::thread::sleep(Duration::from_millis(1));
    }
    std::thread::sleep(Duration::from_millis(60));
    unsafe { libc::kill(pid, libc::SIGCONT) };
    wait_all_succeed([&mut plant, &mut controller, &mut estimator]);
    let read = |r: &str| -> Value {
        serde_json::from_str(&std::fs::read_to_string(report(r)).unwrap()).unwrap()
    };
    let (c, e) = (read("controller"), read("estimator"));
    let text = std::fs::read_to_string(&log).unwrap();
    assert_eq!(e["outcome"], "finished", "{text}");
    let switches = c["switches"].as_array().unwrap();
    assert!(!switches.is_empty(), "{c}");
    for sw in switches {
        assert_eq!(sw["on_schedule"], true, "{sw} of {c}\n{text}");
    }
    assert!(text.contains("state(s) behind the plant"), "{text}");
}

#[test]
fn a_second_controller_on_the_same_loop_is_refused() {
    let name = unique("dup");
    let mut first = Command::new(bin("stabilizer-controller"))
        .args(["--loop", &name, "--connect-timeout", "20"])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let second = Command::new(bin("stabilizer-controller"))
        .args(["--loop", &name, "--connect-timeout", "2"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(1), "{err}");
    assert!(err.contains("already running"), "{err}");
    // SAFETY: terminating our own child with SIGTERM (a clean stop).
    unsafe { libc::kill(first.id() as i32, libc::SIGTERM) };
    let s = first.wait().unwrap();
    assert!(
        s.success(),
        "the first controller stops cleanly on SIGTERM: {s}"
    );
    // Another loop name is independent.
    let other = Command::new(bin("stabilizer-controller"))
        .args(["--loop", &format!("{name}x"), "--connect-timeout", "0.5"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&other.stderr);
    assert!(err.contains("no plant published"), "{err}");
}

#[test]
fn the_safety_supervisor_stops_exploration_at_the_input_bound() {
    let before = ipc_files();
    let out = Command::new(env!("CARGO_BIN_EXE_stabilizer"))
        .args([
            "run",
            "--json",
            "--exploration",
            "paper",
            "--loop",
            &unique("bound"),
            "--rate-hz",
            "1000",
            "--input-bound",
            "50",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "a stopped run exits 2: {stderr}"
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["outcome"], "diverged", "{stderr}");
    let why = v["stop_reason"].as_str().unwrap();
    assert!(why.contains("input bound"), "{why}");
    assert!(!v.to_string().contains("NaN"));
    // The plant got the final input and stopped cleanly too.
    assert_eq!(v["plant"]["outcome"], "finished", "{stderr}");
    let leftover: Vec<_> = ipc_files().difference(&before).cloned().collect();
    assert!(leftover.is_empty(), "left behind: {leftover:?}");
}

/// The real-time setup (on by default) and the idle CPUs' polling are
/// applied where the system allows it and reported either way; `--rt off
/// --cpu-idle sleep` runs ordinary processes and says so.
#[test]
fn the_default_run_reports_its_real_time_setup_and_rt_off_turns_it_off() {
    // Whether this machine lets us hold the PM QoS request (opening the
    // device without writing a value requests nothing).
    let qos_allowed = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .is_ok();
    let (v, stderr) = run_json(&["--loop", &unique("rt"), "--settle-steps", "300"]);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_eq!(v["cpu_idle"]["requested"], "poll");
    assert_eq!(v["cpu_idle"]["polling"], qos_allowed, "{}", v["cpu_idle"]);
    assert!(stderr.contains("[run] cpu idle: poll: "), "{stderr}");
    for role in ["plant", "controller"] {
        let rt = &v[role]["rt"];
        let all: Vec<String> = ["applied", "refused"]
            .iter()
            .flat_map(|k| rt[k].as_array().unwrap().iter())
            .map(|e| e.as_str().unwrap().to_string())
            .collect();
        for part in ["mlockall", "SCHED_FIFO"] {
            assert_eq!(
                all.iter().filter(|e| e.starts_with(part)).count(),
                1,
                "{role}: {part} is applied or refused, with the reason: {rt}"
            );
        }
    }

    let (v, stderr) = run_json(&[
        "--loop",
        &unique("nort"),
        "--settle-steps",
        "300",
        "--rt",
        "off",
        "--cpu-idle",
        "sleep",
    ]);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_eq!(v["cpu_idle"]["requested"], "sleep");
    assert_eq!(v["cpu_idle"]["polling"], false);
    for role in ["plant", "controller"] {
        assert!(v[role]["rt"].is_null(), "{role}: {}", v[role]["rt"]);
    }
}

#[test]
fn adaptive_and_spin_runs_learn_a_stabilizing_gain_too() {
    for wait in ["adaptive", "spin"] {
        let (v, stderr) = run_json(&[
            "--loop",
            &unique(wait),
            "--rate-hz",
            "1000",
            "--settle-steps",
            "800",
            "--wait",
            wait,
        ]);
        assert_eq!(v["wait"], wait);
        assert_eq!(v["outcome"], "finished", "{stderr}");
        assert_eq!(v["stabilized"], true, "{stderr}");
        let published = v["steps"].as_u64().unwrap() - v["skipped_ticks"].as_u64().unwrap();
        assert_eq!(
            v["latency_ns"]["count"].as_u64().unwrap(),
            published,
            "every published state has a latency value"
        );
        assert_every_step_counted(&v);
    }
}

/// `stabilizer run --json` with the default learner, on `system` (a file
/// of examples/systems), `--miss-policy policy`, and the controller
/// dropping every second input when `drop`.
fn run_lossy(system: &str, policy: &str, drop: bool, dir: &std::path::Path) -> (Value, String) {
    let cfg = dir.join(format!("drop-{drop}.toml"));
    let faults = if drop {
        "[faults]\ncontroller_drop_every = 2\n"
    } else {
        ""
    };
    std::fs::write(&cfg, faults).unwrap();
    let sys = format!("{}/examples/systems/{system}", env!("CARGO_MANIFEST_DIR"));
    let name = unique("lossy");
    support::json_run(
        Command::new(env!("CARGO_BIN_EXE_stabilizer"))
            .args(["run", "--json", "--loop", &name, "--system", &sys])
            .args(["--config", cfg.to_str().unwrap(), "--miss-policy", policy])
            .args(["--wait", "event", "--seed", "4"]),
    )
}

#[test]
fn with_miss_policy_gain_half_the_inputs_lost_change_nothing_and_hold_lets_the_chain_diverge() {
    // The 5-state chain (every mode at 1.1, the input four stages from the
    // first): the controller drops every second input. Under `gain` the
    // plant applies the gain in force itself on each miss, and the run is
    // the run without drops: the same learning, the same peak. Under
    // `hold` the held inputs are open-loop time, and the chain diverges.
    let dir = tempfile::tempdir().unwrap();
    let (clean, e0) = run_lossy("chain5.toml", "gain", false, dir.path());
    let (lossy, e1) = run_lossy("chain5.toml", "gain", true, dir.path());
    assert_eq!(clean["verdict"], "stabilized", "{e0}");
    assert_eq!(lossy["verdict"], "stabilized", "{e1}");
    let steps = lossy["steps"].as_u64().unwrap();
    let misses = lossy["deadline_misses"].as_u64().unwrap();
    assert!(misses >= steps * 45 / 100, "{misses} of {steps}");
    // Every miss after the first gain was served by the plant, and the
    // estimator fitted those pairs (it sees the gain and the flag).
    let served = lossy["fallback_steps"].as_u64().unwrap();
    assert!(served + 12 >= misses, "{served} of {misses} misses served");
    assert!(lossy["estimator"]["fallback_pairs"].as_u64().unwrap() + 12 >= misses);
    // The learner explores for some 40 steps: about half of them were the
    // plant's own inputs, fitted; none was left out as off schedule.
    let fitted = lossy["estimator"]["fallback_fitted"].as_u64().unwrap();
    assert!(fitted >= 10, "{fitted} fallback pairs fitted; {e1}");
    assert!(
        lossy["estimator"]["off_schedule_pairs"].as_u64().unwrap() <= 2,
        "{e1}"
    );
    let peak = |v: &Value| v["estimator"]["peak_norm"].as_f64().unwrap();
    assert!(
        peak(&lossy) <= 1.5 * peak(&clean),
        "peak {} with drops, {} without",
        peak(&lossy),
        peak(&clean)
    );
    let (held, e2) = run_lossy("chain5.toml", "hold", true, dir.path());
    assert_ne!(held["verdict"], "stabilized", "{e2}");
    assert_eq!(held["fallback_steps"], 0);
}
