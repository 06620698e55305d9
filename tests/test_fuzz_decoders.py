"""Property-based fuzzing of every decoder (issue 6, part 3): random bytes, mutated valid
encodings and structurally wrong msgpack/JSON must give either a valid object that re-encodes
consistently or the module's own typed error -- never another exception type, never a hang.

Reproducible: ``derandomize=True`` and no example database. Regressions found by the fuzzers
are kept as plain tests at the end of each section.
"""
from __future__ import annotations

import io
import json
import math
import struct
import sys
import zipfile
import zlib
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).parent))
from test_protocol import SAMPLES  # noqa: E402  (one valid sample of every message type)

from agent.policy_file import PolicyFileError, load_policy, save_policy  # noqa: E402
from agent.policy_store import peek_header  # noqa: E402
from bench import legacy_codec as legacy  # noqa: E402  (the codec before msgspec)
from protocol import messages  # noqa: E402
from protocol.messages import (  # noqa: E402
    MESSAGE_TYPES, MalformedMessageError, MessageError, UnknownVersionError, WrongTypeError, decode, encode,
    try_decode,
)
from protocol.policy_record import (  # noqa: E402
    PolicyRecordError, decode_record, encode_record, header_of, make_record,
)
from robot_bridge import rbp  # noqa: E402
from robot_bridge.ros2 import cdr, rmw_zenoh  # noqa: E402

FUZZ = settings(database=None, derandomize=True, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# --- generic strategies ------------------------------------------------------------------------------
INT_EDGES = [0, 1, -1, 2**7, 2**8, 2**15, 2**16, 2**31 - 1, 2**31, 2**32, 2**53 + 1, 2**63 - 1, -(2**63), 2**64 - 1]
FLOAT_EDGES = [math.nan, math.inf, -math.inf, -0.0, 1e308, -1e308, 5e-324, 1e12 + 1, 3.2e38, 3.5e38]

scalars = st.one_of(
    st.none(), st.booleans(),
    st.integers(-(2**63), 2**64 - 1), st.sampled_from(INT_EDGES),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(FLOAT_EDGES),
    st.text(max_size=20), st.sampled_from(["", "va-1", "r1", "x" * 300, "\x00", "type", "ver"]),
    st.binary(max_size=20),
)
mp_values = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12,
)


@st.composite
def mutated(draw, data: bytes) -> bytes:
    """``data`` with a few random byte-level mutations."""
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "set", "truncate", "extend", "insert", "delete"]))
        if op in ("flip", "set", "delete", "insert") and not buf:
            op = "extend"
        if op == "flip":
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] = draw(st.sampled_from([0x00, 0xFF, 0x7F, 0x80, 0xC1, 0xDD, 0xDF, 0xDB, 0xC6, 0xCF]))
        elif op == "truncate":
            del buf[draw(st.integers(0, len(buf))):]
        elif op == "extend":
            buf += draw(st.binary(min_size=1, max_size=16))
        elif op == "insert":
            i = draw(st.integers(0, len(buf)))
            buf[i:i] = draw(st.binary(min_size=1, max_size=8))
        else:
            i = draw(st.integers(0, len(buf) - 1))
            del buf[i:i + draw(st.integers(1, 8))]
    return bytes(buf)


def _mutated_of(encodings: list[bytes]):
    return st.sampled_from(encodings).flatmap(mutated)


# --- protocol.messages -------------------------------------------------------------------------------
CLASSES = list(MESSAGE_TYPES.values())
WIRE = [encode(s) for s in SAMPLES]
MSG_ERRORS = (MalformedMessageError, UnknownVersionError, WrongTypeError)


def _check_message(cls, data) -> None:
    try:
        msg = decode(cls, data)
    except MSG_ERRORS as exc:
        assert type(exc) in MSG_ERRORS and str(exc), exc
        assert cls.TYPE in str(exc), f"error does not name the message type: {exc}"
        got, err = try_decode(cls, data)
        assert got is None and type(err) is type(exc)
        return
    assert type(msg) is cls
    again = decode(cls, encode(msg))
    assert again == msg and encode(again) == encode(msg)
    got, err = try_decode(cls, data)
    assert err is None and got == msg


def test_every_message_class_is_sampled():
    assert {type(s) for s in SAMPLES} == set(CLASSES)


@settings(FUZZ, max_examples=300)
@given(cls=st.sampled_from(CLASSES), data=st.binary(max_size=200))
def test_messages_random_bytes(cls, data):
    _check_message(cls, data)


@settings(FUZZ, max_examples=600)
@given(cls=st.sampled_from(CLASSES), data=_mutated_of(WIRE))
def test_messages_mutated_encodings(cls, data):
    _check_message(cls, data)


@st.composite
def wrong_structures(draw):
    """A valid message as a map, with a field replaced, deleted or added, or the envelope changed."""
    sample = draw(st.sampled_from(SAMPLES))
    body = msgpack.unpackb(encode(sample), raw=False)
    op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add", "nested", "wrap"]))
    keys = sorted(body)
    if op == "replace":
        body[draw(st.sampled_from(keys))] = draw(mp_values)
    elif op == "delete":
        del body[draw(st.sampled_from(keys))]
    elif op == "add":
        body[draw(st.text(max_size=10))] = draw(mp_values)
    elif op == "nested":  # reach inside list fields (GateReport.gates, Truth.cameras)
        lists = [k for k in keys if isinstance(body[k], list) and body[k]]
        if lists:
            item = body[draw(st.sampled_from(lists))][0]
            item[draw(st.sampled_from(sorted(item)))] = draw(mp_values)
        else:
            body["ver"] = draw(mp_values)
    else:
        return type(sample), msgpack.packb(draw(st.lists(st.just(body), min_size=0, max_size=2)), use_bin_type=True)
    return type(sample), msgpack.packb(body, use_bin_type=True)


@settings(FUZZ, max_examples=600)
@given(case=wrong_structures())
def test_messages_wrong_structures(case):
    cls, data = case
    _check_message(cls, data)


@pytest.mark.parametrize("data", [
    b"\x91" * 5000 + b"\xc0",  # arrays nested deeper than any stack
    b"\x81\xa1a" * 3000 + b"\xc0",  # maps nested deeper than any stack
    b"\xdd\xff\xff\xff\xff",  # array32 claiming 4 Gi items
    b"\xdf\xff\xff\xff\xff",  # map32 claiming 4 Gi pairs
    b"\xc6\xff\xff\xff\xff",  # bin32 claiming 4 GiB
    b"\xdb\xff\xff\xff\xff",  # str32 claiming 4 GiB
    b"\xc1",  # the never-used byte
    b"\xd4\x01\x00",  # an ext type
    b"\x82\xa4type\xa5Frame\xa4type\xa5Frame",  # duplicate keys
    b"\x81\x01\x02",  # int map key
])
@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_messages_hostile_shapes(cls, data):
    _check_message(cls, data)
    _same_verdict(cls, data)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_messages_huge_input_is_refused_fast(cls):
    data = b"\x00" * (cls.MAX_BYTES + 1)
    with pytest.raises(MalformedMessageError, match="exceeds the limit"):
        decode(cls, data)


@pytest.mark.parametrize("data", ["text", 12, None, [1, 2], bytearray(b"\x80"), memoryview(b"\x80")])
def test_try_decode_never_raises(data):
    for cls in CLASSES:
        got, err = try_decode(cls, data)
        assert got is None and isinstance(err, MessageError)


# --- the msgspec codec against the one it replaced ---------------------------------------------------
def _message_fields(msg) -> dict:
    """A message's fields as plain values, nested items as maps (comparable across the two codecs)."""
    return {n: tuple(_message_fields(x) for x in v) if isinstance(v, tuple) else v
            for n in type(msg).FIELDS for v in [getattr(msg, n)]}


def _same_verdict(cls, data) -> None:
    """The legacy codec (bench/legacy_codec.py, the decoder before msgspec) and today's agree: both
    accept with the same values, or both refuse with the same error class."""
    new, new_err = try_decode(cls, data)
    old, old_err = legacy.try_decode(legacy.MESSAGE_TYPES[cls.TYPE], data)
    assert (new_err is None) == (old_err is None), (data, new_err, old_err)
    if new_err is None:
        assert _message_fields(new) == _message_fields(old)
    else:
        assert type(new_err).__name__ == type(old_err).__name__, (data, new_err, old_err)


@settings(FUZZ, max_examples=400)
@given(cls=st.sampled_from(CLASSES), data=st.one_of(st.binary(max_size=200), _mutated_of(WIRE)))
def test_messages_same_verdict_as_the_legacy_codec_on_bytes(cls, data):
    _same_verdict(cls, data)


@settings(FUZZ, max_examples=400)
@given(case=wrong_structures())
def test_messages_same_verdict_as_the_legacy_codec_on_structures(case):
    _same_verdict(*case)


# --- protocol.policy_record (wire form) and agent.policy_store.peek_header -------------------------
def _rec(q=None, **kw):
    q = np.arange(6, dtype=float).reshape(2, 3) if q is None else q
    return make_record(q, "layout-A", created_unix=1.7e9, preset="paper", **kw)


REC = _rec()
REC_CHILD = _rec(np.full((3, 2), -0.5), parent=REC.policy_id, lineage=[REC.policy_id], episodes=5,
                 episodes_total=9, success=0.5, success_tests=10, camera_height_m=1.8, seed=2**64 - 1,
                 agent="va-1", version=3, notes={"scenario": "demo", "n": 3, "ok": True, "f": 0.25, "none": None})
RECORDS = [encode_record(REC), encode_record(REC_CHILD)]


def _check_record(data) -> None:
    peeked = peek_header(data)
    assert peeked is None or isinstance(peeked, dict)
    try:
        rec = decode_record(data)
    except PolicyRecordError as exc:
        assert str(exc), exc
        return
    assert decode_record(encode_record(rec)) == rec


@settings(FUZZ, max_examples=200)
@given(data=st.binary(max_size=300))
def test_record_random_bytes(data):
    _check_record(data)


@settings(FUZZ, max_examples=400)
@given(data=_mutated_of(RECORDS))
def test_record_mutated_encodings(data):
    _check_record(data)


BODY_VALUES = st.one_of(
    mp_values,
    st.just(zlib.compress(b"\x00" * 10**6)),  # a (small) zlib bomb
    st.just(zlib.compress(b"\x00" * 48)[:-3]),  # truncated
    st.just(zlib.compress(b"\x00" * 48) + b"x"),  # stray byte
    st.just(zlib.compress(struct.pack("<6d", *[math.nan] * 6))),  # not finite
    st.just(zlib.compress(b"\x00" * 47)),  # short
)
SHAPE_VALUES = st.one_of(
    mp_values,
    st.lists(st.sampled_from(INT_EDGES + [True, 2.0, -3]), min_size=0, max_size=3),
)


@st.composite
def wrong_record_structures(draw):
    body = msgpack.unpackb(draw(st.sampled_from(RECORDS)), raw=False)
    for _ in range(draw(st.integers(1, 2))):
        op = draw(st.sampled_from(["field", "field", "body", "shape", "delete", "add", "notes", "lineage"]))
        if op == "field":
            body[draw(st.sampled_from(sorted(body)))] = draw(mp_values)
        elif op == "body":
            body["body"] = draw(BODY_VALUES)
        elif op == "shape":
            body["shape"] = draw(SHAPE_VALUES)
        elif op == "delete":
            body.pop(draw(st.sampled_from(sorted(body))), None)
        elif op == "add":
            body[draw(st.text(max_size=10))] = draw(mp_values)
        elif op == "notes":
            body["notes"] = draw(st.dictionaries(st.text(max_size=5), mp_values, max_size=3))
        else:
            body["lineage"] = draw(st.lists(st.sampled_from([REC.policy_id, "sha256:x", 7]), max_size=3))
    return msgpack.packb(body, use_bin_type=True)


@settings(FUZZ, max_examples=500)
@given(data=wrong_record_structures())
def test_record_wrong_structures(data):
    _check_record(data)


def test_record_huge_input_is_refused_fast():
    with pytest.raises(PolicyRecordError, match="exceeds the limit"):
        decode_record(b"\x00" * 100, max_bytes=99)
    assert peek_header(b"\x80" * 100, max_bytes=99) is None
    big = msgpack.unpackb(RECORDS[0], raw=False)
    big["shape"] = [2**32, 2**32]
    with pytest.raises(PolicyRecordError, match="exceeds the limit"):
        decode_record(msgpack.packb(big, use_bin_type=True))


# --- agent.policy_file.load_policy -------------------------------------------------------------------
@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz_policy")
    save_policy(d / "good.npz", REC_CHILD)
    return d


def _npz(members: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, blob in members.items():
            zf.writestr(name, blob)
    return out.getvalue()


def _npy(array) -> bytes:
    out = io.BytesIO()
    np.save(out, array, allow_pickle=False)
    return out.getvalue()


def _check_policy_file(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    try:
        rec = load_policy(path)
    except PolicyFileError as exc:
        assert str(path) in str(exc), f"error does not name the file: {exc}"
        return
    assert rec == REC_CHILD or decode_record(encode_record(rec)) == rec


@settings(FUZZ, max_examples=150)
@given(data=st.one_of(st.binary(max_size=300), st.builds(lambda b: b"PK\x03\x04" + b, st.binary(max_size=200))))
def test_policy_file_random_bytes(policy_dir, data):
    _check_policy_file(policy_dir / "random.npz", data)


@settings(FUZZ, max_examples=250)
@given(data=st.data())
def test_policy_file_mutated(policy_dir, data):
    good = (policy_dir / "good.npz").read_bytes()
    _check_policy_file(policy_dir / "mutated.npz", data.draw(mutated(good)))


json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=True),
              st.text(max_size=10)),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8,
)


@st.composite
def wrong_policy_files(draw):
    header = json.loads(json.dumps(header_of(REC_CHILD)))
    op = draw(st.sampled_from(["field", "delete", "meta_bytes", "q", "deep"]))
    q_blob = _npy(REC_CHILD.q)
    meta = json.dumps(header).encode()
    if op == "field":
        header[draw(st.sampled_from(sorted(header)))] = draw(json_values)
        meta = json.dumps(header).encode()
    elif op == "delete":
        del header[draw(st.sampled_from(sorted(header)))]
        meta = json.dumps(header).encode()
    elif op == "meta_bytes":
        meta = draw(mutated(meta))
    elif op == "deep":
        meta = b"[" * draw(st.integers(1000, 100000)) + b"]" * 3
    else:
        q_blob = _npy(draw(st.sampled_from([
            np.zeros((2, 2)), np.zeros((3, 2), dtype=np.float32), np.zeros(6), np.zeros((0, 2)),
            np.full((3, 2), np.inf), np.zeros((3, 2, 1)), np.asfortranarray(REC_CHILD.q),
        ])))
    members = {"q.npy": q_blob, "meta.npy": _npy(np.frombuffer(meta, dtype=np.uint8))}
    if draw(st.booleans()) and op == "field":
        members[draw(st.sampled_from(["extra.npy", "q.npy "]))] = b""
    return _npz(members)


@settings(FUZZ, max_examples=200)
@given(data=wrong_policy_files())
def test_policy_file_wrong_structures(policy_dir, data):
    _check_policy_file(policy_dir / "structure.npz", data)


# --- robot_bridge.rbp --------------------------------------------------------------------------------
CMD = rbp.encode_command(rbp.CommandDatagram(seq=7, flags=rbp.ENABLE, ttl_ms=300, vx=0.25, vy=0.0, wz=-1.0))
TEL = rbp.encode_telemetry(rbp.TelemetryDatagram(status=0, ack_seq=7, t_ms=1234, x=1.0, y=2.0, yaw=0.5,
                                                 vx=0.1, wz=0.2, battery_v=12.0))


def _resign(data: bytes) -> bytes:
    """Recompute the CRC of a full-size datagram so the mutation reaches the value checks."""
    if len(data) in (rbp.COMMAND_SIZE, rbp.TELEMETRY_SIZE):
        return data[:-4] + struct.pack("<I", rbp.crc32(data[:-4]))
    return data


def _fields(obj) -> tuple:  # NaN-aware comparable form
    return tuple(struct.pack("<d", v) if isinstance(v, float) else v for v in vars(obj).values())


def _check_rbp(data: bytes) -> None:
    for decode_, encode_ in ((rbp.decode_command, rbp.encode_command), (rbp.decode_telemetry, rbp.encode_telemetry)):
        try:
            obj = decode_(data)
        except rbp.RbpError as exc:
            assert exc.reason in rbp.REASONS and str(exc), exc
            continue
        assert _fields(decode_(encode_(obj))) == _fields(obj)


@settings(FUZZ, max_examples=300)
@given(data=st.one_of(st.binary(max_size=60), st.binary(min_size=28, max_size=28), st.binary(min_size=40, max_size=40),
                      _mutated_of([CMD, TEL]), _mutated_of([CMD, TEL]).map(_resign),
                      st.tuples(st.sampled_from([CMD, TEL]), st.binary(min_size=1, max_size=40)).map(
                          lambda t: _resign(t[0][:3] + t[1][:len(t[0]) - 7] + t[0][3 + len(t[1][:len(t[0]) - 7]):]))))
def test_rbp_decoders(data):
    _check_rbp(data)


# --- robot_bridge.ros2.cdr ---------------------------------------------------------------------------
TWIST = cdr.encode_twist(cdr.Twist((0.5, 0.0, 0.0), (0.0, 0.0, -1.0)))
STAMPED = cdr.encode_twist_stamped(cdr.TwistStamped(1_700_000_000_123_456_789, "base_link", cdr.Twist.planar(0.2, 0.1)))
ODOM = cdr.encode_odometry(cdr.Odometry(1_700_000_000_000_000_001, "odom", "base_link", 1.0, -2.0, 0.3, 0.2, -0.1))
CDR_DECODERS = [(cdr.decode_twist, cdr.encode_twist), (cdr.decode_twist_stamped, cdr.encode_twist_stamped),
                (cdr.decode_odometry, cdr.encode_odometry)]


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b or math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)


def _check_cdr(data: bytes) -> None:
    for decode_, encode_ in CDR_DECODERS:
        try:
            obj = decode_(data)
        except cdr.CdrError as exc:
            assert str(exc), exc
            continue
        again = decode_(encode_(obj))
        if isinstance(obj, cdr.Odometry):  # yaw goes through a quaternion: compare approximately
            assert (again.stamp_ns, again.frame_id, again.child_frame_id) == (obj.stamp_ns, obj.frame_id,
                                                                              obj.child_frame_id)
            for name in ("x", "y", "vx", "wz"):
                assert _same(getattr(again, name), getattr(obj, name))
        else:
            assert repr(again) == repr(obj)


def _cdr_string_field(prefix: bytes, n: int, payload: bytes, rest: bytes) -> bytes:
    return prefix + struct.pack("<I", n) + payload + rest


@settings(FUZZ, max_examples=400)
@given(data=st.one_of(
    st.binary(max_size=120), _mutated_of([TWIST, STAMPED, ODOM]),
    st.builds(lambda h, body: h + body, st.sampled_from([cdr.HEADER_LE, cdr.HEADER_BE, b"\x00\x01", b"\x00\x02\x00\x00"]),
              st.binary(max_size=400)),
    # a stamp, then a string of random length and contents, then the rest of a TwistStamped
    st.builds(lambda n, p: _cdr_string_field(STAMPED[:12], n, p, STAMPED[26:]),
              st.sampled_from([0, 1, 2, 9, 10, 11, 2**31, 2**32 - 1]), st.binary(max_size=12)),
))
def test_cdr_decoders(data):
    _check_cdr(data)


def test_cdr_string_with_inner_nul_is_refused():
    # Found while writing test_cdr_decoders (its round-trip check): "a\0b" decoded to a frame_id that encode_twist_stamped refuses
    # (a ROS string cannot hold NUL), so a decoded message did not re-encode.
    data = STAMPED[:12] + struct.pack("<I", 4) + b"a\x00b\x00" + b"\x00" * 48
    with pytest.raises(cdr.CdrStringError, match="NUL"):
        cdr.decode_twist_stamped(data)


# --- robot_bridge.ros2.rmw_zenoh ---------------------------------------------------------------------
TT = rmw_zenoh.TopicType(rmw_zenoh.TWIST, "RIHS01_" + "0" * 64)
TOKENS = [rmw_zenoh.node_token(0, "zid1", 3, "/", "bridge"),
          rmw_zenoh.entity_token("MS", 0, "zid1", 3, 4, "/robot1", "bridge", "/robot1/cmd_vel", TT)]

token_text = st.text(alphabet=st.sampled_from("/%@ros2_lvNMPSC0123456789²١٣ab\x00 "), max_size=80)


def _check_token(key) -> None:
    try:
        ent = rmw_zenoh.parse_token(key)
    except rmw_zenoh.TokenError as exc:
        assert str(exc), exc
        return
    assert isinstance(ent.domain_id, int) and ent.domain_id >= 0
    assert ent.kind in rmw_zenoh.ENTITY_KINDS


@settings(FUZZ, max_examples=400)
@given(key=st.one_of(
    st.text(max_size=60), token_text,
    st.builds(lambda t, s: "@ros2_lv/" + s + t[t.index("/", 9):], st.sampled_from(TOKENS),
              st.text(max_size=6)),
    st.builds(lambda t, i, s: "/".join(p if j != i else s for j, p in enumerate(t.split("/"))),
              st.sampled_from(TOKENS), st.integers(0, 12), st.text(max_size=6)),
    st.builds(lambda t, extra: t + extra, st.sampled_from(TOKENS), st.sampled_from(["/", "/x", "/x/y/z/w", "//"])),
))
def test_parse_token(key):
    _check_token(key)


@pytest.mark.parametrize("domain", ["²", "١", "9" * 5000, "+1", "-1", " 1", "1_0"])
def test_parse_token_domain_not_ascii_digits(domain):
    # Found by test_parse_token: "²".isdigit() is True but int("²") raises a plain ValueError;
    # a 5000-digit domain made int() raise ValueError (int max str digits). Both now TokenError.
    key = f"@ros2_lv/{domain}/zid1/3/3/NN/%/%/bridge"
    with pytest.raises(rmw_zenoh.TokenError, match="domain"):
        rmw_zenoh.parse_token(key)


ATT = rmw_zenoh.attachment(1, 1_700_000_000_000_000_000, bytes(range(16)))


@settings(FUZZ, max_examples=200)
@given(data=st.one_of(st.binary(max_size=40), st.binary(min_size=33, max_size=33), _mutated_of([ATT])))
def test_parse_attachment(data):
    try:
        seq, ts, gid = rmw_zenoh.parse_attachment(data)
    except ValueError as exc:
        assert type(exc) is ValueError and "attachment" in str(exc)
        return
    assert rmw_zenoh.attachment(seq, ts, gid) == data


def test_messages_module_declares_the_errors():
    assert issubclass(MalformedMessageError, messages.MessageError)
