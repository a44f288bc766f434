//! Supervising the children of a run: waits for them (by role), restarts
//! one that crashed (`--restart-on-crash`), stops the rest when one fails,
//! the plant is done, the run times out or the user presses Ctrl-C.

use std::os::unix::process::ExitStatusExt;
use std::process::{Child, ExitStatus};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::spawn::{ChildSpec, ErrorTap};
use super::{LaunchError, MAX_RESTARTS};
use crate::outcome::Outcome;
use crate::run_report::{ExitCodes, Pids, ProcessErrors, RestartRecord};
use crate::transport::Role;

/// After the plant is done, the others have this long to follow its final
/// state before they are asked to stop.
const STRAGGLER_GRACE: Duration = Duration::from_secs(5);
/// After SIGTERM, this long before SIGKILL.
const KILL_GRACE: Duration = Duration::from_secs(10);

/// How the supervision ended.
#[derive(Debug, Clone, Default)]
pub struct Supervised {
    /// `interrupted` or `timeout` when the launcher ended the run.
    pub launcher_outcome: Option<Outcome>,
    pub pids: Pids,
    pub exit_codes: ExitCodes,
    /// The signal that ended each child, if one did.
    pub exit_signals: ExitCodes,
    /// Each child's first error line on its stderr.
    pub errors: ProcessErrors,
    pub restarts: Vec<RestartRecord>,
}

struct Running {
    spec: ChildSpec,
    child: Child,
    status: Option<ExitStatus>,
    restarts: usize,
    /// One per start of this child (restarts included).
    taps: Vec<ErrorTap>,
}

/// Starts every child in order and supervises them to the end. A child
/// that cannot be started stops the ones already running.
pub fn supervise(
    specs: Vec<ChildSpec>,
    restart_on_crash: bool,
    timeout: Duration,
) -> Result<Supervised, LaunchError> {
    let _sigint = SigintGuard::install();
    let mut running: Vec<Running> = Vec::with_capacity(specs.len());
    for spec in specs {
        match spec.spawn() {
            Ok((child, tap)) => running.push(Running {
                spec,
                child,
                status: None,
                restarts: 0,
                taps: vec![tap],
            }),
            Err(e) => {
                kill_all(&mut running);
                return Err(e);
            }
        }
    }
    let started = Instant::now();
    let mut out = Supervised::default();
    let mut term_sent_at: Option<Instant> = None;
    let mut plant_done_at: Option<Instant> = None;
    loop {
        for r in running.iter_mut().filter(|r| r.status.is_none()) {
            let Ok(Some(status)) = r.child.try_wait() else {
                continue;
            };
            let crashed = status.signal().is_some() || status.code() == Some(1);
            if restart_on_crash
                && crashed
                && term_sent_at.is_none()
                && r.restarts < MAX_RESTARTS
                && let Some(record) = restart(r, status, started)
            {
                out.restarts.push(record);
                continue;
            }
            r.status = Some(status);
            if r.spec.role == Role::Plant {
                plant_done_at = Some(Instant::now());
            }
        }
        if running.iter().all(|r| r.status.is_some()) {
            break;
        }
        let interrupted = INTERRUPTED.load(Ordering::SeqCst);
        let timed_out = started.elapsed() > timeout;
        // The others follow the plant's final state within moments; a child
        // that failed stops the rest.
        let stragglers = plant_done_at.is_some_and(|t| t.elapsed() > STRAGGLER_GRACE);
        let any_failed = running
            .iter()
            .filter_map(|r| r.status)
            .any(|s| !s.success());
        if term_sent_at.is_none() && (interrupted || timed_out || stragglers || any_failed) {
            if interrupted {
                out.launcher_outcome = Some(Outcome::Interrupted);
            } else if timed_out {
                out.launcher_outcome = Some(Outcome::Timeout);
            }
            // Give a child that is finishing a moment to write its report.
            std::thread::sleep(Duration::from_millis(300));
            for r in running.iter().filter(|r| r.status.is_none()) {
                // SAFETY: sending SIGTERM to our own child process.
                unsafe { libc::kill(r.child.id() as libc::pid_t, libc::SIGTERM) };
            }
            term_sent_at = Some(Instant::now());
        }
        if term_sent_at.is_some_and(|t| t.elapsed() > KILL_GRACE) {
            kill_all(&mut running);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    if INTERRUPTED.load(Ordering::SeqCst) {
        out.launcher_outcome = Some(Outcome::Interrupted);
    }
    for r in running {
        out.pids.set(r.spec.role, r.child.id());
        out.exit_codes
            .set(r.spec.role, r.status.and_then(|s| s.code()));
        out.exit_signals
            .set(r.spec.role, r.status.and_then(|s| s.signal()));
        let first = r.taps.into_iter().filter_map(ErrorTap::finish).next();
        out.errors.set(r.spec.role, first);
    }
    Ok(out)
}

/// Starts a dead child again; what the report records of it, or `None`
/// (logged) if it could not be started.
fn restart(r: &mut Running, status: ExitStatus, started: Instant) -> Option<RestartRecord> {
    match r.spec.spawn() {
        Ok((new, tap)) => {
            r.taps.push(tap);
            r.restarts += 1;
            eprintln!(
                "[run] the {} died ({}); restarted it as pid {} (restart {} of at most {MAX_RESTARTS})",
                r.spec.role.name(),
                describe(status),
                new.id(),
                r.restarts
            );
            let record = RestartRecord {
                role: r.spec.role.name().to_string(),
                after_ms: started.elapsed().as_millis() as u64,
                exit_code: status.code(),
                signal: status.signal(),
                new_pid: new.id(),
            };
            r.child = new;
            Some(record)
        }
        Err(e) => {
            eprintln!("[run] could not restart the {}: {e}", r.spec.role.name());
            None
        }
    }
}

fn describe(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (_, Some(sig)) => format!("signal {sig}"),
        (Some(code), _) => format!("exit code {code}"),
        _ => "unknown".into(),
    }
}

fn kill_all(running: &mut [Running]) {
    for r in running.iter_mut().filter(|r| r.status.is_none()) {
        let _ = r.child.kill();
        r.status = r.child.wait().ok();
    }
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// SIGINT sets [`INTERRUPTED`] while the guard lives; dropping it puts back
/// whatever handler was installed before (not the default: a program that
/// embeds the launcher keeps its own).
struct SigintGuard {
    previous: libc::sigaction,
}

impl SigintGuard {
    fn install() -> SigintGuard {
        INTERRUPTED.store(false, Ordering::SeqCst);
        // SAFETY: zeroed sigaction structs are valid; the handler only
        // stores to an atomic; `previous` receives the old disposition.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_sigint as *const () as libc::sighandler_t;
            libc::sigemptyset(&mut action.sa_mask);
            let mut previous: libc::sigaction = std::mem::zeroed();
            libc::sigaction(libc::SIGINT, &action, &mut previous);
            SigintGuard { previous }
        }
    }
}

impl Drop for SigintGuard {
    fn drop(&mut self) {
        // SAFETY: restores the disposition saved in `install`.
        unsafe {
            libc::sigaction(libc::SIGINT, &self.previous, std::ptr::null_mut());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both tests change the process's SIGINT disposition: one at a time.
    static SIGNALS: std::sync::Mutex<()> = std::sync::Mutex::new(());

    extern "C" fn marker(_: libc::c_int) {}

    fn current_sigint() -> libc::sighandler_t {
        // SAFETY: queries the disposition only.
        unsafe {
            let mut now: libc::sigaction = std::mem::zeroed();
            libc::sigaction(libc::SIGINT, std::ptr::null(), &mut now);
            now.sa_sigaction
        }
    }

    #[test]
    fn the_sigint_guard_restores_the_previous_handler() {
        let _one = SIGNALS.lock().unwrap_or_else(|e| e.into_inner());
        // SAFETY: test-only handler that does nothing.
        let before = unsafe {
            let mut a: libc::sigaction = std::mem::zeroed();
            a.sa_sigaction = marker as *const () as libc::sighandler_t;
            let mut old: libc::sigaction = std::mem::zeroed();
            libc::sigaction(libc::SIGINT, &a, &mut old);
            old
        };
        {
            let _guard = SigintGuard::install();
            assert_eq!(
                current_sigint(),
                on_sigint as *const () as libc::sighandler_t
            );
        }
        assert_eq!(current_sigint(), marker as *const () as libc::sighandler_t);
        // SAFETY: puts back what the test process had.
        unsafe { libc::sigaction(libc::SIGINT, &before, std::ptr::null_mut()) };
    }

    #[test]
    fn children_are_supervised_by_role_with_their_exit_codes() {
        let _one = SIGNALS.lock().unwrap_or_else(|e| e.into_inner());
        let spec = |role, code: i32| ChildSpec {
            role,
            program: "/bin/sh".into(),
            args: vec!["-c".into(), format!("exit {code}")],
        };
        let out = supervise(
            vec![spec(Role::Estimator, 3), spec(Role::Controller, 0)],
            false,
            Duration::from_secs(20),
        )
        .unwrap();
        assert_eq!(out.exit_codes.estimator, Some(3));
        assert_eq!(out.exit_codes.controller, Some(0));
        assert_eq!(out.exit_codes.plant, None);
        assert!(out.pids.estimator > 0 && out.pids.controller > 0);
        assert_eq!(out.launcher_outcome, None);
    }
}
