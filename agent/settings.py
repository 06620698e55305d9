"""Configuration of a live Vision Agent process (``odvs-agent run``): one object, from TOML and flags.

Sections: ``[agent]`` (identity, policy, storage, time), ``[control]`` (claiming, hand-over,
timeouts), ``[online]`` (learning while driving, ``agent.online.OnlineConfig``), ``[detector]``
(``agent.perception.DetectorConfig``), ``[zenoh]`` (``runtime.session.SessionConfig``), ``[view]``
(what is logged to Rerun, ``agent.view.ViewConfig``), ``[security]`` (signed pushed policies,
``SecurityConfig``) and ``[camera]`` (where the frames come from and
where the mirror ring is: ``agent.camera_source.CaptureConfig``, the field ``AgentConfig.capture``;
``agent.camera`` stays the camera's id). The
learning problem itself (state layout, actions, reward, SARSA constants) is a preset of
``agent.config``. Every key is checked; an unknown key or a bad value names the file and the key.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from protocol.keys import check_id
from runtime.session import SessionConfig

from .camera_source import CaptureConfig
from .control import ControlConfig
from .config import PRESETS, LearningConfig, preset, read_toml
from .online import OnlineConfig
from .perception import DetectorConfig
from .policy_store import STRATEGIES
from .view import ViewConfig


@dataclass(frozen=True)
class SecurityConfig:
    """Which pushed policy records the agent accepts (docs/security.md). With the site's public key
    (``odvs-site init`` writes ``policy_signing.pub``), a pushed record must be signed by the site key
    and a record carrying a signature must verify; refusals are counted in ``rejected``."""

    site_public_key: str = ""  # PEM path; "": the one in zenoh.tls_dir when it holds one; "off": none
    require_signed_push: bool = True  # with a key: refuse unsigned pushed records (false: verify only signed ones)

    def __post_init__(self) -> None:
        if not isinstance(self.site_public_key, str):
            raise ValueError(f"security.site_public_key: expected a path, got {self.site_public_key!r}")

    def key_path(self, zenoh: SessionConfig) -> str | None:
        """The public key file in force, or None (no verification)."""
        if self.site_public_key == "off":
            return None
        if self.site_public_key:
            return self.site_public_key
        if zenoh.tls_dir:
            # required when the node directory is used: a directory copied without it must not
            # accept unsigned pushes unnoticed ("off" says so on purpose)
            from security.authority import NODE_SIGN_PUB
            return str(Path(zenoh.tls_dir) / NODE_SIGN_PUB)
        return None


@dataclass(frozen=True)
class AgentConfig:
    id: str = "va1"
    robot: str = "r1"
    camera: str | None = None  # the camera this agent reads; None: the camera with the agent's id
    preset: str = "paper"  # the learning problem (agent.config presets); policies must share its layout
    policy: str | None = None  # a policy file to start from (used when the state dir holds none)
    state_dir: str = "state"  # the agent's own table lives in <state_dir>/<id>/policy.npz
    adopt: str = "best"  # best (pushed first, then best ranked) | rank | none | origin:<id>
    adopt_wait_wall_s: float = 1.0  # at most this long a joining agent asks its peers for records
    # one round of that asking: a query ends as soon as every peer answered, so this bounds only a
    # slow answer (a 0.2-1 MB record over TLS on a loaded machine or a WLAN took more than 50 ms)
    adopt_query_timeout_wall_s: float = 0.5
    adopt_until_episodes: int = 50  # a record arriving later is adopted only before this many own episodes
    accept_pushed: bool = True  # adopt a policy pushed while running (odvs-agent policy push)
    time_scale: float = 1.0  # the world's clock speed (simulation); 1 with a real camera
    seed: int = 0
    # glibc malloc arenas in the agent process (0: the C library's default, 8 per core). With
    # MALLOC_ARENA_MAX=2 (the same glibc setting, given through the environment) the agents' private
    # memory grew 0.79 MB/h (median of 5, max 5.72) over the last hour of a 2-hour soak, against 3.87
    # (max 9.69) with the default, at about the same CPU (docs/load.md). A MALLOC_ARENA_MAX in the
    # environment wins over this.
    malloc_arena_max: int = 2
    rerun: str = "off"  # live viewing: off | save:PATH | connect[:URL] | serve[:PORT], comma-joined (viewer.recording)
    rerun_id: str = "odvs"  # the recording id shared by every process of one run
    control: ControlConfig = field(default_factory=ControlConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    zenoh: SessionConfig = field(default_factory=SessionConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)  # signed pushed policies
    view: ViewConfig = field(default_factory=ViewConfig)  # what is logged when rerun is on
    capture: CaptureConfig = field(default_factory=CaptureConfig)  # the [camera] section: source and ring

    def __post_init__(self) -> None:
        try:
            check_id("agent", self.id)
            check_id("robot", self.robot)
            if self.camera is not None:
                check_id("camera", self.camera)
        except ValueError as exc:
            raise ValueError(f"agent: {exc}") from None
        if self.preset not in PRESETS:
            raise ValueError(f"agent.preset: unknown preset {self.preset!r}; known: {', '.join(sorted(PRESETS))}")
        if self.adopt not in STRATEGIES and not self.adopt.startswith("origin:"):
            raise ValueError(f"agent.adopt: {self.adopt!r}; use one of {', '.join(STRATEGIES)} or origin:<id>")
        if not self.time_scale > 0:
            raise ValueError(f"agent.time_scale: must be > 0, got {self.time_scale!r}")
        from viewer.recording import check_mode
        check_mode(self.rerun, "agent.rerun")
        if not self.adopt_wait_wall_s > 0:
            raise ValueError(f"agent.adopt_wait_wall_s: must be > 0, got {self.adopt_wait_wall_s!r}")
        if not self.adopt_query_timeout_wall_s > 0:
            raise ValueError(f"agent.adopt_query_timeout_wall_s: must be > 0, got {self.adopt_query_timeout_wall_s!r}")
        if not (isinstance(self.malloc_arena_max, int) and not isinstance(self.malloc_arena_max, bool)
                and 0 <= self.malloc_arena_max <= 1024):
            raise ValueError(f"agent.malloc_arena_max: must be an integer in [0, 1024], got {self.malloc_arena_max!r}")

    def push_verifier(self):
        """The ``PolicyStore`` verifier (``security.PushVerifier``), or None without a site key.
        An unreadable or wrong key file raises ``SecurityError`` naming it: the agent does not start."""
        path = self.security.key_path(self.zenoh)
        if path is None:
            return None
        from security.authority import PushVerifier
        return PushVerifier.from_files([path], self.security.require_signed_push)

    @property
    def camera_id(self) -> str:
        return self.camera or self.id

    @property
    def learning(self) -> LearningConfig:
        return preset(self.preset)

    @property
    def own_policy_path(self) -> Path:
        return Path(self.state_dir) / self.id / "policy.npz"


_NESTED = {"control": ControlConfig, "online": OnlineConfig, "detector": DetectorConfig, "zenoh": SessionConfig,
           "security": SecurityConfig, "view": ViewConfig, "camera": CaptureConfig}
# TOML section -> AgentConfig field, where they differ ([camera] is ``capture``: ``agent.camera`` is the id)
_FIELD = {"camera": "capture"}
_NESTED_FIELDS = {_FIELD.get(s, s) for s in _NESTED}


def _coerce(source: str, where: str, old: Any, value: Any, annotation: str) -> Any:
    if isinstance(old, bool) or annotation == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{source}: {where} must be true or false, got {value!r}")
        return value
    if isinstance(old, tuple):
        if not isinstance(value, list):
            raise ValueError(f"{source}: {where} must be a list, got {value!r}")
        return tuple(tuple(v) if isinstance(v, list) else v for v in value)
    if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if old is None or "None" in annotation:
        return value
    if type(old) is not type(value):
        raise ValueError(f"{source}: {where} must be {type(old).__name__}, got {value!r}")
    return value


def _apply(obj: Any, values: dict, source: str, section: str) -> Any:
    known = {f.name: f for f in dataclasses.fields(obj)}
    kw = {}
    for key, value in values.items():
        nested = _NESTED_FIELDS if section == "agent" else ()
        if key not in known or key in nested:
            names = sorted(k for k in known if k not in nested)
            raise ValueError(f"{source}: unknown key {section}.{key}; known: {', '.join(names)}")
        kw[key] = _coerce(source, f"{section}.{key}", getattr(obj, key), value, str(known[key].type))
    try:
        return replace(obj, **kw)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: {exc}") from None


def agent_config_from_dict(data: dict, base: AgentConfig | None = None, source: str = "config") -> AgentConfig:
    cfg = base or AgentConfig()
    data = dict(data)
    changes: dict[str, Any] = {}
    for section, values in data.items():
        if section != "agent" and section not in _NESTED:
            raise ValueError(f"{source}: unknown section [{section}]; known: agent, {', '.join(_NESTED)}")
        if not isinstance(values, dict):
            raise ValueError(f"{source}: [{section}] must be a table")
        if section in _NESTED:
            name = _FIELD.get(section, section)
            changes[name] = _apply(getattr(cfg, name), values, source, section)
    if "agent" in data:
        cfg = _apply(cfg, data["agent"], source, "agent")
    try:
        return replace(cfg, **changes)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: {exc}") from None


def load_agent_config(path: str | Path, base: AgentConfig | None = None) -> AgentConfig:
    return agent_config_from_dict(read_toml(path), base, source=str(path))
