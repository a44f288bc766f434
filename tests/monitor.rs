//! `stabilizer monitor` with real parts: a real run, the monitor attached
//! (by `run --monitor`, and on its own to a running loop), its UDP feed
//! received on a real socket and checked against the run's own record.
//! The page in a real browser is tests/browser/test_monitor_page.py.

mod support;

use std::collections::HashMap;
use std::net::UdpSocket;
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::Value;

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_stabilizer")
}

/// Receives datagrams on 127.0.0.1 until told to stop; every one parsed
/// as a JSON array of rows.
struct Sink {
    addr: String,
    rows: Arc<Mutex<Vec<Value>>>,
    datagrams: Arc<Mutex<u64>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Sink {
    fn start() -> Sink {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(50)))
            .unwrap();
        let addr = sock.local_addr().unwrap().to_string();
        let rows = Arc::new(Mutex::new(Vec::new()));
        let datagrams = Arc::new(Mutex::new(0));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (r, d, s) = (rows.clone(), datagrams.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut buf = vec![0u8; 65_536];
            while !s.load(std::sync::atomic::Ordering::SeqCst) {
                if let Ok(n) = sock.recv(&mut buf) {
                    let v: Vec<Value> = serde_json::from_slice(&buf[..n])
                        .expect("every datagram is one JSON array");
                    *d.lock().unwrap() += 1;
                    r.lock().unwrap().extend(v);
                }
            }
        });
        Sink {
            addr,
            rows,
            datagrams,
            stop,
            thread: Some(thread),
        }
    }

    fn finish(mut self) -> (Vec<Value>, u64) {
        // What is still in the socket's buffer, then stop.
        std::thread::sleep(Duration::from_millis(200));
        self.stop.store(true, std::sync::atomic::Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
        let rows = std::mem::take(&mut *self.rows.lock().unwrap());
        (rows, *self.datagrams.lock().unwrap())
    }
}

/// The record CSV by step: (x, u, latency_ns, missed).
fn read_record(path: &std::path::Path) -> HashMap<u64, (Vec<f64>, Vec<f64>, u64, bool)> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let xs: Vec<usize> = (0..)
        .map_while(|i| header.iter().position(|h| *h == format!("x{i}")))
        .collect();
    let us: Vec<usize> = (0..)
        .map_while(|i| header.iter().position(|h| *h == format!("u{i}")))
        .collect();
    let (step, lat, missed) = (col("step"), col("latency_ns"), col("missed"));
    lines
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            let f = |i: &usize| c[*i].parse::<f64>().unwrap();
            (
                c[step].parse().unwrap(),
                (
                    xs.iter().map(f).collect(),
                    us.iter().map(f).collect(),
                    c[lat].parse().unwrap(),
                    c[missed] != "0",
                ),
            )
        })
        .collect()
}

#[test]
fn run_monitor_sends_every_step_to_plotjuggler_exactly_as_the_record_has_it() {
    let sink = Sink::start();
    let dir = tempfile::tempdir().unwrap();
    let record = dir.path().join("record.csv");
    let (v, stderr) = support::run_default(
        "mon-udp",
        &[
            "--monitor",
            "--monitor-udp",
            &sink.addr,
            "--record",
            record.to_str().unwrap(),
        ],
    );
    let (rows, datagrams) = sink.finish();
    assert_eq!(v["outcome"], "finished", "{stderr}");
    let steps = v["steps"].as_u64().unwrap();
    let m = &v["monitor"];
    assert_eq!(m["outcome"], "ended", "the monitor ends with the run: {m}");
    // The launcher's plant waited for the monitor: it saw the run from step 0.
    assert_eq!(m["counts"]["first_state_step"], 0, "{m}");
    assert_eq!(m["counts"]["states_missed_by_monitor"], 0, "{m}");
    assert_eq!(m["datagrams_failed"], 0, "{m}");
    assert_eq!(m["datagrams_sent"].as_u64().unwrap(), datagrams, "{m}");
    // Batches, not a datagram per step: at 1 kHz and 25 ms, about 25 rows each.
    assert!(
        datagrams * 5 < steps,
        "{datagrams} datagrams for {steps} steps"
    );
    let rec = read_record(&record);
    assert_eq!(rows.len() as u64, steps, "one row per step");
    let mut with_u = 0;
    let mut prev_t = f64::NEG_INFINITY;
    for (i, row) in rows.iter().enumerate() {
        let s = row["step"].as_u64().unwrap();
        assert_eq!(s, i as u64, "rows come in step order");
        let t = row["t"].as_f64().unwrap();
        assert!(t > prev_t, "the loop's own time stamps each row");
        prev_t = t;
        let (x, u, lat, missed) = &rec[&s];
        for (j, xj) in x.iter().enumerate() {
            assert_eq!(row[format!("x{j}")].as_f64().unwrap(), *xj, "step {s} x{j}");
        }
        let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((row["norm"].as_f64().unwrap() - norm).abs() <= 1e-12 * norm.max(1.0));
        // The telemetry's miss, and latency (of a step answered in time:
        // the record has none for a missed one), as the plant recorded them.
        assert_eq!(row["missed"].as_u64().unwrap() == 1, *missed, "step {s}");
        if !missed {
            let l = row["latency_us"].as_f64().unwrap();
            assert_eq!((l * 1000.0).round() as u64, *lat, "step {s} latency");
        }
        // The controller's input is the applied one when it came in time.
        if !missed && row.get("u0").is_some() {
            with_u += 1;
            for (j, uj) in u.iter().enumerate() {
                assert_eq!(row[format!("u{j}")].as_f64().unwrap(), *uj, "step {s} u{j}");
            }
        }
    }
    assert!(
        with_u * 10 >= steps * 9,
        "{with_u} of {steps} rows have the input"
    );
    // The learner's side: the phase reaches learned, with its gain kind.
    let last = rows.last().unwrap();
    assert_eq!(last["phase"], 3, "learned: {last}");
    assert_eq!(last["gain_kind"], 1, "{last}");
    assert!(last["estimated_rho"].as_f64().unwrap() < 1.0);
    assert_eq!(m["verdict"], v["settle"]["verdict"], "{m}");
}

#[test]
fn a_monitor_attached_to_a_running_loop_says_what_it_missed_and_never_stops_the_run() {
    let sink = Sink::start();
    let dir = tempfile::tempdir().unwrap();
    let name = format!("t{}-mon-late", std::process::id());
    let run = Command::new(exe())
        .args(["run", "--json", "--loop", &name, "--rate-hz", "500"])
        .args(["--wait", "event", "--settle-steps", "1500"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(800));
    let report = dir.path().join("monitor.json");
    let mut mon = Command::new(exe())
        .args([
            "monitor", "--loop", &name, "--udp", &sink.addr, "--wait-s", "20",
        ])
        .arg("--report")
        .arg(&report)
        .spawn()
        .unwrap();
    // Killed mid-run: the loop must not notice.
    std::thread::sleep(Duration::from_millis(1200));
    let _ = mon.kill();
    let _ = mon.wait();
    // A second one, until the end.
    let mut mon = Command::new(exe())
        .args([
            "monitor", "--loop", &name, "--udp", &sink.addr, "--wait-s", "20",
        ])
        .arg("--report")
        .arg(&report)
        .spawn()
        .unwrap();
    let out = run.wait_with_output().unwrap();
    let status = mon.wait().unwrap();
    let (rows, _) = sink.finish();
    let v: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!("{e}: {}", String::from_utf8_lossy(&out.stderr));
    });
    assert_eq!(v["outcome"], "finished");
    assert_eq!(
        v["stabilized"],
        true,
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(status.success(), "the monitor ended with the run");
    let m: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(m["outcome"], "ended", "{m}");
    let first = m["counts"]["first_state_step"].as_u64().unwrap();
    assert!(first > 0, "it came late and says from where: {m}");
    let steps = v["steps"].as_u64().unwrap();
    // From its first step on it saw every state (it says when it did not).
    assert_eq!(
        m["counts"]["states"].as_u64().unwrap()
            + m["counts"]["states_missed_by_monitor"].as_u64().unwrap(),
        steps - first,
        "{m}"
    );
    assert!(!rows.is_empty());
}
