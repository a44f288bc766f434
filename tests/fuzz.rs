//! Property-based fuzzing of everything input can reach: arbitrary bytes as
//! wire payloads, arbitrary text and arbitrary TOML documents as system and
//! loop configuration files. Nothing may panic; every rejection is an error
//! that names what is wrong.

use proptest::prelude::*;

use stabilizer::config::LoopConfig;
use stabilizer::protocol::{gain_from_bytes, input_from_bytes, state_from_bytes};
use stabilizer::system::System;

const CASES: u32 = 4000;

fn payload(len: usize) -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        proptest::collection::vec(any::<u8>(), len..=len),
        proptest::collection::vec(any::<u8>(), 0..(len + 64)),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: CASES, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_state_bytes_never_panic(bytes in payload(std::mem::size_of::<stabilizer::protocol::StateMsg>())) {
        if let Some(m) = state_from_bytes(&bytes) {
            match m.validate(None) {
                Ok(x) => prop_assert!(x.iter().all(|v| v.is_finite()) && !x.is_empty() && x.len() <= 16),
                Err(e) => prop_assert!(!e.to_string().is_empty()),
            }
            let _ = m.validate(Some((3, 3)));
        } else {
            prop_assert_ne!(bytes.len(), std::mem::size_of::<stabilizer::protocol::StateMsg>());
        }
    }

    #[test]
    fn arbitrary_input_and_gain_bytes_never_panic(
        a in payload(std::mem::size_of::<stabilizer::protocol::InputMsg>()),
        b in payload(std::mem::size_of::<stabilizer::protocol::GainMsg>()),
    ) {
        if let Some(m) = input_from_bytes(&a) {
            if let Ok(u) = m.validate(None) {
                prop_assert!(u.iter().all(|v| v.is_finite()));
            }
        }
        if let Some(m) = gain_from_bytes(&b) {
            if let Ok(l) = m.validate(None) {
                prop_assert_eq!(l.len(), (m.header.p * m.header.r) as usize);
                prop_assert!(l.iter().all(|v| v.is_finite()));
            }
        }
    }

    #[test]
    fn arbitrary_text_as_a_system_file_never_panics(text in "\\PC{0,300}") {
        if let Err(e) = System::from_toml_str(&text) {
            prop_assert!(!e.to_string().is_empty());
        }
        let _ = toml::from_str::<LoopConfig>(&text).map(|c| c.validate().map(|_| c.system()));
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
                // A valid system always gives an answer or a typed error.
                let _ = stabilizer::math::dare::solve_dare(&s.a, &s.b, &s.q, &s.r);
            }
            Err(e) => prop_assert!(e.to_string().contains('`') || e.to_string().contains("not valid"), "{e}"),
        }
    }
}
