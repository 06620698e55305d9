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
