//! Two-process round trips outside the control loop: the shared-memory
//! floor (one cache line), Unix domain and TCP sockets, and a bare iceoryx2
//! `[f64]` ping-pong. The bench is the pinger; a re-executed copy of itself
//! (`--child KIND`) is the ponger.
//!
//! Message format of the socket and iceoryx2 round trips: a 32-byte header
//! (sequence number, p, two spare words) followed by p f64 states; the reply
//! has the same size.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use stabilizer::clock::now_ns;

use super::attribution::Stage;

use super::common::{
    CPU_A, Guard, Hist, cpu_b, scratch_dir, set_affinity, spawn_self, unique, wait_child,
};

const HEADER: usize = 32;

/// Time limit of one size's measurement: 50 us per round trip on average,
/// at least 2 s (a machine that is much slower than that is reported with
/// fewer samples rather than stalling the bench).
fn max_time(n: usize) -> Duration {
    Duration::from_secs_f64((n as f64 * 50e-6).max(2.0))
}
const STOP: u64 = u64::MAX;

/// Pinning of a ping-pong pair: pinger on CPU_A, ponger on cpu_b().
fn cpus(pinned: bool) -> (Option<usize>, Option<usize>) {
    if pinned {
        (Some(CPU_A), Some(cpu_b()))
    } else {
        (None, None)
    }
}

// ---------------------------------------------------------------- floor

/// A shared 4 KiB page in /dev/shm: word 0 (cache line 0) carries the
/// sequence number, word 8 (cache line 1) the ponger's "ready".
struct ShmPage {
    ptr: *mut u8,
}

impl ShmPage {
    fn map(path: &str, create: bool) -> std::io::Result<Self> {
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(create)
            .truncate(false)
            .open(path)?;
        if create {
            f.set_len(4096)?;
        }
        use std::os::fd::AsRawFd;
        // SAFETY: a fresh shared mapping of a 4 KiB file we own; checked below.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                4096,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                f.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        Ok(ShmPage { ptr: ptr.cast() })
    }

    fn word(&self, i: usize) -> &AtomicU64 {
        // SAFETY: the page is 4096 bytes, page aligned, and lives as long as
        // self; every access to it goes through atomics.
        unsafe { &*(self.ptr.add(i * 8) as *const AtomicU64) }
    }
}

impl Drop for ShmPage {
    fn drop(&mut self) {
        // SAFETY: unmaps the mapping made in `map`.
        unsafe { libc::munmap(self.ptr.cast(), 4096) };
    }
}

/// The physical floor: the pinger stores an odd sequence number into one
/// cache line, the ponger (spinning on it) stores number + 1 back. Both spin
/// on plain loads (no pause), so this is the cost of moving one cache line
/// there and back, plus two clock reads.
pub fn floor(pinned: bool, warmup: usize, n: usize) -> Result<Hist, String> {
    floor_impl(pinned, warmup, n, None)
}

/// The floor paced like the live loop's plant (sleep until 150 us before
/// each tick of a `period_ns` grid, spin to it, one round trip): raw shared
/// memory under the same tick pattern as the loop.
pub fn floor_paced(pinned: bool, warmup: usize, n: usize, period_ns: u64) -> Result<Hist, String> {
    floor_impl(pinned, warmup, n, Some(period_ns))
}

fn floor_impl(pinned: bool, warmup: usize, n: usize, pace_ns: Option<u64>) -> Result<Hist, String> {
    let path = format!("/dev/shm/stabilizer-bench-floor-{}", unique("f"));
    let page = ShmPage::map(&path, true).map_err(|e| format!("mmap {path}: {e}"))?;
    let (me, other) = cpus(pinned);
    let mut child =
        spawn_self("floor", std::slice::from_ref(&path), other).map_err(|e| e.to_string())?;
    let seq = page.word(0);
    let ready = page.word(8);
    let mut guard = Guard::new(Duration::from_secs(10));
    while ready.load(Ordering::Acquire) != 1 {
        if guard.expired() {
            let _ = child.kill();
            let _ = std::fs::remove_file(&path);
            return Err("floor ponger did not start".into());
        }
        std::hint::spin_loop();
    }
    set_affinity(me);
    let mut h = Hist::ns();
    let mut result = Ok(());
    let grid0 = now_ns() + 2_000_000;
    'outer: for i in 0..(warmup + n) as u64 {
        if let Some(period) = pace_ns {
            stabilizer::clock::sleep_then_spin_until_ns(grid0 + i * period, 150_000);
        }
        let s = 2 * i + 1;
        let t0 = now_ns();
        seq.store(s, Ordering::Release);
        let mut g = Guard::new(Duration::from_secs(5));
        while seq.load(Ordering::Acquire) != s + 1 {
            if g.expired() {
                result = Err(format!("floor ponger stopped answering at {i}"));
                break 'outer;
            }
        }
        let t1 = now_ns();
        if i as usize >= warmup {
            h.record_ns((t1 - t0) as f64);
        }
    }
    seq.store(STOP, Ordering::Release);
    set_affinity(None);
    wait_child(&mut child, Duration::from_secs(5));
    let _ = std::fs::remove_file(&path);
    result.map(|()| h)
}

fn floor_child(path: &str) -> Result<(), String> {
    let page = ShmPage::map(path, false).map_err(|e| format!("mmap {path}: {e}"))?;
    let seq = page.word(0);
    page.word(8).store(1, Ordering::Release);
    let mut last = 0;
    let mut idle = Guard::new(Duration::from_secs(60));
    loop {
        let v = seq.load(Ordering::Acquire);
        if v == last {
            if idle.expired() {
                return Err("floor pinger vanished".into());
            }
            continue;
        }
        if v == STOP {
            return Ok(());
        }
        if v & 1 == 1 {
            seq.store(v + 1, Ordering::Release);
            last = v + 1;
            idle = Guard::new(Duration::from_secs(60));
        } else {
            last = v;
        }
    }
}

// ---------------------------------------------------------------- sockets

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum SockKind {
    Uds,
    Tcp,
}

/// Reads one message (32-byte header saying p, then 8 p bytes) into `buf`;
/// `None` at end of stream. Strict request/reply keeps at most one message
/// in flight, so reading into the whole buffer never takes bytes of the
/// next one, and a small message takes a single read() call.
fn read_message(s: &mut impl Read, buf: &mut [u8]) -> std::io::Result<Option<usize>> {
    let mut got = 0;
    let mut want = HEADER;
    while got < want {
        let k = s.read(&mut buf[got..])?;
        if k == 0 {
            return if got == 0 {
                Ok(None)
            } else {
                Err(std::io::ErrorKind::UnexpectedEof.into())
            };
        }
        got += k;
        if got >= HEADER && want == HEADER {
            let p = u64::from_le_bytes(buf[8..16].try_into().expect("8 bytes")) as usize;
            want = HEADER + 8 * p;
            if want > buf.len() {
                return Err(std::io::Error::other(format!(
                    "message of {want} bytes exceeds the buffer"
                )));
            }
        }
    }
    if got != want {
        return Err(std::io::Error::other(format!(
            "read {got} bytes, the message has {want}"
        )));
    }
    Ok(Some(got))
}

fn fill_message(buf: &mut [u8], seq: u64, p: usize) -> usize {
    buf[0..8].copy_from_slice(&seq.to_le_bytes());
    buf[8..16].copy_from_slice(&(p as u64).to_le_bytes());
    HEADER + 8 * p
}

/// Blocking request/reply over a Unix domain socket or TCP on 127.0.0.1
/// (TCP_NODELAY on both ends), for every p in `sizes`: one write() of the
/// whole message, read() until complete, the same back.
pub fn sockets(
    kind: SockKind,
    pinned: bool,
    sizes: &[usize],
    counts: &dyn Fn(usize) -> (usize, usize),
) -> Result<Vec<(usize, Hist)>, String> {
    let (me, other) = cpus(pinned);
    let pmax = sizes.iter().copied().max().unwrap_or(3);
    let dir = scratch_dir();
    let (mut stream, mut child, cleanup): (Box<dyn ReadWrite>, _, Option<std::path::PathBuf>) =
        match kind {
            SockKind::Uds => {
                let path = dir.join(format!("{}.sock", unique("uds")));
                let l = UnixListener::bind(&path)
                    .map_err(|e| format!("bind {}: {e}", path.display()))?;
                let child = spawn_self(
                    "uds",
                    &[path.display().to_string(), pmax.to_string()],
                    other,
                )
                .map_err(|e| e.to_string())?;
                let s =
                    accept_with_timeout(|| l.accept().map(|(s, _)| s), || l.set_nonblocking(true))?;
                s.set_nonblocking(false).map_err(|e| e.to_string())?;
                (Box::new(s), child, Some(path))
            }
            SockKind::Tcp => {
                let l = TcpListener::bind("127.0.0.1:0").map_err(|e| format!("bind tcp: {e}"))?;
                let port = l.local_addr().map_err(|e| e.to_string())?.port();
                let child = spawn_self("tcp", &[port.to_string(), pmax.to_string()], other)
                    .map_err(|e| e.to_string())?;
                let s =
                    accept_with_timeout(|| l.accept().map(|(s, _)| s), || l.set_nonblocking(true))?;
                s.set_nonblocking(false).map_err(|e| e.to_string())?;
                s.set_nodelay(true).map_err(|e| e.to_string())?;
                (Box::new(s), child, None)
            }
        };
    set_affinity(me);
    let mut out = Vec::new();
    let mut buf = vec![0x5au8; HEADER + 8 * pmax];
    let mut rbuf = vec![0u8; HEADER + 8 * pmax];
    let mut seq = 0u64;
    let mut err = None;
    'sizes: for &p in sizes {
        let (warmup, n) = counts(p);
        let mut h = Hist::ns();
        let t_end = Instant::now() + max_time(n);
        for i in 0..warmup + n {
            if i > warmup && i % 256 == 0 && Instant::now() > t_end {
                break; // a slow machine: keep what was measured
            }
            seq += 1;
            let len = fill_message(&mut buf, seq, p);
            let t0 = now_ns();
            let r = stream
                .write_all(&buf[..len])
                .and_then(|()| read_message(&mut stream, &mut rbuf));
            let t1 = now_ns();
            match r {
                Ok(Some(k)) if k == len && rbuf[0..8] == seq.to_le_bytes() => {}
                other => {
                    err = Some(format!("{kind:?} p = {p}: bad reply {other:?}"));
                    break 'sizes;
                }
            }
            if i >= warmup {
                h.record_ns((t1 - t0) as f64);
            }
        }
        out.push((p, h));
    }
    set_affinity(None);
    drop(stream);
    wait_child(&mut child, Duration::from_secs(5));
    if let Some(p) = cleanup {
        let _ = std::fs::remove_file(p);
    }
    match err {
        Some(e) => Err(e),
        None => Ok(out),
    }
}

trait ReadWrite: Read + Write {}
impl<T: Read + Write> ReadWrite for T {}

fn accept_with_timeout<S>(
    mut accept: impl FnMut() -> std::io::Result<S>,
    nonblocking: impl FnOnce() -> std::io::Result<()>,
) -> Result<S, String> {
    nonblocking().map_err(|e| e.to_string())?;
    let end = Instant::now() + Duration::from_secs(10);
    loop {
        match accept() {
            Ok(s) => return Ok(s),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock && Instant::now() < end => {
                std::thread::sleep(Duration::from_millis(1))
            }
            Err(e) => return Err(format!("accept: {e}")),
        }
    }
}

fn echo(mut s: impl Read + Write, pmax: usize) -> Result<(), String> {
    let mut buf = vec![0u8; HEADER + 8 * pmax];
    loop {
        match read_message(&mut s, &mut buf) {
            Ok(Some(len)) => s.write_all(&buf[..len]).map_err(|e| e.to_string())?,
            Ok(None) => return Ok(()),
            Err(e) => return Err(e.to_string()),
        }
    }
}

// ---------------------------------------------------------------- iceoryx2

type SlicePort =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [f64], ()>;

fn slice_service(node: &Node<ipc::Service>, name: &str) -> Result<SlicePort, String> {
    let sname = ServiceName::new(name).map_err(|e| format!("{e:?}"))?;
    node.service_builder(&sname)
        .publish_subscribe::<[f64]>()
        .max_publishers(1)
        .max_subscribers(2)
        .max_nodes(4)
        .open_or_create()
        .map_err(|e| format!("service {name}: {e:?}"))
}

fn node() -> Result<Node<ipc::Service>, String> {
    set_log_level(LogLevel::Error);
    NodeBuilder::new()
        .config(&Config::default())
        .create::<ipc::Service>()
        .map_err(|e| format!("iceoryx2 node: {e:?}"))
}

/// Header word 0 holds the sequence number as f64 bits, word 1 p, word 3
/// the stop flag.
fn header_seq(v: &[f64]) -> u64 {
    v[0].to_bits()
}

/// A bare iceoryx2 ping-pong with `[f64]` slices of 4 + p elements (the
/// 32-byte header as four words, then p states), both sides busy-polling
/// `receive()`. Zero-copy: the sender writes the header and the last state
/// into the loaned shared-memory chunk (the states are produced in place),
/// the receiver reads the header and the last state in place; nothing is
/// copied in between. The chunks are fully written once during warm-up.
pub fn iox2_slices(
    pinned: bool,
    sizes: &[usize],
    counts: &dyn Fn(usize) -> (usize, usize),
) -> Result<Vec<(usize, Hist)>, String> {
    iox2_ping_pong(pinned, sizes, counts, None, None)
}

/// The same bare iceoryx2 ping-pong paced like the live loop's plant: for
/// each round trip, sleep until 150 us before the next tick of a
/// `period_ns` grid, spin to the tick, then one round trip (the ponger
/// busy-polls). With p = 19 the slice is 23 f64 = 184 bytes, the size of
/// a `StateMsg`/`InputMsg`: the baseline the loop's own overhead is
/// measured against.
pub fn iox2_paced(
    pinned: bool,
    p: usize,
    period_ns: u64,
    warmup: usize,
    n: usize,
) -> Result<Hist, String> {
    let counts = move |_: usize| (warmup, n);
    let mut out = iox2_ping_pong(pinned, &[p], &counts, Some(period_ns), None)?;
    out.pop()
        .map(|(_, h)| h)
        .ok_or_else(|| "no round trips measured".to_string())
}

/// Perf's window and counts, as [`super::attribution::PerfWindow`] gives them.
pub type PerfCounts = Option<(f64, super::attribution::PerfResult)>;

/// [`iox2_paced`] (pinned), stage by stage: the ponger stamps when it had
/// the sample and when it sent the reply into the reply itself; `perf
/// stat` reads both processes in a window of the run.
pub fn iox2_paced_stages(
    p: usize,
    period_ns: u64,
    warmup: usize,
    n: usize,
    perf_out: &std::path::Path,
) -> Result<(Vec<Stage>, PerfCounts), String> {
    let counts = move |_: usize| (warmup, n);
    let mut st = StageRecorder {
        stages: vec![
            Stage::new("pinger: send (loan, write, send)"),
            Stage::new("hop: pinger's send done -> ponger has it"),
            Stage::new("ponger: received -> reply sent"),
            Stage::new("hop: ponger's send -> pinger has the reply"),
            Stage::new("total: round trip"),
        ],
        perf_out: perf_out.to_path_buf(),
        window: Duration::from_nanos(period_ns * n as u64 * 8 / 10),
        perf: None,
    };
    iox2_ping_pong(true, &[p], &counts, Some(period_ns), Some(&mut st))?;
    Ok((st.stages, st.perf))
}

/// What the stamped ping-pong collects.
pub struct StageRecorder {
    stages: Vec<Stage>,
    perf_out: std::path::PathBuf,
    window: Duration,
    perf: PerfCounts,
}

fn iox2_ping_pong(
    pinned: bool,
    sizes: &[usize],
    counts: &dyn Fn(usize) -> (usize, usize),
    pace_ns: Option<u64>,
    mut stamps: Option<&mut StageRecorder>,
) -> Result<Vec<(usize, Hist)>, String> {
    let (me, other) = cpus(pinned);
    let pmax = sizes.iter().copied().max().unwrap_or(3);
    let base = format!("stabilizer-bench/{}", unique("iox"));
    let node = node()?;
    let ping = slice_service(&node, &format!("{base}/ping"))?;
    let pong = slice_service(&node, &format!("{base}/pong"))?;
    let publisher = ping
        .publisher_builder()
        .initial_max_slice_len(4 + pmax)
        .create()
        .map_err(|e| format!("publisher: {e:?}"))?;
    let subscriber = pong
        .subscriber_builder()
        .create()
        .map_err(|e| format!("subscriber: {e:?}"))?;
    let mut child =
        spawn_self("iox2", &[base.clone(), pmax.to_string()], other).map_err(|e| e.to_string())?;
    let end = Instant::now() + Duration::from_secs(15);
    while ping.dynamic_config().number_of_subscribers() < 1
        || pong.dynamic_config().number_of_publishers() < 1
    {
        if Instant::now() > end || matches!(child.try_wait(), Ok(Some(_))) {
            let _ = child.kill();
            return Err("iceoryx2 ponger did not connect".into());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    set_affinity(me);
    let mut seq = 0u64;
    let mut out = Vec::new();
    let mut err = None;
    let stamping = stamps.is_some();
    let perf = stamps.as_ref().and_then(|st| {
        super::attribution::PerfWindow::start(
            vec![std::process::id(), child.id()],
            Duration::from_millis(500),
            st.window,
            &st.perf_out,
        )
    });
    let send = |seq: u64, p: usize, full: bool, stop: bool| -> Result<(), String> {
        let mut s = publisher
            .loan_slice_uninit(4 + p)
            .map_err(|e| format!("loan: {e:?}"))?;
        let pl = s.payload_mut();
        if full {
            for v in pl.iter_mut() {
                v.write(0.5);
            }
        }
        pl[0].write(f64::from_bits(seq));
        pl[1].write(p as f64);
        // 1: the ponger stamps its receive and send times into the reply.
        pl[2].write(if stamping { 1.0 } else { 0.0 });
        pl[3].write(if stop { 1.0 } else { 0.0 });
        pl[3 + p.max(1)].write(seq as f64);
        // SAFETY: the chunk is mapped shared memory whose bytes are always
        // initialized (kernel-zeroed pages, fully written during warm-up);
        // the words this round trip carries were written just above.
        let s = unsafe { s.assume_init() };
        s.send().map(|_| ()).map_err(|e| format!("send: {e:?}"))
    };
    'sizes: for &p in sizes {
        let (warmup, n) = counts(p);
        let mut h = Hist::ns();
        let t_end = Instant::now()
            + max_time(n)
            + pace_ns.map_or(Duration::ZERO, |p| {
                Duration::from_nanos(p.saturating_mul((warmup + n) as u64))
            });
        let grid0 = now_ns() + 2_000_000;
        for i in 0..warmup + n {
            if i > warmup && i % 256 == 0 && Instant::now() > t_end {
                break; // a slow machine: keep what was measured
            }
            if let Some(period) = pace_ns {
                stabilizer::clock::sleep_then_spin_until_ns(grid0 + i as u64 * period, 150_000);
            }
            seq += 1;
            let t0 = now_ns();
            if let Err(e) = send(seq, p, i < 64, false) {
                err = Some(e);
                break 'sizes;
            }
            let t_sent = if stamping { now_ns() } else { 0 };
            let mut g = Guard::new(Duration::from_secs(5));
            let mut pong = (0u64, 0u64);
            loop {
                match subscriber.receive() {
                    Ok(Some(r)) => {
                        let v = r.payload();
                        if header_seq(v) == seq && v.len() == 4 + p {
                            std::hint::black_box(v[v.len() - 1]);
                            if stamping && v.len() >= 6 {
                                pong = (v[4].to_bits(), v[5].to_bits());
                            }
                            break;
                        }
                    }
                    Ok(None) => {}
                    Err(e) => {
                        err = Some(format!("receive: {e:?}"));
                        break 'sizes;
                    }
                }
                if g.expired() {
                    err = Some(format!(
                        "iceoryx2 ponger stopped answering (p = {p}, i = {i})"
                    ));
                    break 'sizes;
                }
            }
            let t1 = now_ns();
            if i >= warmup {
                h.record_ns((t1 - t0) as f64);
                if let Some(st) = stamps.as_deref_mut() {
                    let d = |a: u64, b: u64| b as i64 - a as i64;
                    let v = [
                        d(t0, t_sent),
                        d(t_sent, pong.0),
                        d(pong.0, pong.1),
                        d(pong.1, t1),
                        d(t0, t1),
                    ];
                    for (s, x) in st.stages.iter_mut().zip(v) {
                        s.ns.push(x);
                    }
                }
            }
        }
        out.push((p, h));
    }
    if let (Some(st), Some(pw)) = (stamps, perf) {
        st.perf = Some((pw.window.as_secs_f64(), pw.join()));
    }
    let _ = send(STOP, 3, false, true);
    set_affinity(None);
    wait_child(&mut child, Duration::from_secs(5));
    match err {
        Some(e) => Err(e),
        None => Ok(out),
    }
}

fn iox2_child(base: &str, pmax: usize) -> Result<(), String> {
    let node = node()?;
    let ping = slice_service(&node, &format!("{base}/ping"))?;
    let pong = slice_service(&node, &format!("{base}/pong"))?;
    let subscriber = ping
        .subscriber_builder()
        .create()
        .map_err(|e| format!("subscriber: {e:?}"))?;
    let publisher = pong
        .publisher_builder()
        .initial_max_slice_len(4 + pmax)
        .create()
        .map_err(|e| format!("publisher: {e:?}"))?;
    let mut replies = 0u64;
    let mut idle = Guard::new(Duration::from_secs(60));
    loop {
        let Some(r) = subscriber.receive().map_err(|e| format!("{e:?}"))? else {
            if idle.expired() {
                return Err("iceoryx2 pinger vanished".into());
            }
            continue;
        };
        let v = r.payload();
        if v[3] != 0.0 {
            return Ok(());
        }
        let received = if v[2] != 0.0 { now_ns() } else { 0 };
        let (seq, len, last) = (v[0], v.len(), v[v.len() - 1]);
        drop(r);
        let mut s = publisher
            .loan_slice_uninit(len)
            .map_err(|e| format!("loan: {e:?}"))?;
        let pl = s.payload_mut();
        if replies < 64 {
            for w in pl.iter_mut() {
                w.write(0.25);
            }
        }
        pl[0].write(seq);
        pl[1].write((len - 4) as f64);
        pl[2].write(0.0);
        pl[3].write(0.0);
        pl[len - 1].write(last);
        if received != 0 && len >= 6 {
            pl[4].write(f64::from_bits(received));
            pl[5].write(f64::from_bits(now_ns()));
        }
        // SAFETY: as in the pinger (mapped, initialized shared memory).
        let s = unsafe { s.assume_init() };
        s.send().map_err(|e| format!("send: {e:?}"))?;
        replies += 1;
        idle = Guard::new(Duration::from_secs(60));
    }
}

/// Entry point of a re-executed child: `--child KIND CPU ARGS...`.
pub fn child_main(args: &[String]) -> Result<(), String> {
    let kind = args.first().map(String::as_str).unwrap_or("");
    let cpu: Option<usize> = args.get(1).and_then(|c| c.parse().ok());
    let rest = &args[2.min(args.len())..];
    set_affinity(cpu);
    let arg = |i: usize| {
        rest.get(i)
            .cloned()
            .ok_or_else(|| format!("child {kind}: missing argument {i}"))
    };
    match kind {
        "floor" => floor_child(&arg(0)?),
        "uds" => {
            let s = UnixStream::connect(arg(0)?).map_err(|e| e.to_string())?;
            echo(s, arg(1)?.parse().map_err(|_| "pmax")?)
        }
        "tcp" => {
            let s = TcpStream::connect(("127.0.0.1", arg(0)?.parse::<u16>().map_err(|_| "port")?))
                .map_err(|e| e.to_string())?;
            s.set_nodelay(true).map_err(|e| e.to_string())?;
            echo(s, arg(1)?.parse().map_err(|_| "pmax")?)
        }
        "iox2" => iox2_child(&arg(0)?, arg(1)?.parse().map_err(|_| "pmax")?),
        "gap" => super::noise::child(&args[1..]),
        "sleep" => super::noise::sleep_child(&args[1..]),
        other => Err(format!("unknown child kind `{other}`")),
    }
}
