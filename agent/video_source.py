"""Frames from OpenCV's ``cv2.VideoCapture``: a camera device, a video file or a network stream.

``VideoCaptureSource(spec)`` implements ``agent.camera_source.CameraSource`` for

* ``device:N`` (or ``device:/dev/videoN``): a local camera (V4L2 on Linux). The camera is asked for
  the agent's image size, for a one-frame buffer (low latency) and, given ``fps``, for that rate;
* ``file:PATH``: a video file, played at its own frame rate (or at ``fps``), once or in a ``loop``;
* ``url:URL``: a network stream OpenCV's FFMPEG backend reads (``rtsp://...``, an HTTP MJPEG stream,
  a file served over HTTP), opened and read with a timeout (``open_timeout_s``).

Frames. Every frame is a BGR uint8 array of the agent's image size (``size``, 640x480 by default):
grey or BGRA frames are converted, 16-bit ones scaled to 8 bits, and a frame of another size is
scaled uniformly to it - a frame of another aspect ratio is first cut to the target's aspect about
its centre (the sides of a wide frame, the top and bottom of a tall one), so that the mirror's ring
stays a circle. ``native_size`` tells the camera's own size.

Times. ``t`` of a file's frame is its index / fps (the file's own clock: it goes on counting through
loops); ``t`` of a device's or stream's frame is the agent's clock (``clock``, seconds since the agent
started; a monotonic clock since the source opened by default) when it was read. ``seq`` counts
frames from 0; ``rx_wall`` is the Unix time at which the frame was read.

Threads. A read thread decodes frames and keeps only the newest (``LatestFrame``): ``take`` never
waits for a decode and an unread frame that is replaced is counted in ``dropped``. A file is paced:
frame k is offered at its time k / fps after the first, so it plays in real time like a camera.

Ends. Open failures raise ``VideoSourceError`` (a ValueError) naming the source and what to check. A
file without ``loop`` is ``exhausted`` after its last frame; a device or stream that stops sending
is reopened up to ``reconnect`` times in a row (``reconnect_wait_s`` apart), then it is exhausted too.
An exhausted source's ``take`` waits its timeout and returns None, so the agent's frame timeout
lets go of control; ``end_reason`` says why it ended.
"""
from __future__ import annotations

import glob
import logging
import math
import threading
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from .camera_source import Captured, LatestFrame, _Mailboxed, parse_source

__all__ = ["VideoCaptureSource", "VideoSourceError", "to_agent_image"]

log = logging.getLogger("odvs.camera")


class VideoSourceError(ValueError):
    """A video source that cannot be opened or read; the message names it and what to check."""


def to_agent_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A decoded frame as a BGR uint8 (height, width, 3) image of ``size`` = (width, height): grey and
    BGRA converted, 16 bits scaled to 8, another aspect cut about the centre, then scaled uniformly."""
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img)
    if img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 1):
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    elif not (img.ndim == 3 and img.shape[2] == 3):
        raise VideoSourceError(f"a frame of shape {img.shape} is not an image")
    w, h = size
    ih, iw = img.shape[:2]
    if (iw, ih) == (w, h):
        return img
    if iw * h != ih * w:  # another aspect: cut the centre to the target's aspect first
        if iw * h > ih * w:
            cw = int(round(ih * w / h))
            x0 = (iw - cw) // 2
            img = img[:, x0:x0 + cw]
        else:
            ch = int(round(iw * h / w))
            y0 = (ih - ch) // 2
            img = img[y0:y0 + ch, :]
    shrink = img.shape[1] > w
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


class VideoCaptureSource(_Mailboxed):
    """A camera source over ``cv2.VideoCapture`` (see the module's doc)."""

    def __init__(self, spec: str, *, fps: float = 0.0, loop: bool = False, size: tuple[int, int] = (640, 480),
                 clock: Callable[[], float] | None = None, reconnect: int = 5, reconnect_wait_s: float = 1.0,
                 open_timeout_s: float = 5.0) -> None:
        kind, target = parse_source(spec)
        if kind == "zenoh":
            raise VideoSourceError("VideoCaptureSource: 'zenoh' is not an OpenCV source (use ZenohCameraSource)")
        if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps >= 0):
            raise VideoSourceError(f"{spec}: fps must be a number >= 0, got {fps!r}")
        if loop and kind != "file":
            raise VideoSourceError(f"{spec}: only a file: source can loop")
        self.spec, self.kind, self.target = spec, kind, target
        self.size = (int(size[0]), int(size[1]))
        self.loop = bool(loop)
        self.reconnect = int(reconnect)
        self.reconnect_wait_s = float(reconnect_wait_s)
        self.open_timeout_s = float(open_timeout_s)
        if clock is None:
            m0 = time.monotonic()
            clock = lambda: time.monotonic() - m0  # noqa: E731
        self.clock = clock
        self._box = LatestFrame()
        self._stop = threading.Event()
        self._done = threading.Event()
        self.end_reason: str | None = None
        self.reconnects = 0  # successful reopenings of a device or stream
        self.native_size: tuple[int, int] | None = None
        self._asked_fps = float(fps) if kind == "device" else 0.0
        cap = self._open()
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise VideoSourceError(f"{spec}: opened, but no frame could be read from it ({self._hint(decode=True)})")
        self.native_size = (int(first.shape[1]), int(first.shape[0]))
        if kind == "file":
            own = cap.get(cv2.CAP_PROP_FPS)
            self.fps = float(fps) if fps > 0 else (float(own) if own and math.isfinite(own) and own > 0 else 0.0)
            if not self.fps > 0:
                cap.release()
                raise VideoSourceError(f"{spec}: the file does not say its frame rate; give one ([camera] fps, --fps)")
            n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
            self.frame_count = int(n) if n and math.isfinite(n) and n > 0 else None
        else:
            own = cap.get(cv2.CAP_PROP_FPS)
            self.fps = float(own) if own and math.isfinite(own) and own > 0 else float(fps)
            self.frame_count = None
        if self.native_size != self.size:
            log.info("%s: frames of %dx%d are scaled to %dx%d", spec, *self.native_size, *self.size)
        self._cap = cap
        self._first = first
        self._thread = threading.Thread(target=self._run, name=f"capture-{kind}", daemon=True)
        self._thread.start()

    # --- the CameraSource interface -----------------------------------------------------------------
    @property
    def exhausted(self) -> bool:
        """No frame will come any more (end of file, a stream that did not come back, closed)."""
        return self._done.is_set()

    def take(self, timeout: float) -> Captured | None:
        item = self._box.take(timeout)
        return None if item is None else item[0]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=max(2.0, self.open_timeout_s + 1.0))

    def describe(self) -> str:
        w, h = self.native_size or (0, 0)
        rate = f"{self.fps:g} fps" if self.fps else "its own rate"
        count = f", {self.frame_count} frames" if self.frame_count else ""
        return f"{self.spec} ({w}x{h} at {rate}{count}{', looping' if self.loop else ''})"

    # --- opening ------------------------------------------------------------------------------------
    def _hint(self, decode: bool = False) -> str:
        if self.kind == "file":
            return ("is it a video this OpenCV build decodes? MJPG in .avi is written and read by "
                    "odvs-sim record-video" if decode else "is it a video file OpenCV's FFMPEG backend reads?")
        if self.kind == "device":
            found = sorted(glob.glob("/dev/video*"))
            return (f"is a camera connected and readable by this user, and not held by another program? "
                    f"devices here: {', '.join(found) if found else 'none (/dev/video* is empty)'}")
        return ("is the URL right, the camera reachable from this machine, and the stream RTSP or HTTP(S) "
                f"(e.g. MJPEG) that FFMPEG reads? opening waited at most {self.open_timeout_s:g} s")

    def _open(self) -> cv2.VideoCapture:
        if self.kind == "file":
            path = Path(self.target)
            if not path.exists():
                raise VideoSourceError(f"{self.spec}: no such file")
            if path.is_dir():
                raise VideoSourceError(f"{self.spec}: is a directory, not a video file")
            cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        elif self.kind == "device":
            index = int(self.target) if self.target.isdigit() else self.target
            cap = cv2.VideoCapture(index, cv2.CAP_ANY)
            if cap.isOpened():
                cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size[1])
                if self._asked_fps > 0:
                    cap.set(cv2.CAP_PROP_FPS, self._asked_fps)
        else:
            ms = int(1000 * self.open_timeout_s)
            cap = cv2.VideoCapture(self.target, cv2.CAP_FFMPEG,
                                   [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms])
        if not cap.isOpened():
            cap.release()
            what = {"file": "cannot open the video file", "device": f"cannot open camera device {self.target}",
                    "url": "cannot open the stream"}[self.kind]
            raise VideoSourceError(f"{self.spec}: {what} ({self._hint()})")
        return cap

    # --- the read thread ----------------------------------------------------------------------------
    def _put(self, img: np.ndarray, t: float, seq: int) -> None:
        self._box.put(Captured(to_agent_image(img, self.size), float(t), int(seq), time.time()))

    def _run(self) -> None:
        try:
            if self.kind == "file":
                self._run_file()
            else:
                self._run_live()
        except Exception as exc:  # noqa: BLE001 - the thread must end cleanly and say why
            self.end_reason = f"the read thread failed: {exc!r}"
            log.error("%s: %s", self.spec, self.end_reason)
        finally:
            if self.end_reason is None:
                self.end_reason = "closed" if self._stop.is_set() else "ended"
            try:
                self._cap.release()
            finally:
                self._done.set()

    def _run_file(self) -> None:
        k = 0  # frames offered
        in_pass = 1  # frames read in this pass through the file (the first is read already)
        img = self._first
        self._first = None
        start = time.monotonic()
        while not self._stop.is_set():
            if img is None:
                ok, img = self._cap.read()
                if not ok or img is None:
                    if self.loop and in_pass > 0:
                        self._cap.release()
                        self._cap = self._open()
                        in_pass = 0
                        img = None
                        continue
                    self.end_reason = f"end of file after {k} frames"
                    log.info("%s: %s", self.spec, self.end_reason)
                    return
                in_pass += 1
            delay = start + k / self.fps - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            self._put(img, k / self.fps, k)
            k += 1
            img = None

    def _run_live(self) -> None:
        seq = 0
        failures = 0  # reopen attempts since the last good frame
        img = self._first
        self._first = None
        while not self._stop.is_set():
            if img is None:
                ok, img = self._cap.read()
                if not ok or img is None:
                    img = None
                    failures += 1
                    if failures > self.reconnect:
                        self.end_reason = (f"no frames; gave up after {self.reconnect} reopen attempt"
                                           f"{'s' if self.reconnect != 1 else ''}")
                        log.warning("%s: %s", self.spec, self.end_reason)
                        return
                    log.warning("%s: no frame; reopening (attempt %d of %d)", self.spec, failures, self.reconnect)
                    self._cap.release()
                    if self._stop.wait(self.reconnect_wait_s):
                        return
                    try:
                        self._cap = self._open()
                        self.reconnects += 1
                    except VideoSourceError as exc:
                        log.warning("%s", exc)
                        self._cap = cv2.VideoCapture()  # not opened: its read fails, the next attempt follows
                    continue
                failures = 0
            self._put(img, self.clock(), seq)
            seq += 1
            img = None
