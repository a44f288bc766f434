"""Per-step latency accounting, the Python form of ``StepLatencies``
(src/latency.rs): every published state gets exactly one latency value,
whatever happened to its input.

- on time: the input arrived before the deadline (arrival - publication);
- late: it arrived after the deadline, matched to its step when it came;
- censored: it never came; recorded at the deadline (a lower bound).

A missed step waits in a queue of at most :data:`MAX_PENDING` for its late
input; it is censored when an input for a later step arrives, when the
queue is full, or when the run ends (:meth:`StepLatencies.finish`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Deque, List

from .protocol import TELEMETRY_CENSORED, TELEMETRY_LATE, TELEMETRY_ON_TIME

MAX_PENDING = 64


@dataclass(frozen=True)
class Resolved:
    """One step whose latency became known (status: a TELEMETRY_* code)."""

    step: int
    latency_ns: int
    status: int


@dataclass
class _Pending:
    step: int
    published_ns: int
    budget_ns: int


class StepLatencies:
    """Pure bookkeeping (no clock, no I/O); ``out`` lists collect what got resolved."""

    def __init__(self) -> None:
        self.on_time_steps = 0
        self.late_steps = 0
        self.censored_steps = 0
        self._pending: Deque[_Pending] = deque()

    @property
    def total(self) -> int:
        """Every step resolved so far."""
        return self.on_time_steps + self.late_steps + self.censored_steps

    @property
    def pending(self) -> int:
        """Missed steps still waiting for a late input."""
        return len(self._pending)

    def on_time(self, step: int, latency_ns: int, out: List[Resolved]) -> None:
        """Step ``step``'s input arrived in time (earlier missed steps are censored)."""
        self._censor_before(step, out)
        self._resolve(step, latency_ns, TELEMETRY_ON_TIME, out)

    def missed(self, step: int, published_ns: int, deadline_ns: int, out: List[Resolved]) -> None:
        """Step ``step`` reached its deadline without its input."""
        if len(self._pending) == MAX_PENDING:
            old = self._pending.popleft()
            self._resolve(old.step, old.budget_ns, TELEMETRY_CENSORED, out)
        self._pending.append(_Pending(step, published_ns, max(0, deadline_ns - published_ns)))

    def late_input(self, step: int, arrival_ns: int, out: List[Resolved]) -> bool:
        """An input for the past step ``step`` arrived: resolved as late if
        that step waits; ``False`` if none does (a duplicate or stale input)."""
        if not any(p.step == step for p in self._pending):
            return False
        self._censor_before(step, out)
        p = self._pending.popleft()
        self._resolve(step, max(arrival_ns - p.published_ns, p.budget_ns), TELEMETRY_LATE, out)
        return True

    def finish(self, out: List[Resolved]) -> None:
        """The run ended: every waiting step is censored."""
        while self._pending:
            p = self._pending.popleft()
            self._resolve(p.step, p.budget_ns, TELEMETRY_CENSORED, out)

    def _censor_before(self, step: int, out: List[Resolved]) -> None:
        while self._pending and self._pending[0].step < step:
            p = self._pending.popleft()
            self._resolve(p.step, p.budget_ns, TELEMETRY_CENSORED, out)

    def _resolve(self, step: int, latency_ns: int, status: int, out: List[Resolved]) -> None:
        if status == TELEMETRY_ON_TIME:
            self.on_time_steps += 1
        elif status == TELEMETRY_LATE:
            self.late_steps += 1
        else:
            self.censored_steps += 1
        out.append(Resolved(step, latency_ns, status))
