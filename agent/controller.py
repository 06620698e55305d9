"""The Vision Agent's decisions, pure: who claims the robot, where it goes, when it is handed on.

No Zenoh, no threads, no clock reads, no I/O. One call per camera frame, ``Controller.step``, takes
what the agent knows now (a ``Situation``: its own detection, its peers' latest detections, the
overlap graph, its view of the lease, the pending goal, the table to drive with, the time) and
returns what to do (a ``Decision``: a velocity command, a lease request, goal statuses, events,
episodes begun and ended). The answer to a lease request comes back through ``on_lease_reply``.
``agent.node`` is the wiring around it (``robot_bridge/core.py`` and ``node.py`` are the model).

Phases (``Phase``) and what moves the controller between them::

                 claim                  granted
    WATCHING ----------> CLAIMING -------------> READY <-------------------------------------+
     ^  ^  ^  refused,      |                      |   |                                      |
     |  |  +----------------+ no answer            |   +-- a task, the robot at the rim       |
     |  |                                          |       heading out --> RIM_TURN --+       |
     |  |                                  a task  |                                  |       |
     |  |                                          v           heading in, or         |       |
     |  |                                   EPISODE(kind) <--- the turn budget spent -+       |
     |  |                                      |    |                                         |
     |  |                                      |    +-- success, timeout, occluded too long, -+
     |  |                                      |        a goal arrived, the route changed
     |  |   handed over                        |
     |  +------------ HANDING_OVER <-----------|------ READY or GATE_WAIT: the next agent sees the
     |                 (refused: READY)        |       robot; READY, practising: a peer sees it a
     |                                         |       zone more inner
     |   answered or not                       |
     +--------------- RELEASING <--------------+------ left the view, hit the tripod (EPISODE);
                                                       the robot unseen (READY); camera silent (any)

Every transition, in full (the picture leaves some arrows out)::

    WATCHING   --robot seen, lease free, this agent preferred (over the peers whose sightings it
                 corroborates), claim_retry_s passed--> CLAIMING
    CLAIMING   --granted--> READY            --refused or no answer--> WATCHING
    READY      --a task, the robot at the rim heading out--> RIM_TURN
    READY, RIM_TURN --a task begins--> EPISODE(practice | gate | goal | detour)
    EPISODE    --success, timeout, occluded occlusion_frames decisions in a row--> READY, and on:
                 a goal reached: READY; a gate reached: GATE_WAIT or HANDING_OVER; a practice
                 episode over: HANDING_OVER when a peer sees the robot a zone more inner
    EPISODE    --left the view, hit the tripod--> RELEASING
    EPISODE    --a goal arrived (practice), the route changed (gate, goal), a new policy--> READY,
                 and the same decision goes on with the next task
    READY, RIM_TURN, GATE_WAIT --at the gate, the next agent does not see the robot--> GATE_WAIT
    GATE_WAIT  --held control.handoff_wait_decisions decisions--> EPISODE(detour) (exploring:
                 the agent gives up the neighbour and practises)
    READY, RIM_TURN, GATE_WAIT --the next agent sees the robot; practising, a peer sees it
                 control.handoff_margin_zones more inner (either sighting corroborated: the robot
                 at this agent's own gate towards that peer)--> HANDING_OVER
    HANDING_OVER --handed over--> WATCHING   --refused--> READY, and the same decision goes on
                 with the next task, as if no hand-off were due
    READY, RIM_TURN, GATE_WAIT --the robot unseen: last seen at the rim or the tripod, or for
                 occlusion_frames decisions--> RELEASING
    any holding phase --no frame for control.frame_timeout_s--> RELEASING
    RELEASING  --answered or not--> WATCHING (still holding, unanswered: the next decision lets
                 go again)
    READY, RIM_TURN, EPISODE, GATE_WAIT --the lease not held (lost, e-stop, or not confirmed by
                 the bridge for control.lease_margin * lease_s)--> WATCHING

What each phase does on a decision (every ``actions.dt_s`` of frame time while holding; between
decisions the last command is repeated, so the bridge's watchdog stays fed):

- WATCHING: nothing is driven. A claim is made when the robot is seen, the lease is free, at most
  once per ``control.claim_retry_s``, and this agent is the preferred one among itself and the
  peers whose sightings it corroborates (below).
- READY: between episodes, in this order: the robot unseen (stop; let go once it left the view or
  after ``online.occlusion_frames`` decisions unseen); a hand-over due (at the gate towards the next
  agent of the route or of exploration, or a practice hand-off to a peer that sees it more inner);
  else the next task (``tasks``): the goal in the own image, the gate towards the next agent of the
  goal's route, a neighbour to explore, a practice target (LEM by target choice). A goal no known
  route leads to counts as no goal (practice and exploring find the missing gates); the holder says
  so once per goal and grant (a ``routing`` status with no next agent).
- Every step: a goal of this agent's that a newer goal replaced (``Situation.replaced``) is
  reported ``cancelled`` ("replaced by ...") to its client.
- RIM_TURN: the task stands (a goal or gate is looked up again each decision) while ``RimTurn``
  turns the robot inwards; then its episode begins.
- EPISODE: one step of ``agent.episode.Episode`` (SARSA(lambda) learns from it). A practice episode
  gives way to a goal; a goal or gate episode to a changed route.
- GATE_WAIT: the robot is held at the gate for at most ``control.handoff_wait_decisions``
  decisions; then (a route) one detour episode to a practice target elsewhere, and the gate again
  (the robot arrives from another side), or (exploring) a practice episode instead.
- CLAIMING, HANDING_OVER, RELEASING: a request is out; ``on_lease_reply`` ends them. The node
  always passes the answer on (no answer within its timeout is a refusal); a request phase found
  at the start of a step anyway counts as refused.

The holder's decisions themselves are ``agent.driving.Driving``'s (it returns the phase that
follows); where the robot goes and to whom it is handed is ``agent.tasks``'. The occlusion rule:
an episode is abandoned on the ``online.occlusion_frames``-th decision in a row without the robot
(``agent.episode``); between episodes, the holder lets go of a robot unseen that many decisions,
or at once when it was last seen at the rim or the tripod.

Corroboration: a peer's sighting can make this agent yield (hold back from a claim because the
peer is preferred; hand the robot over at a gate, to the next agent of the route or of exploring;
practise-hand it to a peer that sees it more inner) only if both sightings can be true: this
agent's own sighting at that frame lies at its own learned gate towards that peer (at the gate, as
below; ``OverlapGraph.own_gate``: the gate of this agent's own report, never the peer's), where the
views overlap. An uncorroborated sighting is treated as if the peer did not see the robot: this
agent claims or keeps it. Each one that would have made it yield, from a peer this agent has a
gate of its own with (so it knows the robot is not where their views overlap), is counted per peer
(``Controller.contradicted``; the agent logs these counts when it stops) and said as a WARN
event ("contradicted sighting"; not a refused message, so not in the status's ``rejected``) at most once per
peer every ``control.contradicted_warn_s``. Only an agent that sees the robot claims or hands over,
so without its own sighting nothing changes: a hand-off at the gate needs the holder at the gate,
where corroboration holds (``agent.tasks.corroborated``; protocol/README.md, section 6).

"At the gate" means within the second distance class (``state.d_edges_px[1]``, 8 px with SPEC's
edges), twice the success distance of an episode: the robot stops a few pixels on after reaching
its gate, and a detection jitters by a pixel or two (``agent.driving.AT_GATE_CLASS``).
"""
from __future__ import annotations

import math

from protocol.messages import Detection

from . import tasks
from .config import LearningConfig
from .control import ControlConfig
from .driving import Driving
from .online import OnlineConfig
from .situation import HOLDING_PHASES, REQUEST_PHASES, Decision, GoalUpdate, LeaseOp, Phase, Situation
from .tasks import DETOUR, GATE, GOAL, PRACTICE

_MODE_OF_KIND = {PRACTICE: "practice", GATE: "route", DETOUR: "route", GOAL: "goal"}


class Controller:
    """The decisions of agent ``me`` (see the module docstring). ``cx, cy``: the ring centre every
    image quantity is measured from; ``mirrored``: the camera config's prior for the turn sense;
    ``now``: when the camera's silence counts from until the first frame (None: the first step)."""

    def __init__(self, me: str, robot: str, lcfg: LearningConfig, control: ControlConfig, online: OnlineConfig,
                 seed: int = 0, cx: float | None = None, cy: float | None = None, mirrored: bool | None = None,
                 now: float | None = None) -> None:
        self.me, self.robot = me, robot
        self.lcfg, self.control = lcfg, control
        cx = float(lcfg.camera.cx if cx is None else cx)
        cy = float(lcfg.camera.cy if cy is None else cy)
        prior = lcfg.camera.mirrored if mirrored is None else mirrored
        self.driving = Driving(me, robot, lcfg, control, online, seed, cx, cy, prior)
        self.phase = Phase.WATCHING
        self.last_seen: Detection | None = None  # the last confident own detection (any frame)
        self.sees = False  # this frame's detection sees the robot (confidently enough to act on it)
        self.in_view = True  # this frame's detection has the robot at all (the status's idle / lost)
        self.handovers = 0
        self.claims = 0
        self._next_decision_t = -math.inf
        self._last_frame_now = now
        self._camera_silent = False
        self._last_claim = -math.inf

    # --- what others read ---------------------------------------------------------------------------
    @property
    def learner(self):
        return self.driving.learner

    @property
    def chooser(self):
        return self.driving.chooser

    @property
    def episode(self):
        return self.driving.episode

    @property
    def turn_sense(self):
        return self.driving.turn_sense

    @property
    def contradicted(self) -> dict[str, int]:
        """Per peer: its sightings this agent could not corroborate when they would have made it yield."""
        return dict(self.driving.contradictions.counts)

    @property
    def rim_turns(self) -> int:
        return self.driving.rim.turns

    @property
    def mode(self) -> str:
        """The status label (``AgentStatus.mode``)."""
        d = self.driving
        if self.phase in (Phase.EPISODE, Phase.RIM_TURN):
            kind = d.episode.kind if d.episode is not None else (d.task.kind if d.task is not None else PRACTICE)
            return _MODE_OF_KIND[kind]
        if self.phase == Phase.GATE_WAIT:
            return "route"
        if self.phase == Phase.RELEASING or (self.phase in (Phase.WATCHING, Phase.CLAIMING) and not self.in_view):
            return "lost"
        return "idle"

    @property
    def target(self) -> tuple[str, float, float] | None:
        """(kind, tu, tv) of the episode running, or None."""
        ep = self.driving.episode
        return None if ep is None else (ep.kind, ep.target[0], ep.target[1])

    # --- one frame -----------------------------------------------------------------------------------
    def step(self, s: Situation) -> Decision:
        out = Decision()
        if self.phase in REQUEST_PHASES:  # its answer never came (the node always passes it on): refused
            self.driving.handing = None
            self.driving.close()
            self.phase = Phase.READY if s.lease.holding else Phase.WATCHING
        self.driving.use_policy(s.policy, out)
        for old, new in s.replaced:  # tell the replaced goal's client (every agent forgot it already)
            out.goal_updates.append(GoalUpdate(old, "cancelled", None, f"replaced by {new}"))
        if self.phase == Phase.EPISODE and self.driving.episode is None:
            self.phase = Phase.READY
        det = s.detection
        if self._last_frame_now is None:
            self._last_frame_now = s.now
        if det is None:
            if not s.lease.holding:
                self._lease_gone(out)
            if s.now - self._last_frame_now > self.control.frame_timeout_s:
                self._camera_gone(s, out)
            return out
        self._last_frame_now = s.now
        self._camera_silent = False
        self.sees = tasks.usable(det, self.control.min_confidence)
        self.in_view = det.seen
        if self.sees:
            self.last_seen = det
        if not s.lease.holding:
            self._not_holding(s, det, out)
            return out
        if self.phase not in HOLDING_PHASES:
            self.phase = Phase.READY  # granted (or handed the robot by a peer)
        if det.t + 1e-9 < self._next_decision_t:
            out.command = self.driving.command  # keep the command alive between decisions
            out.keep_alive = True
            return out
        # Keep the control grid, but never less than half a step ahead (after missed frames).
        dt = self.lcfg.actions.dt_s
        self._next_decision_t = det.t + dt if self._next_decision_t == -math.inf else \
            max(self._next_decision_t + dt, det.t + 0.5 * dt)
        self.phase = self.driving.decide(s, det, self.sees, self.last_seen, out)
        return out

    def on_lease_reply(self, req: LeaseOp, ok: bool, epoch: int = 0) -> Decision:
        """The answer to ``req`` (``ok`` False also for no answer); ``epoch``: the lease's epoch then."""
        out = Decision()
        d = self.driving
        if req.op == "claim" and ok:
            self.claims += 1
            out.event(f"{self.me}: granted control of {self.robot}, epoch {epoch}")
            self._next_decision_t = -math.inf
            self.phase = Phase.READY
        elif req.op == "handoff" and ok:
            self.handovers += 1
            d.handoff_answered(True, out)
            d.router.exploring = None
            d.episode = d.task = None
            self.phase = Phase.WATCHING
            out.event(f"{self.me}: handed {self.robot} to {req.successor} (epoch {epoch})")
            if d.handing is not None:
                out.goal_updates.append(GoalUpdate(d.handing, "handover", req.successor, f"{self.me} -> {req.successor}"))
        elif req.op == "handoff":
            self.phase = d.handoff_answered(False, out) or Phase.READY
        else:  # a refused claim; a release, answered or not
            self.phase = Phase.WATCHING
        d.handing = None
        return out

    def _lease_gone(self, out: Decision) -> None:
        """Not (or no longer) holding: nothing of what this agent was doing with the robot goes on."""
        self.driving.forget_motion()
        if self.driving.episode is not None:
            self.driving.abandon("lease lost", out)
        if self.phase in HOLDING_PHASES:
            self.phase = Phase.WATCHING

    def _not_holding(self, s: Situation, det: Detection, out: Decision) -> None:
        self._lease_gone(out)
        if not self.sees or not s.lease.free or s.now - self._last_claim < self.control.claim_retry_s:
            return
        fresh, doubted = self.driving.believed(s, det)
        goal = self.driving.goal(s)
        for peer, theirs in sorted(doubted.items()):
            if not tasks.should_claim(self.me, det, {peer: theirs}, s.graph, goal):  # it would have held back
                self.driving.contradictions.note(peer, theirs, det, "holding back", s.now, out)
        if not tasks.should_claim(self.me, det, fresh, s.graph, goal):
            return
        self._last_claim = s.now
        out.request = LeaseOp("claim", reason="sees the robot")
        self.phase = Phase.CLAIMING

    def _camera_gone(self, s: Situation, out: Decision) -> None:
        if not self._camera_silent:
            out.event(f"{self.me}: no frame for {s.now - self._last_frame_now:.1f} s: letting go of control", "WARN")
            self._camera_silent = True
        self.sees = self.in_view = False
        if self.driving.episode is not None:
            self.driving.abandon("no frames", out)
        self.driving.forget_motion()
        if s.lease.holding:
            out.request = LeaseOp("release", reason="camera stopped")
            self.phase = Phase.RELEASING
        elif self.phase in HOLDING_PHASES:
            self.phase = Phase.WATCHING
