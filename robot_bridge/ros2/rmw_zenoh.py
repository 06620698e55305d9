"""What rmw_zenoh (ROS 2 Humble, Jazzy, Kilted) puts on Zenoh, as pure functions: data keys, type
names and hashes, the per-sample attachment, graph liveliness tokens and their parser.

Mapping (from rmw_zenoh's ``docs/design.md`` and ``liveliness_utils.cpp``, summarised in
``robot_bridge/README.md``):

- a message on topic ``/robot1/cmd_vel`` of domain 0 is a Zenoh put on
  ``0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_<sha256>`` (``data_key``); on Humble
  the hash part is the literal ``TypeHashNotSupported``;
- the payload is the CDR of the message (``cdr.py``), and **every sample carries a 33-byte
  attachment** ``struct.pack("<qqB16s", seq, source_timestamp_ns, 16, gid)`` (``attachment``):
  the Zenoh serialization of (int64, int64, 16 bytes with their LEB128 length); rmw_zenoh drops a
  sample without it, silently;
- the ROS graph (``ros2 node list``, ``ros2 topic info -v``) is liveliness tokens under
  ``@ros2_lv/<domain>/``: a node ``.../<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<name>``, a
  publisher ``MP`` and a subscription ``MS`` add ``/<topic>/<dds type>/<type hash>/<qos>``
  (``node_token``, ``entity_token``); ``/`` inside a name becomes ``%``, so the root namespace and
  the default enclave are ``%``;
- an entity's GID (the one in the attachment, ``message_info.publisher_gid`` and
  ``ros2 topic info -v``) is not random: it is the XXH3-128 of the entity's whole liveliness key,
  ``@ros2_lv`` prefix included, its low 64 bits then its high 64 bits, each little-endian
  (``entity_gid``; rmw_zenoh's ``liveliness::Entity`` constructor in ``liveliness_utils.cpp``).

No Zenoh import here: everything is strings and bytes, tested without a network.
"""
from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import xxhash

ADMIN_SPACE = "@ros2_lv"
TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"  # Humble has no type hashes
ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")  # node, publisher, subscription, service, client
# reliable, volatile, keep-last depth 10, the rest default: rmw_zenoh writes only what differs
# from its default (reliable, volatile, keep-last 42, infinite deadline/lifespan, automatic liveliness)
QOS_RELIABLE_VOLATILE_10 = "::,10:,:,:,,"
ATTACHMENT_FORMAT = "<qqB16s"
ATTACHMENT_SIZE = struct.calcsize(ATTACHMENT_FORMAT)  # 33
GID_SIZE = 16


class TokenError(ValueError):
    """A liveliness key that is not an rmw_zenoh graph token."""


@dataclass(frozen=True)
class MessageType:
    """One ROS 2 message type as rmw_zenoh names it."""

    kind: str  # our short name: "twist", "twist_stamped", "odometry"
    ros_name: str  # geometry_msgs/msg/Twist
    rihs01: str  # RIHS01_<sha256 of the type description> (Iron and later)

    @property
    def dds_type(self) -> str:
        return dds_type_name(self.ros_name)

    def type_hash(self, humble: bool = False) -> str:
        return TYPE_HASH_NOT_SUPPORTED if humble else self.rihs01


def dds_type_name(ros_name: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_`` (the name rmw_zenoh puts in keys and tokens)."""
    parts = ros_name.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"expected a ROS type name like geometry_msgs/msg/Twist, got {ros_name!r}")
    pkg, sub, name = parts
    return f"{pkg}::{sub}::dds_::{name}_"


TWIST = MessageType("twist", "geometry_msgs/msg/Twist",
                    "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a")
TWIST_STAMPED = MessageType("twist_stamped", "geometry_msgs/msg/TwistStamped",
                            "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64")
ODOMETRY = MessageType("odometry", "nav_msgs/msg/Odometry",
                       "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0")
COMMAND_TYPES = {t.dds_type: t for t in (TWIST, TWIST_STAMPED)}  # what a cmd_vel subscriber may want


@dataclass(frozen=True)
class TopicType:
    """What a publisher needs to match a subscriber: the message and the exact type hash (copied
    from the subscriber's token when detected, so a Humble robot gives ``TypeHashNotSupported``)."""

    message: MessageType
    type_hash: str

    @property
    def dds_type(self) -> str:
        return self.message.dds_type


# --- names ---------------------------------------------------------------------------------------
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def check_name(what: str, name: str) -> str:
    """A ROS name token (node name, one part of a namespace or topic): ``[A-Za-z_][A-Za-z0-9_]*``."""
    if not isinstance(name, str) or not _TOKEN.match(name):
        raise ValueError(f"{what}: expected a ROS name ([A-Za-z_][A-Za-z0-9_]*), got {name!r}")
    return name


def normalize_namespace(namespace: str) -> str:
    """``""``, ``"/"`` -> ``"/"``; ``"robot1"``, ``"/robot1/"`` -> ``"/robot1"``."""
    if not isinstance(namespace, str):
        raise ValueError(f"namespace: expected a string, got {namespace!r}")
    stripped = namespace.strip("/")
    parts = stripped.split("/") if stripped else []
    for p in parts:
        check_name("namespace", p)
    return "/" + "/".join(parts)


def resolve_topic(namespace: str, topic: str) -> str:
    """The fully qualified topic name: a relative topic lives in the node's namespace
    (``cmd_vel`` in ``/robot1`` -> ``/robot1/cmd_vel``); an absolute one (``/cmd_vel``) does not."""
    if not isinstance(topic, str) or not topic.strip("/"):
        raise ValueError(f"topic: expected a ROS topic name like cmd_vel, got {topic!r}")
    if topic.startswith("~") or "{" in topic:
        raise ValueError(f"topic: private (~) and substituted ({{}}) names are not supported, got {topic!r}")
    parts = topic.strip("/").split("/")
    for p in parts:
        check_name("topic", p)
    if topic.startswith("/"):
        return "/" + "/".join(parts)
    ns = normalize_namespace(namespace)
    return ns.rstrip("/") + "/" + "/".join(parts)


def mangle(name: str) -> str:
    """A ROS name inside one key chunk: every ``/`` becomes ``%`` (the root ``/`` is ``%``)."""
    return name.replace("/", "%") if name else "%"


def demangle(chunk: str) -> str:
    return chunk.replace("%", "/")


# --- data keys -----------------------------------------------------------------------------------
def data_key(domain_id: int, topic: str, dds_type: str, type_hash: str) -> str:
    """``<domain>/<topic without its leading slash>/<dds type>/<type hash>`` (inner slashes stay)."""
    return f"{int(domain_id)}/{topic.strip('/')}/{dds_type}/{type_hash}"


def topic_key(domain_id: int, topic: str, topic_type: TopicType) -> str:
    return data_key(domain_id, topic, topic_type.dds_type, topic_type.type_hash)


def plain_key(topic: str) -> str:
    """zenoh-bridge-ros2dds (and a zenoh-pico robot): ``/robot1/cmd_vel`` -> ``robot1/cmd_vel``."""
    return topic.strip("/")


# --- the entity GID ------------------------------------------------------------------------------
def entity_gid(liveliness_key: str | bytes) -> bytes:
    """The 16-byte GID rmw_zenoh gives the entity whose liveliness token is ``liveliness_key``.

    rmw_zenoh (``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``, ``liveliness::Entity::Entity``)
    hashes the complete token key expression, ``@ros2_lv/...`` prefix included, with XXH3-128 (its
    ``simplified_XXH3_128bits`` is a portable copy of xxHash's ``XXH3_128bits``: default secret,
    seed 0) and copies ``low64`` then ``high64`` into the GID in host byte order, little-endian on
    every platform ROS 2 supports. That is the 128-bit digest as one little-endian integer. The same
    GID goes into every attachment (``PublisherData::publish``: ``entity_->copy_gid()``) and is what
    ``ros2 topic info -v`` prints for the publisher."""
    data = liveliness_key.encode("utf-8") if isinstance(liveliness_key, str) else bytes(liveliness_key)
    return xxhash.xxh3_128_intdigest(data).to_bytes(GID_SIZE, "little")


def format_gid(gid: bytes) -> str:
    """The GID as ``ros2 topic info -v`` prints it: two hex digits per byte, joined by dots."""
    return ".".join(f"{b:02x}" for b in bytes(gid))


# --- the attachment ------------------------------------------------------------------------------
def attachment(seq: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33 bytes rmw_zenoh requires on every sample: seq (int64, from 1 per publisher), source
    timestamp (int64 ns since the epoch), then the 16-byte publisher gid (``entity_gid`` of its
    ``MP`` token) with its length byte."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"gid: expected {GID_SIZE} bytes, got {len(gid)}")
    return struct.pack(ATTACHMENT_FORMAT, int(seq), int(source_timestamp_ns), GID_SIZE, bytes(gid))


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(seq, source_timestamp_ns, gid) of an rmw_zenoh attachment; ``ValueError`` when malformed."""
    data = bytes(data)
    if len(data) != ATTACHMENT_SIZE:
        raise ValueError(f"rmw_zenoh attachment: expected {ATTACHMENT_SIZE} bytes, got {len(data)}")
    seq, ts, n, gid = struct.unpack(ATTACHMENT_FORMAT, data)
    if n != GID_SIZE:
        raise ValueError(f"rmw_zenoh attachment: gid length byte is {n}, expected {GID_SIZE}")
    return seq, ts, gid


# --- graph tokens --------------------------------------------------------------------------------
def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node_name: str,
               enclave: str = "/") -> str:
    """``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>``."""
    return "/".join((ADMIN_SPACE, str(int(domain_id)), zid, str(node_id), str(node_id), "NN",
                     mangle(enclave), mangle(normalize_namespace(namespace)), check_name("node name", node_name)))


def entity_token(kind: str, domain_id: int, zid: str, node_id: int, entity_id: int, namespace: str,
                 node_name: str, topic: str, topic_type: TopicType, qos: str = QOS_RELIABLE_VOLATILE_10,
                 enclave: str = "/") -> str:
    """A publisher (``MP``) or subscription (``MS``) token: the node's chunks after its own
    ``<nid>/<entity id>/<kind>``, then ``/<topic>/<dds type>/<type hash>/<qos>``."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"entity kind: expected MP or MS, got {kind!r}")
    return "/".join((ADMIN_SPACE, str(int(domain_id)), zid, str(node_id), str(entity_id), kind,
                     mangle(enclave), mangle(normalize_namespace(namespace)), check_name("node name", node_name),
                     mangle(topic), topic_type.dds_type, topic_type.type_hash, qos))


@dataclass(frozen=True)
class GraphEntity:
    """One parsed graph token. Names are demangled (``/robot1``); topic fields are empty for NN."""

    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    enclave: str
    namespace: str
    node_name: str
    topic: str = ""
    dds_type: str = ""
    type_hash: str = ""
    qos: str = ""


def _shown(value: object, limit: int = 120) -> str:
    """repr() of a peer-given value, cut to ``limit`` characters (a hostile key can be megabytes)."""
    text = repr(str(value))
    return text if len(text) <= limit else text[: limit - 3] + "..."


def parse_token(key: str) -> GraphEntity:
    """Parse an rmw_zenoh liveliness key (raises ``TokenError`` naming what is wrong)."""
    parts = str(key).split("/")
    shown = _shown(key)
    if parts[0] != ADMIN_SPACE:
        raise TokenError(f"{shown}: not under {ADMIN_SPACE}/")
    if len(parts) < 9:
        raise TokenError(f"{shown}: {len(parts)} chunks, a graph token has at least 9")
    if any(not p for p in parts):
        raise TokenError(f"{shown}: empty chunk")
    # ASCII digits only ("²".isdigit() is True, int() refuses it) and bounded (int() refuses > 4300 digits)
    if not (parts[1].isascii() and parts[1].isdigit()) or len(parts[1]) > 9:
        raise TokenError(f"{shown}: domain {parts[1][:20]!r} is not a number (0-999999999)")
    kind = parts[5]
    if kind not in ENTITY_KINDS:
        raise TokenError(f"{shown}: entity kind {_shown(kind)} is not one of {', '.join(ENTITY_KINDS)}")
    base = dict(domain_id=int(parts[1]), zid=parts[2], node_id=parts[3], entity_id=parts[4], kind=kind,
                enclave=demangle(parts[6]), namespace=demangle(parts[7]), node_name=demangle(parts[8]))
    if kind == "NN":
        if len(parts) != 9:
            raise TokenError(f"{shown}: a node token has 9 chunks, not {len(parts)}")
        return GraphEntity(**base)
    if len(parts) != 13:
        raise TokenError(f"{shown}: a {kind} token has 13 chunks, not {len(parts)}")
    return GraphEntity(**base, topic=demangle(parts[9]), dds_type=parts[10], type_hash=parts[11], qos=parts[12])


def command_subscriber_type(entity: GraphEntity, domain_id: int, topic: str) -> TopicType | None:
    """The Twist or TwistStamped (with the token's own hash) that this entity subscribes to on
    ``topic`` of ``domain_id``; None when it is something else (another topic, a publisher, a
    node, or a subscriber of a type we do not send)."""
    if entity.kind != "MS" or entity.domain_id != domain_id or entity.topic != topic:
        return None
    message = COMMAND_TYPES.get(entity.dds_type)
    return TopicType(message, entity.type_hash) if message is not None else None


def choose_command_type(candidates: list[TopicType], preferred: MessageType) -> TopicType | None:
    """The type to publish given the command subscribers seen (one entry per subscriber): the one
    most subscribers want; on a tie the ``preferred`` message; None when there is none."""
    if not candidates:
        return None
    counts: dict[TopicType, int] = {}
    for c in candidates:
        counts[c] = counts.get(c, 0) + 1
    return max(counts, key=lambda c: (counts[c], c.message == preferred, c.type_hash != TYPE_HASH_NOT_SUPPORTED,
                                      c.dds_type, c.type_hash))
