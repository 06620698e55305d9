"""The robot's own odometry as the bridge sees it: what a driver reports, and when to say so.

A driver that reads the robot's odometry (today ``Ros2Driver``: ``nav_msgs/Odometry``) has the
optional method ``odometry() -> OdometryReport``. The node reads it on every control-loop pass and

- puts it into every ``LeaseState`` it publishes (``odom_*`` fields), so ``odvs-bridge status``
  and any other tool show it without a connection to the robot;
- logs a line when the first sample arrives, when samples stop arriving for longer than the
  driver's ``timeout_s``, and when they come back (``OdomWatch``, below, decides which);
- records the pose in the Rerun recording beside the world map's robot
  (``viewer.recording.odometry``).

The pose is in the robot's own odometry frame (``odom``: where the robot started, as its wheel
encoders count), not in the world frame: it coincides with the map only where the robot's odometry
origin is the map's.

Pure: no clock, no threads. ``OdomWatch.check`` takes the time it is called at.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

REPEAT_S = 5.0  # at most one "stopped" line per this many seconds; outages in between are counted
NEVER_S = 5.0  # a driver that has read nothing this long after the start says so, once


@dataclass(frozen=True)
class OdometryReport:
    """What a driver read of the robot's odometry. Pose fields are None before the first sample."""

    received: int  # good samples since the driver started
    bad: int  # malformed samples dropped
    age_s: float | None  # seconds since the last good sample arrived (monotonic clock); None: none yet
    x: float | None = None  # m, in the robot's odometry frame
    y: float | None = None
    yaw: float | None = None  # rad, in [-pi, pi]
    timeout_s: float = 1.0  # samples further apart than this mean the odometry has stopped
    source: str = ""  # where it comes from, for log lines (e.g. the data key)

    def pose_text(self) -> str:
        if self.x is None or self.y is None or self.yaw is None:
            return "no pose yet"
        return f"x {self.x:.3f} y {self.y:.3f} yaw {self.yaw:.3f}"


POSITION_LIMIT_M = 1e6  # the wire's bound on a position (LeaseState.odom_x, odom_y)


def finite_or_none(value: float | None, limit: float = POSITION_LIMIT_M) -> float | None:
    """None for a value the wire cannot carry (NaN, inf, beyond ``limit``): odometry comes from the
    robot, and a bad sample must not break the bridge's lease state."""
    return None if value is None or not math.isfinite(value) or abs(value) > limit else float(value)


class OdomWatch:
    """Decides the odometry log lines: (level, text) pairs, ``level`` "info" or "warning".

    - the first sample: one line;
    - nothing after ``NEVER_S`` from the first check: one warning;
    - no sample for longer than ``report.timeout_s``: a warning, at most one per ``REPEAT_S``
      (an outage that starts sooner is counted and named in the next line);
    - samples again after a warned outage: one line with how long they were gone."""

    def __init__(self) -> None:
        self._started_at: float | None = None
        self._first = False
        self._never_said = False
        self._silent = False  # in an outage now
        self._said = False  # ... and its warning was written
        self._silent_line_at = -math.inf
        self._last_before = 0.0  # when the last sample before the outage arrived (the caller's clock)
        self._unsaid = 0  # outages since the last warning that got no line of their own

    def check(self, report: OdometryReport, now: float) -> list[tuple[str, str]]:
        if self._started_at is None:
            self._started_at = now
        lines: list[tuple[str, str]] = []
        where = f" on {report.source}" if report.source else ""
        if report.received == 0 or report.age_s is None:
            if not self._never_said and now - self._started_at >= NEVER_S:
                self._never_said = True
                lines.append(("warning", f"odometry: nothing received{where} in {NEVER_S:g} s"
                                         + (f" ({report.bad} malformed)" if report.bad else "")
                                         + ": is the robot publishing it?"))
            return lines
        if not self._first:
            self._first = True
            lines.append(("info", f"odometry: first sample from the robot{where}: {report.pose_text()}"))
        if report.age_s > report.timeout_s:
            if not self._silent:
                self._silent, self._last_before = True, now - report.age_s
                self._said = now - self._silent_line_at >= REPEAT_S
                if self._said:
                    self._silent_line_at = now
                    again = f"; {self._unsaid} more outage(s) since the last line" if self._unsaid else ""
                    self._unsaid = 0
                    lines.append(("warning", f"odometry: none for {report.age_s:.1f} s (more than "
                                             f"{report.timeout_s:g} s; {report.received} received, last "
                                             f"{report.pose_text()}){again}"))
                else:
                    self._unsaid += 1
        elif self._silent:
            self._silent = False
            if self._said:
                gap = (now - report.age_s) - self._last_before
                lines.append(("info", f"odometry: arriving again after {gap:.1f} s ({report.received} received, "
                                      f"{report.pose_text()})"))
        return lines
