"""Learning while driving: SARSA(lambda) + LEM on the live agent, from image measurements only.

The offline trainer (``agent.kernel``) steps a simulated world; the live Vision Agent has no world,
only detections of the robot in its own 640x480 image. This module is the same learner, one decision
at a time, fed from image quantities (no simulator, no threads, no I/O):

- ``observe_image``: the paper's state (D, Z_R, Z_T, Theta, Phi) from the robot's pixel position and
  image heading and the target pixel, exactly as ``kernel.observe`` + ``kernel.state_index``.
- ``step_outcome``: reward and termination of one control step, exactly as ``kernel.env_step``, from
  the next observation (or from "the robot is gone, last seen near the rim / the tripod / elsewhere").
- ``OnlineLearner``: SARSA(lambda) with the kernel's replacing traces, one decision at a time
  (``begin`` / ``step`` / ``end``), with counters for status reports.
- ``OnlineEpisode``: one episode's call order (first frame -> begin, each next frame -> step or end,
  the step limit, lost frames), the piece an agent process drives per decision.
- ``PracticeChooser``: LEM online. The robot's start state is wherever it happens to be; the agent
  picks the *target* so that the robot's current state lies in the current mission.

Equivalence with the offline learner: the learner calls the kernel's own ``eps_greedy`` and
``trace_update`` on its table with its own splitmix64 stream (``OnlineLearner.rng``), and computes
the TD errors with the same floating-point expressions as ``kernel.sarsa_episode``. Driving it (or
an ``OnlineEpisode``) through ``kernel.env_step`` with that stream reproduces
``kernel.sarsa_episode``'s Q-table bit for bit (tests/test_online.py).

Everything is in image pixels of the agent's own camera; the camera centre (cx, cy) defaults to the
paper's (320, 240).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from . import sarsa as K
from .config import LearningConfig
from .lem import Mission, distance_missions, first_missions, shift_due
from .state import StateConfig, sector_centre_deg

__all__ = [
    "OnlineConfig", "ImageObs", "observe_image", "step_outcome", "classify_lost", "rim_turn_action", "TurnSense", "wrap",
    "OnlineLearner", "EpisodeResult", "OnlineEpisode", "Decision", "PracticeChooser",
    "RUNNING", "SUCCESS", "LEFT_VIEW", "HIT_TRIPOD", "OCCLUDED", "TIMEOUT", "ABANDONED",
]

# Step statuses (the kernel's names, plus "occluded": not seen, not terminal).
RUNNING, SUCCESS, LEFT_VIEW, HIT_TRIPOD = "running", "success", "left_view", "hit_tripod"
OCCLUDED = "occluded"
# Episode outcomes beyond the terminal statuses.
TIMEOUT, ABANDONED, TRUNCATED, FAILURE = "timeout", "abandoned", "truncated", "failure"

LOST_KINDS = ("rim", "tripod", "occluded")
CURRICULA = ("distance", "first", "none")


# --- configuration ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class OnlineConfig:
    """How the live agent learns while it drives. Every value is [ours] (the paper learns offline)."""

    # Learning on/off. Off: the table never changes (actions are still chosen, counters still count).
    learn: bool = True
    # Step size online. The live agent starts from a copied, already good table; the paper's 0.5
    # would let a few unlucky episodes spoil it, so updates are gentler.
    alpha: float = 0.1
    # Exploration while practising (targets chosen by PracticeChooser) ...
    epsilon_practice: float = 0.05
    # ... and while driving a real task (a goal or a route gate): greedy by default.
    epsilon_route: float = 0.0
    # LEM online: "distance" (SPEC's re-learning missions S_k = {D}, D4 first), "first" (the 1120
    # first-learning missions {D, Z_R, Z_T, Theta}) or "none" (targets from the test distribution).
    curriculum: str = "distance"
    # LEM shift rule online (lem.shift_due), in episodes per mission: test from delta_t episodes on ...
    delta_t: int = 3
    # ... and leave a mission after at most cap_factor * delta_t episodes (the safeguard).
    cap_factor: int = 10
    # A robot that disappears within this many px of the rim has left the view (failure, terminal);
    # within this many px of the blind disc it has hit the tripod (failure, terminal); anywhere else
    # it is occluded (not terminal: the episode waits). 30 px is the outermost zone Z5: there the
    # heading marker is only a few pixels wide and the last confident sighting comes early.
    lost_margin_px: float = 30.0
    # Before an episode starts with the robot this close to the rim (px inside it) and heading out
    # (|Phi| below rim_turn_until_deg: the heading has an outward component), the agent first turns
    # it inwards with the slowest, sharpest-turning action, for at most rim_turn_max_steps control
    # steps, and starts the episode after that. The learnt policy alone loses 15.8 % of the robots
    # that start in the outer 15 px with any heading, and 40.8 % of those in the outer 10 px heading
    # out (bench.rim_turn); a new holder that took over at its rim (its predecessor died mid-route)
    # starts there. 0 switches it off.
    rim_turn_band_px: float = 30.0
    rim_turn_until_deg: float = 90.0
    rim_turn_max_steps: int = 6
    # Which way the image heading turns for a commanded w > 0 is not known to an uncalibrated agent
    # (a mirrored image turns the other way): it sums the heading changes it sees between two of its
    # decisions, signed by the w it commanded, and trusts the sum once it is past this many rad
    # (until then, the camera config's ``mirrored`` says). Used by the rim turn.
    turn_sense_evidence_rad: float = 1.0
    # An occluded robot that stays unseen for this many decisions: the episode is abandoned without
    # a terminal update (its traces are dropped), since nothing is known about what happened.
    occlusion_frames: int = 5
    # Rejection-sampling tries for one practice target (per candidate mission).
    practice_tries: int = 200
    # Episodes in the moving success rate reported by the learner.
    success_window: int = 50
    # Free practice targets (after the curriculum, or with curriculum "none"): this fraction of
    # them lies in the outermost target zone (Z5), the rest anywhere in Z2..Z5. Neighbouring views
    # overlap at the periphery, so outer targets are what finds the gates (0: the test distribution).
    outer_fraction: float = 0.0
    # ... and while some live peer has no gate yet, outer targets keep this far (rad) from the
    # azimuths of the gates already found (explore the other sides of the view).
    avoid_half_width_rad: float = math.radians(60.0)
    # Fraction of the outer targets that obey ``avoid`` (the others may go anywhere, so a robot
    # still wanders back towards the known neighbours and control keeps moving between views).
    explore_fraction: float = 0.5

    def __post_init__(self) -> None:
        def bad(key: str, why: str) -> ValueError:
            return ValueError(f"online.{key}: {why}, got {getattr(self, key)!r}")

        if not isinstance(self.learn, bool):
            raise bad("learn", "must be true or false")
        for key in ("alpha", "epsilon_practice", "epsilon_route", "lost_margin_px", "rim_turn_band_px",
                    "rim_turn_until_deg", "turn_sense_evidence_rad"):
            if isinstance(getattr(self, key), bool):
                raise bad(key, "must be a number")
        if not (isinstance(self.alpha, (int, float)) and 0 < self.alpha <= 1):
            raise bad("alpha", "must be in (0, 1]")
        for key in ("epsilon_practice", "epsilon_route"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and 0 <= value <= 1):
                raise bad(key, "must be in [0, 1]")
        if self.curriculum not in CURRICULA:
            raise bad("curriculum", f"must be one of {', '.join(CURRICULA)}")
        for key in ("delta_t", "cap_factor", "occlusion_frames", "practice_tries", "success_window",
                    "rim_turn_max_steps"):
            value = getattr(self, key)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise bad(key, "must be an integer >= 1")
        for key in ("outer_fraction", "explore_fraction"):
            value = getattr(self, key)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0 <= value <= 1):
                raise bad(key, "must be in [0, 1]")
        if isinstance(self.avoid_half_width_rad, bool) or not (
                isinstance(self.avoid_half_width_rad, (int, float)) and 0 <= self.avoid_half_width_rad <= math.pi):
            raise bad("avoid_half_width_rad", "must be in [0, pi]")
        if not (isinstance(self.lost_margin_px, (int, float)) and math.isfinite(self.lost_margin_px)
                and self.lost_margin_px >= 0):
            raise bad("lost_margin_px", "must be a finite number >= 0")
        if not (isinstance(self.rim_turn_band_px, (int, float)) and math.isfinite(self.rim_turn_band_px)
                and self.rim_turn_band_px >= 0):
            raise bad("rim_turn_band_px", "must be a finite number >= 0")
        if not (isinstance(self.rim_turn_until_deg, (int, float)) and 0 <= self.rim_turn_until_deg <= 180):
            raise bad("rim_turn_until_deg", "must be in [0, 180]")
        if not (isinstance(self.turn_sense_evidence_rad, (int, float)) and math.isfinite(self.turn_sense_evidence_rad)
                and self.turn_sense_evidence_rad > 0):
            raise bad("turn_sense_evidence_rad", "must be a finite number > 0")

    @property
    def cap(self) -> int:
        """At most this many episodes per mission."""
        return self.cap_factor * self.delta_t

    @classmethod
    def from_dict(cls, data: dict) -> "OnlineConfig":
        """From a TOML table; unknown keys are errors naming the key."""
        known = {f.name for f in fields(cls)}
        for key in data:
            if key not in known:
                raise ValueError(f"online.{key}: unknown key; known: {', '.join(sorted(known))}")
        kw = {k: (float(v) if isinstance(getattr(cls, k, None), float) and isinstance(v, int)
                  and not isinstance(v, bool) else v) for k, v in data.items()}
        return cls(**kw)


# --- measurements -----------------------------------------------------------------------------------
def wrap(a: float) -> float:
    """Wrap to [-pi, pi) (the kernel's loop form, so results agree to the bit)."""
    if not math.isfinite(a):
        raise ValueError(f"angle: not finite ({a!r})")
    if abs(a) > 16.0 * math.pi:  # far out: reduce first (the loop would take long)
        a = math.fmod(a, 2.0 * math.pi)
    while a >= math.pi:
        a -= 2.0 * math.pi
    while a < -math.pi:
        a += 2.0 * math.pi
    return a


class ImageObs(NamedTuple):
    """The paper's state variables measured in the image, and the state row they fall in."""

    d: float  # robot-target distance, px
    r: float  # robot-centre distance (image radius of the robot), px
    r_target: float  # target-centre distance, px
    theta: float  # heading minus bearing to the target, rad in [-pi, pi)
    phi: float  # heading minus the outward radial direction, rad in [-pi, pi)
    state: int  # row of the Q-table; StateConfig.lost_index when the robot is outside the ring


def observe_image(st: StateConfig, u: float, v: float, heading: float, tu: float, tv: float,
                  cx: float = 320.0, cy: float = 240.0) -> ImageObs:
    """State of a robot seen at pixel (u, v) with image heading ``heading`` (atan2(dv, du)), for the
    target pixel (tu, tv). Same formulas as ``kernel.observe``/``state_index``; they hold for a
    left-right mirrored image too, since they only use image quantities.

    A robot on or outside the ring (r <= r_blind or r >= r_rim) gets ``state = st.lost_index``. A
    target outside the target zones (r_t <= the inner edge of Z_T's first zone, 40 px with SPEC's
    edges) is refused with ValueError, as ``StateConfig.encode`` does: no such state exists."""
    if not all(math.isfinite(x) for x in (u, v, heading, tu, tv)):
        raise ValueError(f"observe_image: non-finite input {(u, v, heading, tu, tv)!r}")
    hd = wrap(heading)
    du, dv = u - cx, v - cy
    r = math.hypot(du, dv)
    d = math.hypot(tu - u, tv - v)
    r_t = math.hypot(tu - cx, tv - cy)
    theta = wrap(hd - math.atan2(tv - v, tu - u))
    phi = wrap(hd - math.atan2(dv, du))
    if st.zone(r_t) < st.first_target_zone:
        raise ValueError(f"target ({tu:.1f}, {tv:.1f}) at radius {r_t:.1f} px lies inside zone "
                         f"Z{st.zone(r_t) + 1}, where no target may be (targets start in "
                         f"Z{st.first_target_zone + 1}, r > {st.zone_edges_px[st.first_target_zone]:g} px)")
    if r <= st.r_blind_px or r >= st.r_rim_px:
        s = st.lost_index
    else:
        s = st.encode(d, r, r_t, theta, phi)
    return ImageObs(d, r, r_t, theta, phi, s)


def classify_lost(st: StateConfig, r_last: float, margin_px: float) -> str:
    """Where a robot that is no longer seen went, from its last seen image radius: "rim" (left the
    view), "tripod" (hit the tripod) or "occluded" (anywhere else: not terminal)."""
    if r_last >= st.r_rim_px - margin_px:
        return "rim"
    if r_last <= st.r_blind_px + margin_px:
        return "tripod"
    return "occluded"


def step_outcome(cfg: LearningConfig, a: int, obs_next: ImageObs | None,
                 lost_near: str | None = None) -> tuple[str, float]:
    """(status, reward) of having driven action ``a`` for one control step, as ``kernel.env_step``.

    obs_next: the observation after the step, or None when the robot was not seen; then
    ``lost_near`` ("rim", "tripod", "occluded", see ``classify_lost``) says where it was lost.
    Statuses: "success" (+10, terminal), "left_view" / "hit_tripod" (-60, terminal), "running"
    (shaping reward 0.25 (rho_v + rho_th)), "occluded" (reward 0.0, not terminal: no transition)."""
    rew, st = cfg.reward, cfg.state
    if obs_next is None:
        if lost_near == "rim":
            return LEFT_VIEW, float(rew.failure)
        if lost_near == "tripod":
            return HIT_TRIPOD, float(rew.failure)
        if lost_near == "occluded":
            return OCCLUDED, 0.0
        raise ValueError(f"lost_near: one of {', '.join(LOST_KINDS)} when the robot is not seen, got {lost_near!r}")
    if obs_next.r <= st.r_blind_px:
        return HIT_TRIPOD, float(rew.failure)
    if obs_next.r >= st.r_rim_px:
        return LEFT_VIEW, float(rew.failure)
    if obs_next.d <= st.d_edges_px[0]:
        return SUCCESS, float(rew.success)
    dc = st.d_class(obs_next.d)
    level = cfg.actions.speed_level(a)
    rho_v = 1.0 - abs(level - rew.wanted_level[dc - 1]) / rew.level_span
    rho_th = 1.0 - 2.0 * abs(obs_next.theta) / math.pi
    return RUNNING, rew.shaping_scale * (rho_v + rho_th)


def rim_turn_action(cfg: LearningConfig, online: OnlineConfig, r: float, phi: float, turn_sign: int = 1,
                    r_target: float = 0.0) -> int | None:
    """The action that turns a robot at the rim of the view back inwards before an episode starts,
    or None when none is needed (``OnlineConfig.rim_turn_band_px``): the robot lies within the band
    inside the rim (image radius ``r``, px) and heads out (``phi``: heading minus the outward radial
    direction, rad; |phi| < ``rim_turn_until_deg``), and the target (image radius ``r_target``) is
    not in the band itself (a gate can be: then heading out may be the way). The action is the slowest speed with the
    sharpest turn towards inwards, so the robot moves least while its heading comes round: turning
    the image heading by the sign of phi makes |phi| grow towards 180 deg, and a commanded w turns
    the image heading by ``turn_sign`` * w (-1: a mirrored image; ``TurnSense.sign``)."""
    band = online.rim_turn_band_px
    inner_edge = cfg.state.r_rim_px - band
    if band <= 0 or r < inner_edge or r_target >= inner_edge or abs(phi) >= math.radians(online.rim_turn_until_deg):
        return None
    acts = cfg.actions
    iv = min(range(len(acts.v_mps)), key=lambda i: acts.v_mps[i])
    ws = acts.w_deg_s
    positive = (phi >= 0) == (turn_sign >= 0)
    iw = max(range(len(ws)), key=lambda i: ws[i]) if positive else min(range(len(ws)), key=lambda i: ws[i])
    return len(ws) * iv + iw


class TurnSense:
    """Which way the robot's image heading turns when it is commanded w > 0: ``sign`` +1, or -1 (a
    mirrored image). It starts at ``prior`` and follows the evidence: the image heading changes
    between two decisions, each signed by the w commanded in between, summed; once the sum is past
    ``evidence_rad`` either way, its sign. Moving straight also changes the image heading a little
    (a straight floor line is curved in the image), which averages out against the sign of w.

    Not evidence: a step with no jog; a step right after the jog reversed (the bridge ramps w, so
    for most of that step the robot still turns the old way); and a heading change larger than a
    commanded turn can make (``plausible_factor`` * |w| * dt + ``slack_rad``): a glitch of the
    detector, or a robot that was bumped or carried."""

    plausible_factor = 1.5
    slack_rad = 0.1

    def __init__(self, prior: int = 1, evidence_rad: float = 1.0) -> None:
        if prior not in (1, -1):
            raise ValueError(f"TurnSense: prior must be +1 or -1, got {prior!r}")
        if not (math.isfinite(evidence_rad) and evidence_rad > 0):
            raise ValueError(f"TurnSense: evidence_rad must be a finite number > 0, got {evidence_rad!r}")
        self.prior = prior
        self.evidence_rad = evidence_rad
        self.evidence = 0.0
        self.observations = 0
        self.discarded = 0

    def observe(self, heading_before: float, heading_after: float, w: float, dt: float,
                w_before: float = 0.0) -> bool:
        """One step: the image heading before and after ``dt`` seconds commanded with jog ``w``
        (``w_before``: the jog of the step before). True when it counted as evidence."""
        if not all(math.isfinite(x) for x in (heading_before, heading_after, w, dt, w_before)) or w == 0.0 \
                or dt <= 0.0 or w * w_before < 0.0:
            return False
        change = wrap(heading_after - heading_before)
        if abs(change) > self.plausible_factor * abs(w) * dt + self.slack_rad:
            self.discarded += 1
            return False
        self.evidence += change * (1.0 if w > 0 else -1.0)
        self.observations += 1
        return True

    @property
    def sign(self) -> int:
        if self.evidence > self.evidence_rad:
            return 1
        if self.evidence < -self.evidence_rad:
            return -1
        return self.prior


# --- the learner --------------------------------------------------------------------------------------
class EpisodeResult(NamedTuple):
    outcome: str  # success, left_view, hit_tripod, failure, timeout, truncated, abandoned
    steps: int  # actions executed
    ret: float  # sum of rewards


class OnlineLearner:
    """SARSA(lambda) with the kernel's traces, one decision at a time.

    Call order per episode::

        a = learner.begin(s)                       # new episode: traces reset, first action
        a = learner.step(r, s_next, explore)       # per non-terminal transition (s, a) -> (r, s_next)
        learner.end(r, terminal=True)              # success/failure: delta = r - Q(s, a)
        learner.end(0.0, terminal=False, outcome=) # timeout/abandoned: no terminal update, traces dropped

    ``q`` is the live table: a private float64 copy of the table given (the caller's array is never
    written). With ``online.learn`` False it never changes. The step size is ``online.alpha``;
    gamma, lambda, the trace variant, the cutoff and mirror sharing come from ``cfg.sarsa``.
    ``rng`` is the splitmix64 stream (the kernel's) from which action choices are drawn."""

    def __init__(self, q: np.ndarray, cfg: LearningConfig, online: OnlineConfig | None = None, seed: int = 0):
        self.cfg = cfg
        self.online = online or OnlineConfig()
        shape = (cfg.state.n_states, cfg.actions.n)
        q = np.asarray(q)
        if q.shape != shape:
            raise ValueError(f"q: shape {q.shape} does not match the layout {shape} of {cfg.layout_id!r}")
        self._q = np.array(q, dtype=np.float64, order="C", copy=True)
        if not np.all(np.isfinite(self._q)):
            raise ValueError("q: contains non-finite values")
        self._L = K.learn_params(cfg)._replace(alpha=float(self.online.alpha))
        self._gl = self._L.gamma * self._L.lam
        n_buf = cfg.reward.max_steps + 2
        self._tr_s = np.zeros(n_buf, np.int64)
        self._tr_a = np.zeros(n_buf, np.int64)
        self._tr_e = np.zeros(n_buf)
        self._n = 0
        self.rng = K.new_rng(seed)
        self._s = -1
        self._a = -1
        self._lo = cfg.state.per_d  # first non-terminal row
        # counters
        self.episodes = 0  # episodes ended (any outcome)
        self.steps = 0  # transitions learned from (or seen, when learning is off), all episodes
        self.successes = 0
        self.abandoned = 0
        self.updates = 0  # TD updates applied to the table
        self.return_sum = 0.0  # sum of the returns of every ended episode
        self.last_td = 0.0
        self.episode_steps = 0
        self.episode_return = 0.0
        self._window: deque[bool] = deque(maxlen=self.online.success_window)

    # --- table -----------------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """The live table (do not write to it; copy it to publish or persist)."""
        return self._q

    def replace_table(self, q: np.ndarray) -> None:
        """Swap in another table (an adopted policy), between episodes only."""
        if self.in_episode:
            raise RuntimeError("replace_table: an episode is in progress; end() it first")
        if np.asarray(q).shape != self._q.shape:
            raise ValueError(f"q: shape {np.asarray(q).shape} does not match {self._q.shape}")
        self._q = np.array(q, dtype=np.float64, order="C", copy=True)

    @property
    def in_episode(self) -> bool:
        return self._s >= 0

    @property
    def success_rate(self) -> float:
        """Successes among the last ``success_window`` finished (not abandoned) episodes; 0 if none."""
        return sum(self._window) / len(self._window) if self._window else 0.0

    def epsilon(self, explore: bool) -> float:
        return float(self.online.epsilon_practice if explore else self.online.epsilon_route)

    def stats(self) -> dict:
        return {"episodes": self.episodes, "steps": self.steps, "successes": self.successes,
                "abandoned": self.abandoned, "updates": self.updates,
                "success_rate": self.success_rate, "window": len(self._window),
                "last_td": self.last_td, "return_sum": self.return_sum,
                "episode_steps": self.episode_steps, "in_episode": self.in_episode}

    # --- one decision at a time ------------------------------------------------------------------
    def _check_state(self, s: int, what: str) -> int:
        s = int(s)
        if not self._lo <= s < self._q.shape[0]:
            raise ValueError(f"{what}: state {s} is not a non-terminal row [{self._lo}, {self._q.shape[0]}) "
                             "(a goal or lost observation ends the episode: call end())")
        return s

    def begin(self, s: int, explore: bool = True) -> int:
        """Start an episode in state s: traces reset; returns the first action."""
        if self.in_episode:
            raise RuntimeError("begin: an episode is in progress; end() it first")
        s = self._check_state(s, "begin")
        self._n = 0
        self.episode_steps = 0
        self.episode_return = 0.0
        a = int(K.eps_greedy(self._q, s, self.epsilon(explore), self.rng))
        self._s, self._a = s, a
        return a

    def _update(self, delta: float) -> None:
        self.last_td = delta
        if not self.online.learn:
            return
        if self._n + 1 >= self._tr_s.shape[0]:  # cutoff 0 on a long episode: grow the trace list
            grow = self._tr_s.shape[0]
            self._tr_s = np.concatenate([self._tr_s, np.zeros(grow, np.int64)])
            self._tr_a = np.concatenate([self._tr_a, np.zeros(grow, np.int64)])
            self._tr_e = np.concatenate([self._tr_e, np.zeros(grow)])
        self._n = int(K.trace_update(self._q, self._s, self._a, delta, self._L, self._gl,
                                     self._tr_s, self._tr_a, self._tr_e, self._n))
        self.updates += 1

    def step(self, r: float, s_next: int, explore: bool = True) -> int:
        """A non-terminal transition: reward r, next state s_next. Chooses a' eps-greedily, updates
        Q with delta = r + gamma Q(s', a') - Q(s, a) on the live traces, returns a'."""
        if not self.in_episode:
            raise RuntimeError("step: no episode in progress; begin() first")
        s2 = self._check_state(s_next, "step")
        r = float(r)
        a2 = int(K.eps_greedy(self._q, s2, self.epsilon(explore), self.rng))
        q = self._q
        delta = r + self._L.gamma * q[s2, a2] - q[self._s, self._a]  # kernel.sarsa_episode's expression
        self._update(float(delta))
        self.steps += 1
        self.episode_steps += 1
        self.episode_return += r
        self._s, self._a = s2, a2
        return a2

    def end(self, r: float = 0.0, terminal: bool = True, outcome: str | None = None) -> EpisodeResult:
        """End the episode. terminal: the last action led to a terminal state with reward r
        (delta = r - Q(s, a)). Not terminal (timeout, abandoned, hand-off mid-episode): no update,
        r only counts in the return. Traces are dropped either way.

        outcome names the result for the counters; by default "success" for a terminal r equal to
        the success reward, "failure" for another terminal r, "truncated" otherwise. "abandoned"
        episodes do not enter the moving success rate."""
        if not self.in_episode:
            raise RuntimeError("end: no episode in progress")
        r = float(r)
        if terminal:
            delta = r - self._q[self._s, self._a]
            self._update(float(delta))
            self.steps += 1
            self.episode_steps += 1
        if outcome is None:
            outcome = (SUCCESS if r == self.cfg.reward.success else FAILURE) if terminal else TRUNCATED
        self.episode_return += r
        self._n = 0
        self._s = self._a = -1
        self.episodes += 1
        self.return_sum += self.episode_return
        if outcome == ABANDONED:
            self.abandoned += 1
        else:
            self._window.append(outcome == SUCCESS)
        if outcome == SUCCESS:
            self.successes += 1
        return EpisodeResult(outcome, self.episode_steps, self.episode_return)


# --- one episode, frame by frame ----------------------------------------------------------------------
class Decision(NamedTuple):
    action: int | None  # the action to command now; None: command nothing (hold / stop the robot)
    status: str  # the step's status (running, success, left_view, hit_tripod, occluded, timeout,
    #              abandoned, started, reached, waiting)
    reward: float | None  # reward of the transition just observed (None on the first frame)
    done: bool  # the episode is over; ``result`` holds its outcome
    result: EpisodeResult | None = None


class OnlineEpisode:
    """One episode towards the image target (tu, tv), fed one observation per decision.

    ``feed(pose)`` with pose = (u, v, heading) of the robot's detection, or None when it is not seen.
    The first seen pose starts the episode (``learner.begin``); each next one is a transition
    (``step_outcome`` then ``learner.step`` or ``learner.end``). It reproduces the kernel's order:
    after ``cfg.reward.max_steps`` actions a still-running episode makes its bootstrapped update and
    ends as a timeout (not terminal). Not seen: classified from the last seen radius
    (``classify_lost``) unless ``lost_near`` is given; "occluded" frames return action None (the
    caller holds the robot) and after ``online.occlusion_frames`` of them in a row the episode is
    abandoned. ``abort()`` ends it without a terminal update (hand-off, lease lost, new goal)."""

    def __init__(self, learner: OnlineLearner, target: tuple[float, float], explore: bool = True,
                 cx: float = 320.0, cy: float = 240.0):
        self.learner = learner
        self.cfg = learner.cfg
        self.online = learner.online
        self.target = (float(target[0]), float(target[1]))
        self.explore = bool(explore)
        self.cx, self.cy = float(cx), float(cy)
        st = self.cfg.state
        r_t = math.hypot(self.target[0] - self.cx, self.target[1] - self.cy)
        if st.zone(r_t) < st.first_target_zone:
            raise ValueError(f"target: radius {r_t:.1f} px is inside Z{st.zone(r_t) + 1}; targets lie in "
                             f"Z{st.first_target_zone + 1}..Z{st.n_zones}")
        self.action: int | None = None
        self.actions = 0  # actions commanded
        self.unseen = 0  # consecutive occluded decisions
        self.last_obs: ImageObs | None = None
        self.done = False
        self.result: EpisodeResult | None = None

    @property
    def started(self) -> bool:
        return self.action is not None or self.actions > 0

    def _finish(self, r: float, terminal: bool, outcome: str) -> Decision:
        """terminal: the transition's reward r is the terminal one; else (timeout) r was already
        learned from by ``step`` and only reported."""
        self.done = True
        self.action = None
        self.result = self.learner.end(r if terminal else 0.0, terminal=terminal, outcome=outcome)
        return Decision(None, outcome, r, True, self.result)

    def abort(self, outcome: str = ABANDONED) -> EpisodeResult | None:
        if self.done:
            return self.result
        self.done = True
        self.action = None
        if self.learner.in_episode and self.started:
            self.result = self.learner.end(0.0, terminal=False, outcome=outcome)
        return self.result

    def feed(self, pose: tuple[float, float, float] | None, lost_near: str | None = None) -> Decision:
        if self.done:
            raise RuntimeError("feed: the episode is over")
        st = self.cfg.state
        obs = None
        if pose is not None:
            obs = observe_image(st, pose[0], pose[1], pose[2], self.target[0], self.target[1], self.cx, self.cy)
        if not self.started:
            if obs is None:
                return Decision(None, "waiting", None, False)
            if obs.state == st.lost_index:  # on the rim or in the blind disc: no state yet
                return Decision(None, "waiting", None, False)
            if obs.d <= st.d_edges_px[0]:  # already at the target: nothing to learn from
                self.done = True
                return Decision(None, "reached", None, True)
            self.last_obs = obs
            self.action = self.learner.begin(obs.state, self.explore)
            self.actions = 1
            return Decision(self.action, "started", None, False)
        if obs is None and lost_near is None:
            lost_near = classify_lost(st, self.last_obs.r, self.online.lost_margin_px)
        status, r = step_outcome(self.cfg, self.action, obs, lost_near)
        if status == OCCLUDED:
            self.unseen += 1
            if self.unseen >= self.online.occlusion_frames:
                self.done = True
                self.result = self.learner.end(0.0, terminal=False, outcome=ABANDONED)
                return Decision(None, ABANDONED, None, True, self.result)
            return Decision(None, OCCLUDED, None, False)
        self.unseen = 0
        if status != RUNNING:
            return self._finish(r, True, status)
        self.last_obs = obs
        a2 = self.learner.step(r, obs.state, self.explore)
        if self.actions >= self.cfg.reward.max_steps:
            return self._finish(r, False, TIMEOUT)
        self.action = a2
        self.actions += 1
        return Decision(a2, RUNNING, r, False)


# --- LEM online: by target choice -----------------------------------------------------------------------
class PracticeChooser:
    """Chooses practice targets so that the robot's current state lies in the current LEM mission.

    Missions (``online.curriculum``): "distance" (lem.distance_missions: D4, D8, ..., D240 in turn),
    "first" (lem.first_missions in curriculum order; the current one for a robot is the first
    unfinished mission whose Z_R is the robot's zone), "none" (no curriculum). Unreachable missions
    are skipped. A mission ends by lem.shift_due on its value history V_k (sum over its rows of
    max_a Q), tested from ``online.delta_t`` episodes on with ``online.alpha``, or after
    ``online.cap`` episodes. When all are done, targets come from the test distribution (uniform
    over the image area of Z2..Z5 with d > 4 px); ``choose`` then returns mission index -1."""

    def __init__(self, cfg: LearningConfig, online: OnlineConfig | None = None, seed: int = 0,
                 cx: float = 320.0, cy: float = 240.0):
        self.cfg = cfg
        self.online = online or OnlineConfig()
        self.cx, self.cy = float(cx), float(cy)
        self._rng = np.random.default_rng(seed)
        st = cfg.state
        if self.online.curriculum == "distance":
            all_missions = distance_missions(st)
        elif self.online.curriculum == "first":
            all_missions = first_missions(st, cfg.lem.zone_order, cfg.lem.positive_theta_first)
        else:
            all_missions = []
        self.missions: list[Mission] = [m for m in all_missions if m.reachable]
        self.skipped = len(all_missions) - len(self.missions)
        n = len(self.missions)
        self.episodes_in = [0] * n
        self.history: list[list[float]] = [[] for _ in range(n)]
        self.finished: list[str | None] = [None] * n  # None, "shift" or "cap"
        self.free_episodes = 0
        self.last_mission = -1
        self._r_t_lo = st.zone_edges_px[st.first_target_zone]
        self._r_t_hi = st.r_rim_px

    # --- bookkeeping -------------------------------------------------------------------------------
    @property
    def missions_done(self) -> int:
        return sum(1 for f in self.finished if f is not None)

    @property
    def done(self) -> bool:
        return self.missions_done == len(self.missions)

    def mission_value(self, k: int, q: np.ndarray) -> float:
        m = self.missions[k]
        return float(np.asarray(q)[m.lo:m.hi].max(axis=1).sum())

    def mission_name(self, k: int) -> str:
        if k < 0:
            return "free"
        m = self.missions[k]
        st = self.cfg.state
        name = f"D{st.d_edges_px[m.d - 1]:g}"
        if m.zr >= 0:
            name += (f" Z_R=Z{m.zr + 1} Z_T=Z{m.zt + st.first_target_zone + 1}"
                     f" Theta={sector_centre_deg(m.theta, st.theta_sectors):+g}")
        return name

    def candidates(self, zone: int) -> list[int]:
        """Unfinished missions, in curriculum order, a robot in ``zone`` can practise (all "distance"
        missions fit every zone, so only the first unfinished one is the current one)."""
        if self.online.curriculum == "distance":
            for k, f in enumerate(self.finished):
                if f is None:
                    return [k]
            return []
        return [k for k, m in enumerate(self.missions) if self.finished[k] is None and m.zr == zone]

    def current(self, zone: int) -> int:
        """The current mission for a robot in ``zone`` (-1: none left for it)."""
        c = self.candidates(zone)
        return c[0] if c else -1

    # --- target choice -----------------------------------------------------------------------------
    def _distance_range(self, m: Mission, r: float) -> tuple[float, float] | None:
        st = self.cfg.state
        d_lo = st.d_edges_px[m.d - 1]
        d_hi = st.d_edges_px[m.d] if m.d < len(st.d_edges_px) else 2.0 * st.r_rim_px
        if m.zt >= 0:
            a2, b2 = st.zone_edges_px[m.zt + st.first_target_zone], st.zone_edges_px[m.zt + st.first_target_zone + 1]
        else:
            a2, b2 = self._r_t_lo, self._r_t_hi
        d_hi = min(d_hi, r + b2)  # farther than that no target of the ring can be
        if max(0.0, a2 - r, r - b2) >= d_hi or d_hi <= d_lo:
            return None  # triangle inequality: no target of this mission from radius r
        return d_lo, d_hi

    def _sample(self, m: Mission | None, u: float, v: float, heading: float, avoid: tuple[float, ...] = ()):
        st = self.cfg.state
        rng = self._rng
        r = math.hypot(u - self.cx, v - self.cy)
        if m is None:
            lo = self._r_t_lo
            outer = self.online.outer_fraction > 0 and rng.random() < self.online.outer_fraction
            if not (outer and rng.random() < self.online.explore_fraction):
                avoid = ()
            if outer:
                lo = st.zone_edges_px[-2]
            lo2, hi2 = lo ** 2, self._r_t_hi ** 2
            for _ in range(self.online.practice_tries):
                rt = math.sqrt(lo2 + rng.random() * (hi2 - lo2))
                at = 2.0 * math.pi * rng.random()
                if outer and any(abs(wrap(at - az)) < self.online.avoid_half_width_rad for az in avoid):
                    continue  # a side whose neighbour is known already: explore elsewhere
                tu, tv = self.cx + rt * math.cos(at), self.cy + rt * math.sin(at)
                if not max(self._r_t_lo, lo) <= rt < self._r_t_hi or rt <= self._r_t_lo:
                    continue
                obs = observe_image(st, u, v, heading, tu, tv, self.cx, self.cy)
                if obs.d > st.d_edges_px[0]:
                    return tu, tv
            return None
        rng_d = self._distance_range(m, r)
        if rng_d is None:
            return None
        d_lo, d_hi = rng_d
        width = 2.0 * math.pi / st.theta_sectors
        for _ in range(self.online.practice_tries):
            d = math.sqrt(d_lo * d_lo + rng.random() * (d_hi * d_hi - d_lo * d_lo))
            if m.theta >= 0:  # theta = heading - bearing inside the mission's sector
                bearing = heading - (m.theta + rng.random() - 0.5) * width
            else:
                bearing = 2.0 * math.pi * rng.random() - math.pi
            tu, tv = u + d * math.cos(bearing), v + d * math.sin(bearing)
            rt = math.hypot(tu - self.cx, tv - self.cy)
            if not self._r_t_lo < rt < self._r_t_hi:
                continue
            obs = observe_image(st, u, v, heading, tu, tv, self.cx, self.cy)
            if obs.d > st.d_edges_px[0] and m.lo <= obs.state < m.hi:
                return tu, tv
        return None

    def choose(self, u: float, v: float, heading: float, q: np.ndarray,
               avoid: tuple[float, ...] = ()) -> tuple[float, float, int] | None:
        """A practice target for the robot seen at (u, v, heading): (tu, tv, mission index), the
        index -1 for a free target (from the test distribution). None when the robot is outside
        the ring or no target fits within the tries. ``avoid``: image azimuths (rad) of the gates
        already known; outer free targets keep ``avoid_half_width_rad`` away from them, so practice
        explores the sides of the view whose neighbours are not yet known.

        "first": when every unfinished mission of the robot's zone is infeasible from where the
        robot stands, later ones of the same zone are tried in order; when the robot's zone has
        no unfinished mission left but others do, a free target is returned (driving there moves
        the robot, and practice goes on)."""
        st = self.cfg.state
        r = math.hypot(u - self.cx, v - self.cy)
        if not st.r_blind_px < r < st.r_rim_px:
            return None
        if not self.done:
            cands = self.candidates(st.zone(r))
            for k in cands:
                target = self._sample(self.missions[k], u, v, heading)
                if target is not None:
                    if not self.history[k]:
                        self.history[k].append(self.mission_value(k, q))  # V_k(0)
                    self.last_mission = k
                    return target[0], target[1], k
            if cands:
                return None
        target = self._sample(None, u, v, heading, avoid)
        if target is None:
            return None
        self.last_mission = -1
        return target[0], target[1], -1

    def episode_done(self, mission_index: int, q: np.ndarray) -> str | None:
        """Count one finished practice episode of a mission (not abandoned ones) and apply the shift
        rule. Returns "shift" or "cap" when the mission ends now, else None."""
        if mission_index < 0:
            self.free_episodes += 1
            return None
        k = int(mission_index)
        if self.finished[k] is not None:
            return None
        if not self.history[k]:
            self.history[k].append(self.mission_value(k, q))
        self.episodes_in[k] += 1
        t = self.episodes_in[k]
        values = self.history[k]
        values.append(self.mission_value(k, q))
        sarsa = self.cfg.sarsa
        if t >= self.online.delta_t and shift_due(values[t], values[t - self.online.delta_t],
                                                  self.online.alpha, sarsa.gamma):
            self.finished[k] = "shift"
        elif t >= self.online.cap:
            self.finished[k] = "cap"
        return self.finished[k]

    def state(self) -> dict:
        k = self.last_mission
        return {"curriculum": self.online.curriculum, "mission": k, "name": self.mission_name(k),
                "episodes_in_mission": self.episodes_in[k] if k >= 0 else self.free_episodes,
                "missions_done": self.missions_done, "missions_total": len(self.missions),
                "skipped": self.skipped, "free_episodes": self.free_episodes, "done": self.done}

