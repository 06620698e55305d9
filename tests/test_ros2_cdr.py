"""ROS 2 wire format without ROS: CDR golden bytes, rmw_zenoh keys, graph tokens, the attachment.

Golden: the bytes real rclpy writes (recorded from rclpy) for Twist and
TwistStamped; an Odometry built by hand from the CDR rules. Cross-check: ``rosbags`` (a pure
Python ROS 2 type store, dev extra) serializes and hashes the same messages; skipped without it.
Property: any truncation of a valid payload raises ``CdrError``, never anything else.

The publisher GID: xxHash's own test vectors for XXH3-128 (``cli/xsum_sanity_check.c`` of
Cyan4973/xxHash) pin the hash and the byte order; a GID computed by rmw_zenoh's own code
(``simplified_xxhash3.cpp`` and the copy into the GID in ``liveliness::Entity``'s constructor,
compiled from the ros2/rmw_zenoh sources) pins which string is hashed.
"""
from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from robot_bridge.ros2 import cdr
from robot_bridge.ros2 import rmw_zenoh as rz
from robot_bridge.ros2.driver import Ros2Config, Ros2ConfigError, ros2_config_from_dict

STAMP_NS = 1_700_000_000_123_456_789
ZID = "faf0d20c6db2071b646e75678272e4d7"
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
STAMPED_HASH = "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
ODOM_HASH = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
ZERO_F64 = "00" * 8

# From ROBOT_BRIDGE.md (real rclpy): Twist(linear.x=0.5, angular.z=-1.25)
GOLDEN_TWIST = bytes.fromhex("00010000" "000000000000e03f" + ZERO_F64 * 4 + "000000000000f4bf")
# TwistStamped(stamp 1700000000.123456789, frame_id "base_link", same twist); PPPP = 2 padding bytes
GOLDEN_STAMPED_HEAD = bytes.fromhex("00010000" "00f15365" "15cd5b07" "0a000000" "626173655f6c696e6b00")
PAD_AT = slice(len(GOLDEN_STAMPED_HEAD), len(GOLDEN_STAMPED_HEAD) + 2)


def masked(payload: bytes) -> bytes:
    """The TwistStamped bytes with the two uninitialised padding bytes cleared."""
    b = bytearray(payload)
    b[PAD_AT] = b"\x00\x00"
    return bytes(b)


# --- golden bytes --------------------------------------------------------------------------------
def test_twist_golden_bytes():
    payload = cdr.encode_twist(cdr.Twist.planar(0.5, -1.25))
    assert len(payload) == cdr.TWIST_SIZE == 52
    assert payload == GOLDEN_TWIST
    back = cdr.decode_twist(GOLDEN_TWIST)
    assert (back.v, back.w) == (0.5, -1.25) and back.linear[1:] == (0.0, 0.0) and back.angular[:2] == (0.0, 0.0)


def test_twist_stamped_golden_bytes_with_padding_masked():
    payload = cdr.encode_twist_stamped(cdr.TwistStamped(STAMP_NS, "base_link", cdr.Twist.planar(0.5, -1.25)))
    assert len(payload) == 76
    golden = GOLDEN_STAMPED_HEAD + b"PP" + GOLDEN_TWIST[4:]  # PP: whatever ROS left there
    assert masked(payload) == masked(golden)
    assert payload[PAD_AT] == b"\x00\x00"  # we write zeros
    back = cdr.decode_twist_stamped(golden)  # the decoder must not care about the padding
    assert back.stamp_ns == STAMP_NS and back.frame_id == "base_link"
    assert (back.twist.v, back.twist.w) == (0.5, -1.25)


def hand_odometry() -> bytes:
    """nav_msgs/Odometry by hand: header(stamp, "odom"), child "base_link", pose, twist, covariances.
    Offsets count from the end of the 4-byte header; float64s align to 8."""
    body = bytearray()
    body += struct.pack("<iI", 1_700_000_000, 123_456_789)  # 0..8 stamp
    body += struct.pack("<I", 5) + b"odom\x00"  # 8..17 frame_id
    body += b"\x00" * 3  # 17 -> 20: align the next uint32
    body += struct.pack("<I", 10) + b"base_link\x00"  # 20..34 child_frame_id
    body += b"\x00" * 6  # 34 -> 40: align the float64s
    yaw = 0.75
    body += struct.pack("<3d", 1.5, -2.25, 0.0)  # position
    body += struct.pack("<4d", 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))  # orientation
    body += struct.pack("<36d", *[0.01 * i for i in range(36)])  # pose covariance
    body += struct.pack("<6d", 0.4, 0.0, 0.0, 0.0, 0.0, -0.6)  # twist
    body += struct.pack("<36d", *[-0.01 * i for i in range(36)])  # twist covariance
    assert len(body) == 40 + 85 * 8
    return b"\x00\x01\x00\x00" + bytes(body)


def test_odometry_decoder_golden():
    odom = cdr.decode_odometry(hand_odometry())
    assert odom.stamp_ns == STAMP_NS and odom.stamp == pytest.approx(1_700_000_000.123456789)
    assert (odom.frame_id, odom.child_frame_id) == ("odom", "base_link")
    assert (odom.x, odom.y, odom.vx, odom.wz) == (1.5, -2.25, 0.4, -0.6)
    assert odom.yaw == pytest.approx(0.75, abs=1e-12)


def test_odometry_encoder_matches_hand_bytes_without_covariances():
    odom = cdr.Odometry(STAMP_NS, "odom", "base_link", 1.5, -2.25, 0.75, 0.4, -0.6)
    payload = cdr.encode_odometry(odom, pose_covariance=tuple(0.01 * i for i in range(36)),
                                  twist_covariance=tuple(-0.01 * i for i in range(36)))
    assert payload == hand_odometry()


def test_big_endian_is_decoded_too():
    body = struct.pack(">6d", 0.5, 0, 0, 0, 0, -1.25)
    assert cdr.decode_twist(b"\x00\x00\x00\x00" + body) == cdr.Twist.planar(0.5, -1.25)


@pytest.mark.parametrize("yaw", [0.0, 0.5, -1.0, 3.0, -3.1])
def test_yaw_of_quaternion_round_trip(yaw):
    assert cdr.yaw_of_quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)) == pytest.approx(yaw, abs=1e-12)


# --- malformed input -----------------------------------------------------------------------------
def test_truncated_and_bad_payloads_name_what_is_wrong():
    with pytest.raises(cdr.CdrTruncatedError, match=r"Twist.*4-byte"):
        cdr.decode_twist(b"\x00\x01")
    with pytest.raises(cdr.CdrTruncatedError, match=r"geometry_msgs/Twist: truncated at twist"):
        cdr.decode_twist(GOLDEN_TWIST[:-1])
    with pytest.raises(cdr.CdrHeaderError, match="0007"):
        cdr.decode_twist(b"\x00\x07\x00\x00" + GOLDEN_TWIST[4:])  # XCDR2: not what ROS 2 sends
    stamped = cdr.encode_twist_stamped(cdr.TwistStamped(STAMP_NS, "base_link", cdr.Twist()))
    with pytest.raises(cdr.CdrTruncatedError, match="header.frame_id .length 4000 at offset 16"):
        cdr.decode_twist_stamped(stamped[:12] + struct.pack("<I", 4000) + stamped[16:])
    no_nul = bytearray(stamped)
    no_nul[16 + 9] = ord("X")
    with pytest.raises(cdr.CdrStringError, match="not NUL-terminated"):
        cdr.decode_twist_stamped(bytes(no_nul))
    with pytest.raises(cdr.CdrError, match="nanosec"):
        cdr.decode_twist_stamped(stamped[:8] + struct.pack("<I", 1_000_000_000) + stamped[12:])
    with pytest.raises(cdr.CdrTruncatedError, match="twist.covariance"):
        cdr.decode_odometry(hand_odometry()[:-8])
    with pytest.raises(cdr.CdrTruncatedError, match="child_frame_id"):
        cdr.decode_odometry(hand_odometry()[:30])
    bad_utf8 = bytearray(hand_odometry())
    bad_utf8[16] = 0xFF
    with pytest.raises(cdr.CdrStringError, match="UTF-8"):
        cdr.decode_odometry(bytes(bad_utf8))
    assert issubclass(cdr.CdrError, ValueError)


@given(st.data())
def test_any_truncation_raises_cdr_error(data):
    payload = data.draw(st.sampled_from([GOLDEN_TWIST, hand_odometry(), cdr.encode_twist_stamped(
        cdr.TwistStamped(STAMP_NS, "base_link", cdr.Twist()))]))
    cut = data.draw(st.integers(0, len(payload) - 1))
    decoder = {52: cdr.decode_twist, 76: cdr.decode_twist_stamped}.get(len(payload), cdr.decode_odometry)
    with pytest.raises(cdr.CdrError):
        decoder(payload[:cut])


@given(st.floats(allow_nan=False), st.floats(allow_nan=False), st.integers(0, 2**31 * 10**9 - 1),
       st.text(st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)), max_size=40))
def test_twist_stamped_round_trip(v, w, stamp_ns, frame_id):
    msg = cdr.TwistStamped(stamp_ns, frame_id, cdr.Twist.planar(v, w))
    assert cdr.decode_twist_stamped(cdr.encode_twist_stamped(msg)) == msg


# --- rosbags cross-check (dev extra) -------------------------------------------------------------
@pytest.fixture(scope="module")
def typestore():
    typesys = pytest.importorskip("rosbags.typesys")
    return typesys.get_typestore(typesys.Stores.ROS2_JAZZY)


def rb_twist(ts, v, w):
    V, T = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Twist"]
    return T(linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=w))


def rb_header(ts, stamp_ns, frame_id):
    sec, nanosec = cdr.split_stamp(stamp_ns)
    return ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                           frame_id=frame_id)


def test_rosbags_serializes_the_same_twist_and_twist_stamped(typestore):
    ts = typestore
    assert bytes(ts.serialize_cdr(rb_twist(ts, 0.5, -1.25), "geometry_msgs/msg/Twist")) == GOLDEN_TWIST
    for frame_id in ("base_link", "", "b", "odom_frame_long"):  # every padding length
        msg = ts.types["geometry_msgs/msg/TwistStamped"](header=rb_header(ts, STAMP_NS, frame_id),
                                                         twist=rb_twist(ts, 0.5, -1.25))
        theirs = bytes(ts.serialize_cdr(msg, "geometry_msgs/msg/TwistStamped"))
        ours = cdr.encode_twist_stamped(cdr.TwistStamped(STAMP_NS, frame_id, cdr.Twist.planar(0.5, -1.25)))
        assert ours == theirs, frame_id
        back = ts.deserialize_cdr(ours, "geometry_msgs/msg/TwistStamped")
        assert (back.header.frame_id, back.twist.linear.x, back.twist.angular.z) == (frame_id, 0.5, -1.25)


def test_rosbags_odometry_decodes_and_matches_ours(typestore):
    ts = typestore
    np = pytest.importorskip("numpy")
    t = ts.types
    yaw = -2.0
    msg = t["nav_msgs/msg/Odometry"](
        header=rb_header(ts, STAMP_NS, "odom"), child_frame_id="base_footprint",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=3.0, y=4.0, z=0.0),
                                             orientation=t["geometry_msgs/msg/Quaternion"](
                                                 x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))),
            covariance=np.arange(36, dtype=np.float64)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=rb_twist(ts, 0.25, 0.5),
                                                          covariance=np.ones(36, dtype=np.float64)))
    theirs = bytes(ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))
    odom = cdr.decode_odometry(theirs)
    assert (odom.frame_id, odom.child_frame_id, odom.x, odom.y, odom.vx, odom.wz) == \
        ("odom", "base_footprint", 3.0, 4.0, 0.25, 0.5)
    assert odom.yaw == pytest.approx(yaw) and odom.stamp_ns == STAMP_NS
    ours = cdr.encode_odometry(odom, pose_covariance=tuple(float(i) for i in range(36)),
                               twist_covariance=(1.0,) * 36)
    assert len(ours) == len(theirs)
    back = ts.deserialize_cdr(ours, "nav_msgs/msg/Odometry")
    assert back.child_frame_id == "base_footprint" and back.pose.pose.position.y == 4.0
    assert back.twist.twist.angular.z == 0.5 and back.pose.pose.orientation.z == pytest.approx(math.sin(yaw / 2))


def test_rosbags_agrees_on_type_names_and_hashes(typestore):
    for mt in (rz.TWIST, rz.TWIST_STAMPED, rz.ODOMETRY):
        assert typestore.hash_rihs01(mt.ros_name) == mt.rihs01


# --- rmw_zenoh keys ------------------------------------------------------------------------------
def test_type_names_and_hashes():
    assert rz.TWIST.dds_type == "geometry_msgs::msg::dds_::Twist_" and rz.TWIST.rihs01 == TWIST_HASH
    assert rz.TWIST_STAMPED.dds_type == "geometry_msgs::msg::dds_::TwistStamped_"
    assert rz.TWIST_STAMPED.rihs01 == STAMPED_HASH
    assert rz.ODOMETRY.dds_type == "nav_msgs::msg::dds_::Odometry_" and rz.ODOMETRY.rihs01 == ODOM_HASH
    assert rz.TWIST.type_hash(humble=True) == "TypeHashNotSupported"
    with pytest.raises(ValueError, match="geometry_msgs/msg/Twist"):
        rz.dds_type_name("Twist")


def test_data_keys():
    twist = rz.TopicType(rz.TWIST, TWIST_HASH)
    assert rz.topic_key(0, "/cmd_vel", twist) == f"0/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}"
    assert rz.topic_key(3, "/robot1/cmd_vel", twist) == (
        f"3/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}")
    humble = rz.TopicType(rz.TWIST_STAMPED, rz.TWIST_STAMPED.type_hash(humble=True))
    assert rz.topic_key(0, "/cmd_vel", humble) == (
        "0/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/TypeHashNotSupported")
    assert rz.plain_key("/cmd_vel") == "cmd_vel" and rz.plain_key("/robot1/cmd_vel") == "robot1/cmd_vel"


def test_topic_resolution():
    assert rz.resolve_topic("", "cmd_vel") == "/cmd_vel"
    assert rz.resolve_topic("/robot1", "cmd_vel") == "/robot1/cmd_vel"
    assert rz.resolve_topic("robot1/", "/cmd_vel") == "/cmd_vel"  # absolute ignores the namespace
    assert rz.normalize_namespace("") == rz.normalize_namespace("/") == "/"
    assert rz.normalize_namespace("a/b/") == "/a/b"
    for bad in ("", "/", "~/cmd_vel", "cmd vel", "1cmd", "{ns}/cmd_vel"):
        with pytest.raises(ValueError, match="topic"):
            rz.resolve_topic("", bad)
    with pytest.raises(ValueError, match="namespace"):
        rz.normalize_namespace("robot-1")


# --- the attachment ------------------------------------------------------------------------------
def test_attachment_layout():
    gid = bytes(range(100, 116))
    att = rz.attachment(7, STAMP_NS, gid)
    assert len(att) == rz.ATTACHMENT_SIZE == 33
    assert att[0:8] == (7).to_bytes(8, "little")  # sequence number, int64 LE
    assert att[8:16] == STAMP_NS.to_bytes(8, "little")  # source timestamp ns, int64 LE
    assert att[16] == 16  # the gid's length (LEB128 of 16)
    assert att[17:33] == gid
    assert rz.parse_attachment(att) == (7, STAMP_NS, gid)
    with pytest.raises(ValueError, match="16 bytes"):
        rz.attachment(1, 0, b"short")
    with pytest.raises(ValueError, match="33 bytes"):
        rz.parse_attachment(att[:-1])
    with pytest.raises(ValueError, match="length byte"):
        rz.parse_attachment(att[:16] + b"\x08" + att[17:])


def test_attachment_is_the_zenoh_serialization_rmw_zenoh_uses():
    """rmw_zenoh serializes (int64 seq, int64 timestamp, 16-byte gid) with zenoh-ext; zenoh-python's
    ``z_serialize`` of the same tuple must give our bytes."""
    ext = pytest.importorskip("zenoh.ext")
    gid = bytes(range(16))
    ours = rz.attachment(42, STAMP_NS, gid)
    theirs = ext.z_serialize((ext.Int64(42), ext.Int64(STAMP_NS), gid)).to_bytes()
    assert ours == theirs


# --- the publisher GID ----------------------------------------------------------------------------
def xsum_test_buffer(n: int) -> bytes:
    """xxHash's sanity buffer (``XSUM_fillTestBuffer``): byte i is the top byte of PRIME32 * PRIME64^i."""
    out, gen = bytearray(), 2654435761
    for _ in range(n):
        out.append(gen >> 56)
        gen = (gen * 11400714785074694797) % 2**64
    return bytes(out)


# (length of the sanity buffer, XXH3_128bits low64, high64): xxHash's XSUM_testXXH128 vectors, seed 0.
# 222 is in the 129..240-byte branch, where rmw_zenoh's tokens (150-200 characters) fall.
XXH128_VECTORS = [(0, 0x6001C324468D497F, 0x99AA06D3014798D8), (12, 0x061A192713F69AD9, 0x6E3EFD8FC7802B18),
                  (222, 0xF1AEBD597CEC6B3A, 0x337E09641B948717), (2367, 0xCB37AEB9E5D361ED, 0xE89C0F6FF369B427)]


@pytest.mark.parametrize("n, low64, high64", XXH128_VECTORS)
def test_entity_gid_is_xxh3_128_low64_then_high64_little_endian(n, low64, high64):
    assert rz.entity_gid(xsum_test_buffer(n)) == struct.pack("<QQ", low64, high64)


# The publisher token of a bridge node on a session whose zid is GOLDEN_ZID, and the GID that
# rmw_zenoh's own code gives it (its simplified_XXH3_128bits, then memcpy low64, high64 as in
# liveliness::Entity::Entity), computed once from the ros2/rmw_zenoh sources.
GOLDEN_ZID = "1f2e3d4c5b6a7988"
GOLDEN_MP_TOKEN = (f"@ros2_lv/0/{GOLDEN_ZID}/0/1/MP/%/%/odvs_bridge/%cmd_vel/geometry_msgs::msg::dds_::Twist_/"
                   f"{TWIST_HASH}/::,10:,:,:,,")
GOLDEN_GID = bytes.fromhex("3244e252032c09b7f034932f9c0572b1")


def test_the_publisher_gid_is_rmw_zenohs_hash_of_its_whole_token():
    token = rz.entity_token("MP", 0, GOLDEN_ZID, 0, 1, "", "odvs_bridge", "/cmd_vel", rz.TopicType(rz.TWIST, TWIST_HASH))
    assert token == GOLDEN_MP_TOKEN and len(token) == 177
    assert rz.entity_gid(token) == GOLDEN_GID
    assert rz.entity_gid(token.encode()) == GOLDEN_GID
    assert rz.entity_gid(token.removeprefix("@ros2_lv/")) != GOLDEN_GID  # the admin prefix is hashed too
    assert rz.format_gid(GOLDEN_GID) == "32.44.e2.52.03.2c.09.b7.f0.34.93.2f.9c.05.72.b1"  # as ros2 topic info -v


# --- graph tokens --------------------------------------------------------------------------------
def test_node_and_publisher_tokens_exact():
    twist = rz.TopicType(rz.TWIST, TWIST_HASH)
    assert rz.node_token(0, ZID, 0, "", "odvs_bridge") == f"@ros2_lv/0/{ZID}/0/0/NN/%/%/odvs_bridge"
    assert rz.entity_token("MP", 0, ZID, 0, 1, "/", "odvs_bridge", "/cmd_vel", twist) == (
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%/odvs_bridge/%cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}/::,10:,:,:,,")
    odom = rz.TopicType(rz.ODOMETRY, "TypeHashNotSupported")
    assert rz.entity_token("MS", 42, ZID, 0, 2, "/robot1", "odvs_bridge", "/robot1/odom", odom) == (
        f"@ros2_lv/42/{ZID}/0/2/MS/%/%robot1/odvs_bridge/%robot1%odom/nav_msgs::msg::dds_::Odometry_/"
        "TypeHashNotSupported/::,10:,:,:,,")
    assert rz.node_token(0, ZID, 0, "/a/b", "n") == f"@ros2_lv/0/{ZID}/0/0/NN/%/%a%b/n"
    with pytest.raises(ValueError, match="MP or MS"):
        rz.entity_token("SS", 0, ZID, 0, 1, "/", "n", "/t", twist)


ROBOT_MS = ("@ros2_lv/0/1f2e3d4c/3/17/MS/%/%/diff_drive_controller/%cmd_vel/"
            f"geometry_msgs::msg::dds_::TwistStamped_/{STAMPED_HASH}/::,10:,:,:,,")


def test_parse_subscription_token_and_find_the_command_type():
    e = rz.parse_token(ROBOT_MS)
    assert (e.domain_id, e.zid, e.node_id, e.entity_id, e.kind) == (0, "1f2e3d4c", "3", "17", "MS")
    assert (e.enclave, e.namespace, e.node_name, e.topic) == ("/", "/", "diff_drive_controller", "/cmd_vel")
    assert (e.dds_type, e.type_hash, e.qos) == ("geometry_msgs::msg::dds_::TwistStamped_", STAMPED_HASH, "::,10:,:,:,,")
    tt = rz.command_subscriber_type(e, 0, "/cmd_vel")
    assert tt == rz.TopicType(rz.TWIST_STAMPED, STAMPED_HASH)
    assert rz.command_subscriber_type(e, 1, "/cmd_vel") is None  # another domain
    assert rz.command_subscriber_type(e, 0, "/robot1/cmd_vel") is None  # another topic
    mp = rz.parse_token(ROBOT_MS.replace("/MS/", "/MP/"))
    assert rz.command_subscriber_type(mp, 0, "/cmd_vel") is None  # a publisher is no subscriber
    humble = rz.parse_token(ROBOT_MS.replace(STAMPED_HASH, "TypeHashNotSupported"))
    assert rz.command_subscriber_type(humble, 0, "/cmd_vel").type_hash == "TypeHashNotSupported"  # copied
    other = rz.parse_token(ROBOT_MS.replace("TwistStamped_", "Accel_"))
    assert rz.command_subscriber_type(other, 0, "/cmd_vel") is None
    node = rz.parse_token(f"@ros2_lv/0/{ZID}/0/0/NN/%/%robot1/odvs_bridge")
    assert node.kind == "NN" and node.namespace == "/robot1" and node.topic == ""


def test_parse_our_own_tokens_back():
    tt = rz.TopicType(rz.TWIST, TWIST_HASH)
    e = rz.parse_token(rz.entity_token("MP", 5, ZID, 0, 1, "/robot1", "odvs_bridge", "/robot1/cmd_vel", tt))
    assert (e.domain_id, e.kind, e.namespace, e.node_name, e.topic, e.dds_type, e.type_hash) == (
        5, "MP", "/robot1", "odvs_bridge", "/robot1/cmd_vel", tt.dds_type, TWIST_HASH)


@pytest.mark.parametrize("key, why", [
    ("odvs/alive/va/a1", "not under"),
    ("@ros2_lv/0/zid/0/0/NN/%/%", "at least 9"),
    ("@ros2_lv/x/zid/0/0/NN/%/%/n", "domain"),
    ("@ros2_lv/0/zid/0/0/XX/%/%/n", "entity kind"),
    ("@ros2_lv/0/zid/0/0/NN/%/%/n/extra", "node token has 9"),
    ("@ros2_lv/0/zid/0/1/MS/%/%/n/%cmd_vel/T_/H", "13 chunks"),
    ("@ros2_lv/0/zid/0/1/MS/%/%/n/%cmd_vel/T_/H//", "empty chunk"),
])
def test_bad_tokens_are_refused_by_name(key, why):
    with pytest.raises(rz.TokenError, match=why):
        rz.parse_token(key)


def test_choose_command_type():
    twist, stamped = rz.TopicType(rz.TWIST, TWIST_HASH), rz.TopicType(rz.TWIST_STAMPED, STAMPED_HASH)
    assert rz.choose_command_type([], rz.TWIST) is None
    assert rz.choose_command_type([stamped], rz.TWIST) == stamped
    assert rz.choose_command_type([twist, stamped, stamped], rz.TWIST) == stamped  # most subscribers
    assert rz.choose_command_type([twist, stamped], rz.TWIST) == twist  # a tie: the preferred one
    assert rz.choose_command_type([stamped, twist], rz.TWIST_STAMPED) == stamped


# --- the driver's configuration (no Zenoh) ---------------------------------------------------------
def test_ros2_config_defaults_and_resolution():
    cfg = Ros2Config()
    assert (cfg.mode, cfg.domain_id, cfg.namespace, cfg.cmd_topic, cfg.odom_fqn) == (
        "rmw_zenoh", 0, "/", "/cmd_vel", "/odom")
    assert cfg.fallback == rz.TopicType(rz.TWIST, TWIST_HASH)
    cfg = Ros2Config(namespace="robot1", message="twist_stamped", humble=True, odom_topic="")
    assert cfg.cmd_topic == "/robot1/cmd_vel" and cfg.odom_fqn is None
    assert cfg.fallback == rz.TopicType(rz.TWIST_STAMPED, "TypeHashNotSupported")
    cfg = ros2_config_from_dict({"connect": ["tcp/127.0.0.1:7447"], "fallback_message": "twist_stamped"})
    assert cfg.connect == ("tcp/127.0.0.1:7447",) and cfg.fallback.message is rz.TWIST_STAMPED


@pytest.mark.parametrize("values, key", [
    ({"mode": "dds"}, "ros2.mode"), ({"domain_id": 300}, "ros2.domain_id"), ({"domain_id": True}, "ros2.domain_id"),
    ({"message": "Twist"}, "ros2.message"), ({"fallback_message": "auto"}, "ros2.fallback_message"),
    ({"humble": "yes"}, "ros2.humble"), ({"namespace": "robot-1"}, "ros2.namespace"),
    ({"topic": "~/cmd_vel"}, "ros2.topic"), ({"odom_topic": "od om"}, "ros2.odom_topic"),
    ({"node_name": "odvs/bridge"}, "ros2.node_name"), ({"frame_id": "a\x00"}, "ros2.frame_id"),
    ({"connect": "tcp/1.2.3.4:7447"}, "ros2.connect"), ({"detect_timeout_s": -1}, "ros2.detect_timeout_s"),
])
def test_ros2_config_errors_name_the_key(values, key):
    with pytest.raises(Ros2ConfigError, match=key.replace(".", r"\.")):
        Ros2Config(**values)


def test_ros2_config_from_dict_refuses_unknown_keys():
    with pytest.raises(Ros2ConfigError, match=r"robot\.toml: ros2\.domain: unknown key"):
        ros2_config_from_dict({"domain": 0}, source="robot.toml")
    with pytest.raises(Ros2ConfigError, match=r"robot\.toml: ros2\.mode"):
        ros2_config_from_dict({"mode": "x"}, source="robot.toml")


def test_the_bridge_reads_its_ros2_table_and_refuses_a_bad_key_by_name(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from robot_bridge.config import load_bridge
    from runtime.config import file_layer, flag_layer

    good = tmp_path / "robot.toml"
    good.write_text('[bridge]\nrobot = "r1"\ndriver = "ros2"\n\n[ros2]\nconnect = ["tcp/192.168.1.20:7447"]\n'
                    'namespace = "robot1"\nmessage = "twist_stamped"\n')
    cfg = load_bridge([file_layer(good), flag_layer({"ros2.domain_id": 3})])[0].ros2  # a flag overrides the table
    assert cfg.connect == ("tcp/192.168.1.20:7447",) and cfg.cmd_topic == "/robot1/cmd_vel"
    assert cfg.message == "twist_stamped" and cfg.domain_id == 3
    bad = tmp_path / "bad.toml"
    bad.write_text('[bridge]\nrobot = "r1"\ndriver = "ros2"\n\n[ros2]\nconect = ["tcp/1.2.3.4:7447"]\n')
    out = subprocess.run([sys.executable, "-m", "robot_bridge.cli", "run", "--config", str(bad), "--listen",
                          "tcp/127.0.0.1:0"], cwd=str(Path(__file__).resolve().parents[1]), capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 3, out.stderr
    assert "ros2.conect" in out.stderr and "Traceback" not in out.stderr


def test_a_huge_hostile_token_gives_a_short_error_that_still_names_it():
    from robot_bridge.ros2.rmw_zenoh import TokenError, parse_token

    for key in ("@ros2_lv/0/" + "x" * 100_000, "@ros2_lv/0/z/1/2/" + "Q" * 50_000 + "/e/ns/node",
                "other/" + "y" * 100_000):
        with pytest.raises(TokenError) as info:
            parse_token(key)
        text = str(info.value)
        assert len(text) < 400, len(text)
        assert text.startswith(repr(key)[:40])
