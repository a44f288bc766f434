//! The live loop competing with CPU hogs: a busy loop pinned to each CPU
//! (as a build or another service would be) while real processes run the
//! loop over real shared memory, at normal priority. Misses happen; the
//! plant serves them with the gain in force (`--miss-policy gain`, the
//! default), so the run still learns, stabilizes and counts every step.

mod support;

use std::process::{Child, Command, Stdio};

use serde_json::Value;

/// A busy loop pinned to one CPU, killed when dropped.
struct Hog(Child);

impl Hog {
    fn on(cpu: usize) -> Hog {
        let child = Command::new("taskset")
            .args(["-c", &cpu.to_string(), "sh", "-c", "while :; do :; done"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("taskset (util-linux) starts a pinned busy loop");
        Hog(child)
    }
}

impl Drop for Hog {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn cpus() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// `stabilizer run --json` on the 5-state chain (every mode at 1.1: a
/// run of open-loop steps grows it fast), event waits.
fn run_chain(tag: &str) -> (Value, String) {
    let sys = format!(
        "{}/examples/systems/chain5.toml",
        env!("CARGO_MANIFEST_DIR")
    );
    support::json_run(
        Command::new(env!("CARGO_BIN_EXE_stabilizer"))
            .args(["run", "--json", "--system", &sys, "--wait", "event"])
            .args(["--loop", &format!("t{}-{tag}", std::process::id())]),
    )
}

fn assert_learned_and_counted(v: &Value, stderr: &str) {
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_eq!(v["verdict"], "stabilized", "{stderr}");
    let steps = v["steps"].as_u64().unwrap();
    let skipped = v["skipped_ticks"].as_u64().unwrap();
    // Every published step has its latency, a missed one included.
    assert_eq!(
        v["latency_ns"]["count"].as_u64().unwrap(),
        steps - skipped,
        "{stderr}"
    );
    // Every miss after the first gain was the plant's own L x, not open loop.
    let misses = v["deadline_misses"].as_u64().unwrap();
    let served = v["fallback_steps"].as_u64().unwrap();
    assert!(
        served + 15 >= misses,
        "{served} of {misses} misses served; {stderr}"
    );
}

#[test]
fn a_busy_loop_on_every_cpu_costs_misses_but_not_the_run() {
    let _hogs: Vec<Hog> = (0..cpus()).map(Hog::on).collect();
    let (v, stderr) = run_chain("hog-all");
    assert_learned_and_counted(&v, &stderr);
}

#[test]
fn a_busy_loop_on_one_cpu_costs_misses_but_not_the_run() {
    for cpu in 0..cpus().min(2) {
        let _hog = Hog::on(cpu);
        let (v, stderr) = run_chain(&format!("hog{cpu}"));
        assert_learned_and_counted(&v, &stderr);
    }
}
