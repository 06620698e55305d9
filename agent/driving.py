"""What the Vision Agent does with the robot while it holds it, one decision at a time: the next task
and its episode (SARSA(lambda) learning from it), the rim turn before it, what an episode's end calls
for, and the hand-over at a gate. Pure: no Zenoh, threads, clock or I/O.

``agent.controller.Controller`` owns the phases and the lease, and calls ``Driving.decide`` on each
decision while this agent holds the robot; ``decide`` writes what to do into the ``Decision`` and
returns the phase that follows (its module docstring draws them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.messages import Detection, Goal

from . import tasks
from .config import LearningConfig
from .episode import REACHED, WAITING, Episode, RimTurn, TurnSense
from .image_state import ABANDONED, HIT_TRIPOD, LEFT_VIEW, OCCLUDED, SUCCESS, classify_lost
from .learner import OnlineLearner
from .online import OnlineConfig
from .practice import PracticeChooser
from .recent import RecentIds
from .control import ControlConfig
from .situation import Decision, EpisodeNote, EpisodeStart, GoalUpdate, LeaseOp, Phase, PolicyRef, Situation
from .tasks import DETOUR, GATE, GOAL, PRACTICE, Task

AT_GATE_CLASS = 1  # "at the gate": within state.d_edges_px[AT_GATE_CLASS] of it (agent.controller's docstring)


@dataclass
class _Sense:
    """The last decision, for ``TurnSense``: the image heading then, the jog commanded, the grant."""

    heading: float
    w: float
    epoch: int
    t: float
    w_before: float


class Driving:
    def __init__(self, me: str, robot: str, lcfg: LearningConfig, control: ControlConfig, online: OnlineConfig,
                 seed: int, cx: float, cy: float, mirrored: bool) -> None:
        self.me, self.robot = me, robot
        self.lcfg, self.control, self.online = lcfg, control, online
        self.seed = seed
        self.cx, self.cy = cx, cy
        self.learner = OnlineLearner(np.zeros((lcfg.state.n_states, lcfg.actions.n)), lcfg, online, seed)
        self.generation = -1  # of the PolicyRef the learner runs on
        self.chooser = PracticeChooser(lcfg, online, seed, cx, cy)
        self.at_gate_px = lcfg.state.d_edges_px[AT_GATE_CLASS]
        self.router = tasks.Router(me, control, self.at_gate_px, cx, cy)
        self.contradictions = tasks.Contradictions(me, control)
        self.turn_sense = TurnSense(-1 if mirrored else 1, online.turn_sense_evidence_rad)
        self.rim = RimTurn(lcfg, online)
        self.episode: Episode | None = None
        self.task: Task | None = None  # the task a rim turn comes before
        self.command = (0.0, 0.0)  # the command in force (repeated between decisions)
        self.handing: str | None = None  # the goal id of the hand-off out
        self._no_route_told: tuple[str, int] | None = None  # (goal id, epoch) "no route yet" was said for
        self.done_goals = RecentIds(control.goal_memory)
        self._grant_epoch = -1
        self._unseen = 0  # decisions without the robot, no episode running
        self._sense: _Sense | None = None
        self._open: tuple | None = None  # the decision under way (a hand-off's answer may continue it)
        self._handing_between_episodes = False

    def goal(self, s: Situation) -> Goal | None:
        """The goal this agent works towards: pending, not over, and reachable over the gates known.
        Without a route the robot is driven as without a goal (practice, exploring towards the agents
        not reached yet), which is how the missing gates are found."""
        g = self.pending_goal(s)
        return g if g is not None and tasks.route(s.graph, self.me, g) is not None else None

    def pending_goal(self, s: Situation) -> Goal | None:
        g = s.goal
        return None if g is None or g.goal_id in self.done_goals else g

    # --- one decision ---------------------------------------------------------------------------------
    def decide(self, s: Situation, det: Detection, sees: bool, last_seen: Detection | None,
               out: Decision) -> Phase:
        """One decision while holding (``_decide``), with what it teaches the turn sense: how the
        image heading changed since the previous decision under the jog commanded then (evidence only
        from one grant and one step apart, not across a stall or a missed decision).

        A hand-off asked for between episodes leaves the decision open: ``handoff_answered`` closes
        it (refused: it goes on with the next task, as if no hand-off were due)."""
        prev, self._sense = self._sense, None
        w_before = 0.0
        if sees and prev is not None and prev.epoch == s.lease.epoch and det.t - prev.t <= 1.5 * self.lcfg.actions.dt_s:
            self.turn_sense.observe(prev.heading, det.heading, prev.w, det.t - prev.t, prev.w_before)
            w_before = prev.w
        self._open = (s, det, sees, last_seen, self.rim.steps, w_before)
        self._handing_between_episodes = False
        phase = self._decide(s, det, sees, last_seen, out)
        if phase != Phase.HANDING_OVER or not self._handing_between_episodes:
            self.close()
        return phase

    def handoff_answered(self, ok: bool, out: Decision) -> Phase | None:
        """The bridge's answer to the hand-off the open decision asked for. Refused: the decision
        goes on with the next task (returns the phase that follows); handed over: None."""
        ctx = self._open
        if ctx is None:
            return None if ok else Phase.READY
        phase = None
        if not ok:
            s, det, _, seen, _, _ = ctx
            phase = self._next_task(s, det, seen, out, detour=False)
        self.close()
        return phase

    def close(self) -> None:
        """The end of a decision: a rim turn that did not go on is over; the turn sense remembers
        what was commanded."""
        if self._open is None:
            return
        s, det, sees, _, turn_steps, w_before = self._open
        self._open = None
        if self.rim.steps and self.rim.steps == turn_steps:
            self.rim.reset()
            self.task = None
        if sees:
            self._sense = _Sense(det.heading, self.command[1], s.lease.epoch, det.t, w_before)

    def _decide(self, s: Situation, det: Detection, sees: bool, seen: Detection | None, out: Decision) -> Phase:
        if s.lease.epoch != self._grant_epoch:  # a new grant: this agent's turn starts now
            self._grant_epoch = s.lease.epoch
            self.router.new_grant(self.episode is not None)
        self._unseen = 0 if sees else self._unseen + 1
        goal = self.goal(s)
        self._tell_no_route(s, goal, out)
        ep = self.episode
        if ep is not None and ep.kind == PRACTICE and goal is not None:
            self.abandon("a goal arrived", out)
        elif ep is not None and not tasks.still_wanted(ep.kind, ep.key, s.graph, self.me, goal, self.router.exploring):
            self.abandon("the route changed", out)
        if self.episode is not None:
            return self._episode_step(s, det, sees, seen, out)
        if not sees:
            self._send(out, 0.0, 0.0)
            if seen is not None and self._lost_near(seen) != OCCLUDED:
                return self._let_go(s, "the robot left the view", out)
            if self._unseen >= self.online.occlusion_frames:
                return self._let_go(s, "the robot is not seen any more", out)
            return Phase.READY
        verdict, phase = self._hand_over(s, det, out)
        if verdict in (tasks.HAND, tasks.WAITING):
            self._handing_between_episodes = verdict == tasks.HAND
            return phase
        return self._next_task(s, det, seen, out, detour=verdict == tasks.GAVE_UP)

    def _next_task(self, s: Situation, det: Detection, seen: Detection | None, out: Decision, detour: bool) -> Phase:
        """Choose the task (a rim turn keeps the one it comes before) and begin its episode."""
        q, goal, held = self.learner.q, self.goal(s), self.task
        task = self.router.detour(seen, self.chooser, q) if detour else None
        if task is None and held is not None and (held.kind == DETOUR or (held.kind == PRACTICE and goal is None)):
            task = held
        if task is None:
            task = self.router.choose(s.graph, goal, s.teammates, s.lease.came_from, seen, self.chooser, q)
        if task is None:
            self._send(out, 0.0, 0.0)
            return Phase.READY
        try:
            ep = Episode(self.learner, task.kind, (task.tu, task.tv), task.key, cx=self.cx, cy=self.cy)
            obs = ep.observe(det.u, det.v, det.heading)
        except ValueError as exc:  # a goal or gate next to the tripod: no state exists for it
            return self._bad_target(task, str(exc), out)
        ready = ep.readiness(obs)
        if ready == REACHED:
            return self._over(s, det, ep, SUCCESS, out)
        if ready == WAITING:
            self._send(out, 0.0, 0.0)
            return Phase.READY
        # At the rim heading out the policy loses many robots (bench.rim_turn): turn inwards first.
        turn = self.rim.next(obs.r, obs.phi, self.turn_sense.sign, obs.r_target)
        if turn is not None:
            if self.rim.steps == 1:
                out.event(f"{self.me}: robot at the rim (r {obs.r:.0f} px) heading out (phi {math.degrees(obs.phi):.0f} "
                          f"deg): turning it inwards before the {task.kind} episode", "DEBUG")
            self.task = task
            self._send_action(out, turn)
            return Phase.RIM_TURN
        self.task = None
        self.episode = ep
        self._send_action(out, ep.feed(obs).action)
        out.started = EpisodeStart(task.kind, task.tu, task.tv, det.heading, det.t)
        if task.kind in (GATE, GOAL) and goal is not None:
            where = f"its gate towards {task.key}" if task.kind == GATE else "the goal"
            out.goal_updates.append(GoalUpdate(goal.goal_id, "routing", task.key if task.kind == GATE else None,
                                               f"{self.me} drives to {where}"))
        return Phase.EPISODE

    def _episode_step(self, s: Situation, det: Detection, sees: bool, seen: Detection | None, out: Decision) -> Phase:
        ep = self.episode
        st = ep.feed(ep.observe(det.u, det.v, det.heading) if sees else None, None if sees else self._lost_near(seen))
        if not st.done:  # running; or occluded (no action: hold the robot)
            self._send(out, 0.0, 0.0) if st.action is None else self._send_action(out, st.action)
            return Phase.EPISODE
        self.episode = None
        if st.status == ABANDONED:  # occluded too long
            self._send(out, 0.0, 0.0)
            self._note(ep, ABANDONED, out)
            out.event(f"{self.me}: episode abandoned: robot occluded", "DEBUG")
            return Phase.READY
        return self._over(s, det, ep, st.status, out)

    # --- ends -------------------------------------------------------------------------------------------
    def _over(self, s: Situation, det: Detection, ep: Episode, status: str, out: Decision) -> Phase:
        """An episode ended (or its target was reached before it began): bookkeeping, then what the
        outcome calls for."""
        steps = ep.result.steps if ep.result is not None else 0
        out.event(f"{self.me}: {ep.kind} episode ended: {status} after {steps} steps (target "
                  f"{ep.target[0]:.0f},{ep.target[1]:.0f}; key {ep.key})", "DEBUG")
        if ep.kind == PRACTICE:
            self.chooser.episode_done(ep.key, self.learner.q)
            self.router.practised += 1
        self._note(ep, status, out, counts=True)
        goal = self.goal(s)
        if status in (LEFT_VIEW, HIT_TRIPOD):
            self._send(out, 0.0, 0.0)
            return self._let_go(s, status, out)
        if status == SUCCESS and ep.kind == GOAL:
            self._send(out, 0.0, 0.0)
            if goal is not None:
                self._finish_goal(goal.goal_id, "reached", f"reached in {self.me}'s view", out)
                out.event(f"{self.me}: goal {goal.goal_id} reached")
            return Phase.READY
        if status == SUCCESS and ep.kind == GATE:
            self._send(out, 0.0, 0.0)
            self.router.waited = 0
            return self._hand_over(s, det, out)[1]
        if ep.kind == PRACTICE:
            return self._hand_over(s, det, out)[1]
        return Phase.READY

    def abandon(self, why: str, out: Decision, taught: bool = True) -> None:
        """End the episode without a terminal update. ``taught`` False: whatever it taught went with
        the table it ran on (a new policy replaced it)."""
        ep, self.episode = self.episode, None
        if ep is not None:
            ep.abort()
            self._note(ep, ABANDONED, out, counts=None if taught else False)
            out.event(f"{self.me}: episode abandoned: {why}", "DEBUG")

    def _note(self, ep: Episode, outcome: str, out: Decision, counts: bool | None = None) -> None:
        """``counts``: it counts towards the next saved record (None: if its steps changed the table)."""
        steps = ep.result.steps if ep.result is not None else 0
        mission = ep.key if ep.kind == PRACTICE else -1
        out.episodes.append(EpisodeNote(ep.kind, outcome, steps, ep.explore, int(mission),
                                        bool(ep.started and steps > 0) if counts is None else counts))

    def _let_go(self, s: Situation, why: str, out: Decision) -> Phase:
        self.episode = self.task = None
        self.rim.reset()
        out.request = LeaseOp("release", reason=why)
        out.event(f"{self.me}: released {self.robot}: {why}")
        return Phase.RELEASING

    def _bad_target(self, task: Task, why: str, out: Decision) -> Phase:
        self._send(out, 0.0, 0.0)
        if task.kind == GOAL:
            self._finish_goal(task.key, "failed", why, out)
        else:
            out.event(f"{self.me}: unusable {task.kind} target: {why}", "WARN", kind="target")
        return Phase.READY

    def _tell_no_route(self, s: Situation, goal: Goal | None, out: Decision) -> None:
        """A pending goal without a route: said once per goal and grant (the goal's client prints it)."""
        pending = self.pending_goal(s) if goal is None else None
        if pending is None or self._no_route_told == (pending.goal_id, s.lease.epoch):
            return
        self._no_route_told = (pending.goal_id, s.lease.epoch)
        how = "practises and explores to find them" if self.control.practice else "holds it (practice is off)"
        out.goal_updates.append(GoalUpdate(
            pending.goal_id, "routing", None, f"no route from {self.me} to {pending.agent} yet "
            f"({len(s.graph.edges())} gates known): {self.me} drives {self.robot} as without a goal and {how}"))

    def _finish_goal(self, goal_id: str, state: str, detail: str, out: Decision) -> None:
        self.done_goals.add(goal_id)
        out.finished_goals.append(goal_id)
        out.goal_updates.append(GoalUpdate(goal_id, state, None, detail))

    def _hand_over(self, s: Situation, det: Detection, out: Decision) -> tuple[str | None, Phase]:
        """``Router.hand_over``, carried out: a hand-off request, or the robot held at the gate."""
        goal = self.goal(s)
        fresh, doubted = self.believed(s, det)
        for peer, theirs in sorted(doubted.items()):
            if self.router.would_hand_to(s.graph, det, goal, peer, theirs):
                self.contradictions.note(peer, theirs, det, "handing it over", s.now, out)
        verdict, who = self.router.hand_over(s.graph, det, goal, fresh, s.teammates, s.lease.came_from)
        if verdict == tasks.HAND:
            self.handing = goal.goal_id if goal is not None else None
            out.request = LeaseOp("handoff", who, "route" if goal is not None else "more inner view")
            return verdict, Phase.HANDING_OVER
        if verdict == tasks.WAITING:
            self._send(out, 0.0, 0.0)
            return verdict, Phase.GATE_WAIT
        return verdict, Phase.READY

    # --- helpers ------------------------------------------------------------------------------------------
    def believed(self, s: Situation, det: Detection) -> tuple[dict[str, Detection], dict[str, Detection]]:
        """The peers that see the robot now, as (corroborated by this agent's own sighting ``det``,
        not): only the first may make this agent yield (``tasks.corroborated``)."""
        fresh = tasks.fresh_peers(s.peers, det.t, self.control)
        return tasks.split_corroborated(s.graph, self.me, det, fresh, self.at_gate_px)

    def _lost_near(self, seen: Detection | None) -> str:
        if seen is None:
            return OCCLUDED
        return classify_lost(self.lcfg.state, seen.radius_px, self.online.lost_margin_px)

    def _send(self, out: Decision, v: float, w: float) -> None:
        self.command = (float(v), float(w))
        out.command = self.command

    def _send_action(self, out: Decision, a: int) -> None:
        self._send(out, *self.lcfg.actions.pair(a))

    def forget_motion(self) -> None:
        """What the robot does now is unknown to this agent (another may drive it): no turn-sense
        evidence across it, and a rim turn under way is over."""
        self._sense = None
        self.rim.reset()
        self.task = None

    def use_policy(self, ref: PolicyRef | None, out: Decision) -> None:
        """A new table (restored, adopted, pushed): drive and learn with it from now on. An episode
        under way ends (it learnt on the old table); its next decision begins a new one."""
        if ref is None or ref.generation == self.generation:
            return
        if self.episode is not None:
            self.abandon("a new policy", out, taught=False)
        self.generation = ref.generation
        self.learner = OnlineLearner(ref.q, self.lcfg, self.online, self.seed)
