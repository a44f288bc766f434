//! Plants of real size over the live loop: real processes, real iceoryx2
//! shared memory, payloads sized by the plant (protocol 3).

mod support;

use std::process::Command;

use stabilizer::family::RandomFamily;
use support::run_default as run;

/// A 64-state plant of the sweep's random family (3 inputs, 3 unstable
/// modes, a fixed seed) through the built-in plant: every state crosses
/// the wire in full, the subspace learner stabilizes it, and every step's
/// latency is counted.
#[test]
fn a_64_state_plant_is_carried_in_full_and_stabilized_by_the_subspace_learner() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("p64.toml");
    let family = RandomFamily {
        n: 64,
        r: 3,
        unstable: 3,
    };
    std::fs::write(&file, family.draw(7).to_toml()).unwrap();
    let (v, stderr) = run(
        "p64",
        &[
            "--system",
            file.to_str().unwrap(),
            "--exploration",
            "subspace",
        ],
    );
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_eq!(v["stabilized"], true, "{stderr}");
    let e = &v["estimator"];
    assert_eq!(
        (e["p"].as_u64(), e["r"].as_u64()),
        (Some(64), Some(3)),
        "{e}"
    );
    assert_eq!(e["strategy"], "subspace/pooled/confidence", "{stderr}");
    assert!(v["true_rho"].as_f64().unwrap() < 1.0, "{stderr}");
    // Every step the plant published has its latency, the misses among them.
    let c = &v["step_latency"];
    let counted = c["on_time"].as_u64().unwrap()
        + c["late"].as_u64().unwrap()
        + c["censored"].as_u64().unwrap();
    assert_eq!(v["latency_ns"]["count"].as_u64().unwrap(), counted, "{c}");
    assert_eq!(v["steps"].as_u64().unwrap(), counted, "{c}");
    assert!(counted > 600, "{c}");
}

/// A system larger than the wire carries is refused before any process
/// starts, in one line that says what to do.
#[test]
fn a_system_the_wire_cannot_carry_is_refused_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("wide.toml");
    // p = 1, r = 513: one input more than protocol 3 carries.
    let r = 513;
    let row = |n: usize, at: Option<usize>| -> String {
        let c: Vec<&str> = (0..n)
            .map(|j| if Some(j) == at { "1.0" } else { "0.0" })
            .collect();
        format!("[{}]", c.join(", "))
    };
    let rr: Vec<String> = (0..r).map(|i| row(r, Some(i))).collect();
    let text = format!(
        "a = [[1.2]]\nb = [{}]\nq = [[1.0]]\nr = [{}]\n",
        row(r, Some(0)),
        rr.join(", ")
    );
    std::fs::write(&file, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_stabilizer"))
        .args([
            "run",
            "--loop",
            "t-wide",
            "--system",
            file.to_str().unwrap(),
        ])
        .output()
        .expect("stabilizer run starts");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("does not fit the wire") && stderr.contains("512 inputs"),
        "{stderr}"
    );
    assert!(
        !stderr.contains("[plant]") && !stderr.contains("pids:"),
        "nothing started: {stderr}"
    );
}
