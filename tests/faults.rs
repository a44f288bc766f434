//! Fault injection with real processes: each of the three processes of a
//! loop is killed with SIGKILL in the middle of the exploration and started
//! again by hand; the run must still finish with a stabilizing gain, and
//! the reports must say what happened.

use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::Value;

mod support;
use support::hand_loop::{Loop, assert_settled, kill9, wait_ok};

/// The exploration at 200 Hz: steps 40..240 (lead 20 ms worth, at least 10... here 10 steps).
const MID_EXPLORATION: Duration = Duration::from_millis(600);

#[test]
fn a_killed_estimator_resumes_from_its_checkpoint() {
    let l = Loop::new("f", "est");
    let mut est = l.start("estimator", 0);
    let mut ctl = l.start("controller", 0);
    let mut plant = l.start("plant", 0);
    std::thread::sleep(MID_EXPLORATION);
    kill9(&mut est);
    std::thread::sleep(Duration::from_millis(300));
    let mut est = l.start("estimator", 1);
    wait_ok(&mut plant, "plant");
    wait_ok(&mut ctl, "controller");
    wait_ok(&mut est, "estimator");
    let e = l.report("estimator", 1);
    assert_eq!(e["outcome"], "finished", "{e}");
    assert_eq!(e["resumed_from_checkpoint"], true, "{e}");
    assert!(
        e["resumed_rows"].as_u64().unwrap() > 20,
        "resumed with the rows fitted before the kill"
    );
    assert_eq!(
        e["out_of_order"], 0,
        "the step counter never repeats or goes back"
    );
    assert!(
        e["lost_samples"].as_u64().unwrap() > 0,
        "the states missed while dead are reported lost"
    );
    assert!(e["estimated_rho"].as_f64().unwrap() < 1.0);
    assert_settled(&l.report("plant", 0));
    // The checkpoint of a finished run is removed.
    assert!(!l.dir.path().join("estimator.state.json").exists());
}

/// Polls the estimator's checkpoint until `ready` holds for it (at most
/// 20 s); the checkpoint read.
fn wait_for_checkpoint(l: &Loop, ready: impl Fn(&Value) -> bool) -> Value {
    let end = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        if let Ok(text) = std::fs::read_to_string(l.state_file())
            && let Ok(v) = serde_json::from_str::<Value>(&text)
            && ready(&v)
        {
            return v;
        }
        assert!(
            std::time::Instant::now() < end,
            "the checkpoint never reached the awaited state"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// The controller's switches: the learned gain is switched to once, last;
/// no exploration gain after it.
fn assert_learned_last(c: &Value) {
    let switches = c["switches"].as_array().expect("switches");
    let learned: Vec<usize> = switches
        .iter()
        .enumerate()
        .filter(|(_, s)| s["kind"] == "learned")
        .map(|(i, _)| i)
        .collect();
    assert_eq!(learned, vec![switches.len() - 1], "{switches:?}");
}

#[test]
fn a_bounded_estimator_killed_after_the_commit_resends_the_learned_gain() {
    let l = Loop::new("f", "bnd-learned");
    let mut est = l.start_with("estimator", 0, "bounded", 200, 400);
    let mut ctl = l.start_with("controller", 0, "bounded", 200, 400);
    let mut plant = l.start_with("plant", 0, "bounded", 200, 400);
    // Committed, and the learned gain applied (the estimator saw a state
    // under it): a stabilized plant that must not be explored again.
    let ck = wait_for_checkpoint(&l, |v| {
        v["core"]["learner"]["phase"] == "learned" && v["counters"]["switch_step"].is_u64()
    });
    kill9(&mut est);
    std::thread::sleep(Duration::from_millis(300));
    let mut est = l.start_with("estimator", 1, "bounded", 200, 400);
    wait_ok(&mut plant, "plant");
    wait_ok(&mut ctl, "controller");
    wait_ok(&mut est, "estimator");
    let e = l.report("estimator", 1);
    assert_eq!(e["outcome"], "finished", "{e}");
    assert_eq!(e["resumed_from_checkpoint"], true, "{e}");
    assert_eq!(e["phase"], "learned", "{e}");
    // The learned gain survives the kill (the checkpoint holds it
    // column-major: [data, rows, cols]).
    let saved = &ck["core"]["learner"]["commitment"]["lqr"]["l"];
    let rows = saved[1].as_u64().unwrap() as usize;
    let learned = e["learned_gain"].as_array().unwrap();
    for (i, row) in learned.iter().enumerate() {
        for (j, v) in row.as_array().unwrap().iter().enumerate() {
            assert_eq!(v, &saved[0][j * rows + i], "{e}");
        }
    }
    assert_eq!(e["out_of_order"], 0, "{e}");
    let c = l.report("controller", 0);
    assert_learned_last(&c);
    assert_settled(&l.report("plant", 0));
    assert!(
        !l.state_file().exists(),
        "a finished run's checkpoint is removed"
    );
}

#[test]
fn a_bounded_estimator_killed_mid_exploration_resumes_its_data_and_phase() {
    // 50 Hz: the exploration lasts about a second, checkpoints come every
    // 5 steps, so the kill lands inside it.
    let l = Loop::new("f", "bnd-mid");
    let mut est = l.start_with("estimator", 0, "bounded", 50, 200);
    let mut ctl = l.start_with("controller", 0, "bounded", 50, 200);
    let mut plant = l.start_with("plant", 0, "bounded", 50, 200);
    // Past the first episode, not yet committed.
    let ck = wait_for_checkpoint(&l, |v| {
        let phase = &v["core"]["learner"]["phase"];
        phase == "recovering"
            || phase["exploring"]["episode"]
                .as_u64()
                .is_some_and(|e| e >= 1)
    });
    let rows_before = ck["core"]["learner"]["pooled"]["rows"].as_u64().unwrap();
    kill9(&mut est);
    std::thread::sleep(Duration::from_millis(200));
    let mut est = l.start_with("estimator", 1, "bounded", 50, 200);
    wait_ok(&mut plant, "plant");
    wait_ok(&mut ctl, "controller");
    wait_ok(&mut est, "estimator");
    let e = l.report("estimator", 1);
    assert_eq!(e["outcome"], "finished", "{e}");
    assert_eq!(e["resumed_from_checkpoint"], true, "{e}");
    assert_eq!(e["phase"], "learned", "{e}");
    assert!(
        e["resumed_rows"].as_u64().unwrap() >= rows_before && rows_before > 0,
        "resumed with the rows fitted before the kill ({rows_before}): {e}"
    );
    assert!(
        e["lost_samples"].as_u64().unwrap() > 0,
        "the states missed while dead are reported lost: {e}"
    );
    assert_eq!(e["out_of_order"], 0, "{e}");
    // The exploration went on where it was: episode numbers never go
    // back, episode 0 is never explored again.
    let c = l.report("controller", 0);
    let episodes: Vec<u64> = c["switches"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["kind"] == "exploration")
        .filter_map(|s| s["episode"].as_u64())
        .filter(|e| *e != u64::from(u32::MAX))
        .collect();
    assert!(episodes.windows(2).all(|w| w[0] <= w[1]), "{episodes:?}");
    assert_eq!(
        episodes.iter().filter(|e| **e == 0).count(),
        1,
        "{episodes:?}"
    );
    assert_learned_last(&c);
    assert_settled(&l.report("plant", 0));
}

#[test]
fn a_killed_controller_is_replaced_and_picks_up_the_current_gain() {
    let l = Loop::new("f", "ctl");
    let mut est = l.start("estimator", 0);
    let mut ctl = l.start("controller", 0);
    let mut plant = l.start("plant", 0);
    std::thread::sleep(MID_EXPLORATION);
    kill9(&mut ctl);
    std::thread::sleep(Duration::from_millis(200));
    let mut ctl = l.start("controller", 1);
    wait_ok(&mut plant, "plant");
    wait_ok(&mut ctl, "controller");
    wait_ok(&mut est, "estimator");
    let p = l.report("plant", 0);
    assert_settled(&p);
    assert!(
        p["deadline_misses"].as_u64().unwrap() >= 10,
        "the plant saw the missing inputs: {p}"
    );
    let c = l.report("controller", 1);
    // The restarted controller applied the exploration gain of the running
    // episode from its first state on (from the gain history), never none.
    assert_eq!(c["steps_without_gain"], 0, "{c}");
    // With no controller, the plant closed the loop itself with the gain
    // in force (miss policy `gain`, the default), flagged those states,
    // and the estimator fitted them.
    assert!(
        p["fallback_steps"].as_u64().unwrap() >= 10,
        "the plant served the missing inputs: {p}"
    );
    let e = l.report("estimator", 0);
    assert!(
        e["fallback_fitted"].as_u64().unwrap() >= 10,
        "the fallback's pairs mid-exploration are fitted: {e}"
    );
    assert!(e["estimated_rho"].as_f64().unwrap() < 1.0);
}

#[test]
fn a_killed_plant_is_detected_and_a_new_plant_continues_the_run() {
    let l = Loop::new("f", "plant");
    let mut est = l.start("estimator", 0);
    let mut ctl = l.start("controller", 0);
    let mut plant = l.start("plant", 0);
    std::thread::sleep(MID_EXPLORATION);
    kill9(&mut plant);
    std::thread::sleep(Duration::from_millis(500));
    let mut plant = l.start("plant", 1);
    wait_ok(&mut plant, "plant");
    wait_ok(&mut ctl, "controller");
    wait_ok(&mut est, "estimator");
    assert_settled(&l.report("plant", 1));
    let e = l.report("estimator", 0);
    assert_eq!(e["plant_silences"], 1, "{e}");
    assert_eq!(e["plant_restarts"], 1, "{e}");
    assert_eq!(
        e["out_of_order"], 0,
        "a restart is a new session, not steps going back"
    );
    let c = l.report("controller", 0);
    assert_eq!(c["plant_silences"], 1, "{c}");
    assert_eq!(c["plant_restarts"], 1, "{c}");
}

/// Pids of the processes whose command line mentions `needle`.
fn pids_with(needle: &str, exe: &str) -> Vec<i32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if cmd.contains(needle) && cmd.contains(exe) {
            out.push(pid);
        }
    }
    out
}

/// `stabilizer run --json` at 200 Hz with 400 settle steps, its children
/// in `run_dir`, plus `args`.
fn launch(run_dir: &std::path::Path, args: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_stabilizer"))
        .args(["run", "--json", "--rate-hz", "200", "--settle-steps", "400"])
        .args(args)
        .arg("--run-dir")
        .arg(run_dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The launcher's JSON report and its stderr, once it has ended.
fn finish(child: std::process::Child) -> (Value, String) {
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let v = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {stderr}"));
    (v, stderr)
}

#[test]
fn the_launcher_restarts_a_killed_child_and_reports_it() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let name = format!("f{}-sup", std::process::id());
    let child = launch(
        &run_dir,
        &[
            "--exploration",
            "paper",
            "--restart-on-crash",
            "--loop",
            &name,
        ],
    );
    std::thread::sleep(Duration::from_millis(900));
    let victims = pids_with(run_dir.to_str().unwrap(), "stabilizer-estimator");
    assert_eq!(victims.len(), 1, "one estimator child: {victims:?}");
    // SAFETY: SIGKILL to the estimator child of our launcher.
    unsafe { libc::kill(victims[0], libc::SIGKILL) };
    let (v, stderr) = finish(child);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_eq!(v["stabilized"], true, "{stderr}");
    let restarts = v["restarts"].as_array().unwrap();
    assert_eq!(restarts.len(), 1, "{stderr}");
    assert_eq!(restarts[0]["role"], "estimator");
    assert_eq!(restarts[0]["signal"], 9);
    assert_eq!(v["estimator"]["resumed_from_checkpoint"], true, "{stderr}");
    assert_eq!(v["pids"]["estimator"], restarts[0]["new_pid"]);
}

/// Ctrl-Z and `fg`, a debugger or a cgroup freezer stop a process and let
/// it go on: SIGSTOP, then SIGCONT, which wakes a sleep with EINTR. That is
/// no request to stop: each of the three children is suspended for 30 ms
/// in turn, and every role still runs to the plant's end of the run.
#[test]
fn suspending_and_resuming_each_process_is_no_request_to_stop() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let name = format!("f{}-cont", std::process::id());
    let child = launch(&run_dir, &["--loop", &name]);
    // 0.6 s in: the learner has committed (bounded, ~20 steps of
    // exploration), the run goes on for 400 steps (2 s).
    std::thread::sleep(Duration::from_millis(600));
    for role in [
        "stabilizer-estimator",
        "stabilizer-controller",
        "stabilizer-plant",
    ] {
        let pids = pids_with(run_dir.to_str().unwrap(), role);
        assert_eq!(pids.len(), 1, "one {role} child: {pids:?}");
        // SAFETY: stop and continue a child of our launcher.
        unsafe { libc::kill(pids[0], libc::SIGSTOP) };
        std::thread::sleep(Duration::from_millis(30));
        unsafe { libc::kill(pids[0], libc::SIGCONT) };
        std::thread::sleep(Duration::from_millis(100));
    }
    let (v, stderr) = finish(child);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    for role in ["plant", "controller", "estimator"] {
        assert_eq!(v[role]["outcome"], "finished", "{role}: {stderr}");
    }
    assert!(
        v["restarts"].as_array().is_none_or(|r| r.is_empty()),
        "{stderr}"
    );
    assert_eq!(v["stabilized"], true, "{stderr}");
}

/// A controller that joins an estimator before the estimator has published
/// any gain (the launcher starts the estimator first; a loaded machine
/// makes its first gain late) answers the plant from the plant's first
/// state: it waits for a gain history only for a plant already running.
/// The estimator here is a gain publisher that never publishes; the plant
/// a stable one, so u = 0 is harmless.
#[test]
fn a_controller_joining_a_silent_estimator_answers_the_plant_from_its_first_state() {
    let l = Loop::new("f", "silent");
    let system = l.dir.path().join("stable.toml");
    std::fs::write(
        &system,
        "a = [[0.5, 0.0], [0.0, 0.5]]\nb = [[1.0], [0.0]]\nq = [[1.0, 0.0], [0.0, 1.0]]\nr = [[1.0]]\nnoise_std = 1.0\n",
    )
    .unwrap();
    let transport =
        stabilizer::transport::Transport::open(&l.name, stabilizer::transport::Role::Estimator)
            .unwrap();
    let _silent = transport.gain_publisher(4).unwrap();
    let start = |role: &str, extra: &[&str]| {
        Command::new(support::hand_loop::bin(&format!("stabilizer-{role}")))
            .args(["--loop", &l.name, "--rate-hz", "200", "--wait", "event"])
            .args(extra)
            .arg("--report")
            .arg(l.report_path(role, 0))
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    };
    let mut ctl = start("controller", &[]);
    let system = system.to_str().unwrap();
    let plant_args = [
        "--min-subscribers",
        "1",
        "--max-steps",
        "100",
        "--system",
        system,
    ];
    let mut plant = start("plant", &plant_args);
    wait_ok(&mut plant, "plant");
    wait_ok(&mut ctl, "controller");
    let p = l.report("plant", 0);
    let c = l.report("controller", 0);
    // Waiting for the history (200 ms) would leave the first 40 states at
    // 200 Hz unanswered; a loaded machine may miss a few of any.
    let misses = p["deadline_misses"].as_u64().unwrap();
    assert!(
        misses < 20,
        "{misses} of the plant's 100 inputs missed: {p}\n{c}"
    );
    assert!(c["steps"].as_u64().unwrap() >= 80, "{c}");
}
