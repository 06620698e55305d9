"""One episode of the live agent, decision by decision, and the rim turn that may come before it.

- ``Episode``: the one implementation of the live episode step. Its first observation starts it
  (``learner.begin``), each next one is a transition (``step_outcome``, then ``learner.step`` or
  ``learner.end``), in the offline kernel's order: after ``reward.max_steps`` actions a still
  running episode makes its bootstrapped update and ends as a timeout (not terminal). The Vision
  Agent's controller (``agent.controller``) drives it; tests/test_online.py drives it through the
  kernel's ``env_step`` and gets ``kernel.sarsa_episode``'s Q-table bit for bit.
- ``RimTurn``: the sequencing of the turn a robot at the rim heading out gets before its episode
  (``rim_turn_action`` chooses the action; ``TurnSense`` learns which way the image turns). Used by
  the controller and by ``bench.rim_turn``, which measures it.

Occlusion rule: a decision on which the robot is not seen, last seen away from the rim and the
tripod (``classify_lost``: "occluded"), learns nothing and holds the robot; the episode is
abandoned (no terminal update, traces dropped) on the ``online.occlusion_frames``-th such decision
in a row (the 5th with the default 5). Seen again before that, it goes on from its last action.
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

from .config import LearningConfig
from .image_state import (ABANDONED, OCCLUDED, RUNNING, TIMEOUT, ImageObs, classify_lost, observe_image,
                          step_outcome, wrap)
from .learner import EpisodeResult, OnlineLearner
from .online import OnlineConfig
from .tasks import EXPLORING_KINDS

__all__ = ["Episode", "Step", "RimTurn", "rim_turn_action", "TurnSense", "WAITING", "STARTED", "REACHED"]

# Statuses of a step before the episode has begun.
WAITING, STARTED, REACHED = "waiting", "started", "reached"


class Step(NamedTuple):
    """What one observation did to an episode."""

    action: int | None  # the action to command now; None: command nothing (hold / stop the robot)
    status: str  # running, success, left_view, hit_tripod, occluded, timeout, abandoned; before the
    #              start: waiting (no state for the robot yet), started, reached (already at the target)
    reward: float | None  # reward of the transition just observed (None before the first action)
    done: bool  # the episode is over; ``result`` holds its outcome (None when reached before starting)
    result: EpisodeResult | None = None


class Episode:
    """One episode towards the image target (tu, tv) of kind ``kind`` (practice | gate | goal |
    detour, ``agent.tasks``), ``key`` what the target belongs to. ``explore``: draw actions with
    ``online.epsilon_practice`` (else ``epsilon_route``); by default practice and detours explore.

    ``feed(obs)`` with the robot's observation for this target (``observe``), or None when it is not
    seen; ``lost_near`` then says where it was last seen ("rim", "tripod", "occluded"; by default
    classified from the last observation fed). ``abort()`` ends it without a terminal update (the
    lease lost, the camera silent, a goal arrived, the route changed, a new policy). See the module
    docstring for the occlusion rule."""

    def __init__(self, learner: OnlineLearner, kind: str, target: tuple[float, float], key: Any = None,
                 explore: bool | None = None, cx: float = 320.0, cy: float = 240.0):
        self.learner = learner
        self.cfg: LearningConfig = learner.cfg
        self.online: OnlineConfig = learner.online
        self.kind = kind
        self.key = key
        self.target = (float(target[0]), float(target[1]))
        self.explore = kind in EXPLORING_KINDS if explore is None else bool(explore)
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
        return self.actions > 0

    def observe(self, u: float, v: float, heading: float) -> ImageObs:
        """The robot seen at (u, v) with image heading ``heading``, observed for this target."""
        return observe_image(self.cfg.state, u, v, heading, self.target[0], self.target[1], self.cx, self.cy)

    def readiness(self, obs: ImageObs | None) -> str | None:
        """Before the start: REACHED (the robot is already at the target: nothing to learn from),
        WAITING (not seen, or on the rim or in the blind disc: no state yet), or None (it can start)."""
        if obs is None:
            return WAITING
        st = self.cfg.state
        if obs.d <= st.d_edges_px[0]:
            return REACHED
        if obs.state == st.lost_index:
            return WAITING
        return None

    def _finish(self, r: float, terminal: bool, outcome: str) -> Step:
        """terminal: the transition's reward r is the terminal one; else (timeout) r was already
        learned from by ``step`` and only reported."""
        self.done = True
        self.action = None
        self.result = self.learner.end(r if terminal else 0.0, terminal=terminal, outcome=outcome)
        return Step(None, outcome, r, True, self.result)

    def abort(self, outcome: str = ABANDONED) -> EpisodeResult | None:
        if self.done:
            return self.result
        self.done = True
        self.action = None
        if self.learner.in_episode and self.started:
            self.result = self.learner.end(0.0, terminal=False, outcome=outcome)
        return self.result

    def feed(self, obs: ImageObs | None, lost_near: str | None = None) -> Step:
        if self.done:
            raise RuntimeError("feed: the episode is over")
        if not self.started:
            ready = self.readiness(obs)
            if ready == REACHED:
                self.done = True
                return Step(None, REACHED, None, True)
            if ready == WAITING:
                return Step(None, WAITING, None, False)
            self.last_obs = obs
            self.action = self.learner.begin(obs.state, self.explore)
            self.actions = 1
            return Step(self.action, STARTED, None, False)
        if obs is None and lost_near is None:
            lost_near = classify_lost(self.cfg.state, self.last_obs.r, self.online.lost_margin_px)
        status, r = step_outcome(self.cfg, self.action, obs, lost_near)
        if status == OCCLUDED:
            self.unseen += 1
            if self.unseen >= self.online.occlusion_frames:
                self.done = True
                self.action = None
                self.result = self.learner.end(0.0, terminal=False, outcome=ABANDONED)
                return Step(None, ABANDONED, None, True, self.result)
            return Step(None, OCCLUDED, None, False)
        self.unseen = 0
        if status != RUNNING:
            return self._finish(r, True, status)
        self.last_obs = obs
        a2 = self.learner.step(r, obs.state, self.explore)
        if self.actions >= self.cfg.reward.max_steps:
            return self._finish(r, False, TIMEOUT)
        self.action = a2
        self.actions += 1
        return Step(a2, RUNNING, r, False)


# --- the rim turn ---------------------------------------------------------------------------------------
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


class RimTurn:
    """The rim turn's sequencing before one episode: while ``rim_turn_action`` asks for a turn, at
    most ``online.rim_turn_max_steps`` steps, always in the direction of its first step (turning one
    way always brings |phi| past the threshold, also when the turn sense is still wrong: it learns
    from the turn). ``reset()`` when the turn is over or broken off; ``turns`` counts turns begun."""

    def __init__(self, cfg: LearningConfig, online: OnlineConfig) -> None:
        self.cfg = cfg
        self.online = online
        self.steps = 0  # steps of the turn under way (0: none)
        self.action: int | None = None  # its action
        self.turns = 0

    def next(self, r: float, phi: float, turn_sign: int, r_target: float) -> int | None:
        """The action of this step of the turn, or None: no turn (any more) before this episode."""
        if self.steps >= self.online.rim_turn_max_steps:
            return None
        a = rim_turn_action(self.cfg, self.online, r, phi, turn_sign, r_target)
        if a is None:
            return None
        if self.steps == 0:
            self.action = a
            self.turns += 1
        self.steps += 1
        return self.action

    def reset(self) -> None:
        self.steps = 0
        self.action = None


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
