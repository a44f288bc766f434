//! A loop of three processes started by hand, each role binary on its own
//! (as a user does without `stabilizer run`): used by tests/faults.rs and
//! tests/security.rs.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// A binary of this build (next to `stabilizer`).
pub fn bin(name: &str) -> PathBuf {
    Path::new(env!("CARGO_BIN_EXE_stabilizer")).with_file_name(name)
}

/// One loop: a unique name, a directory for its reports and checkpoint.
pub struct Loop {
    pub name: String,
    pub dir: tempfile::TempDir,
}

impl Loop {
    /// `prefix` keeps the loop names of different test crates apart.
    pub fn new(prefix: &str, tag: &str) -> Self {
        Loop {
            name: format!("{prefix}{}-{tag}", std::process::id()),
            dir: tempfile::tempdir().unwrap(),
        }
    }

    pub fn state_file(&self) -> PathBuf {
        self.dir.path().join("estimator.state.json")
    }

    pub fn report_path(&self, role: &str, n: usize) -> PathBuf {
        self.dir.path().join(format!("{role}{n}.json"))
    }

    /// Starts `role` (its `n`-th incarnation) at 200 Hz with event waits
    /// (robust on a loaded 2-vCPU machine).
    pub fn start(&self, role: &str, n: usize) -> Child {
        // The paper's schedule: the tests that use this loop time their
        // kills into its exploration (1 s at 200 Hz).
        self.start_with(role, n, "paper", 200, 400)
    }

    /// Starts `role` with `--exploration exploration` at `rate_hz` and
    /// `settle_steps`.
    pub fn start_with(
        &self,
        role: &str,
        n: usize,
        exploration: &str,
        rate_hz: u32,
        settle_steps: u32,
    ) -> Child {
        let mut cmd = Command::new(bin(&format!("stabilizer-{role}")));
        let (rate, settle) = (rate_hz.to_string(), settle_steps.to_string());
        cmd.args([
            "--exploration",
            exploration,
            "--loop",
            &self.name,
            "--rate-hz",
            &rate,
            "--settle-steps",
            &settle,
            "--plant-timeout",
            "20",
            "--wait",
            "event",
        ])
        .arg("--report")
        .arg(self.report_path(role, n))
        .stderr(Stdio::null());
        if role == "estimator" {
            cmd.arg("--state-file").arg(self.state_file());
        }
        cmd.spawn().unwrap()
    }

    pub fn report(&self, role: &str, n: usize) -> Value {
        let text = std::fs::read_to_string(self.report_path(role, n))
            .unwrap_or_else(|e| panic!("{role} report {n}: {e}"));
        serde_json::from_str(&text).unwrap()
    }

    /// Runs incarnation `n` of the whole loop to its end; the estimator's report.
    pub fn run(&self, n: usize) -> Value {
        let mut est = self.start("estimator", n);
        self.finish(&mut est, n)
    }

    /// Starts the controller and plant of incarnation `n` and waits for all three.
    pub fn finish(&self, est: &mut Child, n: usize) -> Value {
        let mut ctl = self.start("controller", n);
        let mut plant = self.start("plant", n);
        wait_ok(&mut plant, "plant");
        wait_ok(&mut ctl, "controller");
        wait_ok(est, "estimator");
        assert_settled(&self.report("plant", n));
        self.report("estimator", n)
    }
}

/// SIGKILL, then reap.
pub fn kill9(c: &mut Child) {
    // SAFETY: SIGKILL to our own child.
    unsafe { libc::kill(c.id() as i32, libc::SIGKILL) };
    let _ = c.wait();
}

/// Waits (at most 60 s, then kills it) for `c` to exit successfully.
pub fn wait_ok(c: &mut Child, what: &str) {
    let end = Instant::now() + Duration::from_secs(60);
    loop {
        if let Some(s) = c.try_wait().unwrap() {
            assert!(s.success(), "{what} exited with {s}");
            return;
        }
        if Instant::now() > end {
            let _ = c.kill();
            panic!("{what} did not finish");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The plant finished with the learned gain applied and its state settled.
pub fn assert_settled(plant: &Value) {
    assert_eq!(plant["outcome"], "finished", "{plant}");
    assert!(
        plant["switch_step"].as_u64().is_some(),
        "the learned gain was applied"
    );
    let settled = plant["settled_rms_norm"].as_f64().unwrap();
    assert!(settled < 10.0, "settled RMS {settled}: {plant}");
}
