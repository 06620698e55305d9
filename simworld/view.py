"""What the world process shows in the shared Rerun recording: the top-down map from ground truth.

Static (once): each camera's foot with its id, its view on the floor (the rim's floor circle, and
the blind disc under it), the tripods. Then at ``rerun_hz`` of simulated time: every robot's pose,
heading and path (the last ``path_points`` poses). Coordinates are world metres logged as (x, -y),
so that the 2D view, whose y axis points down, shows a map with y up. Entity paths come from
``viewer.recording`` (``/world/top/...``).
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from protocol import messages as m
from viewer import recording as rv

from .world import WorldConfig, tripods


def map_xy(x: float, y: float) -> list[float]:
    """World metres -> the 2D view's coordinates (y flipped: north up)."""
    return [float(x), -float(y)]


def circle(x: float, y: float, r: float, n: int = 72) -> list[list[float]]:
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    return [map_xy(x + r * math.cos(t), y + r * math.sin(t)) for t in a]


class WorldView:
    def __init__(self, viewer: rv.Viewer, world: WorldConfig, path_points: int = 600, path_every: int = 5) -> None:
        self.viewer = viewer
        self.world = world
        self.path_every = path_every  # the path is redrawn every n-th update (it is the costly part)
        self.updates: dict[str, int] = {r.id: 0 for r in world.robots}
        self.paths: dict[str, deque] = {r.id: deque(maxlen=path_points) for r in world.robots}

    def static(self) -> None:
        v = self.viewer
        if not v.enabled:
            return
        cams = self.world.cameras
        v.points(rv.world("cameras"), [map_xy(c.x_m, c.y_m) for c in cams], radii=[0.08] * len(cams),
                 colours=[rv.COLOURS["camera"]] * len(cams), labels=[c.id for c in cams], static=True)
        rims = [circle(c.x_m, c.y_m, c.camera.rim_floor_radius_m) for c in cams]
        blinds = [circle(c.x_m, c.y_m, c.camera.blind_floor_radius_m, 24) for c in cams]
        v.strips(rv.world("views"), rims + blinds, colours=[rv.COLOURS["view"]] * len(cams) +
                 [rv.COLOURS["zone"]] * len(cams), radius=0.02, static=True)  # the camera's label names it
        tps = tripods(self.world)
        v.points(rv.world("tripods"), [map_xy(t.x_m, t.y_m) for t in tps], radii=[t.radius_m for t in tps],
                 colours=[rv.COLOURS["tripod"]] * len(tps), static=True)

    def update(self, truth: m.Truth) -> None:
        v = self.viewer
        if not v.enabled:
            return
        v.time(truth.t)
        path = self.paths[truth.robot]
        path.append(map_xy(truth.x, truth.y))
        seen = [c.camera for c in truth.cameras if c.visible]
        label = f"{truth.robot}: seen by {', '.join(seen) if seen else 'nobody'}"
        v.point(rv.world(f"robot/{truth.robot}"), *map_xy(truth.x, truth.y), radius=0.12,
                colour=rv.COLOURS["robot"], label=label)
        v.arrow(rv.world(f"robot/{truth.robot}/heading"), *map_xy(truth.x, truth.y),
                0.35 * math.cos(truth.yaw), -0.35 * math.sin(truth.yaw), colour=rv.COLOURS["robot"])
        self.updates[truth.robot] += 1
        if len(path) >= 2 and (self.updates[truth.robot] - 1) % self.path_every == 0:
            v.strips(rv.world(f"path/{truth.robot}"), [list(path)], colours=[rv.COLOURS["path"]], radius=0.015)
