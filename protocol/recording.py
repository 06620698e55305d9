"""The one thin door to Rerun: every process logs through a ``Viewer``, which costs nothing when off.

Modes (``--rerun MODE`` on every process):

* ``off`` (default): every call returns at once (one cached-bool test; rerun is never imported).
* ``save:PATH``: log into PATH (``.rrd``).
* ``connect:URL``: send to a running hub, e.g. ``connect:rerun+http://127.0.0.1:9876/proxy``.

Processes that use the same application id (``odvs``) and recording id (``--rerun-id``, chosen by
whoever launches the run) form one recording: live through one hub, or by opening their files
together. Entity paths are built by the functions below, so the layout is defined in one place:

    /agents/<va>/camera/detection    Points2D: where the agent sees the robot (image px)
    /agents/<va>/camera/heading      Arrows2D: its heading
    /agents/<va>/camera/target       Points2D: the current target (goal, gate or practice)
    /agents/<va>/learning/<name>     Scalars: episodes, success rate, ... (one series each)
    /agents/<va>/events              TextLog: claims, hand-overs, adoptions, refusals
    /robots/<r>/driver               StateChange: which agent drives, over time

Time: the ``sim`` timeline, simulated seconds (the world's clock); wall-clock log time is off so
that recordings of the same run compare equal.
"""
from __future__ import annotations

from typing import Any

APP_ID = "odvs"
TIMELINE = "sim"


def detection(agent: str) -> str:
    return f"/agents/{agent}/camera/detection"


def heading(agent: str) -> str:
    return f"/agents/{agent}/camera/heading"


def target(agent: str) -> str:
    return f"/agents/{agent}/camera/target"


def learning(agent: str, name: str) -> str:
    return f"/agents/{agent}/learning/{name}"


def events(agent: str) -> str:
    return f"/agents/{agent}/events"


def driver(robot: str) -> str:
    return f"/robots/{robot}/driver"


class ViewerModeError(ValueError):
    """A ``--rerun`` value that is not off, save:PATH or connect:URL."""


def parse_mode(mode: str) -> tuple[str, str]:
    if mode == "off":
        return "off", ""
    kind, sep, arg = mode.partition(":")
    if not sep or not arg or kind not in ("save", "connect"):
        raise ViewerModeError(f"--rerun {mode!r}: use off, save:PATH or connect:rerun+http://HOST:9876/proxy")
    return kind, arg


class Viewer:
    """Logging calls for one process. ``enabled`` is fixed at construction: when off no archetype
    is ever built and rerun is never imported."""

    def __init__(self, mode: str = "off", recording_id: str = "odvs", process: str = "") -> None:
        self.kind, self.target = parse_mode(mode)
        self.enabled = self.kind != "off"
        self._rec: Any = None
        if not self.enabled:
            return
        import rerun as rr

        self._rr = rr
        self._rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self._rec.set_log_time_enabled(False)
        if self.kind == "save":
            self._rec.set_sinks(rr.FileSink(self.target))
        else:
            self._rec.set_sinks(rr.GrpcSink(self.target))
        self.process = process

    def time(self, sim_s: float) -> None:
        if self.enabled:
            self._rec.set_time(TIMELINE, duration=float(sim_s))

    def point(self, path: str, u: float, v: float, radius: float = 4.0) -> None:
        if self.enabled:
            self._rec.log(path, self._rr.Points2D([[u, v]], radii=[radius]))

    def arrow(self, path: str, u: float, v: float, du: float, dv: float) -> None:
        if self.enabled:
            self._rec.log(path, self._rr.Arrows2D(origins=[[u, v]], vectors=[[du, dv]]))

    def scalar(self, path: str, value: float) -> None:
        if self.enabled:
            self._rec.log(path, self._rr.Scalars(float(value)))

    def text(self, path: str, message: str, level: str = "INFO") -> None:
        if self.enabled:
            self._rec.log(path, self._rr.TextLog(message, level=level))

    def state(self, path: str, value: str | None) -> None:
        """A state timeline lane (e.g. who drives); None or "" ends the current state."""
        if self.enabled:
            self._rec.log(path, self._rr.StateChange(state=[value or ""]))

    def close(self) -> None:
        if self.enabled and self._rec is not None:
            self._rec.disconnect()
            self._rec = None
            self.enabled = False
