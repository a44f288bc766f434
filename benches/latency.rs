//! Latency of the live loop against its physical floor and against the
//! alternatives, in one run and one table.
//!
//! `cargo bench --bench latency` (full: about 15 minutes) or
//! `cargo bench --bench latency -- --quick` (or STABILIZER_BENCH_QUICK=1;
//! under a minute). Other flags: `--no-plot`, `--out DIR` (default
//! target/latency), `--only a,b` (sections: noise, floor, sockets, live,
//! attribution, trials, monitor, sizes, rates, compute, gain). Results and the targets: BENCHMARKS.md, "## Latency".
//!
//! Rows (each pinned, two processes on CPUs 0 and 1, and unpinned):
//! - shm floor: two processes ping-pong a sequence number through one cache
//!   line of a /dev/shm mapping, both spinning;
//! - shm floor paced 1kHz: the floor under the loop's tick pattern;
//! - iox2 bare paced 1kHz: bare iceoryx2 ping-pong of the loop's 184-byte
//!   payload, paced like the plant (sleep, spin to the tick, one round
//!   trip): the loop rows are also printed as ratios to it;
//! - iox2 loop WAIT: the real stabilizer-plant and stabilizer-controller at
//!   1 kHz; the plant's latency_ns (x published -> u received, every step:
//!   late inputs at their true arrival, unanswered ones at the deadline);
//! - uds / tcp blocking and iox2 slice spin: a 32-byte header plus p f64
//!   and a reply of the same size, for p = 3, 64, 1024, 16384;
//! - tick jitter: the plant's actual minus scheduled tick time;
//! - compute per step and the gain switch of the live learning loop.
//!
//! Then the highest rate each wait strategy sustains without a deadline
//! miss, and the targets (full mode) as PASS / MISS lines.
//! Writes target/latency/latency.csv, rates.csv and latency_cdf.png.

#[path = "latency/attribution.rs"]
mod attribution;
#[path = "latency/common.rs"]
mod common;
#[path = "latency/compute.rs"]
mod compute;
#[path = "latency/live.rs"]
mod live;
#[path = "latency/noise.rs"]
mod noise;
#[path = "latency/output.rs"]
mod output;
#[path = "latency/transports.rs"]
mod transports;

use std::path::PathBuf;
use std::time::Instant;

use common::{Hist, Row, progress, scratch_dir, set_affinity};
use live::{Live, LiveKey, STRATEGIES};
use transports::SockKind;

struct Opts {
    quick: bool,
    plot: bool,
    out: PathBuf,
    only: Option<Vec<String>>,
}

impl Opts {
    fn wants(&self, section: &str) -> bool {
        self.only
            .as_ref()
            .is_none_or(|o| o.iter().any(|s| s == section))
    }
}

fn parse_args(args: &[String]) -> Result<Opts, String> {
    let quick_env =
        std::env::var("STABILIZER_BENCH_QUICK").is_ok_and(|v| !v.is_empty() && v != "0");
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target"));
    let mut o = Opts {
        quick: quick_env,
        plot: true,
        out: target.join("latency"),
        only: None,
    };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--quick" => o.quick = true,
            "--no-plot" => o.plot = false,
            "--bench" => {} // added by `cargo bench`
            "--out" => o.out = PathBuf::from(it.next().ok_or("--out needs a directory")?),
            "--only" => {
                let v = it.next().ok_or("--only needs a list")?;
                o.only = Some(v.split(',').map(str::to_string).collect());
            }
            "-h" | "--help" => {
                println!(
                    "cargo bench --bench latency [-- --quick] [--no-plot] [--out DIR] [--only noise,floor,sockets,live,attribution,trials,monitor,sizes,rates,compute,gain]"
                );
                std::process::exit(0);
            }
            other => return Err(format!("unknown argument `{other}` (see --help)")),
        }
    }
    Ok(o)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("--child") {
        if let Err(e) = transports::child_main(&args[1..]) {
            eprintln!("[latency child] {e}");
            std::process::exit(1);
        }
        return;
    }
    let opts = match parse_args(&args) {
        Ok(o) => o,
        Err(e) => {
            eprintln!("latency bench: {e}");
            std::process::exit(2);
        }
    };
    if let Err(e) = std::fs::create_dir_all(&opts.out) {
        eprintln!("latency bench: cannot create {}: {e}", opts.out.display());
        std::process::exit(1);
    }
    // Every row runs with idle CPUs polling, as the loop's processes do by
    // default (`cpu_idle = "poll"`): the bare rows are paced the same way.
    let idle = stabilizer::clock::cpu_idle_setup(stabilizer::config::CpuIdle::Poll);
    println!("cpu idle for every row: {}", idle.render());
    let ok = run(&opts);
    let _ = std::fs::remove_dir_all(scratch_dir());
    if !ok {
        std::process::exit(1);
    }
}

/// (wait strategy, pinned, highest rate, every rate tried).
type RateResult = (&'static str, bool, u64, Vec<(u64, live::Try)>);

/// Plant sizes of the live loop's size rows.
const LOOP_SIZES: [usize; 3] = [3, 64, 512];

/// Sizes of the scaling rows, and the round trips measured per size.
const SIZES: [usize; 4] = [3, 64, 1024, 16384];

fn counts(quick: bool) -> impl Fn(usize) -> (usize, usize) {
    move |p| {
        let (w, n) = match p {
            0..=64 => (2_000, 100_000),
            65..=1024 => (1_000, 50_000),
            _ => (500, 10_000),
        };
        if quick { (w / 4, n / 20) } else { (w, n) }
    }
}

fn run(opts: &Opts) -> bool {
    let start = Instant::now();
    let log = |m: &str| progress(start, m);
    let quick = opts.quick;
    let errors = std::cell::Cell::new(0u32);
    let mut rows: Vec<Row> = Vec::new();
    let failed = |name: &str, pinned: bool, p: usize, e: &str, rows: &mut Vec<Row>| {
        log(&format!(
            "ERROR {name} ({}): {e}",
            if pinned { "pinned" } else { "unpinned" }
        ));
        rows.push(Row {
            name: name.into(),
            pinned,
            p,
            q: [f64::NAN; 5],
            samples: 0,
        });
        errors.set(errors.get() + 1);
    };
    let machine = machine_line();
    log(&format!(
        "{} mode on {machine}",
        if quick { "quick" } else { "full" }
    ));
    // CDF curves (pinned only): label -> histogram.
    let mut curves: Vec<(String, Vec<(f64, f64)>)> = Vec::new();

    // 0. How much CPU a spinning process gets on this machine (again at the end).
    let noise_secs = if quick { 1.0 } else { 5.0 };
    let mut noise_lines: Vec<String> = Vec::new();
    let probe_noise = |when: &str, lines: &mut Vec<String>| {
        if !opts.wants("noise") {
            return;
        }
        match noise::noise(noise_secs) {
            Ok((one, two)) => {
                lines.push(format!("{when}, one spinner:"));
                lines.extend(one.iter().map(|g| format!("  {}", g.render())));
                if !two.is_empty() {
                    lines.push(format!("{when}, two spinners at once:"));
                    lines.extend(two.iter().map(|g| format!("  {}", g.render())));
                }
            }
            Err(e) => {
                log(&format!("ERROR noise: {e}"));
                errors.set(errors.get() + 1);
            }
        }
        match noise::sleep_overshoot(common::cpu_b(), (noise_secs * 1000.0) as usize) {
            Ok(l) => lines.push(format!("{when}, sleeping:\n    {l}")),
            Err(e) => {
                log(&format!("ERROR sleep overshoot: {e}"));
                errors.set(errors.get() + 1);
            }
        }
        log(&format!("noise probe ({when}) done"));
    };
    probe_noise("before", &mut noise_lines);

    // 1. The floor.
    if opts.wants("floor") {
        for pinned in [true, false] {
            let (w, n) = if quick {
                (10_000, 100_000)
            } else {
                (20_000, 1_000_000)
            };
            match transports::floor(pinned, w, n) {
                Ok(h) => {
                    if pinned {
                        curves.push(("shm floor (1 cache line)".into(), h.cdf()));
                    }
                    rows.push(Row::from_hist("shm floor (1 cache line)", pinned, 0, &h));
                }
                Err(e) => failed("shm floor (1 cache line)", pinned, 0, &e, &mut rows),
            }
        }
        log("floor done");
    }

    // 2. Sockets and the bare iceoryx2 slice ping-pong, every size.
    let mut scaling: Vec<Row> = Vec::new();
    if opts.wants("sockets") {
        let cnt = counts(quick);
        for pinned in [true, false] {
            for (name, kind) in [
                ("uds blocking", Some(SockKind::Uds)),
                ("tcp blocking", Some(SockKind::Tcp)),
                ("iox2 slice spin", None),
            ] {
                let r = match kind {
                    Some(k) => transports::sockets(k, pinned, &SIZES, &cnt),
                    None => transports::iox2_slices(pinned, &SIZES, &cnt),
                };
                match r {
                    Ok(hs) => {
                        for (p, h) in hs {
                            if pinned && p == 3 {
                                curves.push((format!("{name} p=3"), h.cdf()));
                            }
                            scaling.push(Row::from_hist(name, pinned, p, &h));
                        }
                    }
                    Err(e) => {
                        for p in SIZES {
                            failed(name, pinned, p, &e, &mut scaling);
                        }
                    }
                }
                log(&format!(
                    "{name} ({}) done",
                    if pinned { "pinned" } else { "unpinned" }
                ));
            }
        }
    }

    // 2b. Bare iceoryx2 paced like the loop (1 kHz grid, sleep + spin to
    // the tick, one round trip of the loop's 184-byte payload): the
    // baseline the loop's rows are compared with as ratios.
    let mut paced_rows: Vec<Row> = Vec::new();
    if opts.wants("paced") || opts.wants("live") {
        let (w, n) = if quick { (200, 2_000) } else { (1_000, 30_000) };
        for pinned in [true, false] {
            match transports::floor_paced(pinned, w, n, 1_000_000) {
                Ok(h) => paced_rows.push(Row::from_hist("shm floor paced 1kHz", pinned, 0, &h)),
                Err(e) => failed("shm floor paced 1kHz", pinned, 0, &e, &mut paced_rows),
            }
            match transports::iox2_paced(pinned, 19, 1_000_000, w, n) {
                Ok(h) => {
                    if pinned {
                        curves.push(("iox2 bare paced 1kHz".into(), h.cdf()));
                    }
                    paced_rows.push(Row::from_hist("iox2 bare paced 1kHz", pinned, 19, &h));
                }
                Err(e) => failed("iox2 bare paced 1kHz", pinned, 19, &e, &mut paced_rows),
            }
        }
        log("paced bare iceoryx2 done");
    }

    // 3. The real loop at 1 kHz, every wait strategy.
    let dir = scratch_dir();
    let mut live = match Live::new(&dir) {
        Ok(l) => l,
        Err(e) => {
            log(&format!("ERROR {e}"));
            return false;
        }
    };
    // A shared machine: in full mode, give other work up to 20 s to finish
    // before each live run (the load seen meanwhile is reported per run).
    live.quiet_wait = std::time::Duration::from_secs(if quick { 0 } else { 20 });
    let main_steps: u64 = if quick { 2_000 } else { 100_000 };
    let rate_steps: u64 = if quick { 5_000 } else { 100_000 };
    let main_key = |wait: &'static str, pinned: bool| LiveKey {
        states: 3,
        wait,
        rate_hz: 1000,
        steps: main_steps,
        pinned,
        monitor: false,
    };
    let mut live_rows: Vec<Row> = Vec::new();
    let mut live_lines: Vec<String> = Vec::new();
    // A bare sleeper beside every 1 kHz row, waking at mid-period with the
    // plant's margin: the misses the machine caused in the same window.
    live.sleeper = Some((1_000_000, 150_000));
    if opts.wants("live") {
        for wait in STRATEGIES {
            for pinned in [true, false] {
                let name = format!("iox2 loop {wait} 1kHz");
                let t = Instant::now();
                match live.run(main_key(wait, pinned), true) {
                    Ok(r) => {
                        log(&format!(
                            "{name} ({}): {} steps, {} misses, p50 {:.0} ns, p99.9 {:.0} ns, other load {:.2} CPUs ({:.1} s)",
                            if pinned { "pinned" } else { "unpinned" },
                            r.steps(),
                            r.misses(),
                            r.lat("p50"),
                            r.lat("p999"),
                            r.foreign_cpus,
                            t.elapsed().as_secs_f64()
                        ));
                        let (cp, cc) = r.cpu();
                        let (wakes, late, worst) = r.sleeper.unwrap_or((0, 0, 0));
                        live_lines.push(format!(
                            "  {wait:<8} {:<8} {:>6} steps  {:>6} misses ({} in the first {} steps)  plant {:>5.1}% ctrl {:>5.1}% of a core  other load {:.2} CPUs  bare sleeper late {late} of {wakes} (latest {} us)",
                            if pinned { "pinned" } else { "unpinned" },
                            r.steps(),
                            r.misses(),
                            r.startup_misses.unwrap_or(0),
                            live::STARTUP_STEPS,
                            cp * 100.0,
                            cc * 100.0,
                            r.foreign_cpus,
                            common::fmt_us(worst as f64)
                        ));
                        if pinned {
                            if let Some(h) = &r.record {
                                curves.push((name.clone(), h.cdf()));
                            }
                        }
                        live_rows.push(Row::from_summary(&name, pinned, 3, r.latency()));
                    }
                    Err(e) => failed(&name, pinned, 3, &e, &mut live_rows),
                }
            }
        }
    }

    live.sleeper = None;

    // 3b. Where the step's time goes: the loop with its probes (adaptive
    // and spin, pinned, 1 kHz), then a run of each under `perf stat`
    // (perf's own hooks slow every context switch, so the probes' run
    // goes without it); bare iceoryx2 paced, stage by stage, beside them.
    let mut attribution_lines: Vec<String> = Vec::new();
    if opts.wants("attribution") {
        let steps: u64 = if quick { 4_000 } else { 30_000 };
        let window = std::time::Duration::from_millis(if quick { 2_000 } else { 20_000 });
        let probe_dir = dir.join("probe");
        for wait in ["adaptive", "spin"] {
            let _ = std::fs::remove_dir_all(&probe_dir);
            if let Err(e) = std::fs::create_dir_all(&probe_dir) {
                log(&format!("ERROR probe dir: {e}"));
                errors.set(errors.get() + 1);
                break;
            }
            let key = LiveKey {
                steps,
                ..main_key(wait, true)
            };
            live.env = vec![(stabilizer::probe::PROBE_DIR_ENV.into(), probe_dir.clone())];
            let probed = live.run_uncached(key, false, false);
            live.env.clear();
            match probed.and_then(|r| {
                attribution::loop_stages(&probe_dir, live::STARTUP_STEPS).map(|s| (r, s))
            }) {
                Ok((r, (stages, n))) => {
                    attribution_lines.push(format!(
                        "  the loop, {wait}, pinned, probes on ({} misses in {} steps; its latency p50 {} us):",
                        r.misses(),
                        r.steps(),
                        common::fmt_us(r.lat("p50"))
                    ));
                    attribution_lines.push(attribution::stage_table(&stages, n));
                }
                Err(e) => {
                    log(&format!("ERROR attribution ({wait}): {e}"));
                    errors.set(errors.get() + 1);
                }
            }
            live.perf = Some((
                std::time::Duration::from_millis(1_000),
                window,
                dir.join("perf.txt"),
            ));
            let counted = live.run_uncached(key, false, false);
            live.perf = None;
            match counted {
                Ok(r) => attribution_lines.push(match &r.perf {
                    Some((w, Ok(c))) => format!(
                        "    perf stat (plant + controller, a {:.0} s window of another run; its p50 under perf {} us): {}",
                        w.as_secs_f64(),
                        common::fmt_us(r.lat("p50")),
                        attribution::perf_line(c, w.as_secs_f64() * 1e3)
                    ),
                    Some((_, Err(e))) => format!("    perf stat: {e}"),
                    None => "    perf stat: perf is not installed".into(),
                }),
                Err(e) => {
                    log(&format!("ERROR perf run ({wait}): {e}"));
                    errors.set(errors.get() + 1);
                }
            }
        }
        let _ = std::fs::remove_dir_all(&probe_dir);
        let (w, n) = if quick { (200, 3_000) } else { (1_000, 30_000) };
        match transports::iox2_paced_stages(19, 1_000_000, w, n, &dir.join("perf-bare.txt")) {
            Ok((stages, perf)) => {
                attribution_lines
                    .push("  bare iceoryx2 paced (184 B, pinned; the ponger spins):".into());
                attribution_lines.push(attribution::stage_table(&stages, stages[0].ns.len()));
                match perf {
                    Some((secs, Ok(c))) => attribution_lines.push(format!(
                        "    perf stat (pinger + ponger, {secs:.0} s window of this run; no wake-up is in its path: the ponger spins): {}",
                        attribution::perf_line(&c, secs * 1e3)
                    )),
                    Some((_, Err(e))) => attribution_lines.push(format!("    perf stat: {e}")),
                    None => attribution_lines.push("    perf stat: perf is not installed".into()),
                }
            }
            Err(e) => {
                log(&format!("ERROR attribution (bare iceoryx2): {e}"));
                errors.set(errors.get() + 1);
            }
        }
        log("attribution done");
    }

    // 3c. What might remove the cold path after a sleep, side by side
    // (alternating rounds, adaptive and pinned unless the variant says):
    // the wake margin, the CPUs' idle states, the real-time setup (locked,
    // prefaulted memory and SCHED_FIFO), never sleeping.
    let mut trial_lines: Vec<String> = Vec::new();
    if opts.wants("trials") {
        let steps: u64 = if quick { 4_000 } else { 20_000 };
        let rounds = if quick { 2 } else { 3 };
        let variants: [(&str, &'static str, &[&str]); 8] = [
            (
                "the default (adaptive, wake margin 150 us, idle poll, rt)",
                "adaptive",
                &[],
            ),
            ("wake margin 50 us", "adaptive", &["--wake-margin-us", "50"]),
            (
                "wake margin 300 us",
                "adaptive",
                &["--wake-margin-us", "300"],
            ),
            (
                "wake margin 600 us",
                "adaptive",
                &["--wake-margin-us", "600"],
            ),
            (
                "idle CPUs sleep (--cpu-idle sleep)",
                "adaptive",
                &["--cpu-idle", "sleep"],
            ),
            (
                "no real-time setup (--rt off)",
                "adaptive",
                &["--rt", "off"],
            ),
            ("never sleep (--wait spin)", "spin", &[]),
            (
                "plant warms its ports 10 us before the tick (STABILIZER_WARM=1)",
                "adaptive",
                &[],
            ),
        ];
        /// Per variant: p50s, p99s, p99.9s, misses, steps, (plant, controller) CPU.
        type Acc = (Vec<f64>, Vec<f64>, Vec<f64>, u64, u64, Vec<(f64, f64)>);
        let mut acc: Vec<Acc> = vec![Default::default(); variants.len()];
        for round in 0..rounds {
            for (i, (name, wait, extra)) in variants.iter().enumerate() {
                live.extra = extra.iter().map(|s| s.to_string()).collect();
                if name.contains("STABILIZER_WARM") {
                    live.env = vec![(
                        stabilizer::plant_api::WARM_ENV.into(),
                        std::path::PathBuf::from("1"),
                    )];
                }
                let key = LiveKey {
                    steps,
                    ..main_key(wait, true)
                };
                let r = live.run_uncached(key, false, false);
                live.extra.clear();
                live.env.clear();
                match r {
                    Ok(r) => {
                        let a = &mut acc[i];
                        a.0.push(r.lat("p50"));
                        a.1.push(r.lat("p99"));
                        a.2.push(r.lat("p999"));
                        a.3 += r.misses();
                        a.4 += r.steps();
                        a.5.push(r.cpu());
                    }
                    Err(e) => {
                        log(&format!("ERROR trial {name} (round {}): {e}", round + 1));
                        errors.set(errors.get() + 1);
                    }
                }
            }
        }
        let median = |v: &[f64]| {
            let mut v = v.to_vec();
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
        };
        let base = median(&acc[0].0);
        for ((name, _, _), a) in variants.iter().zip(&acc) {
            let cpu = |f: fn(&(f64, f64)) -> f64| {
                a.5.iter().map(f).sum::<f64>() / a.5.len().max(1) as f64 * 100.0
            };
            trial_lines.push(format!(
                "  {name:<58} p50 {:>7} us (x{:.2})  p99 {:>7} us  p99.9 {:>7} us  misses {:>3} in {:>6}  CPU plant {:>5.1}% ctrl {:>5.1}%",
                common::fmt_us(median(&a.0)),
                median(&a.0) / base,
                common::fmt_us(median(&a.1)),
                common::fmt_us(median(&a.2)),
                a.3,
                a.4,
                cpu(|c| c.0),
                cpu(|c| c.1)
            ));
        }
        log("trials done");
    }

    // 3a. `stabilizer monitor` attached: the loop with and without it,
    // alternating (A B A B), adaptive and pinned at 1 kHz, side by side.
    let mut monitor_lines: Vec<String> = Vec::new();
    if opts.wants("monitor") {
        let steps: u64 = if quick { 4_000 } else { 30_000 };
        // Misses are rare events set by the machine's other work: more
        // rounds in full mode, and each round's count printed.
        let rounds = if quick { 2 } else { 4 };
        let mut sums: [(Vec<f64>, Vec<f64>, u64, u64); 2] = Default::default();
        let mut per_round: [Vec<u64>; 2] = Default::default();
        let mut cpu = Vec::new();
        for round in 0..rounds {
            for (i, with) in [false, true].into_iter().enumerate() {
                let key = LiveKey {
                    steps,
                    monitor: with,
                    ..main_key("adaptive", true)
                };
                let name = format!("loop {} monitor", if with { "with" } else { "without" });
                match live.run_uncached(key, false, false) {
                    Ok(r) => {
                        log(&format!(
                            "{name} (round {}): {} steps, {} misses, p50 {:.0} ns, p99 {:.0} ns",
                            round + 1,
                            r.steps(),
                            r.misses(),
                            r.lat("p50"),
                            r.lat("p99")
                        ));
                        sums[i].0.push(r.lat("p50"));
                        sums[i].1.push(r.lat("p99"));
                        sums[i].2 += r.misses();
                        per_round[i].push(r.misses());
                        sums[i].3 += r.steps();
                        if let Some(m) = &r.monitor {
                            cpu.push((
                                m["cpu_fraction"].as_f64().unwrap_or(f64::NAN),
                                m["counts"]["states"].as_u64().unwrap_or(0),
                                m["datagrams_sent"].as_u64().unwrap_or(0),
                            ));
                        }
                    }
                    Err(e) => {
                        log(&format!("ERROR {name}: {e}"));
                        errors.set(errors.get() + 1);
                    }
                }
            }
        }
        let mean = |v: &Vec<f64>| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let (a, b) = (&sums[0], &sums[1]);
        monitor_lines.push(format!(
            "  without: p50 {:>6.0} ns  p99 {:>7.0} ns  {} misses in {} steps (per run {:?})",
            mean(&a.0),
            mean(&a.1),
            a.2,
            a.3,
            per_round[0]
        ));
        monitor_lines.push(format!(
            "  with:    p50 {:>6.0} ns  p99 {:>7.0} ns  {} misses in {} steps (per run {:?})",
            mean(&b.0),
            mean(&b.1),
            b.2,
            b.3,
            per_round[1]
        ));
        monitor_lines.push(format!(
            "  ratio with / without: p50 x{:.3}, p99 x{:.3}",
            mean(&b.0) / mean(&a.0),
            mean(&b.1) / mean(&a.1)
        ));
        for (f, states, grams) in &cpu {
            monitor_lines.push(format!(
                "  the monitor: {:.2} % of a core, {states} states seen, {grams} datagrams sent",
                f * 100.0
            ));
        }
    }

    // 3b. The plant's size: the loop at p = 3, 64 and 512 states (3
    // inputs; u = 0, no estimator), adaptive and pinned, side by side.
    let mut size_lines: Vec<String> = Vec::new();
    if opts.wants("sizes") {
        let mut base: Option<(f64, f64)> = None;
        for states in LOOP_SIZES {
            let key = LiveKey {
                states,
                ..main_key("adaptive", true)
            };
            let name = "iox2 loop adaptive 1kHz (by size)";
            match live.run(key, true) {
                Ok(r) => {
                    let (p50, p99) = (r.lat("p50"), r.lat("p99"));
                    let (b50, b99) = *base.get_or_insert((p50, p99));
                    let line = format!(
                        "  p = {states:>4}: {:>6} steps, {:>4} misses, p50 {:>7.0} ns (x{:.2} of p = 3), p99 {:>7.0} ns (x{:.2}), max {:>8.0} ns",
                        r.steps(),
                        r.misses(),
                        p50,
                        p50 / b50,
                        p99,
                        p99 / b99,
                        r.lat("max")
                    );
                    log(&format!("loop size{line}"));
                    size_lines.push(line);
                    live_rows.push(Row::from_summary(name, true, states, r.latency()));
                }
                Err(e) => failed(name, true, states, &e, &mut live_rows),
            }
        }
    }

    // 4. Highest rate without a miss, and the tick jitter at 1 and 10 kHz.
    let ladder: Vec<u64> = if quick {
        vec![2_000, 10_000, 50_000]
    } else {
        vec![1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000]
    };
    let mut rates: Vec<RateResult> = Vec::new();
    let mut jitter_rows: Vec<Row> = Vec::new();
    let mut jitter_spread: Vec<(&'static str, bool, u64, f64)> = Vec::new();
    if opts.wants("rates") {
        let pins: &[bool] = if quick { &[true] } else { &[true, false] };
        for &pinned in pins {
            for wait in STRATEGIES {
                let (best, tried) =
                    live::highest_rate(&mut live, wait, pinned, &ladder, rate_steps, &log);
                rates.push((wait, pinned, best, tried));
            }
        }
        for wait in STRATEGIES {
            for pinned in [true, false] {
                for rate in [1_000u64, 10_000] {
                    let key = if rate == 1_000 {
                        main_key(wait, pinned)
                    } else {
                        LiveKey {
                            states: 3,
                            wait,
                            rate_hz: rate,
                            steps: rate_steps,
                            pinned,
                            monitor: false,
                        }
                    };
                    let name = format!("tick jitter {wait} {}kHz", rate / 1000);
                    let r = match live.cached(&key) {
                        Some(r) => Ok(r.clone()),
                        None => live.run(key, false),
                    };
                    match r {
                        Ok(r) => {
                            jitter_spread.push((wait, pinned, rate, r.jit("p999") - r.jit("p50")));
                            jitter_rows.push(Row::from_summary(&name, pinned, 3, r.jitter()));
                        }
                        Err(e) => failed(&name, pinned, 3, &e, &mut jitter_rows),
                    }
                }
            }
        }
        log("rates and jitter done");
    }

    // 5. Compute per step.
    let mut compute_rows: Vec<Row> = Vec::new();
    if opts.wants("compute") {
        for pinned in [true, false] {
            set_affinity(if pinned { Some(common::cpu_b()) } else { None });
            match compute::compute_rows(quick) {
                Ok(rs) => {
                    for (name, h) in rs {
                        compute_rows.push(Row::from_hist(name, pinned, 3, &h));
                    }
                }
                Err(e) => failed("compute", pinned, 3, &e, &mut compute_rows),
            }
            match compute::poll_rows(quick) {
                Ok(rs) => {
                    for (name, h) in rs {
                        compute_rows.push(Row::from_hist(name, pinned, 3, &h));
                    }
                }
                Err(e) => failed("poll", pinned, 3, &e, &mut compute_rows),
            }
            set_affinity(None);
        }
        log("compute done");
    }

    // 6. The gain switch of the whole learning loop (`stabilizer run`).
    let mut gain_rows: Vec<Row> = Vec::new();
    if opts.wants("gain") {
        let runs = if quick { 1 } else { 5 };
        for pinned in [true, false] {
            let (mut hs, mut ha) = (Hist::ns(), Hist::ns());
            let mut err = None;
            for _ in 0..runs {
                match live.gain_switch(pinned) {
                    Ok((g, a, v)) => match (g, a) {
                        (Some(g), Some(a)) => {
                            hs.record_ns(g as f64);
                            ha.record_ns(a as f64);
                        }
                        _ => {
                            err = Some(format!(
                                "no gain switch in the run (outcome {})",
                                v["outcome"]
                            ))
                        }
                    },
                    Err(e) => err = Some(e),
                }
            }
            match err {
                Some(e) if hs.len() == 0 => {
                    failed("gain switch (estimator)", pinned, 3, &e, &mut gain_rows);
                    failed("gain apply (first input)", pinned, 3, &e, &mut gain_rows);
                }
                e => {
                    if let Some(e) = e {
                        log(&format!("warning: a gain-switch run failed: {e}"));
                    }
                    gain_rows.push(Row::from_hist("gain switch (estimator)", pinned, 3, &hs));
                    gain_rows.push(Row::from_hist("gain apply (first input)", pinned, 3, &ha));
                }
            }
        }
        log("gain switch done");
    }

    probe_noise("after", &mut noise_lines);

    // The table: every row pinned then unpinned.
    let mut ordered = rows.clone();
    ordered.extend(paced_rows.iter().cloned());
    ordered.extend(live_rows.iter().cloned());
    for p in SIZES {
        for name in ["uds blocking", "tcp blocking", "iox2 slice spin"] {
            ordered.extend(
                scaling
                    .iter()
                    .filter(|r| r.name == name && r.p == p)
                    .cloned(),
            );
        }
    }
    ordered.extend(jitter_rows.iter().cloned());
    ordered.extend(compute_rows.iter().cloned());
    ordered.extend(gain_rows.iter().cloned());
    // The ratio's reference: the shm floor paced like the loop (measured
    // whenever the loop is), else the back-to-back floor.
    let floor_p50 = |pinned: bool| {
        paced_rows
            .iter()
            .chain(rows.iter())
            .find(|r| r.pinned == pinned && r.name.starts_with("shm floor") && r.q[0] > 0.0)
            .map_or(f64::NAN, |r| r.q[0])
    };
    let floors = (floor_p50(true), floor_p50(false));

    println!();
    println!(
        "latency bench ({} mode), {machine}",
        if quick { "quick" } else { "full" }
    );
    println!("iox2 loop rows: {main_steps} steps at 1 kHz; rates: {rate_steps} steps per rate");
    output::print_table(&ordered, floors);

    // One line a reader can quote: the paced floor, bare iceoryx2 and the
    // default loop, pinned, as p50 and ratios to the floor.
    let p50_of = |name: &str| {
        paced_rows
            .iter()
            .chain(live_rows.iter())
            .find(|r| r.pinned && r.name == name)
            .map(|r| r.q[0])
    };
    if let (Some(f), Some(b), Some(l)) = (
        p50_of("shm floor paced 1kHz"),
        p50_of("iox2 bare paced 1kHz"),
        p50_of("iox2 loop adaptive 1kHz"),
    ) {
        println!();
        println!(
            "pinned p50 at 1 kHz: shm floor paced {} us, bare iceoryx2 paced {} us (x{:.1} the floor), the loop (adaptive, the default) {} us (x{:.1} the floor, x{:.2} bare iceoryx2)",
            common::fmt_us(f),
            common::fmt_us(b),
            b / f,
            common::fmt_us(l),
            l / f,
            l / b
        );
    }

    // The loop's own overhead: its rows as ratios to bare iceoryx2 under
    // the identical pacing, same payload size, same pinning.
    if !paced_rows.is_empty() && !live_rows.is_empty() {
        println!();
        println!(
            "loop / bare iceoryx2 paced at 1 kHz (same 184-byte payload, same pinning; q = p50, p99, p99.9):"
        );
        for r in &live_rows {
            if let Some(b) = paced_rows
                .iter()
                .find(|b| b.pinned == r.pinned && b.name.starts_with("iox2"))
            {
                let ratio = |i: usize| r.q[i] / b.q[i];
                println!(
                    "  {:<24} {:<8}  p50 {:>6.2}x  p99 {:>6.2}x  p99.9 {:>6.2}x",
                    r.name,
                    if r.pinned { "pinned" } else { "unpinned" },
                    ratio(0),
                    ratio(2),
                    ratio(3)
                );
            }
        }
    }

    output::print_section(
        "iox2 loop runs at 1 kHz (other load: CPU time used by everything else on the machine meanwhile):",
        &live_lines,
    );
    output::print_section(
        "cold-path trials (pinned, 1 kHz, alternating rounds; medians of the rounds' quantiles, x = p50 / the default's):",
        &trial_lines,
    );
    output::print_section(
        "where the step goes (1 kHz; probes: STABILIZER_PROBE_DIR; perf: the kernel's software counters, this VM has no hardware PMU for cache or dTLB misses):",
        &attribution_lines,
    );
    output::print_section(
        "iox2 loop with and without `stabilizer monitor` attached (adaptive, pinned, 1 kHz, alternating runs, 2 each quick, 4 full; UDP feed to a local socket, page served):",
        &monitor_lines,
    );
    output::print_section(
        "iox2 loop by plant size (adaptive, pinned, 1 kHz, 3 inputs, u = 0: the state payload is p values):",
        &size_lines,
    );
    if !rates.is_empty() {
        println!();
        println!(
            "highest rate with zero deadline misses after the first {} steps ({rate_steps} steps per rate, searched downwards; a run stops at its first such miss):",
            live::STARTUP_STEPS
        );
        println!(
            "  (tried: `ok` = no miss, `ok+N startup` = N misses within the first {} steps only, `miss@S` = first miss at step S)",
            live::STARTUP_STEPS
        );
        for (wait, pinned, best, tried) in &rates {
            let t: Vec<String> = tried.iter().map(|(r, t)| t.render(*r)).collect();
            println!(
                "  {wait:<8} {:<8} {:>9}  strict (start-up included): {:>9}  ({})",
                if *pinned { "pinned" } else { "unpinned" },
                if *best == 0 {
                    format!("< {}", ladder[0])
                } else {
                    format!("{best} Hz")
                },
                match strict_rate(tried) {
                    Some(r) => format!("{r} Hz"),
                    None => "none".to_string(),
                },
                t.join(", ")
            );
        }
        println!("tick jitter spread (p99.9 - p50 of tick_jitter_ns):");
        for (wait, pinned, rate, d) in &jitter_spread {
            println!(
                "  {wait:<8} {:<8} {:>3} kHz  {} us",
                if *pinned { "pinned" } else { "unpinned" },
                rate / 1000,
                common::fmt_us(*d)
            );
        }
    }

    if !noise_lines.is_empty() {
        println!("CPU available to a spinning process (gaps between consecutive clock reads):");
        for l in &noise_lines {
            println!("  {l}");
        }
    }

    let csv = opts.out.join("latency.csv");
    match output::write_csv(&csv, &ordered, floors) {
        Ok(()) => println!("wrote {}", csv.display()),
        Err(e) => {
            eprintln!("cannot write {}: {e}", csv.display());
            errors.set(errors.get() + 1);
        }
    }
    if !rates.is_empty() {
        let path = opts.out.join("rates.csv");
        let mut text =
            String::from("wait,pinned,steps,highest_rate_hz,highest_strict_rate_hz,tried\n");
        for (wait, pinned, best, tried) in &rates {
            let t: Vec<String> = tried.iter().map(|(r, t)| t.render(*r)).collect();
            text.push_str(&format!(
                "{wait},{pinned},{rate_steps},{best},{},{}\n",
                strict_rate(tried).unwrap_or(0),
                t.join("; ")
            ));
        }
        if std::fs::write(&path, text).is_ok() {
            println!("wrote {}", path.display());
        }
    }
    if opts.plot && !curves.is_empty() {
        let png = opts.out.join("latency_cdf.png");
        let title = format!("Round-trip latency CDF, pinned (CPUs 0 and 1), {machine}");
        match output::plot_cdf(&png, &title, &curves) {
            Ok(()) => println!("wrote {}", png.display()),
            Err(e) => {
                eprintln!("cannot draw {}: {e}", png.display());
                errors.set(errors.get() + 1);
            }
        }
    }

    // The targets.
    println!();
    if quick {
        println!(
            "targets: not evaluated in quick mode (they need 100 000 steps at 1 kHz; run without --quick)"
        );
    } else if opts.wants("live") && opts.wants("rates") {
        print_targets(&live, &main_key, &rates);
    }
    log(&format!("{} live runs; done", live.runs));
    errors.get() == 0
}

fn print_targets(live: &Live, key: &dyn Fn(&'static str, bool) -> LiveKey, rates: &[RateResult]) {
    println!("targets (pinned runs, 100 000 steps at 1 kHz):");
    let line = |what: &str, pass: bool, got: String| {
        println!("  {} {what}: {got}", if pass { "PASS" } else { "MISS" });
    };
    let us = |ns: f64| format!("{} us", common::fmt_us(ns));
    let spin = live.cached(&key("spin", true));
    let adaptive = live.cached(&key("adaptive", true));
    let event = live.cached(&key("event", true));
    match spin {
        Some(s) => {
            let p50 = s.lat("p50");
            let p999 = s.lat("p999");
            line(
                "spin p50 <= 1.5 us",
                p50 <= 1500.0,
                format!(
                    "{} ({:+.0}% of the target)",
                    us(p50),
                    (p50 / 1500.0 - 1.0) * 100.0
                ),
            );
            line(
                "spin p99.9 <= 15 us",
                p999 <= 15_000.0,
                format!("{} ({:.2}x the target)", us(p999), p999 / 15_000.0),
            );
            line(
                "spin zero deadline misses",
                s.misses() == 0,
                format!("{} misses in {} steps", s.misses(), s.steps()),
            );
        }
        None => println!("  MISS spin: no run"),
    }
    match (adaptive, spin) {
        (Some(a), Some(s)) => {
            let (pa, ps) = (a.lat("p50"), s.lat("p50"));
            line(
                "adaptive p50 within 20% of spin",
                pa <= 1.2 * ps,
                format!(
                    "{} vs spin {} ({:+.0}%)",
                    us(pa),
                    us(ps),
                    (pa / ps - 1.0) * 100.0
                ),
            );
            line(
                "adaptive zero deadline misses",
                a.misses() == 0,
                format!("{} misses in {} steps", a.misses(), a.steps()),
            );
            let (cp, cc) = a.cpu();
            line(
                "adaptive plant <= 40% of a core",
                cp <= 0.40,
                format!("{:.1}%", cp * 100.0),
            );
            line(
                "adaptive controller <= 40% of a core",
                cc <= 0.40,
                format!("{:.1}%", cc * 100.0),
            );
        }
        _ => println!("  MISS adaptive: no run"),
    }
    match event {
        Some(e) => line(
            "event zero deadline misses",
            e.misses() == 0,
            format!("{} misses in {} steps", e.misses(), e.steps()),
        ),
        None => println!("  MISS event: no run"),
    }
    for (wait, r) in [("spin", spin), ("event", event), ("adaptive", adaptive)] {
        if let Some(r) = r {
            let j = r.jit("p999");
            line(
                &format!("plant tick jitter p99.9 < 5 us ({wait})"),
                j < 5000.0,
                format!("{} ({:.2}x)", us(j), j / 5000.0),
            );
        }
    }
    match rates.iter().find(|(w, p, _, _)| *w == "spin" && *p) {
        Some((_, _, best, tried)) => {
            let strict = strict_rate(tried).unwrap_or(0);
            line(
                "highest spin rate >= 50 kHz (zero misses after the start-up steps)",
                *best >= 50_000,
                format!("{best} Hz"),
            );
            line(
                "highest spin rate >= 50 kHz (zero misses, start-up included)",
                strict >= 50_000,
                format!("{strict} Hz"),
            );
        }
        None => println!("  MISS highest spin rate: not measured"),
    }
}

/// The highest tried rate without a single miss (start-up included).
fn strict_rate(tried: &[(u64, live::Try)]) -> Option<u64> {
    tried
        .iter()
        .filter(|(_, t)| matches!(t, live::Try::Ok { startup: 0 }))
        .map(|(r, _)| *r)
        .max()
}

/// nproc, kernel and CPU model, for the header.
fn machine_line() -> String {
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .unwrap_or_default()
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "unknown cpu".into());
    format!(
        "{} cpus, Linux {}, {model}",
        common::online_cpus(),
        kernel.trim()
    )
}
