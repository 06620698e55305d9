"""``Ros2Driver`` against a stand-in for a ROS 2 robot on 127.0.0.1, no ROS installed.

The robot's ``rmw_zenohd`` router is a Python Zenoh session in **router** mode; it also plays the
robot's nodes (its cmd_vel subscriber with its graph token, its odometry publisher), as rmw_zenoh
peers attached to that router would. The driver's session is a **client** of it, as on a real robot.
What is checked is what the robot would see: keys, CDR payloads (decoded), the 33-byte attachment,
the graph tokens, the Twist -> TwistStamped switch, plain mode, odometry back, and the bridge's safety
core (``run_bridge`` with this driver) bringing the robot to rest when its holder hangs or dies. The
publisher GID in the attachment is the golden one of tests/test_ros2_cdr.py (a session with that
zid); the robot's odometry shows in ``odvs-bridge status``, the bridge's log and its recording.

Free ports, bounded loops (every wait has a deadline), every session closed, threads joined.
"""
from __future__ import annotations

import contextlib
import json
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from protocol import keys
from protocol.messages import Command, LeaseReply, LeaseRequest, decode, encode
from runtime.session import SessionConfig, free_port, open_session, wait_for_peers, zenoh_config
from robot_bridge.config import BridgeConfig
from robot_bridge.ros2 import cdr
from robot_bridge.ros2 import rmw_zenoh as rz
from robot_bridge.ros2.driver import Ros2Config, Ros2ConfigError, Ros2Driver, make_ros2_driver

from bridge_peers import bridge_in_thread
from runtime.wait import wait_until
from test_bridge_process import REPO, BridgeProcess
from test_ros2_cdr import GOLDEN_GID, GOLDEN_MP_TOKEN, GOLDEN_ZID
from viewer import recording as rv

pytestmark = pytest.mark.timeout(60)
TWIST_KEY = rz.topic_key(0, "/cmd_vel", rz.TopicType(rz.TWIST, rz.TWIST.rihs01))
STAMPED_KEY = rz.topic_key(0, "/cmd_vel", rz.TopicType(rz.TWIST_STAMPED, rz.TWIST_STAMPED.rihs01))
ODOM_KEY = rz.topic_key(0, "/odom", rz.TopicType(rz.ODOMETRY, rz.ODOMETRY.rihs01))
QUICK = dict(detect_timeout_s=0.5)




@dataclass(frozen=True)
class Received:
    t: float  # time.monotonic() of arrival
    key: str
    payload: bytes
    attachment: bytes | None

    def twist(self) -> cdr.Twist:
        """The command, whichever of the two types it was sent as (told by its key)."""
        if "TwistStamped_" in self.key:
            return cdr.decode_twist_stamped(self.payload).twist
        return cdr.decode_twist(self.payload)


class FakeRobot:
    """The robot's side, played by the router session: a plain subscriber on every command key, the
    graph tokens of its nodes, its odometry publisher."""

    def __init__(self, session, watch: str = "0/cmd_vel/**") -> None:
        self.session = session
        self.received: list[Received] = []
        self._entities = [session.declare_subscriber(watch, self._on)]
        self.tokens: list = []

    def _on(self, sample) -> None:
        att = sample.attachment
        self.received.append(Received(time.monotonic(), str(sample.key_expr), sample.payload.to_bytes(),
                                      None if att is None else att.to_bytes()))

    def declare_cmd_vel_subscriber(self, message: rz.MessageType, type_hash: str, topic: str = "/cmd_vel",
                                   node: str = "diff_drive_controller", entity_id: int = 17):
        """The graph token rmw_zenoh declares for the robot's cmd_vel subscription."""
        key = rz.entity_token("MS", 0, "1f2e3d4c5b6a", 3, entity_id, "/", node, topic, rz.TopicType(message, type_hash))
        token = self.session.liveliness().declare_token(key)
        self.tokens.append(token)
        return token

    def graph(self) -> list[str]:
        return sorted(str(r.ok.key_expr) for r in self.session.liveliness().get("@ros2_lv/**", timeout=1.0)
                      if r.ok is not None)

    def close(self) -> None:
        for t in self.tokens:
            t.undeclare()
        for e in self._entities:
            e.undeclare()


@pytest.fixture
def router():
    """The robot's router on a free loopback port: (session, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(SessionConfig(mode="router", listen=(endpoint,)))
    try:
        yield session, endpoint
    finally:
        session.close()


@pytest.fixture
def robot(router):
    r = FakeRobot(router[0])
    try:
        yield r
    finally:
        r.close()


@contextlib.contextmanager
def client(endpoint: str):
    session = open_session(SessionConfig(mode="client", connect=(endpoint,)))
    try:
        assert wait_for_peers(session, 1, 20.0), "the router was not reached"
        yield session
    finally:
        session.close()


@contextlib.contextmanager
def client_with_zid(endpoint: str, zid: str):
    """A client session whose Zenoh id is ``zid`` (Zenoh's ``id`` setting), so its tokens are known."""
    import zenoh

    conf = zenoh_config(SessionConfig(mode="client", connect=(endpoint,)))
    conf.insert_json5("id", json.dumps(zid))
    session = zenoh.open(conf)
    try:
        assert str(session.info.zid()) == zid
        assert wait_for_peers(session, 1, 20.0), "the router was not reached"
        yield session
    finally:
        session.close()


@contextlib.contextmanager
def driver_on(endpoint: str, **cfg):
    with client(endpoint) as session:
        driver = Ros2Driver(session, Ros2Config(**{**QUICK, **cfg}))
        try:
            yield driver
        finally:
            driver.close()


def drive_until(driver, pred, v: float = 0.3, w: float = -0.4, timeout_s: float = 10.0,
                what: str = "a command reaching the robot"):
    """Send (v, w) every 20 ms until pred() holds (bounded): the first puts of a fresh client may
    precede the routes; the bridge re-sends at 20 Hz the same way."""
    def sent_and_seen():
        driver.send(v, w)
        return pred()
    return wait_until(sent_and_seen, timeout_s, what)


# --- rmw_zenoh mode ------------------------------------------------------------------------------
def test_commands_reach_a_plain_subscriber_with_the_attachment(router):
    session, endpoint = router
    got: list[Received] = []
    with client(endpoint) as third:
        sub = third.declare_subscriber(TWIST_KEY, lambda s: got.append(Received(
            time.monotonic(), str(s.key_expr), s.payload.to_bytes(),
            None if s.attachment is None else s.attachment.to_bytes())))
        try:
            with driver_on(endpoint) as driver:
                assert driver.key == TWIST_KEY  # nobody subscribes yet: the fallback, Twist with its hash
                t0 = time.time_ns()
                drive_until(driver, lambda: len(got) >= 5, 0.3, -0.4, what="5 commands at the plain subscriber")
                seq_sent = driver.seq + 1  # and the zero of close()
            wait_until(lambda: got[-1].twist() == cdr.Twist(), 10.0, "a zero twist at close")
            t1 = time.time_ns()
        finally:
            sub.undeclare()
    assert all(r.key == TWIST_KEY and len(r.payload) == 52 for r in got)
    assert all((r.twist().v, r.twist().w) == (0.3, -0.4) for r in got[:-1])
    assert all(r.attachment is not None and len(r.attachment) == 33 for r in got)
    atts = [rz.parse_attachment(r.attachment) for r in got]
    seqs = [a[0] for a in atts]
    assert seqs == sorted(set(seqs)) and 1 <= seqs[0] and seqs[-1] == seq_sent  # increasing, from 1
    assert len({a[2] for a in atts}) == 1  # one gid per publisher
    assert all(t0 <= a[1] <= t1 for a in atts)  # source timestamps: ns since the epoch, at sending


def test_the_attachment_carries_the_gid_rmw_zenoh_derives_from_the_publisher_token(router, robot):
    """The golden GID (rmw_zenoh's own code on this token) in every attachment; a new publisher (the
    TwistStamped switch) has its own token, hence its own GID, derived the same way."""
    _, endpoint = router
    with client_with_zid(endpoint, GOLDEN_ZID) as session:
        driver = Ros2Driver(session, Ros2Config(**QUICK))
        try:
            got = drive_until(driver, lambda: [r for r in robot.received if r.key == TWIST_KEY])
            assert {rz.parse_attachment(r.attachment)[2] for r in got} == {GOLDEN_GID}
            assert driver.publisher_token_key == GOLDEN_MP_TOKEN and driver.publisher_gid == GOLDEN_GID
            assert driver.status()["publisher_gid"] == rz.format_gid(GOLDEN_GID)
            robot.declare_cmd_vel_subscriber(rz.TWIST_STAMPED, rz.TWIST_STAMPED.rihs01)
            wait_until(lambda: driver.key == STAMPED_KEY, 10.0, "the switch to TwistStamped", detail=driver.status)
            stamped = drive_until(driver, lambda: [r for r in robot.received if r.key == STAMPED_KEY])
            new_gid = rz.entity_gid(driver.publisher_token_key)
            assert "/0/3/MP/" in driver.publisher_token_key and new_gid != GOLDEN_GID
            assert {rz.parse_attachment(r.attachment)[2] for r in stamped} == {new_gid}
        finally:
            driver.close()


def test_node_publisher_and_subscription_tokens_are_visible_on_the_router(router, robot):
    _, endpoint = router
    with driver_on(endpoint, namespace="robot1", node_name="odvs_bridge") as driver:
        zid = driver.zid
        expected = {
            f"@ros2_lv/0/{zid}/0/0/NN/%/%robot1/odvs_bridge",
            f"@ros2_lv/0/{zid}/0/1/MP/%/%robot1/odvs_bridge/%robot1%cmd_vel/geometry_msgs::msg::dds_::Twist_/"
            f"{rz.TWIST.rihs01}/::,10:,:,:,,",
            f"@ros2_lv/0/{zid}/0/2/MS/%/%robot1/odvs_bridge/%robot1%odom/nav_msgs::msg::dds_::Odometry_/"
            f"{rz.ODOMETRY.rihs01}/::,10:,:,:,,",
        }
        wait_until(lambda: expected <= set(robot.graph()), 10.0, "the node's tokens on the router", detail=robot.graph)
        assert driver.key == f"0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{rz.TWIST.rihs01}"
        assert driver.node_token_key in expected and driver.publisher_token_key in expected
    wait_until(lambda: not any(zid in k for k in robot.graph()), 10.0, "no token of the node after close()")


def test_switches_to_twist_stamped_when_the_robot_subscribes_with_it(router, robot):
    _, endpoint = router
    with driver_on(endpoint) as driver:
        assert driver.topic_type.message is rz.TWIST
        drive_until(driver, lambda: any(r.key == TWIST_KEY for r in robot.received))
        robot.declare_cmd_vel_subscriber(rz.TWIST_STAMPED, rz.TWIST_STAMPED.rihs01)  # e.g. Jazzy diff_drive
        wait_until(lambda: driver.topic_type.message is rz.TWIST_STAMPED, 10.0, "the switch to TwistStamped",
                   detail=driver.status)
        assert driver.key == STAMPED_KEY and driver.counters["type_switches"] == 1
        n = len(robot.received)
        stamped = drive_until(driver, lambda: [r for r in robot.received[n:] if r.key == STAMPED_KEY], 0.2, 0.1,
                              what="a TwistStamped at the robot")
        msg = cdr.decode_twist_stamped(stamped[0].payload)
        assert msg.frame_id == "base_link" and (msg.twist.v, msg.twist.w) == (0.2, 0.1)
        assert abs(msg.stamp_ns - time.time_ns()) < 5e9
        seq, _, _ = rz.parse_attachment(stamped[0].attachment)
        assert seq >= 1  # a new publisher: its own seq from 1, its own gid
        zid = driver.zid

        def our_publishers():
            return [k for k in robot.graph() if f"/{zid}/" in k and "/MP/" in k]

        # the MP token now says TwistStamped with the robot's hash, and the Twist one is gone
        wait_until(lambda: our_publishers() == [driver.publisher_token_key], 10.0, "one publisher token, the new one",
                   detail=our_publishers)
        assert driver.publisher_token_key.endswith(f"/geometry_msgs::msg::dds_::TwistStamped_/{rz.TWIST_STAMPED.rihs01}"
                                                   "/::,10:,:,:,,")


def test_detects_the_robot_type_and_hash_at_start(router, robot):
    """The robot is up first (a Humble one: no type hashes): the first command already matches it."""
    _, endpoint = router
    robot.declare_cmd_vel_subscriber(rz.TWIST_STAMPED, "TypeHashNotSupported")
    with driver_on(endpoint) as driver:
        assert driver.topic_type == rz.TopicType(rz.TWIST_STAMPED, "TypeHashNotSupported")
        assert driver.key == "0/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/TypeHashNotSupported"
        assert driver.counters["type_switches"] == 0
        got = drive_until(driver, lambda: [r for r in robot.received if r.key == driver.key])
        assert got[0].twist().v == 0.3


def test_a_fixed_message_type_is_kept_and_the_mismatch_counted(router, robot):
    _, endpoint = router
    robot.declare_cmd_vel_subscriber(rz.TWIST_STAMPED, rz.TWIST_STAMPED.rihs01)
    with driver_on(endpoint, message="twist") as driver:
        assert driver.key == TWIST_KEY
        robot.declare_cmd_vel_subscriber(rz.TWIST_STAMPED, rz.TWIST_STAMPED.rihs01, node="nav2", entity_id=18)
        wait_until(lambda: driver.counters["type_mismatch"] >= 1, 10.0, "the type mismatch counted", detail=driver.status)
        assert driver.key == TWIST_KEY and driver.counters["type_switches"] == 0


def test_close_sends_a_zero_twist_and_bad_input_sends_zeros(router, robot):
    _, endpoint = router
    with driver_on(endpoint) as driver:
        drive_until(driver, lambda: robot.received)
        for bad in ((float("nan"), 1.0), (0.2, float("inf")), ("fast", None)):  # never raises into the loop
            s0 = driver.seq

            def since():  # told apart from earlier sends still in flight by their attachment seq
                return [r for r in robot.received if rz.parse_attachment(r.attachment)[0] > s0]

            # repeated until one arrives: under load a DROP-congestion put may be dropped (20 Hz re-sends)
            drive_until(driver, since, *bad, what=f"a zero twist for the bad input {bad}")
            assert all(r.twist() == cdr.Twist() for r in since()), bad
        assert driver.counters["bad_input"] >= 3
        drive_until(driver, lambda: robot.received[-1].twist().v == 0.4, 0.4, 0.5)
        driver.close()
        wait_until(lambda: robot.received[-1].twist() == cdr.Twist(), 10.0, "a zero twist at close")
        driver.send(0.4, 0.5)  # after close: counted, nothing sent, no exception
        driver.close()  # idempotent
        assert driver.counters["after_close"] == 1


def test_odometry_is_decoded_into_last_odom(router, robot):
    session, endpoint = router
    odom = cdr.Odometry(1_700_000_000_500_000_000, "odom", "base_link", 1.25, -0.5, 0.3, 0.2, -0.1)
    with driver_on(endpoint) as driver:
        pub = session.declare_publisher(ODOM_KEY)
        try:
            gid = bytes(16)
            wait_until(lambda: pub.matching_status.matching, 10.0, "the driver's odometry subscription routed")
            pub.put(cdr.encode_odometry(odom), attachment=rz.attachment(1, time.time_ns(), gid))
            wait_until(lambda: driver.last_odom is not None, 10.0, "the odometry decoded", detail=driver.status)
            got = driver.last_odom
            assert (got.x, got.y, got.vx, got.wz, got.stamp_ns) == (1.25, -0.5, 0.2, -0.1, odom.stamp_ns)
            assert got.yaw == pytest.approx(0.3) and got.child_frame_id == "base_link"
            pub.put(b"\x00\x01\x00\x00garbage")  # a malformed sample: counted, the last good one kept
            wait_until(lambda: driver.counters["odom_bad"] == 1, 10.0, "the malformed sample counted")
            assert driver.last_odom == got and driver.status()["odom_age_s"] >= 0
        finally:
            pub.undeclare()


# --- plain mode (zenoh-bridge-ros2dds, zenoh-pico) -----------------------------------------------
def test_plain_mode_publishes_cdr_on_the_plain_key_without_attachment_or_tokens(router):
    session, endpoint = router
    robot = FakeRobot(session, watch="ns/**")
    try:
        with driver_on(endpoint, mode="plain", namespace="ns", message="twist_stamped") as driver:
            assert driver.key == "ns/cmd_vel"
            got = drive_until(driver, lambda: [r for r in robot.received if r.key == "ns/cmd_vel"], 0.1, 0.2)
            assert got[0].attachment is None
            msg = cdr.decode_twist_stamped(got[0].payload)
            assert (msg.twist.v, msg.twist.w, msg.frame_id) == (0.1, 0.2, "base_link")
            assert not [k for k in robot.graph() if driver.zid in k]  # no graph tokens in plain mode
            odom = cdr.Odometry(0, "odom", "base_link", 2.0, 3.0, 0.0, 0.0, 0.0)
            pub = session.declare_publisher("ns/odom")
            wait_until(lambda: pub.matching_status.matching, 10.0, "the driver's odometry subscription routed")
            pub.put(cdr.encode_odometry(odom))
            wait_until(lambda: driver.last_odom is not None, 10.0, "the odometry decoded", detail=driver.status)
            pub.undeclare()
            assert driver.last_odom == odom
    finally:
        robot.close()


def test_make_ros2_driver_opens_and_closes_its_own_client_session(router, robot):
    _, endpoint = router
    driver = make_ros2_driver(None, Ros2Config(connect=(endpoint,), **QUICK))
    try:
        assert driver.own_session
        assert drive_until(driver, lambda: robot.received)
    finally:
        driver.close()
    wait_until(lambda: not any(driver.zid in k for k in robot.graph()), 10.0, "no token of the driver after close()")
    with pytest.raises(RuntimeError, match="cannot open a Zenoh session"):
        make_ros2_driver(None, Ros2Config(connect=(f"tcp/127.0.0.1:{free_port()}",)))
    with pytest.raises(Ros2ConfigError, match=r"ros2\.connect"):
        make_ros2_driver(None, Ros2Config())


# --- the bridge's safety core with this driver ---------------------------------------------------
ROBOT = "r1"


def request(session, agent: str, op: str, epoch: int = 0) -> LeaseReply:
    body = encode(LeaseRequest(robot=ROBOT, agent=agent, op=op, epoch=epoch))
    replies = list(session.get(keys.lease_request(ROBOT, agent), payload=body, timeout=3.0))
    assert len(replies) == 1 and replies[0].ok is not None, replies
    return decode(LeaseReply, replies[0].ok.payload.to_bytes())


@pytest.mark.parametrize("how", ["hangs", "dies"])
def test_the_bridge_stops_the_ros2_robot_when_its_holder_hangs_or_dies(router, robot, how):
    """``run_bridge`` with ``Ros2Driver`` (both clients of the robot's router, like the agent): the
    holder drives, then stops sending (hangs: its token stays) or closes its session (dies). The
    robot's last twist must become zero, and no non-zero twist may follow the zeros."""
    _, endpoint = router
    cfg = Ros2Config(**QUICK)
    with bridge_in_thread(BridgeConfig(robot=ROBOT), SessionConfig(mode="client", connect=(endpoint,)),
                          state_dir=None, driver_factory=lambda session, robot_id: Ros2Driver(session, cfg)) as result:
        agent = open_session(SessionConfig(mode="client", connect=(endpoint,)))
        closed = False
        try:
            assert wait_for_peers(agent, 1, 20.0)
            token = agent.liveliness().declare_token(keys.alive_agent("va1"))
            # claims are refused until the bridge has seen the token: ask again until granted
            reply = wait_until(lambda: (r := request(agent, "va1", "claim")).ok and r, 20.0, "a granted claim", 0.05)
            accepted: list[int] = []
            fwd_sub = agent.declare_subscriber(keys.forwarded(ROBOT), lambda s: accepted.append(1))
            seq = 0

            def drive_one() -> bool:  # one command per poll: 20 Hz, until the bridge has accepted 10
                nonlocal seq
                seq += 1
                now = time.time()
                agent.put(keys.command(ROBOT, "va1"), encode(Command(robot=ROBOT, agent="va1", epoch=reply.epoch, seq=seq,
                                                              v=0.3, w=0.5, t_wall=now, rx_wall=now)))
                return len(accepted) >= 10
            wait_until(drive_one, 30.0, "10 commands accepted by the bridge", 0.05)
            fwd_sub.undeclare()
            wait_until(lambda: any(r.twist().v > 0.2 for r in robot.received), 10.0, "the robot moving")
            t_last_command = time.monotonic()
            if how == "dies":
                token.undeclare()
                agent.close()
                closed = True
            # the watchdog (0.5 s) or the revocation, then the ramp (0.12 s): at rest well within 3 s
            wait_until(lambda: robot.received and robot.received[-1].twist() == cdr.Twist()
                       and robot.received[-1].t > t_last_command, 10.0, "the robot at rest",
                       detail=lambda: robot.received[-3:])
            time.sleep(0.8)  # the stop burst ends; nothing non-zero may come after the first zero
            after = [r for r in robot.received if r.t > t_last_command]
            first_zero = next(i for i, r in enumerate(after) if r.twist() == cdr.Twist())
            assert all(r.twist() == cdr.Twist() for r in after[first_zero:]), after[first_zero:]
            assert all(r.twist().v <= 0.3 for r in after)  # ramping down, never up
            assert all(r.attachment is not None and len(r.attachment) == 33 for r in robot.received)
        finally:
            if not closed:
                agent.close()
    assert robot.received[-1].twist() == cdr.Twist()
    summary = result["summary"]
    assert summary["accepted"] >= 10
    if how == "hangs":
        assert summary["watchdog_trips"] >= 1, summary  # the watchdog, not a revocation, stopped it


@pytest.mark.timeout(60)
def test_a_bridge_process_with_driver_ros2_drives_the_robot_in_its_own_type_and_stops_it(router, robot):
    """``odvs-bridge run --driver ros2 --ros2-connect ROUTER``: the robot subscribes to cmd_vel as
    TwistStamped (its token says so), an agent claims and drives, then falls silent: the robot gets
    the agent's velocity as TwistStamped, then zeros within the watchdog, and nothing else."""
    import signal
    import subprocess
    import sys

    from bridge_peers import BridgePeers

    _, router_ep = router
    robot.declare_cmd_vel_subscriber(rz.TWIST_STAMPED, rz.TWIST_STAMPED.rihs01)
    listen = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "robot_bridge.cli", "run", "--robot", "r1", "--listen", listen,
                             "--driver", "ros2", "--ros2-connect", router_ep],
                            cwd=str(Path(__file__).resolve().parents[1]), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    peers = None
    try:
        peers = BridgePeers(listen)
        peers.join("va1")
        grant = peers.claim("va1")
        assert grant.ok, grant
        peers.drive("va1", grant.epoch, 0.3, -0.4, 1.0)
        t_silent = time.monotonic()
        moving = [r for r in robot.received if r.t < t_silent and abs(r.twist().linear[0]) > 0.2]
        assert moving and all("TwistStamped_" in r.key for r in moving), [r.key for r in robot.received[-3:]]
        assert moving[-1].twist().linear[0] == pytest.approx(0.3, abs=1e-6)
        wait_until(lambda: any(r.t > t_silent + 0.3 and r.twist().linear[0] == 0.0 for r in robot.received),
                   10.0, "a zero twist after the agent fell silent")
        zeros = [r.t for r in robot.received if r.t > t_silent and r.twist().linear[0] == 0.0]
        assert zeros[0] - t_silent < 0.5 + 0.35  # the watchdog (0.5 s) plus scheduling slack
        last_moving = max((r.t for r in robot.received if r.twist().linear[0] != 0.0), default=0.0)
        assert last_moving < zeros[0] + 0.05  # nothing moving after the zeros began
    finally:
        if peers is not None:
            peers.close()
        proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    assert proc.returncode == 0, out


# --- mutual TLS to the robot's router ---------------------------------------------------------------
def test_the_driver_reaches_a_robot_router_on_mutual_tls_and_a_plain_client_does_not(tmp_path):
    """``[ros2] tls_dir``: the bridge's own session to the robot's router on mutual TLS with the
    bridge's site certificate (no odvs ACL on that link). The router plays a robot configured with
    the site CA; a client without a certificate gets no link."""
    from security import authority as S

    auth = S.create_authority("odvs")
    for name, role, robot in (("robot-r1", "world", None), ("bridge-r1", "bridge", "r1")):
        S.write_node(tmp_path, auth, S.issue_node(auth, S.SiteNode(name, role, robot, ("127.0.0.1",))))
    endpoint = f"tls/127.0.0.1:{free_port()}"
    nodes = tmp_path / S.NODES_DIR
    with open_session(SessionConfig(mode="router", listen=(endpoint,), tls_dir=str(nodes / "robot-r1"),
                                    acl="off")) as router_session:
        robot = FakeRobot(router_session)
        try:
            with pytest.raises(Ros2ConfigError, match="tls/"):
                Ros2Config(connect=(endpoint.replace("tls/", "tcp/"),), tls_dir=str(nodes / "bridge-r1"))
            with pytest.raises(Ros2ConfigError, match="ros2:"):  # a directory without the files
                make_ros2_driver(None, Ros2Config(**QUICK, connect=(endpoint,), tls_dir=str(tmp_path / "none")))
            driver = make_ros2_driver(None, Ros2Config(**QUICK, connect=(endpoint,), tls_dir=str(nodes / "bridge-r1")))
            try:
                drive_until(driver, lambda: robot.received, what="a command reaching the robot over mutual TLS")
                assert robot.received[-1].twist().linear[0] == pytest.approx(0.3)
            finally:
                driver.close()
            for ep in (endpoint, endpoint.replace("tls/", "tcp/")):  # no client certificate; plain TCP
                with pytest.raises(RuntimeError, match="cannot open a Zenoh session"):
                    open_session(SessionConfig(mode="client", connect=(ep,))).close()
        finally:
            robot.close()


# --- the robot's odometry, shown by the bridge process ----------------------------------------------
def test_the_bridge_shows_the_robots_odometry_in_status_its_log_and_its_recording(router, tmp_path):
    """``odvs-bridge run --driver ros2 --rerun save:...``; the robot publishes odometry, then stops,
    then publishes again. ``odvs-bridge status`` (text and --json) shows the count, the pose and its
    age; the bridge logs the first sample, the stop (after ``ros2.odom_timeout_s``) and the return;
    the recording has the pose at ``/world/top/odom/r1`` (as the world map logs it: (x, -y))."""
    session, router_ep = router
    rrd = tmp_path / "bridge.rrd"
    bridge = BridgeProcess(tmp_path, "--driver", "ros2", "--ros2-connect", router_ep, "--rerun", f"save:{rrd}",
                           "--set", "ros2.detect_timeout_s=0.2", "--set", "ros2.odom_timeout_s=0.5")
    odom = cdr.Odometry(1_700_000_000_000_000_000, "odom", "base_link", 1.25, -0.5, 0.3, 0.2, -0.1)
    pub = session.declare_publisher(ODOM_KEY)
    seq = 0

    def publish_until(pred, what: str, timeout_s: float = 20.0):
        def one() -> object:  # one sample per poll (20 Hz), as a robot's odometry would come
            nonlocal seq
            seq += 1
            pub.put(cdr.encode_odometry(odom), attachment=rz.attachment(seq, time.time_ns(), bytes(16)))
            return pred()
        return wait_until(one, timeout_s, what, 0.05, detail=bridge.stderr)

    def status(*extra: str) -> str:
        done = subprocess.run([sys.executable, "-m", "robot_bridge.cli", "status", "--robot", ROBOT, "--connect",
                               bridge.endpoint, "--timeout", "10", *extra], cwd=REPO, capture_output=True,
                              text=True, timeout=30)
        assert done.returncode == 0, done.stderr
        return done.stdout.strip()

    try:
        wait_until(lambda: pub.matching_status.matching, 20.0, "the bridge's odometry subscription routed")
        publish_until(lambda: "odometry: first sample" in bridge.stderr(), "the bridge's first-sample line")
        assert "odometry: first sample from the robot on /odom: x 1.250 y -0.500 yaw 0.300" in bridge.stderr()
        text = status()
        print(text)
        assert text.startswith(f"odvs-bridge {ROBOT}: epoch 0, holder none, e-stop off, at rest; accepted 0")
        shown = re.search(r"; odometry: (\d+) received, last x 1\.250 y -0\.500 yaw 0\.300, (\d+\.\d\d) s ago$", text)
        assert shown and int(shown[1]) >= 1, text
        # the samples stopped while status ran: the stop is logged (after odom_timeout_s)
        wait_until(lambda: "odometry: none for" in bridge.stderr(), 10.0, "the bridge's odometry-stopped line",
                   detail=bridge.stderr)
        publish_until(lambda: "odometry: arriving again" in bridge.stderr(), "the bridge's odometry-back line")
        obj = json.loads(status("--json"))
        assert obj["odom_received"] >= int(shown[1]) and 0 <= obj["odom_age_s"] < 1e9
        assert (obj["odom_x"], obj["odom_y"], obj["odom_yaw"]) == (1.25, -0.5, pytest.approx(0.3))
    finally:
        pub.undeclare()
        try:
            rc = bridge.terminate()
            log = bridge.stderr()
        finally:
            bridge.kill()
    assert rc == 0, log
    assert log.count("odometry: first sample") == 1 and log.count("odometry: none for") >= 1, log
    data = rv.read_rrd(rrd)
    poses = rv.values(data, rv.odometry(ROBOT), "Points2D:positions")
    assert poses and all(p.value == [[1.25, 0.5]] for p in poses)  # (x, -y), like the world map
    assert all(p.wall is not None for p in poses)  # on the wall timeline every process shares
    labels = rv.values(data, rv.odometry(ROBOT), "Points2D:labels")
    assert labels and labels[-1].value[0].startswith(f"{ROBOT}: odometry (")
    assert rv.values(data, rv.odometry_heading(ROBOT), "Arrows2D:vectors")
    events = [r.value for r in rv.values(data, rv.robot_events(ROBOT), "TextLog:text")]
    assert any("odometry: first sample" in str(e) for e in events)
