"""``Ros2Driver``: the robot bridge's (v, w) to a ROS 2 robot's ``cmd_vel``, with no ROS installed.

Two wire modes, one per robot (they cannot talk to each other):

- ``rmw_zenoh`` (the robot runs ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` and its ``rmw_zenohd`` router):
  puts the CDR Twist or TwistStamped on ``<domain>/<topic>/<dds type>/<type hash>`` with the
  33-byte attachment on every sample, and declares a node (``NN``), a publisher (``MP``) and an
  odometry subscription (``MS``) token, so ``ros2 node list`` and ``ros2 topic info -v /cmd_vel``
  show the bridge. Twist or TwistStamped (``message = "auto"``): copied, type and hash, from the
  robot's own ``MS`` token for the topic, found by a liveliness get at start and followed by a
  liveliness subscriber afterwards (the publisher is re-declared when it changes); the
  ``fallback_message`` until a subscriber is visible.
- ``plain`` (zenoh-bridge-ros2dds, or a zenoh-pico microcontroller): the same CDR on the plain key
  ``[namespace/]cmd_vel``, no attachment, no tokens; ``message = "auto"`` means the fallback.

The session: in real use a **client**-mode session to the robot's router (``tcp/<robot>:7447``),
because rmw_zenoh routers do not forward between peers. ``make_ros2_driver`` opens one when
``Ros2Config.connect`` is set (the driver then owns and closes it); otherwise it uses the session
it is given. Feedback: the last ``nav_msgs/Odometry`` on ``odom_topic`` is kept in ``last_odom``;
``odometry()`` reports it to the bridge node (``robot_bridge.odometry``), which shows it in its
lease state, its log and its recording.

The publisher's GID (in every attachment) is the one rmw_zenoh would give it: the XXH3-128 of its
``MP`` liveliness key (``rmw_zenoh.entity_gid``), so ``message_info.publisher_gid`` on the robot
matches the GID ``ros2 topic info -v`` shows for the bridge.

Like every driver it decides nothing: the safety core has already clamped, ramped and watchdogged
(v, w). It never raises into the control loop: a non-finite input sends zeros, a failed put, a
malformed odometry payload or an unparsable graph token is counted in ``counters`` and logged at
most once per 5 s per kind. ``close()`` sends a zero twist, then undeclares everything.

Threads: ``send`` and ``close`` come from the control loop; the graph (liveliness) and odometry
callbacks come from Zenoh threads. ``self._lock`` guards the publisher, its token and seq.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

from msgspec import Meta

from runtime.config import (
    ConfigError,
    Layer,
    Schema,
    between,
    int_between,
    load,
    section,
)
from runtime.ratelimit import LogLimits, RateLimitedLog
from runtime.session import Endpoint

from ..odometry import OdometryReport, finite_or_none
from . import cdr
from . import rmw_zenoh as rz

log = logging.getLogger("odvs.bridge.ros2")

MODES = ("rmw_zenoh", "plain")
MESSAGES = ("auto", "twist", "twist_stamped")
_MESSAGE_TYPES = {"twist": rz.TWIST, "twist_stamped": rz.TWIST_STAMPED}
COUNTERS = ("sent", "publish_failed", "bad_input", "after_close", "odom_received", "odom_bad",
            "bad_token", "type_switches", "type_mismatch")
_NODE_ID = 0


Ros2ConfigError = ConfigError  # a refused ROS 2 driver configuration; the message names ``ros2.<key>``


@section("ros2")
class Ros2Config:
    """How the bridge reaches one ROS 2 robot (the ``[ros2]`` TOML table; every key optional)."""

    mode: Literal["rmw_zenoh", "plain"] = "rmw_zenoh"  # "plain": zenoh-bridge-ros2dds, zenoh-pico
    domain_id: int_between(0, 232) = 0  # ROS_DOMAIN_ID of the robot
    namespace: str = ""  # the bridge node's namespace, and the one relative topics resolve in
    topic: str = "cmd_vel"  # relative (in namespace) or absolute ("/robot1/cmd_vel")
    message: Literal["auto", "twist", "twist_stamped"] = "auto"  # auto: detect from the robot's MS token
    fallback_message: Literal["twist", "twist_stamped"] = "twist"  # auto, and no cmd_vel subscriber visible (or plain mode)
    humble: bool = False  # Humble: the type hash is the literal TypeHashNotSupported
    frame_id: Annotated[str, Meta(pattern="^[^\\x00]*$")] = "base_link"  # TwistStamped header.frame_id
    odom_topic: str = "odom"  # nav_msgs/Odometry feedback; "" for none
    # odometry samples further apart than this (wall seconds) are logged as stopped
    odom_timeout_s: between(0.01, 3600) = 1.0
    node_name: str = "odvs_bridge"  # as ros2 node list shows it
    connect: tuple[Endpoint, ...] = ()  # the robot's router, e.g. ("tcp/192.168.1.20:7447",): own client session
    # mutual TLS to the robot's router (its endpoints then tls/...): a node directory of odvs-site
    # (ca.pem, cert.pem, key.pem), e.g. the bridge's own; the odvs ACL is never applied to this link
    tls_dir: str = ""
    detect_timeout_s: between(0, 60) = 1.0  # the liveliness get at start (auto detection)

    def __post_init__(self) -> None:
        def bad(field: str, msg: str) -> Ros2ConfigError:
            return Ros2ConfigError(f"ros2.{field}: {msg}")

        object.__setattr__(self, "connect", tuple(self.connect))
        try:
            object.__setattr__(self, "namespace", rz.normalize_namespace(self.namespace))
        except ValueError as exc:
            raise bad("namespace", str(exc)) from None
        try:
            rz.resolve_topic(self.namespace, self.topic)
        except ValueError as exc:
            raise bad("topic", str(exc)) from None
        if self.tls_dir and any(not e.startswith("tls/") for e in self.connect):
            raise bad("tls_dir", "with mutual TLS every ros2.connect endpoint must be tls/..., got "
                                 f"{list(self.connect)!r}")
        if self.odom_topic:
            try:
                rz.resolve_topic(self.namespace, self.odom_topic)
            except ValueError as exc:
                raise bad("odom_topic", str(exc)) from None
        try:
            rz.check_name("node_name", self.node_name)
        except ValueError as exc:
            raise bad("node_name", str(exc)) from None

    @property
    def cmd_topic(self) -> str:
        """The fully qualified command topic (``/robot1/cmd_vel``)."""
        return rz.resolve_topic(self.namespace, self.topic)

    @property
    def odom_fqn(self) -> str | None:
        return rz.resolve_topic(self.namespace, self.odom_topic) if self.odom_topic else None

    @property
    def fallback(self) -> rz.TopicType:
        message = _MESSAGE_TYPES[self.message if self.message != "auto" else self.fallback_message]
        return rz.TopicType(message, message.type_hash(self.humble))


ROS2_KEYS = tuple(f.name for f in dataclasses.fields(Ros2Config))


def ros2_config_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Ros2Config:
    """A ``Ros2Config`` from the ``[ros2]`` table (errors name the source and ``ros2.<key>``)."""
    return load(Schema(Ros2Config, root="ros2"), [Layer(source, {"ros2": dict(data)})])[0]


class Ros2Driver:
    """Sends (v, w) to a ROS 2 robot's cmd_vel over Zenoh; keeps its last odometry.

    ``session``: an open Zenoh session that reaches the robot (a client of its router);
    ``own_session``: close it in ``close()`` (what ``make_ros2_driver`` does for ``cfg.connect``).
    Raises only here, at construction (a refused declaration), never from ``send``."""

    def _rl_warn(self, kind: str, msg: str, *args: Any) -> None:
        text = msg % args if args else msg
        self._rl.warn(kind, text.removeprefix("ros2 driver: "))

    def __init__(self, session, cfg: Ros2Config, *, own_session: bool = False) -> None:
        self.session = session
        self.cfg = cfg
        self.own_session = own_session
        self.counters = {name: 0 for name in COUNTERS}
        self.topic = cfg.cmd_topic
        # (the last good odometry, time.monotonic() of its arrival): one tuple, replaced whole by the
        # odometry callback, so a reader never pairs one sample with another's arrival time
        self._odom: tuple[cdr.Odometry, float] | None = None
        self.zid = str(session.info.zid())
        self._rmw = cfg.mode == "rmw_zenoh"
        self._lock = threading.Lock()
        self._rl = RateLimitedLog(log, LogLimits(burst=1, interval_s=5.0), prefix="ros2 driver: ")
        self._closed = False
        self._next_entity = 1
        self._pub = None  # guarded by _lock, with the next five
        self._pub_token = None
        self._pub_token_key: str | None = None
        self._gid = bytes(rz.GID_SIZE)  # the publisher's: entity_gid of its MP token (rmw_zenoh mode)
        self.seq = 0
        self.topic_type: rz.TopicType = cfg.fallback
        self._subscribers: dict[str, rz.TopicType] = {}  # MS token key -> what it wants (graph lock)
        self._graph_lock = threading.Lock()
        self._started = False
        self._node_token = self._odom_token = self._graph_sub = self._odom_sub = None
        self._odom_source = cfg.odom_fqn or ""  # the ROS topic, for the bridge's log lines
        try:
            self._start()
        except BaseException:
            self.own_session = False  # not constructed: the caller still owns the session
            self._undeclare_all()
            raise

    # --- declarations ---------------------------------------------------------------------------
    def _start(self) -> None:
        cfg, lv = self.cfg, self.session.liveliness()
        if self._rmw:
            self._node_token = lv.declare_token(self.node_token_key)
            # Graph: the get makes the choice at start synchronous (the first command already has the
            # robot's type); the subscriber follows changes after it. The get must come first: from a
            # client session, a liveliness get right after a history subscriber on the same keys
            # returned nothing (15 times out of 15, zenoh 1.10.2), the subscriber's history arriving later.
            if cfg.message == "auto" and cfg.detect_timeout_s > 0:
                self._snapshot_graph(cfg.detect_timeout_s)
            self._graph_sub = lv.declare_subscriber(f"{rz.ADMIN_SPACE}/{cfg.domain_id}/**", self._on_graph,
                                                    history=True)
        with self._lock:
            with self._graph_lock:
                chosen = self._chosen_locked()
            if cfg.message == "auto" and chosen is not None:
                self._declare_publisher_locked(chosen, "the robot's cmd_vel subscriber wants it")
            else:
                self._declare_publisher_locked(cfg.fallback, f"ros2.message = {cfg.message}" if cfg.message != "auto"
                                               else "no cmd_vel subscriber visible yet")
                self._check_mismatch_locked(chosen)
            self._started = True
        if cfg.odom_fqn is not None:
            if self._rmw:
                odom_type = rz.TopicType(rz.ODOMETRY, rz.ODOMETRY.type_hash(cfg.humble))
                key = rz.data_key(cfg.domain_id, cfg.odom_fqn, rz.ODOMETRY.dds_type, "*")  # any hash
                self._odom_sub = self.session.declare_subscriber(key, self._on_odom)
                self._odom_token = lv.declare_token(rz.entity_token(
                    "MS", cfg.domain_id, self.zid, _NODE_ID, self._take_entity_id(), cfg.namespace, cfg.node_name,
                    cfg.odom_fqn, odom_type))
            else:
                self._odom_sub = self.session.declare_subscriber(rz.plain_key(cfg.odom_fqn), self._on_odom)

    def _take_entity_id(self) -> int:
        n, self._next_entity = self._next_entity, self._next_entity + 1
        return n

    @property
    def node_token_key(self) -> str:
        return rz.node_token(self.cfg.domain_id, self.zid, _NODE_ID, self.cfg.namespace, self.cfg.node_name)

    @property
    def key(self) -> str:
        """The data key the commands go to now."""
        with self._lock:
            return self._key_of(self.topic_type)

    @property
    def publisher_token_key(self) -> str | None:
        with self._lock:
            return self._pub_token_key

    @property
    def publisher_gid(self) -> bytes:
        """The GID in the attachments now: ``rz.entity_gid(publisher_token_key)`` in rmw_zenoh mode."""
        with self._lock:
            return self._gid

    @property
    def last_odom(self) -> cdr.Odometry | None:
        odom = self._odom
        return None if odom is None else odom[0]

    @property
    def last_odom_at(self) -> float | None:
        """``time.monotonic()`` of the last good odometry's arrival."""
        odom = self._odom
        return None if odom is None else odom[1]

    def _key_of(self, tt: rz.TopicType) -> str:
        return rz.topic_key(self.cfg.domain_id, self.topic, tt) if self._rmw else rz.plain_key(self.topic)

    def _declare_publisher_locked(self, tt: rz.TopicType, why: str) -> None:
        """(Under _lock.) Publisher and MP token for ``tt``; the new ones before the old go, seq from 1
        and the new token's gid (a new publisher, as rmw_zenoh would make)."""
        import zenoh

        key = self._key_of(tt)
        pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                             priority=zenoh.Priority.REAL_TIME, express=True)
        token = token_key = None
        if self._rmw:
            try:
                token_key = rz.entity_token("MP", self.cfg.domain_id, self.zid, _NODE_ID, self._take_entity_id(),
                                            self.cfg.namespace, self.cfg.node_name, self.topic, tt)
                token = self.session.liveliness().declare_token(token_key)
            except BaseException:
                pub.undeclare()
                raise
        old_pub, old_token = self._pub, self._pub_token
        self._pub, self._pub_token, self._pub_token_key, self.topic_type = pub, token, token_key, tt
        # rmw_zenoh's rule: the GID is the hash of the entity's liveliness key (plain mode: unused)
        self._gid, self.seq = (rz.entity_gid(token_key) if token_key is not None else bytes(rz.GID_SIZE)), 0
        for ent in (old_token, old_pub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001 - the session may be going away
                    pass
        log.info("ros2 driver: commands as %s on %s (%s)%s", tt.message.ros_name, key, why,
                 f"; publisher GID {rz.format_gid(self._gid)}" if self._rmw else "")

    # --- the graph (rmw_zenoh): which type does the robot's cmd_vel subscriber want? -------------
    def _snapshot_graph(self, timeout_s: float) -> None:
        try:
            replies = self.session.liveliness().get(f"{rz.ADMIN_SPACE}/{self.cfg.domain_id}/**", timeout=timeout_s)
            for reply in replies:
                sample = reply.ok
                if sample is None:
                    continue
                with self._graph_lock:
                    self._note_token_locked(str(sample.key_expr), present=True)
        except Exception as exc:  # noqa: BLE001 - the subscriber still follows the graph
            log.warning("ros2 driver: graph snapshot failed (%s); following the liveliness subscriber", exc)

    def _note_token_locked(self, key: str, present: bool) -> None:
        """(Under _graph_lock.) Track one graph token; only command subscribers are kept."""
        try:
            entity = rz.parse_token(key)
        except rz.TokenError as exc:
            self.counters["bad_token"] += 1
            log.debug("ros2 driver: ignored a graph token: %s", exc)
            return
        tt = rz.command_subscriber_type(entity, self.cfg.domain_id, self.topic)
        if entity.kind == "MS" and entity.topic == self.topic and tt is None:
            self._rl_warn("unknown_type", "ros2 driver: %s/%s subscribes to %s with %s, which this driver does "
                             "not send (Twist, TwistStamped)", entity.namespace.rstrip("/"), entity.node_name,
                             self.topic, entity.dds_type)
        if tt is None:
            return
        if present:
            self._subscribers[key] = tt
        else:
            self._subscribers.pop(key, None)

    def _chosen_locked(self) -> rz.TopicType | None:
        """(Under _graph_lock.) The type the visible command subscribers want, or None."""
        return rz.choose_command_type(list(self._subscribers.values()), self.cfg.fallback.message)

    def _check_mismatch_locked(self, chosen: rz.TopicType | None) -> None:
        """(Under _lock; a fixed ros2.message.) Warn when the robot's subscriber wants another type."""
        if chosen is None or chosen == self.topic_type:
            return
        self.counters["type_mismatch"] += 1
        self._rl_warn("mismatch", "ros2 driver: the robot subscribes to %s as %s (hash %s) but this driver sends "
                         "%s (hash %s): the robot will ignore these commands; set ros2.message = \"auto\" or %s",
                         self.topic, chosen.message.ros_name, chosen.type_hash, self.topic_type.message.ros_name,
                         self.topic_type.type_hash, chosen.message.kind)

    def _on_graph(self, sample) -> None:
        import zenoh

        try:
            key = str(sample.key_expr)
            with self._graph_lock:
                self._note_token_locked(key, present=sample.kind == zenoh.SampleKind.PUT)
                chosen = self._chosen_locked()
            if chosen is None:
                return  # nobody visible (or left): keep the type in use, the robot returns with it
            with self._lock:
                if self._closed or not self._started or chosen == self.topic_type:
                    return
                if self.cfg.message != "auto":
                    self._check_mismatch_locked(chosen)
                    return
                was = self.topic_type.message.ros_name
                self._declare_publisher_locked(chosen, f"the robot's subscriber wants it; was {was}")
                self.counters["type_switches"] += 1
        except Exception as exc:  # noqa: BLE001 - a callback must never die
            self._rl_warn("graph", "ros2 driver: graph callback failed: %r", exc)

    # --- feedback -------------------------------------------------------------------------------
    def _on_odom(self, sample) -> None:
        try:
            odom = cdr.decode_odometry(sample.payload.to_bytes())
        except cdr.CdrError as exc:
            self.counters["odom_bad"] += 1
            self._rl_warn("odom", "ros2 driver: dropped a malformed odometry sample on %s: %s",
                             sample.key_expr, exc)
            return
        except Exception as exc:  # noqa: BLE001
            self.counters["odom_bad"] += 1
            self._rl_warn("odom", "ros2 driver: odometry callback failed: %r", exc)
            return
        self._odom = (odom, time.monotonic())
        self.counters["odom_received"] += 1

    def odometry(self) -> OdometryReport | None:
        """The odometry read so far, for the bridge node; None when ``odom_topic`` is empty."""
        if self.cfg.odom_fqn is None:
            return None
        odom = self._odom
        source = self._odom_source
        received, bad = self.counters["odom_received"], self.counters["odom_bad"]
        if odom is None:
            return OdometryReport(received, bad, None, timeout_s=self.cfg.odom_timeout_s, source=source)
        o, at = odom
        yaw = finite_or_none(o.yaw)
        return OdometryReport(received, bad, max(0.0, time.monotonic() - at), finite_or_none(o.x),
                              finite_or_none(o.y), None if yaw is None else math.remainder(yaw, math.tau),
                              timeout_s=self.cfg.odom_timeout_s, source=source)

    # --- the Driver protocol --------------------------------------------------------------------
    def _encode(self, tt: rz.TopicType, v: float, w: float, stamp_ns: int) -> bytes:
        twist = cdr.Twist.planar(v, w)
        if tt.message is rz.TWIST_STAMPED:
            return cdr.encode_twist_stamped(cdr.TwistStamped(stamp_ns, self.cfg.frame_id, twist))
        return cdr.encode_twist(twist)

    def _put_locked(self, v: float, w: float, last: bool = False) -> None:
        """(Under _lock.) One command. Congestion DROP for the 20 Hz stream (a blocked put must never
        stall the control loop, and the next one follows in 50 ms); the ``last`` one (the zero of
        ``close()``) is put with BLOCK, as nothing follows it."""
        stamp_ns = time.time_ns()
        payload = self._encode(self.topic_type, v, w, stamp_ns)
        self.seq += 1
        att = rz.attachment(self.seq, stamp_ns, self._gid) if self._rmw else None
        try:
            if last:
                import zenoh

                self.session.put(self._key_of(self.topic_type), payload, attachment=att,
                                 congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
                                 express=True)
            else:
                self._pub.put(payload, attachment=att)
            self.counters["sent"] += 1
        except Exception as exc:  # noqa: BLE001 - the next tick retries
            self.counters["publish_failed"] += 1
            self._rl_warn("put", "ros2 driver: publishing on %s failed: %r", self._key_of(self.topic_type), exc)

    def send(self, v: float, w: float) -> None:
        """Publish one Twist/TwistStamped (v = linear.x m/s, w = angular.z rad/s) now. Never raises:
        a non-finite or non-numeric value sends zeros (counted as bad_input)."""
        try:
            v, w = float(v), float(w)
            ok = math.isfinite(v) and math.isfinite(w)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            self.counters["bad_input"] += 1
            self._rl_warn("input", "ros2 driver: non-finite command (%r, %r): sending zeros", v, w)
            v = w = 0.0
        with self._lock:
            if self._closed:
                self.counters["after_close"] += 1
                return
            self._put_locked(v, w)

    def close(self) -> None:
        """A zero twist, then every declaration undone (the session too when owned). Idempotent."""
        with self._lock:
            if self._closed:
                return
            if self._pub is not None:
                self._put_locked(0.0, 0.0, last=True)
            self._closed = True
        self._undeclare_all()

    def _undeclare_all(self) -> None:
        # Callbacks check _closed; subscribers go first so no callback races the rest.
        with self._lock:
            self._closed = True
            pub, pub_token = self._pub, self._pub_token
            self._pub = self._pub_token = self._pub_token_key = None
        for ent in (self._graph_sub, self._odom_sub, pub_token, self._odom_token, pub, self._node_token):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001 - best effort on the way out
                    pass
        self._graph_sub = self._odom_sub = self._odom_token = self._node_token = None
        if self.own_session:
            self.own_session = False
            try:
                self.session.close()
            except Exception as exc:  # noqa: BLE001
                log.warning("ros2 driver: closing the robot session failed: %r", exc)

    def __enter__(self) -> Ros2Driver:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def status(self) -> dict:
        """What an operator wants to see: where commands go, as what, and the counters."""
        with self._lock:
            tt = self.topic_type
            out = {"mode": self.cfg.mode, "key": self._key_of(tt), "message": tt.message.ros_name,
                   "type_hash": tt.type_hash, "seq": self.seq,
                   "publisher_gid": rz.format_gid(self._gid) if self._rmw else None}
        with self._graph_lock:
            out["cmd_vel_subscribers"] = len(self._subscribers)
        odom_at = self.last_odom_at
        out["odom_age_s"] = None if odom_at is None else time.monotonic() - odom_at
        out.update(self.counters)
        return out


def open_robot_session(connect: Sequence[str], lease_ms: int | None = None, tls_dir: str = ""):
    """A client-mode Zenoh session to the robot's router (what rmw_zenoh robots need); raises
    ``RuntimeError`` naming the endpoints when the router cannot be reached. ``lease_ms``: the
    link lease (default ``SessionConfig``'s, 1 s: a robot gone from the WLAN is noticed then).
    ``tls_dir``: mutual TLS with that node directory's certificate (no odvs ACL on this link: the
    robot's graph is not odvs's key space)."""
    from runtime.session import SessionConfig, check_security_files, open_session

    lease = SessionConfig.lease_ms if lease_ms is None else lease_ms
    try:
        sc = SessionConfig(mode="client", connect=tuple(connect), lease_ms=lease,
                           **({"tls_dir": tls_dir, "acl": "off"} if tls_dir else {}))
        check_security_files(sc)
    except ValueError as exc:
        raise Ros2ConfigError(f"ros2: {exc}") from None
    return open_session(sc)


def make_ros2_driver(session, cfg: Ros2Config) -> Ros2Driver:
    """The driver for ``cfg``: over its own client session to ``cfg.connect`` when set (owned,
    closed with the driver), else over ``session`` (which must then reach the robot)."""
    if not cfg.connect:
        if session is None:
            raise Ros2ConfigError("ros2.connect: empty, and no session given: name the robot's router "
                                  "(e.g. [\"tcp/192.168.1.20:7447\"])")
        return Ros2Driver(session, cfg)
    own = open_robot_session(cfg.connect, tls_dir=cfg.tls_dir)
    try:
        return Ros2Driver(own, cfg, own_session=True)
    except BaseException:
        own.close()
        raise
