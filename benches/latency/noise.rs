//! How much of a CPU a spinning process actually gets: a child spins on
//! the clock for a few seconds and counts the gaps between consecutive
//! reads (time the process did not run: interrupts, other tasks, or the
//! hypervisor descheduling the vCPU). Run alone on CPU 0, then on CPUs 0
//! and 1 at once: the second case is the situation of a spinning plant
//! and a spinning controller.

use std::time::{Duration, Instant};

use super::common::{CPU_A, cpu_b, scratch_dir, spawn_self, unique, wait_child};

/// Gap statistics of one spinner.
#[derive(Clone, Debug, Default)]
pub struct Gaps {
    pub cpu: usize,
    pub secs: f64,
    /// Fraction of the wall time lost in gaps longer than 1 us.
    pub lost: f64,
    /// Gaps longer than 10 us, 100 us, 1 ms, 10 ms.
    pub over: [u64; 4],
    pub max_ns: u64,
}

impl Gaps {
    pub fn render(&self) -> String {
        format!(
            "cpu {}: lost {:.1}% of {:.0} s; gaps > 10 us: {}, > 100 us: {}, > 1 ms: {} ({:.1}/s), > 10 ms: {}; longest {:.2} ms",
            self.cpu,
            self.lost * 100.0,
            self.secs,
            self.over[0],
            self.over[1],
            self.over[2],
            self.over[2] as f64 / self.secs.max(1e-9),
            self.over[3],
            self.max_ns as f64 / 1e6
        )
    }
}

/// Child: spin `secs` seconds and write the statistics to `out`.
pub fn child(args: &[String]) -> Result<(), String> {
    let cpu: usize = args.first().and_then(|c| c.parse().ok()).unwrap_or(0);
    let secs: f64 = args
        .get(1)
        .and_then(|s| s.parse().ok())
        .ok_or("gap: seconds")?;
    let out = args.get(2).ok_or("gap: output file")?;
    let t0 = Instant::now();
    let end = t0 + Duration::from_secs_f64(secs);
    let mut last = t0;
    let mut g = Gaps {
        cpu,
        secs,
        ..Gaps::default()
    };
    let mut lost_ns = 0u128;
    loop {
        let now = Instant::now();
        let d = (now - last).as_nanos() as u64;
        last = now;
        if d > 1_000 {
            lost_ns += d as u128;
            let mut th = 10_000;
            for i in 0..4 {
                if d > th {
                    g.over[i] += 1;
                }
                th *= 10;
            }
            g.max_ns = g.max_ns.max(d);
        }
        if now >= end {
            break;
        }
    }
    g.lost = lost_ns as f64 / (now_secs(t0) * 1e9);
    let text = format!(
        "{} {} {} {} {} {} {} {}",
        g.cpu, g.secs, g.lost, g.over[0], g.over[1], g.over[2], g.over[3], g.max_ns
    );
    std::fs::write(out, text).map_err(|e| e.to_string())
}

fn now_secs(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64()
}

fn parse(text: &str) -> Option<Gaps> {
    let v: Vec<&str> = text.split_whitespace().collect();
    Some(Gaps {
        cpu: v.first()?.parse().ok()?,
        secs: v.get(1)?.parse().ok()?,
        lost: v.get(2)?.parse().ok()?,
        over: [
            v.get(3)?.parse().ok()?,
            v.get(4)?.parse().ok()?,
            v.get(5)?.parse().ok()?,
            v.get(6)?.parse().ok()?,
        ],
        max_ns: v.get(7)?.parse().ok()?,
    })
}

/// Spinners on `cpus` at the same time for `secs`.
pub fn measure(cpus: &[usize], secs: f64) -> Result<Vec<Gaps>, String> {
    let dir = scratch_dir();
    let mut kids = Vec::new();
    for &c in cpus {
        let out = dir.join(format!("{}.gap", unique("gap")));
        let child = spawn_self(
            "gap",
            &[secs.to_string(), out.display().to_string()],
            Some(c),
        )
        .map_err(|e| e.to_string())?;
        kids.push((child, out));
    }
    let mut res = Vec::new();
    for (mut child, out) in kids {
        wait_child(&mut child, Duration::from_secs_f64(secs + 20.0));
        let text = std::fs::read_to_string(&out).map_err(|e| format!("{}: {e}", out.display()))?;
        let _ = std::fs::remove_file(&out);
        res.push(parse(&text).ok_or("gap: unreadable result")?);
    }
    Ok(res)
}

/// Child: `n` absolute clock_nanosleep()s of 1 ms each (timer slack 1 ns,
/// as the plant and controller set it); writes the overshoot percentiles.
pub fn sleep_child(args: &[String]) -> Result<(), String> {
    let n: usize = args
        .get(1)
        .and_then(|s| s.parse().ok())
        .ok_or("sleep: count")?;
    let out = args.get(2).ok_or("sleep: output file")?;
    stabilizer::clock::set_timer_slack_ns(1);
    let mut v = Vec::with_capacity(n);
    let mut t = stabilizer::clock::now_ns() + 1_000_000;
    for _ in 0..n {
        stabilizer::clock::sleep_until_ns(t);
        v.push(stabilizer::clock::now_ns().saturating_sub(t));
        t += 1_000_000;
    }
    v.sort_unstable();
    let q = |x: f64| v[((v.len() - 1) as f64 * x) as usize];
    let over = v.iter().filter(|d| **d > 150_000).count();
    let text = format!(
        "{} {} {} {} {} {} {}",
        q(0.5),
        q(0.9),
        q(0.99),
        q(0.999),
        q(1.0),
        over,
        n
    );
    std::fs::write(out, text).map_err(|e| e.to_string())
}

/// Overshoot of a 1 ms absolute sleep on `cpu` (n sleeps), as a line.
pub fn sleep_overshoot(cpu: usize, n: usize) -> Result<String, String> {
    let out = scratch_dir().join(format!("{}.sleep", unique("sleep")));
    let mut child = spawn_self(
        "sleep",
        &[n.to_string(), out.display().to_string()],
        Some(cpu),
    )
    .map_err(|e| e.to_string())?;
    wait_child(&mut child, Duration::from_secs(n as u64 / 500 + 20));
    let text = std::fs::read_to_string(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    let _ = std::fs::remove_file(&out);
    let v: Vec<f64> = text
        .split_whitespace()
        .filter_map(|x| x.parse().ok())
        .collect();
    if v.len() != 7 {
        return Err("sleep: unreadable result".into());
    }
    Ok(format!(
        "cpu {cpu}: 1 ms clock_nanosleep overshoot p50 {:.1} us, p90 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us; {} of {} wakes later than the plant's 150 us wake margin",
        v[0] / 1e3,
        v[1] / 1e3,
        v[2] / 1e3,
        v[3] / 1e3,
        v[4] / 1e3,
        v[5],
        v[6]
    ))
}

/// One spinner on CPU 0, then two on CPUs 0 and 1.
pub fn noise(secs: f64) -> Result<(Vec<Gaps>, Vec<Gaps>), String> {
    let one = measure(&[CPU_A], secs)?;
    let two = if cpu_b() != CPU_A {
        measure(&[CPU_A, cpu_b()], secs)?
    } else {
        Vec::new()
    };
    Ok((one, two))
}
