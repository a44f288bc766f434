#!/usr/bin/env bash
# The project's test command (README.md): formatting, lints, and every test
# (unit, integration with real processes over iceoryx2 shared memory), in
# release mode because the live-loop tests run real-time processes.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== cargo fmt --check"
cargo fmt --all -- --check

echo "== cargo clippy --all-targets -- -D warnings"
cargo clippy --release --all-targets -- -D warnings

echo "== cargo test --release"
cargo test --release -- --test-threads=1
