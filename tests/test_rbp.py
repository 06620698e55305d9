"""RBP/1 datagrams (``robot_bridge/rbp.py``): golden bytes written out field by field from the spec,
a CRC checked against an independent bitwise CRC-32, round trips, every typed error, and the
32-bit wrap-around ordering of sequence numbers (property tests)."""
from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from robot_bridge import rbp


def crc32_reference(data: bytes) -> int:
    """CRC-32/ISO-HDLC bit by bit (reflected polynomial 0xEDB88320, init and final XOR 0xFFFFFFFF):
    what a firmware author without zlib writes."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", crc32_reference(body))


# --- golden -------------------------------------------------------------------------------------------
def test_crc_is_the_standard_crc32():
    assert rbp.crc32(b"123456789") == crc32_reference(b"123456789") == 0xCBF43926


def test_command_golden_bytes():
    data = rbp.encode_command(rbp.CommandDatagram(seq=1, flags=rbp.ENABLE, ttl_ms=300, vx=0.5, vy=0.0, wz=-1.25))
    body = bytes.fromhex(
        "5242"       # magic "RB"
        "01"         # version 1
        "01"         # flags: ENABLE
        "01000000"   # seq 1, u32 LE
        "2c01"       # ttl_ms 300 = 0x012c, u16 LE
        "0000"       # reserved
        "0000003f"   # vx 0.5 = 0x3f000000, f32 LE
        "00000000"   # vy 0.0
        "0000a0bf")  # wz -1.25 = 0xbfa00000
    assert len(data) == rbp.COMMAND_SIZE == 28
    assert data[:24] == body
    assert crc32_reference(body) == 0x2B33FBCC
    assert data[24:] == bytes.fromhex("ccfb332b")  # the CRC, u32 LE
    assert data == struct.pack("<2sBBIHHfff", b"RB", 1, 1, 1, 300, 0, 0.5, 0.0, -1.25) + struct.pack("<I", 0x2B33FBCC)


def test_telemetry_golden_bytes():
    t = rbp.TelemetryDatagram(status=rbp.WATCHDOG_STOPPED, ack_seq=0x01020304, t_ms=1000, x=1.0, y=-2.0,
                              yaw=0.5, vx=0.25, wz=0.0, battery_v=12.5)
    data = rbp.encode_telemetry(t)
    body = bytes.fromhex(
        "5254"       # magic "RT"
        "01"         # version 1
        "02"         # status: WATCHDOG_STOPPED
        "04030201"   # ack_seq 0x01020304
        "e8030000"   # t_ms 1000
        "0000803f"   # x 1.0
        "000000c0"   # y -2.0
        "0000003f"   # yaw 0.5
        "0000803e"   # vx 0.25
        "00000000"   # wz 0.0
        "00004841")  # battery 12.5 V
    assert len(data) == rbp.TELEMETRY_SIZE == 40
    assert data == with_crc(body)
    assert data[36:] == bytes.fromhex("fbd0e444")
    assert rbp.decode_telemetry(data) == t


# --- round trips --------------------------------------------------------------------------------------
finite32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


@given(flags=st.integers(0, 7), seq=st.integers(1, 2**32 - 1), ttl=st.integers(1, 65535),
       vx=finite32, vy=finite32, wz=finite32)
def test_command_round_trip(flags, seq, ttl, vx, vy, wz):
    c = rbp.CommandDatagram(seq=seq, flags=flags, ttl_ms=ttl, vx=vx, vy=vy, wz=wz)
    data = rbp.encode_command(c)
    assert len(data) == 28 and struct.unpack("<I", data[24:])[0] == crc32_reference(data[:24])
    assert rbp.decode_command(data) == c
    assert (c.enable, c.estop, c.clear_estop) == (bool(flags & 1), bool(flags & 2), bool(flags & 4))


@given(status=st.integers(0, 7), ack=st.integers(0, 2**32 - 1), t_ms=st.integers(0, 2**32 - 1),
       values=st.lists(st.floats(width=32, allow_infinity=False), min_size=6, max_size=6))
def test_telemetry_round_trip_nan_means_unknown(status, ack, t_ms, values):
    t = rbp.TelemetryDatagram(status, ack, t_ms, *values)
    back = rbp.decode_telemetry(rbp.encode_telemetry(t))
    assert (back.status, back.ack_seq, back.t_ms) == (status, ack, t_ms)
    got = (back.x, back.y, back.yaw, back.vx, back.wz, back.battery_v)
    assert all(math.isnan(a) and math.isnan(b) or a == b for a, b in zip(got, values))


def test_velocities_travel_as_float32():
    c = rbp.decode_command(rbp.encode_command(rbp.CommandDatagram(seq=7, vx=0.1, wz=0.3)))
    assert c.vx == f32(0.1) != 0.1 and c.wz == f32(0.3)


# --- typed errors -------------------------------------------------------------------------------------
GOOD = rbp.encode_command(rbp.CommandDatagram(seq=5, flags=rbp.ENABLE, ttl_ms=300, vx=0.2, wz=0.1))
GOOD_T = rbp.encode_telemetry(rbp.TelemetryDatagram(status=0, ack_seq=5, t_ms=1))


@pytest.mark.parametrize("data, error, words", [
    (b"", rbp.BadLength, "0 bytes, expected 28"),
    (b"RB", rbp.BadLength, "2 bytes"),
    (GOOD[:27], rbp.BadLength, "27 bytes, expected 28"),
    (GOOD + b"\x00", rbp.BadLength, "29 bytes"),
    (b"XB" + GOOD[2:], rbp.BadMagic, "magic b'XB'"),
    (GOOD_T[:28], rbp.BadMagic, "expected b'RB'"),  # a telemetry datagram is not a command
    (GOOD[:2] + b"\x02" + GOOD[3:], rbp.BadVersion, "version 2"),
    (GOOD[:2] + b"\x02" + GOOD[3:] + b"more", rbp.BadVersion, "version 2"),  # a future, longer version
    (GOOD[:12] + bytes([GOOD[12] ^ 0x01]) + GOOD[13:], rbp.BadCrc, "CRC 0x"),
    (GOOD[:24] + bytes(4), rbp.BadCrc, "CRC 0x00000000"),
    (with_crc(struct.pack("<2sBBIHHfff", b"RB", 1, 0x09, 5, 300, 0, 0, 0, 0)), rbp.BadValue, "reserved bits 0x08"),
    (with_crc(struct.pack("<2sBBIHHfff", b"RB", 1, 1, 0, 300, 0, 0, 0, 0)), rbp.BadValue, "seq 0"),
    (with_crc(struct.pack("<2sBBIHHfff", b"RB", 1, 1, 5, 0, 0, 0, 0, 0)), rbp.BadValue, "ttl_ms 0"),
    (with_crc(struct.pack("<2sBBIHHfff", b"RB", 1, 1, 5, 300, 0, math.nan, 0, 0)), rbp.BadValue, "vx is not finite"),
    (with_crc(struct.pack("<2sBBIHHfff", b"RB", 1, 1, 5, 300, 0, 0, 0, math.inf)), rbp.BadValue, "wz is not finite"),
])
def test_command_errors_are_typed_and_name_what_was_wrong(data, error, words):
    with pytest.raises(error) as exc:
        rbp.decode_command(data)
    assert words in str(exc.value) and str(exc.value).startswith("command: ")
    assert isinstance(exc.value, rbp.RbpError) and isinstance(exc.value, ValueError)
    assert exc.value.reason in rbp.REASONS and exc.value.reason == error.reason


def test_reserved_field_is_ignored_on_receipt():
    data = with_crc(struct.pack("<2sBBIHHfff", b"RB", 1, 1, 5, 300, 0xBEEF, 0.5, 0, 0))
    assert rbp.decode_command(data) == rbp.CommandDatagram(seq=5, flags=1, ttl_ms=300, vx=0.5)


@pytest.mark.parametrize("data, error, words", [
    (GOOD_T[:39], rbp.BadLength, "39 bytes, expected 40"),
    (GOOD, rbp.BadMagic, "magic b'RB', expected b'RT'"),
    (GOOD_T[:2] + b"\x00" + GOOD_T[3:], rbp.BadVersion, "version 0"),
    (GOOD_T[:20] + b"\xff" + GOOD_T[21:], rbp.BadCrc, "CRC"),
    (with_crc(struct.pack("<2sBBII6f", b"RT", 1, 0x10, 1, 1, 0, 0, 0, 0, 0, 0)), rbp.BadValue, "reserved bits 0x10"),
    (with_crc(struct.pack("<2sBBII6f", b"RT", 1, 0, 1, 1, 0, 0, 0, 0, 0, -math.inf)), rbp.BadValue,
     "battery_v is infinite"),
])
def test_telemetry_errors(data, error, words):
    with pytest.raises(error) as exc:
        rbp.decode_telemetry(data)
    assert words in str(exc.value) and str(exc.value).startswith("telemetry: ")


@given(pos=st.integers(0, 27), bit=st.integers(0, 7))
def test_every_single_bit_flip_is_caught(pos, bit):
    data = bytearray(GOOD)
    data[pos] ^= 1 << bit
    with pytest.raises(rbp.RbpError) as exc:
        rbp.decode_command(bytes(data))
    expected = {0: "magic", 1: "magic", 2: "version"}.get(pos, "crc")
    assert exc.value.reason == expected


@pytest.mark.parametrize("kwargs, words", [
    (dict(seq=0), "seq 0"), (dict(seq=2**32), "seq must be"), (dict(seq=1, ttl_ms=0), "ttl_ms 0"),
    (dict(seq=1, ttl_ms=70000), "ttl_ms must be"), (dict(seq=1, flags=8), "reserved bits"),
    (dict(seq=1, flags=256), "flags must be"), (dict(seq=1, vx=math.nan), "vx is not finite"),
    (dict(seq=1, wz=1e39), "cannot pack"), (dict(seq=True), "seq must be"),
])
def test_encode_refuses_what_a_robot_would_drop(kwargs, words):
    with pytest.raises(rbp.BadValue, match=words.replace("(", r"\(")):
        rbp.encode_command(rbp.CommandDatagram(**kwargs))


# --- sequence numbers ---------------------------------------------------------------------------------
u32 = st.integers(0, 2**32 - 1)


def test_seq_newer_examples():
    assert rbp.seq_newer(2, 1) and not rbp.seq_newer(1, 2) and not rbp.seq_newer(7, 7)
    assert rbp.seq_newer(0, 0xFFFFFFFF) and rbp.seq_newer(2, 0xFFFFFFFE)
    assert not rbp.seq_newer(0xFFFFFFFF, 3)
    assert rbp.seq_newer(2**31 - 1, 0) and not rbp.seq_newer(2**31, 0) and not rbp.seq_newer(0, 2**31)


@given(a=u32, k=st.integers(1, 2**31 - 1))
def test_seq_newer_within_half_the_space_ahead(a, k):
    b = (a + k) % 2**32
    assert rbp.seq_newer(b, a) and not rbp.seq_newer(a, b)


@given(a=u32, b=u32)
def test_seq_newer_is_a_strict_order_locally(a, b):
    d = (a - b) % 2**32
    if d in (0, 2**31):
        assert not rbp.seq_newer(a, b) and not rbp.seq_newer(b, a)
    else:
        assert rbp.seq_newer(a, b) != rbp.seq_newer(b, a)


@given(s=st.integers(1, 2**32 - 1), n=st.integers(1, 50))
def test_next_seq_is_always_newer_and_never_0_or_1(s, n):
    seq = s
    for _ in range(n):
        nxt = rbp.next_seq(seq)
        assert rbp.seq_newer(nxt, seq) and nxt not in (0, 1) and nxt < 2**32
        seq = nxt
    assert rbp.next_seq(0xFFFFFFFF) == 2


def test_parse_addr():
    assert rbp.parse_addr("127.0.0.1:9000") == ("127.0.0.1", 9000)
    assert rbp.parse_addr("[::1]:0") == ("::1", 0)
    assert rbp.parse_addr("robot.local:1") == ("robot.local", 1)
    for bad, words in (("9000", "HOST:PORT"), (":9000", "HOST:PORT"), ("h:x", "not a number"), ("h:70000", "out of range")):
        with pytest.raises(ValueError, match=words):
            rbp.parse_addr(bad, "--robot-addr")
