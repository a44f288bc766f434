//! Runs the latency bench in quick mode as a subprocess
//! (`cargo bench --bench latency -- --quick --no-plot --out TMP`) and checks
//! that its table has every row, pinned and unpinned, with finite numbers
//! only. No timing thresholds: the numbers depend on the machine.
//!
//! The bench spawns spinning processes pinned to CPUs 0 and 1, so it must
//! not share the machine with other live tests: this file holds one test,
//! and the project runs `cargo test --release -- --test-threads=1` (test
//! binaries run one after another). Set STABILIZER_SKIP_LATENCY_BENCH=1 to
//! skip it.

use std::io::Read;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const TABLE_BEGIN: &str = "== latency table ==";
const TABLE_END: &str = "== end of latency table ==";
/// Generous: may include building the bench target (quick mode itself
/// runs in under a minute).
const TIMEOUT: Duration = Duration::from_secs(1200);

fn expected_rows() -> Vec<(String, usize)> {
    let mut v: Vec<(String, usize)> = vec![
        ("shm floor (1 cache line)".into(), 0),
        ("shm floor paced 1kHz".into(), 0),
        ("iox2 bare paced 1kHz".into(), 19),
    ];
    for w in ["spin", "event", "adaptive"] {
        v.push((format!("iox2 loop {w} 1kHz"), 3));
    }
    for p in [3, 64, 1024, 16384] {
        for t in ["uds blocking", "tcp blocking", "iox2 slice spin"] {
            v.push((t.into(), p));
        }
    }
    for w in ["spin", "event", "adaptive"] {
        for r in [1, 10] {
            v.push((format!("tick jitter {w} {r}kHz"), 3));
        }
    }
    for c in [
        "kernel u=Lx glam DMat4",
        "kernel u=Lx dense loop",
        "kernel u=Lx nalgebra DMatrix",
        "kernel u=Lx nalgebra SMatrix",
        "lstsq OnlineLs::add_row",
        "dare solve (paper p=3)",
        "Learner::finish k=4 T=200",
        "poll: Subscriber::receive (empty)",
        "poll: Transport::stop_requested",
        "poll: Transport::state_publishers",
        "poll: gain receive (empty)",
        "gain switch (estimator)",
        "gain apply (first input)",
    ] {
        v.push((c.into(), 3));
    }
    v
}

/// `cargo bench` with the features of this build: without them cargo
/// would relink the role binaries the later tests run (without zenoh),
/// minutes of compiling in the middle of the suite.
fn bench_features() -> &'static [&'static str] {
    if cfg!(feature = "zenoh") {
        &["--features", "zenoh"]
    } else {
        &[]
    }
}

struct Parsed {
    name: String,
    pinned: bool,
    p: usize,
    values: Vec<f64>,
}

/// `name words... pinned p p50 p90 p99 p99.9 max ratio`.
fn parse_row(line: &str) -> Result<Parsed, String> {
    let t: Vec<&str> = line.split_whitespace().collect();
    if t.len() < 9 {
        return Err(format!("too few columns: `{line}`"));
    }
    let n = t.len();
    let values: Vec<f64> = t[n - 6..]
        .iter()
        .map(|s| {
            s.parse::<f64>()
                .map_err(|_| format!("`{s}` is not a number in `{line}`"))
        })
        .collect::<Result<_, _>>()?;
    let p = t[n - 7]
        .parse::<usize>()
        .map_err(|_| format!("bad p in `{line}`"))?;
    let pinned = match t[n - 8] {
        "yes" => true,
        "no" => false,
        other => return Err(format!("bad pinned `{other}` in `{line}`")),
    };
    Ok(Parsed {
        name: t[..n - 8].join(" "),
        pinned,
        p,
        values,
    })
}

#[test]
fn quick_latency_bench_prints_every_row_with_finite_numbers() {
    if std::env::var_os("STABILIZER_SKIP_LATENCY_BENCH").is_some_and(|v| v != "0") {
        eprintln!("skipped: STABILIZER_SKIP_LATENCY_BENCH is set");
        return;
    }
    let out = tempfile::tempdir().expect("temporary directory");
    let mut child = Command::new(env!("CARGO"))
        .args(["bench", "--bench", "latency"])
        .args(bench_features())
        .args(["--", "--quick", "--no-plot", "--out"])
        .arg(out.path())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("STABILIZER_BENCH_QUICK")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cannot run cargo bench");
    let mut so = child.stdout.take().expect("stdout");
    let mut se = child.stderr.take().expect("stderr");
    let t_out = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = so.read_to_string(&mut s);
        s
    });
    let t_err = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = se.read_to_string(&mut s);
        s
    });
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait for cargo bench") {
            break Some(s);
        }
        if start.elapsed() > TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let stdout = t_out.join().unwrap_or_default();
    let stderr = t_err.join().unwrap_or_default();
    let context = || {
        format!(
            "--- stdout ---\n{stdout}\n--- stderr (tail) ---\n{}",
            tail(&stderr, 40)
        )
    };
    let status = status.unwrap_or_else(|| {
        panic!(
            "the quick bench did not finish within {TIMEOUT:?}\n{}",
            context()
        )
    });
    assert!(
        status.success(),
        "cargo bench --bench latency -- --quick failed: {status}\n{}",
        context()
    );

    let begin = stdout
        .find(TABLE_BEGIN)
        .unwrap_or_else(|| panic!("no table start\n{}", context()));
    let end = stdout
        .find(TABLE_END)
        .unwrap_or_else(|| panic!("no table end\n{}", context()));
    let table = &stdout[begin + TABLE_BEGIN.len()..end];
    let mut rows = Vec::new();
    for line in table.lines().map(str::trim).filter(|l| !l.is_empty()) {
        if line.starts_with('(') || line.starts_with("row ") {
            continue; // legend and column header
        }
        let r = parse_row(line).unwrap_or_else(|e| panic!("{e}\n{}", context()));
        for v in &r.values {
            assert!(
                v.is_finite() && *v >= 0.0,
                "row `{line}` has a non-finite or negative number\n{}",
                context()
            );
        }
        rows.push(r);
    }
    for (name, p) in expected_rows() {
        for pinned in [true, false] {
            let n = rows
                .iter()
                .filter(|r| r.name == name && r.p == p && r.pinned == pinned)
                .count();
            assert_eq!(
                n,
                1,
                "row `{name}` p = {p} pinned = {pinned} appears {n} times (expected once)\n{}",
                context()
            );
        }
    }
    // The loop by plant size: pinned only, one row per size.
    let sizes = [3, 64, 512];
    for p in sizes {
        let n = rows
            .iter()
            .filter(|r| r.name == "iox2 loop adaptive 1kHz (by size)" && r.p == p && r.pinned)
            .count();
        assert_eq!(
            n,
            1,
            "the p = {p} size row appears {n} times\n{}",
            context()
        );
    }
    assert!(
        stdout.contains("iox2 loop by plant size"),
        "the size summary is printed\n{}",
        context()
    );
    assert_eq!(
        rows.len(),
        2 * expected_rows().len() + sizes.len(),
        "unexpected extra rows\n{}",
        context()
    );
    assert!(
        stdout.contains("loop / bare iceoryx2 paced at 1 kHz"),
        "no overhead ratios against the paced bare iceoryx2 baseline\n{}",
        context()
    );
    assert!(
        stdout.contains("highest rate with zero deadline misses"),
        "no rates section\n{}",
        context()
    );
    assert!(
        stdout.contains("targets:"),
        "no targets line\n{}",
        context()
    );

    let csv = std::fs::read_to_string(out.path().join("latency.csv")).expect("latency.csv written");
    assert_eq!(
        csv.lines().count(),
        1 + rows.len(),
        "latency.csv has one line per row plus a header"
    );
}

fn tail(s: &str, n: usize) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}
