"""What root (or CAP_SYS_NICE, CAP_IPC_LOCK, /dev/cpu_dma_latency) buys the
default run, measured side by side: the same release binary run in turn as
root with the defaults, as root without them (--rt off --cpu-idle sleep),
as a normal user, and as a normal user with capabilities. Run as root, with
a normal account (scripts/test.sh makes stabilizer-ci1):

    python3 scripts/measure_privileges.py --runs 4 --user stabilizer-ci1 [--busy]

--busy runs a busy loop on every CPU meanwhile (a loaded machine). The
binaries are copied to a directory every user can read. Prints one line per
setting: stabilized runs, step latency p50/p99/p99.9 ranges, deadline misses.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--user", default="stabilizer-ci1")
    ap.add_argument("--busy", action="store_true")
    ap.add_argument("--settle-steps", default="5000")
    a = ap.parse_args()
    stage = tempfile.mkdtemp(prefix="stabilizer-measure-", dir="/tmp")
    os.chmod(stage, 0o755)
    for name in ["stabilizer", "stabilizer-plant", "stabilizer-controller", "stabilizer-estimator"]:
        shutil.copy(os.path.join(REPO, "target", "release", name), stage)
    bin_ = os.path.join(stage, "stabilizer")
    as_user = ["setpriv", "--reuid", a.user, "--regid", a.user, "--init-groups", "--reset-env"]
    caps = lambda c: ["--inh-caps", c, "--ambient-caps", c]  # noqa: E731
    settings = {
        "root, defaults": [],
        "root, --rt off --cpu-idle sleep": None,
        "normal user, defaults": as_user + ["--"],
        "normal user + CAP_SYS_NICE": as_user + caps("+sys_nice") + ["--"],
        "normal user + CAP_SYS_NICE + CAP_IPC_LOCK": as_user + caps("+sys_nice,+ipc_lock") + ["--"],
    }
    busy = []
    if a.busy:
        for cpu in range(os.cpu_count() or 1):
            busy.append(subprocess.Popen(["taskset", "-c", str(cpu), "sh", "-c", "while :; do :; done"]))
    rows = {k: [] for k in settings}
    try:
        for _ in range(a.runs):
            for name, prefix in settings.items():
                cmd = [bin_, "run", "--json", "--settle-steps", a.settle_steps]
                if prefix is None:
                    cmd += ["--rt", "off", "--cpu-idle", "sleep"]
                else:
                    cmd = prefix + cmd
                out = subprocess.run(cmd, capture_output=True, text=True, cwd="/tmp")
                v = json.loads(out.stdout)
                lat = v["latency_ns"]
                rows[name].append((v["stabilized"], lat["p50"], lat["p99"], lat["p999"], v["deadline_misses"], v["steps"]))
    finally:
        for b in busy:
            b.kill()
        shutil.rmtree(stage, ignore_errors=True)
    rng = lambda rs, i, d=1e3, f=".1f": f"{min(r[i] for r in rs) / d:{f}}-{max(r[i] for r in rs) / d:{f}}"  # noqa: E731
    for name, rs in rows.items():
        print(
            f"| {name} | {sum(r[0] for r in rs)}/{len(rs)} | {rng(rs, 1)} | {rng(rs, 2)} | {rng(rs, 3, f='.0f')} | {rng(rs, 4, 1, '.0f')} of {rs[0][5]} |"
        )


if __name__ == "__main__":
    main()
