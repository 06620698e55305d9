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
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import numpy as np
from msgspec import Meta

from protocol.keys import BadIdError, check_id
from runtime.config import (
    ConfigError,
    Fraction,
    Positive,
    between,
    convert_table,
    int_between,
    read_toml,
    section,
)
from worldmodel.camera import CameraConfig, wrap_angle
from worldmodel.kinematics import RobotConfig

from .tags import DEFAULT_TAG_FAMILY, DEFAULT_TAG_SIZE_M, family, paper_side_m

__all__ = [
    "CameraPose", "RobotSpec", "WorldConfig", "Tripod", "world_from_dict", "load_world",
    "to_camera", "to_world", "camera_view", "views_overlap", "tripods", "DEMO_WORLD",
]

DEMO_WORLD = Path(__file__).with_name("worlds") / "demo.toml"


BGR = tuple[int_between(0, 255), int_between(0, 255), int_between(0, 255)]


@section("camera")
class CameraPose:
    """Where one camera hangs: floor position of its foot, the yaw of its image axis vs world x,
    its optics (``camera``), and how its frames are produced (rate, noise, JPEG quality)."""

    id: str
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_deg: float = 0.0
    camera: CameraConfig = field(default_factory=CameraConfig)
    fps: Annotated[float, Meta(gt=0, le=1000)] = 10.0
    noise_sigma: between(0, 128) = 6.0  # grey levels, Gaussian, independent per pixel and channel
    jpeg_quality: int_between(1, 100) = 85

    def __post_init__(self) -> None:
        try:
            check_id("camera", self.id)
        except BadIdError as exc:
            raise ValueError(f"camera.id: {exc}") from None

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)


@section("robot")
class RobotSpec:
    """One robot: its start pose in the world, its body (a disc on the floor) and its colours, and
    how its platform answers commands (``robot``). The green heading marker is a smaller disc at
    the front: centre ``marker_offset * radius_m`` ahead of the body centre, radius
    ``marker_radius * radius_m`` (it lies inside the body disc, so the robot's outline stays a
    disc and its centroid stays its centre).

    A robot may carry a fiducial tag on top (simworld.tags, docs/tags.md): ``tag_id`` of the family
    ``tag_family`` (one of ``simworld.tags.TAG_FAMILIES``), its black square ``tag_size_m`` on a
    side, centred on the robot, its x axis forward. Its paper (the square and a one-cell white
    quiet zone) must lie on the body disc. ``tag_id`` None: no tag, the coloured body only."""

    id: str = "r1"
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_deg: float = 0.0
    radius_m: Annotated[float, Meta(gt=0, le=5)] = 0.15
    robot: RobotConfig = field(default_factory=RobotConfig)
    body_bgr: BGR = (40, 40, 220)  # red
    marker_bgr: BGR = (60, 220, 60)  # green
    marker_offset: Fraction = 0.55
    marker_radius: Annotated[float, Meta(gt=0, lt=1)] = 0.4  # a fraction of radius_m
    tag_id: Annotated[int, Meta(ge=0)] | None = None
    tag_family: str = DEFAULT_TAG_FAMILY
    tag_size_m: Annotated[float, Meta(gt=0, le=5)] = DEFAULT_TAG_SIZE_M

    def __post_init__(self) -> None:
        try:
            check_id("robot", self.id)
        except BadIdError as exc:
            raise ValueError(f"robot.id: {exc}") from None
        if not self.marker_offset <= 1 - self.marker_radius:
            raise ValueError(f"robot.marker_offset: must be in [0, 1 - marker_radius] (the marker stays on "
                             f"the body), got {self.marker_offset!r}")
        check_tag(self)

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)


def check_tag(spec: "RobotSpec") -> None:
    """The tag's family is known, its id in the family's range, its paper on the body disc."""
    try:
        fam = family(spec.tag_family)
    except ValueError as exc:
        raise ValueError(f"robot.tag_family: {exc}") from None
    if spec.tag_id is None:
        return
    if spec.tag_id >= fam.ids:
        raise ValueError(f"robot.tag_id: out of range for {spec.tag_family} (ids 0-{fam.ids - 1}), got {spec.tag_id!r}")
    paper = paper_side_m(spec.tag_family, spec.tag_size_m)
    if paper * math.sqrt(2.0) > 2.0 * spec.radius_m + 1e-12:
        most = spec.tag_size_m * 2.0 * spec.radius_m / (paper * math.sqrt(2.0))
        raise ValueError(f"robot.tag_size_m: the tag's paper ({paper:g} m with its quiet zone) must lie on the "
                         f"body (radius_m {spec.radius_m:g}: at most {most:.4f} m), got {spec.tag_size_m!r}")


@section("world")
class TagDefaults:
    """``[world]`` tag_family and tag_size_m: the tag of every robot that does not set its own."""

    tag_family: str = DEFAULT_TAG_FAMILY
    tag_size_m: Annotated[float, Meta(gt=0, le=5)] = DEFAULT_TAG_SIZE_M

    def __post_init__(self) -> None:
        try:
            family(self.tag_family)
        except ValueError as exc:
            raise ValueError(f"world.tag_family: {exc}") from None


@section("world")
class WorldConfig:
    """The whole simulated world: cameras, robots, the physics rate and the seed of its noise."""

    cameras: tuple[CameraPose, ...]
    robots: tuple[RobotSpec, ...] = (RobotSpec(),)
    physics_hz: Annotated[float, Meta(gt=0, le=10_000)] = 50.0
    seed: int_between(0, 2**63 - 1) = 0
    tripod_radius_m: Positive | None = None  # None: each camera's own blind floor radius

    def __post_init__(self) -> None:
        for key, kind in (("cameras", CameraPose), ("robots", RobotSpec)):
            items = tuple(getattr(self, key))
            object.__setattr__(self, key, items)
            if not items:
                raise ValueError(f"world.{key}: need at least one {kind.__name__}, got {items!r}")
            seen: dict[str, int] = {}
            for i, item in enumerate(items):
                if item.id in seen:
                    raise ValueError(f"world.{key}[{i}].id: {item.id!r} already used by world.{key}[{seen[item.id]}]")
                seen[item.id] = i
        tagged: dict[int, int] = {}  # a tag names its robot: one tag id per world, whatever the family
        for i, spec in enumerate(self.robots):
            if spec.tag_id is not None:
                if spec.tag_id in tagged:
                    raise ValueError(f"world.robots[{i}].tag_id: {spec.tag_id!r} already used by "
                                     f"world.robots[{tagged[spec.tag_id]}]")
                tagged[spec.tag_id] = i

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
# The TOML layout: [world], [[camera]] (optics flattened in), [[robot]] (platform flattened in).
# Keys not listed are errors (a typo must not pass silently); types and bounds are the dataclasses'.
_WORLD_TAG_KEYS = ("tag_family", "tag_size_m")  # defaults for the robots' tags ([world], TagDefaults)
_WORLD_KEYS = ("physics_hz", "seed", "tripod_radius_m", *_WORLD_TAG_KEYS)
_CAMERA_OPTICS = ("height_m", "xi", "g_px", "mirrored")
_CAMERA_KEYS = ("id", "x_m", "y_m", "yaw_deg", *_CAMERA_OPTICS, "fps", "noise_sigma", "jpeg_quality")
_ROBOT_PLATFORM = ("linear_gain", "angular_gain", "noise")
_ROBOT_TAG_KEYS = ("tag_id", "tag_family", "tag_size_m")
_ROBOT_KEYS = ("id", "x_m", "y_m", "yaw_deg", "radius_m", *_ROBOT_PLATFORM, *_ROBOT_TAG_KEYS)


def _table(source: str, where: str, table: object, keys: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ConfigError(source, where, f"expected a table, got {table!r}")
    for key in table:
        if key not in keys:
            raise ConfigError(source, f"{where}.{key}", f"unknown key; known: {', '.join(keys)}")
    return dict(table)


def world_from_dict(data: dict, source: str = "<world>") -> WorldConfig:
    """Build a world from the TOML layout (``[world]``, ``[[camera]]``, ``[[robot]]``).

    Missing optional keys take the dataclass defaults; ``id`` is required for cameras. Array
    indices in error messages count from 0 (``camera[2]`` is the third ``[[camera]]``).
    """
    if not isinstance(data, dict):
        raise ConfigError(source, "", f"expected a table at the top level, got {type(data).__name__}")
    for key in data:
        if key not in ("world", "camera", "robot"):
            raise ConfigError(source, key, "unknown table; known: world, [[camera]], [[robot]]")
    w = _table(source, "world", data.get("world", {}), _WORLD_KEYS)
    tag_defaults = convert_table(TagDefaults, {k: w.pop(k) for k in _WORLD_TAG_KEYS if k in w}, source, "world")
    raws = {name: data.get(name) for name in ("camera", "robot")}
    for name, raw in raws.items():
        if not isinstance(raw, list) or not raw:
            raise ConfigError(source, name, f"need at least one [[{name}]] table")
        first: dict[object, int] = {}  # checked here so that the message names the TOML table
        for i, item in enumerate(raw):
            if isinstance(item, dict) and isinstance(item.get("id"), str):
                if item["id"] in first:
                    raise ConfigError(source, f"{name}[{i}].id", f"{item['id']!r} already used by {name}[{first[item['id']]}]")
                first[item["id"]] = i
    tags: dict[int, int] = {}
    for i, item in enumerate(raws["robot"]):
        tag = item.get("tag_id") if isinstance(item, dict) else None
        if isinstance(tag, int) and not isinstance(tag, bool):
            if tag in tags:
                raise ConfigError(source, f"robot[{i}].tag_id", f"{tag!r} already used by robot[{tags[tag]}]")
            tags[tag] = i
    cameras = []
    for i, raw in enumerate(raws["camera"]):
        c = _table(source, f"camera[{i}]", raw, _CAMERA_KEYS)
        if "id" not in c:
            raise ConfigError(source, f"camera[{i}].id", "required")
        c["camera"] = {k: c.pop(k) for k in _CAMERA_OPTICS if k in c}
        cameras.append(convert_table(CameraPose, c, source, f"camera[{i}]"))
    robots = []
    for i, raw in enumerate(raws["robot"]):
        r = _table(source, f"robot[{i}]", raw, _ROBOT_KEYS)
        r["robot"] = {k: r.pop(k) for k in _ROBOT_PLATFORM if k in r}
        for k in _WORLD_TAG_KEYS:
            r.setdefault(k, getattr(tag_defaults, k))
        robots.append(convert_table(RobotSpec, r, source, f"robot[{i}]"))
    return convert_table(WorldConfig, {**w, "cameras": cameras, "robots": robots}, source, "world")


def load_world(path: str | Path) -> WorldConfig:
    """Read a world TOML file; every error is a ``ConfigError`` naming the file (and the key)."""
    return world_from_dict(read_toml(path), Path(path).name)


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
