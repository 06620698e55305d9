"""The Vision Agent process: one per camera machine (``odvs-agent run``). Wiring only.

Each camera frame: find the robot in it (``agent.perception``), take what the peers said
(``agent.peers.PeerView.snapshot``), ask the controller what to do (``agent.controller``, pure),
send the command, make the lease request it asks for, publish the detection; every so often the
gate report and the status. The policy (start, join, adoption, saving) is ``agent.policy_keeper``'s;
logs, events, the Rerun view and the status are ``agent.reporting``'s.

Threads and locks:

- the **main thread** runs the frame loop (``tick``). It alone calls the controller, so it alone
  writes the Q-table (the controller's learner). It makes the lease requests (Zenoh queries, bounded
  by ``control.request_timeout_wall_s``).
- **Zenoh callbacks** (detections, gates, liveliness, lease states, goals, goal statuses, policy
  records and policy queries) only decode, check and store, in ``PeerView`` or ``PolicyKeeper``.
- the **policy saver** (``PolicyKeeper.saver_loop``) writes and publishes the agent's own record
  from a copy of the table, so the frame loop never waits for the disk.
- the **view worker** (when Rerun is on) draws; it is handed calls and never blocks the loop.

Two locks, ``PeerView.lock`` (what the peers said and the lease view: the frame loop reads them
through ``PeerView.snapshot`` and the other locked accessors) and ``PolicyKeeper.lock`` (the
records), each held only for a few lines and never together.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import replace

from protocol import keys
from protocol import messages as m
from runtime.clock import ScaledClock
from runtime.session import open_session, sized_payload, wait_for_peers

from .camera_source import Captured, locate_ring, open_source
from .controller import Controller
from .learner import OnlineLearner
from .peers import PeerView
from .perception import Detector
from .policy_keeper import PolicyKeeper
from .reporting import Reporter, agent_status
from .ring_finder import Ring
from .settings import AgentConfig
from .situation import Decision, LeaseOp, Situation

log = logging.getLogger("odvs.agent")


def site_operators(sc) -> frozenset[str] | None:
    """The operator nodes of a site with an ACL (whose word may end any goal), or None without one:
    then any sender that is not a live agent counts as an operator (a plain site trusts everyone)."""
    path = sc.acl_path()
    if path is None:
        return None
    from security.acl import load_acl, role_members
    return role_members(load_acl(path), "operator")


class VisionAgent:
    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.me = cfg.id
        self.lcfg = cfg.learning
        self.clock = ScaledClock(cfg.time_scale)
        self.report = Reporter(cfg.id, cfg.rerun, cfg.rerun_id)
        self.keeper = PolicyKeeper(cfg, self.report.warn, self.report.event)
        self.detector = Detector(cfg.detector)
        self.frames = None  # the camera source, opened with the session
        # The ring centre every image-space quantity is measured from (states, zones, the detector's
        # ring, gates, practice targets, the view): the preset camera's, or measured in the first
        # frames before the agent drives (``[camera] ring = "auto"``, ``use_ring``).
        self.ring: Ring | None = None
        self.cam = self.lcfg.camera
        self._build(self.cam.cx, self.cam.cy, view=cfg.capture.ring == "config")
        # Load the compiled learning kernel now (numba cache), not while a joiner adopts a policy.
        OnlineLearner(self.controller.learner.q, self.lcfg, cfg.online, cfg.seed).begin(self.lcfg.state.per_d)
        self.pubs: dict = {}
        self.started = False
        self.det_seq = 0
        self.cmd_seq = 0
        self.detect_ms = 0.0
        self._last_gates_t = -math.inf

    def _build(self, cx: float, cy: float, view: bool = True) -> None:
        cfg = self.cfg
        self.peers = PeerView(self.me, cfg.robot, cfg.control.lease_margin, cx, cy, cfg.control.goal_memory,
                              operators=site_operators(cfg.zenoh),
                              gate_peer_separation_px=cfg.control.gate_peer_separation_px)
        self.controller = Controller(self.me, cfg.robot, self.lcfg, cfg.control, cfg.online, cfg.seed, cx, cy,
                                     mirrored=self.lcfg.camera.mirrored)
        if view:
            self.report.build_view(self.lcfg, cx, cy, cfg.view)

    @property
    def mode(self) -> str:
        return self.controller.mode if self.started else "starting"

    # --- the camera ----------------------------------------------------------------------------------
    def use_ring(self, ring: Ring) -> None:
        """Measure everything in the image from ``ring``'s centre: the detector's ring (radius: the
        measured rim, at most ``detector.r_rim_px``), states and zones, gates, practice targets and
        the view. Called before any callback or frame loop runs."""
        cfg = self.cfg
        self.ring = self.cam = ring
        self.detector = Detector(replace(cfg.detector, cx=ring.cx, cy=ring.cy,
                                         r_rim_px=min(ring.r, cfg.detector.r_rim_px)))
        self._build(ring.cx, ring.cy)
        self.report.event(f"{self.me}: {ring.describe()}")
        rim = self.lcfg.state.r_rim_px
        if abs(ring.r - rim) > cfg.capture.ring_tolerance_px:
            self.report.event(f"{self.me}: the measured rim ({ring.r:.1f} px) differs from the state layout's rim "
                              f"({rim:.0f} px) by more than camera.ring_tolerance_px = "
                              f"{cfg.capture.ring_tolerance_px:g}: the zones do not fit this camera's ring", "WARN")

    def open_frames(self, session) -> None:
        """Open the camera source ([camera] source) and, with ring = "auto", measure the ring in its
        first frames. A source that cannot be opened or shows no ring raises a ValueError."""
        c = self.cfg.capture
        size = (self.lcfg.camera.width_px, self.lcfg.camera.height_px)
        self.frames = open_source(c, session, self.cfg.camera_id, size=size, clock=self.clock.now)
        if c.kind != "zenoh":
            log.info("%s: camera source %s", self.me, self.frames.describe())
        if c.ring == "auto":
            try:
                self.use_ring(locate_ring(self.frames, c.ring_frames, c.ring_timeout_s))
            except BaseException:
                self.frames.close()
                raise

    # --- the process ---------------------------------------------------------------------------------
    def run(self, stop: threading.Event, on_ready=None) -> int:
        cfg, keeper = self.cfg, self.keeper
        keeper.prepare()  # a joiner's probe child loads the kernel meanwhile
        try:
            return self._run(session_cfg=cfg.zenoh, stop=stop, on_ready=on_ready)
        finally:
            keeper.close()

    def _run(self, session_cfg, stop: threading.Event, on_ready) -> int:
        cfg, keeper = self.cfg, self.keeper
        with open_session(session_cfg) as session:
            keeper.session_open_wall = time.time()
            if cfg.zenoh.connect:
                wait_for_peers(session, 1, 2.0)
            self.open_frames(session)
            if self.ring is not None:
                keeper.session_open_wall = time.time()  # the join (adopted_after_s) starts after measuring the ring
            token = session.liveliness().declare_token(keys.alive_agent(self.me))  # held until exit
            subs = subscribe(session, self)
            keeper.start(session)
            queryable = session.declare_queryable(keys.ALL_POLICIES, keeper.on_query, complete=False)
            self.pubs, policy_pub = publishers(session, self.me, cfg.robot)
            saver_stop = threading.Event()  # set only after the final record is queued
            saver = threading.Thread(target=keeper.saver_loop, args=(policy_pub, saver_stop), name="policy-saver",
                                     daemon=True)
            saver.start()
            self.started = True
            self.publish_status(force=True)
            if on_ready is not None:
                on_ready(self)
            rec = keeper.record
            print(f"odvs-agent {self.me}: ready (camera {cfg.camera_id}, robot {cfg.robot}, policy "
                  f"{keeper.origin} {rec.policy_id[:19] if rec else '-'})", flush=True)
            try:
                while not stop.is_set():
                    self.tick(session)
            finally:
                self._shutdown(session)
                stop.set()
                saver_stop.set()
                saver.join(timeout=10.0)
                queryable.undeclare()
                for sub in subs:
                    sub.undeclare()
                self.frames.close()
                for pub in (*self.pubs.values(), policy_pub):
                    pub.undeclare()
                token.undeclare()
                self.report.close()
        return 0

    def _shutdown(self, session) -> None:
        try:
            lease = self.peers.snapshot(self.clock.now()).lease
            if lease.holding:
                self._send(0.0, 0.0, time.time(), lease.epoch)
                self._request(session, LeaseOp("release", reason="agent stopping"), lease.epoch)
            if self.keeper.record is not None and self.keeper.episodes_since_save > 0:
                self.keeper.save_now(self.controller.learner)
            if self.controller.contradicted:  # every one, also those the rate-limited lines left unsaid
                log.info("%s: contradicted sightings by peer: %s", self.me,
                         ", ".join(f"{p} {n}" for p, n in sorted(self.controller.contradicted.items())))
        except Exception as exc:  # noqa: BLE001 - shutting down: report, keep closing
            log.error("%s: error while stopping: %s", self.me, exc)

    # --- the frame loop ------------------------------------------------------------------------------
    def tick(self, session) -> None:
        cfg = self.cfg
        try:
            frame = self.frames.take(timeout=min(0.05, self.clock.wall(cfg.control.frame_timeout_s)))
        except ValueError as exc:
            self.report.warn("frame", f"{self.me}: {exc}")
            return
        now = self.clock.now()
        self.keeper.apply_pending(between_episodes=self.controller.episode is None)
        if frame is None:
            s = self._situation(now, None)
            self._act(session, self.controller.step(s), time.time(), s.lease.epoch)
            self._periodic(now)
            return
        self.report.frame_t = frame.t
        t0 = time.perf_counter()
        sighting = self.detector.detect(frame.image)
        ms = 1000 * (time.perf_counter() - t0)
        self.detect_ms = 0.9 * self.detect_ms + 0.1 * ms if self.detect_ms else ms
        det = self.detection(frame, sighting)
        s = self._situation(now, det)
        self._act(session, self.controller.step(s), frame.rx_wall, s.lease.epoch)  # first: it is what waits
        self.pubs["det"].put(m.encode(det))
        self.peers.on_own_detection(det)
        if self.report.view is not None:  # after the command and the detection: logging never delays them
            self.report.show("frame", frame.image, det)
            self.report.show("target", *(self.controller.target or (None, 0.0, 0.0)))
        self._periodic(now)

    def _situation(self, now: float, det: m.Detection | None) -> Situation:
        snap = self.peers.snapshot(now)
        return Situation(now=now, detection=det, lease=snap.lease, goal=snap.goal, peers=snap.peers,
                         teammates=snap.teammates, graph=snap.graph, policy=self.keeper.current,
                         replaced=self.peers.take_replaced())

    def detection(self, frame: Captured, s) -> m.Detection:
        self.det_seq += 1
        if not s.seen:
            return m.Detection(agent=self.me, robot=self.cfg.robot, seq=self.det_seq, frame_seq=frame.seq,
                               t=frame.t, seen=False)
        r = math.hypot(s.u - self.cam.cx, s.v - self.cam.cy)
        return m.Detection(agent=self.me, robot=self.cfg.robot, seq=self.det_seq, frame_seq=frame.seq, t=frame.t,
                           seen=True, u=float(s.u), v=float(s.v), heading=float(s.heading),
                           confidence=float(s.confidence), radius_px=float(r), zone=int(self.lcfg.state.zone(r)))

    def _act(self, session, d: Decision, rx_wall: float, epoch: int) -> None:
        """Carry out a decision, in its order: the command (stamped with the epoch of the lease it
        was decided under), then goals, events and episodes, then the lease request (and whatever
        its answer decides)."""
        if d.command is not None:
            self._send(*d.command, rx_wall, epoch)
        for goal_id in d.finished_goals:
            self.peers.finish_goal(goal_id)
        for u in d.goal_updates:
            gs = m.GoalStatus(robot=self.cfg.robot, goal_id=u.goal_id, agent=self.me, state=u.state,
                              next_agent=u.next_agent, t_wall=time.time(), detail=u.detail[:200])
            self.pubs["goal_status"].put(m.encode(gs))
        for e in d.events:
            if e.kind is not None:  # a refusal: counted, logged rate-limited by kind
                self.report.warn(e.kind, e.text)
            else:
                self.report.event(e.text, e.level)
        if d.episodes:
            L = self.controller.learner
            self.keeper.note(d.episodes, L)
            for n in d.episodes:  # one point per ended episode (any outcome) on each learning curve
                self.report.show("episode", L.episodes, L.episode_return, L.success_rate, L.epsilon(n.explore),
                                 n.mission, L.last_td)
        if d.started is not None and self.report.policy_due(d.started.t):
            st = d.started
            self.report.show("policy", self.controller.learner.q.copy(), st.tu, st.tv, st.heading, st.t)
        if d.request is not None:
            rep = self._request(session, d.request, epoch)
            ok = rep is not None and rep.ok
            self._act(session, self.controller.on_lease_reply(d.request, ok, rep.epoch if ok else 0), rx_wall, epoch)

    def _send(self, v: float, w: float, rx_wall: float, epoch: int) -> None:
        self.cmd_seq += 1
        cmd = m.Command(robot=self.cfg.robot, agent=self.me, epoch=max(epoch, 1), seq=self.cmd_seq,
                        v=float(v), w=float(w), t_wall=time.time(), rx_wall=rx_wall)
        self.pubs["cmd"].put(m.encode(cmd))

    def _request(self, session, req: LeaseOp, epoch: int) -> m.LeaseReply | None:
        """One lease request to the robot's bridge (a Zenoh query) under the epoch of this agent's
        grant (a claim carries 0); the reply updates the lease view."""
        msg = m.LeaseRequest(robot=self.cfg.robot, agent=self.me, op=req.op, epoch=0 if req.op == "claim" else epoch,
                             successor=req.successor, reason=req.reason)
        try:
            replies = session.get(keys.lease_request(self.cfg.robot, self.me), payload=m.encode(msg),
                                  timeout=self.cfg.control.request_timeout_wall_s)
            for reply in replies:
                if reply.ok is None:
                    continue
                data, err = sized_payload(reply.ok.payload, m.LeaseReply.MAX_BYTES, "lease reply")
                rep, err = (None, err) if data is None else m.try_decode(m.LeaseReply, data)
                if err is not None:
                    self.report.warn("lease_reply", f"{self.me}: bad lease reply: {err}")
                    continue
                self.peers.on_lease_reply(req.op, rep, self.clock.now(), time.time())
                return rep
        except Exception as exc:  # noqa: BLE001 - a failed query must not stop the agent
            self.report.warn("lease_request", f"{self.me}: lease {req.op} failed: {exc}")
        return None

    # --- every so often ------------------------------------------------------------------------------
    def _periodic(self, now: float) -> None:
        self.keeper.offer_deferred()
        if now - self._last_gates_t >= self.cfg.control.gates_period_s:
            self._last_gates_t = now
            rep = self.peers.gate_report(max(self.report.frame_t, 0.0))
            self.pubs["gates"].put(m.encode(rep))
            self.report.show("gates", rep)
        self.publish_status()

    def publish_status(self, force: bool = False) -> None:
        if self.report.status_due(self.cfg.control.status_period_wall_s, force):
            self.pubs["status"].put(m.encode(agent_status(self, time.time())))


# --- the Zenoh declarations of a running agent ----------------------------------------------------------
def subscribe(session, agent: VisionAgent) -> list:
    """The agent's subscribers: each callback hands the message to the peers' view or the policy
    keeper, which check and store it; a refusal is logged rate-limited, nothing raises. A payload
    larger than its message type's ``MAX_BYTES`` (a policy record: larger than a record of the
    agent's layout can be, ``AgentConfig.max_record_bytes``) is refused before it is copied out of
    Zenoh."""
    import zenoh

    me, robot, peers, keeper, warn = agent.me, agent.cfg.robot, agent.peers, agent.keeper, agent.report.warn
    put = zenoh.SampleKind.PUT

    def checked(kind, cls, handler):
        def callback(sample):
            key = str(sample.key_expr)
            data, why = sized_payload(sample.payload, cls.MAX_BYTES, f"refused a {cls.TYPE} on {key[:100]}")
            if data is not None:
                why = handler(key, data)
            if why is not None:
                warn(kind, f"{me}: {why}")
        return callback

    record_max = agent.cfg.max_record_bytes  # a record of its layout, much smaller than the protocol's 16 MiB

    def on_policy(sample):
        key = str(sample.key_expr)
        data, why = sized_payload(sample.payload, record_max, f"refused a policy record on {key[:100]}")
        if data is None:
            warn("policy", f"{me}: {why}")
            return
        keeper.on_policy(key, data)

    return [
        session.liveliness().declare_subscriber(
            keys.ALL_ALIVE_AGENTS, lambda s: peers.on_alive(str(s.key_expr), s.kind == put), history=True),
        session.declare_subscriber(keys.ALL_DETECTIONS, checked("detection", m.Detection, peers.on_detection)),
        session.declare_subscriber(keys.ALL_GATES, checked("gates", m.GateReport, peers.on_gates)),
        session.declare_subscriber(keys.lease(robot), checked("lease", m.LeaseState,
                                                              lambda k, p: peers.on_lease(p, agent.clock.now()))),
        session.declare_subscriber(keys.goal(robot), checked("goal", m.Goal, lambda k, p: peers.on_goal(p, time.monotonic()))),
        session.declare_subscriber(keys.goal_statuses(robot), checked("goal_status", m.GoalStatus, peers.on_goal_status)),
        session.declare_subscriber(keys.ALL_POLICIES, on_policy),
    ]


def publishers(session, me: str, robot: str):
    """(the frame loop's publishers by name, the policy record's publisher) with their QoS
    (protocol/README.md, "Overview")."""
    import zenoh as z

    drop, block = z.CongestionControl.DROP, z.CongestionControl.BLOCK
    pubs = {
        "det": session.declare_publisher(keys.detection(me), congestion_control=drop, priority=z.Priority.DATA_HIGH,
                                         express=True),
        "cmd": session.declare_publisher(keys.command(robot, me), congestion_control=drop,
                                         priority=z.Priority.REAL_TIME, express=True),
        "gates": session.declare_publisher(keys.gates(me), congestion_control=block, priority=z.Priority.DATA),
        "status": session.declare_publisher(keys.status(me), congestion_control=drop, priority=z.Priority.DATA_LOW),
        "goal_status": session.declare_publisher(keys.goal_status(robot, me), congestion_control=block,
                                                 priority=z.Priority.DATA_HIGH),
    }
    return pubs, session.declare_publisher(keys.policy(me), congestion_control=block, priority=z.Priority.DATA_LOW)
