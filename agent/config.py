"""One configuration object for the learning problem, and its presets.

Every value SPEC.md marks [ours] is a named field here, with SPEC's value as the default; the
``paper`` preset is SPEC exactly. Presets are plain ``LearningConfig`` values built by
``preset(name)``; a TOML file (``load_config``) can start from a preset and override any field.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

from msgspec import Meta

from runtime.config import (
    ConfigError,
    Count,
    Fraction,
    Layer,
    PositiveInt,
    Provenance,
    Schema,
    Step,
    between,
    load,
    positive_up_to,
    read_toml,
    section,
)
from worldmodel.camera import CameraConfig
from worldmodel.kinematics import RobotConfig

from .state import StateConfig


@section("actions")
class ActionConfig:
    """15 actions, index a = 5 * i_v + i_w [paper pairs; ours values]."""

    v_mps: Annotated[tuple[Annotated[float, Meta(gt=0, le=10)], ...], Meta(min_length=1)] = (0.08, 0.20, 0.50)
    w_deg_s: Annotated[tuple[between(-720, 720), ...], Meta(min_length=1)] = (-60.0, -30.0, 0.0, 30.0, 60.0)
    dt_s: positive_up_to(60) = 0.5  # [ours] control step

    @property
    def n(self) -> int:
        return len(self.v_mps) * len(self.w_deg_s)

    def pair(self, a: int) -> tuple[float, float]:
        """(v m/s, w rad/s) of action index a."""
        iv, iw = divmod(a, len(self.w_deg_s))
        return self.v_mps[iv], math.radians(self.w_deg_s[iw])

    def speed_level(self, a: int) -> int:
        """l(v) in 1..3 of action a."""
        return a // len(self.w_deg_s) + 1

    def mirror_actions(self) -> list[int]:
        """The action that does the mirror image of action a: same speed, opposite jog."""
        w = self.w_deg_s
        if tuple(-x for x in reversed(w)) != tuple(w):
            raise ValueError(f"actions.w_deg_s {w!r} is not symmetric about 0: actions have no mirror image")
        n_w = len(w)
        return [(a // n_w) * n_w + (n_w - 1 - a % n_w) for a in range(self.n)]

    @property
    def layout_id(self) -> str:
        v = ",".join(f"{x:g}" for x in self.v_mps)
        w = ",".join(f"{x:g}" for x in self.w_deg_s)
        return f"odvs-actions/1 v={v} w={w} dt={self.dt_s:g}"


@section("reward")
class RewardConfig:
    """Reward and termination (SPEC section 3)."""

    success: float = 10.0  # [paper]
    failure: float = -60.0  # [paper] left the view or hit the tripod
    shaping_scale: float = 0.25  # [ours] r = 0.25 (rho_v + rho_th)
    level_span: Annotated[float, Meta(gt=0)] = 2.0  # [ours] rho_v = 1 - |l(v) - l*(D')| / 2
    wanted_level: tuple[PositiveInt, ...] = (1, 1, 2, 2, 3, 3, 3)  # [ours] l* for D4, D8, D12, D30, D60, D120, D240
    tripod_along_arc: bool = True  # [ours] check the whole step's arc against the tripod
    max_steps: PositiveInt = 200  # [ours] timeout: a truncation, not a terminal state


@section("sarsa")
class SarsaConfig:
    """SARSA(lambda) with replacing traces (paper eq. 1)."""

    alpha: Step = 0.5  # [paper]
    gamma: Annotated[float, Meta(gt=0, lt=1)] = 0.95  # [paper]
    lam: Fraction = 0.02  # [paper]
    traces: Literal["paper", "singh-sutton"] = "paper"  # "paper": e(s_t,a_t)=1, others decay; "singh-sutton": also clear e(s_t, a != a_t)
    trace_cutoff: between(0, 1) = 1e-10  # [ours] traces below this are dropped (exact to this tolerance)
    # [ours, beyond the paper] the world is symmetric under a left-right reflection, so Q(s, a) and
    # Q(M s, M a) (mirrored angles, opposite jog) are one value: every update goes to both.
    mirror_sharing: bool = False


@section("epsilon")
class EpsilonConfig:
    """eps_n = floor + amplitude * exp(-n / tau), n the global episode index [ours]."""

    floor: Fraction = 0.01
    amplitude: Fraction = 0.29
    tau_episodes: Annotated[float, Meta(gt=0)] = 4000.0

    def __post_init__(self) -> None:
        if not self.floor + self.amplitude <= 1:
            raise ValueError(f"epsilon.amplitude: floor + amplitude must be <= 1, got {self.floor!r} + {self.amplitude!r}")

    def at(self, n: int) -> float:
        return self.floor + self.amplitude * math.exp(-n / self.tau_episodes)


@section("lem")
class LemConfig:
    """Learning from Easy Missions (SPEC section 4)."""

    missions: Literal["first", "distance"] = "first"  # "first": S_k = {D, Z_R, Z_T, Theta} (1120); "distance": S_k = {D} (7)
    delta_t: PositiveInt = 14  # [paper] episodes per mission before the shift test (re-learning: 1800-2200)
    cap_factor: PositiveInt = 10  # [ours] safeguard: at most cap_factor * delta_t episodes per mission
    zone_order: tuple[Count, ...] = (2, 1, 3, 0, 4)  # [ours] Z3, Z2, Z4, Z1, Z5 (0-based), for Z_R and Z_T
    positive_theta_first: bool = True  # [ours] of two sectors with the same |Theta|, + comes first
    max_start_tries: PositiveInt = 20000  # [ours] rejection-sampling bound for a mission's start state
    skip_empty: bool = True  # [derived] skip missions no configuration can reach
    # [ours, beyond the paper] after the curriculum, this many episodes from the test distribution
    # (random target and start), learning with polish_alpha; 0 (the paper) turns it off.
    polish_episodes: Count = 0
    polish_alpha: Step = 0.5
    polish_epsilon: between(-1, 1) = -1.0  # a fixed epsilon for the polish phase; < 0: the global schedule goes on


@section("evaluation")
class EvalConfig:
    """Greedy evaluation and checkpoints [paper: 200 tests; ours: the rest]."""

    tests: PositiveInt = 200  # [paper]
    report_tests: PositiveInt = 2000  # [ours] the figure any "best" choice is made on
    checkpoint_every: Count = 0  # [ours] episodes between learning-curve checkpoints (0: none)
    checkpoint_tests: PositiveInt = 500  # [ours] validation episodes per checkpoint
    keep_best: bool = False  # [ours] re-learning keeps the best-validated table (never ends below its start)
    # [ours] a later table replaces the kept one only when its validation success is higher by more
    # than this (over 4000 paired validation episodes, about two standard errors of the difference),
    # so noise cannot demote a good start.
    keep_best_margin: Fraction = 0.005
    # [ours] before a kept table replaces a copied start for good, both play this many fresh paired
    # episodes; the start stays unless the kept table's success is higher by more than acceptance_z
    # standard errors of the paired difference (0 tests: no acceptance test).
    acceptance_tests: Count = 0
    acceptance_z: between(0, 100) = 2.0
    # [ours] how a test start's heading is drawn (SPEC section 3): "floor", uniform on the floor (as a
    # person would place the robot), or "image", uniform in the image (the older test figures).
    test_heading: Literal["floor", "image"] = "floor"


@section("adopt")
class AdoptConfig:
    """How a new agent decides whether a copied table fits its camera [ours]."""

    enabled: bool = True  # off: re-learning starts from the copy as it is (the paper)
    probe_tests: Count = 100  # greedy probe episodes on the new camera before re-learning (counted)
    min_success: Fraction = 0.5  # below this the copy is judged not to fit
    try_mirror: bool = True  # also probe the left-right mirrored table (a flipped image)


@section(None)
class LearningConfig:
    """Everything one Vision Agent's learning depends on."""

    name: str = "paper"
    camera: CameraConfig = field(default_factory=CameraConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    state: StateConfig = field(default_factory=StateConfig)
    actions: ActionConfig = field(default_factory=ActionConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    sarsa: SarsaConfig = field(default_factory=SarsaConfig)
    epsilon: EpsilonConfig = field(default_factory=EpsilonConfig)
    lem: LemConfig = field(default_factory=LemConfig)
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    adopt: AdoptConfig = field(default_factory=AdoptConfig)

    def __post_init__(self) -> None:
        if len(self.reward.wanted_level) != self.state.n_d - 1:
            raise ValueError(f"reward.wanted_level: need one level per non-terminal distance class "
                             f"({self.state.n_d - 1}), got {len(self.reward.wanted_level)}")
        if self.state.r_blind_px != self.camera.r_blind_px or self.state.r_rim_px != self.camera.r_rim_px:
            raise ValueError("state.zone_edges_px: first and last edge must equal camera.r_blind_px and camera.r_rim_px")

    @property
    def layout_id(self) -> str:
        return f"{self.state.layout_id}; {self.actions.layout_id}"

    def with_camera(self, **kw: Any) -> "LearningConfig":
        return replace(self, camera=replace(self.camera, **kw))

    def with_robot(self, **kw: Any) -> "LearningConfig":
        return replace(self, robot=replace(self.robot, **kw))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --- presets ------------------------------------------------------------------------------------
def _paper() -> LearningConfig:
    return LearningConfig()


def _paper_relearn() -> LearningConfig:
    # [paper] 7 missions by distance class, Delta_t in [1800, 2200]; [ours] epsilon, keep-best.
    return LearningConfig(
        name="paper-relearn",
        epsilon=EpsilonConfig(floor=0.01, amplitude=0.09, tau_episodes=4000.0),
        lem=LemConfig(missions="distance", delta_t=2000),
        evaluation=EvalConfig(checkpoint_every=1000, checkpoint_tests=4000, keep_best=True, acceptance_tests=10000),
        adopt=AdoptConfig(enabled=False),
    )


def _short_relearn() -> LearningConfig:
    """[ours] A short re-learning for a copied table: the paper's 7 distance missions with Delta_t = 20
    (at most 40 episodes each), then 1500 episodes from the test distribution at alpha = 0.07, mirror
    sharing and lambda = 0.5 as in ``tuned``; the best-validated table is kept, so it never ends below
    the copy it started from."""
    base = LearningConfig()
    return LearningConfig(
        name="short-relearn",
        sarsa=replace(base.sarsa, lam=0.5, mirror_sharing=True),
        epsilon=EpsilonConfig(floor=0.01, amplitude=0.09, tau_episodes=4000.0),
        lem=LemConfig(missions="distance", delta_t=20, cap_factor=2, polish_episodes=1500, polish_alpha=0.07),
        evaluation=EvalConfig(checkpoint_every=100, checkpoint_tests=4000, keep_best=True, acceptance_tests=10000),
    )


def _tuned() -> LearningConfig:
    """[ours] Beyond the paper, every change named (measured one by one in docs/tuning.md):
    - sarsa.mirror_sharing: the world is symmetric under a left-right reflection, so a value and its
      mirror twin are learned as one (twice the experience per value, rare states filled by their twins);
    - lem.delta_t = 2: with sharing, a short stay per mission is enough to seed values easy-to-hard;
    - lem.polish_episodes = 10000 at polish_alpha = 0.05: episodes from the test distribution with a
      small step size, which averages the stochastic outcomes of aliased states that alpha = 0.5 cannot;
    - sarsa.lam = 0.5: longer credit assignment (the paper: success grows with lambda);
    - state: Z1 split at 25 px (Z1 spans the blind disc's edge, SPEC section 5), targets still in
      40 < r <= 240 px: 9216 rows instead of 7680 (8064 non-terminal states instead of 6720);
    - evaluation.keep_best: the table of the best checkpoint (every 1000 episodes, 2000 validation
      episodes) is the result, not the last one."""
    base = LearningConfig()
    return LearningConfig(
        name="tuned",
        state=StateConfig(zone_edges_px=(10.0, 25.0, 40.0, 100.0, 160.0, 210.0, 240.0), first_target_zone=2),
        sarsa=replace(base.sarsa, lam=0.5, mirror_sharing=True),
        lem=replace(base.lem, delta_t=2, zone_order=(3, 2, 4, 1, 0, 5), polish_episodes=10000, polish_alpha=0.05),
        evaluation=replace(base.evaluation, checkpoint_every=1000, checkpoint_tests=2000, keep_best=True),
    )


PRESETS = {
    "paper": _paper,
    "tuned": _tuned,
    "paper-relearn": _paper_relearn,
    "short-relearn": _short_relearn,
}


def preset(name: str) -> LearningConfig:
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(sorted(PRESETS))}") from None


# --- TOML ---------------------------------------------------------------------------------------
# A learning TOML file: top-level ``preset = "..."`` (the base, default "paper") and ``name``, and
# the sections of ``LearningConfig`` (camera, robot, state, actions, reward, sarsa, epsilon, lem,
# evaluation, adopt). The loader is ``runtime.config``'s, as for every configuration.
SCHEMA = Schema(LearningConfig)
SECTIONS = tuple(s for s in SCHEMA.keys() if s is not None)


def _preset_of(layers: list[Layer]) -> tuple[str, str]:
    """The preset named by the layers (the last one wins) and which layer named it."""
    name, source = "paper", "default"
    for layer in layers:
        if "preset" in layer.data:
            name, source = layer.data.pop("preset"), layer.keysources.get("preset", layer.source)
    if name not in PRESETS:
        raise ConfigError(source, "preset", f"unknown preset {name!r}; known: {', '.join(sorted(PRESETS))}")
    return name, source


def load_learning(layers: list[Layer], base: LearningConfig | None = None) -> tuple[LearningConfig, Provenance]:
    """A learning configuration from layers (files, --set, ...) over a preset; the result and where
    each key came from."""
    layers = [Layer(x.source, dict(x.data), dict(x.keysources)) for x in layers]
    named = any("preset" in x.data for x in layers)
    name, source = _preset_of(layers)
    if base is None or named:
        base = preset(name)
    tag = f"preset {base.name}" if source == "default" else f"preset {name} ({source})"
    sources = {k if s is None else f"{s}.{k}": tag for s, keys in SCHEMA.keys().items() for k in keys}
    return load(SCHEMA, layers, base, sources)


def config_from_dict(data: dict, base: LearningConfig | None = None, source: str = "config") -> LearningConfig:
    """Apply a nested dict (as read from TOML) onto a preset (``preset`` key, else ``base``, else
    paper); every unknown key or bad value is a ``ConfigError`` naming ``source`` and the key."""
    return load_learning([Layer(source, dict(data))], base)[0]


def load_config(path: str | Path) -> LearningConfig:
    return config_from_dict(read_toml(path), source=str(path))


# --- the scenarios of SPEC section 6: how a new agent's camera or robot differs from the first one's ----
SCENARIOS: dict[str, dict] = {
    "first": {"camera": {"height_m": 1.8}, "robot": {}, "about": "first agent: 1.8 m, xi 0.9, g 328.64"},
    "T1": {"camera": {"height_m": 2.0}, "robot": {}, "about": "camera at 2.0 m (height only)"},
    "T2": {"camera": {"height_m": 2.4}, "robot": {}, "about": "camera at 2.4 m (height only)"},
    "T3": {"camera": {"height_m": 2.2, "xi": 0.6, "g_px": 262.92}, "robot": {},
           "about": "another mirror: 2.2 m, xi 0.6, g 262.92 (rim sees 5.0 m)"},
    "T4": {"camera": {}, "robot": {"linear_gain": 0.7, "angular_gain": 1.3},
           "about": "another robot: 0.7 x commanded v, 1.3 x commanded w"},
    "T5": {"camera": {"height_m": 2.2, "xi": 0.6, "g_px": 262.92},
           "robot": {"linear_gain": 0.7, "angular_gain": 1.3, "noise": True},
           "about": "T3's camera, T4's robot, actuation noise on"},
    "T6": {"camera": {"height_m": 2.0, "mirrored": True}, "robot": {},
           "about": "T1's camera with the image flipped left-right"},
}


def scenario_config(cfg: LearningConfig, scenario: str) -> LearningConfig:
    """``cfg`` with the camera and robot of a scenario (learning parameters unchanged)."""
    try:
        sc = SCENARIOS[scenario]
    except KeyError:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}") from None
    base_cam = replace(preset("paper").camera, **sc["camera"])
    base_rob = replace(preset("paper").robot, **sc["robot"])
    return replace(cfg, camera=base_cam, robot=base_rob)
