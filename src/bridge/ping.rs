//! Bare zenoh, for comparison with the bridge pair: `stabilizer
//! zenoh-ping` runs a ping-pong between two processes with the bridge's
//! own session configuration ([`super::run::zenoh_config`]) and the
//! publisher settings of its states and inputs (express, real-time
//! priority, congestion control drop), so the bench can state the
//! bridge's own cost as a ratio to zenoh's.
//!
//! The pong side answers from inside zenoh's callback (the least zenoh
//! can do); the ping side's main thread puts a sample, and its callback
//! hands the answer's arrival time back through a channel (as the
//! bridge's callbacks hand samples to its forwarding threads). Back to
//! back, or paced at a rate on absolute ticks like the loop. Every round
//! trip counts: one that gets no answer within the timeout is recorded
//! at the timeout and counted as lost.

use std::sync::mpsc;
use std::time::Duration;

use serde::Serialize;
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

use super::{BridgeError, BridgeOptions, key};
use crate::clock::{now_ns, sleep_until_ns};

/// How long a ping waits for its pong before it counts as lost.
const ANSWER_TIMEOUT: Duration = Duration::from_millis(100);
/// How long the ping side waits for the pong side to answer at all.
const READY_TIMEOUT: Duration = Duration::from_secs(20);

/// What to measure.
#[derive(Debug, Clone)]
pub struct PingOptions {
    /// The session: endpoints, config file (the bridge's options; its
    /// `loop_name` names the keys, `side` is ignored).
    pub net: BridgeOptions,
    /// `true`: the ping side (measures); `false`: the pong side (answers
    /// until the ping side says stop).
    pub ping: bool,
    /// Round trips to measure (after `warmup`).
    pub count: usize,
    pub warmup: usize,
    /// Pace the pings at this rate (absolute ticks); `None`: back to back.
    pub rate_hz: Option<f64>,
    /// Payload bytes (the state sample of a 3-state plant is 80).
    pub payload: usize,
    /// Pin this process to a CPU.
    pub cpu: Option<usize>,
}

/// The ping side's figures.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PingReport {
    pub count: usize,
    pub rate_hz: Option<f64>,
    pub payload: usize,
    pub lost: usize,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
    /// Round trips over 1 ms (the loop's period at 1 kHz), lost ones included.
    pub over_1ms: usize,
}

fn zerr(what: &str) -> impl Fn(zenoh::Error) -> BridgeError + '_ {
    move |e| BridgeError::Zenoh(format!("{what}: {e}"))
}

/// Runs one side; the ping side returns its report.
pub fn run_ping(opts: &PingOptions) -> Result<Option<PingReport>, BridgeError> {
    if let Some(c) = opts.cpu {
        crate::clock::pin_to_cpu(c).map_err(BridgeError::Config)?;
    }
    if let Some(p) = opts.net.rt_priority {
        // Before zenoh starts its threads: they inherit the policy.
        if let Err(e) = crate::clock::set_fifo(p) {
            eprintln!("[zenoh-ping] {e}: measuring at normal priority");
        }
    }
    let config = super::run::zenoh_config(&opts.net)?;
    let session = zenoh::open(config).wait().map_err(zerr(
        "cannot open the zenoh session (is the --listen port free?)",
    ))?;
    let (ping_key, pong_key) = (
        key(&opts.net.loop_name, "ping"),
        key(&opts.net.loop_name, "pong"),
    );
    if opts.ping {
        ping_side(opts, &session, &ping_key, &pong_key).map(Some)
    } else {
        pong_side(&session, &ping_key, &pong_key).map(|_| None)
    }
}

/// A stop: the ping side's last put (a payload of one byte).
const STOP: &[u8] = &[0xff];

fn pong_side(session: &zenoh::Session, ping_key: &str, pong_key: &str) -> Result<(), BridgeError> {
    let (stop_tx, stop_rx) = mpsc::channel::<()>();
    let answer = session.clone();
    let pong_key = pong_key.to_string();
    let _sub = session
        .declare_subscriber(ping_key.to_string())
        .callback(move |s| {
            let bytes = s.payload().to_bytes();
            if bytes.as_ref() == STOP {
                let _ = stop_tx.send(());
                return;
            }
            let _ = answer
                .put(pong_key.clone(), bytes.into_owned())
                .congestion_control(CongestionControl::Drop)
                .priority(Priority::RealTime)
                .express(true)
                .wait();
        })
        .wait()
        .map_err(zerr("cannot subscribe to the pings"))?;
    let _ = stop_rx.recv();
    Ok(())
}

fn ping_side(
    opts: &PingOptions,
    session: &zenoh::Session,
    ping_key: &str,
    pong_key: &str,
) -> Result<PingReport, BridgeError> {
    let (tx, rx) = mpsc::channel::<(u64, u64)>();
    let _sub = session
        .declare_subscriber(pong_key.to_string())
        .callback(move |s| {
            let at = now_ns();
            let b = s.payload().to_bytes();
            if let Some(seq) = b.get(..8).and_then(|h| <[u8; 8]>::try_from(h).ok()) {
                let _ = tx.send((u64::from_le_bytes(seq), at));
            }
        })
        .wait()
        .map_err(zerr("cannot subscribe to the pongs"))?;
    let publisher = session
        .declare_publisher(ping_key.to_string())
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::RealTime)
        .express(true)
        .wait()
        .map_err(zerr("cannot declare the ping publisher"))?;
    let mut payload = vec![0u8; opts.payload.max(8)];
    // Until the pong side answers (it may start later).
    let ready_by = now_ns() + READY_TIMEOUT.as_nanos() as u64;
    loop {
        payload[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        publisher
            .put(payload.clone())
            .wait()
            .map_err(zerr("cannot put a ping"))?;
        if rx.recv_timeout(Duration::from_millis(20)).is_ok() {
            break;
        }
        if now_ns() > ready_by {
            return Err(BridgeError::Zenoh(format!(
                "no pong within {} s: start `stabilizer zenoh-ping --side pong` with the matching --listen/--connect",
                READY_TIMEOUT.as_secs()
            )));
        }
    }
    while rx.try_recv().is_ok() {}
    let period = opts.rate_hz.map(|r| (1e9 / r) as u64);
    let mut rtts = Vec::with_capacity(opts.count);
    let mut lost = 0;
    let start = now_ns() + 1_000_000;
    for i in 0..(opts.warmup + opts.count) {
        if let Some(p) = period {
            sleep_until_ns(start + i as u64 * p);
        }
        let seq = i as u64;
        payload[..8].copy_from_slice(&seq.to_le_bytes());
        let t0 = now_ns();
        publisher
            .put(payload.clone())
            .wait()
            .map_err(zerr("cannot put a ping"))?;
        let deadline = t0 + ANSWER_TIMEOUT.as_nanos() as u64;
        let rtt = loop {
            let left = deadline.saturating_sub(now_ns());
            match rx.recv_timeout(Duration::from_nanos(left)) {
                Ok((s, at)) if s == seq => break Some(at - t0),
                Ok(_) => continue, // a late answer to an earlier ping
                Err(_) => break None,
            }
        };
        if i >= opts.warmup {
            match rtt {
                Some(r) => rtts.push(r),
                None => {
                    lost += 1;
                    rtts.push(ANSWER_TIMEOUT.as_nanos() as u64);
                }
            }
        }
    }
    let _ = publisher.put(STOP.to_vec()).wait();
    // Let the stop leave before the session closes.
    std::thread::sleep(Duration::from_millis(50));
    rtts.sort_unstable();
    let q = |f: f64| {
        rtts.get(((rtts.len() as f64 * f).ceil() as usize).saturating_sub(1))
            .copied()
            .unwrap_or(0)
    };
    Ok(PingReport {
        count: rtts.len(),
        rate_hz: opts.rate_hz,
        payload: payload.len(),
        lost,
        p50_ns: q(0.5),
        p90_ns: q(0.9),
        p99_ns: q(0.99),
        p999_ns: q(0.999),
        max_ns: rtts.last().copied().unwrap_or(0),
        over_1ms: rtts.iter().filter(|&&r| r > 1_000_000).count(),
    })
}
