"""Reward and termination (SPEC section 3), through the compiled world step."""
import math
from dataclasses import replace

import numpy as np
import pytest

from agent import kernel as K
from agent.config import preset

CFG = preset("paper")
P = K.env_params(CFG)
CAM = CFG.camera


def start(u, v, hd):
    return np.array(CAM.unproject(u, v, hd), dtype=np.float64)


def action(v_mps, w_deg):
    return CFG.actions.v_mps.index(v_mps) * 5 + CFG.actions.w_deg_s.index(w_deg)


def test_success_gives_plus_ten_and_ends():
    # robot 6 px from the target, heading straight at it, radial outward, at r = 120 px
    pose = start(440.0, 240.0, 0.0)
    status, r, s = K.env_step(pose, action(0.08, 0.0), 446.0, 240.0, P, K.new_rng(0))
    assert status == K.SUCCESS and r == 10.0
    assert CFG.state.decode(s)[0] == 0  # the goal layer


def test_leaving_the_view_gives_minus_sixty():
    pose = start(320.0 + 238.0, 240.0, 0.0)  # at the rim, heading out
    status, r, s = K.env_step(pose, action(0.5, 0.0), 320.0, 140.0, P, K.new_rng(0))
    assert status == K.LEFT_VIEW and r == -60.0 and s == -1


def test_driving_into_the_tripod_end_point():
    pose = start(320.0 + 12.0, 240.0, math.pi)  # 12 px out, heading to the centre
    status, r, _ = K.env_step(pose, action(0.08, 0.0), 320.0, 100.0, P, K.new_rng(0))
    assert status == K.HIT_TRIPOD and r == -60.0


def test_a_step_whose_arc_crosses_the_tripod_fails_though_both_ends_are_clear():
    rho_b = CAM.blind_floor_radius_m
    # straight 0.25 m step passing 1 cm from the camera's foot: start and end ~12 cm away.
    pose = np.array([-0.125, 0.01, 0.0])
    end = K.unicycle_step(-0.125, 0.01, 0.0, 0.5, 0.0, 0.5)
    assert math.hypot(-0.125, 0.01) > rho_b and math.hypot(end[0], end[1]) > rho_b
    status, r, _ = K.env_step(pose.copy(), action(0.5, 0.0), 320.0, 100.0, P, K.new_rng(0))
    assert status == K.HIT_TRIPOD and r == -60.0
    # The end-point-only variant lets it through.
    P_end = K.env_params(replace(CFG, reward=replace(CFG.reward, tripod_along_arc=False)))
    status, r, _ = K.env_step(pose.copy(), action(0.5, 0.0), 320.0, 100.0, P_end, K.new_rng(0))
    assert status == K.RUNNING


def _shaping(pose_uvh, a, target):
    pose = start(*pose_uvh)
    status, r, s = K.env_step(pose, a, target[0], target[1], P, K.new_rng(0))
    u, v, hd, rr, d, theta, phi = K.observe(pose[0], pose[1], pose[2], target[0], target[1], P)
    return status, r, d, theta


def test_shaping_fast_when_far_and_aligned():
    # far (D120 after the step), aligned: fastest speed is the wanted level 3 -> rho_v = 1
    status, r, d, theta = _shaping((200.0, 240.0, 0.0), action(0.5, 0.0), (360.0, 240.0))
    assert status == K.RUNNING and 60 < d <= 240
    assert r == pytest.approx(0.25 * (1.0 + 1.0 - 2 * abs(theta) / math.pi))


def test_shaping_speeding_near_the_target_is_penalised():
    # near (D8/D12): wanted level 1 or 2; driving at level 3 loses 0.5 or 1.0 of rho_v
    status, r, d, theta = _shaping((420.0, 240.0, 0.0), action(0.5, 0.0), (450.0, 240.0))
    assert status == K.RUNNING
    dc = CFG.state.d_class(d)
    want = CFG.reward.wanted_level[dc - 1]
    assert r == pytest.approx(0.25 * ((1 - abs(3 - want) / 2) + 1 - 2 * abs(theta) / math.pi))
    assert r < 0.5


def test_shaping_misaligned_is_negative():
    # heading away from the target (theta ~ 180 deg): rho_th ~ -1
    status, r, d, theta = _shaping((500.0, 240.0, math.pi), action(0.08, 0.0), (560.0, 240.0))
    assert status == K.RUNNING and abs(theta) > 3.0 and r < 0.0


def test_actions_are_the_fifteen_pairs():
    assert CFG.actions.n == 15
    assert CFG.actions.pair(0) == (0.08, math.radians(-60))
    assert CFG.actions.pair(14) == (0.5, math.radians(60))
    assert [CFG.actions.speed_level(a) for a in (0, 5, 10)] == [1, 2, 3]


def test_a_curved_step_through_the_tripod_with_a_faster_turning_robot():
    # T4's robot turns 1.3x faster than commanded: a 0.5 m/s, 60 deg/s command sweeps a 39 deg arc.
    cfg = CFG.with_robot(linear_gain=1.0, angular_gain=1.3)
    P4 = K.env_params(cfg)
    rho_b = CAM.blind_floor_radius_m
    v, w = 0.5, math.radians(60) * 1.3
    # place the start so that the arc's closest point to the camera's foot lies inside the blind disc
    psi = 0.0
    k = v / w
    for y0 in [i * 0.002 for i in range(-150, 150)]:
        x0 = -0.125
        end = K.unicycle_step(x0, y0, psi, v, w, 0.5)
        if (math.hypot(x0, y0) > rho_b and math.hypot(end[0], end[1]) > rho_b
                and K.arc_min_radius(x0, y0, psi, v, w, 0.5) < 0.8 * rho_b):
            break
    else:
        pytest.fail("no start found whose arc crosses the disc with clear end points")
    status, r, _ = K.env_step(np.array([x0, y0, psi]), action(0.5, 60.0), 320.0, 100.0, P4, K.new_rng(0))
    assert status == K.HIT_TRIPOD and r == -60.0
