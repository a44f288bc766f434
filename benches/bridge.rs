//! The live loop across a bridge pair (two iceoryx2 domains joined by
//! `stabilizer bridge` over zenoh on loopback TCP) against the same loop in
//! one domain, side by side in one run: step latency p50/p99/p99.9 and
//! deadline misses per rate, and the highest rate of each with < 0.1 %
//! misses. Needs the `zenoh` feature:
//!
//! `cargo bench --bench bridge --features zenoh` (about 3 minutes: 10 s
//! of steps per rate and row;
//! `-- --rates 200,500` to choose the rates, `-- --wait event` the wait
//! strategy, default adaptive, `-- --zenoh-config FILE` a zenoh
//! configuration for the bridges and bare zenoh alike). Results: BENCHMARKS.md, "Across a bridge pair".

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde_json::Value;

fn bin_dir() -> PathBuf {
    // target/release/deps/bridge-HASH -> target/release
    let exe = std::env::current_exe().expect("the bench's own path");
    exe.parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .expect("target/release")
}

struct Row {
    p50: u64,
    p99: u64,
    p999: u64,
    steps: u64,
    misses: u64,
    network_p50: Option<u64>,
}

fn row(v: &Value, bridge: Option<&Value>) -> Option<Row> {
    let l = &v["latency_ns"];
    Some(Row {
        p50: l["p50"].as_u64()?,
        p99: l["p99"].as_u64()?,
        p999: l["p999"].as_u64()?,
        steps: v["steps"].as_u64()?,
        misses: v["deadline_misses"].as_u64()?,
        network_p50: bridge.and_then(|b| b["hops"]["network_ns"]["p50"].as_u64()),
    })
}

fn run(args: &[String]) -> Option<Value> {
    let out = Command::new(bin_dir().join("stabilizer"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .output()
        .ok()?;
    serde_json::from_slice(&out.stdout).ok()
}

fn common(rate: u32, wait: &str, tag: &str) -> Vec<String> {
    // 10 s of steps at every rate (10 000 at 1 kHz, the run).
    let settle = (10 * rate).max(2500);
    [
        "run",
        "--json",
        "--rate-hz",
        &rate.to_string(),
        "--wait",
        wait,
        "--settle-steps",
        &settle.to_string(),
        "--loop",
        &format!("bench{}-{tag}-{rate}", std::process::id()),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn one_domain(rate: u32, wait: &str) -> Option<Row> {
    let v = run(&common(rate, wait, "one"))?;
    row(&v, None)
}

/// `zenoh`: the bench's `--zenoh-config FILE` as arguments (empty: the
/// built-in configuration), given to both bridges.
fn bridged(rate: u32, wait: &str, port: u16, zenoh: &[String]) -> Option<Row> {
    let id = std::process::id();
    let mut a = common(rate, wait, "two");
    a.extend([
        "--domain".to_string(),
        format!("ba{id}"),
        "--learner".into(),
        "remote".into(),
        "--listen".into(),
        format!("tcp/127.0.0.1:{port}"),
    ]);
    let mut b = common(rate, wait, "two");
    b.extend([
        "--domain".to_string(),
        format!("bb{id}"),
        "--plant".into(),
        "remote".into(),
        "--connect".into(),
        format!("tcp/127.0.0.1:{port}"),
    ]);
    a.extend_from_slice(zenoh);
    b.extend_from_slice(zenoh);
    let service = std::thread::spawn(move || run(&b));
    let plant = run(&a)?;
    let _ = service.join();
    row(&plant, Some(&plant["bridge"]))
}

/// Bare zenoh's round trip with the bridge's settings (`stabilizer
/// zenoh-ping`, two processes over the same loopback TCP), paced at
/// `rate` (0: back to back): (p50, p99, fraction over 1 ms).
/// `zenoh`: as for [`bridged`], given to both zenoh-ping sides.
fn bare_zenoh(rate: u32, count: usize, port: u16, zenoh: &[String]) -> Option<(u64, u64, f64)> {
    let bin = bin_dir().join("stabilizer");
    let key = format!("zp{}-{rate}", std::process::id());
    let mut pong = Command::new(&bin)
        .args(["zenoh-ping", "--side", "pong", "--loop", &key])
        // The bridges' priority under `--rt` (the default where permitted).
        .args(["--rt-priority", "81"])
        .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
        .args(zenoh)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .ok()?;
    let out = Command::new(&bin)
        .args(["zenoh-ping", "--side", "ping", "--loop", &key])
        .args(["--rt-priority", "81"])
        .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
        .args(zenoh)
        .args([
            "--count",
            &count.to_string(),
            "--rate-hz",
            &rate.to_string(),
        ])
        .stderr(Stdio::null())
        .output()
        .ok();
    let _ = pong.kill();
    let _ = pong.wait();
    let v: Value = serde_json::from_slice(&out?.stdout).ok()?;
    let n = v["count"].as_u64()?.max(1) as f64;
    Some((
        v["p50_ns"].as_u64()?,
        v["p99_ns"].as_u64()?,
        v["over_1ms"].as_u64()? as f64 / n,
    ))
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1e3)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let get = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let rates: Vec<u32> = get("--rates")
        .unwrap_or_else(|| "200,500,1000,2000".into())
        .split(',')
        .filter_map(|s| s.parse().ok())
        .collect();
    let wait = get("--wait").unwrap_or_else(|| "adaptive".into());
    // The same session configuration for the bridges and bare zenoh.
    let zenoh: Vec<String> = get("--zenoh-config")
        .map(|f| vec!["--zenoh-config".into(), f])
        .unwrap_or_default();
    println!(
        "# live loop, one iceoryx2 domain vs two domains joined by a zenoh bridge pair over 127.0.0.1 TCP (wait {wait})"
    );
    println!(
        "| rate Hz | one domain p50 / p99 / p99.9 us | misses | bridged p50 / p99 / p99.9 us | misses | bridged network RTT p50 us | p50 ratio |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let mut best = (None, None);
    let mut zenoh_rows = Vec::new();
    let base_port = 27000 + (std::process::id() % 1000) as u16 * 16;
    let b2b = bare_zenoh(0, 3000, base_port + 15, &zenoh);
    for (i, &rate) in rates.iter().enumerate() {
        let one = one_domain(rate, &wait);
        let port = base_port + i as u16;
        let two = bridged(rate, &wait, port, &zenoh);
        // Bare zenoh paced at the same rate, as many round trips as the
        // bridged run had steps, right after it.
        let steps = two.as_ref().map_or(3000, |r| r.steps as usize);
        let zen = bare_zenoh(rate, steps, base_port + 8 + i as u16, &zenoh);
        zenoh_rows.push((
            rate,
            one.as_ref().map(|r| r.p50),
            two.as_ref().map(|r| (r.p50, r.misses, r.steps)),
            zen,
        ));
        let cell = |r: &Option<Row>| match r {
            Some(r) => (
                format!("{} / {} / {}", us(r.p50), us(r.p99), us(r.p999)),
                format!(
                    "{} of {} ({:.2} %)",
                    r.misses,
                    r.steps,
                    100.0 * r.misses as f64 / r.steps.max(1) as f64
                ),
            ),
            None => ("failed".into(), "-".into()),
        };
        let (l1, m1) = cell(&one);
        let (l2, m2) = cell(&two);
        let ratio = match (&one, &two) {
            (Some(a), Some(b)) => format!("{:.1}x", b.p50 as f64 / a.p50.max(1) as f64),
            _ => "-".into(),
        };
        let net = two
            .as_ref()
            .and_then(|r| r.network_p50)
            .map(us)
            .unwrap_or_else(|| "-".into());
        println!("| {rate} | {l1} | {m1} | {l2} | {m2} | {net} | {ratio} |");
        let ok = |r: &Option<Row>| r.as_ref().is_some_and(|r| r.misses * 1000 < r.steps);
        if ok(&one) {
            best.0 = Some(rate);
        }
        if ok(&two) {
            best.1 = Some(rate);
        }
    }
    println!();
    match b2b {
        Some((p50, p99, _)) => println!(
            "# bare zenoh (stabilizer zenoh-ping: the bridge's session, publisher settings and SCHED_FIFO priority 81, two processes, 127.0.0.1 TCP, 80-byte payload), back to back: p50 {} us, p99 {} us",
            us(p50),
            us(p99)
        ),
        None => println!("# bare zenoh back to back: failed"),
    }
    println!(
        "| rate Hz | bare zenoh paced RTT p50 / p99 us | zenoh RTTs over 1 ms | one domain p50 + zenoh p50 us | bridged p50 us | bridged / (one domain + zenoh) (target <= 1.3) | bridged misses | misses - zenoh over 1 ms (target <= 0.5 %) |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for (rate, one, two, zen) in zenoh_rows {
        let (Some(one), Some((b50, misses, steps)), Some((z50, z99, over))) = (one, two, zen)
        else {
            println!("| {rate} | failed | - | - | - | - | - | - |");
            continue;
        };
        let miss = misses as f64 / steps.max(1) as f64;
        println!(
            "| {rate} | {} / {} | {:.2} % | {} | {} | {:.2}x | {:.2} % | {:+.2} % |",
            us(z50),
            us(z99),
            100.0 * over,
            us(one + z50),
            us(b50),
            b50 as f64 / (one + z50).max(1) as f64,
            100.0 * miss,
            100.0 * (miss - over)
        );
    }
    let show = |b: Option<u32>| b.map_or("none of those tried".to_string(), |r| format!("{r} Hz"));
    println!(
        "highest rate with < 0.1 % misses: one domain {}, bridged {}",
        show(best.0),
        show(best.1)
    );
}
