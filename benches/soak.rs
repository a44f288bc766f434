//! Soak run: back-to-back live runs (`stabilizer run --restart-on-crash`)
//! at 1 kHz for 10 minutes while a random process of the loop (plant,
//! controller or estimator) is killed with SIGKILL every 30 seconds.
//! Reports runs, steps, deadline misses, restarts, and whether every
//! episode of every run was fitted.
//!
//! `cargo bench --bench soak` (10 min); `cargo bench --bench soak -- --quick`
//! or `STABILIZER_BENCH_QUICK=1` (1 min, a kill every 10 s).

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

fn stabilizer() -> PathBuf {
    let mut p = std::env::current_exe().expect("bench path");
    p.pop();
    if p.ends_with("deps") {
        p.pop();
    }
    p.join("stabilizer")
}

/// Pids whose command line has both needles.
fn pids_with(a: &str, b: &str) -> Vec<i32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if cmd.contains(a) && cmd.contains(b) {
            out.push(pid);
        }
    }
    out
}

fn main() {
    let quick =
        std::env::args().any(|a| a == "--quick") || std::env::var("STABILIZER_BENCH_QUICK").is_ok();
    let (total, every) = if quick {
        (Duration::from_secs(60), Duration::from_secs(10))
    } else {
        (Duration::from_secs(600), Duration::from_secs(30))
    };
    let bin = stabilizer();
    assert!(
        bin.is_file(),
        "build first: cargo build --release ({} missing)",
        bin.display()
    );
    let base = std::env::temp_dir().join(format!("stabilizer-soak-{}", std::process::id()));
    let done = Arc::new(AtomicBool::new(false));
    let kills = Arc::new(Mutex::new(Vec::<(u64, &'static str)>::new()));
    let start = Instant::now();
    let killer = {
        let (done, kills, base) = (done.clone(), kills.clone(), base.clone());
        std::thread::spawn(move || {
            let roles = ["plant", "controller", "estimator"];
            let mut n = 0usize;
            while !done.load(Ordering::SeqCst) {
                std::thread::sleep(every);
                if done.load(Ordering::SeqCst) {
                    break;
                }
                let role = roles[(n * 7 + (start.elapsed().as_millis() as usize)) % 3];
                n += 1;
                let victims =
                    pids_with(&format!("stabilizer-{role}"), base.to_str().unwrap_or("-"));
                if let Some(&pid) = victims.first() {
                    // SAFETY: SIGKILL to a child of our own launcher.
                    unsafe { libc::kill(pid, libc::SIGKILL) };
                    kills
                        .lock()
                        .unwrap()
                        .push((start.elapsed().as_millis() as u64, role));
                    eprintln!(
                        "[soak] {:>6.1} s: killed the {role} (pid {pid})",
                        start.elapsed().as_secs_f64()
                    );
                }
            }
        })
    };
    let mut runs: Vec<Value> = Vec::new();
    let mut i = 0;
    while start.elapsed() < total {
        let run_dir = base.join(format!("run{i}"));
        let out = Command::new(&bin)
            .args([
                "run",
                "--json",
                "--restart-on-crash",
                "--loop",
                "soak",
                "--rate-hz",
                "1000",
                "--settle-steps",
                "2000",
            ])
            .arg("--run-dir")
            .arg(&run_dir)
            .stderr(Stdio::null())
            .output()
            .expect("stabilizer run");
        match serde_json::from_slice::<Value>(&out.stdout) {
            Ok(v) => runs.push(v),
            Err(e) => eprintln!("[soak] run {i}: no report ({e})"),
        }
        i += 1;
    }
    done.store(true, Ordering::SeqCst);
    let _ = killer.join();
    let _ = std::fs::remove_dir_all(&base);

    let n = runs.len();
    let get = |v: &Value, k: &str| v[k].as_u64().unwrap_or(0);
    let finished = runs.iter().filter(|v| v["outcome"] == "finished").count();
    let stabilized = runs.iter().filter(|v| v["stabilized"] == true).count();
    let steps: u64 = runs.iter().map(|v| get(v, "steps")).sum();
    let misses: u64 = runs.iter().map(|v| get(v, "deadline_misses")).sum();
    let lost: u64 = runs.iter().map(|v| get(v, "lost_samples")).sum();
    let off: u64 = runs.iter().map(|v| get(v, "off_schedule_pairs")).sum();
    let restarts: usize = runs
        .iter()
        .map(|v| v["restarts"].as_array().map_or(0, Vec::len))
        .sum();
    let all_fitted = runs
        .iter()
        .filter(|v| {
            v["estimator"]["skipped_episodes"]
                .as_array()
                .is_some_and(|s| s.is_empty())
        })
        .count();
    let kills = kills.lock().unwrap().clone();
    println!(
        "soak: {:.0} s at 1 kHz, a random process killed every {} s",
        total.as_secs_f64(),
        every.as_secs()
    );
    println!("  runs                  {n} ({finished} finished, {stabilized} stabilized)");
    println!("  steps                 {steps}");
    println!(
        "  deadline misses       {misses} ({:.4}% of steps)",
        100.0 * misses as f64 / steps.max(1) as f64
    );
    println!("  kills / restarts      {} / {restarts}", kills.len());
    println!("  lost samples          {lost}; pairs off schedule (not fitted) {off}");
    println!("  runs with every episode fitted: {all_fitted} of {n}");
    for v in runs
        .iter()
        .filter(|v| v["outcome"] != "finished" || v["stabilized"] != true)
    {
        println!(
            "  not finished or not stabilized: outcome {}, restarts {}, stop reason {}",
            v["outcome"], v["restarts"], v["stop_reason"]
        );
    }
}
