"""The wire protocol of stabilizer (docs/PROTOCOL.md), defined once for
Python: the payloads as ``ctypes`` structures with the iceoryx2 type names
of the Rust side (``src/protocol.rs``), the flags, and the service names and
settings of one loop.

A test of the repository (python/tests/test_protocol.py and
tests/protocol_doc.rs) checks that the offsets, sizes and type names here,
in Rust and in docs/PROTOCOL.md agree.
"""

from __future__ import annotations

import ctypes
import re
from dataclasses import dataclass
from typing import Dict

#: The version this package speaks. Version 3 sizes the payloads by the
#: plant (a header struct as the iceoryx2 user header, then f64 values);
#: version 2 added the telemetry service.
PROTOCOL_VERSION = 3
#: The oldest version the service still accepts (no telemetry).
MIN_PROTOCOL_VERSION = 1
#: The first version with payloads sized by the plant.
SIZED_VERSION = 3

#: Largest dimensions of a version 3 plant.
MAX_STATES = 4096
MAX_INPUTS = 512
#: Largest dimensions of a version 1 or 2 plant (its fixed 16 slots).
LEGACY_MAX_STATES = 16
LEGACY_MAX_INPUTS = 16


def max_dims(version: int) -> "tuple[int, int]":
    """``(p, r)`` limits of a plant speaking ``version``."""
    return (MAX_STATES, MAX_INPUTS) if version >= SIZED_VERSION else (LEGACY_MAX_STATES, LEGACY_MAX_INPUTS)

#: StateMsg flag: the plant's last sample; everyone stops after it.
STATE_FLAG_STOP = 1
#: StateMsg flag: the input of the previous step missed its deadline.
STATE_FLAG_MISSED_INPUT = 2
#: StateMsg flag, with STOP: the plant ended the run itself (it fell, it
#: left its limits); the reason code sits in bits 16..32 of the flags.
STATE_FLAG_TERMINATED = 4
#: StateMsg flag, with MISSED_INPUT: the plant replaced the missed input
#: itself with the gain in force for that step (miss policy ``gain``,
#: ``u = L x + dither``); ``applied_gain_id`` names the gain (0: none yet).
STATE_FLAG_FALLBACK_INPUT = 8
TERMINATION_CODE_SHIFT = 16


def terminated_flags(code: int) -> int:
    """The flags of a STOP state ending the run for reason ``code``: 0 the
    plant's own reason, ``j + 1`` state coordinate ``j`` crossed its limit."""
    if not 0 <= code <= 0xFFFF:
        raise ValueError(f"termination code {code} must be 0..65535")
    return STATE_FLAG_STOP | STATE_FLAG_TERMINATED | (code << TERMINATION_CODE_SHIFT)
#: InputMsg flag: the run is complete (apply it, publish a STOP state, end).
INPUT_FLAG_FINAL = 1
#: InputMsg flag: the controller had no gain yet and sent u = 0.
INPUT_FLAG_NO_GAIN = 2
#: InputMsg flag: the learned gain produced this input.
INPUT_FLAG_LEARNED = 4

GAIN_KIND_EXPLORATION = 0
GAIN_KIND_LEARNED = 1

#: TelemetryMsg status codes.
TELEMETRY_ON_TIME = 0
TELEMETRY_LATE = 1
TELEMETRY_CENSORED = 2


class Header(ctypes.Structure):
    """Common header of every sample (32 bytes)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("p", ctypes.c_uint32),
        ("r", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("step", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerHeader"


class StateHeader(ctypes.Structure):
    """``StabilizerStateHeader`` (version 3): the user header of a state
    sample, whose payload is ``x[0..p]`` as f64 (56 bytes)."""

    _fields_ = [
        ("header", Header),
        ("period_ns", ctypes.c_uint64),
        ("applied_gain_id", ctypes.c_uint64),
        ("session", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerStateHeader"


class InputHeader(ctypes.Structure):
    """``StabilizerInputHeader`` (version 3): the user header of an input
    sample, whose payload is ``u[0..r]`` as f64 (56 bytes)."""

    _fields_ = [
        ("header", Header),
        ("state_timestamp_ns", ctypes.c_uint64),
        ("gain_id", ctypes.c_uint64),
        ("episode", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerInputHeader"


class GainHeader(ctypes.Structure):
    """``StabilizerGainHeader`` (version 3): estimator -> controller; the
    payload is ``L`` (r x p, row-major) then ``dither_std[0..r]`` (64 bytes)."""

    _fields_ = [
        ("header", Header),
        ("gain_id", ctypes.c_uint64),
        ("kind", ctypes.c_uint32),
        ("episode", ctypes.c_uint32),
        ("settle_steps", ctypes.c_uint64),
        ("session", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerGainHeader"


class LimitsHeader(ctypes.Structure):
    """``StabilizerLimitsHeader`` (version 3): the user header of the
    plant's limits, published once before its first state; the payload is
    the state limits (p values) then the input limits (r values), 0 for
    none (40 bytes)."""

    _fields_ = [
        ("header", Header),
        ("session", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerLimitsHeader"


class LegacyStateMsg(ctypes.Structure):
    """``StabilizerState`` (versions 1 and 2): the state in 16 slots (184 bytes)."""

    _fields_ = [
        ("header", Header),
        ("period_ns", ctypes.c_uint64),
        ("applied_gain_id", ctypes.c_uint64),
        ("session", ctypes.c_uint64),
        ("x", ctypes.c_double * LEGACY_MAX_STATES),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerState"


class LegacyInputMsg(ctypes.Structure):
    """``StabilizerInput`` (versions 1 and 2): the input in 16 slots (184 bytes)."""

    _fields_ = [
        ("header", Header),
        ("state_timestamp_ns", ctypes.c_uint64),
        ("gain_id", ctypes.c_uint64),
        ("episode", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("u", ctypes.c_double * LEGACY_MAX_INPUTS),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerInput"


class TelemetryMsg(ctypes.Structure):
    """``StabilizerTelemetry``: plant -> service, version 2 (72 bytes)."""

    _fields_ = [
        ("header", Header),
        ("session", ctypes.c_uint64),
        ("latency_ns", ctypes.c_uint64),
        ("status", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("resolved_steps", ctypes.c_uint64),
        ("skipped_ticks", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerTelemetry"


class StatusMsg(ctypes.Structure):
    """``StabilizerStatus``: estimator -> monitors (104 bytes). The
    learner's phase, fit and, at the end, verdict; NaN where it has none."""

    _fields_ = [
        ("header", Header),
        ("session", ctypes.c_uint64),
        ("gain_id", ctypes.c_uint64),
        ("phase", ctypes.c_uint32),
        ("episode", ctypes.c_uint32),
        ("verdict", ctypes.c_uint32),
        ("ended", ctypes.c_uint32),
        ("rows", ctypes.c_uint64),
        ("confidence_rho", ctypes.c_double),
        ("estimated_rho", ctypes.c_double),
        ("predicted_rms_norm", ctypes.c_double),
        ("peak_norm", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        return "StabilizerStatus"


#: Every payload, by its iceoryx2 type name.
PAYLOADS: Dict[str, type] = {
    cls.type_name(): cls
    for cls in (
        Header, StateHeader, InputHeader, GainHeader, LimitsHeader, LegacyStateMsg, LegacyInputMsg, TelemetryMsg,
        StatusMsg,
    )
}


@dataclass(frozen=True)
class ServiceSettings:
    """The settings every process opens a publish-subscribe service with
    (iceoryx2 refuses to open a service with other settings)."""

    subscriber_max_buffer_size: int
    history_size: int
    max_publishers: int = 1
    max_subscribers: int = 8
    max_nodes: int = 16


#: Per service (the last part of its name): the settings of src/transport.rs.
SERVICE_SETTINGS: Dict[str, ServiceSettings] = {
    "state": ServiceSettings(1024, 0),
    "input": ServiceSettings(64, 0),
    "gain": ServiceSettings(64, 8),
    "telemetry": ServiceSettings(4096, 0),
    "limits": ServiceSettings(4, 1),
    "status": ServiceSettings(16, 1),
}

_LOOP_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class ProtocolError(ValueError):
    """A name or a sample that the protocol does not allow."""


@dataclass(frozen=True)
class ServiceNames:
    """Service names of loop ``loop``, all under ``stabilizer/<loop>/``."""

    #: Version 3 states, inputs and gains (``v3/...``).
    state: str
    input: str
    gain: str
    limits: str
    #: Versions 1 and 2: the 16-slot states and inputs.
    legacy_state: str
    legacy_input: str
    telemetry: str
    #: The estimator's status, for monitors (``v3/status``).
    status: str
    state_event: str
    input_event: str

    @staticmethod
    def of(loop: str) -> "ServiceNames":
        """The names of loop ``loop`` (1 to 64 of ``A-Z a-z 0-9 - _``)."""
        if not _LOOP_NAME.match(loop):
            raise ProtocolError(
                f"loop name {loop!r} is invalid: use 1 to 64 characters from A-Z, a-z, 0-9, '-' and '_'"
            )
        base = f"stabilizer/{loop}"
        return ServiceNames(
            state=f"{base}/v3/state",
            input=f"{base}/v3/input",
            gain=f"{base}/v3/gain",
            limits=f"{base}/v3/limits",
            legacy_state=f"{base}/state",
            legacy_input=f"{base}/input",
            telemetry=f"{base}/telemetry",
            status=f"{base}/v3/status",
            state_event=f"{base}/state.event",
            input_event=f"{base}/input.event",
        )


for _cls, _size in (
    (Header, 32),
    (StateHeader, 56),
    (InputHeader, 56),
    (GainHeader, 64),
    (LimitsHeader, 40),
    (LegacyStateMsg, 184),
    (LegacyInputMsg, 184),
    (TelemetryMsg, 72),
    (StatusMsg, 104),
):
    assert ctypes.sizeof(_cls) == _size and ctypes.alignment(_cls) == 8, _cls
