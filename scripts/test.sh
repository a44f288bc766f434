#!/usr/bin/env bash
# The project's test command (README.md): formatting, lints, and every test
# (unit, integration with real processes over iceoryx2 shared memory), in
# release mode because the live-loop tests run real-time processes.
set -euo pipefail
cd "$(dirname "$0")/.."

# The Python external plant's test needs the iceoryx2 package from PyPI, at
# the same 0.10 release as the Rust crate, in a local venv.
if ! .venv/bin/python -c "import iceoryx2" 2>/dev/null; then
  echo "== creating .venv with iceoryx2 (PyPI)"
  python3 -m venv .venv
  .venv/bin/pip install --quiet --disable-pip-version-check "iceoryx2==0.10.*"
fi
export STABILIZER_PYTHON="$PWD/.venv/bin/python"

echo "== cargo fmt --check"
cargo fmt --all -- --check

echo "== cargo clippy --all-targets -- -D warnings"
cargo clippy --release --all-targets -- -D warnings

echo "== cargo test --release"
cargo test --release -- --test-threads=1
