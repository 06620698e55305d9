"""Where a Vision Agent's images come from: one interface, one implementation per kind of camera.

A source yields ``Captured`` images: the BGR image, its capture time on the world's clock
(simulated seconds for the simulator; the camera's own clock for a device), a sequence number and
the wall time at which it arrived (frame-to-command latency starts there). ``take(timeout)``
returns the newest image not yet taken, or None when none arrived in time; older unread images
are dropped and counted, because an agent must act on the present, not on a queue.

``ZenohCameraSource`` reads the simulated cameras (``odvs/cam/<id>/frame``);
``agent.video_source.VideoCaptureSource`` reads a camera device, a video file or a network stream
through OpenCV's ``VideoCapture``. ``CaptureConfig`` (the ``[camera]`` section of an agent's
configuration) says which, ``open_source`` opens it, and ``locate_ring`` finds the mirror ring in
the first frames (``agent.ring_finder``) when the agent is told to (``ring = "auto"``).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Literal, Protocol

import numpy as np

from protocol import keys
from protocol import messages as m
from runtime.config import Count, NonNegative, Positive, int_between, section
from runtime.session import sized_payload

from .perception import image_of
from .ring_finder import Ring, RingNotFound, find_ring_frames


@dataclass(frozen=True)
class Captured:
    image: np.ndarray  # (height, width, 3) uint8 BGR
    t: float  # capture time, the world's seconds
    seq: int
    rx_wall: float  # Unix time it arrived


class CameraSource(Protocol):
    received: int
    dropped: int

    def take(self, timeout: float) -> Captured | None: ...

    def close(self) -> None: ...


class LatestFrame:
    """A one-slot mailbox: the newest item replaces an unread one (counted as dropped). Its ``put``
    only stores the item (bytes from Zenoh, a ``Captured`` from a capture thread), so a producer
    never blocks on a slow agent."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._item: tuple[Any, float] | None = None
        self.received = 0
        self.dropped = 0

    def put(self, data: Any) -> None:
        with self._cv:
            if self._item is not None:
                self.dropped += 1
            self._item = (data, time.time())
            self.received += 1
            self._cv.notify()

    def take(self, timeout: float) -> tuple[Any, float] | None:
        with self._cv:
            if self._item is None:
                self._cv.wait(timeout)
            item, self._item = self._item, None
            return item


class _Mailboxed:
    """The counters of a source that keeps its newest frame in ``self._box`` (a ``LatestFrame``)."""

    _box: LatestFrame

    @property
    def received(self) -> int:
        return self._box.received

    @property
    def dropped(self) -> int:
        return self._box.dropped


class ZenohCameraSource(_Mailboxed):
    """Frames of one camera published over Zenoh (the simulator, or a camera bridge).

    A frame that does not decode or validate is refused with a ``ValueError`` naming the
    problem, which the agent logs and counts; it never stops the agent."""

    def __init__(self, session, camera: str) -> None:
        self.camera = camera
        self._box = LatestFrame()
        self._sub = session.declare_subscriber(keys.frame(camera), self._on_frame)

    def _on_frame(self, sample) -> None:
        # an oversized payload is refused before it is copied out of Zenoh: its refusal (a str) is
        # what the frame loop takes, and reports
        data, why = sized_payload(sample.payload, m.Frame.MAX_BYTES, "frame")
        self._box.put(why if data is None else data)

    def take(self, timeout: float) -> Captured | None:
        item = self._box.take(timeout)
        if item is None:
            return None
        data, rx_wall = item
        frame, err = (None, data) if isinstance(data, str) else m.try_decode(m.Frame, data)
        if err is not None:
            raise ValueError(f"refused a frame of camera {self.camera}: {err}")
        if frame.camera != self.camera:
            raise ValueError(f"refused a frame: it names camera {frame.camera!r} on camera {self.camera!r}'s key")
        return Captured(image_of(frame), frame.t, frame.seq, rx_wall)

    def close(self) -> None:
        self._sub.undeclare()


# --- which source: the [camera] section of an agent's configuration -----------------------------------
SOURCE_KINDS = ("zenoh", "device", "file", "url")


def parse_source(spec: str) -> tuple[str, str]:
    """``"zenoh"`` | ``"device:N"`` (or ``device:/dev/videoN``) | ``"file:PATH"`` | ``"url:URL"`` (rtsp://,
    http(s):// MJPEG, anything OpenCV's FFMPEG backend opens) -> (kind, target). A ValueError names
    the forms otherwise."""
    forms = 'use "zenoh", "device:N", "file:PATH" or "url:rtsp://..." (or http://...)'
    if not isinstance(spec, str):
        raise ValueError(f"camera.source: must be a string, got {spec!r}; {forms}")
    if spec == "zenoh":
        return "zenoh", ""
    kind, sep, target = spec.partition(":")
    if not sep or kind not in SOURCE_KINDS or kind == "zenoh":
        raise ValueError(f"camera.source: {spec!r} is not a source; {forms}")
    if not target:
        raise ValueError(f"camera.source: {spec!r} names no {kind}; {forms}")
    if kind == "device" and not (target.isdigit() or target.startswith("/dev/")):
        raise ValueError(f"camera.source: {spec!r}: a device is an index (device:0) or a path (device:/dev/video0)")
    if kind == "url" and "://" not in target:
        raise ValueError(f"camera.source: {spec!r}: a URL has a scheme (url:rtsp://HOST/PATH, url:http://HOST/video.mjpg)")
    return kind, target


@section("camera")
class CaptureConfig:
    """Where an agent's frames come from and where its ring is [ours] (the ``[camera]`` section).

    ``ring = "config"``: the ring's centre is the learning preset's camera (cx, cy), the image centre;
    ``"auto"``: it is measured in the first ``ring_frames`` frames (``agent.ring_finder``) before the
    agent drives, and the states, the detector and the viewer use the measured centre."""

    source: str = "zenoh"  # zenoh | device:N | file:PATH | url:URL
    fps: NonNegative = 0.0  # file: play at this rate (0: the file's own); device: ask the camera for it (0: its default)
    loop: bool = False  # file: start again at its end (else the source is exhausted there)
    ring: Literal["config", "auto"] = "config"  # config | auto
    ring_frames: int_between(1, 1000) = 10  # frames the ring is measured in (the median of their estimates)
    ring_timeout_s: Positive = 10.0  # wall seconds to wait for those frames
    ring_tolerance_px: Positive = 12.0  # a measured radius this far from the state layout's rim is warned about
    open_timeout_s: Positive = 5.0  # url: bound on opening the stream and on each read (wall seconds)
    reconnect: Count = 5  # device/url: reopen attempts in a row after the stream fails, then it is exhausted
    reconnect_wait_s: Positive = 1.0  # wall seconds between reopen attempts

    def __post_init__(self) -> None:
        kind, _ = parse_source(self.source)
        if self.fps > 0 and kind not in ("file", "device"):
            raise ValueError(f"camera.fps: applies to a file: or device: source, not to {self.source!r} "
                             f"(its rate is the sender's)")
        if self.loop and kind != "file":
            raise ValueError(f"camera.loop: only a file: source can loop, the source is {self.source!r}")

    @property
    def kind(self) -> str:
        return parse_source(self.source)[0]


def open_source(cfg: CaptureConfig, session, camera: str, size: tuple[int, int] = (640, 480),
                clock: Callable[[], float] | None = None) -> CameraSource:
    """The camera source ``cfg`` names: Zenoh frames of ``camera`` over ``session``, or an OpenCV
    capture (frames resized to ``size``, times on ``clock``). An OpenCV source that cannot be opened
    raises ``agent.video_source.VideoSourceError`` (a ValueError) naming it and what to check."""
    if cfg.kind == "zenoh":
        return ZenohCameraSource(session, camera)
    from .video_source import VideoCaptureSource
    return VideoCaptureSource(cfg.source, fps=cfg.fps, loop=cfg.loop, size=size, clock=clock,
                              reconnect=cfg.reconnect, reconnect_wait_s=cfg.reconnect_wait_s,
                              open_timeout_s=cfg.open_timeout_s)


def locate_ring(source: CameraSource, frames: int = 10, timeout_s: float = 10.0, **kw) -> Ring:
    """The mirror ring measured in the next ``frames`` frames of ``source`` (``find_ring_frames``; keyword
    arguments go to ``find_ring``). Frames that do not decode are skipped. Raises RingNotFound (a
    ValueError) when no frame arrives within ``timeout_s`` wall seconds or the frames show no ring."""
    deadline = time.monotonic() + timeout_s
    images: list[np.ndarray] = []
    refused = 0
    while len(images) < frames:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        try:
            got = source.take(timeout=min(0.2, left))
        except ValueError:
            refused += 1
            continue
        if got is not None:
            images.append(got.image)
        elif getattr(source, "exhausted", False):
            break
    if not images:
        why = "the source ended" if getattr(source, "exhausted", False) else f"none arrived in {timeout_s:g} s"
        raise RingNotFound(f"cannot find the ring: no frame to measure it in ({why}"
                           f"{f'; {refused} refused' if refused else ''}); is the camera source sending?")
    return find_ring_frames(images, **kw)
