"""Run a plant of your own against ``stabilizer run --plant external``.

:func:`run_plant` takes a function ``step(u) -> x``; :func:`run` takes an
object with ``p``, ``r``, ``reset()`` and ``step(u)`` (for plants with
state). Both do everything docs/PROTOCOL.md asks of a plant:

- open the loop's services with the protocol's settings and wait for a
  controller and an estimator (``connect_timeout``);
- tick at ``rate_hz`` on an absolute grid (sleep, then spin to the tick),
  publish ``x(t)`` with a new random session per run, notify ``state.event``;
- collect ``u(t)`` until the deadline ``tick + period - min(period/10,
  20 us)`` (poll, then short sleeps: iceoryx2's own timed wait oversleeps
  by milliseconds), apply the miss policy (``hold`` or ``zero``) after a
  miss and flag it on the next state;
- account every step's latency (on time, late, censored) and publish it on
  the telemetry service (protocol 2);
- end after an input flagged FINAL: apply it, publish the telemetry of
  every step, then one state flagged STOP, stay until the controller has
  gone (at most ``linger_s``), and return a :class:`RunSummary`;
- on SIGINT/SIGTERM go silent (no STOP): the service keeps what it learned
  and continues when the plant is started again, as a new session.
"""

from __future__ import annotations

import ctypes
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np
import numpy.typing as npt

import iceoryx2 as iox2

from . import ipc
from . import protocol as wire
from .fallback import FallbackGains
from .latency import Resolved, StepLatencies

ArrayLike = npt.ArrayLike

#: Inputs seen this long after the deadline are misses (margin to the tick).
_DEADLINE_MARGIN_NS = 20_000
#: Spin this long for u(t) before sleeping between polls.
_SPIN_NS = 100_000
#: Sleep between polls of the input (then spin the last _SPIN_NS).
_POLL_NS = 200_000


class PlantError(RuntimeError):
    """The plant cannot run: the message says what was wrong and what to do."""


class Terminated(Exception):
    """Raise it from ``step(u)`` to end the run as the plant's own
    termination (it fell, it left its limits): the run publishes ``state``
    (or the last state) flagged STOP and TERMINATED with ``code`` (0: the
    plant's own reason; ``j + 1``: state coordinate ``j`` crossed its
    limit), and the service reports ``plant_terminated``, never
    stabilized. ``reason`` goes to the log and the :class:`RunSummary`.
    """

    def __init__(self, reason: str, state: Optional[ArrayLike] = None, code: int = 0) -> None:
        super().__init__(reason)
        self.reason = reason
        self.state = state
        self.code = int(code)


class Plant:
    """A plant with state. Subclass it, or pass any object with these members.

    ``p`` and ``r`` are the state and input dimensions (1..16). ``reset()``
    returns ``x(0)``; ``step(u)`` applies ``u`` (length r) for one step and
    returns the next state (length p). Noise is the plant's own business.
    """

    p: int
    r: int

    def reset(self) -> ArrayLike:
        """The initial state x(0)."""
        return np.zeros(self.p)

    def step(self, u: np.ndarray) -> ArrayLike:  # pragma: no cover - abstract
        """Applies u for one step; returns x(t+1)."""
        raise NotImplementedError


class LinearPlant(Plant):
    """``x(t+1) = A x(t) + B u(t) + w``, ``w ~ N(0, noise_std^2 I)``."""

    def __init__(
        self,
        a: ArrayLike,
        b: ArrayLike,
        noise_std: float = 0.01,
        x0: Optional[ArrayLike] = None,
        seed: Optional[int] = None,
    ) -> None:
        self.a = np.asarray(a, dtype=float)
        self.b = np.asarray(b, dtype=float)
        if self.a.ndim != 2 or self.a.shape[0] != self.a.shape[1] or self.b.ndim != 2 or self.b.shape[0] != self.a.shape[0]:
            raise PlantError(
                f"A must be p x p and B p x r; got A {self.a.shape}, B {self.b.shape}: check the model's matrices"
            )
        self.p, self.r = self.b.shape
        self.noise_std = float(noise_std)
        self.x0 = np.zeros(self.p) if x0 is None else np.asarray(x0, dtype=float)
        self.rng = np.random.default_rng(seed)
        self.x = self.x0.copy()

    def reset(self) -> np.ndarray:
        self.x = self.x0.copy()
        return self.x

    def step(self, u: np.ndarray) -> np.ndarray:
        self.x = self.a @ self.x + self.b @ u + self.noise_std * self.rng.standard_normal(self.p)
        return self.x


class _FunctionPlant(Plant):
    def __init__(self, step: Callable[[np.ndarray], ArrayLike], p: int, r: int, x0: Optional[ArrayLike]) -> None:
        self.p, self.r = p, r
        self._step = step
        self._x0 = np.zeros(p) if x0 is None else x0

    def reset(self) -> ArrayLike:
        return self._x0

    def step(self, u: np.ndarray) -> ArrayLike:
        return self._step(u)


@dataclass
class RunSummary:
    """What happened in one run of the plant.

    ``outcome``: ``finished`` (FINAL input), ``max_steps``, ``diverged``
    (the plant returned a non-finite state), ``terminated`` (the plant
    raised :class:`Terminated`; ``termination_reason`` says why),
    ``interrupted`` (SIGINT or SIGTERM: went silent) or ``controller_gone``.
    """

    outcome: str
    steps: int
    session: int
    deadline_misses: int = 0
    on_time: int = 0
    late: int = 0
    censored: int = 0
    skipped_ticks: int = 0
    #: Missed steps whose input the plant computed itself under the gain
    #: in force (``miss_policy="gain"``), and gain messages it refused.
    fallback_steps: int = 0
    fallback_refused_gains: int = 0
    rejected_inputs: int = 0
    stale_inputs: int = 0
    steps_with_learned_gain: int = 0
    peak_norm: float = 0.0
    final_norm: float = 0.0
    settled_rms_norm: Optional[float] = None
    final_state: List[float] = field(default_factory=list)
    termination_reason: Optional[str] = None

    @property
    def finished(self) -> bool:
        return self.outcome == "finished"

    def to_dict(self) -> Dict[str, Any]:
        d = asdict(self)
        d["finished"] = self.finished
        return d


def _log(msg: str) -> None:
    print(f"[stabilizer_plant] {msg}", file=sys.stderr, flush=True)


def _state_vector(x: ArrayLike, p: int, step: int) -> np.ndarray:
    v = np.asarray(x, dtype=float).reshape(-1)
    if v.shape != (p,):
        raise PlantError(
            f"the plant's step returned a state of shape {np.shape(x)} at step {step}; it must have p = {p} values"
        )
    return v


_OPEN_RETRIES = 20


def _retry_interrupted(node: Any, open_: Any) -> Any:
    """Runs ``open_()`` again while it fails only because a signal cut one of
    its waits short (SIGCONT after a SIGSTOP during startup: Ctrl-Z and
    ``fg``, a debugger); a SIGINT or SIGTERM ends the retries with the error.
    The same rule as the Rust transport's."""
    attempt = 0
    while True:
        try:
            return open_()
        except Exception as e:  # iceoryx2 raises its own exception types
            if "Interrupt" not in repr(e) or attempt == _OPEN_RETRIES or _termination_requested(node):
                raise
            attempt += 1


def _shm_free_mib() -> float:
    try:
        st = os.statvfs(ipc.SHM_DIR)
        return st.f_bavail * st.f_frsize / (1 << 20)
    except OSError:
        return float("nan")


def _termination_requested(node: Any) -> bool:
    """``True`` once SIGINT/SIGTERM asked to stop (reported once: iceoryx2
    consumes the signal it reports)."""
    try:
        node.wait(iox2.Duration.from_secs(0))
        return False
    except iox2.NodeWaitFailure:
        return True


def _open_pubsub(node: Any, name: str, payload: Any, settings: wire.ServiceSettings, header: Optional[type] = None) -> Any:
    def builder() -> Any:
        b = node.service_builder(iox2.ServiceName.new(name)).publish_subscribe(payload)
        return b.user_header(header) if header is not None else b

    try:
        return _retry_interrupted(
            node,
            lambda: builder()
            .max_publishers(settings.max_publishers)
            .max_subscribers(settings.max_subscribers)
            .max_nodes(settings.max_nodes)
            .subscriber_max_buffer_size(settings.subscriber_max_buffer_size)
            .history_size(settings.history_size)
            .open_or_create(),
        )
    except Exception as e:  # iceoryx2 raises its own exception types
        raise PlantError(
            f"cannot open service `{name}`: {e!r}; a process of another stabilizer version may hold it with other settings: stop it, or use another loop name"
        ) from e


def _limits(
    state: Optional[Sequence[float]], inputs: Optional[Sequence[float]], p: int, r: int, version: int
) -> Optional[np.ndarray]:
    """The p + r limit values to announce (0: none), or ``None`` for none at all."""
    if state is None and inputs is None:
        return None
    out = np.zeros(p + r)
    for name, given, n, at in (("state_limits", state, p, 0), ("input_limits", inputs, r, p)):
        if given is None:
            continue
        v = np.asarray(given, dtype=float).reshape(-1)
        if v.shape != (n,):
            raise PlantError(f"{name} has {v.size} values for a plant of {n}: give one per coordinate (0: none)")
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise PlantError(f"{name} {list(v)}: each must be a finite number >= 0 (0: none)")
        out[at : at + n] = v
    if not np.any(out > 0):
        return None
    if version < wire.SIZED_VERSION:
        raise PlantError(
            f"protocol_version {version} cannot announce limits (version {wire.SIZED_VERSION} can): use the default, or give the service [limits]"
        )
    return out


@dataclass
class _Input:
    """A received input, copied out of shared memory: its header fields and ``u``."""

    header: Any
    gain_id: int
    u: List[float]

    @staticmethod
    def of(sample: Any, sized: bool) -> "_Input":
        if sized:
            head = wire.InputHeader.from_buffer_copy(sample.user_header().contents)
            # The sample header's element count: iceoryx2 0.10's Python
            # Slice of a received sample reports bytes, not elements.
            n = min(int(sample.header.number_of_elements), wire.MAX_INPUTS)
            u = list((ctypes.c_double * n).from_address(sample.payload_ptr)) if n else []
            return _Input(head.header, int(head.gain_id), u)
        m = wire.LegacyInputMsg.from_buffer_copy(sample.payload().contents)
        r = min(int(m.header.r), wire.LEGACY_MAX_INPUTS)
        return _Input(m.header, int(m.gain_id), list(m.u[:r]))


class _Loop:
    """The ports of one loop (kept together so they are released together)."""

    def __init__(self, loop: str, protocol_version: int, p: int, domain: Optional[str] = None, limit_values: int = 0, gains: bool = False) -> None:
        names = wire.ServiceNames.of(loop)
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        # The loop's iceoryx2 place: this user's root path and prefix, as the
        # Rust processes use them (stabilizer_plant.ipc).
        try:
            root = ipc.root_path()
            cfg = ipc.config(domain, root)
            ipc.guard_management_segments(domain)
        except ipc.IpcError as e:
            raise PlantError(str(e)) from e
        try:
            self.node = iox2.NodeBuilder.new().name(iox2.NodeName.new(f"stabilizer-{loop}-pyplant")).config(cfg).create(iox2.ServiceType.Ipc)
        except Exception as e:
            free = _shm_free_mib()
            raise PlantError(
                f"cannot create the iceoryx2 node for loop `{loop}` (iceoryx2 directory {root}, prefix `{ipc.prefix(domain)}`): {e!r}; "
                f"{ipc.SHM_DIR} has {free:.1f} MiB free; run with IOX2_LOG_LEVEL=Debug for iceoryx2's own account"
            ) from e
        ipc.guard_management_segments(domain, fix=True)
        try:
            self.node.try_cleanup_dead_nodes()
        except Exception:
            pass  # best effort: only stale resources of crashed processes
        s = wire.SERVICE_SETTINGS
        #: Version 3: a header struct (iceoryx2 user header) and f64 values
        #: sized by the plant; versions 1 and 2: the 16-slot structs.
        self.sized = protocol_version >= wire.SIZED_VERSION
        values = iox2.Slice[ctypes.c_double]
        if self.sized:
            state_name = names.state
            self.state_svc = _open_pubsub(self.node, names.state, values, s["state"], wire.StateHeader)
            self.input_svc = _open_pubsub(self.node, names.input, values, s["input"], wire.InputHeader)
        else:
            state_name = names.legacy_state
            self.state_svc = _open_pubsub(self.node, names.legacy_state, wire.LegacyStateMsg, s["state"])
            self.input_svc = _open_pubsub(self.node, names.legacy_input, wire.LegacyInputMsg, s["input"])
        self.telemetry_svc = _open_pubsub(self.node, names.telemetry, wire.TelemetryMsg, s["telemetry"])
        self.limits_pub = None
        if limit_values:
            self.limits_svc = _open_pubsub(self.node, names.limits, values, s["limits"], wire.LimitsHeader)
            self.limits_pub = self.limits_svc.publisher_builder().initial_max_slice_len(limit_values).create()
        try:
            builder = self.state_svc.publisher_builder()
            if self.sized:
                builder = builder.initial_max_slice_len(p)
            self.state_pub = builder.create()
        except Exception as e:
            raise PlantError(
                f"another plant is already running on loop `{loop}` (service `{state_name}` allows one publisher): stop it first or use another loop name ({e!r})"
            ) from e
        self.input_sub = self.input_svc.subscriber_builder().create()
        #: Miss policy ``gain``: the estimator's gains (the controller's schedule).
        self.gain_sub = None
        if gains:
            self.gain_svc = _open_pubsub(self.node, names.gain, values, s["gain"], wire.GainHeader)
            self.gain_sub = self.gain_svc.subscriber_builder().create()
        self.telemetry_pub = self.telemetry_svc.publisher_builder().create() if protocol_version >= 2 else None
        state_evt = _retry_interrupted(self.node, lambda: self.node.service_builder(iox2.ServiceName.new(names.state_event)).event().open_or_create())
        input_evt = _retry_interrupted(self.node, lambda: self.node.service_builder(iox2.ServiceName.new(names.input_event)).event().open_or_create())
        self.notifier = state_evt.notifier_builder().create()
        self.listener = input_evt.listener_builder().create()
        self._keep = (state_evt, input_evt)

    def stop_requested(self) -> bool:
        return _termination_requested(self.node)

    def sleep_ns(self, ns: int) -> bool:
        """Sleeps ``ns``; ``False`` once SIGINT/SIGTERM asked to stop.

        Any signal cuts the sleep short with ``Interrupt``, SIGCONT after a
        SIGSTOP (Ctrl-Z and ``fg``, a debugger) too: then only a termination
        request, checked again at once, means stop. ``TerminationRequest``
        means stop as it is (iceoryx2 consumed the signal to report it)."""
        try:
            self.node.wait(iox2.Duration.from_micros(max(0, ns // 1000)))
            return True
        except iox2.NodeWaitFailure as e:
            if e.args[:1] != ("Interrupt",):
                return False
            return not self.stop_requested()

    def input_publishers(self) -> int:
        return int(self.input_svc.dynamic_config.number_of_publishers)

    def state_subscribers(self) -> int:
        return int(self.state_svc.dynamic_config.number_of_subscribers)


def run(
    plant: Any,
    rate_hz: float = 400.0,
    loop: str = "default",
    *,
    miss_policy: str = "gain",
    connect_timeout: float = 30.0,
    max_steps: Optional[int] = None,
    protocol_version: int = wire.PROTOCOL_VERSION,
    controller_timeout: float = 2.0,
    linger_s: float = 1.0,
    verbose: bool = True,
    domain: Optional[str] = None,
    state_limits: Optional[Sequence[float]] = None,
    input_limits: Optional[Sequence[float]] = None,
) -> RunSummary:
    """Runs ``plant`` (``p``, ``r``, ``reset()``, ``step(u)``: see :class:`Plant`)
    on loop ``loop`` at ``rate_hz`` until the service ends the run.

    ``state_limits`` (p values) and ``input_limits`` (r values), in the
    plant's units, 0 for none: announced to the service before the first
    state (protocol 3), so that exploration stays inside the state limits
    and the controller saturates at the input limits. The service's own
    ``[limits]`` win over them.

    ``domain``: the iceoryx2 domain of the service's ``--domain`` (``None``:
    the default one); the loop's iceoryx2 files are this user's own
    (:mod:`stabilizer_plant.ipc`).
    ``miss_policy``: the input applied after a deadline miss, ``hold`` (the
    last input), ``zero``, or ``gain``: the controller's rule computed here,
    ``u = L x + dither`` with the gain in force for the step (the plant
    keeps the estimator's gain schedule; :mod:`stabilizer_plant.fallback`),
    so a missed step is not open loop and its pair is still fitted. ``max_steps``: stop (with a STOP state) after
    this many steps regardless. ``protocol_version`` 1 sends no telemetry
    (only for testing old plants). Raises :class:`PlantError` when the
    plant cannot start or returns a state of the wrong shape.
    """
    p, r = int(plant.p), int(plant.r)
    if miss_policy not in ("hold", "zero", "gain"):
        raise PlantError(f"miss_policy {miss_policy!r} is unknown: use 'gain', 'hold' or 'zero'")
    if not (wire.MIN_PROTOCOL_VERSION <= protocol_version <= wire.PROTOCOL_VERSION):
        raise PlantError(f"protocol_version {protocol_version} is not spoken: use {wire.MIN_PROTOCOL_VERSION} to {wire.PROTOCOL_VERSION}")
    max_p, max_r = wire.max_dims(protocol_version)
    if not (1 <= p <= max_p and 1 <= r <= max_r):
        more = f" (protocol {wire.SIZED_VERSION} carries up to {wire.MAX_STATES} and {wire.MAX_INPUTS})" if protocol_version < wire.SIZED_VERSION else ""
        raise PlantError(
            f"dimensions p = {p}, r = {r} are out of range: protocol {protocol_version} carries 1..{max_p} states and 1..{max_r} inputs{more}"
        )
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise PlantError(f"rate_hz {rate_hz} must be a positive number of ticks per second")
    limits = _limits(state_limits, input_limits, p, r, protocol_version)
    log = _log if verbose else (lambda _m: None)
    ports = _Loop(loop, protocol_version, p, domain, limit_values=0 if limits is None else p + r, gains=miss_policy == "gain")

    log(f"loop `{loop}` (p = {p}, r = {r}): waiting for a controller and an estimator (start `stabilizer run --plant external --loop {loop}`)")
    give_up = time.monotonic() + connect_timeout
    while ports.input_publishers() < 1 or ports.state_subscribers() < 2:
        if time.monotonic() > give_up:
            raise PlantError(
                f"no controller and estimator on loop `{loop}` within {connect_timeout:g} s "
                f"(input publishers: {ports.input_publishers()}, state subscribers: {ports.state_subscribers()} of 2); "
                f"start `stabilizer run --plant external --loop {loop}` first, or raise connect_timeout"
            )
        if not ports.sleep_ns(5_000_000):
            return RunSummary("interrupted", 0, 0)

    # A new id for every start: a restarted plant is a new session whose
    # steps start over (the estimator reschedules, never fits across).
    session = int.from_bytes(os.urandom(8), "little") | 1
    period = int(round(1e9 / rate_hz))
    deadline_offset = period - min(period // 10, _DEADLINE_MARGIN_NS)
    x = _state_vector(plant.reset(), p, 0)
    u = np.zeros(r)
    applied_gain_id = 0
    missed_prev = False
    fell_back = False
    fallback = FallbackGains(p, r, session) if miss_policy == "gain" else None
    input_limits = None if limits is None else np.asarray(limits[p:], dtype=float)

    def take_gains() -> None:
        """Every gain published since the last call into the fallback's schedule."""
        if fallback is None or ports.gain_sub is None:
            return
        sample = ports.gain_sub.receive()
        while sample is not None:
            head = wire.GainHeader.from_buffer_copy(sample.user_header().contents)
            n = min(int(sample.header.number_of_elements), wire.MAX_STATES * wire.MAX_INPUTS + wire.MAX_INPUTS)
            values = list((ctypes.c_double * n).from_address(sample.payload_ptr)) if n else []
            sample = ports.gain_sub.receive()
            fallback.on_gain(
                int(head.gain_id), int(head.session), int(head.header.step), int(head.header.p), int(head.header.r), values,
                kind=int(head.kind), version=int(head.header.version),
            )
        summary.fallback_refused_gains = fallback.refused

    def miss_input(at: int) -> Optional[int]:
        """Miss policy ``gain``: the input of step ``at`` computed here (into ``u``)."""
        if fallback is None:
            return None
        gid = fallback.input(at, x, input_limits, u)
        if gid is not None:
            summary.fallback_steps += 1
        return gid
    steps = StepLatencies()
    resolved: List[Resolved] = []
    summary = RunSummary("finished", 0, session)
    norms_learned: List[float] = []
    controller_gone_since: Optional[float] = None
    if limits is not None and ports.limits_pub is not None:
        head = wire.LimitsHeader()
        head.header = wire.Header(protocol_version, p, r, 0, 0, time.monotonic_ns())
        head.session = session
        sample = ports.limits_pub.loan_slice_uninit(p + r)
        ctypes.memmove(sample.user_header_ptr, ctypes.byref(head), ctypes.sizeof(head))
        ctypes.memmove(sample.payload_ptr, limits.ctypes.data, 8 * (p + r))
        sample.assume_init().send()
        log(f"announced limits: state {list(limits[:p])}, input {list(limits[p:])} (0: none)")
    state: Any = wire.StateHeader() if ports.sized else wire.LegacyStateMsg()
    state.period_ns = period
    state.session = session
    state.header.version = protocol_version
    state.header.p, state.header.r = p, r
    xbuf = np.zeros(p)

    def publish_state(step: int, flags: int, xs: np.ndarray) -> int:
        state.header.flags = flags
        state.header.step = step
        state.applied_gain_id = applied_gain_id
        if ports.sized:
            xbuf[:] = xs
            sample = ports.state_pub.loan_slice_uninit(p)
            ts = time.monotonic_ns()
            state.header.timestamp_ns = ts
            ctypes.memmove(sample.user_header_ptr, ctypes.byref(state), ctypes.sizeof(state))
            ctypes.memmove(sample.payload_ptr, xbuf.ctypes.data, 8 * p)
            sample.assume_init().send()
        else:
            for i in range(p):
                state.x[i] = xs[i]
            ts = time.monotonic_ns()
            state.header.timestamp_ns = ts
            ports.state_pub.loan_uninit().write_payload(state).send()
        ports.notifier.notify()
        return ts

    def publish_telemetry() -> None:
        if ports.telemetry_pub is None:
            resolved.clear()
            return
        first = steps.total - len(resolved) + 1
        for i, res in enumerate(resolved):
            t = wire.TelemetryMsg()
            t.header = wire.Header(protocol_version, p, r, 0, res.step, time.monotonic_ns())
            t.session = session
            t.latency_ns = res.latency_ns
            t.status = res.status
            t.resolved_steps = first + i
            t.skipped_ticks = summary.skipped_ticks
            ports.telemetry_pub.loan_uninit().write_payload(t).send()
        resolved.clear()

    def ended(t: Terminated, last: np.ndarray, at: int) -> "tuple[np.ndarray, int]":
        summary.outcome = "terminated"
        summary.termination_reason = t.reason
        log(f"the plant terminated the run at step {at}: {t.reason}")
        xs = last if t.state is None else np.asarray(t.state, dtype=float).reshape(-1)
        if xs.shape != (p,) or not np.all(np.isfinite(xs)):
            xs = np.where(np.isfinite(last), last, 0.0) if last.shape == (p,) else np.zeros(p)
        return xs, wire.terminated_flags(t.code)

    log(f"ticking at {rate_hz:g} Hz, session {session:x}")
    t0 = time.monotonic_ns() + 2 * max(period, 1_000_000)
    step = 0
    stop_with_state = True
    stop_flags = wire.STATE_FLAG_STOP
    while True:
        tick = t0 + step * period
        now = time.monotonic_ns()
        passed = (now - tick) // period if now > tick else 0
        if passed > 0:
            # Descheduled past whole ticks (a GC pause, a loaded machine):
            # step through them with the miss policy's input, unpublished,
            # and keep the grid (overrun policy `skip`, counted).
            if miss_policy == "zero":
                u[:] = 0.0
            take_gains()
            try:
                for _ in range(passed):
                    miss_input(step)
                    x = _state_vector(plant.step(u.copy()), p, step)
                    step += 1
            except Terminated as t:
                x, stop_flags = ended(t, x, step)
                break
            summary.skipped_ticks += passed
            applied_gain_id = 0
            missed_prev = True
            fell_back = False  # the next state follows a gap
            tick = t0 + step * period
        left = tick - time.monotonic_ns()
        if left > 600_000 and not ports.sleep_ns(left - 400_000):
            summary.outcome = "interrupted"
            stop_with_state = False
            break
        while time.monotonic_ns() < tick:
            pass
        flags = 0
        if missed_prev:
            flags = wire.STATE_FLAG_MISSED_INPUT | (wire.STATE_FLAG_FALLBACK_INPUT if fell_back else 0)
        pub_ts = publish_state(step, flags, x)
        deadline = tick + deadline_offset
        got: Optional[_Input] = None
        late_arrival: Optional[int] = None
        final = False
        spin_until = pub_ts + _SPIN_NS
        while True:
            sample = ports.input_sub.receive()
            while sample is not None:
                recv = time.monotonic_ns()
                m = _Input.of(sample, ports.sized)
                sample = ports.input_sub.receive()
                h = m.header
                if not (wire.MIN_PROTOCOL_VERSION <= h.version <= wire.PROTOCOL_VERSION) or h.p != p or h.r != r or len(m.u) != r or not all(
                    math.isfinite(v) for v in m.u
                ):
                    summary.rejected_inputs += 1
                    continue
                if h.step <= step and h.flags & wire.INPUT_FLAG_FINAL:
                    final = True  # the run is over, however late the news
                if h.step == step and recv <= deadline:
                    got = m
                    steps.on_time(step, recv - pub_ts, resolved)
                elif h.step == step:
                    late_arrival = recv  # seen after the deadline: a miss, true latency
                elif h.step < step:
                    if not steps.late_input(h.step, recv, resolved):
                        summary.stale_inputs += 1
                else:
                    summary.rejected_inputs += 1
            now = time.monotonic_ns()
            if got is not None or late_arrival is not None or now >= deadline:
                break
            if now >= spin_until and deadline - now > _SPIN_NS:
                # iceoryx2's timed_wait oversleeps by milliseconds: sleep
                # briefly, drain the event, poll again.
                time.sleep(min(_POLL_NS, deadline - now - _SPIN_NS) / 1e9)
                ports.listener.try_wait()
        if got is None and ports.input_publishers() == 0:
            if controller_gone_since is None:
                controller_gone_since = time.monotonic()
            elif time.monotonic() - controller_gone_since > controller_timeout:
                log(f"the controller is gone (no input publisher for {controller_timeout:g} s): stopping")
                summary.outcome = "controller_gone"
                stop_with_state = False
                break
        else:
            controller_gone_since = None
        if got is not None:
            u = np.array(got.u, dtype=float)
            applied_gain_id = got.gain_id
            missed_prev = False
            fell_back = False
            final = final or bool(got.header.flags & wire.INPUT_FLAG_FINAL)
            if got.header.flags & wire.INPUT_FLAG_LEARNED:
                norms_learned.append(float(np.linalg.norm(x)))
        else:
            summary.deadline_misses += 1
            steps.missed(step, pub_ts, deadline, resolved)
            if late_arrival is not None:
                steps.late_input(step, late_arrival, resolved)
            if miss_policy == "zero":
                u[:] = 0.0
            take_gains()  # the gain due now came while this step waited
            applied_gain_id = miss_input(step) or 0
            fell_back = applied_gain_id != 0
            missed_prev = True
        publish_telemetry()
        try:
            x = _state_vector(plant.step(u.copy()), p, step)
        except Terminated as t:
            x, stop_flags = ended(t, x, step)
            step += 1
            break
        step += 1
        take_gains()
        n = float(np.linalg.norm(x))
        if math.isfinite(n):
            summary.peak_norm = max(summary.peak_norm, n)
        if not math.isfinite(n):
            summary.outcome = "diverged"
            log(f"the plant returned a non-finite state at step {step}: stopping")
            x = np.zeros(p)
            break
        if final:
            summary.outcome = "finished"
            break
        if max_steps is not None and step >= max_steps:
            summary.outcome = "max_steps"
            break
        if ports.stop_requested():
            summary.outcome = "interrupted"
            stop_with_state = False
            break

    # Steps still waiting for a late input will not get one now; their
    # telemetry goes before the final state, so the service has every step.
    steps.finish(resolved)
    publish_telemetry()
    if stop_with_state:
        publish_state(step, stop_flags, x)
        # Stay until the controller has read it and left (at most linger_s):
        # ending at once could take the last samples with it.
        until = time.monotonic() + linger_s
        while ports.input_publishers() > 0 and time.monotonic() < until and ports.sleep_ns(10_000_000):
            pass
    else:
        log("interrupted: going silent (start the plant again to continue the run)")
    summary.steps = step
    summary.deadline_misses = summary.deadline_misses
    summary.on_time, summary.late, summary.censored = steps.on_time_steps, steps.late_steps, steps.censored_steps
    summary.steps_with_learned_gain = len(norms_learned)
    summary.final_state = [float(v) for v in x]
    summary.final_norm = float(np.linalg.norm(x))
    tail = norms_learned[len(norms_learned) * 3 // 4 :]
    summary.settled_rms_norm = math.sqrt(sum(v * v for v in tail) / len(tail)) if tail else None
    log(f"{summary.outcome} after {step} steps: {summary.deadline_misses} deadline misses, |x| = {summary.final_norm:.3e}")
    return summary


def run_plant(
    step: Callable[[np.ndarray], ArrayLike],
    p: int,
    r: int,
    rate_hz: float = 400.0,
    loop: str = "default",
    *,
    x0: Optional[Sequence[float]] = None,
    **options: Any,
) -> RunSummary:
    """Runs the plant ``step(u) -> x`` (u: r inputs, x: the p states after
    applying u) from ``x0`` (default zeros); ``options`` as for :func:`run`."""
    return run(_FunctionPlant(step, p, r, x0), rate_hz, loop, **options)
