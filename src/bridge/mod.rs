//! `stabilizer bridge`: forwards one loop's services between an iceoryx2
//! domain and zenoh, so the plant can run on one host and the controller
//! and estimator on another (docs/PROTOCOL.md, "Across hosts: zenoh").
//!
//! A loop across two hosts has two bridges, one per side:
//!
//! - the **plant side** (the plant's host) subscribes to the local `state`
//!   and `telemetry` services and puts every sample on the zenoh keys
//!   `stabilizer/LOOP/state` and `stabilizer/LOOP/telemetry`; it publishes
//!   every `stabilizer/LOOP/input` that comes back on the local `input`
//!   service and wakes the plant (`input.event`);
//! - the **service side** (the controller's and estimator's host) does the
//!   reverse: zenoh `state`/`telemetry` -> local services (waking the
//!   controller on `state.event`), local `input` -> zenoh; and local
//!   `gain` -> zenoh (the newest gains repeated every 200 ms), which the
//!   plant side publishes on its host's `gain` service (each id once) for
//!   the plant's fallback (miss policy `gain`).
//!
//! The payloads are the same `#[repr(C)]` bytes as in shared memory. The
//! service side attaches to each input its own turnaround (state in from
//! zenoh -> input out to zenoh, u64 little-endian nanoseconds), so the plant
//! side can split the time an answer spent away into network and remote
//! host. Each side announces itself with a zenoh liveliness token
//! (`stabilizer/LOOP/bridge/plant`, `.../bridge/service`); the plant side
//! subscribes to the plant's states only once the service side is there,
//! so the plant (started with `--min-subscribers 1`) starts ticking only
//! when the remote controller and estimator are ready.
//!
//! This module (the zenoh part) is built with the cargo feature `zenoh`;
//! the report types are always built, so launchers can read a bridge's
//! report without it.

mod report;
pub use report::{BridgeCounters, BridgeHops, BridgeReport};

#[cfg(feature = "zenoh")]
mod run;
#[cfg(feature = "zenoh")]
pub use run::run_bridge;
#[cfg(feature = "zenoh")]
pub mod ping;

use std::path::PathBuf;

/// Which end of the loop this bridge serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// On the plant's host: local state and telemetry out, inputs in.
    Plant,
    /// On the controller's and estimator's host: states and telemetry in,
    /// inputs out.
    Service,
}

impl Side {
    pub fn name(self) -> &'static str {
        match self {
            Side::Plant => "plant",
            Side::Service => "service",
        }
    }
}

impl std::str::FromStr for Side {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "plant" => Ok(Side::Plant),
            "service" => Ok(Side::Service),
            _ => Err(format!(
                "`{s}` is not a bridge side: use `plant` (on the plant's host) or `service` (on the controller's and estimator's host)"
            )),
        }
    }
}

/// What `stabilizer bridge` needs.
#[derive(Debug, Clone)]
pub struct BridgeOptions {
    pub loop_name: String,
    pub side: Side,
    /// zenoh endpoints to connect to, e.g. `tcp/192.168.1.20:7447`.
    pub connect: Vec<String>,
    /// zenoh endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// A zenoh configuration file (JSON5); `connect`/`listen` add to it.
    pub zenoh_config: Option<PathBuf>,
    /// Allow zenoh's multicast scouting (off unless asked, or unless the
    /// zenoh config file turns it on).
    pub multicast_scouting: bool,
    /// Service side: local subscribers of `state` (controller, estimator)
    /// to wait for before announcing readiness to the plant side.
    pub min_subscribers: usize,
    /// Where to write the JSON report (also rewritten every 500 ms, so a
    /// bridge killed with SIGKILL leaves its counters up to then).
    pub report: Option<PathBuf>,
    /// Run the bridge, zenoh's threads included, at `SCHED_FIFO` at this
    /// priority ([`BRIDGE_RT_PRIORITY`] under `--rt`); `None`: normal.
    pub rt_priority: Option<i32>,
}

/// The bridges' `SCHED_FIFO` priority under `--rt`: above the plant (80)
/// and the controller (79). A bridge is on the loop's critical path and
/// blocks between samples; at a lower priority than the roles, or at
/// none, it waited for them: with two domains on 2 CPUs the spinning
/// plant and controller kept it off both, and the plant -> zenoh hop took
/// 130 us at the median (3 us at this priority).
pub const BRIDGE_RT_PRIORITY: i32 = 81;

/// zenoh key of loop `loop_name`'s service `what` (`state`, `input`,
/// `telemetry`, `gain`): `stabilizer/LOOP/what`, the iceoryx2 service name.
pub fn key(loop_name: &str, what: &str) -> String {
    format!("stabilizer/{loop_name}/{what}")
}

/// zenoh liveliness key of loop `loop_name`'s bridge on `side`.
pub fn liveliness_key(loop_name: &str, side: Side) -> String {
    format!("stabilizer/{loop_name}/bridge/{}", side.name())
}

/// Errors of the bridge.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error(transparent)]
    Transport(#[from] crate::transport::TransportError),
    #[error(transparent)]
    Protocol(#[from] crate::protocol::ProtocolError),
    #[error(
        "zenoh configuration: {0} (see docs/PROTOCOL.md, \"Across hosts: zenoh\", for --connect/--listen and --zenoh-config)"
    )]
    Config(String),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("cannot write the bridge report {path}: {source}")]
    Report {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "this stabilizer was built without the `zenoh` feature; rebuild with `cargo build --release --features zenoh` to use the bridge"
    )]
    NotBuilt,
}

/// Without the `zenoh` feature there is no bridge: says how to get one.
#[cfg(not(feature = "zenoh"))]
pub fn run_bridge(_opts: &BridgeOptions) -> Result<BridgeReport, BridgeError> {
    Err(BridgeError::NotBuilt)
}
