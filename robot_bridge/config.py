"""One configuration object for the robot bridge, loaded from TOML.

Every safety value is a named field of ``BridgeConfig`` with the ROS 2 ecosystem's default
(``../shared/design/ROBOT_BRIDGE.md``). All durations are **simulated seconds** on the process's
``ScaledClock`` (scale 1 = wall seconds, what a real robot uses), so a demo at 5x keeps the
proportions of lease, watchdog and stop burst.

TOML layout (every key optional; an unknown table or key is refused by name)::

    [bridge]
    robot = "r1"
    lease_s = 1.0
    watchdog_s = 0.5
    ...
    driver = "udp"               # an RBP/1 robot (default "sim")
    udp_host = "192.168.4.1"
    udp_port = 9000
    udp_ttl_ms = 300
    [zenoh]                      # optional; command-line options override these
    mode = "peer"
    listen = ["tcp/127.0.0.1:7447"]
    connect = []
    multicast = false
    lease_ms = 1000                   # Zenoh link lease: hang detection (docs/network-faults.md)
    tls_dir = "site/nodes/bridge-r1"   # optional: mutual TLS + the site ACL (docs/security.md)
"""
from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol import keys


# a host name (RFC 1123 labels) or an IPv4 / IPv6 literal, syntax only (resolved when the driver opens)
_HOST = re.compile(r"(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}"
                   r"[A-Za-z0-9])?)*\.?|[0-9A-Fa-f:.]*:[0-9A-Fa-f:.]*")


class BridgeConfigError(ValueError):
    """A refused configuration; the message names the file and the key."""


@dataclass(frozen=True)
class BridgeConfig:
    """The bridge of one robot. Units: m, rad, s (simulated seconds), Hz."""

    robot: str = "r1"
    # sim seconds a grant lives without an accepted command; each accepted command renews it
    lease_s: float = 1.0
    # no fresh accepted command for this long -> bring the robot to rest (twist_mux / diff_drive: 0.5 s)
    watchdog_s: float = 0.5
    # after the watchdog (or any stop) has brought the robot to rest, send zeros this long, then go quiet
    stop_burst_s: float = 0.5
    # control loop and re-send rate of the live command (per simulated second)
    resend_hz: float = 20.0
    v_max: float = 0.5  # m/s, |v| clamp
    w_max: float = 2.0  # rad/s, |w| clamp
    a_max: float = 2.5  # m/s^2, ramp limit of v (Nav2 velocity smoother default)
    alpha_max: float = 3.2  # rad/s^2, ramp limit of w (Nav2 default)
    # a command older than this (bridge receive wall time - its t_wall, scaled to sim seconds) is
    # dropped as stale; 0 disables. Needs synchronized clocks (NTP/PTP) across hosts.
    max_age_s: float = 0.25
    # LeaseState is re-published at least this often (sim seconds)
    heartbeat_s: float = 0.25
    # claims and hand-offs only to agents whose liveliness token odvs/alive/va/<id> is present
    require_alive: bool = True
    # the platform: "sim" (the simulated world, Zenoh) or "udp" (a WLAN robot speaking RBP/1, rbp.py)
    driver: str = "sim"
    # the RBP/1 robot (driver "udp", both required then): host name or IP literal, UDP port
    udp_host: str = ""
    udp_port: int = 0
    # each datagram's time to live on the robot, ms (wall): the robot stops by itself this long after
    # the last datagram, also when the bridge or its host dies. At least two control periods.
    udp_ttl_ms: int = 300

    def __post_init__(self) -> None:
        from .drivers import DRIVER_KINDS

        try:
            keys.check_id("robot", self.robot)
        except keys.BadIdError as exc:
            raise BridgeConfigError(f"bridge.robot: {exc}") from None
        positive = ("lease_s", "watchdog_s", "resend_hz", "v_max", "w_max", "a_max", "alpha_max", "heartbeat_s")
        non_negative = ("stop_burst_s", "max_age_s")
        strings = ("robot", "driver", "udp_host")
        integers = {"udp_port": (0, 65535), "udp_ttl_ms": (1, 65535)}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in strings:
                if not isinstance(value, str):
                    raise BridgeConfigError(f"bridge.{f.name}: expected a string, got {value!r}")
                continue
            if f.name == "require_alive":
                if not isinstance(value, bool):
                    raise BridgeConfigError(f"bridge.require_alive: expected true or false, got {value!r}")
                continue
            if f.name in integers:
                lo, hi = integers[f.name]
                if isinstance(value, bool) or not isinstance(value, int):
                    raise BridgeConfigError(f"bridge.{f.name}: expected an integer, got {value!r}")
                if not lo <= value <= hi:
                    raise BridgeConfigError(f"bridge.{f.name}: must be in {lo}..{hi}, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise BridgeConfigError(f"bridge.{f.name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise BridgeConfigError(f"bridge.{f.name}: must be finite, got {value!r}")
            if f.name in positive and not value > 0:
                raise BridgeConfigError(f"bridge.{f.name}: must be > 0, got {value!r}")
            if f.name in non_negative and not value >= 0:
                raise BridgeConfigError(f"bridge.{f.name}: must be >= 0, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.lease_s > 3600:
            raise BridgeConfigError(f"bridge.lease_s: at most 3600 s, got {self.lease_s!r}")
        if self.resend_hz > 1000:
            raise BridgeConfigError(f"bridge.resend_hz: at most 1000, got {self.resend_hz!r}")
        if self.driver not in DRIVER_KINDS:
            raise BridgeConfigError(f"bridge.driver: {self.driver!r} is not a driver (one of {', '.join(DRIVER_KINDS)})")
        if self.udp_host and not _HOST.fullmatch(self.udp_host):
            raise BridgeConfigError(f"bridge.udp_host: not a host name or IP address: {self.udp_host!r}")
        if self.driver == "udp":
            for name, value in (("udp_host", self.udp_host), ("udp_port", self.udp_port)):
                if not value:
                    raise BridgeConfigError(f"bridge.{name}: required with driver \"udp\" (the robot's "
                                            f"address; on the command line --robot-addr HOST:PORT)")
        min_ttl = 2000.0 / self.resend_hz
        if self.udp_ttl_ms < min_ttl:
            raise BridgeConfigError(f"bridge.udp_ttl_ms: at least two control periods ({min_ttl:g} ms at "
                                    f"resend_hz {self.resend_hz:g}), got {self.udp_ttl_ms}: a shorter TTL "
                                    f"stops the robot between two datagrams")

    @property
    def period_s(self) -> float:
        """Control-loop period in simulated seconds."""
        return 1.0 / self.resend_hz


_BRIDGE_KEYS = {f.name for f in dataclasses.fields(BridgeConfig)}
_ZENOH_KEYS = {"mode", "listen", "connect", "multicast", "multicast_interface", "lease_ms", "keep_alive",
               "shared_memory", "tls_dir", "tls_ca", "tls_cert", "tls_key", "acl"}  # the last five: docs/security.md


def _read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise BridgeConfigError(f"{path}: no such configuration file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BridgeConfigError(f"{path}: cannot read: {exc}") from None
    except (ValueError, RecursionError) as exc:  # TOMLDecodeError; int() of > 4300 digits; deep nesting
        raise BridgeConfigError(f"{path}: not valid TOML: {type(exc).__name__}: {str(exc)[:200]}") from None
    for top, value in data.items():
        if top not in ("bridge", "zenoh", "ros2"):
            raise BridgeConfigError(f"{path}: unknown key {top} (expected the tables [bridge], [zenoh] and [ros2])")
        if not isinstance(value, dict):
            raise BridgeConfigError(f"{path}: {top} must be a table")
    return data


def bridge_config_from_dict(data: dict[str, Any], source: str = "<dict>", **overrides: Any) -> BridgeConfig:
    """A ``BridgeConfig`` from the ``[bridge]`` table's mapping; ``overrides`` win (e.g. --robot)."""
    for k in data:
        if k not in _BRIDGE_KEYS:
            raise BridgeConfigError(f"{source}: unknown key bridge.{k}")
    values = dict(data)
    values.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return BridgeConfig(**values)
    except BridgeConfigError as exc:
        raise BridgeConfigError(f"{source}: {exc}") from None


def load_bridge_config(path: str | Path, **overrides: Any) -> BridgeConfig:
    """Load the ``[bridge]`` table of a TOML file (errors name the file and the key)."""
    data = _read_toml(path)
    return bridge_config_from_dict(data.get("bridge", {}), source=str(path), **overrides)


def load_ros2_section(path: str | Path | None, **overrides: Any):
    """The ``[ros2]`` table (driver "ros2": ``robot_bridge.ros2.Ros2Config``), every key checked by
    name; ``overrides`` (from flags) win. Without a file: the defaults plus the overrides."""
    from .ros2 import Ros2ConfigError, ros2_config_from_dict

    data = dict(_read_toml(path).get("ros2", {})) if path else {}
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return ros2_config_from_dict(data, source=str(path) if path else "--ros2-* flags")
    except Ros2ConfigError as exc:
        raise BridgeConfigError(str(exc)) from None


def load_zenoh_section(path: str | Path) -> dict[str, Any]:
    """The optional ``[zenoh]`` table (keys of ``runtime.session.SessionConfig``), checked by name."""
    data = _read_toml(path).get("zenoh", {})
    for k, v in data.items():
        if k not in _ZENOH_KEYS:
            raise BridgeConfigError(f"{path}: unknown key zenoh.{k}")
        if k in ("listen", "connect") and not (isinstance(v, list) and all(isinstance(e, str) for e in v)):
            raise BridgeConfigError(f"{path}: zenoh.{k}: expected a list of endpoint strings, got {v!r}")
        if k in ("tls_dir", "tls_ca", "tls_cert", "tls_key", "acl") and not isinstance(v, str):
            raise BridgeConfigError(f"{path}: zenoh.{k}: expected a path string, got {v!r}")
    return dict(data)
