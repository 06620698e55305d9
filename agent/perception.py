"""Perception of a Vision Agent: find the robot in its camera's image (pixel position and heading).

The robot carries two colours: a red body disc and a smaller green marker at its front. The
detector thresholds the image in HSV, keeps the largest plausible blob of robot colours (connected
components), and measures it with moments:

* position: the centroid of the whole blob (body and marker). The marker lies inside the body disc,
  so the blob is the body's outline and its centroid the image of the robot's centre (up to the
  mirror's distortion across the robot, a fraction of a pixel; bench.detector measures it);
* heading: the image direction from the centroid of the body's red pixels to the centroid of the
  marker's green pixels (an image angle atan2(dv, du), the convention of protocol.messages).

It searches a window around the last sighting first (``window_px`` square) and the whole ring when
the robot is not found there, so a frame costs a fraction of a millisecond while tracking.

Everything here is image-space: the agent's camera is uncalibrated, so this module knows only the
ring's centre and radii in pixels. It must not import simworld (a deployed agent has no simulator);
it depends on numpy, cv2 and protocol only.

Pixel convention (protocol.messages): (u, v) has its origin at the top-left corner of the image, so
the centre of pixel (row i, column j) is (j + 0.5, i + 0.5).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import cv2
import numpy as np
from msgspec import Meta

from protocol.messages import Frame
from runtime.config import (
    Count,
    NonNegative,
    Positive,
    PositiveInt,
    int_between,
    section,
)

__all__ = ["DetectorConfig", "Sighting", "Detector", "image_of", "NOT_SEEN"]


# hue 0-179 (OpenCV's degrees / 2), saturation 0-255, value 0-255
HSV = tuple[int_between(0, 179), int_between(0, 255), int_between(0, 255)]


@section("detector")
class DetectorConfig:
    """What the robot looks like and where the image ring is. OpenCV HSV scale: hue 0-179 (degrees
    / 2), saturation and value 0-255. A hue range whose low end exceeds its high end wraps through 0
    (red straddles it). Defaults match simworld.render's default colours: body BGR (40, 40, 220)
    is hue 0, S 208, V 220; marker BGR (60, 220, 60) is hue 60, S 185, V 220."""

    body_hsv_lo: HSV = (165, 110, 70)
    body_hsv_hi: HSV = (15, 255, 255)
    marker_hsv_lo: HSV = (45, 110, 70)
    marker_hsv_hi: HSV = (80, 255, 255)
    # Pixels whose hue lies between the body's and the marker's (edge pixels blending the two
    # colours, after blur or JPEG) belong to the robot too; the split between body and marker is
    # at this hue, halfway between red and green, so blended pixels are shared fairly.
    split_hue: int_between(0, 179) = 30
    min_area_px: PositiveInt = 15  # smaller blobs are noise (the smallest robot image, at the rim of a 2.4 m camera, is ~50 px)
    max_area_px: PositiveInt = 4000  # larger ones are not the robot (the largest, next to a 1.8 m tripod, is ~700 px)
    marker_fraction: Annotated[float, Meta(gt=0, lt=1)] = 0.16  # marker area / robot area as drawn (0.4^2)
    window_px: int_between(16, 4096) = 96  # tracking window side; the robot image is at most ~30 px across
    blur_px: int_between(1, 15) = 3  # box blur before thresholding (odd; 1 = none): cuts sigma-40 noise to ~13
    cx: NonNegative = 320.0
    cy: NonNegative = 240.0
    r_blind_px: NonNegative = 10.0
    r_rim_px: Positive = 240.0
    lost_after: Count = 5  # frames after the last sighting during which the window is still tried first
    coarse_search: bool = True  # full search at half resolution, then a full-resolution window

    def __post_init__(self) -> None:
        for lo, hi in (("body_hsv_lo", "body_hsv_hi"), ("marker_hsv_lo", "marker_hsv_hi")):
            a, b = getattr(self, lo), getattr(self, hi)
            if a[1] > b[1] or a[2] > b[2]:
                raise ValueError(f"detector.{lo}: saturation/value must not exceed {hi}'s, got {a!r} vs {b!r}")
        if self.marker_hsv_lo[0] > self.marker_hsv_hi[0]:
            raise ValueError(f"detector.marker_hsv_lo: the marker's hue range must not wrap, got "
                             f"{self.marker_hsv_lo[0]} > {self.marker_hsv_hi[0]}")
        if not self.max_area_px > self.min_area_px:
            raise ValueError(f"detector.max_area_px: must be > min_area_px ({self.min_area_px}), got {self.max_area_px!r}")
        if self.blur_px % 2 != 1:
            raise ValueError(f"detector.blur_px: must be odd, got {self.blur_px!r}")
        if not self.r_blind_px < self.r_rim_px:
            raise ValueError(f"detector.r_blind_px: must be < r_rim_px ({self.r_rim_px:g}), got {self.r_blind_px!r}")


@dataclass(frozen=True)
class Sighting:
    """One frame's answer. Not seen: every number is 0. ``heading`` is an image angle
    atan2(dv, du) in [-pi, pi]; ``confidence`` in [0, 1]; ``area_px`` the blob's area and
    ``marker_area_px`` its marker's. When the marker is not visible (cut off at the rim, say) the
    heading is the last sighting's (0 without one) and the confidence at most 0.3.
    ``full_search`` tells whether the whole ring had to be searched (cost accounting)."""

    seen: bool
    u: float = 0.0
    v: float = 0.0
    heading: float = 0.0
    confidence: float = 0.0
    area_px: int = 0
    marker_area_px: int = 0
    full_search: bool = False


NOT_SEEN = Sighting(False)


class Detector:
    """Finds one robot in successive frames of one camera. Not thread-safe (it keeps the track)."""

    def __init__(self, cfg: DetectorConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else DetectorConfig()
        if not isinstance(self.cfg, DetectorConfig):
            raise ValueError(f"Detector: cfg must be a DetectorConfig, got {type(self.cfg).__name__}")
        self._rings: dict[tuple[int, int], tuple[np.ndarray, tuple[int, int, int, int]]] = {}
        self._small_rings: dict[tuple, np.ndarray] = {}
        self._last: Sighting | None = None
        self._misses = 0
        c = self.cfg
        # Hue -> class: 0 not robot, 1 body, 2 marker. Hues between the two colours count as robot.
        body_hues = self._hues(c.body_hsv_lo[0], c.body_hsv_hi[0])
        marker_hues = self._hues(c.marker_hsv_lo[0], c.marker_hsv_hi[0])
        lut = np.zeros(256, np.uint8)
        lut[list(body_hues)] = 1
        between = self._hues(c.body_hsv_hi[0], c.marker_hsv_lo[0]) if c.body_hsv_hi[0] < c.marker_hsv_lo[0] else set()
        for h in between:
            lut[h] = 2 if h >= c.split_hue else 1
        lut[list(marker_hues)] = 2
        self._hue_lut = lut
        self._ring(int(round(2 * c.cy)), int(round(2 * c.cx)))  # the usual frame size, ready before frame 1
        self._sv_lo = (0, min(c.body_hsv_lo[1], c.marker_hsv_lo[1]), min(c.body_hsv_lo[2], c.marker_hsv_lo[2]))
        self._sv_hi = (255, max(c.body_hsv_hi[1], c.marker_hsv_hi[1]), max(c.body_hsv_hi[2], c.marker_hsv_hi[2]))

    @staticmethod
    def _hues(lo: int, hi: int) -> set[int]:
        return set(range(lo, hi + 1)) if lo <= hi else set(range(lo, 180)) | set(range(0, hi + 1))

    # --- state ----------------------------------------------------------------------------------
    @property
    def last(self) -> Sighting | None:
        """The last sighting that saw the robot (None before the first or after ``reset``)."""
        return self._last

    def reset(self) -> None:
        """Forget the track: the next frame is searched in full."""
        self._last = None
        self._misses = 0

    @property
    def tracking(self) -> bool:
        return self._last is not None and self._misses <= self.cfg.lost_after

    # --- detection ------------------------------------------------------------------------------
    def detect(self, img: np.ndarray) -> Sighting:
        """Find the robot in a BGR uint8 image (H, W, 3). Raises ValueError for another shape or
        dtype; for any image of the right kind it returns a Sighting and never raises."""
        if not isinstance(img, np.ndarray):
            raise ValueError(f"detect: expected a numpy array, got {type(img).__name__}")
        if img.dtype != np.uint8:
            raise ValueError(f"detect: expected dtype uint8, got {img.dtype}")
        if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
            raise ValueError(f"detect: expected shape (H, W, 3) BGR, got {img.shape}")
        if not img.flags.c_contiguous and not (img.strides[2] == 1 and img.strides[1] == 3):
            img = np.ascontiguousarray(img)  # cv2 accepts row-strided views, not arbitrary strides
        ring, box = self._ring(img.shape[0], img.shape[1])
        found = None
        if self.tracking:
            found = self._search_window(img, ring, box, self._last.u, self._last.v)
        full = found is None
        if full:
            found = self._search(img, ring, box)
        if found is None:
            self._misses += 1
            return Sighting(False, full_search=True)
        s = Sighting(True, found[0], found[1], found[2], found[3], found[4], found[5], full)
        self._last = s
        self._misses = 0
        return s

    def _ring(self, h: int, w: int):
        key = (h, w)
        hit = self._rings.get(key)
        if hit is None:
            c = self.cfg
            jj = np.arange(w, dtype=np.float64) + 0.5 - c.cx
            ii = np.arange(h, dtype=np.float64) + 0.5 - c.cy
            r2 = ii[:, None] ** 2 + jj[None, :] ** 2
            ring = ((r2 > c.r_blind_px ** 2) & (r2 <= c.r_rim_px ** 2)).astype(np.uint8) * 255
            x0 = int(np.clip(math.floor(c.cx - c.r_rim_px), 0, w))
            x1 = int(np.clip(math.ceil(c.cx + c.r_rim_px), 0, w))
            y0 = int(np.clip(math.floor(c.cy - c.r_rim_px), 0, h))
            y1 = int(np.clip(math.ceil(c.cy + c.r_rim_px), 0, h))
            if len(self._rings) > 8:  # a stream of odd-sized images must not grow this forever
                self._rings.clear()
            hit = self._rings[key] = (ring, (x0, y0, x1, y1))
        return hit

    def _search_window(self, img, ring, box, u, v):
        half = self.cfg.window_px // 2
        for _ in range(2):
            j, i = int(round(u - 0.5)), int(round(v - 0.5))
            win = (max(box[0], j - half), max(box[1], i - half), min(box[2], j + half), min(box[3], i + half))
            found = self._measure(img, ring, win, bounds=box)
            if found is None:
                return None
            if not found[6]:
                return found
            # The blob touches the window's edge: it may be cut. Re-centre once on what was found.
            u, v = found[0], found[1]
        return None

    def _search(self, img, ring, box):
        """The whole ring. Coarse to fine: the ring's bounding box at half resolution (a quarter of
        the pixels; area averaging also halves the noise) finds the blob, a window at full
        resolution measures it. Falls back to a full-resolution search if the window rejects it."""
        x0, y0, x1, y1 = box
        if self.cfg.coarse_search and x1 - x0 >= 16 and y1 - y0 >= 16:
            small, small_ring = self._coarse(img, ring, box)
            found = self._measure(small, small_ring, (0, 0, small.shape[1], small.shape[0]),
                                  max(2, self.cfg.min_area_px // 4), self.cfg.max_area_px)
            if found is None:
                return None
            fine = self._search_window(img, ring, box, x0 + 2.0 * found[0], y0 + 2.0 * found[1])
            if fine is not None:
                return fine
        return self._measure(img, ring, box)

    def _coarse(self, img, ring, box):
        x0, y0, x1, y1 = box
        size = ((x1 - x0) // 2, (y1 - y0) // 2)
        small = cv2.resize(img[y0:y0 + 2 * size[1], x0:x0 + 2 * size[0]], size, interpolation=cv2.INTER_AREA)
        key = (ring.shape, box)
        small_ring = self._small_rings.get(key)
        if small_ring is None:
            # A half-resolution pixel is in the ring only if all four of its full-resolution pixels are.
            sub = ring[y0:y0 + 2 * size[1], x0:x0 + 2 * size[0]]
            small_ring = cv2.resize(sub, size, interpolation=cv2.INTER_AREA)
            small_ring = np.where(small_ring == 255, 255, 0).astype(np.uint8)
            if len(self._small_rings) > 8:
                self._small_rings.clear()
            self._small_rings[key] = small_ring
        return small, small_ring

    def _measure(self, img, ring, win, min_area=None, max_area=None, bounds=None):
        """Best robot blob inside window ``win`` = (x0, y0, x1, y1): (u, v, heading, confidence,
        area, marker area, touches an edge of the window inside ``bounds`` (where the blob could
        continue beyond it)) or None."""
        x0, y0, x1, y1 = win
        min_area = self.cfg.min_area_px if min_area is None else min_area
        max_area = self.cfg.max_area_px if max_area is None else max_area
        if x1 - x0 < 1 or y1 - y0 < 1:
            return None
        c = self.cfg
        # Blur a margin wider than the window so that pixels at its edge are blurred like the rest.
        m = c.blur_px // 2
        h_img, w_img = img.shape[:2]
        bx0, by0, bx1, by1 = max(0, x0 - m), max(0, y0 - m), min(w_img, x1 + m), min(h_img, y1 + m)
        roi = img[by0:by1, bx0:bx1]
        if c.blur_px > 1:
            roi = cv2.blur(roi, (c.blur_px, c.blur_px))
        roi = roi[y0 - by0:y1 - by0, x0 - bx0:x1 - bx0]
        hsv = cv2.cvtColor(roi, cv2.COLOR_BGR2HSV)
        sv = cv2.inRange(hsv, self._sv_lo, self._sv_hi)
        cls = cv2.LUT(cv2.extractChannel(hsv, 0), self._hue_lut)
        cv2.bitwise_and(cls, sv, dst=cls)  # sv is 0 or 255: keeps the class where S and V pass
        cv2.bitwise_and(cls, ring[y0:y1, x0:x1], dst=cls)
        robot = cv2.compare(cls, 0, cv2.CMP_GT)
        if cv2.countNonZero(robot) < min_area:
            return None  # nothing of the robot's colours: skip the labelling (most of an empty frame's cost)
        n, labels, stats, cents = cv2.connectedComponentsWithStats(robot, connectivity=8, ltype=cv2.CV_32S)
        if n <= 1:
            return None
        areas = stats[1:, cv2.CC_STAT_AREA]
        # The largest blob of a plausible size. A blob larger than any robot image (a red wall, a
        # saturated frame) is not the robot: better "not seen" than a confident wrong position.
        plausible = (areas >= min_area) & (areas <= max_area)
        if not plausible.any():
            return None
        k = 1 + int(np.argmax(np.where(plausible, areas, -1)))
        sx, sy, sw, sh, area = (int(t) for t in stats[k])
        comp = labels[sy:sy + sh, sx:sx + sw] == k
        marker = comp & (cls[sy:sy + sh, sx:sx + sw] == 2)
        body = comp & ~marker
        cu, cv = float(cents[k][0]), float(cents[k][1])
        n_marker = int(np.count_nonzero(marker))
        n_body = area - n_marker
        if n_marker > 0 and n_body > 0:
            mm = cv2.moments(marker.view(np.uint8), binaryImage=True)
            mb = cv2.moments(body.view(np.uint8), binaryImage=True)
            heading = math.atan2(mm["m01"] / mm["m00"] - mb["m01"] / mb["m00"],
                                 mm["m10"] / mm["m00"] - mb["m10"] / mb["m00"])
        else:
            heading = self._last.heading if self._last is not None else 0.0
        conf = self._confidence(area, n_marker, sw, sh)
        lx0, ly0, lx1, ly1 = bounds if bounds is not None else (0, 0, w_img, h_img)
        touches = ((sx == 0 and x0 > lx0) or (sy == 0 and y0 > ly0)
                   or (sx + sw == x1 - x0 and x1 < lx1) or (sy + sh == y1 - y0 and y1 < ly1))
        # Component centroids are in pixel-index coordinates (pixel centres at integers).
        return (x0 + cu + 0.5, y0 + cv + 0.5, heading, conf, area, n_marker, touches)

    def _confidence(self, area: int, n_marker: int, w: int, h: int) -> float:
        """Plausibility of a blob as the robot, in [0, 1]: enough pixels, not too many, a marker of
        about the drawn share, a compact (disc-like) outline."""
        c = self.cfg
        size = min(1.0, (area - c.min_area_px + 1) / (2.0 * c.min_area_px))
        frac = n_marker / area
        if n_marker == 0:
            share = 0.3  # no heading: still the robot's colour, but little use to the policy
        else:
            # Within a factor of ~2 of the drawn share is normal (small or blurred markers vary).
            share = max(0.0, 1.0 - max(0.0, abs(math.log(frac / c.marker_fraction)) - math.log(2.2)))
        fill = area / float(w * h)  # a disc's image fills ~0.79 of its bounding box
        compact = min(1.0, fill / 0.55)
        return float(max(0.0, min(1.0, size * share * compact)))


def image_of(frame: Frame) -> np.ndarray:
    """The BGR uint8 image (height, width, 3) of a frame message.

    "bgr8": a zero-copy, read-only numpy view of ``frame.data``; "jpeg": decoded with OpenCV. A
    frame whose bytes do not decode to an image of the declared size raises ValueError.
    """
    where = f"frame {getattr(frame, 'camera', '?')}#{getattr(frame, 'seq', '?')}"
    try:
        enc, w, h, data = frame.encoding, frame.width, frame.height, frame.data
    except AttributeError:
        raise ValueError(f"image_of: expected a protocol.messages.Frame, got {type(frame).__name__}") from None
    if enc == "bgr8":
        if len(data) != w * h * 3:
            raise ValueError(f"{where}: bgr8 data has {len(data)} bytes, {w}x{h} needs {w * h * 3}")
        return np.frombuffer(data, np.uint8).reshape(h, w, 3)
    if enc == "jpeg":
        buf = np.frombuffer(data, np.uint8)
        try:
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        except cv2.error as exc:
            raise ValueError(f"{where}: jpeg data does not decode ({str(exc).strip()[:80]})") from None
        if img is None:
            raise ValueError(f"{where}: jpeg data does not decode ({len(data)} bytes)")
        if img.shape[:2] != (h, w):
            raise ValueError(f"{where}: jpeg decodes to {img.shape[1]}x{img.shape[0]}, the frame says {w}x{h}")
        return img
    raise ValueError(f"{where}: unknown encoding {enc!r}")
