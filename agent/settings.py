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

from dataclasses import field, replace
from pathlib import Path

from protocol.keys import check_id
from runtime.config import (
    Count,
    Layer,
    Provenance,
    Schema,
    file_layer,
    int_between,
    load,
    positive_up_to,
    section,
)
from runtime.session import SessionConfig

from .camera_source import CaptureConfig
from .config import PRESETS, LearningConfig, LemConfig, SarsaConfig, preset
from .control import ControlConfig
from .online import LIVE_LEARNING, OnlineConfig, live_learning
from .perception import DetectorConfig
from .policy_store import STRATEGIES
from .view import ViewConfig


@section("security")
class SecurityConfig:
    """Which pushed policy records the agent accepts (docs/security.md). With the site's public key
    (``odvs-site init`` writes ``policy_signing.pub``), a pushed record must be signed by the site key
    and a record carrying a signature must verify; refusals are counted in ``rejected``."""

    site_public_key: str = ""  # PEM path; "": the one in zenoh.tls_dir when it holds one; "off": none
    require_signed_push: bool = True  # with a key: refuse unsigned pushed records (false: verify only signed ones)
    # With a node directory (zenoh.tls_dir): sign this agent's records with its node key, and refuse
    # an agent's record that its origin did not sign (certificate by the site CA, CN = the origin),
    # whoever delivered it (docs/security.md, "Records signed by their origin").
    sign_records: bool = True
    require_origin_signature: bool = True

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


@section("agent")
class AgentConfig:
    id: str = "va1"
    robot: str = "r1"
    camera: str | None = None  # the camera this agent reads; None: the camera with the agent's id
    preset: str = "paper"  # the learning problem (agent.config presets); policies must share its layout
    policy: str | None = None  # a policy file to start from (used when the state dir holds none)
    state_dir: str = "state"  # the agent's own table lives in <state_dir>/<id>/policy.npz
    adopt: str = "best"  # best (the newest push, else the best probed) | rank | none | origin:<id>
    adopt_wait_wall_s: positive_up_to(3600) = 1.0  # at most this long a joining agent asks its peers for records
    # one round of that asking: a query ends as soon as every peer answered, so this bounds only a
    # slow answer (a large record over TLS on a loaded machine or a WLAN can take longer than 50 ms)
    adopt_query_timeout_wall_s: positive_up_to(3600) = 0.5
    adopt_until_episodes: Count = 50  # a record arriving later is adopted only before this many own episodes
    # A joiner does not rank its peers' records on what they claim (a record carries its own success
    # rate): it probes the candidates with this many greedy episodes each on its own camera model
    # (about 2 ms a candidate of the paper's layout once its probe process is ready; docs/security.md,
    # "What a record claims") and adopts the best one that
    # beats zero knowledge on the same episodes; 0: rank on the claims alone. A signed push is
    # an operator's choice and is not probed.
    adopt_probe_tests: int_between(0, 100_000) = 50
    adopt_probe_max: int_between(1, 1000) = 8  # candidates probed at most (the best-claimed first)
    # The probes run in a child process (the agent's own never loads the offline kernel), started
    # with the agent; a machine's very first run compiles the kernel there (about 15 s here). A join
    # waits for the answer at most this long, then adopts nothing and learns from zero.
    adopt_probe_timeout_wall_s: positive_up_to(3600) = 60.0
    # Serving the records it holds (queries on odvs/policy/*; docs/security.md, "Transport limits";
    # docs/reliability.md has 180 queries of 30 bytes that once brought back 666 MB). The querier's
    # certificate is not visible to the application, so one budget covers every querier: this many
    # queries a second, up to a burst (a site whose agents all join at once asks each about twice
    # per joiner); a refused query gets no reply and counts in the status's ``rejected``.
    policy_queries_per_s: positive_up_to(1000) = 2.0
    policy_query_burst: int_between(1, 100_000) = 20
    # at most this many reply bytes per query: its own record first, then pushed ones, then the
    # others that fit; the first record is always sent (about 9 learnt tables of the paper's size)
    policy_reply_max_bytes: int_between(1024, 2**30) = 2 * 2**20
    # A policy record larger than a record of this agent's layout can be (its table at zlib's worst
    # case, plus this much for the header: lineage, notes, signature) is refused by its size before
    # it is copied out of Zenoh (max_record_bytes). The protocol allows 16 MiB; 40 records of 15 MB
    # on a key an agent may write once took another agent from 234 to 869 MB (docs/security.md,
    # "Transport limits"). 1 MiB of header holds a lineage of about 14,000 ancestors.
    record_header_max_bytes: int_between(4096, 2**24) = 2**20
    accept_pushed: bool = True  # adopt a policy pushed while running (odvs-agent policy push)
    time_scale: positive_up_to(1000) = 1.0  # the world's clock speed (simulation); 1 with a real camera
    seed: Count = 0
    # glibc malloc arenas in the agent process (0: the C library's default, 8 per core); 2 keeps the
    # agents' memory flat over long runs (docs/load.md has the soak). MALLOC_ARENA_MAX in the
    # environment wins over this.
    malloc_arena_max: int_between(0, 1024) = 2
    rerun: str = "off"  # live viewing: off | save:PATH | connect[:URL] | serve[:PORT], comma-joined (viewer.recording)
    rerun_id: str = "odvs"  # the recording id shared by every process of one run
    control: ControlConfig = field(default_factory=ControlConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    zenoh: SessionConfig = field(default_factory=SessionConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)  # signed pushed policies
    view: ViewConfig = field(default_factory=ViewConfig)  # what is logged when rerun is on
    capture: CaptureConfig = field(default_factory=CaptureConfig)  # the [camera] section: source and ring
    # online learning's SARSA(lambda) and LEM constants; None: the preset's with the live agent's
    # defaults (agent.online.LIVE_LEARNING: a gentler step and shorter missions)
    sarsa: SarsaConfig | None = None
    lem: LemConfig | None = None

    def __post_init__(self) -> None:
        for key, kind in (("id", "agent"), ("robot", "robot"), ("camera", "camera")):
            if getattr(self, key) is not None:
                try:
                    check_id(kind, getattr(self, key))
                except ValueError as exc:
                    raise ValueError(f"agent.{key}: {exc}") from None
        if self.preset not in PRESETS:
            raise ValueError(f"agent.preset: unknown preset {self.preset!r}; known: {', '.join(sorted(PRESETS))}")
        live = live_learning(preset(self.preset))  # [sarsa] and [lem] not given: the preset's, as the live agent learns
        if self.sarsa is None:
            object.__setattr__(self, "sarsa", live.sarsa)
        if self.lem is None:
            object.__setattr__(self, "lem", live.lem)
        if self.adopt not in STRATEGIES and not self.adopt.startswith("origin:"):
            raise ValueError(f"agent.adopt: {self.adopt!r}; use one of {', '.join(STRATEGIES)} or origin:<id>")
        from viewer.recording import check_mode
        check_mode(self.rerun, "agent.rerun")

    def push_verifier(self):
        """The ``PolicyStore`` verifier (``security.PushVerifier``), or None without a site key.
        An unreadable or wrong key file raises ``SecurityError`` naming it: the agent does not start."""
        path = self.security.key_path(self.zenoh)
        if path is None:
            return None
        from security.authority import PushVerifier
        return PushVerifier.from_files([path], self.security.require_signed_push)

    def origin_verifier(self):
        """The ``PolicyStore`` origin check (``security.origin.OriginVerifier``), or None on a site
        without a node directory. An unreadable CA raises ``SecurityError``: the agent does not start."""
        if not self.zenoh.tls_dir:
            return None
        from security.origin import OriginVerifier
        return OriginVerifier.from_dir(self.zenoh.tls_dir, self.security.require_origin_signature)

    def origin_signer(self):
        """What signs this agent's records (``security.origin.OriginSigner``), or None."""
        if not (self.zenoh.tls_dir and self.security.sign_records):
            return None
        from security.origin import OriginSigner
        return OriginSigner.from_dir(self.zenoh.tls_dir)

    @property
    def camera_id(self) -> str:
        return self.camera or self.id

    @property
    def learning(self) -> LearningConfig:
        """The preset with this agent's [sarsa] and [lem] (its online learning's constants)."""
        return replace(preset(self.preset), sarsa=self.sarsa, lem=self.lem)

    @property
    def max_record_bytes(self) -> int:
        """The largest policy record of this agent's layout (``record_header_max_bytes``): the
        table's bytes as zlib's worst case (its ``compressBound``) plus the header allowance, never
        more than the protocol's 16 MiB. The paper's layout: 1,970,470 bytes."""
        from protocol.policy_record import DEFAULT_MAX_BYTES
        state = self.learning.state
        raw = state.n_states * self.learning.actions.n * 8
        bound = raw + (raw >> 12) + (raw >> 14) + (raw >> 25) + 13  # zlib's compressBound
        return min(DEFAULT_MAX_BYTES, bound + self.record_header_max_bytes)

    @property
    def own_policy_path(self) -> Path:
        return Path(self.state_dir) / self.id / "policy.npz"


# --- TOML ----------------------------------------------------------------------------------------------
# An agent's file: [agent] holds AgentConfig's own keys; [camera] is the ``capture`` field
# (``agent.camera`` is the camera's id). The loader is ``runtime.config``'s.
SCHEMA = Schema(AgentConfig, root="agent", rename={"camera": "capture"},
                refused={s: f"the learning problem is the preset's (agent.preset): an agent's file cannot set [{s}]"
                         for s in ("state", "actions", "reward", "epsilon", "evaluation", "adopt")})


def load_agent(layers: list[Layer], base: AgentConfig | None = None) -> tuple[AgentConfig, Provenance]:
    """An agent's configuration from layers (its file, the environment, --set and flags) and where
    each key's value came from. [sarsa] and [lem] start from the preset the layers name
    (agent.preset), with the live agent's defaults."""
    name = None
    for layer in layers:
        table = layer.data.get("agent")
        if isinstance(table, dict) and isinstance(table.get("preset"), str):
            name = table["preset"]
    base = base or AgentConfig()
    if name is not None and name != base.preset and name in PRESETS:
        base = replace(base, preset=name, sarsa=None, lem=None)
    tag = f"preset {base.preset}"
    sources = {f"{sec}.{key}": tag for sec in ("sarsa", "lem") for key in SCHEMA.keys()[sec]}
    sources.update({f"{sec}.{key}": "live agent default" for sec, table in LIVE_LEARNING.items() for key in table})
    return load(SCHEMA, layers, base, sources)


def agent_config_from_dict(data: dict, base: AgentConfig | None = None, source: str = "config") -> AgentConfig:
    return load_agent([Layer(source, dict(data))], base)[0]


def load_agent_config(path: str | Path, base: AgentConfig | None = None) -> AgentConfig:
    return load_agent([file_layer(path)], base)[0]
