"""The mirror ring finder (agent.ring_finder) on rendered frames with known off-centre rings."""
from __future__ import annotations

import ast
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from agent.ring_finder import Ring, RingNotFound, find_ring, find_ring_frames, fit_circle
from simworld.render import Renderer
from simworld.video import shift_image
from simworld.world import to_world

REPO = Path(__file__).resolve().parents[1]
OFFSETS = [(0, 0), (7, -4), (-12, 9), (3.5, -2.25), (12, 12)]


def _frame(demo, renderer, rng, frac=0.6, az=0.4, shift=(0, 0)):
    """A frame with the robot at ``frac`` of the view's floor radius, azimuth ``az``, shifted."""
    pose = renderer.pose
    rho = frac * pose.camera.rim_floor_radius_m
    x, y, yaw = to_world(pose, rho * math.cos(az), rho * math.sin(az), 1.0)
    img = renderer.render([(demo.robots[0], float(x), float(y), float(yaw))], rng)
    return shift_image(img, *shift)


def _err(ring: Ring, shift, cam) -> tuple[float, float]:
    return math.hypot(ring.cx - cam.cx - shift[0], ring.cy - cam.cy - shift[1]), ring.r - cam.r_rim_px


def test_ring_finder_depends_on_numpy_and_cv2_only():
    tree = ast.parse((REPO / "agent" / "ring_finder.py").read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert {n.split(".")[0] for n in names} <= {"__future__", "math", "dataclasses", "cv2", "numpy"}


def test_fit_circle_exact_and_degenerate():
    a = np.linspace(0.0, 2 * math.pi, 40, endpoint=False)
    cx, cy, r = fit_circle(310.25 + 97.5 * np.cos(a), 251.5 + 97.5 * np.sin(a))
    assert (cx, cy, r) == pytest.approx((310.25, 251.5, 97.5), abs=1e-9)
    # an arc of a quarter circle is enough for a geometric fit
    q = np.linspace(0.0, math.pi / 2, 30)
    assert fit_circle(5 + 50 * np.cos(q), 7 + 50 * np.sin(q)) == pytest.approx((5, 7, 50), abs=1e-9)
    with pytest.raises(RingNotFound, match="line"):
        fit_circle(np.arange(10.0), 2 * np.arange(10.0))
    with pytest.raises(RingNotFound, match="3 points"):
        fit_circle([1.0, 2.0], [3.0, 4.0])


@pytest.mark.parametrize("camera", ["va1", "va2", "va3"])
def test_offset_rings_one_frame(demo, renderers, camera):
    """Centre within 1 px and radius within 2 px of the drawn rim, for rings shifted by up to 12 px
    (measured: centre < 0.1 px, radius -0.2 .. -0.4 px at noise sigma 6)."""
    ren = renderers[camera]
    rng = np.random.default_rng(3)
    for shift in OFFSETS:
        ring = find_ring(_frame(demo, ren, rng, shift=shift))
        d, dr = _err(ring, shift, ren.pose.camera)
        assert d < 1.0, (shift, ring)
        assert abs(dr) < 2.0, (shift, ring)
        assert ring.rms_px < 0.5 and ring.coverage > 0.75 and ring.frames == 1
        assert ring.describe().startswith(f"ring found at ({ring.cx:.1f}, {ring.cy:.1f}) r={ring.r:.1f} px from 1 frame")


def test_offset_ring_noisy_jpeg_and_robot_on_the_rim(demo, renderers):
    """Noise sigma 30, JPEG q60, the robot cut by the rim (its outline must be rejected or harmless),
    and a grey image: still within 1 px / 2 px."""
    pose = replace(renderers["va1"].pose, noise_sigma=30.0)
    ren = Renderer(pose, demo)
    rng = np.random.default_rng(5)
    shift = (7, -4)
    for frac in (0.6, 0.995):  # the second straddles the rim
        img = _frame(demo, ren, rng, frac=frac, az=0.0, shift=shift)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 60])
        jpeg = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        for im in (img, jpeg, cv2.cvtColor(jpeg, cv2.COLOR_BGR2GRAY)):
            d, dr = _err(find_ring(im), shift, pose.camera)
            assert d < 1.0 and abs(dr) < 2.0, (frac, d, dr)


def test_several_frames_median_and_a_bad_frame(demo, renderers):
    ren = renderers["va2"]
    rng = np.random.default_rng(8)
    shift = (-6, 5)
    frames = [_frame(demo, ren, rng, frac=0.3 + 0.1 * k, az=k, shift=shift) for k in range(5)]
    frames.insert(2, np.zeros_like(frames[0]))  # a black frame (lens covered for a moment) is skipped
    ring = find_ring_frames(frames)
    d, dr = _err(ring, shift, ren.pose.camera)
    assert d < 1.0 and abs(dr) < 2.0
    assert ring.frames == 5 and ring.spread_px < 0.5
    assert "from 5 frames" in ring.describe()
    with pytest.raises(RingNotFound, match="only 1 of 3 frames"):
        find_ring_frames([frames[0], np.zeros_like(frames[0]), np.full_like(frames[0], 200)])
    with pytest.raises(RingNotFound, match="no frames"):
        find_ring_frames([])


def test_no_ring_is_a_clear_error():
    h, w = 480, 640
    rng = np.random.default_rng(0)
    square = np.zeros((h, w, 3), np.uint8)
    square[100:380, 150:450] = 140
    half = np.zeros((h, w, 3), np.uint8)
    half[:, :320] = 140
    small = np.zeros((h, w, 3), np.uint8)
    cv2.circle(small, (320, 240), 20, (140, 140, 140), -1)
    cases = {
        "black": np.zeros((h, w, 3), np.uint8),
        "white": np.full((h, w, 3), 255, np.uint8),
        "grey": np.full((h, w, 3), 128, np.uint8),
        "noise": rng.integers(0, 256, (h, w, 3)).astype(np.uint8),
        "square": square,
        "half": half,
        "small disc": small,
    }
    for name, img in cases.items():
        with pytest.raises(RingNotFound, match="no mirror ring") as exc:
            find_ring(img)
        assert isinstance(exc.value, ValueError), name
    with pytest.raises(ValueError, match="uint8"):
        find_ring(np.zeros((480, 640, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        find_ring(np.zeros((480, 640, 4), np.uint8))
