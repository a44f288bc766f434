"""Live tests start the real service (`stabilizer run --plant external`)
and real plant processes over iceoryx2 shared memory; nothing is mocked."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, List, Tuple

import pytest

REPO = Path(__file__).resolve().parents[2]


def stabilizer_bin() -> Path:
    path = Path(os.environ.get("STABILIZER_BIN", REPO / "target" / "release" / "stabilizer"))
    if not path.is_file():
        pytest.fail(f"{path} is missing: build it with `cargo build --release` (or set STABILIZER_BIN)")
    return path


class Service:
    """`stabilizer run --plant external --json` on a loop of its own."""

    def __init__(self, tag: str, extra: List[str]) -> None:
        self.loop = f"py{os.getpid()}-{tag}"
        # The defaults, each overridden by the same flag in `extra`.
        defaults = {
            "--exploration": "paper",
            "--connect-timeout": "30",
            # Event waits: robust on a loaded 2-core machine.
            "--wait": "event",
            "--episodes": "5", "--horizon": "400", "--settle-steps": "2000", "--seed": "1",
        }
        kept = [x for flag, value in defaults.items() if flag not in extra for x in (flag, value)]
        args = [str(stabilizer_bin()), "run", "--plant", "external", "--json", "--loop", self.loop] + kept + extra
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def finish(self, timeout: float = 120.0) -> Tuple[Dict[str, Any], str]:
        out, err = self.proc.communicate(timeout=timeout)
        try:
            return json.loads(out), err
        except json.JSONDecodeError as e:
            raise AssertionError(f"the service printed no JSON report ({e}); stderr:\n{err}") from e


@pytest.fixture
def service(request: pytest.FixtureRequest):
    started: List[Service] = []

    def start(extra: List[str] = []) -> Service:  # noqa: B006 - not mutated
        s = Service(request.node.name.replace("test_", "")[:20].replace("_", "-"), extra)
        started.append(s)
        return s

    yield start
    for s in started:
        if s.proc.poll() is None:
            s.proc.kill()
            s.proc.communicate()


def python_plant(*args: str) -> List[str]:
    return [sys.executable, *args]
