"""Message types of odvs and their msgpack codec (the policy record lives in ``policy_record``).

Every message is a frozen ``msgspec.Struct``. Its annotations are its wire schema, written once:
types, numeric ranges, string and list lengths, the id pattern and enum choices are ``msgspec.Meta``
constraints, checked in C by msgspec both when a message is decoded and when one is built in Python
(so a message that encodes is one that decodes). ``FIELDS`` reads them back for documents and tests.

On the wire a message is one msgpack map: ``"type"`` (the message type name, e.g. ``"detection"``;
msgspec's tag), ``"ver"`` (its schema version, an int; the field ``ver``, always ``VERSION``, set by
the class) and the fields, in that order. Decoding is strict and meant for untrusted peers:

* the payload size is bounded before parsing (``MAX_BYTES`` per type);
* the envelope comes first: a known type name, the expected type for this key (``WrongTypeError``),
  a version this code implements (``UnknownVersionError``, so a newer peer is reported as such);
* then exactly the declared keys: none missing (a field with a Python default is still required on
  the wire), none extra, none twice in one map, nested maps included. msgspec would keep the last
  of two equal keys, so ``decode`` counts the entries of every map header against the fields;
* exact types (an int is not a bool, a float field accepts ints and stores a float), finite floats
  inside their ranges, strings bounded in characters, bounded lists of the declared item type.

Any failure raises a ``MessageError`` subclass whose message names the field (``detection.u``,
``gates.gates[1].zone``; ``Detection.u`` when a message is built in Python); no other exception
escapes ``decode`` for any byte string. ``try_decode`` returns ``(message, None)`` or
``(None, error)`` for use inside Zenoh callbacks, where raising would lose the sample silently.
Accepted messages take msgspec's path alone; only a refused one is parsed a second time (by
msgpack-python, keeping the pairs of every map) to say why, envelope first, in the order above.

Units: metres, seconds, radians, pixels. Image coordinates: u to the right, v down, origin at the
top-left pixel corner; headings are image angles atan2(dv, du) in [-pi, pi].
"""
from typing import Optional

from .wire import (AGENT, ANGLE, COUNT, ID, MESSAGE_TYPES, OPT_AGENT, PIXEL, TEXT, TIME, VEL, Bin, Enum, F, Float, Int,
                   Items, MalformedMessageError, MessageError, Text, UnknownVersionError, WrongTypeError, _Message,
                   _Nested, decode, encode, replace, try_decode)

__all__ = [
    "MessageError", "MalformedMessageError", "UnknownVersionError", "WrongTypeError",
    "Frame", "Detection", "Gate", "GateReport", "LeaseRequest", "LeaseReply", "LeaseState",
    "Command", "Forwarded", "EStop", "WheelCommand", "CameraTruth", "Truth", "SimControl",
    "Goal", "GoalStatus", "AgentStatus", "MESSAGE_TYPES", "encode", "decode", "try_decode", "replace", "F",
]


# --- frames and perception ------------------------------------------------------------------------
class Frame(_Message):
    """One camera image. ``encoding`` "bgr8": ``data`` is height*width*3 bytes, row-major BGR;
    "jpeg": a JPEG file. ``t`` is the capture time in the world's (simulated) seconds."""

    TYPE = "frame"
    MAX_BYTES = 8 * 2**20
    camera: AGENT
    seq: COUNT
    t: TIME
    width: Int(1, 4096)
    height: Int(1, 4096)
    encoding: Enum("bgr8", "jpeg")
    data: Bin(8 * 2**20 - 1024)

    def __post_init__(self) -> None:
        if self.encoding == "bgr8" and len(self.data) != self.width * self.height * 3:
            raise MalformedMessageError(f"Frame.data: {len(self.data)} bytes, bgr8 {self.width}x{self.height} "
                                        f"needs {self.width * self.height * 3}")


class Detection(_Message):
    """What one agent sees of one robot in its own image (no world coordinates exist).
    ``seen`` False: the robot is not in view (u, v, heading, confidence are then 0, zone -1)."""

    TYPE = "detection"
    agent: AGENT
    robot: AGENT
    seq: COUNT
    frame_seq: COUNT
    t: TIME
    seen: bool
    u: PIXEL = 0.0
    v: PIXEL = 0.0
    heading: ANGLE = 0.0
    confidence: Float(0.0, 1.0) = 0.0
    radius_px: Float(0.0, 1e5) = 0.0
    zone: Int(-1, 63) = -1


class Gate(_Nested):
    """A place both views share: the robot seen at (u, v) by the reporter and at (peer_u, peer_v)
    by ``peer`` at the same moment. ``samples`` simultaneous sightings back it."""

    peer: AGENT
    u: PIXEL
    v: PIXEL
    peer_u: PIXEL
    peer_v: PIXEL
    zone: Int(0, 63)
    peer_zone: Int(0, 63)
    samples: Int(1, 2**31)


class GateReport(_Message):
    """Every gate an agent has found, one per peer (the overlap graph's edges seen from it)."""

    TYPE = "gates"
    agent: AGENT
    t: TIME
    gates: Items(Gate, 64) = ()


# --- the lease (bridge arbitration) ----------------------------------------------------------------
class LeaseRequest(_Message):
    """Query payload to ``lease_request``. op: claim (epoch 0), renew, release, handoff (to
    ``successor``); renew/release/handoff name the epoch the requester believes it holds."""

    TYPE = "lease_request"
    robot: AGENT
    agent: AGENT
    op: Enum("claim", "renew", "release", "handoff")
    epoch: COUNT = 0
    successor: OPT_AGENT = None
    reason: TEXT = ""

    def __post_init__(self) -> None:
        if self.op == "handoff" and self.successor is None:
            raise MalformedMessageError("LeaseRequest.successor: required for op handoff")


class LeaseReply(_Message):
    """The bridge's answer. ``ok``: the request was applied; ``epoch``/``holder`` are the lease
    after it; ``lease_s`` is how long the lease lives without commands (simulated seconds)."""

    TYPE = "lease_reply"
    robot: AGENT
    ok: bool
    epoch: COUNT
    holder: OPT_AGENT
    reason: TEXT
    lease_s: Float(0.0, 3600.0)


class LeaseState(_Message):
    """Published by the bridge on every change (``cause`` says why) and as a heartbeat. ver 2: the
    robot's own odometry as the bridge's driver reads it (``odom_*``; nil when the driver reads
    none: ``odom_received`` nil; the age and pose nil before the first sample)."""

    TYPE = "lease_state"
    VERSION = 2
    robot: AGENT
    epoch: COUNT
    holder: OPT_AGENT
    cause: Enum("start", "claim", "handoff", "release", "expired", "holder_left", "estop", "reset", "heartbeat")
    estop: bool
    t_wall: TIME
    accepted: COUNT = 0
    fenced: COUNT = 0
    stale: COUNT = 0
    moving: bool = False
    odom_received: Optional[COUNT] = None  # good odometry samples since the driver started
    odom_age_s: Optional[Float(0.0, 1e9)] = None  # wall seconds since the last one arrived
    odom_x: Optional[Float(-1e6, 1e6)] = None  # m, the last pose in the robot's odometry frame
    odom_y: Optional[Float(-1e6, 1e6)] = None
    odom_yaw: Optional[ANGLE] = None  # rad


class Command(_Message):
    """A velocity command from the lease holder. ``t_wall``: Unix time of sending (staleness);
    ``rx_wall``: Unix time the frame behind this decision arrived (frame-to-command latency)."""

    TYPE = "command"
    robot: AGENT
    agent: AGENT
    epoch: Int(1, 2**63 - 1)
    seq: COUNT
    v: VEL
    w: VEL
    t_wall: TIME
    rx_wall: TIME


class Forwarded(_Message):
    """A command the bridge accepted and passed to the driver, after limits (v, w)."""

    TYPE = "forwarded"
    robot: AGENT
    agent: AGENT
    epoch: Int(1, 2**63 - 1)
    seq: COUNT
    v_req: VEL
    w_req: VEL
    t_wall: TIME
    latency_s: Float(-1e6, 1e6)


class EStop(_Message):
    """engage True latches the e-stop; False is the explicit reset, the only way to clear it."""

    TYPE = "estop"
    robot: AGENT
    engage: bool
    by: Text(64)
    reason: TEXT = ""


# --- the simulated world ---------------------------------------------------------------------------
class WheelCommand(_Message):
    """Bridge (simulated-platform driver) -> world: body velocities to apply now."""

    TYPE = "wheel_command"
    robot: AGENT
    seq: COUNT
    v: VEL
    w: VEL
    t_wall: TIME


class CameraTruth(_Nested):
    camera: AGENT
    visible: bool
    u: PIXEL
    v: PIXEL
    heading: ANGLE


class Truth(_Message):
    """Ground truth of one robot (evaluation and viewers only). Floor frame: metres, radians. ver 2:
    the other robots as obstacles: ``contacts`` (this robot's contacts with another robot so far),
    ``gap_m`` (the floor distance between its body and the nearest other robot's now) and
    ``closest_gap_m`` (the smallest gap so far); nil in a world with one robot."""

    TYPE = "truth"
    VERSION = 2
    robot: AGENT
    t: TIME
    x: Float(-1e6, 1e6)
    y: Float(-1e6, 1e6)
    yaw: ANGLE
    v: VEL
    w: VEL
    collided: bool
    rescues: COUNT
    cameras: Items(CameraTruth, 64) = ()
    contacts: COUNT = 0
    gap_m: Optional[Float(0.0, 1e6)] = None
    closest_gap_m: Optional[Float(0.0, 1e6)] = None


class SimControl(_Message):
    """Operator -> world: place the robot at a floor pose (tests, the demo's operator)."""

    TYPE = "sim_control"
    robot: AGENT
    op: Enum("place")
    x: Float(-1e6, 1e6)
    y: Float(-1e6, 1e6)
    yaw: ANGLE


# --- goals and status ------------------------------------------------------------------------------
class Goal(_Message):
    """Drive ``robot`` to pixel (u, v) of agent ``agent``'s image."""

    TYPE = "goal"
    robot: AGENT
    goal_id: ID
    agent: AGENT
    u: PIXEL
    v: PIXEL
    t_wall: TIME


class GoalStatus(_Message):
    """A goal's progress, from an agent working on it or (``cancelled``, ``failed``) an operator node.
    ver 2: the state ``cancelled`` (by the operator, or replaced by a newer goal)."""

    TYPE = "goal_status"
    VERSION = 2
    robot: AGENT
    goal_id: ID
    agent: AGENT
    state: Enum("routing", "handover", "reached", "failed", "unreachable", "cancelled")
    next_agent: OPT_AGENT
    t_wall: TIME
    detail: TEXT = ""


class AgentStatus(_Message):
    """An agent's self-report, about once a second, for ``odvs-agent status`` and viewers. ver 2:
    ``adopted_after_s`` nil when it has not adopted (was -1), and ``goal_age_s``."""

    TYPE = "agent_status"
    VERSION = 2
    agent: AGENT
    robot: AGENT
    t_wall: TIME
    mode: Enum("starting", "idle", "practice", "route", "goal", "lost")
    sees_robot: bool
    holder: bool
    epoch: COUNT
    policy_id: Optional[Text(80)]
    policy_version: COUNT
    policy_origin: Optional[Text(80)]
    episodes: COUNT
    success_window: Float(0.0, 1.0)
    mission: Int(-1, 2**31)
    frames: COUNT
    frames_dropped: COUNT
    detect_ms: Float(0.0, 1e6)
    peers: Int(0, 4096)
    gates: Int(0, 4096)
    rejected: COUNT
    adopted_after_s: Optional[Float(0.0, 1e9)] = None
    goal_id: Optional[Text(64)] = None
    goal_age_s: Optional[Float(0.0, 1e9)] = None
