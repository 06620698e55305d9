"""Synthetic 640x480 omnidirectional frames of one simulated camera, drawn with OpenCV.

What a frame holds: black outside the mirror's ring (r > r_rim), a grey floor with a 0.5 m tile
grid inside it, the dark self-reflection disc (r <= r_blind) in the middle, and every robot in view
as its floor outline (a red body disc with a green heading marker at the front) projected through
the camera model (``worldmodel.camera``), plus Gaussian image noise. The tile grid is laid in
*world* coordinates, so neighbouring cameras show the same floor, each rotated and scaled its own
way.

A robot with a fiducial tag (``RobotSpec.tag_id``, simworld.tags) also shows the tag on top, at
floor level like its outline: its paper and its cells, every cell corner projected through the
same model (so the tag is warped as the mirror warps it), drawn at ``TAG_SUPERSAMPLE`` times the
resolution into the small patch around the tag and averaged down, as a camera's pixels average
what they see (a tag's cells are 1-2 px wide in these images).

Cost: the static background is computed once per camera (``Renderer.__init__``, tens of ms); a
frame is a copy of it, one ``cv2.fillPoly`` per disc and the noise (measured in bench.detector);
a tag adds two fillPoly calls on its patch and the blend, about 0.5 ms (bench.tag_range).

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

from .tags import QUIET_CELLS, paper_side_m, tag_cells, tag_lattice
from .world import CameraPose, RobotSpec, WorldConfig, to_camera, to_world

__all__ = ["Renderer", "frame_message", "tag_corners_px", "FLOOR_GREY", "TILE_M"]

TILE_M = 0.5  # floor tile size
FLOOR_GREY = 150  # floor grey level at the image centre (darkens towards the rim, as vignetting does)
FLOOR_GREY_RIM = 120
LINE_GREY = 112  # tile joints
BLIND_GREY = 25  # the camera's self-reflection
RING_EDGE_GREY = 70
_BODY_VERTICES = 40  # polygon vertices of the body outline; the marker uses fewer
_MARKER_VERTICES = 20
_SHIFT = 4  # fillPoly fixed-point fraction bits: vertices at 1/16 px
TAG_PAPER_GREY = 235  # matte white paper
TAG_INK_GREY = 30  # printed black
TAG_SUPERSAMPLE = 4  # a tag is drawn at 4x and averaged down (INTER_AREA) into the frame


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

    def _project_floor(self, x, y):
        """World floor points -> image (u, v) (arrays), the model the body outline goes through."""
        xc, yc, _ = to_camera(self.pose, x, y, 0.0)
        u, v, _ = self.pose.camera.project(xc, yc, 0.0)
        return u, v

    def _draw_tag(self, img: np.ndarray, spec: RobotSpec, x: float, y: float, yaw: float) -> np.ndarray | None:
        """Draw the robot's tag into ``img`` (in place); its paper's outline in fillPoly's fixed point
        (for the ring clean-up), or None when it falls outside the image."""
        cells = tag_cells(spec.tag_family, spec.tag_id)
        n = cells.shape[0]
        m = n + 2 * QUIET_CELLS  # cells across the paper
        side = paper_side_m(spec.tag_family, spec.tag_size_m)
        # the lattice of cell corners over the paper, (m + 1) x (m + 1), tag frame in units of the paper's side
        k = np.arange(m + 1, dtype=np.float64) / m - 0.5
        a, b = np.meshgrid(k, k)  # a along a row (the tag's x, forward), b down the columns
        u, v = self._project_floor(*tag_lattice(x, y, yaw, side, a, b))
        u0 = max(int(math.floor(u.min())) - 1, 0)
        v0 = max(int(math.floor(v.min())) - 1, 0)
        u1 = min(int(math.ceil(u.max())) + 1, self.width)
        v1 = min(int(math.ceil(v.max())) + 1, self.height)
        if u1 <= u0 or v1 <= v0:
            return None
        s = TAG_SUPERSAMPLE
        # canvas drawing coordinates: a canvas pixel's centre is an integer (OpenCV), image pixel
        # (u0 + j) covers canvas pixels s j .. s j + s - 1
        pts = np.stack([(u - u0) * s - 0.5, (v - v0) * s - 0.5], axis=-1) * (1 << _SHIFT)
        pts = np.round(pts).astype(np.int32)
        edge = np.concatenate([pts[0, :-1], pts[:-1, -1], pts[-1, :0:-1], pts[:0:-1, 0]])  # the paper's outline
        alpha = np.zeros(((v1 - v0) * s, (u1 - u0) * s), np.uint8)
        ink = np.full_like(alpha, TAG_PAPER_GREY)
        cv2.fillPoly(alpha, [edge], 255, cv2.LINE_8, _SHIFT)
        q = QUIET_CELLS
        ii, jj = np.nonzero(cells)
        ii, jj = ii + q, jj + q  # lattice indices of each black cell's top-left corner
        quads = np.stack([pts[ii, jj], pts[ii, jj + 1], pts[ii + 1, jj + 1], pts[ii + 1, jj]], axis=1)
        cv2.fillPoly(ink, list(quads), TAG_INK_GREY, cv2.LINE_8, _SHIFT)
        size = (u1 - u0, v1 - v0)
        a_small = cv2.resize(alpha, size, interpolation=cv2.INTER_AREA).astype(np.float32) * (1.0 / 255.0)
        grey = cv2.resize(ink, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        patch = img[v0:v1, u0:u1]
        a3 = a_small[:, :, None]
        blended = patch.astype(np.float32) * (1.0 - a3) + (grey * a_small)[:, :, None]
        patch[...] = np.clip(np.rint(blended), 0, 255).astype(np.uint8)
        outline = np.stack([u.ravel() - 0.5, v.ravel() - 0.5], axis=1) * (1 << _SHIFT)  # its bounding box is what counts
        return np.round(outline).astype(np.int32)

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
            if spec.tag_id is not None:
                paper = self._draw_tag(img, spec, x, y, yaw)
                if paper is not None:
                    drawn.append(paper)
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


def tag_corners_px(pose: CameraPose, spec: RobotSpec, x: float, y: float, yaw: float) -> np.ndarray:
    """Ground truth: the image (u, v) of the 4 corners of the robot's tag (its black square), in
    OpenCV's order (top-left, top-right, bottom-right, bottom-left of the tag as it reads), as a
    (4, 2) array in the pixel convention of this module (add nothing: (0, 0) is a pixel's corner)."""
    a = np.array([-0.5, 0.5, 0.5, -0.5])
    b = np.array([-0.5, -0.5, 0.5, 0.5])
    xw, yw = tag_lattice(x, y, yaw, spec.tag_size_m, a, b)
    xc, yc, _ = to_camera(pose, xw, yw, 0.0)
    u, v, _ = pose.camera.project(xc, yc, 0.0)
    return np.stack([u, v], axis=1)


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
