"""RBP/1, the Robot Bridge Protocol for custom WLAN robots: two fixed-size UDP datagrams.

Pure functions and plain data (no sockets): the bridge's ``UdpDriver`` (``drivers.py``) and the
reference robot (``emulator.py``) both use them. This docstring is the spec a firmware author
implements; ``robot_bridge/README.md`` has the same tables.

All integers and floats are **little-endian**; floats are IEEE-754 binary32. The CRC is CRC-32 as
``zlib.crc32`` computes it (CRC-32/ISO-HDLC: polynomial 0x04C11DB7 reflected = 0xEDB88320, initial
value 0xFFFFFFFF, final XOR 0xFFFFFFFF; ``crc32(b"123456789") == 0xCBF43926``), over every byte
before the CRC field, stored as ``<I``.

Command, bridge -> robot, 28 bytes, ``struct`` format ``<2sBBIHHfff`` + ``<I``::

    offset size field    type   meaning
     0     2   magic    2s     b"RB"
     2     1   version  u8     1
     3     1   flags    u8     bit0 ENABLE, bit1 ESTOP, bit2 CLEAR_ESTOP; bits 3-7 must be 0
     4     4   seq      u32    1, 2, 3, ... per sender; 0 is never sent; after 0xFFFFFFFF comes 2
     8     2   ttl_ms   u16    1..65535: stop unless a newer valid command arrives within this
    10     2   reserved u16    0 on send, ignored on receipt
    12     4   vx       f32    m/s, forward (finite)
    16     4   vy       f32    m/s, left (finite; 0 from the bridge; a differential drive ignores it)
    20     4   wz       f32    rad/s, counter-clockwise yaw rate (finite)
    24     4   crc      u32    CRC-32 of bytes 0..23

Telemetry, robot -> bridge, 40 bytes, ``struct`` format ``<2sBBII6f`` + ``<I``
(2 + 1 + 1 + 4 + 4 + 6*4 = 36 bytes of fields, + 4 of CRC = 40)::

    offset size field     type  meaning
     0     2   magic     2s    b"RT"
     2     1   version   u8    1
     3     1   status    u8    bit0 ESTOPPED (latched), bit1 WATCHDOG_STOPPED (ttl lapsed),
                               bit2 FAULT; bits 3-7 must be 0
     4     4   ack_seq   u32   seq of the last accepted command; 0 = none yet
     8     4   t_ms      u32   the robot's own clock, ms (wraps; only differences matter)
    12     4   x         f32   m, odometry pose in the robot's start frame  (NaN: unknown)
    16     4   y         f32   m                                            (NaN: unknown)
    20     4   yaw       f32   rad                                          (NaN: unknown)
    24     4   vx        f32   m/s, the forward velocity being applied      (NaN: unknown)
    28     4   wz        f32   rad/s, the yaw rate being applied            (NaN: unknown)
    32     4   battery_v f32   volts                                        (NaN: unknown)
    36     4   crc       u32   CRC-32 of bytes 0..35

(Telemetry fields may be NaN because a robot of this project may have no sensors at all: the
cameras see it. Infinities are refused.)

Rules for the robot (``emulator.RobotModel`` implements them; the counters name the reasons):

1. Drop a datagram of the wrong length, magic, version or CRC, one with a reserved flag bit set,
   seq 0, ttl_ms 0 or a non-finite velocity. Checked in the order length < 3 (``length``), magic,
   version, length, CRC, values: a datagram of a future version is reported as a version mismatch.
2. Drop a command whose seq is not newer than the last accepted one, in 32-bit serial-number
   arithmetic (``seq_newer``, RFC 1982): duplicates, replays and reordered datagrams ("stale").
   **Except seq 1**, which always restarts the sequence (the bridge restarted; its first datagram
   is seq 1 and is always a stop: flags 0, zero velocity), so a replayed seq-1 datagram can only
   stop the robot. A sender never reuses 1 (nor 0) when its counter wraps.
3. ESTOP latches the robot's e-stop: at rest at once, every later motion ignored until a datagram
   with CLEAR_ESTOP (and without ESTOP: ESTOP wins when both are set). A datagram with
   CLEAR_ESTOP clears the latch and holds the robot at rest; motion resumes with the next command.
   A seq-1 restart does not clear the latch.
4. Otherwise ENABLE set: apply (vx, vy, wz) until the next accepted command or until ttl_ms after
   this one arrived, whichever comes first; ENABLE clear: come to rest.
5. TTL lapse (no newer valid command within the last accepted command's ttl_ms): come to rest and
   report WATCHDOG_STOPPED until the next accepted command.
6. Send telemetry at a fixed rate (for example 20 Hz) to the source address of the last command
   datagram that passed the CRC (stale ones included, so a restarted bridge whose datagrams are
   dropped as stale hears the robot's ``ack_seq`` and can restart its sequence with seq 1).

RBP/1 protects against loss, duplication, reordering and corruption, not against an attacker: it
has no authentication. Run it on a dedicated, encrypted (WPA2/WPA3) network.
"""
from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

VERSION = 1
COMMAND_MAGIC = b"RB"
TELEMETRY_MAGIC = b"RT"
COMMAND_FORMAT = "<2sBBIHHfff"  # + "<I" CRC
TELEMETRY_FORMAT = "<2sBBII6f"  # + "<I" CRC
CRC_FORMAT = "<I"
COMMAND_SIZE = struct.calcsize(COMMAND_FORMAT) + 4  # 28
TELEMETRY_SIZE = struct.calcsize(TELEMETRY_FORMAT) + 4  # 40

# command flags
ENABLE = 0x01
ESTOP = 0x02
CLEAR_ESTOP = 0x04
COMMAND_FLAGS = ENABLE | ESTOP | CLEAR_ESTOP
# telemetry status
ESTOPPED = 0x01
WATCHDOG_STOPPED = 0x02
FAULT = 0x04
STATUS_FLAGS = ESTOPPED | WATCHDOG_STOPPED | FAULT

SEQ_MOD = 1 << 32
SEQ_HALF = 1 << 31
TTL_MAX_MS = 0xFFFF

assert COMMAND_SIZE == 28 and TELEMETRY_SIZE == 40


# --- errors ------------------------------------------------------------------------------------------
class RbpError(ValueError):
    """A datagram that must be dropped; ``reason`` is one of ``REASONS`` (the drop counter's name)."""

    reason = "invalid"


class BadLength(RbpError):
    reason = "length"


class BadMagic(RbpError):
    reason = "magic"


class BadVersion(RbpError):
    reason = "version"


class BadCrc(RbpError):
    reason = "crc"


class BadValue(RbpError):
    """Well-formed, but a field holds a value RBP/1 forbids (reserved bit, seq 0, ttl 0, NaN...)."""

    reason = "value"


REASONS = ("length", "magic", "version", "crc", "value")


# --- sequence numbers --------------------------------------------------------------------------------
def seq_newer(a: int, b: int) -> bool:
    """True iff u32 ``a`` is newer than ``b`` in serial-number arithmetic (RFC 1982, SERIAL_BITS 32):
    ``0 < (a - b) mod 2**32 < 2**31``. Exactly half the space apart is undefined in RFC 1982:
    treated as not newer (the robot drops it)."""
    d = (a - b) % SEQ_MOD
    return 0 < d < SEQ_HALF


def next_seq(seq: int) -> int:
    """The sender's next seq: 1, 2, ..., 0xFFFFFFFF, then 2 (0 is never sent; 1 marks a restart)."""
    return 2 if seq >= SEQ_MOD - 1 else seq + 1


def crc32(data: bytes) -> int:
    return zlib.crc32(data) & 0xFFFFFFFF


# --- datagrams ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CommandDatagram:
    """Bridge -> robot. Velocities in m/s and rad/s; they travel as float32."""

    seq: int
    flags: int = ENABLE
    ttl_ms: int = 300
    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0

    @property
    def enable(self) -> bool:
        return bool(self.flags & ENABLE)

    @property
    def estop(self) -> bool:
        return bool(self.flags & ESTOP)

    @property
    def clear_estop(self) -> bool:
        return bool(self.flags & CLEAR_ESTOP)


@dataclass(frozen=True)
class TelemetryDatagram:
    """Robot -> bridge. Pose in the robot's own odometry frame; NaN for what it cannot know."""

    status: int
    ack_seq: int
    t_ms: int
    x: float = math.nan
    y: float = math.nan
    yaw: float = math.nan
    vx: float = math.nan
    wz: float = math.nan
    battery_v: float = math.nan

    @property
    def estopped(self) -> bool:
        return bool(self.status & ESTOPPED)

    @property
    def watchdog_stopped(self) -> bool:
        return bool(self.status & WATCHDOG_STOPPED)

    @property
    def fault(self) -> bool:
        return bool(self.status & FAULT)


def _check_u(name: str, value: int, bits: int, lo: int = 0) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value < (1 << bits):
        raise BadValue(f"{name} must be an integer in [{lo}, {(1 << bits) - 1}], got {value!r}")


def _check_command(c: CommandDatagram) -> None:
    if c.flags & ~COMMAND_FLAGS:
        raise BadValue(f"flags 0x{c.flags:02x}: reserved bits 0x{c.flags & ~COMMAND_FLAGS & 0xFF:02x} set")
    if c.seq == 0:
        raise BadValue("seq 0 is never sent")
    if c.ttl_ms == 0:
        raise BadValue("ttl_ms 0")
    for name in ("vx", "vy", "wz"):
        if not math.isfinite(getattr(c, name)):
            raise BadValue(f"{name} is not finite: {getattr(c, name)!r}")


def _pack(fmt: str, *values) -> bytes:
    try:
        body = struct.pack(fmt, *values)
    except (struct.error, OverflowError) as exc:  # e.g. 1e39 does not fit a float32
        raise BadValue(f"cannot pack: {exc}") from None
    return body + struct.pack(CRC_FORMAT, crc32(body))


def encode_command(c: CommandDatagram) -> bytes:
    """The 28-byte datagram; ``BadValue`` for anything a robot would drop."""
    _check_u("flags", c.flags, 8)
    _check_u("seq", c.seq, 32)
    _check_u("ttl_ms", c.ttl_ms, 16)
    _check_command(c)
    return _pack(COMMAND_FORMAT, COMMAND_MAGIC, VERSION, c.flags, c.seq, c.ttl_ms, 0,
                 float(c.vx), float(c.vy), float(c.wz))


def _check_frame(data: bytes, magic: bytes, size: int, what: str) -> None:
    """Length, magic, version, length, CRC, in that order (see the module docstring, rule 1)."""
    if len(data) < 3:
        raise BadLength(f"{what}: {len(data)} bytes, expected {size}")
    if data[:2] != magic:
        raise BadMagic(f"{what}: magic {bytes(data[:2])!r}, expected {magic!r}")
    if data[2] != VERSION:
        raise BadVersion(f"{what}: version {data[2]}, this side speaks only RBP/{VERSION}")
    if len(data) != size:
        raise BadLength(f"{what}: {len(data)} bytes, expected {size}")
    (crc,) = struct.unpack_from(CRC_FORMAT, data, size - 4)
    want = crc32(data[:size - 4])
    if crc != want:
        raise BadCrc(f"{what}: CRC 0x{crc:08x}, computed 0x{want:08x}")


def decode_command(data: bytes) -> CommandDatagram:
    """A received command datagram, or a typed ``RbpError`` naming what was wrong."""
    _check_frame(data, COMMAND_MAGIC, COMMAND_SIZE, "command")
    _, _, flags, seq, ttl_ms, _reserved, vx, vy, wz = struct.unpack_from(COMMAND_FORMAT, data)
    c = CommandDatagram(seq=seq, flags=flags, ttl_ms=ttl_ms, vx=vx, vy=vy, wz=wz)
    try:
        _check_command(c)
    except BadValue as exc:
        raise BadValue(f"command: {exc}") from None
    return c


def encode_telemetry(t: TelemetryDatagram) -> bytes:
    """The 40-byte datagram; NaN fields are allowed (unknown), infinities are not."""
    _check_u("status", t.status, 8)
    _check_u("ack_seq", t.ack_seq, 32)
    _check_u("t_ms", t.t_ms, 32)
    _check_telemetry(t)
    return _pack(TELEMETRY_FORMAT, TELEMETRY_MAGIC, VERSION, t.status, t.ack_seq, t.t_ms,
                 float(t.x), float(t.y), float(t.yaw), float(t.vx), float(t.wz), float(t.battery_v))


def _check_telemetry(t: TelemetryDatagram) -> None:
    if t.status & ~STATUS_FLAGS:
        raise BadValue(f"status 0x{t.status:02x}: reserved bits 0x{t.status & ~STATUS_FLAGS & 0xFF:02x} set")
    for name in ("x", "y", "yaw", "vx", "wz", "battery_v"):
        if math.isinf(getattr(t, name)):
            raise BadValue(f"{name} is infinite")


def decode_telemetry(data: bytes) -> TelemetryDatagram:
    """A received telemetry datagram, or a typed ``RbpError`` naming what was wrong."""
    _check_frame(data, TELEMETRY_MAGIC, TELEMETRY_SIZE, "telemetry")
    _, _, status, ack_seq, t_ms, x, y, yaw, vx, wz, battery_v = struct.unpack_from(TELEMETRY_FORMAT, data)
    t = TelemetryDatagram(status=status, ack_seq=ack_seq, t_ms=t_ms, x=x, y=y, yaw=yaw, vx=vx, wz=wz,
                          battery_v=battery_v)
    try:
        _check_telemetry(t)
    except BadValue as exc:
        raise BadValue(f"telemetry: {exc}") from None
    return t


def parse_addr(text: str, what: str = "address") -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) -> (host, port); ``ValueError`` naming ``what``.
    Port 0 is allowed here (a listener picks a free one); callers that send refuse it."""
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{what}: expected HOST:PORT, got {text!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"{what}: port {port!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"{what}: port {p} is out of range 0..65535")
    return host, p
