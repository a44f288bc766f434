//! A launcher's helper child (the monitor, a bridge): wait for it with a
//! deadline, stop it, read back the JSON report it wrote.

use std::path::Path;
use std::process::Child;
use std::time::{Duration, Instant};

/// Waits until `child` has exited (`true`) or `until` has passed
/// (`false`), polling every 20 ms.
pub fn wait_until(child: &mut Child, until: Instant) -> bool {
    loop {
        match child.try_wait() {
            Ok(Some(_)) => return true,
            Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(20)),
            // Still running past `until`, or it cannot be waited for.
            _ => return false,
        }
    }
}

/// Sends `child` SIGTERM and gives it `grace` to exit, then SIGKILL.
pub fn stop(child: &mut Child, grace: Duration) {
    // SAFETY: a signal to our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    if !wait_until(child, Instant::now() + grace) {
        let _ = child.kill();
        let _ = child.wait();
    }
}

/// The JSON report a child wrote at `path`, if it wrote one that parses.
pub fn read_report<T: serde::de::DeserializeOwned>(path: &Path) -> Option<T> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(&text).ok()
}
