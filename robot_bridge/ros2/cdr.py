"""Hand-written CDR for the three ROS 2 messages the robot bridge speaks: it sends
``geometry_msgs/Twist`` or ``geometry_msgs/TwistStamped`` and reads ``nav_msgs/Odometry``.

CDR as ROS 2 writes it (XCDR1, what rmw_zenoh and zenoh-bridge-ros2dds carry): a 4-byte
encapsulation header (``00 01 00 00`` little-endian, ``00 00 00 00`` big-endian; the last two
bytes are options, ignored), then the fields in declaration order, each primitive aligned to its
own size **counted from the end of the header**. A string is a uint32 length that counts the
terminating NUL, then the bytes and the NUL. Sizes: Twist 52 bytes, TwistStamped 76 bytes with
frame_id "base_link" (2 padding bytes before the float64s: ROS leaves them uninitialised, we write
zeros). The golden values are in the tests (``tests/test_ros2_cdr.py``), cross-checked against rosbags.

Encoding is little-endian only; decoding accepts either byte order. Every decoding failure raises a
``CdrError`` subclass whose message names the message type, the field and the byte offset.
No dependency: ``struct`` only.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

HEADER_LE = b"\x00\x01\x00\x00"
HEADER_BE = b"\x00\x00\x00\x00"
TWIST_SIZE = 52  # header + 6 float64


class CdrError(ValueError):
    """A payload that is not the CDR of the expected message."""


class CdrTruncatedError(CdrError):
    """The payload ends before the message does (a string length past the end included)."""


class CdrHeaderError(CdrError):
    """The encapsulation header is missing or not plain CDR (little- or big-endian)."""


class CdrStringError(CdrError):
    """A string field without its terminating NUL, or not UTF-8."""


# --- messages ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Twist:
    """geometry_msgs/Twist: linear (m/s) and angular (rad/s) velocity, (x, y, z) each."""

    linear: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def planar(cls, v: float, w: float) -> Twist:
        """A ground robot's command: forward speed v (linear.x) and yaw rate w (angular.z)."""
        return cls((float(v), 0.0, 0.0), (0.0, 0.0, float(w)))

    @property
    def v(self) -> float:
        return self.linear[0]

    @property
    def w(self) -> float:
        return self.angular[2]


@dataclass(frozen=True)
class TwistStamped:
    """geometry_msgs/TwistStamped: std_msgs/Header (stamp, frame_id) + Twist."""

    stamp_ns: int  # builtin_interfaces/Time as integer nanoseconds since the epoch
    frame_id: str
    twist: Twist


@dataclass(frozen=True)
class Odometry:
    """What the bridge keeps of nav_msgs/Odometry: the planar pose and velocity.

    x, y (m) and yaw (rad, from the orientation quaternion) in ``frame_id`` (usually odom);
    vx (m/s) and wz (rad/s) in ``child_frame_id`` (usually base_link), as ROS defines them."""

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    x: float
    y: float
    yaw: float
    vx: float
    wz: float

    @property
    def stamp(self) -> float:
        """The header stamp in seconds (float)."""
        return self.stamp_ns * 1e-9


def split_stamp(stamp_ns: int) -> tuple[int, int]:
    """builtin_interfaces/Time (sec int32, nanosec uint32) of integer nanoseconds."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        raise ValueError(f"stamp {stamp_ns} ns does not fit builtin_interfaces/Time (int32 seconds)")
    return sec, nanosec


def yaw_of_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Rotation about z of a quaternion (the usual ZYX yaw; exact for planar robots)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# --- encoding ------------------------------------------------------------------------------------
class _Writer:
    def __init__(self) -> None:
        self.body = bytearray()

    def align(self, n: int) -> None:
        self.body += b"\x00" * (-len(self.body) % n)

    def pack(self, fmt: str, *values) -> None:
        self.align(struct.calcsize("<" + fmt[-1]))  # fields of one call share one primitive size
        self.body += struct.pack("<" + fmt, *values)

    def string(self, text: str) -> None:
        raw = text.encode("utf-8")
        if b"\x00" in raw:
            raise ValueError(f"a ROS string cannot contain NUL: {text!r}")
        self.pack("I", len(raw) + 1)
        self.body += raw + b"\x00"

    def stamp(self, stamp_ns: int) -> None:
        self.pack("iI", *split_stamp(stamp_ns))

    def finish(self) -> bytes:
        return HEADER_LE + bytes(self.body)


def encode_twist(twist: Twist) -> bytes:
    """CDR of geometry_msgs/Twist (52 bytes)."""
    w = _Writer()
    w.pack("6d", *twist.linear, *twist.angular)
    return w.finish()


def encode_twist_stamped(msg: TwistStamped) -> bytes:
    """CDR of geometry_msgs/TwistStamped (76 bytes for frame_id "base_link")."""
    w = _Writer()
    w.stamp(msg.stamp_ns)
    w.string(msg.frame_id)
    w.pack("6d", *msg.twist.linear, *msg.twist.angular)  # aligned to 8 first
    return w.finish()


def encode_odometry(odom: Odometry, z: float = 0.0, vy: float = 0.0,
                    pose_covariance: tuple[float, ...] = (0.0,) * 36,
                    twist_covariance: tuple[float, ...] = (0.0,) * 36) -> bytes:
    """CDR of nav_msgs/Odometry for a planar robot (orientation from yaw). For tests and for a
    simulated robot that speaks ROS; the bridge itself only decodes odometry."""
    if len(pose_covariance) != 36 or len(twist_covariance) != 36:
        raise ValueError("covariances are 6x6: 36 values each")
    w = _Writer()
    w.stamp(odom.stamp_ns)
    w.string(odom.frame_id)
    w.string(odom.child_frame_id)
    half = odom.yaw / 2.0
    w.pack("7d", odom.x, odom.y, z, 0.0, 0.0, math.sin(half), math.cos(half))
    w.pack("36d", *pose_covariance)
    w.pack("6d", odom.vx, vy, 0.0, 0.0, 0.0, odom.wz)
    w.pack("36d", *twist_covariance)
    return w.finish()


# --- decoding ------------------------------------------------------------------------------------
class _Reader:
    """Reads a CDR body; ``pos`` counts from the end of the encapsulation header."""

    def __init__(self, payload: bytes | bytearray | memoryview, what: str) -> None:
        self.what = what
        data = bytes(payload)
        if len(data) < 4:
            raise CdrTruncatedError(f"{what}: {len(data)} bytes, shorter than the 4-byte CDR encapsulation header")
        head = data[:2]
        if head == HEADER_LE[:2]:
            self.order = "<"
        elif head == HEADER_BE[:2]:
            self.order = ">"
        else:
            raise CdrHeaderError(f"{what}: encapsulation header {data[:4].hex()} is not plain CDR "
                                 f"(expected 0001xxxx little-endian or 0000xxxx big-endian)")
        self.body = data[4:]
        self.pos = 0

    def _need(self, n: int, field: str) -> None:
        if self.pos + n > len(self.body):
            raise CdrTruncatedError(f"{self.what}: truncated at {field} (needs {n} bytes at offset "
                                    f"{self.pos + 4}, payload is {len(self.body) + 4} bytes)")

    def unpack(self, fmt: str, field: str) -> tuple:
        self.pos += -self.pos % struct.calcsize(self.order + fmt[-1])  # one primitive size per call
        n = struct.calcsize(self.order + fmt)
        self._need(n, field)
        values = struct.unpack_from(self.order + fmt, self.body, self.pos)
        self.pos += n
        return values

    def string(self, field: str) -> str:
        (n,) = self.unpack("I", f"{field} length")
        if n == 0:  # not what ROS writes (it counts the NUL), but harmless: an empty string
            return ""
        if self.pos + n > len(self.body):
            raise CdrTruncatedError(f"{self.what}: truncated in {field} (length {n} at offset {self.pos + 4}, "
                                    f"payload is {len(self.body) + 4} bytes)")
        raw = self.body[self.pos:self.pos + n]
        self.pos += n
        if raw[-1] != 0:
            raise CdrStringError(f"{self.what}: {field} is not NUL-terminated")
        if 0 in raw[:-1]:  # a ROS string cannot hold NUL (the encoder refuses it too)
            raise CdrStringError(f"{self.what}: {field} contains a NUL before its terminator")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CdrStringError(f"{self.what}: {field} is not UTF-8: {exc}") from None

    def stamp(self, field: str) -> int:
        sec, nanosec = self.unpack("iI", field)
        if nanosec >= 1_000_000_000:
            raise CdrError(f"{self.what}: {field}.nanosec {nanosec} is not below 1e9")
        return sec * 1_000_000_000 + nanosec


def decode_twist(payload: bytes) -> Twist:
    r = _Reader(payload, "geometry_msgs/Twist")
    vals = r.unpack("6d", "twist")
    return Twist(vals[:3], vals[3:])


def decode_twist_stamped(payload: bytes) -> TwistStamped:
    r = _Reader(payload, "geometry_msgs/TwistStamped")
    stamp = r.stamp("header.stamp")
    frame_id = r.string("header.frame_id")
    vals = r.unpack("6d", "twist")
    return TwistStamped(stamp, frame_id, Twist(vals[:3], vals[3:]))


def decode_odometry(payload: bytes) -> Odometry:
    r = _Reader(payload, "nav_msgs/Odometry")
    stamp = r.stamp("header.stamp")
    frame_id = r.string("header.frame_id")
    child = r.string("child_frame_id")
    x, y, _z = r.unpack("3d", "pose.pose.position")
    qx, qy, qz, qw = r.unpack("4d", "pose.pose.orientation")
    r.unpack("36d", "pose.covariance")
    vx, _vy, _vz, _wx, _wy, wz = r.unpack("6d", "twist.twist")
    r.unpack("36d", "twist.covariance")
    return Odometry(stamp, frame_id, child, x, y, yaw_of_quaternion(qx, qy, qz, qw), vx, wz)
