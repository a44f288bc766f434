"""The monitor's page in a real headless browser (Debian's chromium) during
a real run: it loads, draws its three plots, and keeps updating while the
run lasts; at the end it shows the learner's phase and verdict the run
reported. scripts/page_probe.py drives the browser (DevTools protocol)."""

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = os.environ.get("STABILIZER_BIN", str(ROOT / "target" / "release" / "stabilizer"))


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def have_browser():
    return any(shutil.which(c) for c in ["chromium", "chromium-browser", "google-chrome"])


@pytest.fixture
def browser():
    if not have_browser():
        if os.environ.get("STABILIZER_REQUIRE_BROWSER"):
            pytest.fail("no chromium: scripts/test.sh installs it (apt install chromium)")
        pytest.skip("no chromium (apt install chromium)")


def test_the_page_updates_live_during_a_run_and_ends_with_the_runs_verdict(browser, tmp_path):
    port = free_port()
    loop = f"page{os.getpid()}"
    run = subprocess.Popen(
        [BIN, "run", "--json", "--loop", loop, "--rate-hz", "500", "--settle-steps", "2000",
         "--wait", "event", "--monitor-http", f"127.0.0.1:{port}", "--monitor-udp", "off"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # The page is served once the monitor is up.
        end = time.time() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.time() < end, "the monitor's page never listened"
                assert run.poll() is None, run.communicate()
                time.sleep(0.05)
        shot = tmp_path / "page.png"
        probe = subprocess.run(
            [sys.executable, str(ROOT / "scripts" / "page_probe.py"), f"http://127.0.0.1:{port}/",
             "--seconds", "8", "--every", "0.4", "--screenshot", str(shot)],
            capture_output=True, text=True, timeout=120)
        assert probe.returncode == 0, probe.stderr
        readings = [json.loads(l) for l in probe.stdout.splitlines() if l.strip()]
        out, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
    report = json.loads(out)
    assert report["outcome"] == "finished", err
    assert all(r.get("canvases") == 3 for r in readings), readings
    # The probe outlasts the run (about 5 s): its last readings are the end.
    # Live: while the run lasted, the page got new updates and redrew with
    # more points, reading after reading.
    live = [r for r in readings if r["phase"] != "waiting"]
    assert len(live) >= 3, readings
    grew = sum(1 for a, b in zip(readings, readings[1:]) if b["points"] > a["points"])
    assert grew >= 2, readings
    assert readings[-1]["redraws"] >= 3, readings
    steps = [int(r["last_step"]) for r in readings if r["last_step"] not in ("", "-")]
    assert steps and steps[-1] > steps[0], readings
    # The end: the page says what the run's report says.
    assert readings[-1]["phase"] == report["estimator"]["phase"], (readings[-1], report["estimator"]["phase"])
    assert readings[-1]["verdict"] == report["settle"]["verdict"], readings[-1]
    assert shot.stat().st_size > 10_000, "a screenshot of a drawn page"
