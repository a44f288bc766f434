//! The live default learner (bounded exploration, pooled fit, confident
//! commit) as real processes over real iceoryx2 shared memory.

mod support;

use std::process::Command;

use serde_json::Value;
use support::run_default as run;

/// The learned gain is the last gain the controller switched to: nothing
/// (exploration or recovery) after it.
fn assert_learned_gain_is_last(v: &Value, stderr: &str) {
    let switches = v["controller"]["switches"].as_array().expect("switches");
    let last = switches.last().expect("some switch");
    assert_eq!(last["kind"], "learned", "{switches:?}\n{stderr}");
    assert_eq!(
        switches.iter().filter(|s| s["kind"] == "learned").count(),
        1,
        "{switches:?}"
    );
}

#[test]
fn the_default_learner_bounds_the_state_and_commits_within_its_budget() {
    let (v, stderr) = run("default", &[]);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_eq!(v["stabilized"], true, "{stderr}");
    let e = &v["estimator"];
    assert_eq!(e["strategy"], "bounded/pooled/confidence", "{stderr}");
    assert_eq!(e["phase"], "learned");
    assert!(
        stderr.contains("bounded/pooled/confidence"),
        "the startup line names the learner: {stderr}"
    );
    assert!(e["confidence_rho"].as_f64().is_some(), "{e}");
    // The peak bound is 1e3 times the noise; a decision lands one step
    // later, so the state may grow one or two steps past it, never to the
    // paper schedule's 1e10 and beyond.
    let peak = e["peak_norm"].as_f64().unwrap();
    assert!(peak < 1e7, "peak ||x|| {peak:.3e}\n{stderr}");
    // Committed within the budget of 2 T steps of exploration and recovery.
    let start = e["schedule_start"].as_u64().unwrap();
    let switch = e["switch_step"].as_u64().unwrap();
    assert!(
        switch > start && switch - start <= 400,
        "{start} -> {switch}"
    );
    assert_learned_gain_is_last(&v, &stderr);
}

#[test]
fn the_scheduled_commit_enters_recovery_between_episodes() {
    let (v, stderr) = run("sched", &["--commit", "schedule"]);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    let e = &v["estimator"];
    assert_eq!(e["strategy"], "bounded/pooled/schedule");
    assert!(e["recoveries"].as_u64().unwrap() >= 1, "{e}\n{stderr}");
    assert!(e["exploration_episodes"].as_u64().unwrap() >= 4, "{e}");
    assert!(stderr.contains("recovery gain"), "{stderr}");
    assert_learned_gain_is_last(&v, &stderr);
}

#[test]
fn a_horizon_too_short_to_identify_never_leaves_a_random_gain_applied() {
    // T = 8 for k = 4: the paper's schedule cannot fit theta from episodes
    // of 2 steps; its safe input is zero, applied as the final gain.
    let (v, stderr) = run("h8", &["--exploration", "paper", "--horizon", "8"]);
    assert_eq!(v["outcome"], "fit_failed", "{stderr}");
    let switches = v["controller"]["switches"].as_array().unwrap();
    assert_eq!(switches.last().unwrap()["kind"], "learned", "{switches:?}");
    assert!(stderr.contains("applying zero input"), "{stderr}");
}

#[test]
fn replay_of_a_recorded_run_reproduces_theta_hat_and_the_gain_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let record = dir.path().join("run.csv");
    let (v, stderr) = run("replay", &["--record", record.to_str().unwrap()]);
    assert_eq!(v["outcome"], "finished", "{stderr}");
    let report = dir.path().join("run.json");
    std::fs::write(&report, v.to_string()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_stabilizer"))
        .args(["replay", record.to_str().unwrap(), "--json", "--compare"])
        .arg(&report)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let r: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("replay prints JSON ({e}): {err}"));
    assert!(out.status.success(), "{r}\n{err}");
    assert_eq!(r["bit_exact"], true, "{r}");
    assert_eq!(r["decisions_match"], true, "{r}");
    // The same numbers as the live estimator's, compared here too.
    assert_eq!(r["theta_hat"], v["estimator"]["theta_hat"]);
    assert_eq!(r["learned_gain"], v["estimator"]["learned_gain"]);
}

/// The paper's schedule replays too: the record alone gives the schedule
/// (the first step under episode 0's gain), and `PaperCore` offline
/// arrives at the live theta_hat and learned gain bit for bit.
#[test]
fn replay_of_a_paper_schedule_run_reproduces_it_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let record = dir.path().join("run.csv");
    let (v, stderr) = run(
        "replay-paper",
        &[
            "--exploration",
            "paper",
            "--record",
            record.to_str().unwrap(),
        ],
    );
    assert_eq!(v["outcome"], "finished", "{stderr}");
    let report = dir.path().join("run.json");
    std::fs::write(&report, v.to_string()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_stabilizer"))
        .args(["replay", record.to_str().unwrap(), "--exploration", "paper"])
        .args(["--json", "--compare"])
        .arg(&report)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let r: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("replay prints JSON ({e}): {err}"));
    assert!(out.status.success(), "{r}\n{err}");
    assert_eq!(r["bit_exact"], true, "{r}");
    assert_eq!(r["decisions_match"], true, "{r}");
    assert_eq!(r["strategy"], "paper/two-stage/schedule", "{r}");
    assert_eq!(r["theta_hat"], v["estimator"]["theta_hat"]);
    // The same pairs refitted pooled, for comparison: an estimate, or (the
    // paper's states span ~70 orders of magnitude at T = 200) the reason
    // there is none.
    let out = Command::new(env!("CARGO_BIN_EXE_stabilizer"))
        .args(["replay", record.to_str().unwrap(), "--exploration", "paper"])
        .args(["--estimator", "pooled", "--json"])
        .output()
        .unwrap();
    let pooled: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(pooled["strategy"], "paper/pooled/schedule", "{pooled}");
    assert_eq!(pooled["fitted_pairs"], r["fitted_pairs"], "the same pairs");
    let r = pooled;
    assert!(
        r["theta_hat"].is_array()
            || r["fit_error"]
                .as_str()
                .is_some_and(|e| e.contains("pooled fit")),
        "{r}"
    );
}
