"""The simulated world (simworld.world: layout, TOML loading, frames) and its frames (simworld.render)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from protocol.messages import Frame
from worldmodel.camera import CameraConfig
from simworld.render import FLOOR_GREY, Renderer, frame_message
from simworld.world import (CameraPose, RobotSpec, WorldConfig, camera_view, load_world,
                            to_camera, to_world, tripods, views_overlap, world_from_dict)


def _demo_dict():
    return {
        "world": {"physics_hz": 50.0, "seed": 0},
        "camera": [{"id": "va1", "x_m": 0.0, "height_m": 1.8}, {"id": "va2", "x_m": 6.0, "yaw_deg": 90, "height_m": 2.0}],
        "robot": [{"id": "r1", "x_m": 1.0}],
    }


# --- the demo layout -------------------------------------------------------------------------------
def test_demo_world_loads_as_documented(demo):
    assert [p.id for p in demo.cameras] == ["va1", "va2", "va3"]
    assert [(p.x_m, p.y_m, p.yaw_deg, p.camera.height_m) for p in demo.cameras] == [
        (0.0, 0.0, 0.0, 1.8), (6.0, 0.0, 90.0, 2.0), (13.0, 0.0, -30.0, 2.4)]
    assert all(p.fps == 10.0 and p.noise_sigma == 6.0 for p in demo.cameras)
    (r1,) = demo.robots
    assert (r1.id, r1.x_m, r1.y_m, r1.yaw_deg, r1.radius_m) == ("r1", 1.5, 1.0, 30.0, 0.15)
    assert camera_view(demo.cameras[0], r1.x_m, r1.y_m, r1.yaw_rad)[0]  # starts inside va1's view
    assert demo.physics_hz == 50.0 and demo.seed == 0


def test_demo_overlaps_and_tripods(demo):
    rims = [p.camera.rim_floor_radius_m for p in demo.cameras]
    np.testing.assert_allclose(rims, [4.5, 5.0, 6.0], atol=1e-3)
    assert views_overlap(demo) == [("va1", "va2"), ("va2", "va3")]
    a, b, c = demo.cameras
    depth = lambda p, q: p.camera.rim_floor_radius_m + q.camera.rim_floor_radius_m - math.hypot(p.x_m - q.x_m, p.y_m - q.y_m)
    assert depth(a, b) == pytest.approx(3.5, abs=1e-3)
    assert depth(b, c) == pytest.approx(4.0, abs=1e-3)
    assert depth(a, c) < 0
    # no tripod stands inside another camera's view
    for t in tripods(demo):
        for p in demo.cameras:
            if p.id != t.camera:
                assert math.hypot(t.x_m - p.x_m, t.y_m - p.y_m) > p.camera.rim_floor_radius_m + t.radius_m
    # default tripod radius: the camera's blind floor radius; an explicit one overrides it
    assert [t.radius_m for t in tripods(demo)] == pytest.approx([p.camera.blind_floor_radius_m for p in demo.cameras])
    assert {t.radius_m for t in tripods(dataclasses.replace(demo, tripod_radius_m=0.2))} == {0.2}


def test_views_overlap_detects_separation():
    far = WorldConfig(cameras=(CameraPose("a"), CameraPose("b", x_m=9.1)))  # 4.5 + 4.5 < 9.1
    near = WorldConfig(cameras=(CameraPose("a"), CameraPose("b", x_m=8.9)))
    assert views_overlap(far) == [] and views_overlap(near) == [("a", "b")]


# --- loading errors --------------------------------------------------------------------------------
@pytest.mark.parametrize("mutate,needle", [
    (lambda d: d["camera"][1].update(height_m="x"), "demo.toml: camera[1].height_m: expected a number, got 'x'"),
    (lambda d: d["camera"][0].update(heigth_m=2.0), "demo.toml: camera[0].heigth_m: unknown key"),
    (lambda d: d["camera"][1].update(fps=0), "demo.toml: camera[1].fps: expected a number > 0"),
    (lambda d: d["camera"][1].update(mirrored=1), "demo.toml: camera[1].mirrored: expected true or false"),
    (lambda d: d["camera"][0].update(height_m=-1.0), "demo.toml: camera[0].height_m"),
    (lambda d: d["camera"][1].update(id="va1"), "demo.toml: camera[1].id: 'va1' already used by camera[0]"),
    (lambda d: d["camera"][1].update(id="bad id"), "demo.toml: camera[1].id"),
    (lambda d: d["camera"][0].pop("id"), "demo.toml: camera[0].id: required"),
    (lambda d: d["robot"][0].update(radius_m=True), "demo.toml: robot[0].radius_m: expected a number"),
    (lambda d: d["robot"][0].update(linear_gain=0.0), "demo.toml: robot[0].linear_gain"),
    (lambda d: d["robot"][0].update(speed=1.0), "demo.toml: robot[0].speed: unknown key"),
    (lambda d: d["world"].update(physics_hz=-5.0), "demo.toml: world.physics_hz: expected a number > 0"),
    (lambda d: d["world"].update(seed=1.5), "demo.toml: world.seed: expected an integer"),
    (lambda d: d.update(cameras=[]), "demo.toml: cameras: unknown table"),
    (lambda d: d.pop("camera"), "demo.toml: camera: need at least one [[camera]]"),
    (lambda d: d.update(robot=[]), "demo.toml: robot: need at least one [[robot]]"),
])
def test_bad_world_dict_names_file_and_key(mutate, needle):
    data = _demo_dict()
    world_from_dict(data, "demo.toml")  # the unmutated layout is valid
    mutate(data)
    with pytest.raises(ValueError) as exc:
        world_from_dict(data, "demo.toml")
    assert needle in str(exc.value)


def test_load_world_file_errors(tmp_path):
    bad = tmp_path / "w.toml"
    bad.write_text('[[camera]]\nid = "va1"\nheight_m = "x"\n[[robot]]\n')
    with pytest.raises(ValueError, match=r"w\.toml: camera\[0\]\.height_m: expected a number, got 'x'"):
        load_world(bad)
    bad.write_text("[[camera]\n")
    with pytest.raises(ValueError, match=r"w\.toml: not valid TOML"):
        load_world(bad)
    with pytest.raises(ValueError, match="no such configuration file"):
        load_world(tmp_path / "missing.toml")
    ok = tmp_path / "ok.toml"
    ok.write_text('[[camera]]\nid = "c"\n[[robot]]\n')  # every other key defaults
    w = load_world(ok)
    assert w.cameras[0].camera == CameraConfig() and w.robots[0].id == "r1" and w.physics_hz == 50.0


def test_dataclass_validation_names_key():
    with pytest.raises(ValueError, match=r"world\.cameras\[1\]\.id: 'a' already used"):
        WorldConfig(cameras=(CameraPose("a"), CameraPose("a")))
    with pytest.raises(ValueError, match=r"world\.cameras: need at least one"):
        WorldConfig(cameras=())
    with pytest.raises(ValueError, match=r"world\.robots\[0\]: expected a RobotSpec"):
        WorldConfig(cameras=(CameraPose("a"),), robots=({"id": "r1"},))
    with pytest.raises(ValueError, match=r"camera\.fps: expected a number > 0"):
        CameraPose("a", fps=0.0)
    with pytest.raises(ValueError, match=r"camera\.noise_sigma"):
        CameraPose("a", noise_sigma=-1.0)
    with pytest.raises(ValueError, match=r"robot\.radius_m"):
        RobotSpec(radius_m=0.0)
    with pytest.raises(ValueError, match=r"robot\.body_bgr"):
        RobotSpec(body_bgr=(0, 0, 256))
    with pytest.raises(ValueError, match=r"world\.tripod_radius_m"):
        WorldConfig(cameras=(CameraPose("a"),), tripod_radius_m=0.0)


# --- frames of reference ---------------------------------------------------------------------------
def test_to_camera_to_world_round_trip(demo):
    rng = np.random.default_rng(1)
    x, y, yaw = rng.uniform(-20, 20, 200), rng.uniform(-20, 20, 200), rng.uniform(-math.pi, math.pi, 200)
    for pose in demo.cameras:
        back = to_world(pose, *to_camera(pose, x, y, yaw))
        np.testing.assert_allclose(back[0], x, atol=1e-9)
        np.testing.assert_allclose(back[1], y, atol=1e-9)
        np.testing.assert_allclose(np.cos(back[2] - yaw), 1.0, atol=1e-12)
    # a concrete case: va2 (at x 6, yaw 90 deg) sees the world point (6, 1) on its local +x axis
    xc, yc, yawc = to_camera(demo.cameras[1], 6.0, 1.0, math.pi / 2)
    assert (xc, yc, yawc) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)


def test_camera_view_agrees_with_camera_project(demo):
    rng = np.random.default_rng(2)
    for pose in demo.cameras:
        for _ in range(50):
            x, y = pose.x_m + rng.uniform(-7, 7), pose.y_m + rng.uniform(-7, 7)
            yaw = rng.uniform(-math.pi, math.pi)
            visible, u, v, heading = camera_view(pose, x, y, yaw)
            xc, yc, yawc = to_camera(pose, x, y, yaw)
            pu, pv, ph = pose.camera.project(float(xc), float(yc), float(yawc))
            assert (u, v) == pytest.approx((pu, pv), abs=1e-9)
            assert math.cos(heading - ph) == pytest.approx(1.0, abs=1e-12)
            r = math.hypot(u - pose.camera.cx, v - pose.camera.cy)
            assert visible == (10.0 < r < 240.0)
    # one image, two cameras: a point of the va1/va2 overlap is visible to both
    assert camera_view(demo.cameras[0], 3.0, 0.0, 0.0)[0] and camera_view(demo.cameras[1], 3.0, 0.0, 0.0)[0]
    assert not camera_view(demo.cameras[0], 0.0, 0.0, 0.0)[0]  # under the camera: the blind disc
    assert not camera_view(demo.cameras[0], 4.6, 0.0, 0.0)[0]  # beyond the rim


# --- rendering -------------------------------------------------------------------------------------
def _robot_pixels(img):
    b, g, r = (img[..., i].astype(int) for i in range(3))
    red = (r - np.maximum(g, b)) > 80
    green = (g - np.maximum(r, b)) > 80
    return red, green


def test_frame_shape_ring_and_blind_disc(demo, renderers):
    rend = renderers["va1"]
    img = rend.render([], np.random.default_rng(0))
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    clean = dataclasses.replace(demo.cameras[0], noise_sigma=0.0)
    bg = Renderer(clean, demo).render([], np.random.default_rng(0))
    assert (bg[:, :60] == 0).all() and (bg[0, 0] == 0).all() and (bg[479, 639] == 0).all()  # outside the ring
    assert (bg[240, 320] < 40).all() and (bg[236:244, 316:324] < 40).all()  # blind disc (r <= 10)
    assert np.all(bg[240, 340] > 90) and np.all(bg[240, 540] > 90)  # floor inside the ring
    assert bg[240, 340, 0] == bg[240, 340, 1] == bg[240, 340, 2]  # a grey floor: no robot colour
    # the tile grid: joints are darker than the tiles, and they exist
    ring = rend.ring_mask
    assert (bg[ring] < FLOOR_GREY - 20).any() and (bg[ring] >= FLOOR_GREY - 31).mean() > 0.8
    # noise: the same background, disturbed by about sigma
    diff = img.astype(int) - bg.astype(int)
    assert 4.0 < diff[100:380, 200:440].std() < 8.0


def test_tile_grid_is_in_world_coordinates(demo):
    # Both cameras see the world point (3.2, 0.2) (inside a tile), and a joint at x = 3.5.
    for pose in demo.cameras[:2]:
        clean = dataclasses.replace(pose, noise_sigma=0.0)
        bg = Renderer(clean, demo).render([], np.random.default_rng(0))
        _, u, v, _ = camera_view(pose, 3.25, 0.25, 0.0)
        assert bg[int(v), int(u), 0] > 112  # a tile's middle
        _, u, v, _ = camera_view(pose, 3.5, 0.25, 0.0)
        patch = bg[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2, 0]
        assert patch.min() <= 112  # the joint passes within a pixel


def test_robot_drawn_where_camera_view_says(demo, renderers):
    spec = demo.robots[0]
    rng = np.random.default_rng(3)
    for pose in demo.cameras:
        rend = renderers[pose.id]
        for _ in range(5):
            xc, yc = rng.uniform(-3, 3, 2)
            if not 0.4 < math.hypot(xc, yc) < 3.5:
                continue
            x, y, _ = to_world(pose, xc, yc, 0.0)
            yaw = rng.uniform(-math.pi, math.pi)
            visible, u, v, heading = camera_view(pose, float(x), float(y), yaw)
            assert visible
            red, green = _robot_pixels(rend.render([(spec, float(x), float(y), yaw)], rng))
            ii, jj = np.nonzero(red | green)
            assert len(ii) > 30
            assert np.mean(jj) + 0.5 == pytest.approx(u, abs=1.0) and np.mean(ii) + 0.5 == pytest.approx(v, abs=1.0)
            gi, gj = np.nonzero(green)
            # the marker lies ahead of the centre, along the image heading
            ahead = (np.mean(gj) + 0.5 - u) * math.cos(heading) + (np.mean(gi) + 0.5 - v) * math.sin(heading)
            assert ahead > 0.5


def test_no_robot_pixels_outside_the_view(demo, renderers):
    spec = demo.robots[0]
    rng = np.random.default_rng(4)
    # beyond va1's rim, under its mirror (the blind disc hides the robot's centre), in another view
    for x, y in ((4.8, 0.0), (0.0, -5.0), (10.0, 3.0)):
        red, green = _robot_pixels(renderers["va1"].render([(spec, x, y, 0.3)], rng))
        assert not red.any() and not green.any()
    # straddling the rim: only the inner part appears, nothing beyond r = 240 px
    red, green = _robot_pixels(renderers["va1"].render([(spec, 4.5, 0.0, 0.0)], rng))
    ii, jj = np.nonzero(red | green)
    assert len(ii) > 0 and np.hypot(jj + 0.5 - 320, ii + 0.5 - 240).max() <= 240.0


def test_render_is_deterministic_given_the_rng(demo, renderers):
    spec = demo.robots[0]
    robots = [(spec, 1.5, 1.0, 0.5), (dataclasses.replace(spec, id="r2"), -1.0, 2.0, -2.0)]
    a = renderers["va1"].render(robots, np.random.default_rng(42))
    b = renderers["va1"].render(robots, np.random.default_rng(42))
    c = renderers["va1"].render(robots, np.random.default_rng(43))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_camera_yaw_rotates_the_image(demo):
    spec = demo.robots[0]
    base = dataclasses.replace(demo.cameras[0], noise_sigma=0.0)
    turned = dataclasses.replace(base, yaw_deg=90.0)
    # the same world pose: a camera yawed by +90 deg sees it at an image azimuth 90 deg smaller
    _, u0, v0, h0 = camera_view(base, 2.0, 0.0, 0.0)
    _, u1, v1, h1 = camera_view(turned, 2.0, 0.0, 0.0)
    assert math.atan2(v0 - 240, u0 - 320) == pytest.approx(0.0, abs=1e-9)
    assert math.atan2(v1 - 240, u1 - 320) == pytest.approx(-math.pi / 2, abs=1e-9)
    assert math.hypot(u0 - 320, v0 - 240) == pytest.approx(math.hypot(u1 - 320, v1 - 240))
    assert math.cos(h1 - (h0 - math.pi / 2)) == pytest.approx(1.0)
    for pose, (u, v) in ((base, (u0, v0)), (turned, (u1, v1))):
        red, green = _robot_pixels(Renderer(pose, demo).render([(spec, 2.0, 0.0, 0.0)], np.random.default_rng(0)))
        ii, jj = np.nonzero(red | green)
        assert (np.mean(jj) + 0.5, np.mean(ii) + 0.5) == pytest.approx((u, v), abs=0.7)


def test_mirrored_camera_flips_the_robot(demo):
    spec = demo.robots[0]
    pose = dataclasses.replace(demo.cameras[0], noise_sigma=0.0)
    flipped = dataclasses.replace(pose, camera=dataclasses.replace(pose.camera, mirrored=True))
    a = Renderer(pose, demo).render([(spec, 1.0, 1.0, 0.0)], np.random.default_rng(0))
    b = Renderer(flipped, demo).render([(spec, 1.0, 1.0, 0.0)], np.random.default_rng(0))
    ra, _ = _robot_pixels(a)
    rb, _ = _robot_pixels(b)
    # the same shape, flipped left-right (up to fillPoly's rounding on the outline)
    assert (ra ^ rb[:, ::-1]).sum() <= 0.1 * ra.sum()
    ia, ja = np.nonzero(ra)
    ib, jb = np.nonzero(rb)
    assert np.mean(ja) + 0.5 == pytest.approx(640 - (np.mean(jb) + 0.5), abs=0.2)
    assert np.mean(ia) == pytest.approx(np.mean(ib), abs=0.2)
    assert np.mean(ja) > 330 and np.mean(jb) < 310


def test_frame_message(demo, renderers):
    img = renderers["va1"].render([(demo.robots[0], 1.5, 1.0, 0.5)], np.random.default_rng(0))
    raw = frame_message("va1", 7, 1.5, img)
    assert isinstance(raw, Frame) and (raw.camera, raw.seq, raw.t, raw.width, raw.height) == ("va1", 7, 1.5, 640, 480)
    assert raw.encoding == "bgr8" and raw.data == img.tobytes()
    jpg = frame_message("va1", 8, 1.6, img, encoding="jpeg", jpeg_quality=85)
    assert jpg.encoding == "jpeg" and jpg.data[:2] == b"\xff\xd8" and len(jpg.data) < len(raw.data) / 5
    with pytest.raises(ValueError, match="encoding"):
        frame_message("va1", 0, 0.0, img, encoding="png")
    with pytest.raises(ValueError, match="uint8"):
        frame_message("va1", 0, 0.0, img.astype(np.float32))
