//! `stabilizer monitor`: watch a running loop live, from a process of its
//! own, without slowing it.
//!
//! It subscribes to the loop's services (states, inputs, gains, the
//! plant's telemetry, the estimator's status) with buffers of its own:
//! iceoryx2's safe overflow means a monitor that falls behind or stops
//! loses its own oldest samples, and no publisher ever waits for it. It
//! takes its state subscriber only once the loop runs (the first input
//! seen), so it never counts as one of the subscribers a plant waits for
//! before its first tick. Every [`MonitorOptions::flush_every`] it sends
//! what it has:
//! - to PlotJuggler's UDP server (JSON arrays of samples, each stamped with
//!   the loop's own time `t`; [`core::MonitorCore::row_json`]);
//! - to the page ([`http`]), if `--http` is given.
//!
//! A pure core ([`core`]) inside a thin I/O loop ([`run_monitor`]).

pub mod core;
pub mod http;

use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::time::Duration;

use serde::Serialize;

use self::core::{Counts, MonitorCore};
use crate::clock::now_ns;
use crate::transport::{StateReader, Transport};

/// The monitor's own state buffer (states kept while it is busy).
const STATE_WATCH_BUFFER: usize = 1024;

/// PlotJuggler's UDP server's default port.
pub const DEFAULT_UDP: &str = "127.0.0.1:9870";

/// The monitor's errors.
#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    #[error(transparent)]
    Transport(#[from] crate::transport::TransportError),
    #[error("the page: {0}")]
    Http(String),
    #[error("the UDP feed: {0}")]
    Udp(String),
    #[error(
        "no loop ran on `{loop_name}` within {seconds:.0} s (no input was seen): start the run first (stabilizer run --loop {loop_name}), or give --wait-s longer"
    )]
    NoLoop { loop_name: String, seconds: f64 },
    #[error("{0}")]
    Spawn(String),
    #[error("cannot write the report {path}: {message}")]
    Report { path: PathBuf, message: String },
}

/// How to watch.
#[derive(Debug, Clone)]
pub struct MonitorOptions {
    pub loop_name: String,
    /// PlotJuggler's UDP server (`None`: no UDP feed).
    pub udp: Option<SocketAddr>,
    /// Serve the page here (`None`: no page).
    pub http: Option<SocketAddr>,
    /// How often rows go out (PlotJuggler: 20-40 ms).
    pub flush_every: Duration,
    /// How long to wait for the loop to run.
    pub wait: Duration,
    /// Stop after this long (`None`: at the end of the run).
    pub duration: Option<Duration>,
    /// Keep watching after a run ends (the next run on the loop).
    pub follow: bool,
    /// Write the report (JSON) here.
    pub report: Option<PathBuf>,
    /// Take the state subscriber at once, not after the first input: for
    /// a launcher whose plant counts the monitor among the subscribers it
    /// waits for (`stabilizer run --monitor`). Taking one costs about
    /// 0.1 s here (iceoryx2 sets up the connection's 16 MiB), so a monitor
    /// that attaches to a running loop misses its first 100 or so steps.
    pub states_at_start: bool,
}

impl Default for MonitorOptions {
    fn default() -> Self {
        MonitorOptions {
            loop_name: "default".into(),
            udp: DEFAULT_UDP.parse().ok(),
            http: None,
            flush_every: Duration::from_millis(25),
            wait: Duration::from_secs(60),
            duration: None,
            follow: false,
            report: None,
            states_at_start: false,
        }
    }
}

/// What the monitor did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct MonitorReport {
    pub loop_name: String,
    pub pid: u32,
    /// `ended` (the run ended), `stopped` (a signal, or `--duration`).
    pub outcome: String,
    pub udp: Option<String>,
    pub http: Option<String>,
    pub counts: Counts,
    pub datagrams_sent: u64,
    /// Datagrams the socket refused (nothing listening, a full buffer):
    /// the monitor's loss, never the loop's.
    pub datagrams_failed: u64,
    pub bytes_sent: u64,
    pub page_updates: u64,
    pub page_clients: u64,
    pub phase: Option<String>,
    pub verdict: Option<String>,
    pub wall_time_ns: u64,
    pub cpu_time_ns: u64,
    /// CPU time / wall time: the share of one core the monitor used.
    pub cpu_fraction: f64,
}

/// The monitor's sockets and subscribers.
struct Ports {
    transport: Transport,
    gains: crate::transport::GainReader,
    status: crate::transport::Subscriber<crate::protocol::StatusMsg>,
    inputs: crate::transport::InputReader,
    telemetry: crate::transport::Subscriber<crate::protocol::TelemetryMsg>,
    /// Taken once the loop runs.
    states: Option<StateReader>,
}

impl Ports {
    /// Everything waiting, into the core.
    fn drain(&mut self, core: &mut MonitorCore) -> Result<(), MonitorError> {
        while let Some(g) = self.gains.receive()? {
            core.on_gain(&g);
        }
        while let Some(s) = self.status.receive()? {
            let s = *s;
            if s.validate().is_ok() {
                core.on_status(&s);
            }
        }
        let mut inputs = Vec::new();
        while let Some(u) = self.inputs.receive()? {
            inputs.push(u);
        }
        if self.states.is_none() && !inputs.is_empty() {
            self.states = Some(self.transport.state_subscriber(STATE_WATCH_BUFFER)?);
        }
        if let Some(states) = &self.states {
            while let Some(s) = states.receive()? {
                if s.validate(None).is_ok() {
                    core.on_state(&s);
                }
            }
        }
        for u in &inputs {
            core.on_input(u);
        }
        while let Some(t) = self.telemetry.receive()? {
            let t = *t;
            if t.validate(None).is_ok() {
                core.on_telemetry(&t);
            }
        }
        Ok(())
    }
}

/// Watches the loop until its run ends (or a signal, or `duration`).
pub fn run_monitor(opts: &MonitorOptions) -> Result<MonitorReport, MonitorError> {
    let start = now_ns();
    let cpu0 = crate::clock::cpu_time_ns();
    let transport = Transport::open_as(&opts.loop_name, "monitor")?;
    let mut ports = Ports {
        gains: transport.gain_subscriber()?,
        status: transport.status_subscriber()?,
        inputs: transport.input_watcher(64)?,
        telemetry: transport.telemetry_subscriber()?,
        states: None,
        transport,
    };
    if opts.states_at_start {
        ports.states = Some(ports.transport.state_subscriber(STATE_WATCH_BUFFER)?);
    }
    let udp = match opts.udp {
        Some(to) => {
            let bind: SocketAddr = if to.is_ipv4() {
                "0.0.0.0:0"
                    .parse()
                    .map_err(|_| MonitorError::Udp("bind".into()))?
            } else {
                "[::]:0"
                    .parse()
                    .map_err(|_| MonitorError::Udp("bind".into()))?
            };
            let s = UdpSocket::bind(bind)
                .map_err(|e| MonitorError::Udp(format!("cannot open a UDP socket: {e}")))?;
            // Never wait on the network: a datagram that cannot go now is dropped.
            s.set_nonblocking(true)
                .map_err(|e| MonitorError::Udp(e.to_string()))?;
            Some((s, to))
        }
        None => None,
    };
    let page = match opts.http {
        Some(addr) => Some(http::PageServer::start(addr)?),
        None => None,
    };
    let mut report = MonitorReport {
        loop_name: opts.loop_name.clone(),
        pid: std::process::id(),
        udp: opts.udp.map(|a| a.to_string()),
        http: page.as_ref().map(|p| format!("http://{}/", p.addr)),
        ..MonitorReport::default()
    };
    eprintln!(
        "[monitor] loop `{}`: waiting for the run; UDP feed {}, page {}",
        opts.loop_name,
        report.udp.as_deref().unwrap_or("off"),
        report
            .http
            .as_deref()
            .unwrap_or("off (--http 127.0.0.1:PORT)")
    );
    let mut core = MonitorCore::new();
    let mut next_flush = now_ns();
    let mut stopped_at: Option<u64> = None;
    let mut statuses_sent = 0;
    let end = opts
        .duration
        .map(|d| start.saturating_add(d.as_nanos() as u64));
    let outcome = loop {
        ports.drain(&mut core)?;
        let now = now_ns();
        let ended =
            core.ended() || stopped_at.is_some_and(|t| now.saturating_sub(t) > 2_000_000_000);
        if core.stopped && stopped_at.is_none() {
            stopped_at = Some(now);
        }
        if now >= next_flush || ended {
            next_flush = now + opts.flush_every.as_nanos() as u64;
            let rows = core.flush(ended);
            let status_changed = core.counts.statuses != statuses_sent;
            statuses_sent = core.counts.statuses;
            if let Some((sock, to)) = &udp {
                for d in core.datagrams(&rows) {
                    match sock.send_to(&d, to) {
                        Ok(n) => {
                            report.datagrams_sent += 1;
                            report.bytes_sent += n as u64;
                        }
                        Err(_) => report.datagrams_failed += 1,
                    }
                }
            }
            if let Some(p) = &page {
                if !rows.is_empty() || status_changed || ended {
                    if let Ok(json) = serde_json::to_string(&core.page_update(&rows)) {
                        p.publish(json);
                        report.page_updates += 1;
                    }
                }
            }
        }
        if ended {
            if opts.follow {
                eprintln!("[monitor] the run ended; watching for the next one (--follow)");
                stopped_at = None;
                core.stopped = false;
            } else {
                break "ended";
            }
        }
        if end.is_some_and(|e| now >= e) {
            break "stopped";
        }
        if core.counts.inputs == 0 && now.saturating_sub(start) > opts.wait.as_nanos() as u64 {
            return Err(MonitorError::NoLoop {
                loop_name: opts.loop_name.clone(),
                seconds: opts.wait.as_secs_f64(),
            });
        }
        // Asleep until the next flush: the buffers hold far more than one
        // flush's samples (inputs: 64, i.e. 64 ms at 1 kHz).
        let nap = Duration::from_nanos(next_flush.saturating_sub(now_ns()).min(50_000_000));
        if !ports.transport.sleep(nap) {
            break "stopped";
        }
    };
    report.outcome = outcome.into();
    report.counts = core.counts;
    report.page_clients = page.as_ref().map_or(0, |p| p.clients());
    if let Some(s) = core.status() {
        report.phase = Some(crate::protocol::status_phase_name(s.phase).into());
        report.verdict = Some(crate::protocol::status_verdict_name(s.verdict).into());
    }
    report.wall_time_ns = now_ns() - start;
    report.cpu_time_ns = crate::clock::cpu_time_ns() - cpu0;
    report.cpu_fraction = report.cpu_time_ns as f64 / report.wall_time_ns.max(1) as f64;
    eprintln!(
        "[monitor] {}: {} states, {} inputs, {} telemetry seen ({} steps missed by the monitor); {} datagrams sent ({} refused), {} page updates; {:.2} % of a core",
        report.outcome,
        core.counts.states,
        core.counts.inputs,
        core.counts.telemetry,
        core.counts.states_missed_by_monitor,
        report.datagrams_sent,
        report.datagrams_failed,
        report.page_updates,
        report.cpu_fraction * 100.0
    );
    if let Some(path) = &opts.report {
        let text = serde_json::to_string_pretty(&report).map_err(|e| MonitorError::Report {
            path: path.clone(),
            message: e.to_string(),
        })?;
        crate::files::write_private(path, text.as_bytes()).map_err(|e| MonitorError::Report {
            path: path.clone(),
            message: e.to_string(),
        })?;
    }
    Ok(report)
}

/// A monitor started by a launcher (`stabilizer run --monitor`).
pub struct MonitorChild {
    child: std::process::Child,
    report: PathBuf,
}

impl MonitorChild {
    /// Starts `stabilizer monitor` (from `bin_dir`) on the loop with
    /// `args` added; its report goes to `report`.
    pub fn spawn(
        bin_dir: &std::path::Path,
        loop_name: &str,
        domain: Option<&str>,
        states_at_start: bool,
        args: &[String],
        report: &std::path::Path,
    ) -> Result<Self, MonitorError> {
        let bin = bin_dir.join("stabilizer");
        let mut cmd = std::process::Command::new(&bin);
        cmd.args(["monitor", "--loop", loop_name]);
        if let Some(d) = domain {
            cmd.args(["--domain", d]);
        }
        if states_at_start {
            cmd.arg("--states-at-start");
        }
        cmd.args(args).arg("--report").arg(report);
        let _ = std::fs::remove_file(report);
        let child = cmd
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .spawn()
            .map_err(|e| {
                MonitorError::Spawn(format!(
                    "cannot start {}: {e} (build all binaries: cargo build --release)",
                    bin.display()
                ))
            })?;
        Ok(MonitorChild {
            child,
            report: report.to_path_buf(),
        })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits up to `grace` for it to end with the run (it does, at the
    /// plant's STOP and the estimator's last status), else stops it
    /// (SIGTERM); returns its report, if it wrote one.
    pub fn finish(mut self, grace: Duration) -> Option<serde_json::Value> {
        if !crate::child::wait_until(&mut self.child, std::time::Instant::now() + grace) {
            crate::child::stop(&mut self.child, Duration::from_millis(200));
        }
        crate::child::read_report(&self.report)
    }
}

/// `--http` / `--udp` values: `PORT` (on 127.0.0.1: localhost only) or
/// `HOST:PORT`.
pub fn parse_addr(s: &str) -> Result<SocketAddr, String> {
    if let Ok(port) = s.parse::<u16>() {
        return Ok(SocketAddr::from(([127, 0, 0, 1], port)));
    }
    use std::net::ToSocketAddrs;
    s.to_socket_addrs()
        .map_err(|e| {
            format!("`{s}` is no address ({e}); give PORT or HOST:PORT, e.g. 127.0.0.1:8080")
        })?
        .next()
        .ok_or_else(|| format!("`{s}` resolves to no address; give PORT or HOST:PORT"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bare_port_is_localhost_and_bad_addresses_say_what_to_give() {
        assert_eq!(parse_addr("8080").unwrap().to_string(), "127.0.0.1:8080");
        assert_eq!(parse_addr("0.0.0.0:9").unwrap().to_string(), "0.0.0.0:9");
        let e = parse_addr("no-such-host-here.invalid:x").unwrap_err();
        assert!(e.contains("HOST:PORT"), "{e}");
    }
}
