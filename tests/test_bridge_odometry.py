"""The robot's odometry as the bridge shows it, without a network: what ``BridgeCore`` puts into the
lease state, the status line ``odvs-bridge status`` prints from it, and the log lines ``OdomWatch``
decides (first sample, stopped, arriving again; rate-limited). The process-level test (a bridge
process with the ROS 2 driver, its status, log and recording) is in tests/test_ros2_zenoh.py."""
from __future__ import annotations

import math

from protocol.messages import LeaseState, decode, encode
from robot_bridge.cli import odometry_text
from robot_bridge.config import BridgeConfig
from robot_bridge.core import BridgeCore
from robot_bridge.epochs import EpochStore
from robot_bridge.odometry import NEVER_S, REPEAT_S, OdometryReport, OdomWatch


def report(received: int, age_s: float | None, x=1.25, y=-0.5, yaw=0.3, bad: int = 0) -> OdometryReport:
    return OdometryReport(received, bad, age_s, *((x, y, yaw) if age_s is not None else (None, None, None)),
                          timeout_s=1.0, source="/odom")


def states(odom: OdometryReport | None) -> list[LeaseState]:
    core = BridgeCore(BridgeConfig(), EpochStore(None))
    return [m for m in core.take_outbox(0.0, 1000.0, odom) if isinstance(m, LeaseState)]


# --- the lease state carries it -------------------------------------------------------------------
def test_the_lease_state_carries_the_drivers_odometry_and_nil_without_one():
    (st,) = states(report(412, 0.04))
    assert (st.odom_received, st.odom_age_s, st.odom_x, st.odom_y, st.odom_yaw) == (412, 0.04, 1.25, -0.5, 0.3)
    assert decode(LeaseState, encode(st)) == st
    (none_yet,) = states(report(0, None))
    assert (none_yet.odom_received, none_yet.odom_age_s, none_yet.odom_x) == (0, None, None)
    (no_driver_odom,) = states(None)  # the simulated platform: no odometry at all
    assert (no_driver_odom.odom_received, no_driver_odom.odom_age_s, no_driver_odom.odom_x) == (None, None, None)


def test_values_the_wire_cannot_carry_are_sent_as_nil_not_a_broken_lease_state():
    (st,) = states(OdometryReport(3, 0, 2e9, math.nan, 1e7, math.inf, source="/odom"))
    assert st.odom_received == 3 and st.odom_age_s == 1e9  # the age is clamped to the field's bound
    assert (st.odom_x, st.odom_y, st.odom_yaw) == (None, None, None)
    assert decode(LeaseState, encode(st)) == st


def test_the_status_line_says_the_count_the_pose_and_its_age():
    (st,) = states(report(412, 0.04))
    assert odometry_text(st) == "; odometry: 412 received, last x 1.250 y -0.500 yaw 0.300, 0.04 s ago"
    assert odometry_text(states(report(0, None))[0]) == "; odometry: none received yet"
    assert odometry_text(states(None)[0]) == ""  # the status line of a sim bridge is unchanged


# --- the log lines --------------------------------------------------------------------------------
def test_the_first_sample_a_stop_and_the_return_each_give_one_line():
    w = OdomWatch()
    assert w.check(report(0, None), 0.0) == []
    (first,) = w.check(report(1, 0.0), 0.1)
    assert first == ("info", "odometry: first sample from the robot on /odom: x 1.250 y -0.500 yaw 0.300")
    assert w.check(report(20, 0.05), 1.0) == []  # arriving: nothing to say
    (stopped,) = w.check(report(20, 1.2), 2.15)
    assert stopped[0] == "warning" and stopped[1].startswith("odometry: none for 1.2 s (more than 1 s; 20 received")
    assert w.check(report(20, 2.2), 3.15) == []  # the same outage: said once
    (back,) = w.check(report(21, 0.01), 3.5)
    assert back == ("info", "odometry: arriving again after 2.5 s (21 received, x 1.250 y -0.500 yaw 0.300)")


def test_stops_are_rate_limited_and_the_unsaid_ones_counted():
    w = OdomWatch()
    w.check(report(1, 0.0), 0.0)
    assert w.check(report(5, 1.5), 1.0)[0][0] == "warning"
    assert w.check(report(6, 0.0), 1.1)[0][0] == "info"
    # a flapping robot: outages within REPEAT_S of the last line get no line, nor does their return
    t = 1.2
    for n in range(3):
        assert w.check(report(6 + n, 1.5), t) == []
        assert w.check(report(7 + n, 0.0), t + 0.1) == []
        t += 0.3
    assert t < 1.0 + REPEAT_S
    (later,) = w.check(report(20, 1.5), 1.0 + REPEAT_S)
    assert later[0] == "warning" and later[1].endswith("; 3 more outage(s) since the last line")


def test_a_robot_that_never_sends_odometry_is_said_once():
    w = OdomWatch()
    assert w.check(report(0, None, bad=2), 0.0) == []
    assert w.check(report(0, None, bad=2), NEVER_S - 0.1) == []
    (line,) = w.check(report(0, None, bad=2), NEVER_S)
    assert line == ("warning", f"odometry: nothing received on /odom in {NEVER_S:g} s (2 malformed): "
                               "is the robot publishing it?")
    assert w.check(report(0, None), NEVER_S + 10) == []
