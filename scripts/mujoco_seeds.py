#!/usr/bin/env python3
"""Runs the MuJoCo cart-pole (examples/mujoco_cartpole.py) against the
service with its defaults, one run per seed, and prints the figures
BENCHMARKS.md's "A physics plant" table reports.

    .venv/bin/python scripts/mujoco_seeds.py --seeds 1-40 --jobs 2 [--out runs.jsonl] [--logs DIR]

Needs a release build (`cargo build --release`) and the test venv's
`mujoco` and `gymnasium[mujoco]` (scripts/test.sh installs them).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BIN = Path(os.environ.get("STABILIZER_BIN", REPO / "target" / "release" / "stabilizer"))


def seeds(spec: str) -> list[int]:
    out: list[int] = []
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


LOGS: Path | None = None


def one(seed: int, tag: str) -> dict:
    loop = f"mjs{os.getpid()}-{tag}-{seed}"
    svc = subprocess.Popen(
        [str(BIN), "run", "--plant", "external", "--json", "--loop", loop, "--connect-timeout", "30",
         "--config", str(REPO / "examples" / "mujoco_cartpole.toml")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    plant = subprocess.run([sys.executable, str(REPO / "examples" / "mujoco_cartpole.py"), "--loop", loop, "--seed", str(seed)],
                           capture_output=True, text=True, timeout=180)
    out, err = svc.communicate(timeout=180)
    if plant.returncode != 0 or not out.strip():
        return {"seed": seed, "error": (plant.stderr + err)[-2000:]}
    report = json.loads(out)
    pole = json.loads(plant.stdout.strip().splitlines()[-1])
    if LOGS is not None and not pole["pole_up"]:
        LOGS.mkdir(parents=True, exist_ok=True)
        (LOGS / f"seed-{seed}.log").write_text(err + plant.stderr + out)
    est = report.get("estimator", {})
    return {
        "seed": seed,
        "pole_up": pole["pole_up"],
        "max_abs_angle": pole["max_abs_angle"],
        "fell_at_step": pole.get("fell_at_step"),
        "verdict": report.get("verdict"),
        "outcome": report.get("outcome"),
        "confident": est.get("confident"),
        "learned_applied_step": report.get("learned_applied_step"),
        "horizon": est.get("horizon"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1-20", help="seeds, e.g. 1-40 or 1,5,9-12 (default 1-20)")
    ap.add_argument("--jobs", type=int, default=1, help="runs at once (default 1; 2 on a 2-CPU machine is fine)")
    ap.add_argument("--out", help="also write one JSON line per run here")
    ap.add_argument("--tag", default="s", help="loop-name tag (default s)")
    ap.add_argument("--logs", help="write the service's log and report of each run where the pole fell here")
    a = ap.parse_args()
    global LOGS
    LOGS = Path(a.logs) if a.logs else None
    if not BIN.exists():
        print(f"{BIN} does not exist: run `cargo build --release` first", file=sys.stderr)
        return 2
    ss = seeds(a.seeds)
    runs = []
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, a.jobs)) as ex:
        for i, r in enumerate(ex.map(lambda s: one(s, a.tag), ss), 1):
            runs.append(r)
            print(f"[{i}/{len(ss)}] {json.dumps(r)}", file=sys.stderr, flush=True)
    if a.out:
        Path(a.out).write_text("".join(json.dumps(r) + "\n" for r in runs))
    ok = [r for r in runs if "error" not in r]
    up = [r for r in ok if r["pole_up"]]
    true_verdict = sum(1 for r in ok if (r["verdict"] == "stabilized") <= r["pole_up"] and (r["pole_up"] or r["verdict"] == "not_stabilized"))
    conf = sum(1 for r in up if r["confident"] and r["learned_applied_step"] is not None and r["learned_applied_step"] < 2 * r["horizon"])
    steps = sorted(r["learned_applied_step"] for r in up if r["learned_applied_step"] is not None)
    angles = sorted(r["max_abs_angle"] for r in up)
    print(f"runs {len(runs)} ({len(runs) - len(ok)} errors), pole up {len(up)}, verdict true {true_verdict}, confident before 2T {conf}")
    if steps:
        p90 = steps[min(len(steps) - 1, int(0.9 * len(steps)))]
        print(f"steps to the learned gain: median {statistics.median(steps):.0f}, 90th percentile {p90}, range {steps[0]}-{steps[-1]}")
    if angles:
        print(f"max |angle| (runs up): median {statistics.median(angles):.3f}, largest {angles[-1]:.3f} rad")
    falls = [(r["seed"], r["fell_at_step"]) for r in ok if not r["pole_up"]]
    if falls:
        print(f"falls (seed, step): {falls}")
    return 0 if len(ok) == len(runs) else 1


if __name__ == "__main__":
    sys.exit(main())
