"""Synthetic 640x480 omnidirectional frames of one simulated camera, drawn with OpenCV.

What a frame holds: black outside the mirror's ring (r > r_rim), a grey floor with a 0.5 m tile
grid inside it, the dark self-reflection disc (r <= r_blind) in the middle, and every robot in view
as its floor outline (a red body disc with a green heading marker at the front) projected through
the camera model (``worldmodel.camera``), plus Gaussian image noise. The tile grid is laid in *world*
coordinates, so neighbouring cameras show the same floor, each rotated and scaled its own way.

Cost: the static background is computed once per camera (``Renderer.__init__``, tens of ms); a
frame is a copy of it, one ``cv2.fillPoly`` per disc and the noise (measured in bench.detector).

Pixel convention: image coordinates (u, v) have their origin at the top-left *corner* of the top-
left pixel (protocol.messages), so the centre of pixel (row i, column j) is (j + 0.5, i + 0.5).
OpenCV's drawing coordinates put pixel centres on integers; the renderer subtracts 0.5 when it
draws (agent.perception adds it back), so that a drawn shape's centroid is unbiased.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from protocol.messages import Frame

from .world import CameraPose, RobotSpec, WorldConfig, to_camera, to_world

__all__ = ["Renderer", "frame_message", "FLOOR_GREY", "TILE_M"]

TILE_M = 0.5  # floor tile size
FLOOR_GREY = 150  # floor grey level at the image centre (darkens towards the rim, as vignetting does)
FLOOR_GREY_RIM = 120
LINE_GREY = 112  # tile joints
BLIND_GREY = 25  # the camera's self-reflection
RING_EDGE_GREY = 70
_BODY_VERTICES = 40  # polygon vertices of the body outline; the marker uses fewer
_MARKER_VERTICES = 20
_SHIFT = 4  # fillPoly fixed-point fraction bits: vertices at 1/16 px


class Renderer:
    """Renders the frames of one camera of ``world``.

    ``render(robots, rng)``: ``robots`` is a list of ``(RobotSpec, x, y, yaw)`` in world coordinates
    (metres, radians); ``rng`` a ``numpy.random.Generator`` (the only source of randomness, so a
    seeded generator gives the same frame twice).
    """

    def __init__(self, pose: CameraPose, world: WorldConfig) -> None:
        if not isinstance(pose, CameraPose):
            raise ValueError(f"Renderer: pose must be a CameraPose, got {type(pose).__name__}")
        self.pose = pose
        self.world = world
        cam = pose.camera
        self.width, self.height = cam.width_px, cam.height_px
        jj, ii = np.meshgrid(np.arange(self.width, dtype=np.float64) + 0.5,
                             np.arange(self.height, dtype=np.float64) + 0.5)
        r = np.hypot(jj - cam.cx, ii - cam.cy)
        ring = (r > cam.r_blind_px) & (r <= cam.r_rim_px)
        self.ring_mask = ring  # pixels through which the floor is seen

        # Floor pose of every ring pixel, in world coordinates (the grid belongs to the building).
        r_in = np.where(ring, r, 1.0)  # avoid the mirror's singular radii outside the ring
        xc, yc, _ = cam.unproject(np.where(ring, jj, cam.cx + 1.0), np.where(ring, ii, cam.cy), 0.0)
        xw, yw, _ = to_world(pose, xc, yc, 0.0)
        ix = np.floor(xw / TILE_M).astype(np.int64)
        iy = np.floor(yw / TILE_M).astype(np.int64)
        # A pixel is a joint when its tile differs from its right or lower neighbour's: joints stay
        # one pixel wide at every magnification (a metric line width would vanish near the rim).
        joint = np.zeros_like(ring)
        joint[:, :-1] |= (ix[:, :-1] != ix[:, 1:]) | (iy[:, :-1] != iy[:, 1:])
        joint[:-1, :] |= (ix[:-1, :] != ix[1:, :]) | (iy[:-1, :] != iy[1:, :])

        grey = FLOOR_GREY + (FLOOR_GREY_RIM - FLOOR_GREY) * (r_in / cam.r_rim_px) ** 2
        grey = np.where(joint, LINE_GREY, grey)
        grey = np.where(ring, grey, 0.0)
        grey[r <= cam.r_blind_px] = BLIND_GREY
        bg = np.repeat(np.round(grey).astype(np.uint8)[:, :, None], 3, axis=2)
        cv2.circle(bg, (int(round(cam.cx * 16 - 8)), int(round(cam.cy * 16 - 8))),
                   int(round(cam.r_rim_px * 16 - 8)), (RING_EDGE_GREY,) * 3, 1, cv2.LINE_AA, 4)
        self.background = bg
        self._outside = ~ring  # pixels the floor cannot appear in (restored after drawing)

        # Noise only over the ring's bounding box: the rest is outside the mirror and nobody reads it
        # (and generating Gaussian noise is most of a frame's cost).
        x0 = max(0, int(math.floor(cam.cx - cam.r_rim_px)))
        x1 = min(self.width, int(math.ceil(cam.cx + cam.r_rim_px)))
        y0 = max(0, int(math.floor(cam.cy - cam.r_rim_px)))
        y1 = min(self.height, int(math.ceil(cam.cy + cam.r_rim_px)))
        self._noise_box = (slice(y0, y1), slice(x0, x1))
        self._noise = np.empty((y1 - y0, x1 - x0, 3), np.uint8)

        t = np.linspace(0.0, 2.0 * math.pi, _BODY_VERTICES, endpoint=False)
        self._body_circle = np.stack([np.cos(t), np.sin(t)])
        t = np.linspace(0.0, 2.0 * math.pi, _MARKER_VERTICES, endpoint=False)
        self._marker_circle = np.stack([np.cos(t), np.sin(t)])
        self._rim_m = cam.rim_floor_radius_m
        self._blind_m = cam.blind_floor_radius_m

    def _polygon(self, cx: float, cy: float, radius: float, circle: np.ndarray) -> np.ndarray:
        """A floor disc (world coordinates) as an image polygon in fillPoly's fixed point."""
        xc, yc, _ = to_camera(self.pose, cx + radius * circle[0], cy + radius * circle[1], 0.0)
        u, v, _ = self.pose.camera.project(xc, yc, 0.0)
        pts = np.stack([u - 0.5, v - 0.5], axis=1) * (1 << _SHIFT)
        return np.round(pts).astype(np.int32)

    def robot_visible(self, spec: RobotSpec, x: float, y: float) -> bool:
        """Whether any part of the robot's body can fall inside this camera's ring."""
        xc, yc, _ = to_camera(self.pose, x, y, 0.0)
        rho = math.hypot(float(xc), float(yc))
        return rho - spec.radius_m < self._rim_m and rho + spec.radius_m > self._blind_m

    def render(self, robots, rng: np.random.Generator) -> np.ndarray:
        """One BGR uint8 frame (height, width, 3) with every robot of ``robots`` that is in view."""
        img = self.background.copy()
        drawn = []
        for spec, x, y, yaw in robots:
            if not self.robot_visible(spec, x, y):
                continue  # most robots are outside most cameras: skip the projection entirely
            body = self._polygon(x, y, spec.radius_m, self._body_circle)
            d = spec.marker_offset * spec.radius_m
            marker = self._polygon(x + d * math.cos(yaw), y + d * math.sin(yaw),
                                   spec.marker_radius * spec.radius_m, self._marker_circle)
            cv2.fillPoly(img, [body], spec.body_bgr, cv2.LINE_8, _SHIFT)
            cv2.fillPoly(img, [marker], spec.marker_bgr, cv2.LINE_8, _SHIFT)
            drawn.append(body)
        for body in drawn:
            # The mirror shows the floor only inside the ring: restore what the outline covered
            # outside it or over the self-reflection disc (only inside the outline's bounding box).
            x0, y0 = (body.min(axis=0) >> _SHIFT) - 1
            x1, y1 = (body.max(axis=0) >> _SHIFT) + 2
            box = (slice(max(int(y0), 0), max(min(int(y1), self.height), 0)),
                   slice(max(int(x0), 0), max(min(int(x1), self.width), 0)))
            out = self._outside[box]
            if out.any():
                img[box][out] = self.background[box][out]
        sigma = self.pose.noise_sigma
        if sigma > 0:
            # cv2.randn is ~3x faster than numpy's normal here; it draws from OpenCV's (per-thread)
            # RNG, which is reseeded from ``rng`` on every frame so that ``rng`` alone decides.
            cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
            cv2.randn(self._noise, (128.0, 128.0, 128.0), (float(sigma),) * 3)  # per channel
            sub = img[self._noise_box]
            # saturate(img + noise - 128), in one pass
            cv2.addWeighted(sub, 1.0, self._noise, 1.0, -128.0, dst=sub)
        return img


def frame_message(camera_id: str, seq: int, t: float, img: np.ndarray, encoding: str = "bgr8",
                  jpeg_quality: int = 85) -> Frame:
    """Wrap a BGR uint8 image as a ``protocol.messages.Frame`` ("bgr8" raw bytes or "jpeg")."""
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        shown = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
        raise ValueError(f"frame_message: img must be a uint8 (H, W, 3) BGR array, got {shown}")
    h, w = img.shape[:2]
    if encoding == "bgr8":
        data = np.ascontiguousarray(img).tobytes()
    elif encoding == "jpeg":
        if not (isinstance(jpeg_quality, int) and 1 <= jpeg_quality <= 100):
            raise ValueError(f"frame_message: jpeg_quality must be an int in [1, 100], got {jpeg_quality!r}")
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        if not ok:
            raise ValueError("frame_message: JPEG encoding failed")
        data = buf.tobytes()
    else:
        raise ValueError(f"frame_message: encoding must be 'bgr8' or 'jpeg', got {encoding!r}")
    return Frame(camera=camera_id, seq=seq, t=t, width=w, height=h, encoding=encoding, data=data)
