"""The wire contract (protocol/keys.py, protocol/messages.py) and its document.

Organised by what each part proves:

* round trips: every message type in MESSAGE_TYPES, hand-written samples and hypothesis-built ones;
* strict decoding: every mutation of a valid payload is refused with the right typed error, naming
  the field; random bytes and random msgpack values never raise anything but a MessageError;
* construction: an invalid message cannot be built in Python, so what encodes decodes;
* golden bytes: what the first (msgpack-python) encoder wrote still decodes to the same values;
* keys: every builder's exact key expression, refusal of hostile ids, exact-shape parsers;
* the document: protocol/README.md's field tables agree with the code.
"""
from __future__ import annotations

import array
import copy
import enum
import math
import pickle
import re
from pathlib import Path

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import keys, messages
from protocol.messages import (
    MESSAGE_TYPES,
    AgentStatus,
    CameraTruth,
    Command,
    Detection,
    EStop,
    F,
    Forwarded,
    Frame,
    Gate,
    GateReport,
    Goal,
    GoalStatus,
    LeaseReply,
    LeaseRequest,
    LeaseState,
    MalformedMessageError,
    MessageError,
    SimControl,
    Truth,
    UnknownVersionError,
    WheelCommand,
    WrongTypeError,
    decode,
    encode,
    replace,
    try_decode,
)

README = Path(__file__).resolve().parents[1] / "protocol" / "README.md"
NESTED = (Gate, CameraTruth)
PID = "sha256:" + "0123456789abcdef" * 4

# --- samples: every type, every optional field both set and None, nested lists empty and full ---
GATE_A = Gate(peer="va-2", u=600.25, v=240.5, peer_u=12.0, peer_v=250.125, zone=4, peer_zone=3, samples=17)
GATE_B = Gate(peer="va_3", u=0.1, v=1 / 3, peer_u=-5.0, peer_v=1e4, zone=0, peer_zone=0, samples=1)
CAM_A = CameraTruth(camera="cam-1", visible=True, u=320.1, v=-0.5, heading=-math.pi)
CAM_B = CameraTruth(camera="cam-2", visible=False, u=0.0, v=0.0, heading=math.pi)

SAMPLES: list = [
    Frame(camera="cam-1", seq=7, t=12.5, width=4, height=2, encoding="bgr8", data=bytes(range(24))),
    Frame(camera="cam-2", seq=0, t=0.0, width=640, height=480, encoding="jpeg", data=b"\xff\xd8\xff\xe0jfif"),
    Detection(agent="va-1", robot="r1", seq=3, frame_seq=41, t=1.1, seen=True, u=320.5, v=100.25,
              heading=-2.5, confidence=0.875, radius_px=120.0, zone=3),
    Detection(agent="va-1", robot="r1", seq=4, frame_seq=42, t=1.2, seen=False),
    GateReport(agent="va-1", t=33.3, gates=(GATE_A, GATE_B)),
    GateReport(agent="va-1", t=0.0),
    LeaseRequest(robot="r1", agent="va-1", op="claim"),
    LeaseRequest(robot="r1", agent="va-1", op="renew", epoch=3),
    LeaseRequest(robot="r1", agent="va-1", op="release", epoch=3, reason="done"),
    LeaseRequest(robot="r1", agent="va-1", op="handoff", epoch=3, successor="va-2", reason="gate va-2"),
    LeaseReply(robot="r1", ok=True, epoch=4, holder="va-1", reason="granted", lease_s=1.5),
    LeaseReply(robot="r1", ok=False, epoch=4, holder=None, reason="e-stop latched", lease_s=0.0),
    LeaseState(robot="r1", epoch=4, holder="va-1", cause="claim", estop=False, t_wall=1.7e9 + 0.1,
               accepted=10, fenced=2, stale=1, moving=True),
    LeaseState(robot="r1", epoch=0, holder=None, cause="start", estop=False, t_wall=1.7e9),
    Command(robot="r1", agent="va-1", epoch=4, seq=99, v=0.3, w=-1.1, t_wall=1.7e9 + 0.2, rx_wall=1.7e9 + 0.19),
    Forwarded(robot="r1", agent="va-1", epoch=4, seq=99, v_req=0.3, w_req=-1.1, t_wall=1.7e9, latency_s=-0.001),
    EStop(robot="r1", engage=True, by="operator", reason="button"),
    EStop(robot="r1", engage=False, by="operator"),
    WheelCommand(robot="r1", seq=5, v=0.1, w=0.2, t_wall=1.7e9),
    Truth(robot="r1", t=5.5, x=1.25, y=-3.5, yaw=0.7, v=0.2, w=0.0, collided=False, rescues=2,
          cameras=(CAM_A, CAM_B)),
    Truth(robot="r1", t=5.5, x=0.0, y=0.0, yaw=0.0, v=0.0, w=0.0, collided=True, rescues=0),
    SimControl(robot="r1", op="place", x=1.0, y=2.0, yaw=-0.5),
    Goal(robot="r1", goal_id="g-1", agent="va-3", u=400.0, v=300.0, t_wall=1.7e9),
    GoalStatus(robot="r1", goal_id="g-1", agent="va-1", state="handover", next_agent="va-2", t_wall=1.7e9,
               detail="towards gate va-2"),
    GoalStatus(robot="r1", goal_id="g-1", agent="va-3", state="reached", next_agent=None, t_wall=1.7e9),
    AgentStatus(agent="va-1", robot="r1", t_wall=1.7e9, mode="route", sees_robot=True, holder=True, epoch=4,
                policy_id=PID, policy_version=3, policy_origin="va-2", episodes=1200,
                success_window=0.95, mission=17, frames=5000, frames_dropped=3, detect_ms=2.5, peers=2,
                gates=1, rejected=0, adopted_after_s=0.4, goal_id="g-1", goal_age_s=12.5),
    AgentStatus(agent="va-1", robot="r1", t_wall=1.7e9, mode="starting", sees_robot=False, holder=False, epoch=0,
                policy_id=None, policy_version=0, policy_origin=None, episodes=0, success_window=0.0,
                mission=-1, frames=0, frames_dropped=0, detect_ms=0.0, peers=0, gates=0, rejected=0),
]
# The schema version of each type (protocol/README.md, "Versioning"): a change of one is deliberate.
VERSIONS = {t: 1 for t in MESSAGE_TYPES} | {"goal_status": 2, "agent_status": 2, "truth": 2, "lease_state": 2}
SAMPLE_OF = {}
for _s in SAMPLES:
    SAMPLE_OF.setdefault(type(_s), _s)


def _sid(m) -> str:
    return f"{m.TYPE}-{SAMPLES.index(m)}"


def _plain(msg) -> dict:
    """The unpacked wire map of a message (what a peer's decoder sees)."""
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True, use_single_float=False)


# --- round trips -----------------------------------------------------------------------------------
def test_samples_cover_every_message_type():
    assert set(SAMPLE_OF) == set(MESSAGE_TYPES.values())
    assert all(MESSAGE_TYPES[c.TYPE] is c for c in MESSAGE_TYPES.values())


@pytest.mark.parametrize("cls", [*MESSAGE_TYPES.values(), *NESTED], ids=lambda c: c.__name__)
def test_fields_are_read_from_the_annotations_and_all_required_on_the_wire(cls):
    # One declaration: FIELDS is read back from the Struct's annotations, in wire order, after the
    # envelope's ver; msgspec sees no default, so no key may be left out on the wire.
    envelope = ("ver",) if cls in MESSAGE_TYPES.values() else ()
    assert cls.__struct_fields__ == (*envelope, *cls.FIELDS)
    assert cls.__struct_defaults__ == ()
    info = msgspec.inspect.type_info(cls)
    assert all(f.required for f in info.fields)
    assert info.forbid_unknown_fields and (info.tag_field, info.tag) == (
        ("type", cls.TYPE) if envelope else (None, None))


def test_python_defaults_are_kept_for_building_messages():
    det = Detection(agent="va-1", robot="r1", seq=1, frame_seq=2, t=0.5, seen=False)
    assert (det.u, det.v, det.heading, det.confidence, det.radius_px, det.zone) == (0.0, 0.0, 0.0, 0.0, 0.0, -1)
    assert LeaseRequest(robot="r1", agent="va-1", op="claim") == LeaseRequest(
        robot="r1", agent="va-1", op="claim", epoch=0, successor=None, reason="")
    assert GateReport(agent="a", t=0.0).gates == () and det.ver == Detection.VERSION == 1
    with pytest.raises(TypeError, match="missing required argument.*seen"):
        Detection(agent="va-1", robot="r1", seq=1, frame_seq=2, t=0.5)
    with pytest.raises(TypeError, match="unexpected keyword argument 'colour'"):
        Detection(agent="va-1", robot="r1", seq=1, frame_seq=2, t=0.5, seen=False, colour="red")
    with pytest.raises(TypeError, match="unexpected keyword argument 'ver'"):  # the class sets it
        Detection(agent="va-1", robot="r1", seq=1, frame_seq=2, t=0.5, seen=False, ver=2)
    assert Gate("va-2", 1.0, 2.0, 3.0, 4.0, 1, 2, 3) == Gate(peer="va-2", u=1.0, v=2.0, peer_u=3.0, peer_v=4.0,
                                                              zone=1, peer_zone=2, samples=3)


@pytest.mark.parametrize("msg", SAMPLES, ids=_sid)
def test_round_trip(msg):
    data = encode(msg)
    back = decode(type(msg), data)
    assert back == msg
    assert encode(back) == data
    wire = _plain(msg)
    assert wire["type"] == msg.TYPE and wire["ver"] == msg.VERSION == VERSIONS[msg.TYPE]
    assert set(wire) == {"type", "ver", *type(msg).FIELDS}
    assert len(data) <= type(msg).MAX_BYTES


@pytest.mark.parametrize("msg", SAMPLES, ids=_sid)
def test_try_decode_returns_message_and_no_error(msg):
    back, err = try_decode(type(msg), encode(msg))
    assert err is None and back == msg


def test_optional_none_is_nil_and_nested_lists_are_arrays_of_maps():
    wire = _plain(SAMPLES[11])  # LeaseReply holder None
    assert "holder" in wire and wire["holder"] is None
    status = _plain(SAMPLES[-1])
    assert status["policy_id"] is None and status["goal_id"] is None and status["policy_origin"] is None
    gates = _plain(SAMPLES[4])["gates"]
    assert isinstance(gates, list) and len(gates) == 2
    assert gates[0] == {f: getattr(GATE_A, f) for f in Gate.FIELDS}  # nested: no envelope keys
    assert _plain(SAMPLES[5])["gates"] == []
    assert [c["camera"] for c in _plain(SAMPLES[19])["cameras"]] == ["cam-1", "cam-2"]


def test_floats_are_float64_and_bytes_are_bin_on_the_wire():
    data = encode(SAMPLES[0])
    # bin 8 marker 0xc4 then the length, then the raw bytes; a str (0xa0-0xbf, 0xd9) would not do
    assert b"\xc4\x18" + bytes(range(24)) in data
    det = encode(SAMPLES[2])
    assert b"\xcb" + msgpack.packb(0.875)[1:] in det  # float64 marker 0xcb, not float32 0xca
    assert decode(GateReport, encode(SAMPLES[4])).gates[1].v == 1 / 3  # float32 would round it
    # ints in float fields are stored as floats, so the wire form is float64 either way
    assert encode(Detection(agent="a", robot="r", seq=0, frame_seq=0, t=2, seen=True, u=3)) == encode(
        Detection(agent="a", robot="r", seq=0, frame_seq=0, t=2.0, seen=True, u=3.0))


def test_int_in_float_field_decodes_as_float():
    wire = _plain(SAMPLES[2])
    wire["u"] = 321
    msg = decode(Detection, _pack(wire))
    assert msg.u == 321.0 and type(msg.u) is float


def test_list_given_as_python_list_is_stored_as_tuple():
    rep = GateReport(agent="va-1", t=1.0, gates=[GATE_A])
    assert rep.gates == (GATE_A,)
    assert decode(GateReport, encode(rep)) == rep


def test_limits_full_size_messages_still_decode():
    gates = tuple(replace(GATE_A, peer=f"{i:02d}" + "p" * 62) for i in range(64))
    big = GateReport(agent="a" * 64, t=1e12, gates=gates)
    assert decode(GateReport, encode(big)) == big
    cams = tuple(replace(CAM_A, camera=f"{i:02d}" + "c" * 62) for i in range(64))
    truth = replace(SAMPLES[19], cameras=cams)
    assert decode(Truth, encode(truth)) == truth
    # strings are limited in characters (code points), not bytes
    wide = EStop(robot="r", engage=True, by="\u00e9" * 64, reason="\U0001f6d1" * 256)
    assert decode(EStop, encode(wide)) == wide
    with pytest.raises(MalformedMessageError, match=r"EStop\.reason: Expected `str` of length <= 256"):
        EStop(robot="r", engage=True, by="x", reason="\u00e9" * 257)


# --- golden wire bytes: what the protocol's first encoder wrote, still decoded to the same values ---
WIRE_DIR = Path(__file__).resolve().parent / "data" / "wire"
# One message of every type (every field away from its default, nested lists full) and the types
# with optional ids once more with nil. The bytes in tests/data/wire/ were written by the first
# encoder of each type's version (see tests/data/wire/README.md) and are never rewritten: a decoder
# that stops reading them has changed the wire format.
GOLDEN: dict[str, object] = {
    "frame": Frame(camera="cam-east_1", seq=2**40 + 3, t=4321.0625, width=3, height=2, encoding="bgr8",
                   data=bytes(range(250, 256)) + bytes(range(12))),
    "detection": Detection(agent="va-1", robot="r1", seq=1234567, frame_seq=2**33, t=98.765, seen=True,
                           u=-12.5, v=99999.0, heading=-math.pi, confidence=1.0, radius_px=0.03125, zone=63),
    "gates": GateReport(agent="va-9", t=1e12, gates=(
        Gate(peer="va-2", u=600.25, v=240.5, peer_u=-1e5, peer_v=250.125, zone=0, peer_zone=63, samples=2**31),
        Gate(peer="va_3", u=0.1, v=1 / 3, peer_u=1e5, peer_v=-0.0, zone=17, peer_zone=1, samples=1))),
    "lease_request": LeaseRequest(robot="r-7", agent="va-1", op="handoff", epoch=2**63 - 1, successor="va-2",
                                  reason="gate va-2 \u00e9\U0001f6d1"),
    "lease_reply": LeaseReply(robot="r1", ok=True, epoch=41, holder="va-1", reason="granted", lease_s=3600.0),
    "lease_reply-nil": LeaseReply(robot="r1", ok=False, epoch=0, holder=None, reason="", lease_s=0.0),
    "lease_state": LeaseState(robot="r1", epoch=2**32, holder="va-3", cause="holder_left", estop=True,
                              t_wall=1_766_000_000.123456, accepted=65536, fenced=255, stale=256, moving=True,
                              odom_received=2**31, odom_age_s=0.04, odom_x=-1e6, odom_y=1.25, odom_yaw=-math.pi),
    "lease_state-nil": LeaseState(robot="r1", epoch=0, holder=None, cause="start", estop=False,
                                  t_wall=1_766_000_000.0),
    "command": Command(robot="r1", agent="va-1", epoch=1, seq=2**31 - 1, v=-100.0, w=100.0,
                       t_wall=1_766_000_000.5, rx_wall=1_766_000_000.25),
    "forwarded": Forwarded(robot="r1", agent="va-1", epoch=2**63 - 1, seq=0, v_req=0.3, w_req=-1.1,
                           t_wall=1_766_000_000.0, latency_s=-1e6),
    "estop": EStop(robot="r1", engage=True, by="x" * 64, reason="y" * 256),
    "wheel_command": WheelCommand(robot="r1", seq=5, v=1e-300, w=-2.5, t_wall=0.0),
    "truth": Truth(robot="r1", t=5.5, x=-1e6, y=1e6, yaw=math.pi, v=0.2, w=-0.125, collided=True, rescues=3,
                   cameras=(CameraTruth(camera="cam-1", visible=True, u=320.1, v=-0.5, heading=-math.pi),
                            CameraTruth(camera="cam-2", visible=False, u=0.0, v=0.0, heading=math.pi)),
                   contacts=2, gap_m=0.0, closest_gap_m=1e6),
    "truth-nil": Truth(robot="r2", t=0.0, x=1.0, y=2.0, yaw=0.0, v=0.0, w=0.0, collided=False, rescues=0,
                       cameras=(), contacts=0, gap_m=None, closest_gap_m=None),
    "sim_control": SimControl(robot="r1", op="place", x=1.0, y=-2.0, yaw=-0.5),
    "goal": Goal(robot="r1", goal_id="g-0001", agent="va-3", u=400.0, v=300.5, t_wall=1_766_000_001.0),
    "goal_status": GoalStatus(robot="r1", goal_id="g-0001", agent="va-1", state="cancelled", next_agent="va-2",
                              t_wall=1_766_000_002.0, detail="replaced by g-0002"),
    "goal_status-nil": GoalStatus(robot="r1", goal_id="g-2", agent="va-3", state="reached", next_agent=None,
                                  t_wall=1_766_000_003.0, detail=""),
    "agent_status": AgentStatus(agent="va-1", robot="r1", t_wall=1_766_000_004.0, mode="lost", sees_robot=True,
                                holder=True, epoch=4, policy_id=PID, policy_version=3, policy_origin="va-2",
                                episodes=1200, success_window=0.95, mission=2**31, frames=5000, frames_dropped=3,
                                detect_ms=2.5, peers=4096, gates=1, rejected=7, adopted_after_s=0.4,
                                goal_id="g-" + "9" * 62, goal_age_s=1e9),
    "agent_status-nil": AgentStatus(agent="va-1", robot="r1", t_wall=1_766_000_005.0, mode="starting",
                                    sees_robot=False, holder=False, epoch=0, policy_id=None, policy_version=0,
                                    policy_origin=None, episodes=0, success_window=0.0, mission=-1, frames=0,
                                    frames_dropped=0, detect_ms=0.0, peers=0, gates=0, rejected=0,
                                    adopted_after_s=None, goal_id=None, goal_age_s=None),
}
# What earlier versions of a type sent: files written by the encoder of that version, which today's
# decoder must refuse as a version it does not implement (not as garbage); (type, ver, fields).
EARLIER: dict[str, tuple[str, int, int]] = {
    "goal_status-v1": ("goal_status", 1, 7), "goal_status-nil-v1": ("goal_status", 1, 7),
    "agent_status-v1": ("agent_status", 1, 21), "agent_status-nil-v1": ("agent_status", 1, 21),
    "truth-v1": ("truth", 1, 10),
    "lease_state-v1": ("lease_state", 1, 10),
}


def test_golden_files_cover_every_message_type():
    assert {m.TYPE for m in GOLDEN.values()} == set(MESSAGE_TYPES)
    assert sorted(p.stem for p in WIRE_DIR.glob("*.msgpack")) == sorted([*GOLDEN, *EARLIER])
    for name, msg in GOLDEN.items():
        assert name.split("-")[0] == msg.TYPE


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_bytes_decode_to_the_same_values(name):
    data = (WIRE_DIR / f"{name}.msgpack").read_bytes()
    msg = GOLDEN[name]
    back = decode(type(msg), data)
    assert back == msg and type(back) is type(msg)
    assert encode(back) == data  # today's encoder writes the very same bytes


@pytest.mark.parametrize("name", sorted(EARLIER))
def test_an_earlier_version_is_refused_as_such(name):
    kind, ver, n_fields = EARLIER[name]
    data = (WIRE_DIR / f"{name}.msgpack").read_bytes()
    raw = msgpack.unpackb(data)
    assert (raw["type"], raw["ver"], len(raw) - 2) == (kind, ver, n_fields)
    cls = MESSAGE_TYPES[kind]
    assert cls.VERSION > ver
    with pytest.raises(UnknownVersionError, match=f"{kind}: schema version {ver} is not implemented "
                                                  f"\\(this code speaks {cls.VERSION}\\)"):
        decode(cls, data)


# --- hypothesis: valid messages built from the field specs round-trip ----------------------------
def _valid(spec: F) -> st.SearchStrategy:
    k = spec.kind
    if k == "int":
        base = st.integers(int(spec.lo), int(spec.hi))
    elif k == "float":
        base = st.floats(spec.lo, spec.hi, allow_nan=False, allow_infinity=False)
    elif k == "bool":
        base = st.booleans()
    elif k == "str":
        base = st.text(max_size=min(spec.max_len, 20))
    elif k == "id":
        base = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
    elif k == "enum":
        base = st.sampled_from(spec.choices)
    elif k == "bytes":
        base = st.binary(max_size=32)
    elif k == "list":
        base = st.lists(_message(spec.item), max_size=3)
    else:
        raise AssertionError(k)
    return st.one_of(st.none(), base) if spec.optional else base


def _build(cls, kw):
    try:
        return cls(**kw)
    except MessageError:  # a cross-field rule (Frame size, handoff successor): not a valid draw
        return None


def _message(cls) -> st.SearchStrategy:
    if cls is Frame:  # bgr8 needs width*height*3 bytes: draw a consistent small image
        return st.builds(
            lambda w, h, cam, seq, t: Frame(camera=cam, seq=seq, t=t, width=w, height=h, encoding="bgr8",
                                            data=bytes((i * 7) % 256 for i in range(w * h * 3))),
            st.integers(1, 6), st.integers(1, 6), *(_valid(Frame.FIELDS[n]) for n in ("camera", "seq", "t")),
        ) | st.fixed_dictionaries({n: _valid(s) for n, s in cls.FIELDS.items()}).map(
            lambda kw: _build(cls, {**kw, "encoding": "jpeg"}))
    return st.fixed_dictionaries({n: _valid(s) for n, s in cls.FIELDS.items()}).map(
        lambda kw: _build(cls, kw)).filter(lambda m: m is not None)


@pytest.mark.parametrize("cls", list(MESSAGE_TYPES.values()), ids=lambda c: c.TYPE)
@settings(max_examples=25, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(data=st.data())
def test_property_round_trip(cls, data):
    msg = data.draw(_message(cls).filter(lambda m: m is not None))
    wire = encode(msg)
    assert decode(cls, wire) == msg
    assert len(wire) <= cls.MAX_BYTES


# --- hypothesis: hostile input ------------------------------------------------------------------------
ALL_CLASSES = list(MESSAGE_TYPES.values())
VALID_WIRE = [encode(m) for m in SAMPLES if type(m) is not Frame or m.encoding == "bgr8"]


@st.composite
def _damaged(draw):
    """A valid payload with a few bytes flipped, inserted or cut: close enough to parse deep."""
    data = bytearray(draw(st.sampled_from(VALID_WIRE)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(("flip", "insert", "cut")))
        i = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "flip" and data:
            data[i] = draw(st.integers(0, 255))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=4))
        elif data:
            del data[i:]
    return bytes(data)


@settings(max_examples=400)
@given(cls=st.sampled_from(ALL_CLASSES), data=st.one_of(st.binary(max_size=300), _damaged()))
def test_property_any_bytes_give_a_message_or_a_message_error(cls, data):
    try:
        msg = decode(cls, data)
    except MessageError:
        pass  # the only way to refuse
    else:
        assert isinstance(msg, cls) and decode(cls, encode(msg)) == msg
    got, err = try_decode(cls, data)
    assert (got is None) != (err is None)
    assert err is None or isinstance(err, MessageError)


_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(width=64),
    st.floats(width=32), st.text(max_size=70), st.binary(max_size=70),
)
_values = st.recursive(_scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
    st.text(max_size=8), inner, max_size=4), max_leaves=12)


@settings(max_examples=300)
@given(msg=st.sampled_from(SAMPLES), data=st.data())
def test_property_random_values_in_valid_maps_are_checked(msg, data):
    """Any field (or the envelope) replaced by any msgpack value: decoded only if still valid."""
    wire = _plain(msg)
    name = data.draw(st.sampled_from(sorted(wire) + ["zz_extra"]))
    wire[name] = data.draw(_values)
    payload = _pack(wire)
    cls = type(msg)
    got, err = try_decode(cls, payload)
    if err is None:
        assert decode(cls, encode(got)) == got
    elif name in CROSS_FIELD.get(cls, ()):  # a cross-field rule may name the other field
        assert isinstance(err, MalformedMessageError)
        assert any(f"{cls.__name__}.{n}" in str(err) or f"{cls.TYPE}.{n}" in str(err) for n in CROSS_FIELD[cls])
    elif name == "zz_extra":
        assert isinstance(err, MalformedMessageError) and "unknown field(s) 'zz_extra'" in str(err)
    elif name not in ("type", "ver"):
        assert isinstance(err, MalformedMessageError) and f"{cls.TYPE}.{name}" in str(err)
    else:
        assert isinstance(err, MessageError)


CROSS_FIELD = {Frame: ("width", "height", "encoding", "data"), LeaseRequest: ("op", "successor")}


@settings(max_examples=150)
@given(cls=st.sampled_from(ALL_CLASSES), data=st.one_of(
    st.text(max_size=20), st.integers(), st.none(), st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=3)))
def test_property_try_decode_never_raises_on_non_bytes(cls, data):
    got, err = try_decode(cls, data)
    assert got is None and isinstance(err, MalformedMessageError)


def test_try_decode_turns_a_decoder_bug_into_an_error(monkeypatch):
    def broken(*args, **kwargs):
        raise KeyError("bug")

    from protocol import wire
    monkeypatch.setattr(wire, "_entries", broken)
    got, err = try_decode(Detection, encode(SAMPLES[2]))
    assert got is None and isinstance(err, MalformedMessageError) and "decoder failure KeyError" in str(err)
    with pytest.raises(KeyError):  # decode itself does not hide it: the bug must be visible in tests
        decode(Detection, encode(SAMPLES[2]))


# --- mutations: each gives the right typed error, naming the field -------------------------------
def _wrong_type(spec: F):
    return {"int": "7", "float": "0.5", "bool": 1, "str": 5, "id": 5, "enum": 5,
            "bytes": "not bin", "list": {"gates": 1}}[spec.kind]


def _mutations():
    """(sample, field, label, new value or MISSING) for every field of every message type."""
    out = []
    for cls, msg in SAMPLE_OF.items():
        for name, spec in cls.FIELDS.items():
            cases = [("missing", MISSING), ("wrong type", _wrong_type(spec))]
            if not spec.optional:
                cases.append(("nil", None))
            if spec.kind == "int":
                cases += [("bool for int", True), ("float for int", 1.0),
                          ("below range", int(spec.lo) - 1), ("above range", int(spec.hi) + 1)]
            if spec.kind == "float":
                cases += [("bool for float", False), ("NaN", math.nan), ("inf", math.inf), ("-inf", -math.inf),
                          ("below range", spec.lo - max(1.0, abs(spec.lo))),
                          ("above range", spec.hi + max(1.0, abs(spec.hi)))]
            if spec.kind == "str":
                cases += [("too long", "x" * (spec.max_len + 1)), ("bin for str", b"abc")]
            if spec.kind == "id":
                cases += [("too long id", "x" * 65), ("empty id", ""), ("id with /", "a/b"),
                          ("id with *", "*"), ("id with **", "**"), ("id with $", "$*"), ("bin for id", b"va")]
            if spec.kind == "enum":
                cases += [("not a choice", "bogus"), ("too long", "x" * (spec.max_len + 1))]
            if spec.kind == "bytes":
                cases += [("too long", b"\0" * (spec.max_len + 1))]
            if spec.kind == "list":
                item = _plain(msg)[name][0] if getattr(msg, name) else None
                cases += [("too many items", [item] * (spec.max_len + 1)), ("item not a map", [1])]
            out += [pytest.param(msg, name, value, id=f"{cls.TYPE}.{name}:{label}") for label, value in cases]
    return out


MISSING = object()


@pytest.mark.parametrize(("msg", "name", "value"), _mutations())
def test_mutation_is_refused_naming_the_field(msg, name, value):
    cls = type(msg)
    wire = _plain(msg)
    if value is MISSING:
        del wire[name]
    else:
        wire[name] = value
    if cls is Frame and name != "encoding":
        wire["encoding"] = "jpeg"  # the bgr8 size rule must not be what refuses a data mutation
    with pytest.raises(MalformedMessageError) as info:
        decode(cls, _pack(wire))
    assert name in str(info.value)
    if value is not MISSING:
        assert f"{cls.TYPE}.{name}" in str(info.value)
    err = try_decode(cls, _pack(wire))[1]
    assert type(err) is type(info.value) and str(err) == str(info.value)


@pytest.mark.parametrize("msg", list(SAMPLE_OF.values()), ids=lambda m: m.TYPE)
def test_extra_key_is_refused_naming_it(msg):
    wire = _plain(msg)
    wire["colour"] = "red"
    with pytest.raises(MalformedMessageError, match="unknown field.*colour"):
        decode(type(msg), _pack(wire))


@pytest.mark.parametrize("msg", list(SAMPLE_OF.values()), ids=lambda m: m.TYPE)
def test_envelope_errors_are_typed(msg):
    cls = type(msg)
    other = next(t for t in MESSAGE_TYPES if t != cls.TYPE)

    def with_envelope(**env):
        wire = _plain(msg)
        for k, v in env.items():
            if v is MISSING:
                del wire[k]
            else:
                wire[k] = v
        return _pack(wire)

    with pytest.raises(WrongTypeError, match=repr(other)):
        decode(cls, with_envelope(type=other))
    with pytest.raises(WrongTypeError):  # a real message of another type, as sent on the wrong key
        decode(cls, encode(SAMPLE_OF[MESSAGE_TYPES[other]]))
    for bad in ("no_such_type", 5, None, MISSING, b"detection", cls.TYPE.upper()):
        with pytest.raises(MalformedMessageError, match="type") as info:
            decode(cls, with_envelope(type=bad))
        assert not isinstance(info.value, WrongTypeError)
    for ver in (cls.VERSION + 1, cls.VERSION - 1, 0, 99, -1):
        with pytest.raises(UnknownVersionError, match=f"version {ver}"):
            decode(cls, with_envelope(ver=ver))
    for ver in (MISSING, None, "1", 1.0, True):
        with pytest.raises(MalformedMessageError, match="ver") as info:
            decode(cls, with_envelope(ver=ver))
        assert not isinstance(info.value, UnknownVersionError)
    assert not issubclass(WrongTypeError, MalformedMessageError)
    assert not issubclass(UnknownVersionError, MalformedMessageError)
    assert issubclass(WrongTypeError, MessageError) and issubclass(UnknownVersionError, MessageError)


def test_wrong_type_is_checked_before_version():
    wire = _plain(SAMPLES[2])
    wire["ver"] = 2
    with pytest.raises(WrongTypeError):
        decode(Command, _pack(wire))
    with pytest.raises(UnknownVersionError):
        decode(Detection, _pack(wire))


@pytest.mark.parametrize("obj", [[1, 2], "detection", 5, None, b"\x81", 1.5, [{"type": "detection", "ver": 1}]],
                         ids=repr)
def test_not_a_map_is_refused(obj):
    with pytest.raises(MalformedMessageError, match="expected a msgpack map"):
        decode(Detection, _pack(obj))


@pytest.mark.parametrize("msg", [m for m in SAMPLES if type(m) is not Frame], ids=_sid)
def test_every_truncation_is_refused(msg):
    data = encode(msg)
    for n in range(len(data)):
        with pytest.raises(MalformedMessageError):
            decode(type(msg), data[:n])


def test_truncated_frame_and_trailing_bytes_are_refused():
    data = encode(SAMPLES[0])
    for n in (0, 1, len(data) // 2, len(data) - 1):
        with pytest.raises(MalformedMessageError, match="not msgpack"):
            decode(Frame, data[:n])
    with pytest.raises(MalformedMessageError, match="not msgpack"):
        decode(Frame, data + b"\x00")  # two msgpack values are not one message


@pytest.mark.parametrize("cls", ALL_CLASSES, ids=lambda c: c.TYPE)
def test_oversized_payload_is_refused_before_parsing(cls):
    wire = _plain(SAMPLE_OF[cls])
    wire["pad"] = b"\0" * cls.MAX_BYTES  # would otherwise be reported as an unknown field
    with pytest.raises(MalformedMessageError, match="exceeds the limit"):
        decode(cls, _pack(wire))
    exact = b"\xc0" * (cls.MAX_BYTES + 1)
    with pytest.raises(MalformedMessageError, match=f"{cls.MAX_BYTES + 1} bytes exceeds the limit {cls.MAX_BYTES}"):
        decode(cls, exact)


def test_max_bytes_per_type():
    assert Frame.MAX_BYTES == 8 * 2**20
    assert {c.MAX_BYTES for c in ALL_CLASSES if c is not Frame} == {64 * 1024}


def test_size_limit_counts_bytes_of_a_memoryview_not_items():
    wide = memoryview(array.array("d", [0.0] * (Detection.MAX_BYTES // 8 + 1)))
    assert len(wide) < Detection.MAX_BYTES < wide.nbytes
    with pytest.raises(MalformedMessageError, match="exceeds the limit"):
        decode(Detection, wide)
    data = encode(SAMPLES[2])
    assert decode(Detection, memoryview(data)) == decode(Detection, bytearray(data)) == SAMPLES[2]


def test_duplicate_map_key_is_refused():
    wire = _plain(SAMPLES[2])
    packer = msgpack.Packer(use_bin_type=True)
    body = packer.pack_map_header(len(wire) + 1) + b"".join(packer.pack(k) + packer.pack(v) for k, v in wire.items())
    body += packer.pack("seq") + packer.pack(999)  # last-one-wins would read seq 999
    with pytest.raises(MalformedMessageError, match="duplicate map key 'seq'"):
        decode(Detection, body)
    nested = _plain(SAMPLES[4])
    gate = nested["gates"][0]
    pairs = b"".join(packer.pack(k) + packer.pack(v) for k, v in gate.items()) + packer.pack("u") + packer.pack(1.0)
    raw_gate = packer.pack_map_header(len(gate) + 1) + pairs
    head = {k: v for k, v in nested.items() if k != "gates"}
    body = packer.pack_map_header(len(head) + 1) + b"".join(packer.pack(k) + packer.pack(v) for k, v in head.items())
    body += packer.pack("gates") + packer.pack_array_header(1) + raw_gate
    with pytest.raises(MalformedMessageError, match="duplicate map key 'u'"):
        decode(GateReport, body)


def _raw_map(pairs: list, header: bytes | None = None) -> bytes:
    """A msgpack map of ``pairs`` as given (keys may repeat; a value may be pre-packed bytes in a
    ``_Packed``), with its own header or ``header``."""
    packer = msgpack.Packer(use_bin_type=True)
    body = b"".join(packer.pack(k) + (v.data if isinstance(v, _Packed) else packer.pack(v)) for k, v in pairs)
    return (packer.pack_map_header(len(pairs)) if header is None else header) + body


class _Packed:
    def __init__(self, data: bytes) -> None:
        self.data = data


@pytest.mark.parametrize("key", ["type", "ver", "agent", "seen", "zone"])
def test_any_key_twice_is_refused_whichever_value_comes_first(key):
    wire = _plain(SAMPLES[2])
    for first in (wire[key], {"type": "command", "ver": 2, "agent": "a/b", "seen": 1, "zone": 99}[key]):
        data = _raw_map([(key, first), *wire.items()])
        with pytest.raises(MalformedMessageError, match=f"duplicate map key '{key}'"):
            decode(Detection, data)


def test_a_key_twice_in_place_of_the_type_is_refused():
    # The entry count alone would match (no "type", one key twice): the type must be there anyway.
    wire = _plain(SAMPLES[2])
    del wire["type"]
    data = _raw_map([*wire.items(), ("seq", wire["seq"])])
    assert msgpack.unpackb(data, raw=False, strict_map_key=False) == wire
    with pytest.raises(MalformedMessageError, match="duplicate map key 'seq'"):
        decode(Detection, data)
    data = _raw_map([*wire.items(), ("colour", "red")])  # the same count with an unknown key
    with pytest.raises(MalformedMessageError, match="envelope 'type' is None"):
        decode(Detection, data)


@pytest.mark.parametrize(("msg", "field", "key"), [
    (SAMPLES[4], "gates", "samples"), (SAMPLES[4], "gates", "peer"),
    (SAMPLES[19], "cameras", "heading"), (SAMPLES[19], "cameras", "visible")])
def test_a_key_twice_in_a_nested_map_is_refused(msg, field, key):
    wire = _plain(msg)
    items = wire.pop(field)
    for i in range(len(items)):
        packed = [_raw_map([*item.items(), (key, item[key])]) if j == i else msgpack.packb(item, use_bin_type=True)
                  for j, item in enumerate(items)]
        value = _Packed(msgpack.Packer().pack_array_header(len(items)) + b"".join(packed))
        with pytest.raises(MalformedMessageError, match=f"duplicate map key '{key}'"):
            decode(type(msg), _raw_map([*wire.items(), (field, value)]))


def test_other_valid_encodings_of_the_same_message_decode_equal():
    """What another encoder may write: keys in any order, wider map headers, ints in float fields,
    float32 values, wider str and int forms. All are the same message."""
    det = SAMPLES[2]
    wire = _plain(det)
    assert decode(Detection, _raw_map(sorted(wire.items(), reverse=True))) == det  # "type" last
    for header in (b"\xde" + len(wire).to_bytes(2, "big"), b"\xdf" + len(wire).to_bytes(4, "big")):
        assert decode(Detection, _raw_map(list(wire.items()), header)) == det
    whole = Detection(agent="va-1", robot="r1", seq=3, frame_seq=41, t=2.0, seen=True, u=320.0, v=-7.0)
    ints = {**_plain(whole), "t": 2, "u": 320, "v": -7}
    assert decode(Detection, _pack(ints)) == whole
    f32 = msgpack.packb(_plain(whole), use_bin_type=True, use_single_float=True)
    assert b"\xca" in f32 and decode(Detection, f32) == whole  # its floats are exact in float32
    wide = _raw_map([(k, _Packed(b"\xda" + len(v).to_bytes(2, "big") + v.encode()) if isinstance(v, str) else v)
                     for k, v in wire.items()])  # every str as str16
    assert decode(Detection, wide) == det
    wide = _raw_map([(k, _Packed(b"\xcf" + v.to_bytes(8, "big")) if type(v) is int and v >= 0 else v)
                     for k, v in wire.items()])  # every non-negative int as uint64
    assert decode(Detection, wide) == det
    gates = _plain(SAMPLES[4])
    items = _Packed(b"\x92" + b"".join(_raw_map(list(g.items()), b"\xde\x00\x08") for g in gates["gates"]))
    assert decode(GateReport, _raw_map([*((k, v) for k, v in gates.items() if k != "gates"), ("gates", items)])) \
        == SAMPLES[4]


def test_accepted_messages_never_reach_the_second_parser(monkeypatch):
    """msgpack-python only explains refusals: with it broken, every valid message still decodes."""
    def broken(*args, **kwargs):
        raise AssertionError("msgpack.unpackb called for a valid message")

    from protocol import wire
    monkeypatch.setattr(wire.msgpack, "unpackb", broken)
    for msg in SAMPLES:
        assert decode(type(msg), encode(msg)) == msg
    with pytest.raises(AssertionError, match="called"):
        decode(Detection, encode(SAMPLES[4]))  # a refusal does use it


def test_the_never_matching_tag_is_refused():
    with pytest.raises(MalformedMessageError, match="envelope 'type'"):
        decode(Detection, _pack({"type": "\x00absent"}))
    with pytest.raises(MalformedMessageError, match="envelope 'type'"):
        decode(Detection, _pack({**_plain(SAMPLES[2]), "type": "\x00absent"}))


def test_non_str_map_keys_are_refused():
    wire = _plain(SAMPLES[2])
    wire[1] = 2
    with pytest.raises(MalformedMessageError, match="not msgpack"):
        decode(Detection, msgpack.packb(wire, use_bin_type=True, strict_types=False))


def test_nested_item_errors_name_the_item_and_field():
    wire = _plain(SAMPLES[4])
    wire["gates"][1]["zone"] = 64
    with pytest.raises(MalformedMessageError, match=r"gates\.gates\[1\]\.zone: Expected `int` <= 63 \(value 64\)"):
        decode(GateReport, _pack(wire))
    wire = _plain(SAMPLES[4])
    del wire["gates"][0]["samples"]
    with pytest.raises(MalformedMessageError, match=r"gates\[0\]: missing field\(s\) samples"):
        decode(GateReport, _pack(wire))
    wire = _plain(SAMPLES[4])
    wire["gates"][0]["type"] = "gate"  # nested maps carry no envelope
    with pytest.raises(MalformedMessageError, match=r"gates\[0\]: unknown field"):
        decode(GateReport, _pack(wire))
    wire = _plain(SAMPLES[19])
    wire["cameras"][0]["heading"] = math.nan
    with pytest.raises(MalformedMessageError, match=r"cameras\[0\]\.heading: not finite"):
        decode(Truth, _pack(wire))


# --- cross-field rules ----------------------------------------------------------------------------
def test_frame_bgr8_size_mismatch_is_refused():
    with pytest.raises(MalformedMessageError, match="Frame.data: 23 bytes, bgr8 4x2 needs 24"):
        Frame(camera="c", seq=0, t=0.0, width=4, height=2, encoding="bgr8", data=bytes(23))
    wire = _plain(SAMPLES[0])
    wire["data"] = bytes(25)
    with pytest.raises(MalformedMessageError, match="needs 24"):
        decode(Frame, _pack(wire))
    wire["height"] = 3  # 4 x 3 x 3 = 36
    wire["data"] = bytes(36)
    assert decode(Frame, _pack(wire)).height == 3
    jpeg = Frame(camera="c", seq=0, t=0.0, width=4, height=2, encoding="jpeg", data=bytes(23))
    assert decode(Frame, encode(jpeg)) == jpeg


def test_lease_request_handoff_needs_a_successor():
    with pytest.raises(MalformedMessageError, match="successor: required for op handoff"):
        LeaseRequest(robot="r1", agent="va-1", op="handoff", epoch=3)
    wire = _plain(SAMPLES[9])
    wire["successor"] = None
    with pytest.raises(MalformedMessageError, match="successor"):
        decode(LeaseRequest, _pack(wire))
    wire["op"] = "release"
    assert decode(LeaseRequest, _pack(wire)).successor is None


# --- construction in Python is as strict as decoding -------------------------------------------------
def _kwargs(msg) -> dict:
    return {name: getattr(msg, name) for name in msg.FIELDS}


@pytest.mark.parametrize(("msg", "name", "value"), [p for p in _mutations() if p.values[2] is not MISSING])
def test_constructing_an_invalid_message_raises(msg, name, value):
    kw = _kwargs(msg)
    if isinstance(value, list) and value and isinstance(value[0], dict):  # too many items, as objects
        value = [getattr(msg, name)[0]] * len(value)
    kw[name] = value
    with pytest.raises(MalformedMessageError) as info:
        type(msg)(**kw)
    assert f"{type(msg).__name__}.{name}" in str(info.value)


@pytest.mark.parametrize("bad", [["x"], ("x",), [SAMPLES[2]], [CAM_A], "abc", 5, None, {GATE_A: 1}],
                         ids=["list of str", "tuple of str", "detection item", "camera item", "str", "int",
                              "None", "dict"])
def test_list_fields_accept_only_their_item_type(bad):
    with pytest.raises(MalformedMessageError, match="GateReport.gates"):
        GateReport(agent="va-1", t=0.0, gates=bad)
    with pytest.raises(MalformedMessageError, match="GateReport.gates: Expected `array` of length <= 64"):
        GateReport(agent="va-1", t=0.0, gates=[GATE_A] * 65)


def test_constructor_refuses_values_that_could_not_encode():
    with pytest.raises(MalformedMessageError, match="EStop.by: not valid Unicode"):
        EStop(robot="r", engage=True, by="\ud800")
    with pytest.raises(MalformedMessageError, match="Detection.u: .* too large for a float64"):
        Detection(agent="a", robot="r", seq=0, frame_seq=0, t=0.0, seen=True, u=10**400)
    with pytest.raises(MalformedMessageError, match="Detection.seq"):
        Detection(agent="a", robot="r", seq=2**64, frame_seq=0, t=0.0, seen=True)


def test_numbers_of_other_types_are_stored_as_int_and_float():
    det = Detection(agent="va-1", robot="r1", seq=np.int64(3), frame_seq=np.uint32(41), t=np.float32(1.5),
                    seen=True, u=np.float64(320.5), zone=np.int8(3))
    assert det == Detection(agent="va-1", robot="r1", seq=3, frame_seq=41, t=1.5, seen=True, u=320.5, zone=3)
    assert [type(det.seq), type(det.frame_seq), type(det.t), type(det.u), type(det.zone)] == [int, int, float,
                                                                                                float, int]
    with pytest.raises(MalformedMessageError, match="Detection.seen"):  # a bool is a bool
        Detection(agent="va-1", robot="r1", seq=3, frame_seq=41, t=1.5, seen=np.bool_(True))
    with pytest.raises(MalformedMessageError, match="Detection.zone"):
        Detection(agent="va-1", robot="r1", seq=3, frame_seq=41, t=1.5, seen=True, zone=np.float64(3.0))


def test_str_enum_members_are_stored_as_str():
    class Op(str, enum.Enum):
        CLAIM = "claim"

    req = LeaseRequest(robot="r1", agent="va-1", op=Op.CLAIM, reason=Op.CLAIM)
    assert type(req.op) is str and type(req.reason) is str and req == LeaseRequest(
        robot="r1", agent="va-1", op="claim", reason="claim")


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"data": "abcd"}, "Frame.data: expected bin, got str"),  # msgspec.convert would read it as base64
    ({"data": bytearray(24)}, None), ({"data": memoryview(bytes(24))}, None),
])
def test_frame_data_is_bin(kwargs, match):
    base = dict(camera="c", seq=0, t=0.0, width=4, height=2, encoding="bgr8", data=bytes(24))
    if match:
        with pytest.raises(MalformedMessageError, match=match):
            Frame(**{**base, **kwargs})
    else:
        assert type(Frame(**{**base, **kwargs}).data) is bytes


@pytest.mark.parametrize("bad", [{GATE_A}, frozenset([GATE_A]), [msgspec.structs.asdict(GATE_A)]],
                         ids=["set", "frozenset", "list of maps"])
def test_list_fields_take_only_lists_of_their_items(bad):
    with pytest.raises(MalformedMessageError, match="GateReport.gates"):
        GateReport(agent="va-1", t=0.0, gates=bad)


def test_replace_checks_like_the_constructor():
    assert replace(GATE_A, zone=5) == Gate(**{**{n: getattr(GATE_A, n) for n in Gate.FIELDS}, "zone": 5})
    with pytest.raises(MalformedMessageError, match="Gate.zone"):
        replace(GATE_A, zone=64)
    with pytest.raises(MalformedMessageError, match="LeaseRequest.successor: required for op handoff"):
        replace(SAMPLES[9], successor=None)


@pytest.mark.parametrize("msg", SAMPLES, ids=_sid)
def test_pickle_copy_and_hash(msg):
    for other in (pickle.loads(pickle.dumps(msg)), copy.copy(msg), copy.deepcopy(msg)):
        assert other == msg and type(other) is type(msg) and hash(other) == hash(msg)
    with pytest.raises(AttributeError):
        msg.ver = 2  # frozen


def test_encode_takes_messages_only():
    for bad in (GATE_A, CAM_A, {"type": "detection"}, None):
        with pytest.raises(TypeError, match="expected a message"):
            encode(bad)


_junk = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(), st.text(max_size=300),
    st.binary(max_size=10), st.lists(st.integers(), max_size=2), st.just("\udcff"),
)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(cls=st.sampled_from(ALL_CLASSES), data=st.data())
def test_property_what_constructs_encodes_and_decodes(cls, data):
    """One field at a time gets an arbitrary Python value; the others are valid."""
    bad = data.draw(st.sampled_from(list(cls.FIELDS)), label="junk field")
    kw = {}
    for name, spec in cls.FIELDS.items():
        if name != bad:
            kw[name] = data.draw(_valid(spec), label=name)
        elif spec.kind == "list":
            kw[name] = data.draw(st.one_of(st.lists(_junk, max_size=2), _junk), label=name)
        else:
            kw[name] = data.draw(_junk, label=name)
    try:
        msg = cls(**kw)
    except MessageError:
        return
    assert decode(cls, encode(msg)) == msg


# --- keys ------------------------------------------------------------------------------------------
BUILDERS = {
    keys.frame: "odvs/cam/{}/frame",
    keys.detection: "odvs/va/{}/detection",
    keys.gates: "odvs/va/{}/gates",
    keys.status: "odvs/va/{}/status",
    keys.alive_agent: "odvs/alive/va/{}",
    keys.alive_bridge: "odvs/alive/bridge/{}",
    keys.lease_requests: "odvs/robot/{}/lease/request/*",
    keys.lease: "odvs/robot/{}/lease/state",
    keys.commands: "odvs/robot/{}/cmd/*",
    keys.forwarded: "odvs/robot/{}/forwarded",
    keys.estop: "odvs/robot/{}/estop",
    keys.goal: "odvs/robot/{}/goal",
    keys.goal_statuses: "odvs/robot/{}/goal_status/*",
    keys.sim_cmd_vel: "odvs/sim/robot/{}/cmd_vel",
    keys.sim_truth: "odvs/sim/robot/{}/truth",
    keys.sim_control: "odvs/sim/robot/{}/control",
    keys.policy: "odvs/policy/{}",
}
BAD_IDS = ["", "a/b", "/", "a/", "*", "**", "a*", "$*", "a$b", "x" * 65, "a b", "a\n", "\u00e9", "a.b", "..",
           "a?b", "a#b", None, 5, b"abc", ["a"], 1.5]
GOOD_IDS = ["a", "0", "x" * 64, "va-1", "VA_2", "-", "_", "cam-01_east"]


def test_builders_cover_every_public_key_function():
    public = {n for n, f in vars(keys).items() if callable(f) and not n.startswith("_")
              and getattr(f, "__module__", "") == keys.__name__ and not isinstance(f, type)}
    parsers = {"check_id", "agent_of_alive_key", "agent_of_key", "origin_of_policy_key", "pushed_origin",
               "of_command_key", "of_lease_request_key", "of_goal_status_key"}
    assert public - parsers == {f.__name__ for f in BUILDERS} | {f.__name__ for f in BUILDERS2}


# (robot, agent) keys: the agent's id is in the key, so the ACL can bind it to its certificate
BUILDERS2 = {keys.lease_request: ("odvs/robot/{}/lease/request/{}", keys.of_lease_request_key),
             keys.command: ("odvs/robot/{}/cmd/{}", keys.of_command_key),
             keys.goal_status: ("odvs/robot/{}/goal_status/{}", keys.of_goal_status_key)}


@pytest.mark.parametrize("builder", list(BUILDERS2), ids=lambda f: f.__name__)
def test_robot_agent_keys_are_exact_refuse_bad_ids_in_either_place_and_parse_back(builder):
    pattern, parse = BUILDERS2[builder]
    for robot, agent in zip(GOOD_IDS, reversed(GOOD_IDS)):
        key = builder(robot, agent)
        assert key == pattern.format(robot, agent)
        assert parse(key) == (robot, agent)
    for bad in BAD_IDS:
        with pytest.raises(keys.BadIdError, match="1-64 characters"):
            builder(bad, "va1")
        with pytest.raises(keys.BadIdError, match="1-64 characters"):
            builder("r1", bad)
    wildcard = pattern.format("r1", "*")
    others = [wildcard, pattern.format("r1", "va1") + "/x", pattern.format("r1", ""), pattern.format("*", "va1"),
              pattern.format("r1", "va1").replace("odvs/", "odvx/", 1), "odvs/robot/r1", "", 5]
    for other in others:
        assert parse(other) is None, other
    assert keys.of_command_key(keys.lease_request("r1", "va1")) is None
    assert keys.of_lease_request_key(keys.command("r1", "va1")) is None
    assert keys.of_goal_status_key(keys.command("r1", "va1")) is None
    assert keys.of_command_key(keys.goal_status("r1", "va1")) is None


@pytest.mark.parametrize("builder", list(BUILDERS), ids=lambda f: f.__name__)
@pytest.mark.parametrize("bad", BAD_IDS, ids=repr)
def test_builder_rejects_bad_id(builder, bad):
    with pytest.raises(keys.BadIdError, match="1-64 characters"):
        builder(bad)
    assert issubclass(keys.BadIdError, ValueError)


@pytest.mark.parametrize("builder", list(BUILDERS), ids=lambda f: f.__name__)
def test_builder_gives_the_exact_key(builder):
    for good in GOOD_IDS:
        assert builder(good) == BUILDERS[builder].format(good)


@settings(max_examples=50)
@given(ident=st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True))
def test_property_builders_and_parsers_agree(ident):
    for builder, pattern in BUILDERS.items():
        key = builder(ident)
        assert key.split("/") == pattern.format(ident).split("/")
        assert key.split("/").count(ident) >= 1 and "$" not in key
        assert "*" not in key or builder in (keys.commands, keys.lease_requests, keys.goal_statuses)  # subscriptions
    for builder, (pattern, parse) in BUILDERS2.items():
        assert parse(builder(ident, "va1")) == (ident, "va1") and parse(builder("r1", ident)) == ("r1", ident)
    assert keys.agent_of_alive_key(keys.alive_agent(ident)) == ident
    for leaf in (keys.detection, keys.gates, keys.status):
        assert keys.agent_of_key(leaf(ident)) == ident
    assert keys.origin_of_policy_key(keys.policy(ident)) == ident
    assert keys.agent_of_alive_key(keys.alive_bridge(ident)) is None
    assert keys.agent_of_key(keys.frame(ident)) is None
    assert keys.origin_of_policy_key(keys.alive_agent(ident)) is None


def test_wildcard_constants():
    assert keys.ALL_DETECTIONS == "odvs/va/*/detection"
    assert keys.ALL_GATES == "odvs/va/*/gates"
    assert keys.ALL_STATUS == "odvs/va/*/status"
    assert keys.ALIVE_SIM == "odvs/alive/sim"
    assert keys.ALL_ALIVE_AGENTS == "odvs/alive/va/*"
    assert keys.ALL_ALIVE == "odvs/alive/**"
    assert keys.ALL_POLICIES == "odvs/policy/*"


def test_keys_are_valid_zenoh_key_expressions_matched_by_the_wildcards():
    zenoh = pytest.importorskip("zenoh")
    for builder in BUILDERS:
        key = zenoh.KeyExpr(builder("va-1"))
        assert str(key) == builder("va-1")
    pairs = [(keys.ALL_DETECTIONS, keys.detection), (keys.ALL_GATES, keys.gates), (keys.ALL_STATUS, keys.status),
             (keys.ALL_ALIVE_AGENTS, keys.alive_agent), (keys.ALL_POLICIES, keys.policy)]
    for wild, builder in pairs:
        assert zenoh.KeyExpr(wild).includes(zenoh.KeyExpr(builder("va-1")))
        assert not zenoh.KeyExpr(wild).intersects(zenoh.KeyExpr(keys.frame("va-1")))
    for builder in (keys.alive_agent, keys.alive_bridge):
        assert zenoh.KeyExpr(keys.ALL_ALIVE).includes(zenoh.KeyExpr(builder("x")))
    assert zenoh.KeyExpr(keys.ALL_ALIVE).includes(zenoh.KeyExpr(keys.ALIVE_SIM))
    assert keys.agent_of_alive_key(zenoh.KeyExpr("odvs/alive/va/va-1")) == "va-1"


@pytest.mark.parametrize("key", [
    "odvs/alive/va", "odvs/alive/va/", "odvs/alive/va/a/", "odvs/alive/va/a/b", "odvs/alive/va/*",
    "odvs/alive/va/**", "odvs/alive/bridge/a", "/odvs/alive/va/a", "xodvs/alive/va/a", "odvs/alive/VA/a",
    "odvs/alive/va/" + "x" * 65, "odvs/alive/va/a b", "", None, 5])
def test_agent_of_alive_key_refuses_other_shapes(key):
    assert keys.agent_of_alive_key(key) is None


@pytest.mark.parametrize("key", [
    "odvs/va/a", "odvs/va/a/", "odvs/va/a/detection/x", "odvs/va/*/detection", "odvs/va/**",
    "odvs/va/a/bogus", "odvs/va/a/**", "odvs/cam/a/frame", "odvs/va//detection", "odvs/alive/va/a",
    "odvs/va/" + "x" * 65 + "/detection", None, ""])
def test_agent_of_key_refuses_other_shapes(key):
    assert keys.agent_of_key(key) is None


@pytest.mark.parametrize("key", [
    "odvs/policy", "odvs/policy/", "odvs/policy/*", "odvs/policy/**", "odvs/policy/a/b", "odvs/policy/a/",
    "odvs/policies/a", "odvs/alive/va/a", "odvs/policy/" + "x" * 65, "odvs/policy/a$", None])
def test_origin_of_policy_key_refuses_other_shapes(key):
    assert keys.origin_of_policy_key(key) is None


def test_parsers_accept_exact_shapes():
    assert keys.agent_of_alive_key("odvs/alive/va/va-1") == "va-1"
    assert [keys.agent_of_key(f"odvs/va/va-1/{leaf}") for leaf in ("detection", "gates", "status")] == ["va-1"] * 3
    assert keys.origin_of_policy_key("odvs/policy/pushed-0123456789ab") == "pushed-0123456789ab"


def test_pushed_origin():
    origin = keys.pushed_origin(PID)
    assert origin == "pushed-0123456789ab"
    assert keys.policy(origin) == "odvs/policy/pushed-0123456789ab"
    assert keys.origin_of_policy_key(keys.policy(origin)) == origin
    for bad in [None, 5, "", "0123456789abcdef" * 4, "sha256:abc", "sha256:" + "0123456789ABCDEF" * 4,
                "sha256:" + "0" * 63 + "/", "md5:" + "0" * 64, PID + "0"]:
        with pytest.raises(keys.BadIdError):
            keys.pushed_origin(bad)


def test_check_id_names_the_kind_and_bounds_the_message():
    with pytest.raises(keys.BadIdError, match="^robot id 'a/b'"):
        keys.check_id("robot", "a/b")
    with pytest.raises(keys.BadIdError) as info:
        keys.check_id("agent", "x" * 10_000)
    assert len(str(info.value)) < 200
    assert keys.check_id("agent", "va-1") == "va-1"


# --- the document agrees with the code -----------------------------------------------------------------
def _num(x: float) -> str:
    """How the README writes a bound: 2^63-1, 2^31, 1e12, -1e5, 3600, 0."""
    if isinstance(x, int):
        return {2**63 - 1: "2^63-1", 2**31: "2^31"}.get(x, str(x))
    if abs(x) >= 1e5:
        return f"{x:.0e}".replace("e+0", "e").replace("e+", "e")
    return f"{x:g}"


def wire_type(spec: F) -> str:
    base = {"int": "int", "float": "float64", "bool": "bool", "str": "str", "id": "str (id)", "enum": "str (enum)",
            "bytes": "bin"}.get(spec.kind) or f"array of {spec.item.__name__}"
    return base + (" or nil" if spec.optional else "")


def wire_range(spec: F) -> str:
    k = spec.kind
    if k == "int":
        return f"{_num(int(spec.lo))} .. {_num(int(spec.hi))}"
    if k == "float":
        angle = Detection.FIELDS["heading"]
        if (spec.lo, spec.hi) == (angle.lo, angle.hi):  # the angle bounds, +-(pi + 1e-9)
            return "-pi .. pi"
        return f"{_num(spec.lo)} .. {_num(spec.hi)}"
    if k == "bool":
        return "-"
    if k == "str":
        return f"<= {spec.max_len} chars"
    if k == "id":
        return "id"
    if k == "enum":
        return ", ".join(f"`{c}`" for c in spec.choices)
    if k == "bytes":
        return f"<= {spec.max_len} bytes"
    return f"<= {spec.max_len} items"


def _readme_tables() -> dict[str, tuple[str, list[list[str]]]]:
    """Class name -> (heading, rows of cells) of every '#### ... class `X`' field table."""
    out: dict[str, tuple[str, list[list[str]]]] = {}
    current = None
    for line in README.read_text(encoding="utf-8").splitlines():
        m = re.match(r"#### .*class `(\w+)`", line)
        if m:
            current = m.group(1)
            out[current] = (line, [])
            continue
        if line.startswith("#"):
            current = None
        if current and line.startswith("| `"):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
            out[current][1].append(cells)
    return out


def test_readme_field_tables_match_the_code():
    tables = _readme_tables()
    classes = [*MESSAGE_TYPES.values(), *NESTED]
    assert set(tables) == {c.__name__ for c in classes}
    for cls in classes:
        heading, rows = tables[cls.__name__]
        if cls in NESTED:
            assert "nested map" in heading
        else:
            assert f"`{cls.TYPE}`" in heading and f"ver {cls.VERSION}" in heading
            assert f"max {cls.MAX_BYTES} bytes" in heading
        assert [r[0] for r in rows] == [f"`{n}`" for n in cls.FIELDS], cls.__name__
        for (name, spec), row in zip(cls.FIELDS.items(), rows):
            assert row[1] == wire_type(spec), f"{cls.__name__}.{name} type"
            assert row[2] == wire_range(spec), f"{cls.__name__}.{name} range"


def test_readme_names_every_key_and_error():
    text = README.read_text(encoding="utf-8")
    for pattern in BUILDERS.values():  # written with a placeholder: odvs/va/<agent>/detection
        head, tail = pattern.split("{}")
        assert re.search(re.escape(f"`{head}") + r"<\w+>" + re.escape(f"{tail}`"), text), pattern
    for const in ("ALL_DETECTIONS", "ALL_GATES", "ALL_STATUS", "ALIVE_SIM", "ALL_ALIVE_AGENTS", "ALL_POLICIES"):
        assert getattr(keys, const) in text
    for name in ("MalformedMessageError", "UnknownVersionError", "WrongTypeError", "MessageError", "try_decode"):
        assert name in text
