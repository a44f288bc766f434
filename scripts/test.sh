#!/usr/bin/env bash
# The project's test command (README.md): formatting, lints, and every test
# (unit, integration with real processes over iceoryx2 shared memory), in
# release mode because the live-loop tests run real-time processes.
set -euo pipefail
cd "$(dirname "$0")/.."

# The Python plant package (python/, on PyPI iceoryx2 at the same 0.10
# release as the Rust crate, and numpy) and pytest, in a local venv. pip is
# run as `python -m pip` (a copied venv's pip script may point elsewhere);
# the package is reinstalled only when python/ changed.
# The MuJoCo cart-pole tests need gymnasium[mujoco] (PyPI mujoco wheels
# bundle the engine); they must run, not skip.
# The monitor's page test drives a real headless browser (Debian's
# chromium) over its DevTools protocol (PyPI websocket-client).
if ! .venv/bin/python -c "import iceoryx2, numpy, pytest, gymnasium, mujoco, websocket" 2>/dev/null; then
  echo "== creating .venv with iceoryx2, numpy, pytest, gymnasium[mujoco], websocket-client (PyPI)"
  [ -x .venv/bin/python ] || python3 -m venv .venv
  .venv/bin/python -m pip install --quiet --disable-pip-version-check "iceoryx2==0.10.*" numpy pytest "gymnasium[mujoco]>=1.0" websocket-client
fi
if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ]; then
    echo "== apt-get install chromium (the monitor's page test)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null \
      || { apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null; }
  else
    echo "chromium is missing: install it (sudo apt-get install chromium) for the page test" >&2
    exit 1
  fi
fi
export STABILIZER_REQUIRE_BROWSER=1
export STABILIZER_REQUIRE_MUJOCO=1
stamp=".venv/.stabilizer-plant.stamp"
hash="$(find python -name '*.py' -o -name '*.toml' -o -name py.typed | LC_ALL=C sort | xargs cat | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$hash" ] || ! .venv/bin/python -c "import stabilizer_plant" 2>/dev/null; then
  echo "== pip install ./python"
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --no-deps --force-reinstall ./python
  echo "$hash" > "$stamp"
fi
export STABILIZER_PYTHON="$PWD/.venv/bin/python"

# As root (CI is), a part of the live suite also runs as two normal users
# (tests/unprivileged.rs): accounts without privileges, made here once, and
# a venv of the second account's own with the plant package
# (root's venv lives where they may not enter).
if [ "$(id -u)" = 0 ]; then
  users="stabilizer-ci1 stabilizer-ci2"
  for u in $users; do
    id -u "$u" >/dev/null 2>&1 || useradd --create-home --shell /bin/sh "$u"
  done
  export STABILIZER_TEST_USERS="${users// /,}"
  export STABILIZER_REQUIRE_UNPRIVILEGED=1
  pyuser=stabilizer-ci2
  pyhome="$(getent passwd "$pyuser" | cut -d: -f6)"
  syspython=/usr/bin/python3
  [ -x "$syspython" ] || syspython="$(command -v python3)"
  pkgcopy="$(mktemp -d /tmp/stabilizer-pkg-XXXXXX)"
  cp -r python "$pkgcopy/" && rm -rf "$pkgcopy"/python/*.egg-info "$pkgcopy"/python/build
  chown -R "$pyuser" "$pkgcopy"
  as_pyuser() { setpriv --reuid "$pyuser" --regid "$pyuser" --init-groups --reset-env -- "$@"; }
  if [ "$(as_pyuser cat "$pyhome/venv/.stabilizer-plant.stamp" 2>/dev/null)" != "$hash" ]; then
    echo "== a venv of $pyuser with iceoryx2, numpy and ./python (the unprivileged tests)"
    as_pyuser "$syspython" -m venv --clear "$pyhome/venv"
    (cd /tmp && as_pyuser "$pyhome/venv/bin/python" -m pip install --quiet --disable-pip-version-check "iceoryx2==0.10.*" numpy "$pkgcopy/python")
    echo "$hash" | as_pyuser tee "$pyhome/venv/.stabilizer-plant.stamp" >/dev/null
  fi
  rm -rf "$pkgcopy"
  export STABILIZER_TEST_USER_PYTHON="$pyhome/venv/bin/python"
fi

echo "== no merge-conflict markers in the tree"
if git grep -nE '^(<<<<<<<|>>>>>>>)( |$)|^=======$' -- . ':!*.lock' ; then
  echo "merge-conflict markers are committed (above): resolve them" >&2
  exit 1
fi

echo "== cargo fmt --check"
cargo fmt --all -- --check

echo "== cargo clippy --all-targets --features zenoh -- -D warnings"
cargo clippy --release --all-targets --features zenoh -- -D warnings

echo "== cargo doc (broken intra-doc links fail)"
RUSTDOCFLAGS="-D rustdoc::broken_intra_doc_links -A rustdoc::private_intra_doc_links" cargo doc --no-deps --document-private-items --features zenoh --quiet

echo "== cargo test --release --features zenoh (the bridge tests need the zenoh feature)"
cargo test --release --features zenoh -- --test-threads=1

echo "== pytest python/tests tests/browser (the plant package, the monitor's page, against the release build)"
STABILIZER_BIN="$PWD/target/release/stabilizer" .venv/bin/python -m pytest -q python/tests tests/browser
