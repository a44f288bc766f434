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
