"""Where a Vision Agent's images come from: one interface, one implementation per kind of camera.

A source yields ``Captured`` images: the BGR image, its capture time on the world's clock
(simulated seconds for the simulator; the camera's own clock for a device), a sequence number and
the wall time at which it arrived (frame-to-command latency starts there). ``take(timeout)``
returns the newest image not yet taken, or None when none arrived in time; older unread images
are dropped and counted, because an agent must act on the present, not on a queue.

``ZenohCameraSource`` reads the simulated cameras (``odvs/cam/<id>/frame``). Real devices, video
files and network streams (OpenCV ``VideoCapture``) come later behind the same interface.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from protocol import keys
from protocol import messages as m

from .perception import image_of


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
    only stores bytes, so a Zenoh callback never blocks the session on a slow agent."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._item: tuple[bytes, float] | None = None
        self.received = 0
        self.dropped = 0

    def put(self, data: bytes) -> None:
        with self._cv:
            if self._item is not None:
                self.dropped += 1
            self._item = (data, time.time())
            self.received += 1
            self._cv.notify()

    def take(self, timeout: float) -> tuple[bytes, float] | None:
        with self._cv:
            if self._item is None:
                self._cv.wait(timeout)
            item, self._item = self._item, None
            return item


class ZenohCameraSource:
    """Frames of one camera published over Zenoh (the simulator, or a camera bridge).

    A frame that does not decode or validate is refused with a ``ValueError`` naming the
    problem, which the agent logs and counts; it never stops the agent."""

    def __init__(self, session, camera: str) -> None:
        self.camera = camera
        self._box = LatestFrame()
        self._sub = session.declare_subscriber(keys.frame(camera), lambda s: self._box.put(s.payload.to_bytes()))

    @property
    def received(self) -> int:
        return self._box.received

    @property
    def dropped(self) -> int:
        return self._box.dropped

    def take(self, timeout: float) -> Captured | None:
        item = self._box.take(timeout)
        if item is None:
            return None
        data, rx_wall = item
        frame, err = m.try_decode(m.Frame, data)
        if err is not None:
            raise ValueError(f"refused a frame of camera {self.camera}: {err}")
        if frame.camera != self.camera:
            raise ValueError(f"refused a frame: it names camera {frame.camera!r} on camera {self.camera!r}'s key")
        return Captured(image_of(frame), frame.t, frame.seq, rx_wall)

    def close(self) -> None:
        self._sub.undeclare()
