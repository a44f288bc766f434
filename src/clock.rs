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
}

/// Real-time setup of the calling process (`--rt`): locks every page now
/// and in the future in RAM (`mlockall`, no page faults on the tick path)
/// and moves the calling thread to `SCHED_FIFO` at `priority` (1..=99).
/// Each step that the system refuses (no permission, a memory-lock limit)
/// is reported with the reason instead of failing the run. A process that
/// busy-polls (`busy_polls`) gets no SCHED_FIFO.
pub fn realtime_setup(priority: i32, busy_polls: bool) -> RtSetup {
    let mut rt = RtSetup::default();
    // SAFETY: mlockall takes flags only.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        rt.applied.push("mlockall(MCL_CURRENT | MCL_FUTURE)".into());
    } else {
        rt.refused.push(format!(
            "mlockall: {} (raise `ulimit -l` or run with CAP_IPC_LOCK)",
            std::io::Error::last_os_error()
        ));
    }
    if busy_polls {
        // Measured: a spinning controller at SCHED_FIFO starved its CPU and
        // the plant missed a third of its deadlines until the run diverged.
        rt.refused.push(
            "SCHED_FIFO: not for a process that busy-polls (--wait spin): it would starve everything else on its CPU; use --wait adaptive or event with --rt".into(),
        );
        return rt;
    }
    let param = libc::sched_param {
        sched_priority: priority.clamp(1, 99),
    };
    // SAFETY: a valid sched_param; pid 0 is the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
        rt.applied
            .push(format!("SCHED_FIFO priority {}", param.sched_priority));
    } else {
        rt.refused.push(format!(
            "SCHED_FIFO priority {}: {} (needs root or CAP_SYS_NICE, or an rtprio limit: `ulimit -r`)",
            param.sched_priority,
            std::io::Error::last_os_error()
        ));
    }
    rt
}
