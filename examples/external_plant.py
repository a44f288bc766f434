#!/usr/bin/env python3
"""An external plant in Python for stabilizer: two inverted pendulums coupled
by a spring, each with its own torque motor (examples/pendulums_model.py):
4 states, 2 inputs, open-loop unstable. The protocol (version 3: payloads
sized by the plant, telemetry), deadlines, STOP and restarts are the `stabilizer_plant`
package's (`pip install ./python`).

    python examples/external_plant.py --loop lab            # in one terminal
    cargo run --release -- run --plant external --loop lab  # in another

Killed (Ctrl-C), it goes silent: the service keeps what it learned and
continues when it is started again (as a new session).
"""

import argparse
import json
import os
import sys

import numpy as np
from stabilizer_plant import LinearPlant, run

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pendulums_model import model  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--loop", default="default", help="loop name (namespace of the services)")
ap.add_argument("--rate-hz", type=float, default=400.0)
ap.add_argument("--noise", type=float, default=0.01, help="process noise standard deviation")
ap.add_argument("--seed", type=int, default=7)
ap.add_argument("--max-steps", type=int, default=100_000, help="stop after this many steps regardless")
ap.add_argument("--connect-timeout", type=float, default=30.0, help="seconds to wait for the service")
ap.add_argument("--protocol", type=int, default=3, choices=[1, 2, 3], help="2: an old 16-slot plant; 1: one without telemetry")
ap.add_argument("--report", help="write a JSON summary here at the end")
args = ap.parse_args()

a, b = model()
plant = LinearPlant(a, b, noise_std=args.noise, x0=[0.05, 0.0, -0.03, 0.0], seed=args.seed)
summary = run(plant, args.rate_hz, args.loop, max_steps=args.max_steps,
              connect_timeout=args.connect_timeout, protocol_version=args.protocol)
print(json.dumps(summary.to_dict()))
if args.report:
    with open(args.report + ".tmp", "w") as f:
        json.dump(summary.to_dict(), f)
    os.replace(args.report + ".tmp", args.report)
