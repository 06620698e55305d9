"""A video file of one simulated camera, with the ground truth beside it (``odvs-sim record-video``).

``record_video`` renders ``seconds * fps`` frames of one camera of a world (``simworld.render``) while
the world's first robot (or ``robot``) drives a circle through the camera's view with simworld's
kinematics (``unicycle_step`` at ``speed_mps``: a circle of radius 0.25 of the view's floor radius,
its centre 0.45 of it from the camera's foot, so the robot's floor distance from the foot sweeps
0.2 .. 0.7 of the view's radius, about 80 .. 205 px in the image of the demo's va1, and every azimuth), and writes them with OpenCV's ``VideoWriter``.

``centre_offset`` = (DX, DY) shifts every frame by that many pixels (the vacated border is black,
as outside a mirror): the ring's centre is then (cx + DX, cy + DY), as on a real camera whose mirror
is not centred on the sensor (``agent.ring_finder`` must find it). The ground truth is shifted too.

Codec and container (opencv-python-headless 5.1, its FFMPEG backend; measured): ``MJPG`` in ``.avi``
(the default; every frame a JPEG, about 35 kB at 640x480 with sigma-6 noise; fast, seekable, read
back by ``cv2.VideoCapture``) works, as do ``MJPG``/``FFV1`` (lossless) in ``.mkv``, ``XVID`` in
``.avi`` and ``mp4v`` in ``.mp4``. ``H264``/``avc1`` do not: the wheel carries no H.264 encoder.

Ground truth: ``truth_path(out)`` (the video's path with the suffix ``.json``): the camera's ring
(centre with the offset, rim and blind radii), the recording's settings, and per frame the robot's
world pose, its image position (u, v) and image heading (pixel convention of protocol.messages)
and whether its centre is inside the ring (``visible``).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from worldmodel.kinematics import unicycle_step
from .render import Renderer
from .world import WorldConfig, camera_view, to_world

__all__ = ["record_video", "truth_path", "shift_image", "DEFAULT_FOURCC"]

DEFAULT_FOURCC = "MJPG"
PATH_RADIUS = 0.25  # the driven circle's radius, a fraction of the view's floor radius
PATH_CENTRE = 0.45  # its centre's distance from the camera's foot, the same fraction


def truth_path(out: str | Path) -> Path:
    """Where the ground truth of the video ``out`` is written: ``out`` with the suffix ``.json``."""
    return Path(out).with_suffix(".json")


def shift_image(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``img`` moved by (dx, dy) px (right, down); the vacated border is black. Exact for whole pixels."""
    if dx == 0 and dy == 0:
        return img
    m = np.float32([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    h, w = img.shape[:2]
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _finite(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def record_video(world: WorldConfig, camera: str, seconds: float, out: str | Path, *, fps: float = 10.0,
                 centre_offset: tuple[float, float] = (0.0, 0.0), fourcc: str = DEFAULT_FOURCC,
                 speed_mps: float = 0.4, seed: int | None = None, robot: str | None = None) -> dict:
    """Render and write the video (see the module's doc); returns the ground truth (also written to
    ``truth_path(out)``). Bad arguments and a writer that cannot write raise ValueError naming them."""
    try:
        pose = world.camera(camera)
    except KeyError:
        raise ValueError(f"record-video: no camera {camera!r} in the world; known: "
                         f"{', '.join(p.id for p in world.cameras)}") from None
    try:
        spec = world.robot(robot) if robot is not None else world.robots[0]
    except KeyError:
        raise ValueError(f"record-video: no robot {robot!r} in the world; known: "
                         f"{', '.join(r.id for r in world.robots)}") from None
    if not (_finite(seconds) and seconds > 0):
        raise ValueError(f"record-video: --seconds must be > 0, got {seconds!r}")
    if not (_finite(fps) and 0 < fps <= 1000):
        raise ValueError(f"record-video: --fps must be in (0, 1000], got {fps!r}")
    if not (len(centre_offset) == 2 and all(_finite(c) and abs(c) <= 200 for c in centre_offset)):
        raise ValueError(f"record-video: --centre-offset must be two numbers DX,DY within +-200 px, got {centre_offset!r}")
    if not (isinstance(fourcc, str) and len(fourcc) == 4):
        raise ValueError(f"record-video: --fourcc must be 4 characters (e.g. MJPG), got {fourcc!r}")
    if not (_finite(speed_mps) and 0 < speed_mps <= 5):
        raise ValueError(f"record-video: --speed must be in (0, 5] m/s, got {speed_mps!r}")
    out = Path(out)
    if out.parent.exists() and not out.parent.is_dir():
        raise ValueError(f"record-video: {out.parent} is not a directory")
    out.parent.mkdir(parents=True, exist_ok=True)
    dx, dy = float(centre_offset[0]), float(centre_offset[1])
    cam = pose.camera
    n = max(1, int(round(seconds * fps)))
    dt = 1.0 / fps

    # The driven circle, in the camera's floor frame, then in the world's.
    big = cam.rim_floor_radius_m
    radius = PATH_RADIUS * big
    xc, yc, yawc = PATH_CENTRE * big + radius, 0.0, math.pi / 2  # on the circle, driving counter-clockwise
    x, y, yaw = (float(a) for a in to_world(pose, xc, yc, yawc))
    v, w = float(speed_mps), float(speed_mps) / radius

    renderer = Renderer(pose, world)
    rng = np.random.default_rng(world.seed if seed is None else seed)
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*fourcc), float(fps), (renderer.width, renderer.height))
    if not writer.isOpened():
        writer.release()
        raise ValueError(f"record-video: OpenCV cannot write {out} with codec {fourcc!r} "
                         f"(this build writes MJPG in .avi or .mkv, FFV1 in .mkv, XVID in .avi, mp4v in .mp4)")
    frames = []
    others = [(s, s.x_m, s.y_m, s.yaw_rad) for s in world.robots if s.id != spec.id]
    try:
        for k in range(n):
            img = renderer.render([(spec, x, y, yaw)] + others, rng)
            writer.write(shift_image(img, dx, dy))
            visible, u, vv, heading = camera_view(pose, x, y, yaw)
            frames.append({"i": k, "t": k * dt, "x_m": x, "y_m": y, "yaw": yaw, "u": u + dx, "v": vv + dy,
                           "heading": heading, "visible": bool(visible)})
            x, y, yaw = (float(a) for a in unicycle_step(x, y, yaw, v, w, dt))
    finally:
        writer.release()
    if not out.exists() or out.stat().st_size == 0:
        raise ValueError(f"record-video: OpenCV wrote nothing to {out} (codec {fourcc!r})")
    truth = {
        "camera": pose.id, "robot": spec.id, "video": out.name, "fourcc": fourcc, "fps": float(fps), "frames": n,
        "width": renderer.width, "height": renderer.height, "centre_offset": [dx, dy], "speed_mps": float(speed_mps),
        "noise_sigma": pose.noise_sigma,
        "ring": {"cx": cam.cx + dx, "cy": cam.cy + dy, "r_rim_px": cam.r_rim_px, "r_blind_px": cam.r_blind_px},
        "truth": frames,
    }
    truth_path(out).write_text(json.dumps(truth, indent=1))
    return truth
