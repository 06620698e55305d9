"""One configuration object for the robot bridge, loaded from TOML.

Every safety value is a named field of ``BridgeConfig`` with the ROS 2 ecosystem's default
(``robot_bridge/README.md``). All durations are **simulated seconds** on the process's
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

import re
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any, Literal

from msgspec import Meta

from protocol import keys
from runtime.config import (
    ConfigError,
    Layer,
    Port,
    Positive,
    Provenance,
    Schema,
    between,
    file_layer,
    flag_layer,
    int_between,
    load,
    positive_up_to,
    section,
)
from runtime.session import SessionConfig

from .ros2.driver import Ros2Config

# a host name (RFC 1123 labels) or an IPv4 / IPv6 literal, syntax only (resolved when the driver opens)
_HOST = re.compile(r"(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}"
                   r"[A-Za-z0-9])?)*\.?|[0-9A-Fa-f:.]*:[0-9A-Fa-f:.]*")


BridgeConfigError = ConfigError  # a refused configuration; the message names the source and the key

DRIVERS = ("sim", "udp", "ros2")  # robot_bridge.drivers.DRIVER_KINDS (tests check they agree)
Host = Annotated[str, Meta(pattern=_HOST.pattern.join(("^(?:", ")?$")), max_length=253,
                           description="a host name or an IP address")]


@section("bridge")
class BridgeConfig:
    """The bridge of one robot. Units: m, rad, s (simulated seconds), Hz."""

    robot: str = "r1"
    # sim seconds a grant lives without an accepted command; each accepted command renews it
    lease_s: positive_up_to(3600) = 1.0
    # no fresh accepted command for this long -> bring the robot to rest (twist_mux / diff_drive: 0.5 s)
    watchdog_s: positive_up_to(3600) = 0.5
    # after the watchdog (or any stop) has brought the robot to rest, send zeros this long, then go quiet
    stop_burst_s: between(0, 3600) = 0.5
    # control loop and re-send rate of the live command (per simulated second)
    resend_hz: positive_up_to(1000) = 20.0
    v_max: Positive = 0.5  # m/s, |v| clamp
    w_max: Positive = 2.0  # rad/s, |w| clamp
    a_max: Positive = 2.5  # m/s^2, ramp limit of v (Nav2 velocity smoother default)
    alpha_max: Positive = 3.2  # rad/s^2, ramp limit of w (Nav2 default)
    # a command older than this (bridge receive wall time - its t_wall, scaled to sim seconds) is
    # dropped as stale; 0 disables. Needs synchronized clocks (NTP/PTP) across hosts.
    max_age_s: between(0, 3600) = 0.25
    # LeaseState is re-published at least this often (sim seconds)
    heartbeat_s: positive_up_to(3600) = 0.25
    # claims and hand-offs only to agents whose liveliness token odvs/alive/va/<id> is present
    require_alive: bool = True
    # Each agent's lease requests are budgeted (a token bucket per agent, sim seconds): a claim, or
    # any refused request, takes one token; an agent without one is refused ("rate limited") and
    # counted. An honest agent claims at most once per its control.claim_retry_s (0.5 s: 2 per s),
    # so 4 per s with a burst of 4 is twice that (robot_bridge/README.md, "Claims are budgeted").
    # The holder's requests under its current epoch are never limited.
    claim_rate_per_s: positive_up_to(1000) = 4.0
    claim_burst: int_between(1, 1000) = 4
    # per-agent counters kept for at most this many agent ids (the rest are summed under "others")
    agent_counters_max: int_between(1, 100000) = 256
    # the platform: "sim" (the simulated world, Zenoh), "udp" (a WLAN robot speaking RBP/1, rbp.py)
    # or "ros2" (a ROS 2 robot, the [ros2] section)
    driver: Literal["sim", "udp", "ros2"] = "sim"
    # the RBP/1 robot (driver "udp", both required then): host name or IP literal, UDP port
    udp_host: Host = ""
    udp_port: Port = 0
    # each datagram's time to live on the robot, ms (wall): the robot stops by itself this long after
    # the last datagram, also when the bridge or its host dies. At least two control periods.
    udp_ttl_ms: int_between(1, 65535) = 300
    # the process: simulated seconds per wall second (1 on a real site), where the epoch store lives
    # ("": in memory only), live viewing (viewer.recording) and its recording id
    time_scale: positive_up_to(1000) = 1.0
    state_dir: str = ""
    rerun: str = "off"
    rerun_id: str = "odvs"

    def __post_init__(self) -> None:
        try:
            keys.check_id("robot", self.robot)
        except keys.BadIdError as exc:
            raise BridgeConfigError(f"bridge.robot: {exc}") from None
        from viewer.recording import check_mode
        check_mode(self.rerun, "bridge.rerun")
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


@section(None)
class BridgeSettings:
    """The bridge process's whole configuration: one TOML file of [bridge], [zenoh] and [ros2]."""

    bridge: BridgeConfig = field(default_factory=BridgeConfig)
    zenoh: SessionConfig = field(default_factory=SessionConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)


SCHEMA = Schema(BridgeSettings)


def load_bridge(layers: list[Layer]) -> tuple[BridgeSettings, Provenance]:
    """The bridge's configuration from layers (its file, the environment, --set and flags)."""
    return load(SCHEMA, layers)


def bridge_config_from_dict(data: dict[str, Any], source: str = "<dict>", **overrides: Any) -> BridgeConfig:
    """A ``BridgeConfig`` from the ``[bridge]`` table's mapping; ``overrides`` win (e.g. robot)."""
    flags = flag_layer({f"bridge.{k}": v for k, v in overrides.items()})
    return load_bridge([Layer(source, {"bridge": dict(data)}), flags])[0].bridge


def load_bridge_config(path: str | Path, **overrides: Any) -> BridgeConfig:
    """Load the ``[bridge]`` table of a TOML file (errors name the file and the key)."""
    flags = flag_layer({f"bridge.{k}": v for k, v in overrides.items()})
    return load_bridge([file_layer(path), flags])[0].bridge
