"""What a Vision Agent hears from the others, in one place behind one lock (``PeerView``): who is
alive, which robot each peer drives, their latest detections, the overlap graph built from their
gate reports and from this agent's own sightings, the robot's lease, and the pending goal.

The Zenoh callbacks of ``agent.node`` hand each message here as it came (its key and payload);
``PeerView`` decodes and checks it and stores it, or returns why it was refused (the node logs
that, rate-limited). A peer's bad message is refused here and never raises. The frame loop takes one
``snapshot`` per frame: plain data the controller (``agent.controller``) can read without the lock.

``LeaseTracker`` is the agent's view of the lease (pure): lease states from the bridge, the replies
to its own requests, and whether it holds the robot now.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass

from protocol import keys
from protocol import messages as m

from .situation import Lease
from .handover import GateTracker, OverlapGraph
from .recent import RecentIds

__all__ = ["LeaseTracker", "PeerView", "Snapshot"]

FINAL_GOAL_STATES = ("reached", "failed", "unreachable", "cancelled")


class LeaseTracker:
    """This agent's view of its robot's lease. Times are the agent's clock (simulated seconds).

    The agent holds the robot while the latest state (or reply) names it as holder under the epoch
    of its own latest grant, no e-stop is latched, and the bridge confirmed it within
    ``lease_margin`` * ``lease_s`` (the bridge's lease period, from its replies)."""

    def __init__(self, me: str, robot: str, lease_margin: float) -> None:
        self.me, self.robot = me, robot
        self.lease_margin = float(lease_margin)
        self.state: m.LeaseState | None = None
        self.rx = -math.inf  # when the latest state or reply was taken in
        self.lease_s = 1.0
        self.my_epoch = 0  # the epoch of this agent's latest grant
        self.came_from: str | None = None  # the agent that handed the robot to this one

    def on_state(self, st: m.LeaseState, now: float, alive: set[str]) -> str | None:
        """A lease state from the bridge; returns why it was refused (None: taken in)."""
        if st.robot != self.robot:
            return f"other robot {st.robot}"
        if st.holder is not None and st.holder != self.me and st.holder not in alive:
            # The bridge grants only to agents with a liveliness token: a holder nobody sees is a
            # forgery (or a state about an agent that has already left).
            return f"it names holder {st.holder}, which has no liveliness token"
        if self.state is not None and st.epoch < self.state.epoch and now - self.rx <= self.lease_s:
            # An older state arriving late. Only while the newer one is recent: a (forged) future
            # epoch stops being the floor after one lease_s without confirmation, so one bad message
            # cannot make this agent deaf to its bridge for good.
            return "stale"
        if st.holder == self.me and self.state is not None and self.state.holder not in (None, self.me):
            self.came_from = self.state.holder  # handed over by that agent
        self.state = st
        self.rx = now
        if st.holder == self.me:
            self.my_epoch = st.epoch
        return None

    def on_reply(self, op: str, rep: m.LeaseReply, now: float, t_wall: float) -> None:
        """The bridge's reply to this agent's own request: after a hand-off or a release this agent
        knows at once that it no longer holds (the lease state that says so may be late, or refused
        while the successor's token has not reached this agent yet)."""
        self.lease_s = rep.lease_s or self.lease_s
        if not (rep.ok and rep.robot == self.robot):
            return
        if rep.holder == self.me:
            self.my_epoch = rep.epoch
        self.state = m.LeaseState(robot=self.robot, epoch=rep.epoch, holder=rep.holder,
                                  cause=op if op in ("claim", "handoff", "release") else "heartbeat",
                                  estop=False, t_wall=t_wall)
        self.rx = now

    def holding(self, now: float) -> bool:
        st = self.state
        return (st is not None and st.holder == self.me and st.epoch == self.my_epoch and not st.estop
                and now - self.rx <= self.lease_margin * self.lease_s)

    def view(self, now: float) -> Lease:
        st = self.state
        return Lease(holding=self.holding(now), epoch=self.my_epoch,
                     free=st is None or (st.holder is None and not st.estop), came_from=self.came_from)


@dataclass(frozen=True)
class Snapshot:
    """What the peers' view says at one moment (copies: safe to read without the lock)."""

    lease: Lease
    goal: m.Goal | None
    peers: dict[str, m.Detection]
    teammates: frozenset[str]
    graph: OverlapGraph


class PeerView:
    """Everything the Zenoh callbacks store, behind ``lock`` (see the module docstring). ``cx, cy``:
    the ring centre this agent's gate depths are measured from."""

    def __init__(self, me: str, robot: str, lease_margin: float, cx: float = 320.0, cy: float = 240.0,
                 goal_memory: int = 1024, operators: frozenset[str] | None = None,
                 gate_peer_separation_px: float = 0.0) -> None:
        self.me, self.robot = me, robot
        self.lock = threading.Lock()
        self.alive: set[str] = set()
        # live agents that drive another robot (their own detections name it): a site with several
        # robots; they are never a hand-over partner, a route's step or an exploration target
        self.other_robot: set[str] = set()
        self.detections: dict[str, m.Detection] = {}
        self.tracker = GateTracker(me, cx=cx, cy=cy, peer_separation_px=gate_peer_separation_px)
        self.graph = OverlapGraph()
        self.lease = LeaseTracker(me, robot, lease_margin)
        self.goal: m.Goal | None = None
        self.goal_since = 0.0  # when the pending goal arrived (time.monotonic)
        self.done_goals = RecentIds(goal_memory)  # bounded, whatever peers send
        # who may end any goal: the site's operator nodes (from its ACL); None: a plain site, where any
        # sender that is not a live agent counts as one
        self.operators = operators
        self.replaced: list[tuple[str, str]] = []  # (goal id, by goal id): this agent's goals replaced

    # --- messages, as they come -------------------------------------------------------------------
    def on_alive(self, key: str, present: bool) -> None:
        agent = keys.agent_of_alive_key(key)
        if agent is None or agent == self.me:
            return
        with self.lock:
            if present:
                self.alive.add(agent)
                return
            self.alive.discard(agent)
            self.other_robot.discard(agent)
            self.graph.forget(agent)
            self.tracker.forget(agent)
            self.detections.pop(agent, None)

    def on_detection(self, key: str, payload: bytes) -> str | None:
        det, err = m.try_decode(m.Detection, payload)
        if err is not None:
            return f"refused a detection on {key[:100]}: {err}"
        key_agent = keys.agent_of_key(key)
        if key_agent == self.me:
            return None  # its own detection (it keeps its own locally), or a forgery of it: ignored
        if key_agent != det.agent:
            return f"refused a detection on {key[:100]}: it names agent {det.agent}"
        with self.lock:
            if det.agent not in self.alive:  # not (yet) a live agent: nothing is kept for it (bounded tables)
                return None
            if det.robot != self.robot:
                self.other_robot.add(det.agent)  # a peer of another robot: normal traffic, not ours
                return None
            self.other_robot.discard(det.agent)
            self.detections[det.agent] = det
            self.tracker.on_peer(det)
        return None

    def on_gates(self, key: str, payload: bytes) -> str | None:
        rep, err = m.try_decode(m.GateReport, payload)
        if err is not None or keys.agent_of_key(key) != rep.agent:
            return f"refused a gate report on {key[:100]}: {err or 'sender mismatch'}"
        if rep.agent == self.me:
            return None  # its own report (applied locally when made), or a forgery of it: ignored
        with self.lock:
            self.graph.update(rep)
        return None

    def on_lease(self, payload: bytes, now: float) -> str | None:
        st, err = m.try_decode(m.LeaseState, payload)
        if err is not None:
            return f"refused a lease state: {err}"
        with self.lock:
            why = self.lease.on_state(st, now, self.alive)
        return None if why in (None, "stale") else f"refused a lease state: {why}"

    def on_goal(self, payload: bytes, now: float) -> str | None:
        """A goal: it replaces the pending one (one goal per robot), which is then over; the agent its
        replaced goal named tells that goal's client (``take_replaced``). ``now``: time.monotonic()."""
        goal, err = m.try_decode(m.Goal, payload)
        if err is not None or goal.robot != self.robot:
            return f"refused a goal: {err or 'other robot'}"
        with self.lock:
            if goal.goal_id in self.done_goals or (self.goal is not None and self.goal.goal_id == goal.goal_id):
                return None  # over already, or the same goal again
            old, self.goal, self.goal_since = self.goal, goal, now
            if old is not None:
                self.done_goals.add(old.goal_id)
                if old.agent == self.me:
                    self.replaced.append((old.goal_id, goal.goal_id))
        return None

    def take_replaced(self) -> tuple[tuple[str, str], ...]:
        """(goal id, replaced by) of this agent's goals replaced since the last call."""
        with self.lock:
            out, self.replaced = tuple(self.replaced), []
            return out

    def on_goal_status(self, key: str, payload: bytes) -> str | None:
        gs, err = m.try_decode(m.GoalStatus, payload)
        where = keys.of_goal_status_key(key)
        if err is None and gs.robot != self.robot:
            err = f"other robot {gs.robot}"
        elif err is None and where != (gs.robot, gs.agent):  # (None: not a goal_status/<sender> key)
            # the ACL lets only <sender> write .../goal_status/<sender>: the payload must name it
            err = f"it names {gs.robot}/{gs.agent} but came on {key[:100]}"
        if err is not None:
            return f"refused a goal status: {err}"
        if gs.state not in FINAL_GOAL_STATES:
            return None
        with self.lock:
            g = self.goal
            operator = gs.agent in self.operators if self.operators is not None else \
                gs.agent != self.me and gs.agent not in self.alive
            if g is None or g.goal_id != gs.goal_id:  # not pending here: over already, or not arrived yet
                if operator:
                    self.done_goals.add(gs.goal_id)  # (an operator's cancel that overtook its goal)
                return None
            if not operator and gs.agent != g.agent:
                # only the agent in whose image the goal lies (it reaches it, or finds the target
                # unusable) or an operator node ends a goal: another agent's word is not enough
                return f"refused a goal status: {gs.agent} reported goal {gs.goal_id} {gs.state}, but it is {g.agent}'s"
        self.finish_goal(gs.goal_id)
        return None

    # --- this agent's own ------------------------------------------------------------------------------
    def on_lease_reply(self, op: str, rep: m.LeaseReply, now: float, t_wall: float) -> None:
        with self.lock:
            self.lease.on_reply(op, rep, now, t_wall)

    def on_own_detection(self, det: m.Detection) -> None:
        with self.lock:
            self.tracker.on_own(det)

    def gate_report(self, t: float) -> m.GateReport:
        """This agent's gate report now, applied to its own graph (the others get it published)."""
        with self.lock:
            rep = self.tracker.report(t)
            self.graph.update(rep)
        return rep

    def finish_goal(self, goal_id: str) -> None:
        """A goal is over (reached, failed, given up): never take it up again."""
        with self.lock:
            self.done_goals.add(goal_id)
            if self.goal is not None and self.goal.goal_id == goal_id:
                self.goal = None

    # --- reading ---------------------------------------------------------------------------------------
    def holding(self, now: float) -> bool:
        with self.lock:
            return self.lease.holding(now)

    def teammates(self) -> frozenset[str]:
        """(Under the lock.) The live agents that drive this agent's robot (or have not said yet)."""
        return frozenset(self.alive - self.other_robot)

    def snapshot(self, now: float) -> Snapshot:
        with self.lock:
            mates = self.teammates()
            return Snapshot(lease=self.lease.view(now), goal=self.goal,
                            peers={a: d for a, d in self.detections.items() if a in self.alive},
                            teammates=mates, graph=self.graph.copy())

    def counts(self, now: float) -> tuple[int, int, str | None, float | None]:
        """(teammates, gates, pending goal id, its age in s) for the status report; ``now``:
        time.monotonic()."""
        with self.lock:
            g = self.goal
            return (len(self.teammates()), len(self.graph.edges()), g.goal_id if g else None,
                    max(0.0, now - self.goal_since) if g else None)
