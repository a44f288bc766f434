//! Property tests that cannot fail at random.
//!
//! By default every property runs a fixed number of cases from a fixed RNG
//! seed, so the test command sees the same cases on every run and a
//! submission is never failed by a case nobody has seen. Failures found
//! earlier are replayed first from the committed `*.proptest-regressions`
//! files next to each test file.
//!
//! To look for new failures, run with fresh seeds:
//!
//! ```sh
//! STABILIZER_PROPTEST_FRESH=100000 cargo test --release --test core -- dare
//! ```
//!
//! `STABILIZER_PROPTEST_FRESH=N` draws a random seed and runs N cases per
//! property. proptest then prints the minimal failing input and appends a
//! `cc ...` line to the test file's regressions file: commit that line (and
//! fix the cause) so the case is replayed forever.

use proptest::test_runner::{Config, RngSeed};

/// The fixed seed of the test command's property tests.
pub const FIXED_SEED: u64 = 0x5741_B111_2E12_0001;

/// The environment variable that switches to fresh random cases.
pub const FRESH_VAR: &str = "STABILIZER_PROPTEST_FRESH";

/// `cases` cases from [`FIXED_SEED`], or, with `STABILIZER_PROPTEST_FRESH=N`
/// set, N cases from a fresh random seed.
pub fn config(cases: u32) -> Config {
    let fresh = std::env::var(FRESH_VAR).ok().map(|v| {
        v.trim().parse::<u32>().unwrap_or_else(|_| {
            panic!("{FRESH_VAR}={v:?}: expected a number of cases, e.g. {FRESH_VAR}=100000")
        })
    });
    match fresh {
        Some(n) => Config {
            cases: n,
            rng_seed: RngSeed::Random,
            ..Config::default()
        },
        None => Config {
            cases,
            rng_seed: RngSeed::Fixed(FIXED_SEED),
            ..Config::default()
        },
    }
}

/// In fresh-seed mode, prints each new worst value of `what` (with the case
/// that produced it) to stderr, so a long exploration ends with the worst
/// case it saw (run with `--nocapture`). Silent in the fixed-seed mode.
pub fn track_worst(what: &'static str, value: f64, case: impl FnOnce() -> String) {
    use std::collections::BTreeMap;
    use std::sync::Mutex;
    static WORST: Mutex<BTreeMap<&'static str, (f64, u64)>> = Mutex::new(BTreeMap::new());
    if std::env::var_os(FRESH_VAR).is_none() {
        return;
    }
    let Ok(mut worst) = WORST.lock() else { return };
    let entry = worst.entry(what).or_insert((f64::NEG_INFINITY, 0));
    entry.1 += 1;
    if value > entry.0 {
        entry.0 = value;
        eprintln!(
            "worst {what} after {} cases: {value:e} at {}",
            entry.1,
            case()
        );
    }
}
