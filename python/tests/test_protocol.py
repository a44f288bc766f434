"""The Python wire types against docs/PROTOCOL.md (offsets, sizes, type
names), and the pure parts of the package. tests/protocol_doc.rs checks the
Rust side against the same tables."""

from __future__ import annotations

import ctypes
import re
from typing import Dict, List, Tuple

import pytest

from stabilizer_plant import ProtocolError, ServiceNames, StepLatencies
from stabilizer_plant import protocol as wire

from conftest import REPO

_CTYPE_NAMES = {ctypes.c_uint32: "u32", ctypes.c_uint64: "u64", ctypes.c_double: "f64"}


def doc_layouts() -> Dict[str, Tuple[int, List[Tuple[int, str, str]]]]:
    """`### \\`TypeName\\` (N bytes)` headings of docs/PROTOCOL.md and their
    `| offset | field | type |` rows."""
    text = (REPO / "docs" / "PROTOCOL.md").read_text()
    out: Dict[str, Tuple[int, List[Tuple[int, str, str]]]] = {}
    current = None
    for line in text.splitlines():
        m = re.match(r"^### `(\w+)` \((\d+) bytes\)", line)
        if m:
            current = m.group(1)
            out[current] = (int(m.group(2)), [])
            continue
        if line.startswith("#"):
            current = None
            continue
        row = re.match(r"^\| (\d+) \| `(\w+)` \| ([\w\[\]]+) \|", line)
        if current and row:
            out[current][1].append((int(row.group(1)), row.group(2), row.group(3)))
    return out


def type_of(ctype: type) -> str:
    if issubclass(ctype, ctypes.Structure):
        return "Header" if ctype is wire.Header else ctype.type_name()
    if issubclass(ctype, ctypes.Array):
        return f"{_CTYPE_NAMES[ctype._type_]}[{ctype._length_}]"
    return _CTYPE_NAMES[ctype]


def test_every_payload_is_documented_with_its_exact_layout() -> None:
    doc = doc_layouts()
    assert set(doc) == set(wire.PAYLOADS), f"documented {sorted(doc)}, defined {sorted(wire.PAYLOADS)}"
    for name, cls in wire.PAYLOADS.items():
        size, rows = doc[name]
        assert size == ctypes.sizeof(cls), name
        ours = [(getattr(cls, f).offset, f, type_of(t)) for f, t in cls._fields_]
        assert rows == ours, f"{name}: docs/PROTOCOL.md says {rows}, Python defines {ours}"


def test_service_settings_match_the_document() -> None:
    text = (REPO / "docs" / "PROTOCOL.md").read_text()
    for setting in ("max_publishers", "max_subscribers", "max_nodes", "subscriber_max_buffer_size", "history_size"):
        m = re.search(rf"^\| `{setting}` \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \|", text, re.M)
        assert m, f"docs/PROTOCOL.md has no row for {setting}"
        doc = [int(v) for v in m.groups()]
        ours = [
            getattr(wire.SERVICE_SETTINGS[s], setting)
            for s in ("state", "input", "gain", "telemetry", "limits", "status")
        ]
        assert doc == ours, setting


def test_loop_names_are_checked() -> None:
    assert ServiceNames.of("lab-1_a").telemetry == "stabilizer/lab-1_a/telemetry"
    for bad in ["", "a/b", "with space", "x" * 65]:
        with pytest.raises(ProtocolError):
            ServiceNames.of(bad)


def test_every_step_gets_one_latency() -> None:
    s, out = StepLatencies(), []
    s.on_time(0, 100, out)
    s.missed(1, 1000, 3000, out)
    s.missed(2, 2000, 4000, out)
    assert s.late_input(2, 9000, out)  # step 1 is censored first
    assert not s.late_input(2, 9500, out)  # a duplicate
    s.missed(3, 5000, 6000, out)
    s.finish(out)
    assert [(o.step, o.latency_ns, o.status) for o in out] == [
        (0, 100, wire.TELEMETRY_ON_TIME),
        (1, 2000, wire.TELEMETRY_CENSORED),
        (2, 7000, wire.TELEMETRY_LATE),
        (3, 1000, wire.TELEMETRY_CENSORED),
    ]
    assert (s.on_time_steps, s.late_steps, s.censored_steps, s.pending) == (1, 1, 2, 0)


def test_an_open_cut_short_by_a_signal_is_tried_again_and_other_errors_are_not() -> None:
    import iceoryx2 as iox2

    from stabilizer_plant import ipc
    from stabilizer_plant import plant as pl

    node = iox2.NodeBuilder.new().config(ipc.config()).create(iox2.ServiceType.Ipc)
    calls: List[int] = []

    def flaky() -> int:
        calls.append(1)
        if len(calls) < 3:
            raise RuntimeError("EventCreateError(Interrupt)")
        return len(calls)

    assert pl._retry_interrupted(node, flaky) == 3

    def denied() -> None:
        calls.append(1)
        raise RuntimeError("EventCreateError(InsufficientPermissions)")

    calls.clear()
    with pytest.raises(RuntimeError, match="InsufficientPermissions"):
        pl._retry_interrupted(node, denied)
    assert len(calls) == 1

    def always() -> None:
        calls.append(1)
        raise RuntimeError("EventCreateError(Interrupt)")

    calls.clear()
    with pytest.raises(RuntimeError, match="Interrupt"):
        pl._retry_interrupted(node, always)
    assert len(calls) == pl._OPEN_RETRIES + 1


_SLEEP_PROBE = r"""
import os, signal, threading, time, types
import iceoryx2 as iox2
from stabilizer_plant import ipc
from stabilizer_plant import plant as pl

node = iox2.NodeBuilder.new().config(ipc.config()).create(iox2.ServiceType.Ipc)
ports = types.SimpleNamespace(node=node)
ports.stop_requested = lambda: pl._Loop.stop_requested(ports)
sleep = lambda ns: pl._Loop.sleep_ns(ports, ns)
sleep(1)  # iceoryx2 installs its signal handler on the first wait

def during(sig):
    threading.Timer(0.05, os.kill, (os.getpid(), sig)).start()
    t = time.monotonic()
    go_on = sleep(1_000_000_000)
    return go_on, time.monotonic() - t < 0.9

print("cont", *during(signal.SIGCONT))
print("int", *during(signal.SIGINT))
os.kill(os.getpid(), signal.SIGTERM)  # pending before the sleep starts
print("term-before", sleep(10_000_000))
"""


def test_a_plant_sleep_ends_the_run_on_sigint_or_sigterm_only() -> None:
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _SLEEP_PROBE], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.split()[0] in ("cont", "int", "term-before")]
    # SIGCONT cuts the sleep short and the plant goes on; SIGINT during the
    # sleep and SIGTERM pending before it both mean stop.
    assert lines == ["cont True True", "int False True", "term-before False"], out.stdout
