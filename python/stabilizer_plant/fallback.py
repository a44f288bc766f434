"""Miss policy ``gain``: a missed step is never open loop (src/fallback.rs).

The plant keeps the gain schedule the estimator publishes on the loop's
gain service (the messages the controller takes) and, when ``u(t)``
misses its deadline, applies the controller's rule itself: ``u = L x(t) +
dither`` with the gain in force for step ``t`` (the newest one whose
``apply_from <= t``), clipped to the plant's input limits. The next state
carries that gain's id and ``STATE_FLAG_FALLBACK_INPUT`` (with the missed
flag), so the estimator can fit the pair. Before the first gain: ``u = 0``.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

_MASK = (1 << 64) - 1


def _mix(z: int) -> int:
    z = (z + 0x9E3779B97F4A7C15) & _MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return z ^ (z >> 31)


def dither_normal(gain_id: int, step: int, i: int) -> float:
    """The dither's standard normal number for input ``i`` at plant step
    ``step`` under gain ``gain_id`` (docs/PROTOCOL.md): a doublet, steps
    ``2j`` and ``2j + 1`` take one draw with opposite signs."""
    sign = 1.0 if step % 2 == 0 else -1.0
    j = step // 2
    a = _mix((gain_id ^ _mix((j ^ _mix(i)) & _MASK)) & _MASK)
    b = _mix(a)
    u1 = ((a >> 11) + 1.0) / float(1 << 53)
    u2 = (b >> 11) / float(1 << 53)
    return sign * math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


class FallbackGains:
    """The gain schedule of one plant session, and the fallback input."""

    def __init__(self, p: int, r: int, session: int) -> None:
        self.p, self.r, self.session = p, r, session
        #: (apply_from, id) -> (L as r x p, dither_std or None)
        self._pending: List[Tuple[int, int, np.ndarray, Optional[np.ndarray]]] = []
        self._current: Optional[Tuple[int, int, np.ndarray, Optional[np.ndarray]]] = None
        self._seen: Dict[int, bool] = {}
        #: Gains refused (wrong size, non-finite, negative dither).
        self.refused = 0

    def on_gain(self, gain_id: int, session: int, apply_from: int, p: int, r: int, values: Sequence[float], kind: int = 0, version: int = 3) -> bool:
        """Takes one gain message (its header fields and its ``r p + r``
        values). ``True``: scheduled; ``False``: another session's, a
        replay, or refused (counted in ``refused``: the controller refuses
        the same)."""
        if session != self.session or gain_id in self._seen:
            return False
        v = np.asarray(values, dtype=float)
        if (
            version != 3
            or kind not in (0, 1)
            or p != self.p
            or r != self.r
            or v.shape != (r * p + r,)
            or not np.all(np.isfinite(v))
            or np.any(v[r * p :] < 0)
        ):
            self.refused += 1
            return False
        self._seen[gain_id] = True
        dither = v[r * p :].copy()
        self._pending.append((apply_from, gain_id, v[: r * p].reshape(r, p).copy(), dither if np.any(dither > 0) else None))
        self._pending.sort(key=lambda g: (g[0], g[1]))
        return True

    def in_force(self, step: int) -> Optional[int]:
        """The id of the gain in force at ``step`` (``None`` before the first)."""
        while self._pending and self._pending[0][0] <= step:
            self._current = self._pending.pop(0)
        return None if self._current is None else self._current[1]

    def input(self, step: int, x: np.ndarray, input_limits: Optional[np.ndarray], u: np.ndarray) -> Optional[int]:
        """The fallback input of ``step`` at ``x`` into ``u`` (``L x`` plus
        the dither, clipped to ``input_limits``, 0 entries: none); zero
        before the first gain. Returns the gain's id (``None``: zero)."""
        gid = self.in_force(step)
        if gid is None or self._current is None:
            u[:] = 0.0
            return None
        _, _, l, dither = self._current
        u[:] = l @ x
        if dither is not None:
            u += [d * dither_normal(gid, step, i) for i, d in enumerate(dither)]
        if input_limits is not None:
            lim = np.where(input_limits > 0, input_limits, np.inf)
            np.clip(u, -lim, lim, out=u)
        return gid
