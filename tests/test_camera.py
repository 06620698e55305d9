"""Camera model (SPEC section 1) and unicycle kinematics."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from worldmodel.camera import CameraConfig
from worldmodel.kinematics import RobotConfig, arc_min_radius, unicycle_step


@pytest.mark.parametrize("h,row", [
    (1.8, (0.104, 0.422, 1.130, 2.082, 3.324, 4.500)),
    (2.0, (0.116, 0.468, 1.255, 2.314, 3.694, 5.000)),
    (2.4, (0.139, 0.562, 1.506, 2.777, 4.432, 6.000)),
])
def test_floor_radius_matches_spec_table(h, row):
    cam = CameraConfig(height_m=h)
    got = cam.floor_radius(np.array([10.0, 40.0, 100.0, 160.0, 210.0, 240.0]))
    np.testing.assert_allclose(got, row, atol=0.0006)


def test_rim_sees_4_5_m_at_1_8_m():
    assert CameraConfig().image_radius(4.5) == pytest.approx(240.0, abs=0.01)


@given(r=st.floats(0.0, 240.0), h=st.floats(0.5, 5.0), xi=st.floats(0.0, 0.95))
def test_inverse_of_forward(r, h, xi):
    cam = CameraConfig(height_m=h, xi=xi)
    rho = cam.floor_radius(r)
    # the closed-form inverse loses a little to cancellation (g^2 - a (1 - xi^2)) as xi -> 0: at most
    # 2.2e-6 px (xi ~ 7e-9, on a 400-point grid of xi); 1e-5 px is still far below a pixel
    assert cam.image_radius(rho) == pytest.approx(r, abs=1e-5)


@given(r=st.floats(1.0, 240.0), h=st.floats(0.5, 5.0), h2=st.floats(0.5, 5.0))
def test_height_only_rescales_the_floor(r, h, h2):
    # rho(r; h') = (h'/h) rho(r; h)
    a, b = CameraConfig(height_m=h), CameraConfig(height_m=h2)
    assert b.floor_radius(r) == pytest.approx(h2 / h * a.floor_radius(r), rel=1e-9)


@given(x=st.floats(-4.4, 4.4), y=st.floats(-4.4, 4.4), psi=st.floats(-math.pi, math.pi),
       mirrored=st.booleans())
def test_project_unproject_round_trip(x, y, psi, mirrored):
    if math.hypot(x, y) < 0.05:
        return
    cam = CameraConfig(mirrored=mirrored)
    u, v, hd = cam.project(x, y, psi)
    x2, y2, psi2 = cam.unproject(u, v, hd)
    assert (x2, y2) == pytest.approx((x, y), abs=1e-9)
    assert math.remainder(psi2 - psi, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_image_heading_is_the_image_of_the_heading_ray():
    cam = CameraConfig()
    x, y, psi = 1.3, -0.7, 0.9
    u, v, hd = cam.project(x, y, psi)
    eps = 1e-6
    u2, v2, _ = cam.project(x + eps * math.cos(psi), y + eps * math.sin(psi), psi)
    assert math.atan2(v2 - v, u2 - u) == pytest.approx(hd, abs=1e-5)


def test_mirrored_camera_flips_left_right_and_reverses_turns():
    plain, mirror = CameraConfig(), CameraConfig(mirrored=True)
    u, v, hd = plain.project(1.0, 0.5, 0.3)
    um, vm, hdm = mirror.project(1.0, 0.5, 0.3)
    assert um == pytest.approx(2 * 320 - u) and vm == pytest.approx(v)
    # a left turn on the floor turns the image heading the other way
    _, _, hd_turned = plain.project(1.0, 0.5, 0.4)
    _, _, hdm_turned = mirror.project(1.0, 0.5, 0.4)
    assert math.remainder(hd_turned - hd, 2 * math.pi) > 0 > math.remainder(hdm_turned - hdm, 2 * math.pi)


def test_bad_camera_config_names_the_key():
    # bounds are checked where users' values come in (the one loader); cross-field rules on construction
    from agent.config import config_from_dict
    with pytest.raises(ValueError, match="camera.height_m"):
        config_from_dict({"camera": {"height_m": -1}})
    with pytest.raises(ValueError, match="robot.linear_gain"):
        config_from_dict({"robot": {"linear_gain": 0}})
    with pytest.raises(ValueError, match="camera.r_blind_px"):
        CameraConfig(r_blind_px=300.0)


def _euler(x, y, psi, v, w, dt, n=20000):
    h = dt / n
    pts = []
    for _ in range(n):
        x += v * h * math.cos(psi + 0.5 * w * h)
        y += v * h * math.sin(psi + 0.5 * w * h)
        psi += w * h
        pts.append((x, y))
    return x, y, psi, pts


@pytest.mark.parametrize("v,w", [(0.5, 0.0), (0.2, math.radians(60)), (0.08, math.radians(-30)), (0.5, math.radians(-60))])
def test_unicycle_integration_is_exact(v, w):
    x, y, psi = unicycle_step(1.0, -0.5, 0.7, v, w, 0.5)
    xe, ye, psie, _ = _euler(1.0, -0.5, 0.7, v, w, 0.5)
    assert (x, y, psi) == pytest.approx((xe, ye, psie), abs=1e-9)


@settings(max_examples=200)
@given(x=st.floats(-1, 1), y=st.floats(-1, 1), psi=st.floats(-math.pi, math.pi),
       v=st.sampled_from([0.08, 0.2, 0.5]), wd=st.sampled_from([-60.0, -30.0, 0.0, 30.0, 60.0]))
def test_arc_min_radius_is_the_closest_approach(x, y, psi, v, wd):
    w = math.radians(wd)
    _, _, _, pts = _euler(x, y, psi, v, w, 0.5, n=2000)
    brute = min([math.hypot(x, y)] + [math.hypot(px, py) for px, py in pts])
    assert arc_min_radius(x, y, psi, v, w, 0.5) == pytest.approx(brute, abs=2e-4)


@given(x=st.floats(-4.4, 4.4), y=st.floats(-4.4, 4.4), psi=st.floats(-math.pi, math.pi), mirrored=st.booleans())
def test_image_heading_is_the_image_of_the_heading_ray_everywhere(x, y, psi, mirrored):
    if not 0.2 < math.hypot(x, y) < 4.4:
        return
    cam = CameraConfig(mirrored=mirrored)
    u, v, hd = cam.project(x, y, psi)
    eps = 1e-6
    u2, v2, _ = cam.project(x + eps * math.cos(psi), y + eps * math.sin(psi), psi)
    assert math.remainder(math.atan2(v2 - v, u2 - u) - hd, 2 * math.pi) == pytest.approx(0.0, abs=1e-4)


@given(x=st.floats(-4.4, 4.4), y=st.floats(-4.4, 4.4), psi=st.floats(-math.pi, math.pi), mirrored=st.booleans(),
       h=st.sampled_from([1.8, 2.0, 2.4]))
def test_compiled_projection_agrees_with_the_camera_model(x, y, psi, mirrored, h):
    from agent import kernel as K
    from agent.config import preset
    if math.hypot(x, y) < 0.05:
        return
    P = K.env_params(preset("paper").with_camera(height_m=h, mirrored=mirrored))
    cam = CameraConfig(height_m=h, mirrored=mirrored)
    u, v, hd = cam.project(x, y, psi)
    ku, kv, khd, r, *_ = K.observe(x, y, psi, 320.0, 100.0, P)
    assert (ku, kv) == pytest.approx((u, v), abs=1e-9)
    assert math.remainder(khd - hd, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    kx, ky, kpsi = K.unproject(u, v, hd, P)
    mx, my, mpsi = cam.unproject(u, v, hd)
    assert (kx, ky) == pytest.approx((mx, my), abs=1e-9)
    assert math.remainder(kpsi - mpsi, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)  # pi and -pi are one heading
