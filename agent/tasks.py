"""What the Vision Agent's controller reads off a situation, pure: which peers see the robot now,
which of their sightings this agent's own can corroborate, whether this agent is the one to claim,
where the robot should go next (a goal in its own view, its gate towards the next agent of the
route, a neighbour to explore, a practice target), whether the robot is at a gate, and to whom a
practising agent passes the robot.

Functions of plain data (``agent.handover.OverlapGraph``, ``protocol.messages.Detection``), and the
``Router``, the small memory they need across decisions (the neighbour being explored, practice
episodes since the grant, decisions held at a gate), and ``Contradictions``, the count of peers'
sightings this agent could not corroborate. ``agent.driving`` and ``agent.controller`` hold the
phases and call these.

Corroboration (``corroborated``): a peer's sighting may make this agent yield (hold back from a
claim, hand the robot over) only if both sightings can be true at once: this agent's own sighting
lies at its own learned gate towards that peer (within the at-gate distance, the controller's
``AT_GATE_CLASS``), where the two views overlap. A gate the peer reports is not evidence: the peer
could say anything. Without its own sighting the agent neither claims nor hands over, so the rule
never removes a peer sighting the agent could have used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from protocol.messages import Detection, Goal

from .control import ControlConfig
from .handover import OverlapGraph, preferred, should_hand_off

# Episode kinds (``Task.kind``, ``agent.episode.Episode.kind``).
PRACTICE, GATE, GOAL, DETOUR = "practice", "gate", "goal", "detour"
KINDS = (PRACTICE, GATE, GOAL, DETOUR)
EXPLORING_KINDS = (PRACTICE, DETOUR)  # the kinds that explore (epsilon_practice); the others are greedy


@dataclass(frozen=True)
class Task:
    """Where the next episode drives the robot: ``kind`` (practice | gate | goal | detour), the image
    target (tu, tv) and ``key``, what the target belongs to: the LEM mission index (practice; -1 a
    free target), the next agent (gate), the goal id (goal), -1 (detour)."""

    kind: str
    tu: float
    tv: float
    key: Any


def usable(det: Detection | None, min_confidence: float) -> bool:
    """The robot counts as seen in ``det``."""
    return det is not None and det.seen and det.confidence >= min_confidence


def fresh_peers(peers: Mapping[str, Detection], t: float, control: ControlConfig) -> dict[str, Detection]:
    """The peers that see the robot now: seen, confident, and at most ``fresh_s`` from ``t`` either
    way (a detection stamped in the future, a forgery or a clock far off, is not fresh)."""
    return {a: d for a, d in peers.items()
            if usable(d, control.min_confidence) and abs(t - d.t) <= control.fresh_s}


def corroborated(graph: OverlapGraph, me: str, peer: str, det: Detection, radius_px: float) -> bool:
    """``peer``'s sighting of the robot can be true together with this agent's own ``det``: the
    robot stands within ``radius_px`` of this agent's own learned gate towards ``peer``
    (``OverlapGraph.own_gate``), where the two views overlap."""
    gate = graph.own_gate(me, peer)
    return gate is not None and math.hypot(det.u - gate.u, det.v - gate.v) <= radius_px


def split_corroborated(graph: OverlapGraph, me: str, det: Detection, fresh: Mapping[str, Detection],
                       radius_px: float) -> tuple[dict[str, Detection], dict[str, Detection]]:
    """The fresh peers' sightings as (corroborated, contradicted) by this agent's own ``det``. A
    sighting of a peer this agent has no gate with yet is neither: it cannot make this agent yield,
    and it contradicts nothing this agent knows (at start-up no agent has a gate: no warning then)."""
    ok = {a: d for a, d in fresh.items() if corroborated(graph, me, a, det, radius_px)}
    return ok, {a: d for a, d in fresh.items() if a not in ok and graph.own_gate(me, a) is not None}


class Contradictions:
    """Peers' sightings this agent saw the robot against and could not corroborate, counted per peer
    (``counts``) when they would have made it yield; said at most once per peer every
    ``control.contradicted_warn_s`` (a WARN event; not a refused message: an honest peer's sighting
    elsewhere in a wide overlap is one too, so it is not counted in the status's ``rejected``)."""

    def __init__(self, me: str, control: ControlConfig) -> None:
        self.me = me
        self.warn_s = control.contradicted_warn_s
        self.counts: dict[str, int] = {}
        self._said: dict[str, tuple[float, int]] = {}  # peer -> (when said, count then)

    def note(self, peer: str, theirs: Detection, mine: Detection, what: str, now: float, out) -> None:
        n = self.counts[peer] = self.counts.get(peer, 0) + 1
        said = self._said.get(peer)
        if said is not None and now - said[0] < self.warn_s:
            return
        since = n - (said[1] if said is not None else 0)
        self._said[peer] = (now, n)
        out.event(f"{self.me}: contradicted sighting: {peer} says it sees the robot at ({theirs.u:.0f}, "
                  f"{theirs.v:.0f}) zone {theirs.zone}, but {self.me} sees it at ({mine.u:.0f}, {mine.v:.0f}), "
                  f"not at its own gate towards {peer}: not {what} ({since} since the last line, {n} in all)",
                  "WARN")


def route(graph: OverlapGraph, src: str, goal: Goal | None) -> list[str] | None:
    """The route from ``src`` to the agent whose image holds ``goal`` (None: no goal or no route)."""
    if goal is None:
        return None
    return graph.route(src, goal.agent)


def next_on_route(graph: OverlapGraph, me: str, goal: Goal | None) -> str | None:
    """The agent after ``me`` on the goal's route (None: the goal is mine, or no route)."""
    r = route(graph, me, goal)
    return r[1] if r is not None and len(r) >= 2 else None


def should_claim(me: str, det: Detection, fresh: Mapping[str, Detection], graph: OverlapGraph,
                 goal: Goal | None) -> bool:
    """This agent is the preferred one among those that see the robot (``handover.preferred``: on
    the goal's route and closest to its end first, then the more inner zone, then the id)."""
    def rank(agent: str) -> int | None:
        r = route(graph, agent, goal)
        return None if r is None else len(r) - 1

    cands = [(me, det.zone, rank(me))] + [(a, d.zone, rank(a)) for a, d in fresh.items()]
    return preferred(cands) == me


def at_gate(graph: OverlapGraph, me: str, nxt: str, det: Detection, radius_px: float) -> bool:
    """The robot stands at this agent's gate towards ``nxt``: within ``radius_px`` of it."""
    gate = graph.gate(me, nxt)
    return gate is not None and math.hypot(det.u - gate[0], det.v - gate[1]) <= radius_px


def successor_sees(nxt: str, det: Detection, fresh: Mapping[str, Detection], here: bool) -> bool:
    """``nxt`` can take the robot: it sees it, and the robot is at the gate (``here``) or already
    at least one zone more inner in nxt's image than in this agent's."""
    return nxt in fresh and (here or fresh[nxt].zone <= det.zone - 1)


def unreachable(graph: OverlapGraph, me: str, teammates: frozenset[str]) -> list[str]:
    """Live teammates that no route over the overlap graph reaches yet."""
    return sorted(p for p in teammates if graph.route(me, p) is None)


def inner_peer(det: Detection, fresh: Mapping[str, Detection], exclude: str | None, margin_zones: int) -> str | None:
    """Practice: the peer to pass the robot to between episodes, one that sees it at least
    ``margin_zones`` zones more inner (the most inner, then the smallest id), never ``exclude``."""
    cands = {a: d for a, d in fresh.items() if a != exclude}
    if not cands:
        return None
    best = min(cands.items(), key=lambda kv: (kv[1].zone, kv[0]))
    return best[0] if should_hand_off(det.zone, best[1].zone, margin_zones) else None


def explore_next(graph: OverlapGraph, me: str, teammates: frozenset[str], came_from: str | None,
                 practised: int, budget: int) -> str | None:
    """While some live teammate cannot be reached over the overlap graph, an agent that has
    practised ``budget`` episodes since it got the robot takes it on to a neighbour (not back where
    it came from, if it can): a depth-first walk, so the robot travels to the unexplored views and
    the next agent's practice finds the gates there."""
    if practised < budget or not unreachable(graph, me, teammates):
        return None
    neighbours = [n for n in graph.neighbours(me) if n in teammates]
    if not neighbours:
        return None
    onward = [n for n in neighbours if n != came_from]
    return (onward or neighbours)[0]


def known_gate_azimuths(graph: OverlapGraph, me: str, teammates: frozenset[str], cx: float,
                        cy: float) -> tuple[float, ...]:
    """Image azimuths of this agent's gates while some live teammate still has none (else ()):
    practice then explores the other sides of the view (``PracticeChooser.choose``'s ``avoid``)."""
    known = {p: graph.gate(me, p) for p in teammates}
    if all(g is not None for g in known.values()):
        return ()
    return tuple(math.atan2(g[1] - cy, g[0] - cx) for g in known.values() if g is not None)


def goal_or_gate_task(graph: OverlapGraph, me: str, goal: Goal | None) -> Task | None:
    """A goal in this agent's image, or this agent's gate towards the next agent of its route."""
    if goal is None:
        return None
    if goal.agent == me:
        return Task(GOAL, goal.u, goal.v, goal.goal_id)
    nxt = next_on_route(graph, me, goal)
    gate = graph.gate(me, nxt) if nxt is not None else None
    return Task(GATE, gate[0], gate[1], nxt) if gate is not None else None


def still_wanted(kind: str, key: Any, graph: OverlapGraph, me: str, goal: Goal | None,
                 exploring: str | None) -> bool:
    """An episode of ``kind`` towards ``key`` still serves what the robot is for: the goal is still
    this one, the route still goes through that gate, or (no goal) the agent still explores towards
    that neighbour. Practice and detours always do (practice gives way to a goal elsewhere)."""
    if kind in (PRACTICE, DETOUR):
        return True
    if goal is None:
        return kind == GATE and key == exploring
    if kind == GOAL:
        return goal.goal_id == key and goal.agent == me
    return next_on_route(graph, me, goal) == key


# --- the router: where the robot goes next, and to whom it is handed --------------------------------
HAND, WAITING, GAVE_UP = "hand", "waiting", "gave_up"


class Router:
    """The controller's memory of where the robot is going: the neighbour it is exploring towards
    (no goal), practice episodes since this agent's latest grant, and decisions held at a gate.

    ``hand_over`` says, at a decision between episodes, whether the robot is to be handed on now:
    (HAND, successor); (WAITING, nxt): at the gate, nxt does not see it yet, hold it still (at most
    ``control.handoff_wait_decisions`` decisions); (GAVE_UP, nxt): held that long already at the
    gate of a route (a detour comes next; when exploring, the agent practises instead); or
    (None, None). ``choose`` picks the next task."""

    def __init__(self, me: str, control: ControlConfig, at_gate_px: float, cx: float, cy: float) -> None:
        self.me = me
        self.control = control
        self.at_gate_px = at_gate_px
        self.cx, self.cy = cx, cy
        self.exploring: str | None = None  # no goal: the neighbour this agent takes the robot to
        self.practised = 0  # practice episodes since this agent's latest grant
        self.waited = 0  # decisions held at the gate

    def new_grant(self, episode_running: bool) -> None:
        """This agent's turn starts now."""
        self.practised = 0
        if not episode_running:
            self.exploring = None

    def hand_over(self, graph: OverlapGraph, det: Detection, goal: Goal | None, fresh: Mapping[str, Detection],
                  teammates: frozenset[str], came_from: str | None) -> tuple[str | None, str | None]:
        if goal is not None and goal.agent != self.me:
            nxt = next_on_route(graph, self.me, goal)
            return (None, None) if nxt is None else self._at_gate(graph, det, nxt, fresh)
        if goal is None and self.exploring is not None:
            verdict, nxt = self._at_gate(graph, det, self.exploring, fresh)
            if verdict == GAVE_UP:  # the neighbour does not see the robot there: practise instead
                self.exploring = None
                self.practised = 0
                return None, None
            return verdict, nxt
        if goal is None and fresh and self.practised >= 1:
            # Practice: only after an episode of one's own (a robot just brought to a gate is inner
            # for both sides), and while exploring never straight back to where it came from.
            exclude = came_from if unreachable(graph, self.me, teammates) else None
            successor = inner_peer(det, fresh, exclude, self.control.handoff_margin_zones)
            if successor is not None:
                return HAND, successor
        return None, None

    def would_hand_to(self, graph: OverlapGraph, det: Detection, goal: Goal | None, peer: str,
                      theirs: Detection) -> bool:
        """``hand_over`` would hand the robot to ``peer`` on its sighting ``theirs`` alone (pure: no
        decision is held or counted): the next agent of the route or of exploring, or (practice,
        after an episode) a peer that sees it ``handoff_margin_zones`` more inner."""
        fresh = {peer: theirs}
        if goal is not None and goal.agent != self.me:
            nxt = next_on_route(graph, self.me, goal)
        elif goal is None and self.exploring is not None:
            nxt = self.exploring
        else:
            return goal is None and self.practised >= 1 and \
                inner_peer(det, fresh, None, self.control.handoff_margin_zones) == peer
        return peer == nxt and successor_sees(nxt, det, fresh, at_gate(graph, self.me, nxt, det, self.at_gate_px))

    def _at_gate(self, graph: OverlapGraph, det: Detection, nxt: str,
                 fresh: Mapping[str, Detection]) -> tuple[str | None, str | None]:
        here = at_gate(graph, self.me, nxt, det, self.at_gate_px)
        if successor_sees(nxt, det, fresh, here):
            self.waited = 0
            return HAND, nxt
        if not here:
            self.waited = 0
            return None, None
        self.waited += 1
        if self.waited <= self.control.handoff_wait_decisions:
            return WAITING, nxt
        self.waited = 0
        return GAVE_UP, nxt

    def choose(self, graph: OverlapGraph, goal: Goal | None, teammates: frozenset[str], came_from: str | None,
               seen: Detection | None, chooser, q) -> Task | None:
        """The next task: the goal in this agent's image; its gate towards the next agent of the
        goal's route; (no goal, some teammate unreachable) the gate towards a neighbour to explore;
        a practice target (LEM by target choice, ``agent.practice``); or None (hold still)."""
        task = goal_or_gate_task(graph, self.me, goal)
        if task is not None:
            return task
        practice = self.control.practice
        if goal is None and practice:
            nxt = explore_next(graph, self.me, teammates, came_from, self.practised, self.control.explore_budget)
            gate = graph.gate(self.me, nxt) if nxt is not None else None
            if gate is not None:
                self.exploring = nxt
                return Task(GATE, gate[0], gate[1], nxt)
        self.exploring = None
        if practice and seen is not None:
            avoid = known_gate_azimuths(graph, self.me, teammates, self.cx, self.cy)
            choice = chooser.choose(seen.u, seen.v, seen.heading, q, avoid)
            if choice is not None:
                return Task(PRACTICE, *choice)
        return None

    @staticmethod
    def detour(seen: Detection | None, chooser, q) -> Task | None:
        """The next agent did not see the robot at the gate: one practice target elsewhere, then the
        gate again (the robot arrives from another side)."""
        if seen is None:
            return None
        choice = chooser.choose(seen.u, seen.v, seen.heading, q)
        return None if choice is None else Task(DETOUR, choice[0], choice[1], -1)
