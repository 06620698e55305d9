"""The robot detector (agent.perception) on rendered frames (simworld.render), and frame decoding."""
from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from agent.perception import Detector, DetectorConfig, Sighting, image_of
from protocol.messages import Frame, replace
from simworld.render import Renderer, frame_message
from simworld.world import camera_view, to_world

REPO = Path(__file__).resolve().parents[1]


def _angle(a: float) -> float:
    return abs((a + math.pi) % (2 * math.pi) - math.pi)


def _pose_in_ring(pose, spec, rng, r_lo=None, r_hi=None):
    """A world pose with the whole robot in view, uniform over the ring's image area."""
    cam = pose.camera
    r_lo = r_lo if r_lo is not None else float(cam.image_radius(cam.blind_floor_radius_m + spec.radius_m))
    r_hi = r_hi if r_hi is not None else float(cam.image_radius(cam.rim_floor_radius_m - spec.radius_m))
    r = math.sqrt(rng.uniform(r_lo ** 2, r_hi ** 2))
    az = rng.uniform(-math.pi, math.pi)
    rho = float(cam.floor_radius(r))
    x, y, yaw = to_world(pose, rho * math.cos(az), rho * math.sin(az), rng.uniform(-math.pi, math.pi))
    return float(x), float(y), float(yaw), r


def test_perception_does_not_import_simworld():
    tree = ast.parse((REPO / "agent" / "perception.py").read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not any(n.split(".")[0] == "simworld" for n in names)
    assert {n.split(".")[0] for n in names} <= {"__future__", "math", "dataclasses", "typing", "cv2", "numpy", "msgspec",
                                                "protocol", "runtime"}


def test_accuracy_on_rendered_frames(demo, renderers):
    spec = demo.robots[0]
    rng = np.random.default_rng(11)
    det = Detector()
    pos_err, head_err, radius, signed = [], [], [], []
    for pose in demo.cameras:  # noise sigma 6, the demo's
        assert pose.noise_sigma == 6.0
        for _ in range(40):
            x, y, yaw, r = _pose_in_ring(pose, spec, rng)
            det.reset()
            s = det.detect(renderers[pose.id].render([(spec, x, y, yaw)], rng))
            visible, u, v, heading = camera_view(pose, x, y, yaw)
            assert visible and s.seen and s.full_search
            assert 0.5 < s.confidence <= 1.0
            pos_err.append(math.hypot(s.u - u, s.v - v))
            head_err.append(math.degrees(_angle(s.heading - heading)))
            radius.append(r)
            signed.append((s.u - u, s.v - v))
    pos_err, head_err, radius = map(np.asarray, (pos_err, head_err, radius))
    assert pos_err.max() < 3.0 and np.median(pos_err) < 0.6
    # No bias in any image direction: renderer and detector agree on the pixel convention (centres
    # at +0.5); a half-pixel slip shows here long before it breaks the 3 px bound.
    assert np.abs(np.mean(signed, axis=0)).max() < 0.15
    # The marker shrinks to a few pixels near the rim (the mirror compresses the floor radially):
    # every pose inside r = 200 px within 15 deg, and 95% of all of them.
    assert head_err[radius < 200].max() < 15.0
    assert np.mean(head_err < 15.0) >= 0.95 and np.median(head_err) < 5.0


def test_accuracy_with_heavy_noise_and_a_mirrored_camera(demo):
    spec = demo.robots[0]
    pose = dataclasses.replace(demo.cameras[1], noise_sigma=40.0,
                               camera=dataclasses.replace(demo.cameras[1].camera, mirrored=True))
    rend = Renderer(pose, demo)
    rng = np.random.default_rng(12)
    det = Detector()
    errs, heads = [], []
    for _ in range(30):
        x, y, yaw, _ = _pose_in_ring(pose, spec, rng, r_hi=200.0)
        det.reset()
        s = det.detect(rend.render([(spec, x, y, yaw)], rng))
        _, u, v, heading = camera_view(pose, x, y, yaw)
        assert s.seen
        errs.append(math.hypot(s.u - u, s.v - v))
        heads.append(math.degrees(_angle(s.heading - heading)))
    assert max(errs) < 3.0 and max(heads) < 20.0 and np.median(heads) < 5.0


def test_lost_when_the_robot_is_outside_the_view(demo, renderers):
    spec = demo.robots[0]
    rng = np.random.default_rng(13)
    det = Detector()
    assert det.detect(renderers["va1"].render([(spec, 1.5, 1.0, 0.0)], rng)).seen
    for x, y in ((5.2, 0.0), (10.0, 1.0), (0.0, -4.9)):
        s = det.detect(renderers["va1"].render([(spec, x, y, 0.0)], rng))
        assert s == Sighting(False, full_search=True)
    # frames with no robot at all, at every noise level: no false sighting
    for sigma in (0.0, 20.0, 40.0):
        rend = Renderer(dataclasses.replace(demo.cameras[0], noise_sigma=sigma), demo)
        for _ in range(3):
            det.reset()
            assert not det.detect(rend.render([], rng)).seen


def test_window_tracking_follows_a_moving_robot(demo, renderers):
    spec = demo.robots[0]
    pose = demo.cameras[0]
    rng = np.random.default_rng(14)
    det = Detector()
    x, y, yaw = 1.0, -0.5, 0.4
    first = det.detect(renderers["va1"].render([(spec, x, y, yaw)], rng))
    assert first.seen and first.full_search and det.tracking
    for _ in range(30):  # 3 s at 10 fps, 0.5 m/s and 30 deg/s: the robot crosses a third of the view
        x, y, yaw = x + 0.05 * math.cos(yaw), y + 0.05 * math.sin(yaw), yaw + 0.05
        s = det.detect(renderers["va1"].render([(spec, x, y, yaw)], rng))
        _, u, v, heading = camera_view(pose, x, y, yaw)
        assert s.seen and not s.full_search  # found in the window every time
        assert math.hypot(s.u - u, s.v - v) < 3.0
    # a jump far outside the window (the robot was placed elsewhere): the full search finds it
    x, y = -3.0, 1.5
    s = det.detect(renderers["va1"].render([(spec, x, y, 0.0)], rng))
    _, u, v, _ = camera_view(pose, x, y, 0.0)
    assert s.seen and s.full_search and math.hypot(s.u - u, s.v - v) < 3.0
    # window and full search measure the same blob the same way
    img = renderers["va1"].render([(spec, x + 0.02, y, 0.0)], rng)
    tracked = det.detect(img)
    det.reset()
    full = det.detect(img)
    assert not tracked.full_search and full.full_search
    assert (tracked.u, tracked.v, tracked.heading) == pytest.approx((full.u, full.v, full.heading), abs=1e-6)


def test_coarse_search_agrees_with_full_resolution(demo, renderers):
    spec = demo.robots[0]
    rng = np.random.default_rng(15)
    coarse, fine = Detector(), Detector(DetectorConfig(coarse_search=False))
    for pose in demo.cameras:
        for _ in range(5):
            x, y, yaw, _ = _pose_in_ring(pose, spec, rng)
            img = renderers[pose.id].render([(spec, x, y, yaw)], rng)
            coarse.reset(), fine.reset()
            a, b = coarse.detect(img), fine.detect(img)
            assert a.seen and b.seen and a.area_px == b.area_px
            assert (a.u, a.v, a.heading) == pytest.approx((b.u, b.v, b.heading), abs=1e-6)


@pytest.mark.parametrize("make", [
    lambda rng: np.zeros((480, 640, 3), np.uint8),
    lambda rng: np.full((480, 640, 3), (40, 40, 220), np.uint8),  # all red
    lambda rng: np.full((480, 640, 3), (60, 220, 60), np.uint8),  # all green
    lambda rng: np.full((480, 640, 3), 255, np.uint8),
    lambda rng: rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
    lambda rng: rng.integers(0, 256, (1, 1, 3), dtype=np.uint8),
    lambda rng: rng.integers(0, 256, (7, 1000, 3), dtype=np.uint8),
    lambda rng: rng.integers(0, 256, (480, 1280, 3), dtype=np.uint8)[:, ::2],  # not contiguous
    lambda rng: np.repeat(rng.integers(0, 2, (480, 640, 1), dtype=np.uint8) * 255, 3, axis=2),
])
def test_never_raises_on_any_bgr_image(make):
    rng = np.random.default_rng(16)
    det = Detector()
    for _ in range(3):
        s = det.detect(make(rng))
        assert isinstance(s, Sighting) and 0.0 <= s.confidence <= 1.0 and -math.pi <= s.heading <= math.pi
    # large uniform areas of robot colour are no robot
    if make(rng).std() == 0:
        assert not s.seen


def test_random_noise_gives_at_most_weak_sightings():
    rng = np.random.default_rng(17)
    det = Detector()
    confs = []
    for _ in range(10):
        det.reset()
        s = det.detect(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))
        confs.append(s.confidence)
    assert max(confs) < 0.5


@pytest.mark.parametrize("bad,needle", [
    (np.zeros((480, 640), np.uint8), "shape"),
    (np.zeros((480, 640, 4), np.uint8), "shape"),
    (np.zeros((0, 640, 3), np.uint8), "shape"),
    (np.zeros((480, 640, 3), np.float32), "dtype"),
    ([[0, 0, 0]], "numpy array"),
])
def test_wrong_kind_of_image_raises(bad, needle):
    with pytest.raises(ValueError, match=needle):
        Detector().detect(bad)


def test_config_validation():
    with pytest.raises(ValueError, match=r"detector\.window_px"):
        DetectorConfig(window_px=4)
    with pytest.raises(ValueError, match=r"detector\.body_hsv_lo"):
        DetectorConfig(body_hsv_lo=(200, 0, 0))
    with pytest.raises(ValueError, match=r"detector\.blur_px"):
        DetectorConfig(blur_px=2)
    with pytest.raises(ValueError, match=r"detector\.max_area_px"):
        DetectorConfig(min_area_px=50, max_area_px=50)


def test_image_of_round_trips(demo, renderers):
    img = renderers["va1"].render([(demo.robots[0], 1.5, 1.0, 0.5)], np.random.default_rng(18))
    raw = frame_message("va1", 1, 0.1, img)
    view = image_of(raw)
    assert view.shape == (480, 640, 3) and view.dtype == np.uint8 and np.array_equal(view, img)
    assert not view.flags.writeable and np.shares_memory(view, np.frombuffer(raw.data, np.uint8))  # zero-copy
    jpg = image_of(frame_message("va1", 2, 0.2, img, encoding="jpeg", jpeg_quality=90))
    assert jpg.shape == img.shape and np.abs(jpg.astype(int) - img.astype(int)).mean() < 6.0
    a, b = Detector().detect(img), Detector().detect(jpg)
    assert a.seen and b.seen and math.hypot(a.u - b.u, a.v - b.v) < 1.0


def test_image_of_rejects_garbage():
    good = frame_message("va1", 3, 0.3, np.zeros((48, 64, 3), np.uint8), encoding="jpeg")
    garbage = Frame(camera="va1", seq=4, t=0.4, width=64, height=48, encoding="jpeg", data=b"not a jpeg at all")
    with pytest.raises(ValueError, match=r"va1#4: jpeg data does not decode"):
        image_of(garbage)
    with pytest.raises(ValueError, match="does not decode"):
        image_of(replace(good, data=b""))
    with pytest.raises(ValueError, match="does not decode"):
        image_of(replace(good, data=good.data[:20]))
    with pytest.raises(ValueError, match=r"decodes to 64x48, the frame says 640x480"):
        image_of(replace(good, width=640, height=480))
