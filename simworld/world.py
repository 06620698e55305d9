"""The simulated building: several uncalibrated ceiling cameras and the robots on their floor.

Pure data and functions (no Zenoh, no drawing): the live world process, the renderer
(``simworld.render``), benches and tests build on it.

Frames. The *world* floor frame is metric (x, y in metres, yaw in radians, counter-clockwise from
+x). Each camera has its own *camera-local* floor frame: origin at the foot of the camera, x axis
along the camera's image axis (image azimuth 0, i.e. +u), rotated by ``yaw_deg`` from world x.
``worldmodel.camera.CameraConfig.project`` maps camera-local floor poses to image (u, v, heading);
``to_camera``/``to_world`` move poses between the two floor frames. Because every camera has its
own yaw, height and mirror, the images of neighbouring cameras are rotated and scaled relative to
each other: nothing here is known to an agent.

Configuration. ``load_world(path)`` reads a TOML file (layout in ``simworld/worlds/demo.toml``);
every error names the file and the key. Dataclasses validate themselves; their messages name the
key (``camera.fps: ...``, ``world.cameras[1].id: ...``).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from protocol.keys import BadIdError, check_id

from worldmodel.camera import CameraConfig, wrap_angle
from worldmodel.kinematics import RobotConfig

__all__ = [
    "CameraPose", "RobotSpec", "WorldConfig", "Tripod", "world_from_dict", "load_world",
    "to_camera", "to_world", "camera_view", "views_overlap", "tripods", "DEMO_WORLD",
]

DEMO_WORLD = Path(__file__).with_name("worlds") / "demo.toml"


def _finite(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _fail(where: str, key: str, why: str, value: object) -> None:
    raise ValueError(f"{where}.{key}: {why}, got {value!r}")


@dataclass(frozen=True)
class CameraPose:
    """Where one camera hangs: floor position of its foot, the yaw of its image axis vs world x,
    its optics (``camera``), and how its frames are produced (rate, noise, JPEG quality)."""

    id: str
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_deg: float = 0.0
    camera: CameraConfig = field(default_factory=CameraConfig)
    fps: float = 10.0
    noise_sigma: float = 6.0  # grey levels, Gaussian, independent per pixel and channel
    jpeg_quality: int = 85

    def __post_init__(self) -> None:
        try:
            check_id("camera", self.id)
        except BadIdError as exc:
            raise ValueError(f"camera.id: {exc}") from None
        for key in ("x_m", "y_m", "yaw_deg"):
            if not _finite(getattr(self, key)):
                _fail("camera", key, "must be a finite number", getattr(self, key))
        if not isinstance(self.camera, CameraConfig):
            _fail("camera", "camera", "must be a CameraConfig", self.camera)
        if not (_finite(self.fps) and 0 < self.fps <= 1000):
            _fail("camera", "fps", "must be > 0 (and <= 1000)", self.fps)
        if not (_finite(self.noise_sigma) and 0 <= self.noise_sigma <= 128):
            _fail("camera", "noise_sigma", "must be in [0, 128] grey levels", self.noise_sigma)
        if not (isinstance(self.jpeg_quality, int) and not isinstance(self.jpeg_quality, bool)
                and 1 <= self.jpeg_quality <= 100):
            _fail("camera", "jpeg_quality", "must be an int in [1, 100]", self.jpeg_quality)

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)


def _check_bgr(where: str, key: str, value: object) -> None:
    ok = (isinstance(value, tuple) and len(value) == 3
          and all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 255 for c in value))
    if not ok:
        _fail(where, key, "must be a tuple of 3 ints in [0, 255] (B, G, R)", value)


@dataclass(frozen=True)
class RobotSpec:
    """One robot: its start pose in the world, its body (a disc on the floor) and its colours, and
    how its platform answers commands (``robot``). The green heading marker is a smaller disc at
    the front: centre ``marker_offset * radius_m`` ahead of the body centre, radius
    ``marker_radius * radius_m`` (it lies inside the body disc, so the robot's outline stays a
    disc and its centroid stays its centre)."""

    id: str = "r1"
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_deg: float = 0.0
    radius_m: float = 0.15
    robot: RobotConfig = field(default_factory=RobotConfig)
    body_bgr: tuple[int, int, int] = (40, 40, 220)  # red
    marker_bgr: tuple[int, int, int] = (60, 220, 60)  # green
    marker_offset: float = 0.55
    marker_radius: float = 0.4

    def __post_init__(self) -> None:
        try:
            check_id("robot", self.id)
        except BadIdError as exc:
            raise ValueError(f"robot.id: {exc}") from None
        for key in ("x_m", "y_m", "yaw_deg"):
            if not _finite(getattr(self, key)):
                _fail("robot", key, "must be a finite number", getattr(self, key))
        if not (_finite(self.radius_m) and 0 < self.radius_m <= 5):
            _fail("robot", "radius_m", "must be > 0 (and <= 5 m)", self.radius_m)
        if not isinstance(self.robot, RobotConfig):
            _fail("robot", "robot", "must be a RobotConfig", self.robot)
        _check_bgr("robot", "body_bgr", self.body_bgr)
        _check_bgr("robot", "marker_bgr", self.marker_bgr)
        if not (_finite(self.marker_radius) and 0 < self.marker_radius < 1):
            _fail("robot", "marker_radius", "must be in (0, 1) (a fraction of radius_m)", self.marker_radius)
        if not (_finite(self.marker_offset) and 0 <= self.marker_offset <= 1 - self.marker_radius):
            _fail("robot", "marker_offset", "must be in [0, 1 - marker_radius] (the marker stays on the body)",
                  self.marker_offset)

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)


@dataclass(frozen=True)
class WorldConfig:
    """The whole simulated world: cameras, robots, the physics rate and the seed of its noise."""

    cameras: tuple[CameraPose, ...]
    robots: tuple[RobotSpec, ...] = (RobotSpec(),)
    physics_hz: float = 50.0
    seed: int = 0
    tripod_radius_m: float | None = None  # None: each camera's own blind floor radius

    def __post_init__(self) -> None:
        for key, kind in (("cameras", CameraPose), ("robots", RobotSpec)):
            items = getattr(self, key)
            if isinstance(items, list):
                items = tuple(items)
                object.__setattr__(self, key, items)
            if not isinstance(items, tuple) or not items:
                raise ValueError(f"world.{key}: need at least one {kind.__name__}, got {items!r}")
            seen: dict[str, int] = {}
            for i, item in enumerate(items):
                if not isinstance(item, kind):
                    raise ValueError(f"world.{key}[{i}]: expected a {kind.__name__}, got {type(item).__name__}")
                if item.id in seen:
                    raise ValueError(f"world.{key}[{i}].id: {item.id!r} already used by world.{key}[{seen[item.id]}]")
                seen[item.id] = i
        if not (_finite(self.physics_hz) and 0 < self.physics_hz <= 10_000):
            _fail("world", "physics_hz", "must be > 0 (and <= 10000)", self.physics_hz)
        if not (isinstance(self.seed, int) and not isinstance(self.seed, bool) and 0 <= self.seed < 2**63):
            _fail("world", "seed", "must be an int in [0, 2^63)", self.seed)
        if self.tripod_radius_m is not None and not (_finite(self.tripod_radius_m) and self.tripod_radius_m > 0):
            _fail("world", "tripod_radius_m", "must be > 0 or absent", self.tripod_radius_m)

    def camera(self, camera_id: str) -> CameraPose:
        for pose in self.cameras:
            if pose.id == camera_id:
                return pose
        raise KeyError(f"no camera {camera_id!r} in this world")

    def robot(self, robot_id: str) -> RobotSpec:
        for spec in self.robots:
            if spec.id == robot_id:
                return spec
        raise KeyError(f"no robot {robot_id!r} in this world")


# --- loading ----------------------------------------------------------------------------------------
_NUM, _INT, _BOOL, _STR = "a number", "an integer", "a boolean", "a string"

# TOML key -> expected kind, per table. Keys not listed are errors (a typo must not pass silently).
_WORLD_KEYS = {"physics_hz": _NUM, "seed": _INT, "tripod_radius_m": _NUM}
_CAMERA_KEYS = {"id": _STR, "x_m": _NUM, "y_m": _NUM, "yaw_deg": _NUM, "height_m": _NUM, "xi": _NUM,
                "g_px": _NUM, "mirrored": _BOOL, "fps": _NUM, "noise_sigma": _NUM, "jpeg_quality": _INT}
_ROBOT_KEYS = {"id": _STR, "x_m": _NUM, "y_m": _NUM, "yaw_deg": _NUM, "radius_m": _NUM,
               "linear_gain": _NUM, "angular_gain": _NUM, "noise": _BOOL}
_CAMERA_OPTICS = ("height_m", "xi", "g_px", "mirrored")
_ROBOT_PLATFORM = ("linear_gain", "angular_gain", "noise")


def _type_ok(kind: str, value: object) -> bool:
    if kind == _NUM:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == _INT:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == _BOOL:
        return isinstance(value, bool)
    return isinstance(value, str)


def _table(source: str, where: str, table: object, keys: dict[str, str]) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ValueError(f"{source}: {where}: expected a table, got {table!r}")
    for key, value in table.items():
        if key not in keys:
            raise ValueError(f"{source}: {where}.{key}: unknown key (known: {', '.join(keys)})")
        if not _type_ok(keys[key], value):
            raise ValueError(f"{source}: {where}.{key}: expected {keys[key]}, got {value!r}")
    return dict(table)


def _build(source: str, where: str, prefix: str, make):
    """Run a constructor; re-word its ``prefix.key: ...`` error as ``source: where.key: ...``."""
    try:
        return make()
    except ValueError as exc:
        msg = str(exc)
        if msg.startswith(prefix + "."):
            msg = msg[len(prefix):]
        else:
            msg = ": " + msg
        raise ValueError(f"{source}: {where}{msg}") from None


def world_from_dict(data: dict, source: str = "<world>") -> WorldConfig:
    """Build a world from the TOML layout (``[world]``, ``[[camera]]``, ``[[robot]]``).

    Missing optional keys take the dataclass defaults; ``id`` is required for cameras. Array
    indices in error messages count from 0 (``camera[2]`` is the third ``[[camera]]``).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected a table at the top level, got {type(data).__name__}")
    for key in data:
        if key not in ("world", "camera", "robot"):
            raise ValueError(f"{source}: {key}: unknown table (known: world, [[camera]], [[robot]])")
    w = _table(source, "world", data.get("world", {}), _WORLD_KEYS)
    cams_raw = data.get("camera")
    robots_raw = data.get("robot")
    for name, raw in (("camera", cams_raw), ("robot", robots_raw)):
        if not isinstance(raw, list) or not raw:
            raise ValueError(f"{source}: {name}: need at least one [[{name}]] table")

    for name, raws in (("camera", cams_raw), ("robot", robots_raw)):
        # Checked here too so that the message names the TOML table, not the dataclass field.
        first: dict[object, int] = {}
        for i, raw in enumerate(raws):
            if isinstance(raw, dict) and isinstance(raw.get("id"), str):
                if raw["id"] in first:
                    raise ValueError(f"{source}: {name}[{i}].id: {raw['id']!r} already used by {name}[{first[raw['id']]}]")
                first[raw["id"]] = i

    cameras = []
    for i, raw in enumerate(cams_raw):
        where = f"camera[{i}]"
        c = _table(source, where, raw, _CAMERA_KEYS)
        if "id" not in c:
            raise ValueError(f"{source}: {where}.id: required")
        optics = {k: c.pop(k) for k in _CAMERA_OPTICS if k in c}
        cam = _build(source, where, "camera", lambda: CameraConfig(**optics))
        cameras.append(_build(source, where, "camera", lambda: CameraPose(camera=cam, **c)))

    robots = []
    for i, raw in enumerate(robots_raw):
        where = f"robot[{i}]"
        r = _table(source, where, raw, _ROBOT_KEYS)
        platform = {k: r.pop(k) for k in _ROBOT_PLATFORM if k in r}
        cfg = _build(source, where, "robot", lambda: RobotConfig(**platform))
        robots.append(_build(source, where, "robot", lambda: RobotSpec(robot=cfg, **r)))

    return _build(source, "world", "world", lambda: WorldConfig(cameras=tuple(cameras), robots=tuple(robots), **w))


def load_world(path: str | Path) -> WorldConfig:
    """Read a world TOML file; every error is a ValueError naming the file (and the key)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path.name}: not valid TOML (not UTF-8: {exc.reason} at byte {exc.start})") from None
    except (ValueError, RecursionError) as exc:  # TOMLDecodeError; int() of > 4300 digits; deep nesting
        raise ValueError(f"{path.name}: not valid TOML ({type(exc).__name__}: {str(exc)[:200]})") from None
    return world_from_dict(data, path.name)


# --- geometry ---------------------------------------------------------------------------------------
def to_camera(pose: CameraPose, x, y, yaw):
    """World floor pose (m, m, rad) -> the camera's local floor frame. Works on numpy arrays."""
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    dx = np.subtract(x, pose.x_m)
    dy = np.subtract(y, pose.y_m)
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(np.subtract(yaw, pose.yaw_rad))


def to_world(pose: CameraPose, xc, yc, yawc):
    """The inverse of ``to_camera``."""
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    return (pose.x_m + c * np.asarray(xc) - s * np.asarray(yc),
            pose.y_m + s * np.asarray(xc) + c * np.asarray(yc),
            wrap_angle(np.add(yawc, pose.yaw_rad)))


def camera_view(pose: CameraPose, x: float, y: float, yaw: float) -> tuple[bool, float, float, float]:
    """Ground truth: where the floor pose (x, y, yaw) appears in this camera's image.

    Returns (visible, u, v, heading); visible iff r_blind < r < r_rim for the image radius r of the
    point. u, v, heading are returned even when not visible (they may lie off the ring).
    """
    xc, yc, yawc = to_camera(pose, x, y, yaw)
    cam = pose.camera
    u, v, heading = cam.project(float(xc), float(yc), float(yawc))
    r = float(cam.image_radius(math.hypot(float(xc), float(yc))))
    return cam.r_blind_px < r < cam.r_rim_px, float(u), float(v), float(heading)


def views_overlap(world: WorldConfig) -> list[tuple[str, str]]:
    """Pairs of cameras whose floor discs (radius ``rim_floor_radius_m``) intersect."""
    out = []
    cams = world.cameras
    for i, a in enumerate(cams):
        for b in cams[i + 1:]:
            d = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
            if d < a.camera.rim_floor_radius_m + b.camera.rim_floor_radius_m:
                out.append((a.id, b.id))
    return out


class Tripod(NamedTuple):
    camera: str
    x_m: float
    y_m: float
    radius_m: float


def tripods(world: WorldConfig) -> list[Tripod]:
    """The obstacle under each camera: a floor disc at the camera's foot."""
    return [Tripod(p.id, p.x_m, p.y_m,
                   world.tripod_radius_m if world.tripod_radius_m is not None else p.camera.blind_floor_radius_m)
            for p in world.cameras]
