//! The loop across two iceoryx2 domains joined by `stabilizer bridge` over
//! real zenoh on loopback TCP (cargo feature `zenoh`; scripts/test.sh
//! enables it): two "hosts" on one machine, a bridge killed with SIGKILL
//! and restarted, and domains that really isolate.
#![cfg(feature = "zenoh")]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_stabilizer")
}

fn bin(name: &str) -> PathBuf {
    Path::new(exe()).with_file_name(name)
}

/// A TCP port free on 127.0.0.1 right now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn wait_output(child: Child, what: &str, limit: Duration) -> Output {
    let pid = child.id() as i32;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(limit) {
        Ok(out) => out.unwrap(),
        Err(_) => {
            // SAFETY: SIGKILL to our own child that hung.
            unsafe { libc::kill(pid, libc::SIGKILL) };
            panic!("{what} did not finish within {limit:?}");
        }
    }
}

fn json(out: &Output, what: &str) -> Value {
    let stderr = String::from_utf8_lossy(&out.stderr);
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{what}: no JSON report ({e}); stderr:\n{stderr}"))
}

fn true_rho(gain: &Value) -> f64 {
    let rows: Vec<Vec<f64>> = serde_json::from_value(gain.clone()).unwrap();
    let sys = stabilizer::system::System::paper();
    let l = nalgebra::DMatrix::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j]);
    stabilizer::math::spectral_radius(&(&sys.a + &sys.b * l)).unwrap()
}

/// Plant + bridge in domain A, bridge + controller + estimator in domain
/// B, the two bridges over zenoh on 127.0.0.1: the two commands of docs/guide/two-hosts.md.
#[test]
fn two_domains_joined_by_bridges_stabilize_the_paper_plant() {
    let id = std::process::id();
    let loop_name = format!("b{id}-two");
    let port = free_port();
    let dir = tempfile::tempdir().unwrap();
    let rate = "250";
    let plant_host = Command::new(exe())
        .args(["run", "--json", "--learner", "remote", "--rate-hz", rate])
        .args(["--wait", "event"])
        .args(["--domain", &format!("a{id}"), "--loop", &loop_name])
        .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
        .args(["--connect-timeout", "30"])
        .arg("--run-dir")
        .arg(dir.path().join("a"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let service_host = Command::new(exe())
        .args(["run", "--json", "--plant", "remote", "--rate-hz", rate])
        .args(["--wait", "event"])
        .args(["--domain", &format!("b{id}"), "--loop", &loop_name])
        .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
        .args(["--connect-timeout", "30"])
        .arg("--run-dir")
        .arg(dir.path().join("b"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let a = wait_output(plant_host, "plant host", Duration::from_secs(120));
    let b = wait_output(service_host, "service host", Duration::from_secs(120));
    let (va, vb) = (json(&a, "plant host"), json(&b, "service host"));
    let errs = format!(
        "plant host:\n{}\nservice host:\n{}",
        String::from_utf8_lossy(&a.stderr),
        String::from_utf8_lossy(&b.stderr)
    );
    assert!(a.status.success() && b.status.success(), "{errs}");
    assert_eq!(va["outcome"], "finished", "{errs}");
    assert_eq!(vb["outcome"], "finished", "{errs}");
    // The learned gain stabilizes the true plant (known here, not to the
    // service host), and the plant settled.
    let rho = true_rho(&vb["learned_gain"]);
    assert!(rho < 1.0, "rho(A0 + B0 L_hat) = {rho}");
    assert_eq!(vb["stabilized"], true, "{errs}");
    let settled = va["plant"]["settled_rms_norm"].as_f64().unwrap();
    assert!(settled < 10.0, "settled RMS {settled}");
    // Per-step latency of every step, the same on both hosts (the service
    // host has it from the telemetry the bridges carried).
    let steps = va["steps"].as_u64().unwrap();
    assert!(steps > 1000, "{steps} steps");
    assert_eq!(va["latency_ns"]["count"].as_u64().unwrap(), steps);
    assert_eq!(
        vb["latency_ns"]["count"], va["latency_ns"]["count"],
        "the service host's telemetry; plant side {}, service side {}",
        va["bridge"]["counters"], vb["bridge"]["counters"]
    );
    assert_eq!(vb["latency_ns"]["p50"], va["latency_ns"]["p50"]);
    // Most steps are answered in time across the bridges (a bound loose
    // enough for a shared 2-vCPU machine under other builds: 7 processes
    // here share 2 cores; BENCHMARKS.md has the quiet-machine figures).
    let misses = va["deadline_misses"].as_u64().unwrap();
    assert!(misses * 4 < steps, "{misses} misses in {steps} steps");
    // Both bridges' counters and the hop timings.
    let ba = &va["bridge"];
    let bb = &vb["bridge"];
    assert_eq!(ba["side"], "plant");
    assert_eq!(bb["side"], "service");
    // The plant side puts every state on zenoh; the service side publishes
    // every one that arrived: a state zenoh lost on a loaded machine (its
    // best-effort express path) is a step the plant counted as missed.
    assert!(
        ba["counters"]["states_forwarded"].as_u64().unwrap() >= steps,
        "{steps} steps; {ba}"
    );
    assert!(
        bb["counters"]["states_forwarded"].as_u64().unwrap() + misses >= steps,
        "{steps} steps, {misses} missed; {bb}"
    );
    assert!(ba["counters"]["inputs_forwarded"].as_u64().unwrap() + misses >= steps);
    assert_eq!(ba["counters"]["dropped_malformed"], 0);
    // The gains reach the plant's host too (reliably), for its fallback:
    // every gain the estimator sent (the exploration episodes, the learned
    // one) was published on both sides.
    let gains = bb["counters"]["gains_forwarded"].as_u64().unwrap();
    assert!(gains >= 2, "{bb}");
    assert_eq!(
        ba["counters"]["gains_forwarded"].as_u64().unwrap(),
        gains,
        "{ba}"
    );
    let away = ba["hops"]["away_ns"]["count"].as_u64().unwrap();
    assert!(away * 10 >= steps * 9, "{away} answered states timed");
    assert!(ba["hops"]["network_ns"]["count"].as_u64().unwrap() * 10 >= steps * 9);
    assert!(bb["hops"]["turnaround_ns"]["count"].as_u64().unwrap() * 10 >= steps * 9);
    // The hops add up: away (network + remote) is within the step latency.
    assert!(
        ba["hops"]["away_ns"]["p50"].as_u64().unwrap() <= va["latency_ns"]["p50"].as_u64().unwrap()
    );
}

struct Procs {
    id: u32,
    loop_name: String,
    port: u16,
    dir: tempfile::TempDir,
}

impl Procs {
    fn report_path(&self, name: &str) -> PathBuf {
        self.dir.path().join(format!("{name}.json"))
    }

    fn report(&self, name: &str) -> Value {
        let text = std::fs::read_to_string(self.report_path(name))
            .unwrap_or_else(|e| panic!("{name} report: {e}"));
        serde_json::from_str(&text).unwrap()
    }

    fn role(&self, role: &str, domain: &str, extra: &[&str]) -> Child {
        let mut cmd = Command::new(bin(&format!("stabilizer-{role}")));
        // The paper's schedule: the kill below is timed into its exploration.
        // Its random gains at sigma 0.3, not 1: through the outage (about 170
        // steps, the restart included) the plant's fallback keeps applying
        // the episode's gain, and the paper's sigma-1 gains (rho up to 2.8
        // on this plant) held that long pass the 1e100 safety bound: a true
        // `diverged`, but not what this test is about.
        cmd.args(["--exploration", "paper", "--sigma", "0.3"])
            .args(["--loop", &self.loop_name, "--domain", domain])
            .args(["--rate-hz", "200", "--settle-steps", "400"])
            .args(["--plant-timeout", "20", "--wait", "event"])
            .args(extra)
            .arg("--report")
            .arg(self.report_path(role))
            .stderr(self.stderr_file(role));
        if role == "estimator" {
            cmd.arg("--state-file")
                .arg(self.dir.path().join("estimator.state.json"));
        }
        cmd.spawn().unwrap()
    }

    fn bridge(&self, side: &str, n: usize) -> Child {
        let (domain, endpoint) = if side == "plant" {
            (format!("a{}", self.id), "--listen")
        } else {
            (format!("b{}", self.id), "--connect")
        };
        Command::new(exe())
            .args(["bridge", "--side", side, "--loop", &self.loop_name])
            .args(["--domain", &domain])
            .args([endpoint, &format!("tcp/127.0.0.1:{}", self.port)])
            .arg("--report")
            .arg(self.report_path(&format!("bridge-{side}{n}")))
            .stderr(self.stderr_file(&format!("bridge-{side}{n}")))
            .spawn()
            .unwrap()
    }

    /// Where a process's stderr goes: read back when it fails.
    fn stderr_file(&self, name: &str) -> std::fs::File {
        std::fs::File::create(self.dir.path().join(format!("{name}.stderr"))).unwrap()
    }

    fn stderr_of(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.path().join(format!("{name}.stderr"))).unwrap_or_default()
    }

    /// Wait (at most 60 s) for `name` to exit successfully; its stderr on failure.
    fn wait_ok(&self, c: &mut Child, name: &str) {
        let end = Instant::now() + Duration::from_secs(60);
        loop {
            if let Some(s) = c.try_wait().unwrap() {
                assert!(
                    s.success(),
                    "{name} exited with {s}; its stderr:\n{}",
                    self.stderr_of(name)
                );
                return;
            }
            assert!(
                Instant::now() < end,
                "{name} did not finish; its stderr:\n{}",
                self.stderr_of(name)
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn sigterm_and_wait(&self, c: &mut Child, name: &str) {
        // SAFETY: a signal to our own child.
        unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        self.wait_ok(c, name);
    }
}

/// Children killed when the test ends, failed or not: a failing test must not
/// leave bridges running (they would hold the test's output pipe open).
struct KillOnDrop(Vec<u32>);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        for pid in &self.0 {
            // SAFETY: SIGKILL to our own (possibly already reaped) child.
            unsafe { libc::kill(*pid as i32, libc::SIGKILL) };
        }
    }
}

#[test]
fn a_bridge_killed_mid_exploration_and_restarted_the_run_finishes_with_the_gap_lost() {
    let id = std::process::id();
    let p = Procs {
        id,
        loop_name: format!("b{id}-kill"),
        port: free_port(),
        dir: tempfile::tempdir().unwrap(),
    };
    let (da, db) = (format!("a{id}"), format!("b{id}"));
    let mut bridge_a = p.bridge("plant", 0);
    let mut plant = p.role("plant", &da, &["--min-subscribers", "1"]);
    let mut est = p.role("estimator", &db, &[]);
    let mut ctl = p.role("controller", &db, &[]);
    let mut bridge_b = p.bridge("service", 0);
    let mut guard = KillOnDrop(
        [&bridge_a, &plant, &est, &ctl, &bridge_b]
            .iter()
            .map(|c| c.id())
            .collect(),
    );
    // The exploration at 200 Hz runs from about step 10 to 210 (1 s): kill
    // the service-side bridge shortly after the states flow.
    let end = Instant::now() + Duration::from_secs(30);
    loop {
        let forwarded = std::fs::read_to_string(p.report_path("bridge-service0"))
            .ok()
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            .and_then(|v| v["counters"]["states_forwarded"].as_u64())
            .unwrap_or(0);
        if forwarded > 0 {
            break;
        }
        assert!(Instant::now() < end, "the states never crossed the bridge");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(250));
    // SAFETY: SIGKILL to our own child.
    unsafe { libc::kill(bridge_b.id() as i32, libc::SIGKILL) };
    let _ = bridge_b.wait();
    std::thread::sleep(Duration::from_millis(400));
    let mut bridge_b = p.bridge("service", 1);
    guard.0.push(bridge_b.id());
    p.wait_ok(&mut plant, "plant");
    p.wait_ok(&mut ctl, "controller");
    p.wait_ok(&mut est, "estimator");
    p.sigterm_and_wait(&mut bridge_b, "bridge-service1");
    p.sigterm_and_wait(&mut bridge_a, "bridge-plant0");

    let pl = p.report("plant");
    assert_eq!(pl["outcome"], "finished", "{pl}");
    assert!(
        pl["switch_step"].as_u64().is_some(),
        "the learned gain was applied"
    );
    let settled = pl["settled_rms_norm"].as_f64().unwrap();
    assert!(
        settled < 10.0,
        "settled RMS {settled}; plant {pl}; estimator {}",
        p.report("estimator")
    );
    // The plant applied its miss policy through the gap (at 200 Hz the
    // 400 ms without a bridge are 80 steps).
    assert!(pl["deadline_misses"].as_u64().unwrap() >= 40, "{pl}");
    let e = p.report("estimator");
    assert_eq!(e["outcome"], "finished", "{e}");
    assert!(
        e["lost_samples"].as_u64().unwrap() >= 40,
        "the gap is reported as lost samples: {e}"
    );
    assert!(e["estimated_rho"].as_f64().unwrap() < 1.0);
    assert!(true_rho(&e["learned_gain"]) < 1.0);
    let c = p.report("controller");
    assert_eq!(c["outcome"], "finished", "{c}");
    assert!(c["plant_silences"].as_u64().unwrap() >= 1, "{c}");
    // The killed bridge left its counters (rewritten every 500 ms); the
    // new one carried the rest of the run; the plant side saw it go and come.
    let killed = p.report("bridge-service0");
    assert_eq!(killed["status"], "running", "it never stopped cleanly");
    let new = p.report("bridge-service1");
    assert_eq!(new["status"], "stopped");
    assert!(new["counters"]["states_forwarded"].as_u64().unwrap() > 400);
    let ba = p.report("bridge-plant0");
    assert!(ba["counters"]["remote_lost"].as_u64().unwrap() >= 1, "{ba}");
    assert!(
        ba["counters"]["remote_returned"].as_u64().unwrap() >= 1,
        "{ba}"
    );
    assert!(
        ba["counters"]["dropped_no_remote"].as_u64().unwrap() > 0,
        "states put while no service side was there are counted: {ba}"
    );
}

#[test]
fn domains_isolate_nothing_of_one_is_visible_in_another_without_a_bridge() {
    let id = std::process::id();
    let loop_name = format!("b{id}-iso");
    let dir = tempfile::tempdir().unwrap();
    let (da, db) = (format!("a{id}"), format!("b{id}"));
    let start = |role: &str, domain: &str| {
        Command::new(bin(&format!("stabilizer-{role}")))
            .args(["--loop", &loop_name, "--domain", domain])
            .args(["--connect-timeout", "3", "--plant-timeout", "3"])
            .arg("--report")
            .arg(dir.path().join(format!("{role}.json")))
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let plant = start("plant", &da);
    let ctl = start("controller", &db);
    let est = start("estimator", &db);
    // While they wait: the test process, in domain A, sees the plant's
    // node and services and nothing of B; B's processes see no plant.
    std::thread::sleep(Duration::from_millis(1000));
    stabilizer::transport::set_domain(Some(&da)).unwrap();
    let nodes = stabilizer::transport::live_nodes(&loop_name);
    assert_eq!(
        nodes,
        vec![format!("stabilizer-{loop_name}-plant")],
        "domain A holds the plant only"
    );
    let t = stabilizer::transport::Transport::open_as(&loop_name, "monitor").unwrap();
    assert_eq!(t.state_publishers(), 1, "the plant's state publisher");
    assert_eq!(t.state_subscribers(), 0, "no controller or estimator of B");
    assert_eq!(t.gain_publishers(), 0, "no estimator of B");
    drop(t);
    let p = wait_output(plant, "plant", Duration::from_secs(30));
    let c = wait_output(ctl, "controller", Duration::from_secs(30));
    let e = wait_output(est, "estimator", Duration::from_secs(30));
    // Each side gave up waiting for the other, with a message saying so.
    assert!(!p.status.success(), "the plant never found its peers");
    let perr = String::from_utf8_lossy(&p.stderr);
    assert!(
        perr.contains("subscriber") || perr.contains("controller"),
        "{perr}"
    );
    for (o, what) in [(&c, "controller"), (&e, "estimator")] {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() || !err.contains("ticking"),
            "the {what} never saw a plant: {err}"
        );
    }
    // A real-plant step never crossed: no report claims steps.
    if let Ok(text) = std::fs::read_to_string(dir.path().join("plant.json")) {
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["steps"], 0, "{v}");
    }
}

/// The flags are checked before anything starts, with a message that says
/// what to do.
#[test]
fn bridge_and_domain_flags_are_checked() {
    let out = Command::new(exe())
        .args(["bridge", "--side", "plant", "--loop", "x"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--listen") && err.contains("--connect"),
        "{err}"
    );
    let out = Command::new(exe())
        .args(["run", "--domain", "bad_name"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("domain") && err.contains("A-Z a-z 0-9 -"),
        "{err}"
    );
    let out = Command::new(exe())
        .args(["bridge", "--side", "nowhere", "--listen", "tcp/127.0.0.1:1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("service"));
}
