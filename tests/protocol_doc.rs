//! docs/PROTOCOL.md's byte layouts and service settings are those of
//! `stabilizer::protocol` and `stabilizer::transport` (the Python side is
//! checked against the same tables by python/tests/test_protocol.py).

use std::collections::BTreeMap;
use std::mem::{offset_of, size_of};

use stabilizer::protocol::*;
use stabilizer::transport::{GAIN_HISTORY, STATE_BUFFER, STATUS_BUFFER, TELEMETRY_BUFFER};

type Layout = (usize, Vec<(usize, String, String)>);

fn doc_layouts() -> BTreeMap<String, Layout> {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/PROTOCOL.md"))
        .expect("docs/PROTOCOL.md is readable");
    let mut out = BTreeMap::new();
    let mut current: Option<String> = None;
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("### `") {
            let (name, tail) = rest.split_once("` (").expect("### `Type` (N bytes)");
            let size = tail
                .split_once(" bytes)")
                .expect("(N bytes)")
                .0
                .parse()
                .unwrap();
            out.insert(name.to_string(), (size, Vec::new()));
            current = Some(name.to_string());
        } else if line.starts_with('#') {
            current = None;
        } else if let (Some(c), Some(row)) = (&current, line.strip_prefix("| ")) {
            let cells: Vec<&str> = row.split(" | ").collect();
            if let Ok(offset) = cells[0].parse::<usize>() {
                let field = cells[1].trim_matches('`').to_string();
                out.get_mut(c)
                    .unwrap()
                    .1
                    .push((offset, field, cells[2].to_string()));
            }
        }
    }
    out
}

macro_rules! layout {
    ($t:ty; $($f:ident: $ty:expr),* $(,)?) => {
        (size_of::<$t>(), vec![$((offset_of!($t, $f), stringify!($f).to_string(), $ty.to_string())),*])
    };
}

#[test]
fn the_documented_layouts_are_the_rust_definitions() {
    let states = format!("f64[{LEGACY_MAX_STATES}]");
    let inputs = format!("f64[{LEGACY_MAX_INPUTS}]");
    let ours: BTreeMap<String, Layout> = [
        ("StabilizerHeader", layout!(Header; version: "u32", p: "u32", r: "u32", flags: "u32", step: "u64", timestamp_ns: "u64")),
        ("StabilizerStateHeader", layout!(StateHead; header: "Header", period_ns: "u64", applied_gain_id: "u64", session: "u64")),
        ("StabilizerInputHeader", layout!(InputHead; header: "Header", state_timestamp_ns: "u64", gain_id: "u64", episode: "u32", reserved: "u32")),
        ("StabilizerGainHeader", layout!(GainHead; header: "Header", gain_id: "u64", kind: "u32", episode: "u32", settle_steps: "u64", session: "u64")),
        ("StabilizerLimitsHeader", layout!(LimitsHead; header: "Header", session: "u64")),
        ("StabilizerState", layout!(LegacyStateMsg; header: "Header", period_ns: "u64", applied_gain_id: "u64", session: "u64", x: states)),
        ("StabilizerInput", layout!(LegacyInputMsg; header: "Header", state_timestamp_ns: "u64", gain_id: "u64", episode: "u32", reserved: "u32", u: inputs)),
        ("StabilizerTelemetry", layout!(TelemetryMsg; header: "Header", session: "u64", latency_ns: "u64", status: "u32", reserved: "u32", resolved_steps: "u64", skipped_ticks: "u64")),
        ("StabilizerStatus", layout!(StatusMsg; header: "Header", session: "u64", gain_id: "u64", phase: "u32", episode: "u32", verdict: "u32", ended: "u32", rows: "u64", confidence_rho: "f64", estimated_rho: "f64", predicted_rms_norm: "f64", peak_norm: "f64")),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    assert_eq!(doc_layouts(), ours);
}

#[test]
fn the_documented_dimensions_and_service_names_are_the_rust_ones() {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/PROTOCOL.md")).unwrap();
    assert!(text.contains(&format!(
        "1..={MAX_STATES} states and 1..={MAX_INPUTS} inputs"
    )));
    let n = ServiceNames::new("LOOP").unwrap();
    for name in [
        &n.state,
        &n.input,
        &n.gain,
        &n.limits,
        &n.legacy_state,
        &n.legacy_input,
        &n.telemetry,
        &n.status,
    ] {
        assert!(
            text.contains(&format!("| `{name}` |")),
            "{name} is not in the services table"
        );
    }
}

#[test]
fn the_documented_settings_and_version_are_the_rust_ones() {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/PROTOCOL.md")).unwrap();
    assert!(text.starts_with(&format!(
        "# stabilizer wire protocol, version {PROTOCOL_VERSION}\n"
    )));
    let row = |name: &str| -> Vec<usize> {
        let line = text
            .lines()
            .find(|l| l.starts_with(&format!("| `{name}` |")))
            .unwrap_or_else(|| panic!("docs/PROTOCOL.md has no `{name}` row"));
        line.split(" | ")
            .skip(1)
            .map(|c| c.trim_matches(|c| c == '|' || c == ' ').parse().unwrap())
            .collect()
    };
    // state, input, gain, telemetry, limits, status (src/transport.rs).
    assert_eq!(
        row("subscriber_max_buffer_size"),
        [STATE_BUFFER, 64, 64, TELEMETRY_BUFFER, 4, STATUS_BUFFER]
    );
    assert_eq!(row("history_size"), [0, 0, GAIN_HISTORY, 0, 1, 1]);
    assert_eq!(row("max_publishers"), [1, 1, 1, 1, 1, 1]);
    assert_eq!(row("max_subscribers"), [8, 8, 8, 8, 8, 8]);
    assert_eq!(row("max_nodes"), [16, 16, 16, 16, 16, 16]);
}
