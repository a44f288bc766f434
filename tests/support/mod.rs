//! Helpers shared by the integration-test crates (`mod support;`).
#![allow(dead_code)]

pub mod hand_loop;
pub mod props;

use std::process::Command;

use serde_json::Value;

/// Runs `cmd`, a `stabilizer ... --json` command, to its end; returns the
/// one JSON object it printed and its stderr (panics, with the stderr,
/// when stdout is not one JSON object).
pub fn json_run(cmd: &mut Command) -> (Value, String) {
    let out = cmd.output().expect("stabilizer starts");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let v: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("stdout is one JSON object ({e}); stderr:\n{stderr}"));
    (v, stderr)
}

/// `stabilizer run --json` with the default learner on loop `t<pid>-TAG`,
/// event waits (robust on a loaded 2-vCPU machine), 600 settle steps,
/// then `extra`.
pub fn run_default(tag: &str, extra: &[&str]) -> (Value, String) {
    let name = format!("t{}-{tag}", std::process::id());
    json_run(
        Command::new(env!("CARGO_BIN_EXE_stabilizer"))
            .args(["run", "--json", "--loop", &name])
            .args(["--wait", "event", "--settle-steps", "600"])
            .args(extra),
    )
}
