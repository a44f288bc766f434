//! Property-based fuzzing of everything input can reach: arbitrary bytes as
//! wire payloads, arbitrary text and arbitrary TOML documents as system and
//! loop configuration files. Nothing may panic; every rejection is an error
//! that names what is wrong.

use proptest::prelude::*;

use stabilizer::config::LoopConfig;
use stabilizer::protocol::{
    GainHead, Header, InputHead, LegacyInputMsg, LegacyStateMsg, MIN_PROTOCOL_VERSION,
    PROTOCOL_VERSION, ProtocolError, StateHead, gain_from_bytes, input_from_bytes, max_dims,
    state_from_bytes,
};
use stabilizer::system::System;

mod support;

const CASES: u32 = 4000;

fn payload(len: usize) -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        proptest::collection::vec(any::<u8>(), len..=len),
        proptest::collection::vec(any::<u8>(), 0..(len + 64)),
    ]
}

/// A refusal names a defect the sample really has.
fn assert_refusal_is_true(e: &ProtocolError, h: &Header, values: &[f64]) {
    match *e {
        ProtocolError::Version { got } => {
            assert_eq!(got, h.version);
            assert!(!(MIN_PROTOCOL_VERSION..=PROTOCOL_VERSION).contains(&got));
        }
        ProtocolError::DimensionRange { version, p, r } => {
            assert_eq!((version, p, r), (h.version, h.p, h.r));
            let (max_p, max_r) = max_dims(version);
            let ok = |n: u32, max: usize| (1..=max as u32).contains(&n);
            assert!(!(ok(p, max_p) && ok(r, max_r)), "{e}");
        }
        ProtocolError::PayloadLength { got, want, .. } => {
            assert_ne!(got, want, "{e}");
        }
        ProtocolError::NonFinite { index, value, .. } => {
            assert!(!value.is_finite(), "{e}");
            assert!(index < values.len(), "{e}");
            assert_eq!(values[index].to_bits(), value.to_bits(), "{e}");
        }
        ref other => {
            panic!("unexpected refusal of a sample validated without expectations: {other}")
        }
    }
}

/// `len` bytes cannot be a header of `head` bytes and whole f64 values.
fn not_whole(len: usize, head: usize) -> bool {
    len < head || (len - head) % 8 != 0
}

proptest! {
    #![proptest_config(support::props::config(CASES))]

    #[test]
    fn arbitrary_state_bytes_never_panic(bytes in payload(std::mem::size_of::<LegacyStateMsg>())) {
        if let Some(m) = state_from_bytes(&bytes) {
            match m.validate(None) {
                Ok(x) => {
                    prop_assert!((MIN_PROTOCOL_VERSION..=PROTOCOL_VERSION).contains(&m.header.version));
                    prop_assert_eq!(x.len(), m.header.p as usize);
                    prop_assert!(x.iter().all(|v| v.is_finite()) && !x.is_empty() && x.len() <= max_dims(m.header.version).0);
                }
                Err(e) => assert_refusal_is_true(&e, &m.header, &m.x),
            }
            if m.validate(Some((3, 3))).is_ok() {
                prop_assert!(m.header.p == 3 && m.header.r == 3);
            }
        } else {
            prop_assert!(not_whole(bytes.len(), std::mem::size_of::<StateHead>()));
        }
    }

    #[test]
    fn arbitrary_input_and_gain_bytes_never_panic(
        a in payload(std::mem::size_of::<LegacyInputMsg>()),
        b in payload(std::mem::size_of::<GainHead>() + 8 * 12),
    ) {
        match input_from_bytes(&a) {
            Some(m) => match m.validate(None) {
                Ok(u) => {
                    prop_assert_eq!(u.len(), m.header.r as usize);
                    prop_assert!(u.iter().all(|v| v.is_finite()));
                }
                Err(e) => assert_refusal_is_true(&e, &m.header, &m.u),
            },
            None => prop_assert!(not_whole(a.len(), std::mem::size_of::<InputHead>())),
        }
        match gain_from_bytes(&b) {
            Some(m) => match m.validate(None) {
                Ok(l) => {
                    prop_assert_eq!(l.len(), (m.header.p * m.header.r) as usize);
                    prop_assert!(l.iter().all(|v| v.is_finite()));
                }
                Err(ProtocolError::GainKind(k)) => prop_assert_eq!(k, m.kind),
                Err(e) => assert_refusal_is_true(&e, &m.header, &m.l),
            },
            None => prop_assert!(not_whole(b.len(), std::mem::size_of::<GainHead>())),
        }
    }

    #[test]
    fn arbitrary_text_as_a_system_file_never_panics(text in "\\PC{0,300}") {
        match System::from_toml_str(&text) {
            // Arbitrary text that happens to be a valid system is one.
            Ok(s) => prop_assert!(s.p() >= 1 && s.a.iter().all(|v| v.is_finite())),
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(msg.contains('`') || msg.contains("not valid") || msg.contains("TOML"), "{}", msg);
            }
        }
        if let Ok(c) = toml::from_str::<LoopConfig>(&text) {
            if c.validate().is_ok() {
                prop_assert!(c.rate_hz > 0.0 && c.rate_hz.is_finite());
            }
        }
    }

    #[test]
    fn arbitrary_matrices_as_a_system_never_panic(
        p in 0usize..5,
        r in 0usize..4,
        vals in proptest::collection::vec(prop_oneof![any::<f64>(), -3.0f64..3.0], 0..80),
        ragged in any::<bool>(),
    ) {
        let mut it = vals.iter().cycle();
        let mut mat = |rows: usize, cols: usize| -> String {
            let rs: Vec<String> = (0..rows)
                .map(|i| {
                    let n = if ragged && i == 0 { cols + 1 } else { cols };
                    let cells: Vec<String> = (0..n).map(|_| {
                        let v = *it.next().unwrap_or(&0.0);
                        if v.is_nan() { "nan".into() } else if v.is_infinite() { if v > 0.0 { "inf".into() } else { "-inf".into() } } else { format!("{v:?}") }
                    }).collect();
                    format!("[{}]", cells.join(", "))
                })
                .collect();
            format!("[{}]", rs.join(", "))
        };
        let text = format!("a = {}\nb = {}\nq = {}\nr = {}\n", mat(p, p), mat(p, r), mat(p, p), mat(r, r));
        match System::from_toml_str(&text) {
            Ok(s) => {
                prop_assert_eq!(s.p(), p);
                // A valid system always gives a verified answer or a typed error.
                if let Ok(sol) = stabilizer::math::dare::solve_dare(&s.a, &s.b, &s.q, &s.r) {
                    prop_assert!(sol.closed_loop_rho < 1.0);
                    prop_assert!(sol.k.iter().all(|v| v.is_finite()) && sol.l.iter().all(|v| v.is_finite()));
                    prop_assert!(sol.residual <= 16.0 * sol.residual_floor, "residual {:e}, rounding level {:e}", sol.residual, sol.residual_floor);
                }
            }
            Err(e) => prop_assert!(e.to_string().contains('`') || e.to_string().contains("not valid"), "{e}"),
        }
    }
}
