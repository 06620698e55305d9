"""The world's physics and its operator, without Zenoh (simworld.node.World)."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from protocol import messages as m
from simworld.node import SimRunConfig, World
from simworld.world import camera_view, load_world

WORLD = load_world(Path(__file__).resolve().parent / "data" / "world_two.toml")


def _cmd(v, w, seq=1):
    return m.WheelCommand(robot="r1", seq=seq, v=v, w=w, t_wall=1.0)


def _run(world: World, seconds: float, dt: float = 0.02) -> None:
    for _ in range(int(round(seconds / dt))):
        world.step(dt)


def test_the_platform_drives_then_stops_on_its_own_ttl():
    w = World(WORLD, SimRunConfig())
    x0 = w.robots["r1"].x
    w.command(_cmd(0.2, 0.0), w.t)
    _run(w, 0.2)
    b = w.robots["r1"]
    assert b.v > 0 and b.x != x0
    _run(w, 0.5)  # past platform_ttl_s (0.3) with no new command
    assert b.v == 0.0 and b.w == 0.0
    x_rest = b.x
    _run(w, 0.5)
    assert b.x == x_rest


def test_a_tripod_stops_the_robot_and_counts_a_collision():
    w = World(WORLD, SimRunConfig())
    w.place("r1", -0.5, 0.0, 0.0)  # heading straight at va1's tripod at (0, 0)
    for i in range(100):
        w.command(_cmd(0.5, 0.0, seq=i), w.t)
        _run(w, 0.04)
    b = w.robots["r1"]
    assert b.collisions >= 1
    assert math.hypot(b.x, b.y) > w.obstacles[0][2]  # never inside the tripod
    # pinned for rescue_after_s (2 s of the 4 s of pushing): the operator moved it away
    assert b.rescues == 1 and math.hypot(b.x, b.y) > 1.0


def test_a_short_bump_is_not_a_rescue():
    w = World(WORLD, SimRunConfig())
    w.place("r1", -0.3, 0.0, 0.0)
    for i in range(20):
        w.command(_cmd(0.5, 0.0, seq=i), w.t)
        _run(w, 0.04)
    b = w.robots["r1"]
    assert b.collided and b.collisions == 1 and b.rescues == 0


def test_the_operator_puts_back_a_robot_nobody_can_see():
    w = World(WORLD, SimRunConfig(rescue_after_s=2.0))
    w.place("r1", -8.0, 0.0, 0.0)  # outside both views
    _run(w, 1.5)
    assert w.robots["r1"].rescues == 0
    _run(w, 1.0)
    b = w.robots["r1"]
    assert b.rescues == 1
    assert camera_view(WORLD.camera("va1"), b.x, b.y, b.yaw)[0]


def test_a_robot_cut_by_the_rim_of_every_view_is_put_back_too():
    cam = WORLD.camera("va1")
    rho = cam.camera.floor_radius(236.0)  # centre 4 px inside va1's rim, on the side away from va2
    x, y = -rho, 0.0
    vis, u, v, _ = camera_view(cam, x, y, 0.0)
    assert vis and not camera_view(WORLD.camera("va2"), x, y, 0.0)[0]
    w = World(WORLD, SimRunConfig(rescue_after_s=2.0))
    w.place("r1", x, y, 0.0)
    _run(w, 2.5)
    assert w.robots["r1"].rescues == 1
    inside = World(WORLD, SimRunConfig(rescue_after_s=2.0))
    inside.place("r1", -cam.camera.floor_radius(200.0), 0.0, 0.0)
    _run(inside, 2.5)
    assert inside.robots["r1"].rescues == 0


def test_truth_lists_every_camera():
    w = World(WORLD, SimRunConfig())
    w.place("r1", 2.75, 0.0, 0.3)
    t = w.truth("r1")
    assert [c.camera for c in t.cameras] == ["va1", "va2"]
    assert all(c.visible for c in t.cameras)
    assert m.decode(m.Truth, m.encode(t)) == t


def test_a_robot_half_hidden_by_the_blind_disc_is_put_back():
    cam = WORLD.camera("va2")
    rho = cam.camera.floor_radius(15.0)  # centre 5 px outside va2's blind disc
    x, y = cam.x_m + rho, cam.y_m
    assert camera_view(cam, x, y, 0.0)[0] and not camera_view(WORLD.camera("va1"), x, y, 0.0)[0]
    w = World(WORLD, SimRunConfig(rescue_after_s=2.0))
    w.place("r1", x, y, 0.0)
    _run(w, 2.5)
    b = w.robots["r1"]
    assert b.rescues == 1
    assert math.hypot(b.x - cam.x_m, b.y - cam.y_m) > 1.0


@pytest.mark.parametrize("kw", [{"log_burst": 0}, {"log_interval_s": 0}, {"log_burst": 1.5}, {"log_interval_s": -1.0}])
def test_log_limits_that_the_limiter_cannot_take_are_a_config_error_naming_the_keys(kw):
    from simworld.node import SimRunConfig

    with pytest.raises(ValueError, match=rf"sim\.{next(iter(kw))}: expected"):
        SimRunConfig(**kw)


def test_the_world_command_sets_or_refuses_the_rescue_time_naming_the_option(capsys):
    """odvs-sim run --rescue-after-s S (the rim tests keep a robot at the rim longer than 2 s)."""
    from simworld import cli

    assert cli.main(["run", "--world", str(Path(__file__).resolve().parent / "data" / "world_two.toml"),
                     "--rescue-after-s", "-1", "--duration", "0.1"]) == 3  # a configuration error
    assert "--rescue-after-s: sim.rescue_after_s: expected a number > 0, got -1" in capsys.readouterr().err
    assert cli.main(["run", "--world", str(Path(__file__).resolve().parent / "data" / "world_two.toml"),
                     "--time-scale", "0", "--duration", "0.1"]) == 3
    assert "--time-scale: sim.time_scale: expected a number > 0, got 0" in capsys.readouterr().err


# ------------------------------------------------------------------------- robots as obstacles
def _two_robots() -> World:
    from simworld.world import world_from_dict
    cfg = world_from_dict({"camera": [{"id": "va1", "x_m": 0.0, "y_m": 0.0}],
                           "robot": [{"id": "r1", "x_m": 1.0, "y_m": 1.0, "yaw_deg": 0.0},
                                     {"id": "r2", "x_m": 2.0, "y_m": 1.0, "yaw_deg": 180.0}]}, "two robots")
    return World(cfg, SimRunConfig())


def _drive(w: World, robot: str, v: float, seq: int) -> None:
    w.command(m.WheelCommand(robot=robot, seq=seq, v=v, w=0.0, t_wall=1.0), w.t)


def test_two_robots_head_on_touch_stop_both_and_the_truth_reports_gap_and_contacts():
    w = _two_robots()
    r1, r2 = w.robots["r1"], w.robots["r2"]
    start_gap = w.nearest_gap(r1)
    assert start_gap == pytest.approx(1.0 - 2 * 0.15)
    gaps = []
    for i in range(100):  # 4 s of both driving at each other at 0.3 m/s: they meet after about 1.2 s
        _drive(w, "r1", 0.3, i)
        _drive(w, "r2", 0.3, i)
        _run(w, 0.04)
        gaps.append(w.nearest_gap(r1))
    assert min(gaps) >= 0.0 and gaps[-1] < 0.02  # they never overlap; they stand touching
    assert r1.contacts == r2.contacts == 1 and r1.v == r2.v == 0.0  # one contact, both stopped
    t1, t2 = w.truth("r1"), w.truth("r2")
    assert t1.contacts == t2.contacts == 1 and t1.collided and t2.collided
    assert t1.gap_m == t2.gap_m == pytest.approx(gaps[-1]) and t1.closest_gap_m <= t1.gap_m
    assert r1.collisions == r2.collisions == 0 and r1.rescues == r2.rescues == 0  # not a tripod
    back = m.decode(m.Truth, m.encode(t1))
    assert back == t1
    # backing away separates them: allowed, and the contact is over (a new one would count again)
    for i in range(100, 110):
        _drive(w, "r1", -0.3, i)
        _run(w, 0.04)
    assert w.nearest_gap(r1) > 0.02 and not r1.touching and not w.truth("r1").collided  # gap > contact_clear_m
    assert w.truth("r1").closest_gap_m == pytest.approx(min(gaps), abs=1e-9)


def test_a_robot_that_drives_into_one_at_rest_stops_and_the_other_does_not_move():
    w = _two_robots()
    r2 = w.robots["r2"]
    x2 = r2.x
    for i in range(100):
        _drive(w, "r1", 0.3, i)
        _run(w, 0.04)
    assert w.robots["r1"].contacts == r2.contacts == 1 and r2.x == x2 and w.nearest_gap(r2) >= 0.0


def test_one_robot_has_no_gap_and_no_contact_in_its_truth():
    w = World(WORLD, SimRunConfig())
    t = w.truth("r1")
    assert t.contacts == 0 and t.gap_m is None and t.closest_gap_m is None
