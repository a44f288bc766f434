#!/usr/bin/env python3
"""Open the monitor's page in a real headless browser and watch it update.

Starts Debian's chromium headless with its DevTools port, loads URL, and
every --every seconds reads the page's own counters (the `updates` element:
updates applied, points plotted, redraws, last step) through the DevTools
protocol; prints one JSON line per reading. With --screenshot FILE it saves
a PNG of the page at the end (the README's picture is made this way).

    python scripts/page_probe.py http://127.0.0.1:8080/ --seconds 5 --screenshot page.png

Needs `chromium` (apt install chromium) and the PyPI package
websocket-client (scripts/test.sh installs both for the tests).
"""

import argparse
import base64
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request

import websocket

PROBE = (
    "JSON.stringify((() => { const e = document.getElementById('updates');"
    " const t = id => document.getElementById(id).textContent;"
    " return { updates: +e.dataset.updates, points: +e.dataset.points,"
    " redraws: +(e.dataset.redraws || 0), last_step: e.dataset.lastStep,"
    " phase: t('phase'), verdict: t('verdict'), misses: t('misses'),"
    " canvases: document.querySelectorAll('canvas').length }; })())"
)


def find_chromium(given):
    for c in [given, "chromium", "chromium-browser", "google-chrome"]:
        if c and shutil.which(c):
            return shutil.which(c)
    sys.exit("no chromium found: install it (apt install chromium) or give --chromium PATH")


class DevTools:
    def __init__(self, ws_url):
        self.ws = websocket.create_connection(ws_url, timeout=20, suppress_origin=True)
        self.next_id = 0

    def call(self, method, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("url")
    ap.add_argument("--seconds", type=float, default=5.0, help="how long to watch")
    ap.add_argument("--every", type=float, default=0.5, help="seconds between readings")
    ap.add_argument("--screenshot", help="save a PNG of the page at the end")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=900)
    ap.add_argument("--chromium")
    args = ap.parse_args()
    exe = find_chromium(args.chromium)
    profile = tempfile.mkdtemp(prefix="stabilizer-page-")
    proc = subprocess.Popen(
        [exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
         "--remote-debugging-port=0", "--remote-allow-origins=http://127.0.0.1",
         f"--user-data-dir={profile}",
         f"--window-size={args.width},{args.height}", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        port_file = os.path.join(profile, "DevToolsActivePort")
        end = time.time() + 30
        while not (os.path.exists(port_file) and open(port_file).read().strip()):
            if time.time() > end or proc.poll() is not None:
                sys.exit("chromium did not open its DevTools port within 30 s")
            time.sleep(0.1)
        port = int(open(port_file).read().split()[0])
        targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10))
        page = next(t for t in targets if t.get("type") == "page")
        dt = DevTools(page["webSocketDebuggerUrl"])
        dt.call("Page.enable")
        dt.call("Page.navigate", url=args.url)
        end = time.time() + args.seconds
        while True:
            time.sleep(args.every)
            r = dt.call("Runtime.evaluate", expression=PROBE, returnByValue=True)
            value = r.get("result", {}).get("value")
            reading = json.loads(value) if isinstance(value, str) else {"error": str(r)}
            reading["at"] = round(time.time(), 3)
            print(json.dumps(reading), flush=True)
            if time.time() >= end:
                break
        if args.screenshot:
            shot = dt.call("Page.captureScreenshot", format="png")
            with open(args.screenshot, "wb") as f:
                f.write(base64.b64decode(shot["data"]))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        shutil.rmtree(profile, ignore_errors=True)


if __name__ == "__main__":
    main()
