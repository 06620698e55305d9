"""A small, pure world for the Vision Agent's controller: a floor, ceiling cameras (the camera model
of ``worldmodel.camera``), one robot (``worldmodel.kinematics``), the robot bridge's own lease
authority (``robot_bridge.core.Arbiter``), and one ``agent.controller.Controller`` per camera. No
Zenoh, no threads, no clock: ``FloorSim.frame()`` advances the world by one camera frame and steps
every controller in a fixed order, so a run is a pure function of its seed and script.

Each step of each agent can be written as one line of a trace (``TraceLine``): what the agent saw,
its phase before and after, and what it decided. ``tests/test_controller.py`` compares the traces
of its scenarios with ``tests/data/controller_traces/*.txt``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.config import LearningConfig, preset
from agent.online import live_learning
from agent.control import ControlConfig
from agent.controller import Controller
from agent.handover import OverlapGraph
from agent.online import OnlineConfig
from agent.peers import LeaseTracker
from agent.policy_file import load_policy
from agent.situation import Decision, LeaseOp, Phase, PolicyRef, Situation
from protocol import messages as m
from robot_bridge.config import BridgeConfig
from robot_bridge.core import Arbiter
from robot_bridge.epochs import EpochStore
from worldmodel.camera import project
from worldmodel.kinematics import unicycle_step

POLICY = "tests/data/controller_policy.npz"  # a fixed table: make experiment rewrites docs/first_agent_best.npz


@dataclass
class Camera:
    """A ceiling camera whose foot stands at (x, y) on the floor (metres)."""

    agent: str
    x: float
    y: float
    blind: bool = False  # sees nothing (a covered lens)
    silent: bool = False  # sends no frames at all


@dataclass
class Agent:
    camera: Camera
    controller: Controller
    lease: LeaseTracker
    last: m.Detection | None = None
    seq: int = 0


def pixel(cfg: LearningConfig, cam: Camera, x: float, y: float, psi: float) -> tuple[float, float, float]:
    c = cfg.camera
    u, v, hd = project(x - cam.x, y - cam.y, psi, c.cx, c.cy, c.height_m, c.xi, c.g_px, c.mirrored)
    return float(u), float(v), float(hd)


def floor_point(cfg: LearningConfig, cam: Camera, u: float, v: float) -> tuple[float, float]:
    """The floor point cam sees at pixel (u, v) (the inverse of ``pixel`` for the position)."""
    c = cfg.camera
    r = math.hypot(u - c.cx, v - c.cy)
    rho = float(c.floor_radius(r))
    az = math.atan2(v - c.cy, u - c.cx)
    return cam.x + rho * math.cos(az), cam.y + rho * math.sin(az)


@dataclass
class TraceLine:
    t: float
    agent: str
    saw: str
    before: str
    after: str
    did: list[str] = field(default_factory=list)

    def text(self) -> str:
        did = "; ".join(self.did) if self.did else "-"
        return f"{self.t:6.2f} {self.agent:<4} {self.saw:<39} {self.before:>12} -> {self.after:<12} {did}"


def phase_name(c: Controller) -> str:
    if c.phase == Phase.EPISODE and c.episode is not None:
        return f"episode:{c.episode.kind}"
    return c.phase.value


class FloorSim:
    """Cameras on a floor, one robot, one bridge (the pure ``Arbiter``), a controller per camera.

    Frames come every ``frame_s`` simulated seconds; each frame every agent steps once, in the order
    of ``cameras``. The robot moves under the command the arbiter accepted last (the holder's), as
    the platform does between commands. ``policy``: the table every agent starts with."""

    def __init__(self, cameras: list[Camera], robot: tuple[float, float, float], *, frame_s: float = 0.1,
                 seed: int = 1, policy: np.ndarray | None = None, control: ControlConfig | None = None,
                 online: OnlineConfig | None = None, lcfg: LearningConfig | None = None) -> None:
        self.cfg = lcfg or live_learning(preset("paper"))
        self.control = control or ControlConfig()
        self.online = online or OnlineConfig()
        self.frame_s = frame_s
        self.t = 0.0
        self.pose = list(robot)
        q = load_policy(POLICY, expected_layout=self.cfg.layout_id).q if policy is None else policy
        self.policy = PolicyRef(0, np.array(q, dtype=np.float64))
        self.agents: dict[str, Agent] = {}
        for cam in cameras:
            c = Controller(cam.agent, "r1", self.cfg, self.control, self.online, seed=seed, now=0.0)
            self.agents[cam.agent] = Agent(cam, c, LeaseTracker(cam.agent, "r1", self.control.lease_margin))
        self.arbiter = Arbiter(BridgeConfig(robot="r1"), EpochStore(None, "r1"))
        self.graph = OverlapGraph()
        self._reports: dict[str, tuple] = {}
        self._finished: list[str] = []
        self.goal: m.Goal | None = None
        self.command = (0.0, 0.0)
        self.trace: list[TraceLine] = []
        self.decisions: list[tuple[str, Situation, Decision]] = []
        self.alive = set(self.agents)
        self.lease_heartbeat = True  # the bridge confirms the lease every frame (its heartbeat)

    # --- the world ----------------------------------------------------------------------------------
    def sees(self, a: Agent) -> tuple[float, float, float] | None:
        if a.camera.blind:
            return None
        u, v, hd = pixel(self.cfg, a.camera, *self.pose)
        r = math.hypot(u - self.cfg.camera.cx, v - self.cfg.camera.cy)
        st = self.cfg.state
        return (u, v, hd) if st.r_blind_px < r < st.r_rim_px else None

    def detection(self, a: Agent) -> m.Detection:
        a.seq += 1
        seen = self.sees(a)
        if seen is None:
            return m.Detection(agent=a.camera.agent, robot="r1", seq=a.seq, frame_seq=a.seq, t=self.t, seen=False)
        u, v, hd = seen
        r = math.hypot(u - self.cfg.camera.cx, v - self.cfg.camera.cy)
        return m.Detection(agent=a.camera.agent, robot="r1", seq=a.seq, frame_seq=a.seq, t=self.t, seen=True,
                           u=u, v=v, heading=hd, confidence=0.9, radius_px=r, zone=int(self.cfg.state.zone(r)))

    def add_gate(self, a: str, b: str, x: float, y: float, samples: int = 5) -> None:
        """A gate between a and b at floor point (x, y), as a's gate report would carry it."""
        ca, cb = self.agents[a].camera, self.agents[b].camera
        ua, va, _ = pixel(self.cfg, ca, x, y, 0.0)
        ub, vb, _ = pixel(self.cfg, cb, x, y, 0.0)
        st = self.cfg.state
        za = int(st.zone(math.hypot(ua - 320, va - 240)))
        zb = int(st.zone(math.hypot(ub - 320, vb - 240)))
        gates = {g.peer: g for g in self._reports.get(a, ())}
        gates[b] = m.Gate(peer=b, u=ua, v=va, peer_u=ub, peer_v=vb, zone=za, peer_zone=zb, samples=samples)
        self._reports[a] = tuple(sorted(gates.values(), key=lambda g: g.peer))
        self.graph.update(m.GateReport(agent=a, t=self.t, gates=self._reports[a]))

    def send_goal(self, goal_id: str, agent: str, x: float, y: float) -> None:
        """A goal at floor point (x, y), given in ``agent``'s image."""
        u, v, _ = pixel(self.cfg, self.agents[agent].camera, x, y, 0.0)
        self.goal = m.Goal(robot="r1", goal_id=goal_id, agent=agent, u=round(u, 1), v=round(v, 1), t_wall=0.0)

    def push_policy(self, q: np.ndarray) -> None:
        self.policy = PolicyRef(self.policy.generation + 1, np.array(q, dtype=np.float64))

    # --- one frame -----------------------------------------------------------------------------------
    def _broadcast(self) -> None:
        st = m.LeaseState(robot="r1", epoch=self.arbiter.epoch, holder=self.arbiter.holder, cause="heartbeat",
                          estop=self.arbiter.estop, t_wall=self.t)
        for a in self.agents.values():
            a.lease.on_state(st, self.t, self.alive)

    def frame(self) -> None:
        ev = self.arbiter.tick(self.t)
        if ev is not None or self.lease_heartbeat:
            self._broadcast()
        if self.arbiter.holder is None:
            self.command = (0.0, 0.0)  # the bridge brings the robot to rest when the lease ends
        dets = {name: self.detection(a) for name, a in self.agents.items()}
        for name, a in self.agents.items():
            det = None if a.camera.silent else dets[name]
            peers = {p: d for p, d in dets.items() if p != name and not self.agents[p].camera.silent}
            s = Situation(now=self.t, detection=det, lease=a.lease.view(self.t), goal=self.goal, peers=peers,
                          teammates=frozenset(self.alive - {name}), graph=self.graph.copy(), policy=self.policy)
            before = phase_name(a.controller)
            d = a.controller.step(s)
            self.decisions.append((name, s, d))
            line = TraceLine(self.t, name, _saw(det) + " " + _lease(s.lease), before, "")
            self._carry_out(a, s, d, line)
            line.after = phase_name(a.controller)
            if line.did or line.before != line.after:
                self.trace.append(line)
        self._finish_goals()
        x, y, psi = self.pose
        v, w = self.command
        rob = self.cfg.robot
        self.pose = list(unicycle_step(x, y, psi, v * rob.linear_gain, w * rob.angular_gain, self.frame_s))
        self.t = round(self.t + self.frame_s, 9)

    def _carry_out(self, a: Agent, s: Situation, d: Decision, line: TraceLine) -> None:
        name = a.camera.agent
        c = a.controller
        if d.command is not None:
            cmd = m.Command(robot="r1", agent=name, epoch=max(s.lease.epoch, 1), seq=a.seq, v=d.command[0],
                            w=d.command[1], t_wall=self.t, rx_wall=self.t)
            verdict = self.arbiter.on_command(cmd, self.t, self.t)
            if verdict == "accepted":
                self.command = d.command
            if not d.keep_alive or verdict != "accepted":
                line.did.append(f"cmd {d.command[0]:.2f},{math.degrees(d.command[1]):+.0f}" +
                                ("" if verdict == "accepted" else f" ({verdict})"))
        for u in d.goal_updates:
            line.did.append(f"goal {u.goal_id} {u.state}" + (f" ->{u.next_agent}" if u.next_agent else ""))
        for e in d.events:
            line.did.append(("" if e.level == "INFO" else e.level.lower() + ": ") + _short(e.text, name))
        if d.request is not None:
            req = m.LeaseRequest(robot="r1", agent=name, op=d.request.op,
                                 epoch=0 if d.request.op == "claim" else a.lease.my_epoch,
                                 successor=d.request.successor, reason=d.request.reason)
            rep = self.arbiter.handle(req, self.t, self.alive)
            a.lease.on_reply(req.op, rep, self.t, self.t)
            line.did.append(f"{_req(d.request)}: {'ok' if rep.ok else 'refused'} (epoch {rep.epoch})")
            self._broadcast()
            follow = c.on_lease_reply(d.request, rep.ok, rep.epoch)
            self.decisions.append((name, s, follow))
            for u in follow.goal_updates:
                line.did.append(f"goal {u.goal_id} {u.state}" + (f" ->{u.next_agent}" if u.next_agent else ""))
            for e in follow.events:
                line.did.append(_short(e.text, name))
        self._finished += d.finished_goals

    def _finish_goals(self) -> None:
        for gid in self._finished:
            if self.goal is not None and self.goal.goal_id == gid:
                self.goal = None
        self._finished = []

    def run(self, seconds: float, until=None) -> None:
        """Frames for ``seconds`` of simulated time (bounded), or until ``until(self)`` holds."""
        for _ in range(int(round(seconds / self.frame_s))):
            self.frame()
            if until is not None and until(self):
                return

    def text(self) -> str:
        return "\n".join(line.text() for line in self.trace) + "\n"


def _saw(det: m.Detection | None) -> str:
    if det is None:
        return "no frame"
    if not det.seen:
        return "unseen"
    return f"({det.u:5.1f},{det.v:5.1f}) hd{math.degrees(det.heading):+4.0f} z{det.zone + 1}"


def _lease(lease) -> str:
    if lease.holding:
        return f"held:{lease.epoch}"
    return "free" if lease.free else "busy"


def _req(r: LeaseOp) -> str:
    return r.op + (f" to {r.successor}" if r.successor else "")


def _short(text: str, me: str) -> str:
    return text[len(me) + 2:] if text.startswith(me + ": ") else text


def with_online(sim_kwargs: dict, **changes) -> dict:
    return {**sim_kwargs, "online": replace(OnlineConfig(), **changes)}
