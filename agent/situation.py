"""What the Vision Agent's controller (``agent.controller``) is told and what it answers: plain,
immutable data (except ``Decision``, which the controller fills in one call).

A ``Situation`` is what the agent knows at one camera frame; a ``Decision`` is what to do then. The
lease's view comes from ``agent.peers.LeaseTracker``, the table from ``agent.policy_keeper``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Mapping

import numpy as np

from protocol.messages import Detection, Goal

from .handover import OverlapGraph

__all__ = ["Phase", "HOLDING_PHASES", "REQUEST_PHASES", "Lease", "PolicyRef", "Situation", "LeaseOp", "GoalUpdate", "Event", "EpisodeNote", "EpisodeStart",
           "Decision"]


class Phase(str, Enum):
    """The controller's phases (``agent.controller`` draws their transitions)."""

    WATCHING = "watching"  # not holding: watch, claim when preferred
    CLAIMING = "claiming"  # a claim is out
    READY = "ready"  # holding, between episodes
    RIM_TURN = "rim_turn"  # holding: turning the robot inwards before its episode
    EPISODE = "episode"  # holding: an episode runs
    GATE_WAIT = "gate_wait"  # holding the robot still at the gate until the next agent sees it
    HANDING_OVER = "handing_over"  # a hand-off is out
    RELEASING = "releasing"  # a release is out


HOLDING_PHASES = (Phase.READY, Phase.RIM_TURN, Phase.EPISODE, Phase.GATE_WAIT)
REQUEST_PHASES = (Phase.CLAIMING, Phase.HANDING_OVER, Phase.RELEASING)


# --- what the controller is told ----------------------------------------------------------------------
@dataclass(frozen=True)
class Lease:
    """This agent's view of the robot's lease (``agent.peers.LeaseTracker.view``)."""

    holding: bool = False  # granted to this agent, its current epoch, confirmed recently, no e-stop
    epoch: int = 0  # the epoch of this agent's latest grant (0: never granted)
    free: bool = True  # no holder and no e-stop latched (or no state heard yet): a claim may succeed
    came_from: str | None = None  # the agent that handed the robot to this one


@dataclass(frozen=True)
class PolicyRef:
    """The table to drive and learn with. A new ``generation`` (a restored, adopted or pushed
    policy, ``agent.policy_keeper``) makes the controller start a new learner on ``q``."""

    generation: int
    q: np.ndarray


@dataclass(frozen=True)
class Situation:
    """What the agent knows at one camera frame."""

    now: float  # the agent's clock (simulated seconds)
    detection: Detection | None  # this frame's detection of the robot (seen or not); None: no frame came
    lease: Lease = Lease()
    goal: Goal | None = None  # the robot's pending goal
    peers: Mapping[str, Detection] = field(default_factory=dict)  # each live teammate's latest detection
    teammates: frozenset[str] = frozenset()  # live agents that drive this robot
    graph: OverlapGraph = field(default_factory=OverlapGraph)  # gates and routes
    policy: PolicyRef | None = None
    # this agent's goals a newer goal replaced since the last frame: (goal id, replaced by goal id)
    replaced: tuple[tuple[str, str], ...] = ()


# --- what it answers ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class LeaseOp:
    op: str  # claim | release | handoff
    successor: str | None = None
    reason: str = ""


@dataclass(frozen=True)
class GoalUpdate:
    goal_id: str
    state: str  # routing | handover | reached | failed
    next_agent: str | None
    detail: str


@dataclass(frozen=True)
class Event:
    level: str  # DEBUG (log only) | INFO | WARN
    text: str
    kind: str | None = None  # a kind of refusal: counted, and logged rate-limited by kind (runtime.ratelimit)


@dataclass(frozen=True)
class EpisodeNote:
    """An episode that ended or was abandoned (``changed_table``: it taught the table something)."""

    kind: str
    outcome: str  # success, left_view, hit_tripod, timeout, abandoned; reached: at the target already
    steps: int
    explore: bool
    mission: int  # the LEM mission of a practice episode (-1: a free target, or not practice)
    changed_table: bool


@dataclass(frozen=True)
class EpisodeStart:
    kind: str
    tu: float
    tv: float
    heading: float
    t: float


@dataclass
class Decision:
    """What to do now, in this order: send ``command`` (stamped with ``Situation.lease.epoch``);
    forget the finished goals and publish the goal updates; log the events; note the episodes; then
    make ``request`` and hand its answer to ``Controller.on_lease_reply``, whose own decision is
    carried out the same way."""

    command: tuple[float, float] | None = None  # (v m/s, w rad/s)
    keep_alive: bool = False  # the command only repeats the one in force (between two decisions)
    request: LeaseOp | None = None
    goal_updates: list[GoalUpdate] = field(default_factory=list)
    finished_goals: list[str] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    episodes: list[EpisodeNote] = field(default_factory=list)
    started: EpisodeStart | None = None

    def event(self, text: str, level: str = "INFO", kind: str | None = None) -> None:
        self.events.append(Event(level, text, kind))
