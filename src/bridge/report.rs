//! What a bridge reports: counters and hop timings (JSON and text).

use crate::report::{LatencySummary, fmt_ns};

/// Samples a bridge handled, per direction.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BridgeCounters {
    /// States forwarded (plant side: local -> zenoh; service side: zenoh -> local).
    pub states_forwarded: u64,
    /// Telemetry samples forwarded (same direction as the states).
    pub telemetry_forwarded: u64,
    /// Inputs forwarded (plant side: zenoh -> local; service side: local -> zenoh).
    pub inputs_forwarded: u64,
    /// Gains forwarded (service side: local -> zenoh; plant side: zenoh ->
    /// local), for the plant's miss policy `gain`.
    #[serde(default)]
    pub gains_forwarded: u64,
    /// Samples not forwarded: wrong size or invalid payload from zenoh, a
    /// failed send, or (plant side) states put while no service-side bridge
    /// was there to receive them.
    pub dropped: u64,
    /// Of `dropped`: malformed payloads from zenoh.
    pub dropped_malformed: u64,
    /// Of `dropped`: states put while the other side was absent.
    pub dropped_no_remote: u64,
    /// Plant side: inputs that came back after their step's deadline (the
    /// plant had applied its miss policy; it counts them as late steps).
    /// Service side: inputs that answered a state older than the newest
    /// one already forwarded.
    pub late: u64,
    /// Times the other side's liveliness token vanished (bridge killed,
    /// connection cut) and came back.
    pub remote_lost: u64,
    pub remote_returned: u64,
}

/// Hop timings, nanoseconds (each measured on one host's clock only).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BridgeHops {
    /// Plant side: plant published x(t) -> this bridge put it on zenoh.
    pub plant_to_zenoh_ns: LatencySummary,
    /// Plant side: x(t) put on zenoh -> u(t) back from zenoh (network both
    /// ways plus everything on the remote host).
    pub away_ns: LatencySummary,
    /// Plant side: the remote host's share of `away`, as attached by the
    /// service-side bridge (its `turnaround_ns`).
    pub remote_ns: LatencySummary,
    /// Plant side: `away - remote`: the network round trip (both zenoh
    /// stacks and the wire).
    pub network_ns: LatencySummary,
    /// Service side: x(t) in from zenoh -> u(t) out to zenoh (local
    /// publish, controller, local receive).
    pub turnaround_ns: LatencySummary,
}

/// One bridge's report (`--report FILE`, JSON).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BridgeReport {
    pub side: String,
    #[serde(rename = "loop")]
    pub loop_name: String,
    /// iceoryx2 domain of the local side (`None`: the default domain).
    pub domain: Option<String>,
    pub pid: u32,
    /// This bridge's zenoh id.
    pub zenoh_id: String,
    /// "running" while it runs, "stopped" after SIGTERM/SIGINT.
    pub status: String,
    /// Milliseconds from start until the other side's bridge was seen
    /// (`None`: never).
    pub remote_seen_after_ms: Option<u64>,
    pub counters: BridgeCounters,
    pub hops: BridgeHops,
    /// Its real-time setup: what was applied or refused (`None`: not asked).
    #[serde(default)]
    pub realtime: Option<String>,
    /// The zenoh session's transport: the built-in one (zenoh's
    /// low-latency unicast transport, QoS off), or the file's.
    #[serde(default)]
    pub zenoh_transport: String,
}

impl BridgeReport {
    /// A few lines for people.
    pub fn render(&self) -> String {
        let c = &self.counters;
        let mut s = format!(
            "bridge ({} side, loop `{}`, domain {}, pid {}): forwarded {} states, {} telemetry, {} inputs; dropped {} ({} malformed, {} with no remote); late {}; remote lost {} / returned {}\n",
            self.side,
            self.loop_name,
            self.domain.as_deref().unwrap_or("default"),
            self.pid,
            c.states_forwarded,
            c.telemetry_forwarded,
            c.inputs_forwarded,
            c.dropped,
            c.dropped_malformed,
            c.dropped_no_remote,
            c.late,
            c.remote_lost,
            c.remote_returned
        );
        let h = &self.hops;
        for (name, v) in [
            ("plant -> zenoh", &h.plant_to_zenoh_ns),
            ("away (network + remote host)", &h.away_ns),
            ("  remote host (service bridge turnaround)", &h.remote_ns),
            ("  network round trip", &h.network_ns),
            (
                "turnaround (zenoh in -> controller -> zenoh out)",
                &h.turnaround_ns,
            ),
        ] {
            if v.count > 0 {
                s.push_str(&format!("  {name}: {}\n", v.render()));
            }
        }
        if let Some(rt) = &self.realtime {
            s.push_str(&format!("  real time: {rt}\n"));
        }
        if !self.zenoh_transport.is_empty() {
            s.push_str(&format!("  zenoh transport: {}\n", self.zenoh_transport));
        }
        s
    }

    /// The share of a step latency of `step_p50_ns` taken by the bridge
    /// pair, from the plant side's p50s: "network X, remote host Y, local Z".
    pub fn share_line(&self, step_p50_ns: u64) -> Option<String> {
        let h = &self.hops;
        if h.away_ns.count == 0 || step_p50_ns == 0 {
            return None;
        }
        let pct = |v: u64| 100.0 * v as f64 / step_p50_ns as f64;
        let local = step_p50_ns.saturating_sub(h.away_ns.p50);
        Some(format!(
            "bridge share of the p50 step latency {}: network round trip {} ({:.0} %), remote host {} ({:.0} %), plant host {} ({:.0} %)",
            fmt_ns(step_p50_ns),
            fmt_ns(h.network_ns.p50),
            pct(h.network_ns.p50),
            fmt_ns(h.remote_ns.p50),
            pct(h.remote_ns.p50),
            fmt_ns(local),
            pct(local)
        ))
    }
}
