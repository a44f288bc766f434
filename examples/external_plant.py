#!/usr/bin/env python3
"""An external plant in Python for stabilizer: two inverted pendulums coupled
by a spring, each with its own torque motor (examples/pendulums_model.py):
4 states, 2 inputs, open-loop unstable,
speaking the wire protocol of docs/PROTOCOL.md over iceoryx2 (PyPI package
`iceoryx2`, the same 0.10 release as the Rust crate).

    python examples/external_plant.py --loop lab            # in one terminal
    cargo run --release -- run --plant external --loop lab  # in another

It ticks at its own rate (default 400 Hz), publishes its state, waits for the
controller's input until the tick's deadline, and steps its own simulation
with its own noise. Killed (Ctrl-C), it simply goes silent: the controller and
estimator keep what they learned and continue when it is started again. After
an input flagged FINAL it publishes a last state flagged STOP and exits.
"""

import argparse
import ctypes
import json
import math
import os
import random
import sys
import time

import iceoryx2 as iox2

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pendulums_model import model  # noqa: E402

PROTOCOL_VERSION = 1
MAX_STATES = 16
MAX_INPUTS = 16
STATE_FLAG_STOP = 1
STATE_FLAG_MISSED_INPUT = 2
INPUT_FLAG_FINAL = 1
INPUT_FLAG_LEARNED = 4


class Header(ctypes.Structure):
    _fields_ = [
        ("version", ctypes.c_uint32),
        ("p", ctypes.c_uint32),
        ("r", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("step", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
    ]


class StateMsg(ctypes.Structure):
    """`StabilizerState` of docs/PROTOCOL.md (184 bytes)."""

    _fields_ = [
        ("header", Header),
        ("period_ns", ctypes.c_uint64),
        ("applied_gain_id", ctypes.c_uint64),
        ("session", ctypes.c_uint64),
        ("x", ctypes.c_double * MAX_STATES),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerState"


class InputMsg(ctypes.Structure):
    """`StabilizerInput` of docs/PROTOCOL.md (184 bytes)."""

    _fields_ = [
        ("header", Header),
        ("state_timestamp_ns", ctypes.c_uint64),
        ("gain_id", ctypes.c_uint64),
        ("episode", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("u", ctypes.c_double * MAX_INPUTS),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerInput"


assert ctypes.sizeof(StateMsg) == 184 and ctypes.sizeof(InputMsg) == 184


def open_pubsub(node, name, payload, buffer, history):
    """Same settings as the Rust side (docs/PROTOCOL.md), or opening fails."""
    return (
        node.service_builder(iox2.ServiceName.new(name))
        .publish_subscribe(payload)
        .max_publishers(1)
        .max_subscribers(8)
        .max_nodes(16)
        .subscriber_max_buffer_size(buffer)
        .history_size(history)
        .open_or_create()
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--loop", default="default", help="loop name (namespace of the services)")
    ap.add_argument("--rate-hz", type=float, default=400.0)
    ap.add_argument("--noise", type=float, default=0.01, help="process noise standard deviation")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--max-steps", type=int, default=100_000, help="stop after this many steps regardless")
    ap.add_argument("--connect-timeout", type=float, default=30.0, help="seconds to wait for the controller and estimator")
    ap.add_argument("--report", help="write a JSON summary here at the end")
    args = ap.parse_args()

    a, b = model()
    p, r = len(a), len(b[0])
    rng = random.Random(args.seed)
    # A new id for every start (not from the seed): a restarted plant must be
    # recognizable as a new session, whose steps start over.
    session = int.from_bytes(os.urandom(8), "little") | 1
    period = int(round(1e9 / args.rate_hz))

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().name(iox2.NodeName.new(f"stabilizer-{args.loop}-pyplant")).create(iox2.ServiceType.Ipc)
    base = f"stabilizer/{args.loop}"
    state_svc = open_pubsub(node, f"{base}/state", StateMsg, 8192, 0)
    input_svc = open_pubsub(node, f"{base}/input", InputMsg, 64, 0)
    state_pub = state_svc.publisher_builder().create()
    input_sub = input_svc.subscriber_builder().create()
    state_evt = node.service_builder(iox2.ServiceName.new(f"{base}/state.event")).event().open_or_create()
    notifier = state_evt.notifier_builder().create()
    input_evt = node.service_builder(iox2.ServiceName.new(f"{base}/input.event")).event().open_or_create()
    listener = input_evt.listener_builder().create()

    print(f"[pyplant] coupled inverted pendulums (p = {p}, r = {r}) on loop `{args.loop}`: waiting for a controller and an estimator", file=sys.stderr)
    give_up = time.monotonic() + args.connect_timeout
    try:
        while input_svc.dynamic_config.number_of_publishers < 1 or state_svc.dynamic_config.number_of_subscribers < 2:
            if time.monotonic() > give_up:
                print(f"[pyplant] error: no controller/estimator on loop `{args.loop}` within {args.connect_timeout:.0f} s", file=sys.stderr)
                return 1
            node.wait(iox2.Duration.from_millis(10))
    except iox2.NodeWaitFailure:
        return 0

    x = [0.05, 0.0, -0.03, 0.0]
    u = [0.0] * r
    applied_gain_id = 0
    missed_prev = False
    misses = 0
    learned_norms = []
    peak = 0.0
    t0 = time.monotonic_ns() + 10_000_000
    step = 0
    finished = False
    print(f"[pyplant] ticking at {args.rate_hz:.0f} Hz, session {session:x}", file=sys.stderr)
    try:
        while step < args.max_steps:
            tick = t0 + step * period
            while True:  # sleep to shortly before the tick, then spin
                left = tick - time.monotonic_ns()
                if left <= 0:
                    break
                if left > 600_000:
                    node.wait(iox2.Duration.from_micros((left - 400_000) // 1000))
            msg = StateMsg()
            msg.header = Header(PROTOCOL_VERSION, p, r, STATE_FLAG_MISSED_INPUT if missed_prev else 0, step, time.monotonic_ns())
            msg.period_ns = period
            msg.applied_gain_id = applied_gain_id
            msg.session = session
            for i, v in enumerate(x):
                msg.x[i] = v
            state_pub.loan_uninit().write_payload(msg).send()
            notifier.notify()
            deadline = tick + period - min(period // 10, 20_000)
            got = None
            # Poll for 100 us (a spinning controller answers within
            # microseconds), then block on the input event (an event-waiting
            # controller notifies it), waking at least every millisecond.
            spin_until = time.monotonic_ns() + 100_000
            while True:
                while got is None and (sample := input_sub.receive()) is not None:
                    m = sample.payload().contents
                    if m.header.version == PROTOCOL_VERSION and m.header.step == step and m.header.r == r:
                        got = (list(m.u[:r]), m.gain_id, m.header.flags)
                now = time.monotonic_ns()
                if got is not None or now >= deadline:
                    break
                if now >= spin_until:
                    listener.timed_wait(iox2.Duration.from_micros(max(1, min(deadline - now, 1_000_000) // 1000)))
            if got is None:
                misses += 1
                applied_gain_id = 0
                missed_prev = True
            else:
                u, applied_gain_id, flags = got
                missed_prev = False
                if flags & INPUT_FLAG_LEARNED:
                    learned_norms.append(math.sqrt(sum(v * v for v in x)))
                if flags & INPUT_FLAG_FINAL:
                    finished = True
            x = [
                sum(a[i][j] * x[j] for j in range(p)) + sum(b[i][j] * u[j] for j in range(r)) + rng.gauss(0.0, args.noise)
                for i in range(p)
            ]
            peak = max(peak, math.sqrt(sum(v * v for v in x)))
            step += 1
            if finished:
                stop = StateMsg()
                stop.header = Header(PROTOCOL_VERSION, p, r, STATE_FLAG_STOP, step, time.monotonic_ns())
                stop.period_ns = period
                stop.applied_gain_id = applied_gain_id
                stop.session = session
                for i, v in enumerate(x):
                    stop.x[i] = v
                state_pub.loan_uninit().write_payload(stop).send()
                notifier.notify()
                break
    except (iox2.NodeWaitFailure, iox2.ListenerWaitError):
        print("[pyplant] interrupted: going silent (start me again to continue the run)", file=sys.stderr)

    tail = learned_norms[len(learned_norms) * 3 // 4 :]
    summary = {
        "steps": step,
        "finished": finished,
        "deadline_misses": misses,
        "session": session,
        "steps_with_learned_gain": len(learned_norms),
        "peak_norm": peak,
        "settled_rms_norm": math.sqrt(sum(v * v for v in tail) / len(tail)) if tail else None,
        "final_norm": math.sqrt(sum(v * v for v in x)),
    }
    print(f"[pyplant] {json.dumps(summary)}", file=sys.stderr)
    if args.report:
        with open(args.report + ".tmp", "w") as f:
            json.dump(summary, f)
        os.replace(args.report + ".tmp", args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
