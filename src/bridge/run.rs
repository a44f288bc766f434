//! The bridge itself (cargo feature `zenoh`): two forwarding threads, one
//! per direction, each with its own iceoryx2 node, around one zenoh
//! session, and a reporter thread (normal priority) that rewrites the
//! report file.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;

use super::{BridgeError, BridgeOptions, BridgeReport, Side, key, liveliness_key};
use crate::clock::now_ns;
use crate::config::WaitStrategy;
use crate::protocol::{GainMsg, InputMsg, StateMsg, TelemetryMsg};
use crate::report::LatencyHistogram;
use crate::transport::{STATE_BUFFER, Transport};
use crate::wait::{StateWait, StateWaiter};

/// Steps remembered for matching an input to its state (a power of two).
const RING: usize = 4096;

#[derive(Clone, Copy, Default)]
struct Slot {
    step: u64,
    valid: bool,
    /// Plant side: when x(step) was put on zenoh; service side: when it
    /// came in from zenoh.
    at_ns: u64,
    /// Plant side: the step's input deadline (plant clock, same host).
    deadline_ns: u64,
}

/// The hops' histograms: in [`Shared`] the samples since the reporter's
/// last drain, in [`Reporter`] every sample of the run.
#[derive(Default)]
struct Hops {
    plant_to_zenoh: LatencyHistogram,
    away: LatencyHistogram,
    remote: LatencyHistogram,
    network: LatencyHistogram,
    turnaround: LatencyHistogram,
}

impl Hops {
    fn each(&mut self) -> [&mut LatencyHistogram; 5] {
        [
            &mut self.plant_to_zenoh,
            &mut self.away,
            &mut self.remote,
            &mut self.network,
            &mut self.turnaround,
        ]
    }
}

struct Shared {
    report: BridgeReport,
    ring: Vec<Slot>,
    hops: Hops,
}

impl Shared {
    fn slot(&mut self, step: u64) -> &mut Slot {
        &mut self.ring[(step as usize) & (RING - 1)]
    }
}

/// The report's keeper, on a thread of its own at normal priority: every
/// [`REPORT_EVERY`] it takes the hops' samples out of [`Shared`] (a swap
/// of five histograms under the lock), adds them to the run's, and
/// rewrites the report file. The quantiles of five histograms and the
/// file take about 1 ms; on a forwarding thread (as before) that was a
/// missed 1 kHz step every 500 ms, and 300 us of it under the lock the
/// zenoh callbacks take.
struct Reporter {
    total: Hops,
    /// Zeroed histograms, swapped into [`Shared`] at each drain.
    spare: Hops,
}

const REPORT_EVERY: Duration = Duration::from_millis(500);

impl Reporter {
    fn new() -> Self {
        Reporter {
            total: Hops::default(),
            spare: Hops::default(),
        }
    }

    /// The report as of now, with every sample recorded so far.
    fn drain(&mut self, shared: &SharedRef) -> BridgeReport {
        let mut r = {
            let mut sh = lock(shared);
            std::mem::swap(&mut sh.hops, &mut self.spare);
            sh.report.clone()
        };
        for (total, new) in self.total.each().into_iter().zip(self.spare.each()) {
            total.add(new);
            new.reset();
        }
        let t = &self.total;
        r.hops.plant_to_zenoh_ns = t.plant_to_zenoh.summary();
        r.hops.away_ns = t.away.summary();
        r.hops.remote_ns = t.remote.summary();
        r.hops.network_ns = t.network.summary();
        r.hops.turnaround_ns = t.turnaround.summary();
        r
    }

    /// Drains and writes the report every [`REPORT_EVERY`] until `stop`;
    /// returns itself for the final report.
    fn run(mut self, opts: &BridgeOptions, shared: &SharedRef, stop: &AtomicBool) -> Self {
        // Threads inherit the bridge's SCHED_FIFO: this one gives it up.
        crate::clock::set_normal();
        let mut next = Instant::now();
        while !stop.load(Ordering::SeqCst) {
            if Instant::now() >= next {
                next = Instant::now() + REPORT_EVERY;
                let r = self.drain(shared);
                if let Some(path) = &opts.report {
                    if let Err(e) = crate::report::write_json_atomic(path, &r) {
                        eprintln!("[bridge] cannot write {}: {e}", path.display());
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self
    }
}

type SharedRef = Arc<Mutex<Shared>>;

fn lock(s: &SharedRef) -> std::sync::MutexGuard<'_, Shared> {
    // A panicking thread leaves plain counters behind: still usable.
    s.lock().unwrap_or_else(|p| p.into_inner())
}

fn zerr(what: &str) -> impl Fn(zenoh::Error) -> BridgeError + '_ {
    move |e| BridgeError::Zenoh(format!("{what}: {e}"))
}

/// The zenoh configuration: the file (if any), peer mode, the endpoints of
/// the flags, multicast scouting off unless asked or set in the file.
pub(super) fn zenoh_config(opts: &BridgeOptions) -> Result<zenoh::Config, BridgeError> {
    let mut config = match &opts.zenoh_config {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| BridgeError::Config(format!("cannot read {}: {e}", path.display())))?,
        None => zenoh::Config::default(),
    };
    if opts.zenoh_config.is_none() && opts.connect.is_empty() && opts.listen.is_empty() {
        return Err(BridgeError::Config(
            "no endpoint: give --listen tcp/0.0.0.0:7447 on one side and --connect tcp/HOST:7447 on the other, or --zenoh-config FILE"
                .into(),
        ));
    }
    let set = |config: &mut zenoh::Config, k: &str, v: String| {
        config
            .insert_json5(k, &v)
            .map_err(|e| BridgeError::Config(format!("{k} = {v}: {e}")))
    };
    if opts.zenoh_config.is_none() {
        set(&mut config, "mode", "\"peer\"".into())?;
        set(
            &mut config,
            "scouting/multicast/enabled",
            opts.multicast_scouting.to_string(),
        )?;
        // Reconnect quickly after the other side restarts.
        set(
            &mut config,
            "connect/retry",
            r#"{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}"#.into(),
        )?;
        // Room for 16 batches per priority where zenoh keeps 2: every put
        // here is express (a batch of its own), so on a loaded machine two
        // puts in a stall of zenoh's TX task used up the queue and the
        // third was dropped after 1 ms (8 of 1041 telemetry samples in a
        // test with 7 processes on 2 cores). 16 x 64 KiB, allocated lazily.
        for prio in ["real_time", "interactive_high"] {
            set(
                &mut config,
                &format!("transport/link/tx/queue/size/{prio}"),
                "16".into(),
            )?;
        }
        // zenoh's low-latency unicast transport (no batching, no priority
        // queues; it needs QoS off): measured faster on the 1 kHz loop
        // (BENCHMARKS.md, "The zenoh transport"). zenoh uses it only if
        // both sides ask for it (else its normal transport): a
        // --zenoh-config file replaces these defaults, so it says
        // `transport: { unicast: { lowlatency: true, qos: { enabled: false } } }`
        // on both hosts for the same speed.
        set(&mut config, "transport/unicast/lowlatency", "true".into())?;
        set(&mut config, "transport/unicast/qos/enabled", "false".into())?;
    } else if opts.multicast_scouting {
        set(&mut config, "scouting/multicast/enabled", "true".into())?;
    }
    for (k, list) in [
        ("connect/endpoints", &opts.connect),
        ("listen/endpoints", &opts.listen),
    ] {
        if !list.is_empty() {
            let v = serde_json::to_string(list).map_err(|e| BridgeError::Config(e.to_string()))?;
            set(&mut config, k, v)?;
        }
    }
    Ok(config)
}

/// What [`zenoh_config`] chose for the transport, for the report.
fn zenoh_transport(opts: &BridgeOptions) -> String {
    match &opts.zenoh_config {
        Some(f) => format!("as configured in {}", f.display()),
        None => "built in: zenoh's low-latency unicast transport, QoS off (zenoh falls back to its normal transport if the other side does not ask for it too)".into(),
    }
}

/// Runs the bridge until SIGTERM or SIGINT; returns its final report
/// (also written to `opts.report`).
pub fn run_bridge(opts: &BridgeOptions) -> Result<BridgeReport, BridgeError> {
    crate::protocol::validate_loop_name(&opts.loop_name)?;
    let config = zenoh_config(opts)?;
    // Before zenoh starts its threads: they inherit the policy.
    let realtime = opts.rt_priority.map(|p| {
        let r = crate::clock::set_fifo(p);
        let text = match &r {
            Ok(a) => format!("applied {a}"),
            Err(e) => format!("refused {e}"),
        };
        eprintln!("[bridge] --rt-priority: {text}");
        text
    });
    // The downlink thread's node first: it also removes what a killed
    // predecessor left behind, before this bridge takes the publishers.
    let local = Transport::open_as(&opts.loop_name, "bridge")?;
    let session = zenoh::open(config).wait().map_err(zerr(
        "cannot open the zenoh session (is the --listen port free?)",
    ))?;
    let started = Instant::now();
    let shared: SharedRef = Arc::new(Mutex::new(Shared {
        report: BridgeReport {
            side: opts.side.name().into(),
            loop_name: opts.loop_name.clone(),
            domain: crate::transport::domain().map(str::to_string),
            pid: std::process::id(),
            zenoh_id: session.zid().to_string(),
            status: "running".into(),
            realtime,
            zenoh_transport: zenoh_transport(opts),
            ..BridgeReport::default()
        },
        ring: vec![Slot::default(); RING],
        hops: Hops::default(),
    }));
    let other = match opts.side {
        Side::Plant => Side::Service,
        Side::Service => Side::Plant,
    };
    // The other side's presence, from its liveliness token.
    let remote_up = Arc::new(AtomicBool::new(false));
    let _presence = {
        let remote_up = remote_up.clone();
        let shared = shared.clone();
        session
            .liveliness()
            .declare_subscriber(liveliness_key(&opts.loop_name, other))
            .history(true)
            .callback(move |s| {
                let mut sh = lock(&shared);
                match s.kind() {
                    SampleKind::Put => {
                        if !remote_up.swap(true, Ordering::SeqCst) {
                            if sh.report.remote_seen_after_ms.is_none() {
                                sh.report.remote_seen_after_ms =
                                    Some(started.elapsed().as_millis() as u64);
                            } else {
                                sh.report.counters.remote_returned += 1;
                            }
                        }
                    }
                    SampleKind::Delete => {
                        if remote_up.swap(false, Ordering::SeqCst) {
                            sh.report.counters.remote_lost += 1;
                        }
                    }
                }
            })
            .wait()
            .map_err(zerr("cannot watch the other bridge's liveliness token"))?
    };
    eprintln!(
        "[bridge] {} side of loop `{}` (iceoryx2 domain {}), zenoh id {}; connect {:?}, listen {:?}",
        opts.side.name(),
        opts.loop_name,
        crate::transport::domain().unwrap_or("default"),
        session.zid(),
        opts.connect,
        opts.listen
    );
    let stop = Arc::new(AtomicBool::new(false));
    let reporter_stop = AtomicBool::new(false);
    let (result, mut reporter) = std::thread::scope(|scope| {
        let reporter = std::thread::Builder::new()
            .name("bridge-report".into())
            .spawn_scoped(scope, || Reporter::new().run(opts, &shared, &reporter_stop));
        let result = match opts.side {
            Side::Plant => plant_side(opts, &session, local, &shared, &remote_up, &stop),
            Side::Service => service_side(opts, &session, local, &shared, &remote_up, &stop),
        };
        stop.store(true, Ordering::SeqCst);
        reporter_stop.store(true, Ordering::SeqCst);
        // No reporter thread (it could not start, or it panicked): the
        // final report is drained here instead.
        let reporter = reporter
            .ok()
            .and_then(|h| h.join().ok())
            .unwrap_or_else(Reporter::new);
        (result, reporter)
    });
    let mut report = reporter.drain(&shared);
    report.status = "stopped".into();
    if let Some(path) = &opts.report {
        crate::report::write_json_atomic(path, &report).map_err(|source| BridgeError::Report {
            path: path.clone(),
            source,
        })?;
    }
    let _ = session.close().wait();
    result.map(|()| report)
}

fn put_publisher<'a>(
    session: &'a zenoh::Session,
    k: String,
) -> Result<zenoh::pubsub::Publisher<'a>, BridgeError> {
    session
        .declare_publisher(k.clone())
        // Never block the forwarding thread: a sample the network cannot
        // take now is of no use to a real-time loop later.
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::RealTime)
        // No batching: each sample goes out at once.
        .express(true)
        .wait()
        .map_err(|e| BridgeError::Zenoh(format!("cannot declare the publisher on {k}: {e}")))
}

/// The gains' publisher. Like every put of a bridge it never blocks on
/// the network; instead the service side puts the newest gains again
/// every [`GAIN_REPEAT`] (the plant keeps each id once), so a gain lost
/// on the way, or sent while the plant-side bridge was down, still
/// arrives.
fn gain_put_publisher<'a>(
    session: &'a zenoh::Session,
    k: String,
) -> Result<zenoh::pubsub::Publisher<'a>, BridgeError> {
    session
        .declare_publisher(k.clone())
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::InteractiveHigh)
        .wait()
        .map_err(|e| BridgeError::Zenoh(format!("cannot declare the publisher on {k}: {e}")))
}

/// The plant-side bridge wakes this long before a state is due (the
/// controller's default `--wake-margin-us`).
const UPLINK_WAKE_MARGIN_NS: u64 = 150_000;
/// ... and spins this long past its due time before blocking (the
/// controller's default `--late-budget-us`).
const UPLINK_LATE_BUDGET_NS: u64 = 100_000;

/// The service side puts its newest [`GAINS_KEPT`] gains again this often.
const GAIN_REPEAT: Duration = Duration::from_millis(200);
/// Gains the service side keeps to put again (the gain service's history).
const GAINS_KEPT: usize = 8;

/// What the plant side's downlink thread publishes locally.
enum Down {
    /// An input's bytes, the remote turnaround attached, its arrival time.
    Input(Vec<u8>, Option<u64>, u64),
    /// A gain's bytes.
    Gain(Vec<u8>),
}

/// Plant side: local state/telemetry -> zenoh (this thread), zenoh input
/// and gain -> local (a second thread with its own node).
fn plant_side(
    opts: &BridgeOptions,
    session: &zenoh::Session,
    local: Transport,
    shared: &SharedRef,
    remote_up: &Arc<AtomicBool>,
    stop: &Arc<AtomicBool>,
) -> Result<(), BridgeError> {
    let _token = session
        .liveliness()
        .declare_token(liveliness_key(&opts.loop_name, Side::Plant))
        .wait()
        .map_err(zerr("cannot declare this bridge's liveliness token"))?;
    let state_pub = put_publisher(session, key(&opts.loop_name, "state"))?;
    let telemetry_pub = put_publisher(session, key(&opts.loop_name, "telemetry"))?;
    let (_inputs, down) = start_input_path(opts, session, shared, stop)?;
    // Subscribe to the plant only once the service side is there: the
    // plant waits for its subscribers before the first tick.
    if !wait_for_service_side(opts, &local, remote_up, stop) {
        stop.store(true, Ordering::SeqCst);
        let _ = down.join();
        return Ok(());
    }
    let states = local.state_subscriber(STATE_BUFFER)?;
    let telemetry = local.telemetry_subscriber()?;
    let listener = local.state_listener()?;
    eprintln!(
        "[bridge] service side of loop `{}` is there: forwarding the plant's states",
        opts.loop_name
    );
    let mut batch: Vec<StateMsg> = Vec::with_capacity(64);
    // Wait for the plant's states as the controller does (adaptive, on the
    // plant's tick grid): asleep until shortly before the next state is
    // due, spinning through its due time, then blocking on `state.event`.
    // A built-in plant under `adaptive` notifies only before its tick (not
    // after each state), so a bridge that only blocked found each state
    // at its next timeout: plant -> zenoh p50 130 us at 1 kHz.
    let mut waiter = StateWaiter::new(
        WaitStrategy::Adaptive,
        UPLINK_WAKE_MARGIN_NS,
        UPLINK_LATE_BUDGET_NS,
    );
    while !(local.stop_requested() || stop.load(Ordering::SeqCst)) {
        // States first, then telemetry, then send telemetry before states:
        // the plant publishes a step's telemetry before the next state and
        // all pending telemetry before its STOP state, and so it arrives.
        batch.clear();
        let arrived = now_ns();
        while let Some(s) = states.receive()? {
            batch.push(s);
            if batch.len() >= 1024 {
                break;
            }
        }
        while let Some(t) = telemetry.receive()? {
            let t: TelemetryMsg = *t;
            let ok = telemetry_pub
                .put(crate::protocol::telemetry_bytes(&t))
                .wait()
                .is_ok();
            let mut sh = lock(shared);
            if ok {
                sh.report.counters.telemetry_forwarded += 1;
            } else {
                sh.report.counters.dropped += 1;
            }
        }
        for s in &batch {
            put_state(s, &state_pub, shared, remote_up.load(Ordering::SeqCst));
            waiter.on_state(s.header.step, s.header.timestamp_ns, s.period_ns, arrived);
        }
        if batch.is_empty() {
            match waiter.action(now_ns()) {
                StateWait::Spin => std::hint::spin_loop(),
                StateWait::SleepUntil(t) => {
                    let _ = listener.wait_until(t);
                }
                // A plant that does not notify each state (spin) is
                // polled every 500 us at worst.
                StateWait::Block(_) => {
                    let _ = listener.wait_until(now_ns() + 500_000);
                }
            }
        }
    }
    stop.store(true, Ordering::SeqCst);
    let _ = down.join();
    Ok(())
}

/// One direction's zenoh subscribers (kept alive while it runs) and the
/// thread that publishes what they receive on the local services.
type Forwarding = (
    [zenoh::pubsub::Subscriber<()>; 2],
    std::thread::JoinHandle<()>,
);

/// The zenoh subscriber of the inputs and the thread that publishes them
/// locally, in arrival order.
fn start_input_path(
    opts: &BridgeOptions,
    session: &zenoh::Session,
    shared: &SharedRef,
    stop: &Arc<AtomicBool>,
) -> Result<Forwarding, BridgeError> {
    let (tx, rx) = mpsc::channel::<Down>();
    let tx_gain = tx.clone();
    let inputs = session
        .declare_subscriber(key(&opts.loop_name, "input"))
        .callback(move |s| {
            let at = now_ns();
            let remote = s.attachment().and_then(|a| {
                let b = a.to_bytes();
                <[u8; 8]>::try_from(&b[..]).ok().map(u64::from_le_bytes)
            });
            let _ = tx.send(Down::Input(s.payload().to_bytes().into_owned(), remote, at));
        })
        .wait()
        .map_err(zerr("cannot subscribe to the inputs on zenoh"))?;
    let gains = session
        .declare_subscriber(key(&opts.loop_name, "gain"))
        .callback(move |s| {
            let _ = tx_gain.send(Down::Gain(s.payload().to_bytes().into_owned()));
        })
        .wait()
        .map_err(zerr("cannot subscribe to the gains on zenoh"))?;
    let loop_name = opts.loop_name.clone();
    let shared = shared.clone();
    let stop = stop.clone();
    let down = std::thread::Builder::new()
        .name("bridge-input".into())
        .spawn(move || plant_downlink(&loop_name, rx, &shared, &stop))
        .map_err(|e| BridgeError::Zenoh(format!("cannot start the input thread: {e}")))?;
    Ok(([inputs, gains], down))
}

/// Waits until the service-side bridge is announced (`true`), or a stop
/// (`false`), saying every 5 s what it waits for.
fn wait_for_service_side(
    opts: &BridgeOptions,
    local: &Transport,
    remote_up: &AtomicBool,
    stop: &AtomicBool,
) -> bool {
    let mut waited = Instant::now();
    while !remote_up.load(Ordering::SeqCst) {
        if local.stop_requested() || stop.load(Ordering::SeqCst) {
            return false;
        }
        if waited.elapsed() > Duration::from_secs(5) {
            eprintln!(
                "[bridge] still waiting for the service-side bridge of loop `{}` on zenoh (key {})",
                opts.loop_name,
                liveliness_key(&opts.loop_name, Side::Service)
            );
            waited = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    true
}

/// Puts one state on zenoh, noting when (to match its input), and counts
/// it: forwarded, or dropped (zenoh refused it, or no service side).
fn put_state(
    s: &StateMsg,
    state_pub: &zenoh::pubsub::Publisher<'_>,
    shared: &SharedRef,
    remote_up: bool,
) {
    let period = s.period_ns;
    let margin = (period / 10).min(20_000);
    let at = now_ns();
    // Noted before the put: the answer may come back at once.
    *lock(shared).slot(s.header.step) = Slot {
        step: s.header.step,
        valid: true,
        at_ns: at,
        deadline_ns: s.header.timestamp_ns + period.saturating_sub(margin),
    };
    let ok = state_pub.put(s.to_bytes()).wait().is_ok();
    let mut sh = lock(shared);
    if !ok {
        sh.report.counters.dropped += 1;
    } else if !remote_up {
        sh.report.counters.dropped += 1;
        sh.report.counters.dropped_no_remote += 1;
    } else {
        sh.report.counters.states_forwarded += 1;
        sh.hops
            .plant_to_zenoh
            .record(at.saturating_sub(s.header.timestamp_ns));
    }
}

fn plant_downlink(
    loop_name: &str,
    rx: mpsc::Receiver<Down>,
    shared: &SharedRef,
    stop: &AtomicBool,
) {
    let run = || -> Result<(), BridgeError> {
        let local = Transport::open_as(loop_name, "bridge")?;
        let inputs = local.input_publisher(crate::transport::DEFAULT_SLICE_HINT)?;
        let notifier = local.input_notifier()?;
        let mut gains: Option<crate::transport::GainWriter> = None;
        let mut seen_gains = std::collections::HashSet::new();
        while !stop.load(Ordering::SeqCst) {
            let (bytes, remote, at) = match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(Down::Input(bytes, remote, at)) => (bytes, remote, at),
                Ok(Down::Gain(bytes)) => {
                    let msg = crate::protocol::gain_from_bytes(&bytes)
                        .filter(|m: &GainMsg| m.validate(None).is_ok());
                    let Some(msg) = msg else {
                        let mut sh = lock(shared);
                        sh.report.counters.dropped += 1;
                        sh.report.counters.dropped_malformed += 1;
                        continue;
                    };
                    if !seen_gains.insert(msg.gain_id) {
                        continue; // the service side's repeat of a gain already here
                    }
                    // The gain service on this host, opened at the first gain;
                    // a failure there costs the fallback, never the inputs.
                    if gains.is_none() {
                        match local.gain_publisher(msg.l.len() + msg.dither_std.len()) {
                            Ok(w) => gains = Some(w),
                            Err(e) => {
                                if lock(shared).report.counters.dropped == 0 {
                                    eprintln!(
                                        "[bridge] cannot publish the gains on this host ({e}): the plant's fallback gets none"
                                    );
                                }
                            }
                        }
                    }
                    let sent = gains.as_ref().is_some_and(|w| w.send(&msg).is_ok());
                    let mut sh = lock(shared);
                    if sent {
                        sh.report.counters.gains_forwarded += 1;
                    } else {
                        sh.report.counters.dropped += 1;
                    }
                    continue;
                }
                Err(_) => continue,
            };
            let msg = crate::protocol::input_from_bytes(&bytes)
                .filter(|m: &InputMsg| m.validate(None).is_ok());
            let Some(msg) = msg else {
                let mut sh = lock(shared);
                sh.report.counters.dropped += 1;
                sh.report.counters.dropped_malformed += 1;
                continue;
            };
            let sent = inputs.send(&msg).is_ok();
            let _ = notifier.notify();
            let mut sh = lock(shared);
            if !sent {
                sh.report.counters.dropped += 1;
                continue;
            }
            sh.report.counters.inputs_forwarded += 1;
            let slot = *sh.slot(msg.header.step);
            if slot.valid && slot.step == msg.header.step {
                let away = at.saturating_sub(slot.at_ns);
                sh.hops.away.record(away);
                if let Some(r) = remote {
                    sh.hops.remote.record(r);
                    sh.hops.network.record(away.saturating_sub(r));
                }
                if at > slot.deadline_ns {
                    sh.report.counters.late += 1;
                }
            }
        }
        Ok(())
    };
    if let Err(e) = run() {
        eprintln!("[bridge] input thread: {e}");
        stop.store(true, Ordering::SeqCst);
    }
}

enum Incoming {
    State(StateMsg, u64),
    Telemetry(TelemetryMsg),
    Malformed,
}

/// Service side: zenoh state/telemetry -> local (a second thread), local
/// input -> zenoh (this thread).
fn service_side(
    opts: &BridgeOptions,
    session: &zenoh::Session,
    local: Transport,
    shared: &SharedRef,
    _remote_up: &Arc<AtomicBool>,
    stop: &Arc<AtomicBool>,
) -> Result<(), BridgeError> {
    let input_pub = put_publisher(session, key(&opts.loop_name, "input"))?;
    let gain_pub = gain_put_publisher(session, key(&opts.loop_name, "gain"))?;
    let gains = local.gain_subscriber()?;
    let mut kept: std::collections::VecDeque<Vec<u8>> = std::collections::VecDeque::new();
    let mut last_repeat = Instant::now();
    let newest = Arc::new(AtomicU64::new(0));
    let (_subscribers, down) = start_state_path(opts, session, shared, stop, &newest)?;
    let inputs = local.input_subscriber(None)?;
    let listener = local.input_listener()?;
    let mut token = None;
    let mut waited = Instant::now();
    while !(local.stop_requested() || stop.load(Ordering::SeqCst)) {
        if token.is_none() {
            token = announce_when_subscribed(opts, session, &local, &mut waited)?;
        }
        let mut any = false;
        while let Some(u) = inputs.receive()? {
            any = true;
            put_input(&u, &input_pub, shared, &newest);
        }
        // The gains, for the plant's fallback (after the inputs: never
        // in the way of an answer), the newest ones put again now and then.
        while let Some(g) = gains.receive()? {
            let bytes = g.to_bytes();
            let ok = gain_pub.put(bytes.clone()).wait().is_ok();
            kept.push_back(bytes);
            if kept.len() > GAINS_KEPT {
                kept.pop_front();
            }
            let mut sh = lock(shared);
            if ok {
                sh.report.counters.gains_forwarded += 1;
            } else {
                sh.report.counters.dropped += 1;
            }
        }
        if last_repeat.elapsed() >= GAIN_REPEAT {
            last_repeat = Instant::now();
            for b in &kept {
                let _ = gain_pub.put(b.clone()).wait();
            }
        }
        if !any {
            let _ = listener.wait_until(now_ns() + 200_000);
        }
    }
    stop.store(true, Ordering::SeqCst);
    drop(token);
    let _ = down.join();
    Ok(())
}

/// The zenoh subscribers of the states and telemetry, feeding one channel
/// in zenoh's arrival order (telemetry before the STOP state), and the
/// thread that publishes them locally, once it has its publisher.
fn start_state_path(
    opts: &BridgeOptions,
    session: &zenoh::Session,
    shared: &SharedRef,
    stop: &Arc<AtomicBool>,
    newest: &Arc<AtomicU64>,
) -> Result<Forwarding, BridgeError> {
    let (tx, rx) = mpsc::channel::<Incoming>();
    let tx2 = tx.clone();
    let states = session
        .declare_subscriber(key(&opts.loop_name, "state"))
        .callback(move |s| {
            let at = now_ns();
            let m = crate::protocol::state_from_bytes(&s.payload().to_bytes())
                .filter(|m: &StateMsg| m.validate(None).is_ok());
            let _ = tx.send(match m {
                Some(m) => Incoming::State(m, at),
                None => Incoming::Malformed,
            });
        })
        .wait()
        .map_err(zerr("cannot subscribe to the states on zenoh"))?;
    let telemetry = session
        .declare_subscriber(key(&opts.loop_name, "telemetry"))
        .callback(move |s| {
            let m = crate::protocol::telemetry_from_bytes(&s.payload().to_bytes())
                .filter(|m: &TelemetryMsg| m.validate(None).is_ok());
            let _ = tx2.send(match m {
                Some(m) => Incoming::Telemetry(m),
                None => Incoming::Malformed,
            });
        })
        .wait()
        .map_err(zerr("cannot subscribe to the telemetry on zenoh"))?;
    let (ready_tx, ready_rx) = mpsc::channel::<Result<(), String>>();
    let down = {
        let loop_name = opts.loop_name.clone();
        let shared = shared.clone();
        let stop = stop.clone();
        let newest = newest.clone();
        std::thread::Builder::new()
            .name("bridge-state".into())
            .spawn(move || service_downlink(&loop_name, rx, &shared, &stop, &newest, ready_tx))
            .map_err(|e| BridgeError::Zenoh(format!("cannot start the state thread: {e}")))?
    };
    // The state publisher exists once the downlink thread says so.
    let failed = match ready_rx.recv() {
        Ok(Ok(())) => return Ok(([states, telemetry], down)),
        Ok(Err(e)) => e,
        Err(_) => "the state thread ended at start".to_string(),
    };
    let _ = down.join();
    Err(BridgeError::Zenoh(failed))
}

/// Once the controller and estimator are subscribed locally, announces
/// this side on zenoh (the plant side then subscribes to its plant);
/// until then says every 5 s what it waits for.
fn announce_when_subscribed(
    opts: &BridgeOptions,
    session: &zenoh::Session,
    local: &Transport,
    waited: &mut Instant,
) -> Result<Option<zenoh::liveliness::LivelinessToken>, BridgeError> {
    if local.state_subscribers() >= opts.min_subscribers {
        let token = session
            .liveliness()
            .declare_token(liveliness_key(&opts.loop_name, Side::Service))
            .wait()
            .map_err(zerr("cannot declare this bridge's liveliness token"))?;
        eprintln!(
            "[bridge] controller and estimator of loop `{}` are subscribed: announced to the plant side",
            opts.loop_name
        );
        return Ok(Some(token));
    }
    if waited.elapsed() > Duration::from_secs(5) {
        eprintln!(
            "[bridge] waiting for {} local subscribers of stabilizer/{}/state (the controller and estimator), {} so far",
            opts.min_subscribers,
            opts.loop_name,
            local.state_subscribers()
        );
        *waited = Instant::now();
    }
    Ok(None)
}

/// Puts one input on zenoh with its turnaround here attached, and counts
/// it: forwarded (late if a newer state already came), or dropped.
fn put_input(
    u: &InputMsg,
    input_pub: &zenoh::pubsub::Publisher<'_>,
    shared: &SharedRef,
    newest: &AtomicU64,
) {
    let at = now_ns();
    let (turnaround, late) = {
        let mut sh = lock(shared);
        let slot = *sh.slot(u.header.step);
        let t = (slot.valid && slot.step == u.header.step).then(|| at.saturating_sub(slot.at_ns));
        (t, u.header.step < newest.load(Ordering::SeqCst))
    };
    let mut put = input_pub.put(u.to_bytes());
    if let Some(t) = turnaround {
        put = put.attachment(t.to_le_bytes().to_vec());
    }
    let ok = put.wait().is_ok();
    let mut sh = lock(shared);
    if !ok {
        sh.report.counters.dropped += 1;
        return;
    }
    sh.report.counters.inputs_forwarded += 1;
    if late {
        sh.report.counters.late += 1;
    }
    if let Some(t) = turnaround {
        sh.hops.turnaround.record(t);
    }
}

fn service_downlink(
    loop_name: &str,
    rx: mpsc::Receiver<Incoming>,
    shared: &SharedRef,
    stop: &AtomicBool,
    newest: &AtomicU64,
    ready: mpsc::Sender<Result<(), String>>,
) {
    let open = || -> Result<_, BridgeError> {
        let local = Transport::open_as(loop_name, "bridge")?;
        let states = local.state_publisher_any(crate::transport::DEFAULT_SLICE_HINT)?;
        let telemetry = local.telemetry_publisher()?;
        let notifier = local.state_notifier()?;
        Ok((local, states, telemetry, notifier))
    };
    let (_local, states, telemetry, notifier) = match open() {
        Ok(v) => {
            let _ = ready.send(Ok(()));
            v
        }
        Err(e) => {
            let _ = ready.send(Err(e.to_string()));
            return;
        }
    };
    let mut session = 0;
    while !stop.load(Ordering::SeqCst) {
        let Ok(m) = rx.recv_timeout(Duration::from_millis(50)) else {
            continue;
        };
        match m {
            Incoming::State(s, at) => {
                if s.session != session {
                    // A restarted plant counts its steps from 0 again.
                    session = s.session;
                    newest.store(0, Ordering::SeqCst);
                }
                // Noted before the send: the controller may answer at once.
                newest.fetch_max(s.header.step, Ordering::SeqCst);
                *lock(shared).slot(s.header.step) = Slot {
                    step: s.header.step,
                    valid: true,
                    at_ns: at,
                    deadline_ns: 0,
                };
                let ok = states.send(&s).is_ok();
                let _ = notifier.notify();
                let mut sh = lock(shared);
                if ok {
                    sh.report.counters.states_forwarded += 1;
                } else {
                    sh.report.counters.dropped += 1;
                }
            }
            Incoming::Telemetry(t) => {
                let ok = telemetry.send(&t).is_ok();
                let mut sh = lock(shared);
                if ok {
                    sh.report.counters.telemetry_forwarded += 1;
                } else {
                    sh.report.counters.dropped += 1;
                }
            }
            Incoming::Malformed => {
                let mut sh = lock(shared);
                sh.report.counters.dropped += 1;
                sh.report.counters.dropped_malformed += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shared() -> SharedRef {
        Arc::new(Mutex::new(Shared {
            report: BridgeReport::default(),
            ring: vec![Slot::default(); RING],
            hops: Hops::default(),
        }))
    }

    #[test]
    fn the_reporter_counts_every_sample_across_its_drains() {
        let sh = shared();
        let mut r = Reporter::new();
        for ns in [100_000, 200_000, 300_000] {
            lock(&sh).hops.away.record(ns);
        }
        lock(&sh).report.counters.inputs_forwarded = 3;
        let first = r.drain(&sh);
        assert_eq!(first.hops.away_ns.count, 3);
        assert_eq!(first.counters.inputs_forwarded, 3);
        // The lock holder's histograms are fresh after a drain ...
        assert!(lock(&sh).hops.away.is_empty());
        for ns in [400_000, 500_000] {
            lock(&sh).hops.away.record(ns);
            lock(&sh).hops.turnaround.record(ns / 10);
        }
        // ... and the report keeps the run's whole record.
        let second = r.drain(&sh);
        assert_eq!(second.hops.away_ns.count, 5);
        assert_eq!(second.hops.turnaround_ns.count, 2);
        assert!(second.hops.away_ns.max >= 500_000);
        assert!((second.hops.away_ns.p50 as f64 - 300_000.0).abs() < 1_000.0);
        // A drain with nothing new changes nothing.
        assert_eq!(r.drain(&sh).hops.away_ns, second.hops.away_ns);
    }
}
