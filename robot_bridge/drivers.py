"""Drivers: the last step from the safety core's output (v, w) to a platform.

A driver only transports what ``Motion`` decided (already clamped, ramped, watchdogged); it never
decides anything itself, so every driver gets the same safety core. The node calls ``send`` from
its control-loop thread only.

- ``SimDriver``: the simulated platform, ``WheelCommand`` on ``odvs/sim/robot/<r>/cmd_vel``.
  Congestion DROP (a late velocity is worse than none: the next one follows within a period),
  priority REAL_TIME, express (no batching delay).
- ``RecordingDriver``: in memory, for tests.

ROS 2 (rmw_zenoh, zenoh-bridge-ros2dds) and RBP/1 UDP drivers fit the same protocol; not built yet.
"""
from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

from protocol import keys
from protocol.messages import WheelCommand, encode

DRIVER_KINDS = ("sim",)


@runtime_checkable
class Driver(Protocol):
    def send(self, v: float, w: float) -> None:
        """Apply body velocities v (m/s) and w (rad/s) now."""

    def close(self) -> None:
        """Release the driver's resources (the node sends a zero command before)."""


class SimDriver:
    """Publishes ``WheelCommand`` for the simulated world (simworld subscribes to it)."""

    def __init__(self, session, robot: str) -> None:
        import zenoh

        self.robot = keys.check_id("robot", robot)
        self.seq = 0
        self._pub = session.declare_publisher(
            keys.sim_cmd_vel(robot), encoding=zenoh.Encoding("application/msgpack"),
            congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME, express=True)

    def send(self, v: float, w: float) -> None:
        if self._pub is None:
            raise RuntimeError("SimDriver: send after close")
        self.seq += 1
        self._pub.put(encode(WheelCommand(robot=self.robot, seq=self.seq, v=float(v), w=float(w),
                                          t_wall=time.time())))

    def close(self) -> None:
        if self._pub is not None:
            self._pub.undeclare()
            self._pub = None


class RecordingDriver:
    """Keeps every (v, w) sent, with the monotonic time of sending (tests)."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, float, float]] = []
        self.closed = False

    def send(self, v: float, w: float) -> None:
        self.sent.append((time.monotonic(), float(v), float(w)))

    def close(self) -> None:
        self.closed = True


def make_driver(kind: str, session, robot: str) -> Driver:
    if kind == "sim":
        return SimDriver(session, robot)
    raise ValueError(f"driver {kind!r} is not built (available: {', '.join(DRIVER_KINDS)})")
