"""Baseline for bench/codec.py: the message codec protocol/messages.py had before msgspec.

A frozen copy of that module (schema tables of our own, validated by msgpack-python plus Python
checks), kept only so the benchmark can time the old and the new codec side by side in one run.
Nothing in the product imports it. Below is the module as it was, docstring included.
"""
from __future__ import annotations

_ORIGINAL_DOCSTRING = """Message types of odvs and their msgpack codec (the policy record lives in ``policy_record``).

Every message is a frozen dataclass. On the wire it is one msgpack map holding the dataclass
fields plus two envelope keys: ``"type"`` (the message type name, e.g. ``"detection"``) and
``"ver"`` (its schema version, an int). Decoding is strict and meant for untrusted peers:

* the payload size is bounded before unpacking (``MAX_BYTES`` per type);
* the envelope is checked first: a known type name, the expected type for this key, a version this
  code implements (``UnknownVersionError`` otherwise, so a newer peer is reported as such);
* then exactly the declared keys (no missing, no extra, no key twice in one map), exact types (an
  int is not a bool, a float field accepts ints), finite floats inside their ranges, bounded
  strings and lists.

Any failure raises a ``MessageError`` subclass with a message naming the field; no other exception
escapes ``decode`` for any byte string. ``try_decode`` returns ``(message, None)`` or
``(None, error)`` for use inside Zenoh callbacks, where raising would lose the sample silently.

Units: metres, seconds, radians, pixels. Image coordinates: u to the right, v down, origin at the
top-left pixel corner; headings are image angles atan2(dv, du) in [-pi, pi].
"""

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, ClassVar, Final, TypeVar

import msgpack

from protocol.keys import _ID_RE

__all__ = [
    "MessageError", "MalformedMessageError", "UnknownVersionError", "WrongTypeError",
    "Frame", "Detection", "Gate", "GateReport", "LeaseRequest", "LeaseReply", "LeaseState",
    "Command", "Forwarded", "EStop", "WheelCommand", "CameraTruth", "Truth", "SimControl",
    "Goal", "GoalStatus", "AgentStatus", "MESSAGE_TYPES", "encode", "decode", "try_decode",
]


class MessageError(ValueError):
    """Base of every refusal of a message."""


class MalformedMessageError(MessageError):
    """Not msgpack, not a map, a missing/extra key, a wrong type or an out-of-range value."""


class UnknownVersionError(MessageError):
    """A known message type with a schema version this code does not implement."""


class WrongTypeError(MessageError):
    """A valid envelope of another message type than the one expected on this key."""


def _show(value: object, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --- field specifications -------------------------------------------------------------------------
@dataclass(frozen=True)
class F:
    """How one field is checked: kind in int, float, bool, str, id, bytes, list, enum."""

    kind: str
    lo: float = -math.inf
    hi: float = math.inf
    max_len: int = 256
    optional: bool = False  # None allowed
    choices: tuple[str, ...] = ()
    item: type | None = None  # list of this message-like dataclass


def _check(cls_name: str, name: str, spec: F, value: Any) -> Any:
    where = f"{cls_name}.{name}"
    if value is None:
        if spec.optional:
            return None
        raise MalformedMessageError(f"{where}: required, got nil")
    k = spec.kind
    if k == "int":
        if not isinstance(value, numbers.Integral) or isinstance(value, bool):
            raise MalformedMessageError(f"{where}: expected int, got {type(value).__name__} {_show(value)}")
        value = int(value)
        if not spec.lo <= value <= spec.hi:
            raise MalformedMessageError(f"{where}: {value} outside [{spec.lo:g}, {spec.hi:g}]")
        return value
    if k == "float":
        if not isinstance(value, numbers.Real) or isinstance(value, bool):
            raise MalformedMessageError(f"{where}: expected float, got {type(value).__name__} {_show(value)}")
        try:
            value = float(value)
        except OverflowError:  # a Python int beyond float range (msgpack ints always fit)
            raise MalformedMessageError(f"{where}: {_show(value)} is too large for a float64") from None
        if not math.isfinite(value):
            raise MalformedMessageError(f"{where}: not finite ({value!r})")
        if not spec.lo <= value <= spec.hi:
            raise MalformedMessageError(f"{where}: {value:g} outside [{spec.lo:g}, {spec.hi:g}]")
        return value
    if k == "bool":
        if not isinstance(value, bool):
            raise MalformedMessageError(f"{where}: expected bool, got {type(value).__name__} {_show(value)}")
        return value
    if k in ("str", "id", "enum"):
        if not isinstance(value, str):
            raise MalformedMessageError(f"{where}: expected str, got {type(value).__name__} {_show(value)}")
        if len(value) > spec.max_len:
            raise MalformedMessageError(f"{where}: {len(value)} characters, limit {spec.max_len}")
        try:
            value.encode("utf-8")  # lone surrogates: constructible in Python, not packable
        except UnicodeEncodeError as exc:
            raise MalformedMessageError(f"{where}: not valid Unicode ({exc.reason})") from None
        if k == "id" and not _ID_RE.match(value):
            raise MalformedMessageError(f"{where}: {_show(value)} is not an id (1-64 of A-Z a-z 0-9 _ -)")
        if k == "enum" and value not in spec.choices:
            raise MalformedMessageError(f"{where}: {_show(value)} not one of {', '.join(spec.choices)}")
        return value
    if k == "bytes":
        if not isinstance(value, (bytes, bytearray, memoryview)):
            raise MalformedMessageError(f"{where}: expected bin, got {type(value).__name__}")
        if len(value) > spec.max_len:
            raise MalformedMessageError(f"{where}: {len(value)} bytes, limit {spec.max_len}")
        return bytes(value)
    if k == "list":
        if not isinstance(value, (list, tuple)):
            raise MalformedMessageError(f"{where}: expected array, got {type(value).__name__}")
        if len(value) > spec.max_len:
            raise MalformedMessageError(f"{where}: {len(value)} items, limit {spec.max_len}")
        assert spec.item is not None
        out = []
        for i, item in enumerate(value):
            if not isinstance(item, dict):
                raise MalformedMessageError(f"{where}[{i}]: expected map, got {type(item).__name__}")
            out.append(_from_map(spec.item, item, f"{where}[{i}]"))
        return tuple(out)
    raise AssertionError(k)


def _from_map(cls: type, data: dict, where: str) -> Any:
    specs: dict[str, F] = cls.FIELDS
    missing = [k for k in specs if k not in data]
    extra = [k for k in data if k not in specs]
    if missing:
        raise MalformedMessageError(f"{where}: missing field(s) {', '.join(sorted(missing))}")
    if extra:
        raise MalformedMessageError(f"{where}: unknown field(s) {', '.join(sorted(_show(k, 30) for k in extra))}")
    values = {name: _check(where, name, spec, data[name]) for name, spec in specs.items()}
    try:
        return cls(**values)
    except MessageError:
        raise
    except (TypeError, ValueError) as exc:  # cross-field checks in __post_init__
        raise MalformedMessageError(f"{where}: {exc}") from None


def _to_plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [_to_plain(v) for v in value]
    return value


def _validate_self(obj: Any) -> None:
    """Construction-time check so that a message that encodes is one that decodes."""
    for name, spec in type(obj).FIELDS.items():
        value = getattr(obj, name)
        if spec.kind == "list":
            where = f"{type(obj).__name__}.{name}"
            if not isinstance(value, (list, tuple)):
                raise MalformedMessageError(f"{where}: expected a list or tuple, got {type(value).__name__}")
            if len(value) > spec.max_len:
                raise MalformedMessageError(f"{where}: {len(value)} items, limit {spec.max_len}")
            for i, item in enumerate(value):
                if type(item) is not spec.item:
                    raise MalformedMessageError(f"{where}[{i}]: expected {spec.item.__name__}, "
                                                f"got {type(item).__name__}")
            object.__setattr__(obj, name, tuple(value))
            continue
        object.__setattr__(obj, name, _check(type(obj).__name__, name, spec, value))


ANGLE = F("float", -math.pi - 1e-9, math.pi + 1e-9)
PIXEL = F("float", -1e5, 1e5)
TIME = F("float", 0.0, 1e12)  # seconds (simulated time or Unix wall time, said per field)
VEL = F("float", -100.0, 100.0)
COUNT = F("int", 0, 2**63 - 1)
TEXT = F("str", max_len=256)
AGENT = F("id")
OPT_AGENT = F("id", optional=True)


class _Message:
    TYPE: ClassVar[str]
    VERSION: ClassVar[int] = 1
    FIELDS: ClassVar[dict[str, F]]
    MAX_BYTES: ClassVar[int] = 64 * 1024

    def __post_init__(self) -> None:
        _validate_self(self)


# --- frames and perception ------------------------------------------------------------------------
@dataclass(frozen=True)
class Frame(_Message):
    """One camera image. ``encoding`` "bgr8": ``data`` is height*width*3 bytes, row-major BGR;
    "jpeg": a JPEG file. ``t`` is the capture time in the world's (simulated) seconds."""

    TYPE = "frame"
    MAX_BYTES = 8 * 2**20
    FIELDS = {"camera": AGENT, "seq": COUNT, "t": TIME, "width": F("int", 1, 4096),
              "height": F("int", 1, 4096), "encoding": F("enum", choices=("bgr8", "jpeg")),
              "data": F("bytes", max_len=8 * 2**20 - 1024)}
    camera: str
    seq: int
    t: float
    width: int
    height: int
    encoding: str
    data: bytes

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encoding == "bgr8" and len(self.data) != self.width * self.height * 3:
            raise MalformedMessageError(f"Frame.data: {len(self.data)} bytes, bgr8 {self.width}x{self.height} "
                                        f"needs {self.width * self.height * 3}")


@dataclass(frozen=True)
class Detection(_Message):
    """What one agent sees of one robot in its own image (no world coordinates exist).
    ``seen`` False: the robot is not in view (u, v, heading, confidence are then 0, zone -1)."""

    TYPE = "detection"
    FIELDS = {"agent": AGENT, "robot": AGENT, "seq": COUNT, "frame_seq": COUNT, "t": TIME,
              "seen": F("bool"), "u": PIXEL, "v": PIXEL, "heading": ANGLE,
              "confidence": F("float", 0.0, 1.0), "radius_px": F("float", 0.0, 1e5),
              "zone": F("int", -1, 63)}
    agent: str
    robot: str
    seq: int
    frame_seq: int
    t: float
    seen: bool
    u: float = 0.0
    v: float = 0.0
    heading: float = 0.0
    confidence: float = 0.0
    radius_px: float = 0.0
    zone: int = -1


@dataclass(frozen=True)
class Gate(_Message):
    """A place both views share: the robot seen at (u, v) by the reporter and at (peer_u, peer_v)
    by ``peer`` at the same moment. ``samples`` simultaneous sightings back it."""

    TYPE = "gate"
    FIELDS = {"peer": AGENT, "u": PIXEL, "v": PIXEL, "peer_u": PIXEL, "peer_v": PIXEL,
              "zone": F("int", 0, 63), "peer_zone": F("int", 0, 63), "samples": F("int", 1, 2**31)}
    peer: str
    u: float
    v: float
    peer_u: float
    peer_v: float
    zone: int
    peer_zone: int
    samples: int


@dataclass(frozen=True)
class GateReport(_Message):
    """Every gate an agent has found, one per peer (the overlap graph's edges seen from it)."""

    TYPE = "gates"
    FIELDS = {"agent": AGENT, "t": TIME, "gates": F("list", max_len=64, item=Gate)}
    agent: str
    t: float
    gates: tuple[Gate, ...] = ()


# --- the lease (bridge arbitration) ----------------------------------------------------------------
@dataclass(frozen=True)
class LeaseRequest(_Message):
    """Query payload to ``lease_request``. op: claim (epoch 0), renew, release, handoff (to
    ``successor``); renew/release/handoff name the epoch the requester believes it holds."""

    TYPE = "lease_request"
    FIELDS = {"robot": AGENT, "agent": AGENT, "op": F("enum", choices=("claim", "renew", "release", "handoff")),
              "epoch": COUNT, "successor": OPT_AGENT, "reason": TEXT}
    robot: str
    agent: str
    op: str
    epoch: int = 0
    successor: str | None = None
    reason: str = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.op == "handoff" and self.successor is None:
            raise MalformedMessageError("LeaseRequest.successor: required for op handoff")


@dataclass(frozen=True)
class LeaseReply(_Message):
    """The bridge's answer. ``ok``: the request was applied; ``epoch``/``holder`` are the lease
    after it; ``lease_s`` is how long the lease lives without commands (simulated seconds)."""

    TYPE = "lease_reply"
    FIELDS = {"robot": AGENT, "ok": F("bool"), "epoch": COUNT, "holder": OPT_AGENT, "reason": TEXT,
              "lease_s": F("float", 0.0, 3600.0)}
    robot: str
    ok: bool
    epoch: int
    holder: str | None
    reason: str
    lease_s: float


@dataclass(frozen=True)
class LeaseState(_Message):
    """Published by the bridge on every change (``cause`` says why) and as a heartbeat."""

    TYPE = "lease_state"
    VERSION = 2  # (kept in step with protocol.messages, so both codecs read the same bytes)
    FIELDS = {"robot": AGENT, "epoch": COUNT, "holder": OPT_AGENT,
              "cause": F("enum", choices=("start", "claim", "handoff", "release", "expired", "holder_left",
                                          "estop", "reset", "heartbeat")),
              "estop": F("bool"), "t_wall": TIME, "accepted": COUNT, "fenced": COUNT, "stale": COUNT,
              "moving": F("bool"), "odom_received": F("int", 0, 2**63 - 1, optional=True),
              "odom_age_s": F("float", 0.0, 1e9, optional=True), "odom_x": F("float", -1e6, 1e6, optional=True),
              "odom_y": F("float", -1e6, 1e6, optional=True),
              "odom_yaw": F("float", -math.pi - 1e-9, math.pi + 1e-9, optional=True)}
    robot: str
    epoch: int
    holder: str | None
    cause: str
    estop: bool
    t_wall: float
    accepted: int = 0
    fenced: int = 0
    stale: int = 0
    moving: bool = False
    odom_received: int | None = None
    odom_age_s: float | None = None
    odom_x: float | None = None
    odom_y: float | None = None
    odom_yaw: float | None = None


@dataclass(frozen=True)
class Command(_Message):
    """A velocity command from the lease holder. ``t_wall``: Unix time of sending (staleness);
    ``rx_wall``: Unix time the frame behind this decision arrived (frame-to-command latency)."""

    TYPE = "command"
    FIELDS = {"robot": AGENT, "agent": AGENT, "epoch": F("int", 1, 2**63 - 1), "seq": COUNT,
              "v": VEL, "w": VEL, "t_wall": TIME, "rx_wall": TIME}
    robot: str
    agent: str
    epoch: int
    seq: int
    v: float
    w: float
    t_wall: float
    rx_wall: float


@dataclass(frozen=True)
class Forwarded(_Message):
    """A command the bridge accepted and passed to the driver, after limits (v, w)."""

    TYPE = "forwarded"
    FIELDS = {"robot": AGENT, "agent": AGENT, "epoch": F("int", 1, 2**63 - 1), "seq": COUNT,
              "v_req": VEL, "w_req": VEL, "t_wall": TIME, "latency_s": F("float", -1e6, 1e6)}
    robot: str
    agent: str
    epoch: int
    seq: int
    v_req: float
    w_req: float
    t_wall: float
    latency_s: float


@dataclass(frozen=True)
class EStop(_Message):
    """engage True latches the e-stop; False is the explicit reset, the only way to clear it."""

    TYPE = "estop"
    FIELDS = {"robot": AGENT, "engage": F("bool"), "by": F("str", max_len=64), "reason": TEXT}
    robot: str
    engage: bool
    by: str
    reason: str = ""


# --- the simulated world ---------------------------------------------------------------------------
@dataclass(frozen=True)
class WheelCommand(_Message):
    """Bridge (simulated-platform driver) -> world: body velocities to apply now."""

    TYPE = "wheel_command"
    FIELDS = {"robot": AGENT, "seq": COUNT, "v": VEL, "w": VEL, "t_wall": TIME}
    robot: str
    seq: int
    v: float
    w: float
    t_wall: float


@dataclass(frozen=True)
class CameraTruth(_Message):
    TYPE = "camera_truth"
    FIELDS = {"camera": AGENT, "visible": F("bool"), "u": PIXEL, "v": PIXEL, "heading": ANGLE}
    camera: str
    visible: bool
    u: float
    v: float
    heading: float


@dataclass(frozen=True)
class Truth(_Message):
    """Ground truth of one robot (evaluation and viewers only). Floor frame: metres, radians."""

    TYPE = "truth"
    VERSION = 2  # (kept in step with protocol.messages, so both codecs read the same bytes)
    FIELDS = {"robot": AGENT, "t": TIME, "x": F("float", -1e6, 1e6), "y": F("float", -1e6, 1e6),
              "yaw": ANGLE, "v": VEL, "w": VEL, "collided": F("bool"), "rescues": COUNT,
              "cameras": F("list", max_len=64, item=CameraTruth), "contacts": COUNT,
              "gap_m": F("float", 0.0, 1e6, optional=True), "closest_gap_m": F("float", 0.0, 1e6, optional=True)}
    robot: str
    t: float
    x: float
    y: float
    yaw: float
    v: float
    w: float
    collided: bool
    rescues: int
    cameras: tuple[CameraTruth, ...] = ()
    contacts: int = 0
    gap_m: float | None = None
    closest_gap_m: float | None = None


@dataclass(frozen=True)
class SimControl(_Message):
    """Operator -> world: place the robot at a floor pose (tests, the demo's operator)."""

    TYPE = "sim_control"
    FIELDS = {"robot": AGENT, "op": F("enum", choices=("place",)), "x": F("float", -1e6, 1e6),
              "y": F("float", -1e6, 1e6), "yaw": ANGLE}
    robot: str
    op: str
    x: float
    y: float
    yaw: float


# --- goals and status ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Goal(_Message):
    """Drive ``robot`` to pixel (u, v) of agent ``agent``'s image."""

    TYPE = "goal"
    FIELDS = {"robot": AGENT, "goal_id": F("id"), "agent": AGENT, "u": PIXEL, "v": PIXEL, "t_wall": TIME}
    robot: str
    goal_id: str
    agent: str
    u: float
    v: float
    t_wall: float


@dataclass(frozen=True)
class GoalStatus(_Message):
    TYPE = "goal_status"
    VERSION = 2  # (kept in step with protocol.messages, so both codecs read the same bytes)
    FIELDS = {"robot": AGENT, "goal_id": F("id"), "agent": AGENT,
              "state": F("enum", choices=("routing", "handover", "reached", "failed", "unreachable", "cancelled")),
              "next_agent": OPT_AGENT, "t_wall": TIME, "detail": TEXT}
    robot: str
    goal_id: str
    agent: str
    state: str
    next_agent: str | None
    t_wall: float
    detail: str = ""


@dataclass(frozen=True)
class AgentStatus(_Message):
    """An agent's self-report, about once a second, for ``odvs-agent status`` and viewers."""

    TYPE = "agent_status"
    VERSION = 2  # (kept in step with protocol.messages, so both codecs read the same bytes)
    FIELDS = {"agent": AGENT, "robot": AGENT, "t_wall": TIME, "mode": F("enum", choices=(
                  "starting", "idle", "practice", "route", "goal", "lost")),
              "sees_robot": F("bool"), "holder": F("bool"), "epoch": COUNT,
              "policy_id": F("str", optional=True, max_len=80), "policy_version": COUNT,
              "policy_origin": F("str", optional=True, max_len=80), "episodes": COUNT,
              "success_window": F("float", 0.0, 1.0), "mission": F("int", -1, 2**31),
              "frames": COUNT, "frames_dropped": COUNT, "detect_ms": F("float", 0.0, 1e6),
              "peers": F("int", 0, 4096), "gates": F("int", 0, 4096), "rejected": COUNT,
              "adopted_after_s": F("float", 0.0, 1e9, optional=True), "goal_id": F("str", optional=True, max_len=64),
              "goal_age_s": F("float", 0.0, 1e9, optional=True)}
    agent: str
    robot: str
    t_wall: float
    mode: str
    sees_robot: bool
    holder: bool
    epoch: int
    policy_id: str | None
    policy_version: int
    policy_origin: str | None
    episodes: int
    success_window: float
    mission: int
    frames: int
    frames_dropped: int
    detect_ms: float
    peers: int
    gates: int
    rejected: int
    adopted_after_s: float | None = None
    goal_id: str | None = None
    goal_age_s: float | None = None


MESSAGE_TYPES: Final[dict[str, type]] = {c.TYPE: c for c in (
    Frame, Detection, GateReport, LeaseRequest, LeaseReply, LeaseState, Command, Forwarded, EStop,
    WheelCommand, Truth, SimControl, Goal, GoalStatus, AgentStatus)}

M = TypeVar("M")


def encode(msg: Any) -> bytes:
    """The wire form of a message (a msgpack map with envelope keys ``type`` and ``ver``)."""
    body = _to_plain(msg)
    out = {"type": msg.TYPE, "ver": msg.VERSION}
    out.update(body)
    return msgpack.packb(out, use_bin_type=True, use_single_float=False)


def _unique_map(pairs: list) -> dict:
    """msgpack object_pairs_hook: a map with a repeated key is refused, not last-one-wins."""
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise MalformedMessageError(f"duplicate map key {_show(dup, 30)}")
    return out


def decode(cls: type[M], data: bytes | bytearray | memoryview) -> M:
    """Parse and validate ``data`` as a message of type ``cls``; raise a MessageError otherwise."""
    name = cls.TYPE  # type: ignore[attr-defined]
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedMessageError(f"{name}: expected bytes, got {type(data).__name__}")
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if size > cls.MAX_BYTES:  # type: ignore[attr-defined]
        raise MalformedMessageError(f"{name}: {size} bytes exceeds the limit {cls.MAX_BYTES}")  # type: ignore[attr-defined]
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True,
                              object_pairs_hook=_unique_map,
                              max_bin_len=cls.MAX_BYTES, max_str_len=64 * 1024)  # type: ignore[attr-defined]
    except MessageError as exc:
        raise MalformedMessageError(f"{name}: {exc}") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise MalformedMessageError(f"{name}: not msgpack ({type(exc).__name__}: {_show(str(exc))})") from None
    if not isinstance(obj, dict):
        raise MalformedMessageError(f"{name}: expected a msgpack map, got {type(obj).__name__}")
    kind, ver = obj.pop("type", None), obj.pop("ver", None)
    if kind != name:
        if isinstance(kind, str) and kind in MESSAGE_TYPES:
            raise WrongTypeError(f"{name}: got a {kind!r} message on this key")
        raise MalformedMessageError(f"{name}: envelope 'type' is {_show(kind)}, expected {name!r}")
    if not isinstance(ver, int) or isinstance(ver, bool):
        raise MalformedMessageError(f"{name}: envelope 'ver' must be an int, got {_show(ver)}")
    if ver != cls.VERSION:  # type: ignore[attr-defined]
        raise UnknownVersionError(f"{name}: schema version {ver} is not implemented (this code speaks {cls.VERSION})")  # type: ignore[attr-defined]
    return _from_map(cls, obj, name)


def try_decode(cls: type[M], data: Any) -> tuple[M | None, MessageError | None]:
    """``decode`` for callbacks: (message, None) or (None, the typed error)."""
    try:
        return decode(cls, data), None
    except MessageError as exc:
        return None, exc
    except Exception as exc:  # noqa: BLE001 - a decoder bug must not kill a callback thread
        return None, MalformedMessageError(f"{cls.__name__}: decoder failure {type(exc).__name__}: {_show(str(exc))}")
