//! Monotonic time, absolute sleeps and CPU placement for the real-time
//! processes (Linux). CLOCK_MONOTONIC is system-wide, so timestamps taken in
//! different processes compare directly.

/// CLOCK_MONOTONIC in nanoseconds.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sets this thread's timer slack (default 50 us) to `ns`: absolute sleeps
/// then overshoot by tens of microseconds instead of ~100.
pub fn set_timer_slack_ns(ns: u64) {
    // SAFETY: PR_SET_TIMERSLACK takes an unsigned long and has no pointers.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0) };
}

/// Sleeps until CLOCK_MONOTONIC reaches `t_ns` (returns at once if past).
pub fn sleep_until_ns(t_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME.
    // An EINTR return (a signal) is fine: callers check for stop requests.
    unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        )
    };
}

/// Busy-waits until `t_ns`.
pub fn spin_until_ns(t_ns: u64) {
    while now_ns() < t_ns {
        std::hint::spin_loop();
    }
}

/// Sleeps until `margin_ns` before `t_ns`, then spins to `t_ns` exactly.
pub fn sleep_then_spin_until_ns(t_ns: u64, margin_ns: u64) {
    let wake = t_ns.saturating_sub(margin_ns);
    if now_ns() < wake {
        sleep_until_ns(wake);
    }
    spin_until_ns(t_ns);
}

/// Pins the calling thread to CPU `cpu`; an error message if refused.
pub fn pin_to_cpu(cpu: usize) -> Result<(), String> {
    // SAFETY: cpu_set_t is plain data; CPU_SET bounds-checks against its size.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if cpu >= libc::CPU_SETSIZE as usize {
            return Err(format!("cpu {cpu} is out of range"));
        }
        libc::CPU_SET(cpu, &mut set);
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(format!(
                "cannot pin to cpu {cpu}: {} (this machine has {} cpus)",
                std::io::Error::last_os_error(),
                num_cpus()
            ));
        }
    }
    Ok(())
}

/// Online CPUs.
pub fn num_cpus() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// User + system CPU time of this process so far, in nanoseconds (getrusage).
pub fn cpu_time_ns() -> u64 {
    // SAFETY: rusage is plain data; RUSAGE_SELF is always valid.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    let tv = |t: libc::timeval| t.tv_sec as u64 * 1_000_000_000 + t.tv_usec as u64 * 1000;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}

/// The kernel's CPU latency request device (PM QoS).
pub const PM_QOS_DEVICE: &str = "/dev/cpu_dma_latency";

/// The open PM QoS request: the kernel keeps it while the file is open.
static PM_QOS: std::sync::OnceLock<std::fs::File> = std::sync::OnceLock::new();

/// Asks the kernel for a CPU wake-up latency of 0 us for as long as this
/// process lives (the standard real-time setting; cyclictest does the
/// same): idle CPUs then poll instead of entering a halt or sleep state,
/// which on a VM is what makes a timer or an event wake-up late by
/// hundreds of microseconds. The cost is power: idle CPUs stay busy.
fn hold_pm_qos_zero() -> std::io::Result<()> {
    use std::io::Write as _;
    if PM_QOS.get().is_some() {
        return Ok(());
    }
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open(PM_QOS_DEVICE)?;
    f.write_all(&0_i32.to_ne_bytes())?;
    let _ = PM_QOS.set(f);
    Ok(())
}

/// What `cpu_idle` set up for this process.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct IdleSetup {
    /// As configured (`"poll"` or `"sleep"` in JSON).
    pub requested: crate::config::CpuIdle,
    /// Whether idle CPUs poll for the run (the PM QoS request is held).
    pub polling: bool,
    /// For people: what was done, or why it was refused.
    pub detail: String,
}

impl IdleSetup {
    /// One line for logs and the human report.
    pub fn render(&self) -> String {
        format!("{}: {}", self.requested.name(), self.detail)
    }
}

/// Carries out `cpu_idle` for the life of this process: `poll` holds the
/// PM QoS request ([`PM_QOS_DEVICE`], 0 us); a refusal is reported in the
/// result, never fatal.
pub fn cpu_idle_setup(choice: crate::config::CpuIdle) -> IdleSetup {
    use crate::config::CpuIdle;
    let requested = choice;
    match choice {
        CpuIdle::Sleep => IdleSetup {
            requested,
            polling: false,
            detail: "idle CPUs use the kernel's idle states (a sleeping process may wake late; `--cpu-idle poll` for on-time wake-ups)".into(),
        },
        CpuIdle::Poll => match hold_pm_qos_zero() {
            Ok(()) => IdleSetup {
                requested,
                polling: true,
                detail: format!("idle CPUs poll while the run lasts (PM QoS request of 0 us held on {PM_QOS_DEVICE}; costs power, not process CPU; `--cpu-idle sleep` to let them halt)"),
            },
            Err(e) => IdleSetup {
                requested,
                polling: false,
                detail: format!("refused: cannot write {PM_QOS_DEVICE}: {e} (needs root or a udev rule granting write access); idle CPUs use the kernel's idle states, so wake-ups may be late"),
            },
        },
    }
}

/// What `--rt` set up for this process, and what the system refused.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RtSetup {
    pub applied: Vec<String>,
    pub refused: Vec<String>,
    /// The memory lock waits for the loop's segments to be mapped
    /// ([`finish_memory_lock`]): a finite memlock limit applies.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub lock_pending: bool,
}

/// Real-time setup of the calling process (`--rt`) before its loop opens
/// the transport: locks its memory in RAM where no limit applies
/// ([`start_memory_lock`]; else later, by [`finish_memory_lock`], once the
/// loop's segments are mapped) and moves the calling thread to
/// `SCHED_FIFO` at `priority` (1..=99). Each step the system refuses (no
/// permission, a limit) is reported with the reason instead of failing the
/// run. A process that busy-polls (`busy_polls`) gets no SCHED_FIFO.
pub fn realtime_setup(priority: i32, busy_polls: bool) -> RtSetup {
    let mut rt = RtSetup::default();
    start_memory_lock(&mut rt);
    if busy_polls {
        // Measured: a spinning controller at SCHED_FIFO starved its CPU and
        // the plant missed a third of its deadlines until the run diverged.
        rt.refused.push(
            "SCHED_FIFO: not for a process that busy-polls (--wait spin): it would starve everything else on its CPU; use --wait adaptive or event with --rt".into(),
        );
        return rt;
    }
    match set_fifo(priority) {
        Ok(applied) => rt.applied.push(applied),
        Err(refused) => rt.refused.push(refused),
    }
    rt
}

/// Moves the calling thread (and the threads it starts later, which
/// inherit its policy) to `SCHED_FIFO` at `priority` (1..=99): what was
/// applied, or what was refused and why.
pub fn set_fifo(priority: i32) -> Result<String, String> {
    let param = libc::sched_param {
        sched_priority: priority.clamp(1, 99),
    };
    // SAFETY: a valid sched_param; pid 0 is the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
        Ok(format!("SCHED_FIFO priority {}", param.sched_priority))
    } else {
        Err(format!(
            "SCHED_FIFO priority {}: {} (needs root or CAP_SYS_NICE, or an rtprio limit: `ulimit -r`)",
            param.sched_priority,
            std::io::Error::last_os_error()
        ))
    }
}

/// Moves the calling thread (and the threads it starts later) back to
/// the normal policy (`SCHED_OTHER`), for a real-time process's
/// housekeeping thread: always permitted, so nothing to report.
pub fn set_normal() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: a valid sched_param; pid 0 is the calling thread.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) };
}

/// This process's memory as the memory-lock rules see it
/// (`/proc/self/status` and `RLIMIT_MEMLOCK`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MemoryStatus {
    /// Every mapped byte (`VmSize`): what `mlockall(MCL_CURRENT)` must lock.
    pub mapped_bytes: u64,
    /// Locked bytes (`VmLck`).
    pub locked_bytes: u64,
    /// The soft memlock limit (`None`: unlimited).
    pub limit_bytes: Option<u64>,
    /// The hard memlock limit (`None`: unlimited).
    pub hard_limit_bytes: Option<u64>,
    /// CAP_IPC_LOCK in the effective set: no limit applies.
    pub cap_ipc_lock: bool,
}

/// Bit of CAP_IPC_LOCK in `/proc/self/status`'s `CapEff`.
const CAP_IPC_LOCK_BIT: u32 = 14;

impl MemoryStatus {
    /// Reads it now (zeros where the kernel does not say).
    pub fn read() -> Self {
        let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
        let field = |name: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(name))
                .map(str::trim)
                .unwrap_or("")
                .to_string()
        };
        let kib = |name: &str| {
            field(name)
                .split_whitespace()
                .next()
                .and_then(|v| v.parse::<u64>().ok())
                .unwrap_or(0)
                * 1024
        };
        let cap_eff = u64::from_str_radix(&field("CapEff:"), 16).unwrap_or(0);
        let (soft, hard) = memlock_limits();
        MemoryStatus {
            mapped_bytes: kib("VmSize:"),
            locked_bytes: kib("VmLck:"),
            limit_bytes: soft,
            hard_limit_bytes: hard,
            cap_ipc_lock: cap_eff & (1 << CAP_IPC_LOCK_BIT) != 0,
        }
    }

    /// No limit can refuse a lock: CAP_IPC_LOCK or an unlimited soft limit.
    pub fn lock_unlimited(&self) -> bool {
        self.cap_ipc_lock || self.limit_bytes.is_none()
    }
}

/// `RLIMIT_MEMLOCK` (soft, hard); `None` is unlimited.
fn memlock_limits() -> (Option<u64>, Option<u64>) {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: a valid out-parameter.
    if unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim) } != 0 {
        return (Some(0), Some(0));
    }
    let f = |v: libc::rlim_t| (v != libc::RLIM_INFINITY).then_some(v);
    (f(lim.rlim_cur), f(lim.rlim_max))
}

fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64)
}

/// How [`start_memory_lock`] and [`finish_memory_lock`] lock, given the process's memory status.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LockPlan {
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`: no limit applies, so no later
    /// mapping can be refused for being locked.
    CurrentAndFuture,
    /// `mlockall(MCL_CURRENT)`: what is mapped now fits in the limit; later
    /// mappings stay unlocked (so they can never fail for it).
    Current,
    /// Nothing: what is mapped does not fit; the reason.
    Skip(String),
}

/// The decision of [`finish_memory_lock`] (pure, for the tests).
pub fn lock_plan(m: &MemoryStatus) -> LockPlan {
    if m.lock_unlimited() {
        return LockPlan::CurrentAndFuture;
    }
    let limit = m.limit_bytes.unwrap_or(0);
    if m.mapped_bytes <= limit {
        LockPlan::Current
    } else {
        LockPlan::Skip(format!(
            "this process maps {} and may lock only {} (`ulimit -l`, hard limit {}); locking part of it could not keep the tick path free of page faults. Raise the limit (limits.conf `memlock`), or grant CAP_IPC_LOCK, to lock it",
            mib(m.mapped_bytes),
            mib(limit),
            m.hard_limit_bytes.map_or("unlimited".to_string(), mib)
        ))
    }
}

/// Raises the soft memlock limit to the hard one (allowed to any user).
fn raise_memlock_limit() {
    let (soft, hard) = memlock_limits();
    if soft.is_some() && soft != hard {
        let to = hard.map_or(libc::RLIM_INFINITY, |h| h);
        let lim = libc::rlimit {
            rlim_cur: to,
            rlim_max: to,
        };
        // SAFETY: a valid rlimit; raising the soft limit to the hard one.
        unsafe { libc::setrlimit(libc::RLIMIT_MEMLOCK, &lim) };
    }
}

/// The first half of `--rt`'s memory lock, before the transport opens:
/// where no limit applies (CAP_IPC_LOCK, or an unlimited limit after the
/// soft limit is raised to the hard one), `mlockall(MCL_CURRENT |
/// MCL_FUTURE)` now, so every later page is locked too and none can be
/// refused for it. Under a finite limit `MCL_FUTURE` could make a later
/// mapping (iceoryx2's data segment) fail, so the lock waits
/// (`rt.lock_pending`) for [`finish_memory_lock`].
pub fn start_memory_lock(rt: &mut RtSetup) {
    raise_memlock_limit();
    let m = MemoryStatus::read();
    if lock_plan(&m) == LockPlan::CurrentAndFuture {
        apply_lock(
            rt,
            &m,
            libc::MCL_CURRENT | libc::MCL_FUTURE,
            "mlockall(MCL_CURRENT | MCL_FUTURE)",
        );
    } else {
        rt.lock_pending = true;
    }
}

/// The second half, once this process's segments of the loop are mapped:
/// `mlockall(MCL_CURRENT)` if all that is mapped fits in the memlock limit
/// (later mappings stay unlocked and so can never fail for it), else
/// nothing, with the reason in numbers. Does nothing unless
/// [`start_memory_lock`] left the lock pending.
pub fn finish_memory_lock(rt: &mut RtSetup) {
    if !std::mem::take(&mut rt.lock_pending) {
        return;
    }
    let m = MemoryStatus::read();
    match lock_plan(&m) {
        LockPlan::CurrentAndFuture => apply_lock(
            rt,
            &m,
            libc::MCL_CURRENT | libc::MCL_FUTURE,
            "mlockall(MCL_CURRENT | MCL_FUTURE)",
        ),
        LockPlan::Current => apply_lock(
            rt,
            &m,
            libc::MCL_CURRENT,
            "mlockall(MCL_CURRENT) after the loop's segments were mapped (later mappings unlocked)",
        ),
        LockPlan::Skip(why) => rt.refused.push(format!("memory lock skipped: {why}")),
    }
}

fn apply_lock(rt: &mut RtSetup, before: &MemoryStatus, flags: libc::c_int, what: &str) {
    let limit = if before.cap_ipc_lock {
        "CAP_IPC_LOCK: no limit".to_string()
    } else {
        format!(
            "memlock limit {}",
            before.limit_bytes.map_or("unlimited".to_string(), mib)
        )
    };
    // SAFETY: mlockall takes flags only.
    if unsafe { libc::mlockall(flags) } == 0 {
        let after = MemoryStatus::read();
        rt.applied.push(format!(
            "{what}: {} locked ({limit})",
            mib(after.locked_bytes)
        ));
    } else {
        rt.refused.push(format!(
            "{what}: {} (maps {}, {limit}; raise `ulimit -l` or grant CAP_IPC_LOCK)",
            std::io::Error::last_os_error(),
            mib(before.mapped_bytes),
        ));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_is_monotonic_and_sleep_reaches_its_deadline() {
        let a = now_ns();
        let target = a + 2_000_000;
        sleep_then_spin_until_ns(target, 200_000);
        let b = now_ns();
        assert!(b >= target);
        assert!(cpu_time_ns() > 0);
    }

    fn status(mapped_mib: u64, limit_mib: Option<u64>, cap: bool) -> MemoryStatus {
        MemoryStatus {
            mapped_bytes: mapped_mib << 20,
            locked_bytes: 0,
            limit_bytes: limit_mib.map(|l| l << 20),
            hard_limit_bytes: limit_mib.map(|l| l << 20),
            cap_ipc_lock: cap,
        }
    }

    /// The lock never covers future mappings under a finite limit (a later
    /// segment could then not be created), and never locks part of what
    /// is mapped: all of it, or nothing with the reason in numbers.
    #[test]
    fn memory_is_locked_only_in_ways_that_cannot_fail_a_later_mapping() {
        assert_eq!(
            lock_plan(&status(60, Some(8), true)),
            LockPlan::CurrentAndFuture
        );
        assert_eq!(
            lock_plan(&status(60, None, false)),
            LockPlan::CurrentAndFuture
        );
        assert_eq!(lock_plan(&status(60, Some(64), false)), LockPlan::Current);
        match lock_plan(&status(60, Some(8), false)) {
            LockPlan::Skip(why) => {
                assert!(why.contains("60.0 MiB") && why.contains("8.0 MiB"), "{why}");
                assert!(
                    why.contains("ulimit -l") && why.contains("CAP_IPC_LOCK"),
                    "{why}"
                );
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn this_process_memory_status_is_read() {
        let m = MemoryStatus::read();
        assert!(m.mapped_bytes > 0, "{m:?}");
    }
}
