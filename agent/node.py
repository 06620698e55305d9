"""The Vision Agent process: one per camera machine (``odvs-agent run``).

Reads its camera's frames, finds the robot in them, publishes what it sees, learns where its view
overlaps its peers' (gates), claims control of the robot from the robot's bridge when it is the
preferred agent, drives it with its Q-table towards a goal, a gate or a practice target, learns
online while it drives (SARSA(lambda) on the transitions it observes, LEM by target choice),
hands the robot over along a route of gates, and shares its Q-table as a versioned record. A robot
at the rim of its view heading out is first turned inwards (``agent.online.rim_turn_action``),
where the policy alone loses many (``bench.rim_turn``).

Threads: the main thread runs the frame loop (detection, decisions, commands) and is the only
writer of the Q-table. Zenoh callbacks only decode and store (peers' detections, gates, the lease,
goals, policy records) under one lock. Saving and publishing the agent's own record happens on a
worker thread from a copy of the table, so the control loop never waits for the disk.
"""
from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from protocol import keys
from runtime.ratelimit import RateLimitedLog
from protocol import messages as m
from viewer import recording as rv
from protocol.policy_record import PolicyRecord, encode_record, make_record
from runtime.clock import ScaledClock
from runtime.session import open_session, wait_for_peers

from .handover import GateTracker, OverlapGraph, preferred, should_hand_off
from . import online as ol
from .online import (OnlineLearner, PracticeChooser, TurnSense, classify_lost, observe_image, rim_turn_action,
                     step_outcome)
from .camera_source import Captured, locate_ring, open_source
from .perception import Detector
from .ring_finder import Ring
from .policy_file import PolicyFileError, load_policy
from .policy_store import PolicyStore, candidate_order, load_own, peek_header, save_own
from .view import AgentView, ViewWorker
from .settings import AgentConfig

log = logging.getLogger("odvs.agent")


@dataclass
class Episode:
    kind: str  # practice | gate | goal
    tu: float
    tv: float
    key: Any  # what the target belongs to: mission index, next agent, goal id
    steps: int = 0
    a: int = -1
    occluded: int = 0
    explore: bool = False


class VisionAgent:
    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.me = cfg.id
        self.lcfg = cfg.learning
        self.st = self.lcfg.state
        # The image ring's centre (cx, cy) every image-space quantity is measured from (states, zones,
        # the detector's ring, the view): the preset camera's, or measured (``[camera] ring = "auto"``,
        # ``_use_ring``) in the first frames before the agent drives.
        self.cam = self.lcfg.camera
        self.ring: Ring | None = None  # the measured ring (ring = "auto")
        self.clock = ScaledClock(cfg.time_scale)
        self.lock = threading.RLock()
        self.detector = Detector(cfg.detector)
        self.frames = None  # the camera source, opened with the session
        self.viewer = rv.Viewer(cfg.rerun, cfg.rerun_id, cfg.id)
        self.warn = RateLimitedLog(log, echo=self._warn_event if self.viewer.enabled else None,
                                   totals_label="refused messages by kind")
        for name, url in self.viewer.urls.items():
            print(f"odvs-agent {self.me}: rerun hub {name}: {url}", flush=True)
        # what the agent shows in the recording; None when the viewer is off (nothing is built). With a
        # measured ring it is built once the ring is known (it draws the ring at construction).
        self.view: AgentView | None = None
        self.view_worker: ViewWorker | None = None
        if cfg.capture.ring == "config":
            self._build_view()
        self.tracker = GateTracker(self.me)
        self.graph = OverlapGraph()
        self.store = PolicyStore(self.lcfg.layout_id, verifier=cfg.push_verifier())
        self.alive: set[str] = set()
        # live agents that drive another robot (their own detections name it): a site with several
        # robots; they are never a hand-over partner, a route's step or an exploration target
        self.other_robot: set[str] = set()
        self.peer_dets: dict[str, m.Detection] = {}
        self.lease: m.LeaseState | None = None
        self.lease_rx = -math.inf
        self.lease_s = 1.0
        self.my_epoch = 0
        self.goal: m.Goal | None = None
        self.done_goals: set[str] = set()
        self.pending_adopt: str | None = None
        self.last_claim = -math.inf
        self.cmd_seq = 0
        self.det_seq = 0
        self.current_cmd = (0.0, 0.0)
        self.episode: Episode | None = None
        self.wait_decisions = 0
        self.unseen_decisions = 0
        self.detour = False
        self.came_from: str | None = None  # the agent that handed the robot to this one
        self.explore_to: str | None = None  # exploring: the neighbour this agent takes the robot to
        self.practice_since_grant = 0
        self._grant_epoch = -1
        # the rim turn before an episode (OnlineConfig.rim_turn_*), and which way the image turns
        self.turn_sense = TurnSense(-1 if self.cam.mirrored else 1, cfg.online.turn_sense_evidence_rad)
        # (image heading, w commanded, lease epoch, frame time, w of the decision before) at the last decision
        self._sense_prev: tuple[float, float, int, float, float] | None = None
        self.rim_turn_steps = 0  # decisions of the rim turn now under way
        self._turn_task: tuple | None = None  # the task the rim turn comes before (``_task`` has side effects)
        self._turn_action = 0  # the action of the rim turn under way
        self.rim_turns = 0  # rim turns begun
        self.next_decision_t = -math.inf
        self.last_frame_t = -math.inf
        self.last_frame_clock = self.clock.now()
        self.last_seen: m.Detection | None = None
        self.detect_ms = 0.0
        self.mode = "starting"
        self.handovers = 0
        self.adopted_after_s = -1.0
        self.session_open_wall = time.time()
        # policy: the table, the record it is published as, and its lineage
        self.q: np.ndarray = np.zeros((self.st.n_states, self.lcfg.actions.n))
        self.record: PolicyRecord | None = None
        self.policy_origin: str | None = None
        self.episodes_since_save = 0
        self.learner: OnlineLearner | None = None
        self.chooser = PracticeChooser(self.lcfg, cfg.online, cfg.seed)
        # Load the compiled learning kernel now (numba cache), not while a joiner adopts a policy.
        OnlineLearner(self.q, self.lcfg, cfg.online, cfg.seed).begin(self.st.per_d)
        self._saver: queue.Queue = queue.Queue(maxsize=1)
        self._deferred: list[tuple[str, bytes]] = []
        self._last_gates_t = -math.inf
        self._last_status_wall = 0.0

    # ==================================================================== the image ring
    def _build_view(self) -> None:
        if self.viewer.enabled:
            self.view = AgentView(self.viewer, self.me, self.lcfg, self.cam.cx, self.cam.cy, self.cfg.view)
            self.view_worker = ViewWorker(self.view, on_error=self._view_failed)

    def _use_ring(self, ring: Ring) -> None:
        """Measure everything in the image from ``ring``'s centre: states and zones, the detector's ring
        (radius: the measured rim, at most the configured ``detector.r_rim_px``), practice targets, gate
        depths and the view. Called before any callback or frame loop runs."""
        cfg = self.cfg
        self.ring = ring
        self.cam = ring
        self.detector = Detector(replace(cfg.detector, cx=ring.cx, cy=ring.cy,
                                         r_rim_px=min(ring.r, cfg.detector.r_rim_px)))
        self.tracker = GateTracker(self.me, cx=ring.cx, cy=ring.cy)
        self.chooser = PracticeChooser(self.lcfg, cfg.online, cfg.seed, ring.cx, ring.cy)
        self._build_view()
        self._event("%s: %s", self.me, ring.describe())
        rim = self.st.r_rim_px
        if abs(ring.r - rim) > cfg.capture.ring_tolerance_px:
            self._event("%s: the measured rim (%.1f px) differs from the state layout's rim (%.0f px) by more than "
                        "camera.ring_tolerance_px = %g: the zones do not fit this camera's ring", self.me, ring.r,
                        rim, cfg.capture.ring_tolerance_px, level="WARN")

    def _open_frames(self, session) -> None:
        """Open the camera source ([camera] source) and, with ring = "auto", measure the ring in its
        first frames. A source that cannot be opened or shows no ring raises a ValueError."""
        c = self.cfg.capture
        size = (self.lcfg.camera.width_px, self.lcfg.camera.height_px)
        self.frames = open_source(c, session, self.cfg.camera_id, size=size, clock=self.clock.now)
        if c.kind != "zenoh":
            log.info("%s: camera source %s", self.me, self.frames.describe())
        if c.ring == "auto":
            try:
                self._use_ring(locate_ring(self.frames, c.ring_frames, c.ring_timeout_s))
            except BaseException:
                self.frames.close()
                raise

    # ==================================================================== policy: start, adopt, save
    def _own_record(self, q: np.ndarray, *, parent: PolicyRecord | None, version: int, episodes: int,
                    success: float | None, tests: int | None, notes: dict | None = None) -> PolicyRecord:
        lineage = () if parent is None else parent.lineage + (parent.policy_id,)
        prior = 0 if parent is None else parent.episodes_total
        return self._record(q, None if parent is None else parent.policy_id, lineage, prior, version=version,
                            episodes=episodes, success=success, tests=tests, notes=notes)

    def _record(self, q: np.ndarray, parent_id: str | None, lineage: tuple[str, ...], prior: int, *, version: int,
                episodes: int, success: float | None, tests: int | None, notes: dict | None = None) -> PolicyRecord:
        return make_record(q, self.lcfg.layout_id, parent=parent_id,
                           lineage=lineage, episodes=episodes, episodes_total=prior + episodes,
                           success=success, success_tests=tests, preset=self.lcfg.name, agent=self.me,
                           version=version, notes=notes or {})

    def _start_policy(self, session) -> None:
        cfg = self.cfg
        own = load_own(cfg.own_policy_path, self.lcfg.layout_id)  # a corrupt file raises: never overwrite it
        if own is not None:
            self._use(own, origin="restored")
            log.info("%s: restored its table from %s (v%d, %s)", self.me, cfg.own_policy_path, own.version,
                     own.policy_id[:19])
            return
        if cfg.policy:
            src = load_policy(cfg.policy, expected_layout=self.lcfg.layout_id)
            rec = self._own_record(src.q, parent=src, version=1, episodes=0, success=src.success,
                                   tests=src.success_tests, notes={"success_source": "parent evaluation"})
            self._use(rec, origin=f"file:{Path(cfg.policy).name}"[:80])
            log.info("%s: starts from policy file %s (%s)", self.me, cfg.policy, src.policy_id[:19])
            return
        if cfg.adopt != "none":
            cands = self._collect_records(session)
            # Verify the best-looking record first and adopt it; the other replicas are verified
            # and stored afterwards, a few per frame (so adoption does not wait for all of them).
            ordered = candidate_order(cands, cfg.adopt)
            while ordered:
                origin, data = ordered.pop(0)
                with self.lock:
                    ok, why = self._offer(origin, data)
                if not ok and why != "duplicate":
                    if not why.startswith("stale"):
                        self.warn.warn("policy", f"{self.me}: {why}")
                    continue
                held = self.store.choose(cfg.adopt, exclude=self.me)
                if held is not None:
                    self._adopt(held.origin, held.record, join=True)
                    self._deferred = ordered
                    return
            self._deferred = ordered
        rec = self._own_record(self.q, parent=None, version=1, episodes=0, success=None, tests=None)
        self._use(rec, origin="zero")
        log.info("%s: no policy available: starts from zero knowledge", self.me)

    def _collect_records(self, session) -> list[tuple[str, bytes]]:
        """Ask every peer for the records it holds: (origin, wire bytes) of every reply, unverified.
        Gossip links this session to the peers a few ms after the first link, so a query that finds
        nobody is repeated until one answers or ``adopt_wait_wall_s`` has passed; then one more
        round collects the stragglers. A query ends when every peer it reached has answered, or
        after ``adopt_query_timeout_wall_s``. Identical replicas are kept once."""
        deadline = time.monotonic() + self.cfg.adopt_wait_wall_s
        timeout = self.cfg.adopt_query_timeout_wall_s
        seen: dict[tuple[str, bytes], None] = {}
        while True:
            got = self._query_records(session, timeout, seen)
            if time.monotonic() >= deadline:
                break
            if got:
                self._query_records(session, timeout, seen)
                break
            time.sleep(0.005)
        return list(seen)

    def _query_records(self, session, timeout: float, into: dict) -> int:
        import zenoh
        replies = session.get(keys.ALL_POLICIES, target=zenoh.QueryTarget.ALL,
                              consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
        n = 0
        for reply in replies:
            if reply.ok is None:
                continue
            origin = keys.origin_of_policy_key(str(reply.ok.key_expr))
            if origin is None or origin == self.me:
                continue
            n += 1
            into.setdefault((origin, reply.ok.payload.to_bytes()), None)
        return n

    def _offer_deferred(self) -> None:
        """Verify and store one of the replicas collected at the join (they are re-served later)."""
        if not self._deferred:
            return
        origin, data = self._deferred.pop(0)
        with self.lock:
            ok, why = self._offer(origin, data)
        if not ok and why != "duplicate" and not why.startswith("stale"):
            self.warn.warn("policy", f"{self.me}: {why}")

    def _adopt(self, origin: str, src: PolicyRecord, join: bool) -> None:
        """Adopt ``src``. ``join``: as part of joining (at start, or a zero-knowledge agent taking a
        record that came later), which is what ``adopted_after_s`` measures; else a push while running."""
        version = 1 if self.record is None else self.record.version + 1
        rec = self._own_record(src.q, parent=src, version=version, episodes=0, success=None, tests=None,
                               notes={"adopted_from": origin})
        self._use(rec, origin=origin)
        if not join:
            self._event("%s: adopted the pushed policy %s (%s, success %s)", self.me, origin, src.policy_id[:19],
                        src.success)
            return
        if self.adopted_after_s < 0:  # the join
            self.adopted_after_s = time.time() - self.session_open_wall
        self._event("%s: adopted %s's policy %s (success %s) %.0f ms after its session opened", self.me, origin,
                    src.policy_id[:19], src.success, 1000 * self.adopted_after_s)

    def _use(self, rec: PolicyRecord, origin: str) -> None:
        """Drive and learn with ``rec``'s table from now on; its later versions keep its parent and
        lineage, and count episodes on top of what the ancestors had."""
        self.q = np.array(rec.q, dtype=np.float64, copy=True)
        self.record = rec
        self.policy_origin = origin
        self.learner = OnlineLearner(self.q, self.lcfg, self.cfg.online, self.cfg.seed)
        self.episode = None
        self.episodes_since_save = 0
        # Encoding (zlib), writing and publishing take tens of ms: the saver thread does them.
        self._queue_save(rec)

    def _snapshot_record(self) -> PolicyRecord:
        """A new version of the agent's own record from the live table."""
        assert self.record is not None and self.learner is not None
        L = self.learner
        own_episodes = self.record.episodes + self.episodes_since_save
        window = L.stats()["window"]
        success = L.success_rate if window else self.record.success
        tests = window if window else self.record.success_tests
        notes = dict(self.record.notes)
        if window:
            notes["success_source"] = "online moving window"
        rec = self.record
        return self._record(L.q.copy(), rec.parent, rec.lineage, rec.episodes_total - rec.episodes,
                            version=rec.version + 1, episodes=own_episodes, success=success, tests=tests,
                            notes=notes)

    def _queue_save(self, rec: PolicyRecord) -> None:
        try:
            self._saver.put_nowait(rec)
        except queue.Full:  # a save is running: replace the waiting one by this newer version
            try:
                self._saver.get_nowait()
            except queue.Empty:
                pass
            self._saver.put_nowait(rec)

    def _saver_loop(self, session, stop: threading.Event) -> None:
        pub = session.declare_publisher(keys.policy(self.me), congestion_control=_zenoh().CongestionControl.BLOCK,
                                        priority=_zenoh().Priority.DATA_LOW)
        try:
            while not (stop.is_set() and self._saver.empty()):
                try:
                    rec = self._saver.get(timeout=0.1)
                except queue.Empty:
                    continue
                try:
                    save_own(self.cfg.own_policy_path, rec)
                except (OSError, PolicyFileError) as exc:
                    log.error("%s: could not store its table at %s: %s", self.me, self.cfg.own_policy_path, exc)
                wire = encode_record(rec)
                with self.lock:
                    self.store.offer_record(self.me, rec, wire)
                    held = self.store.get(self.me)
                if held is not None:
                    pub.put(held.wire)
        finally:
            pub.undeclare()

    # ==================================================================== callbacks (decode + store)
    def _on_alive(self, sample) -> None:
        agent = keys.agent_of_alive_key(str(sample.key_expr))
        if agent is None or agent == self.me:
            return
        with self.lock:
            if sample.kind == _zenoh().SampleKind.PUT:
                self.alive.add(agent)
            else:
                self.alive.discard(agent)
                self.other_robot.discard(agent)
                self.graph.forget(agent)
                self.tracker.forget(agent)
                self.peer_dets.pop(agent, None)

    def _on_detection(self, sample) -> None:
        det, err = m.try_decode(m.Detection, sample.payload.to_bytes())
        if err is not None:
            self.warn.warn("detection", f"{self.me}: refused a detection on {sample.key_expr}: {err}")
            return
        key_agent = keys.agent_of_key(str(sample.key_expr))
        if key_agent == self.me:
            return  # its own detection (it keeps its own locally), or a forgery of it: ignored
        if key_agent == det.agent and det.robot != self.cfg.robot:
            with self.lock:
                self.other_robot.add(det.agent)  # a peer of another robot: normal traffic, not ours
            return
        if key_agent != det.agent:
            self.warn.warn("detection", f"{self.me}: refused a detection on {sample.key_expr}: "
                                        f"it names agent {det.agent}")
            return
        with self.lock:
            self.other_robot.discard(det.agent)
            self.peer_dets[det.agent] = det
            self.tracker.on_peer(det)

    def _on_gates(self, sample) -> None:
        rep, err = m.try_decode(m.GateReport, sample.payload.to_bytes())
        if err is not None or keys.agent_of_key(str(sample.key_expr)) != rep.agent:
            self.warn.warn("gates", f"{self.me}: refused a gate report on {sample.key_expr}: {err or 'sender mismatch'}")
            return
        if rep.agent == self.me:
            return  # its own report (applied locally when made), or a forgery of it: ignored
        with self.lock:
            self.graph.update(rep)

    def _on_lease(self, sample) -> None:
        st, err = m.try_decode(m.LeaseState, sample.payload.to_bytes())
        if err is not None or st.robot != self.cfg.robot:
            self.warn.warn("lease", f"{self.me}: refused a lease state: {err or 'other robot ' + st.robot}")
            return
        now = self.clock.now()
        with self.lock:
            if st.holder is not None and st.holder != self.me and st.holder not in self.alive:
                # The bridge grants only to agents with a liveliness token: a holder nobody sees is
                # a forgery (or a state about an agent that has already left).
                self.warn.warn("lease", f"{self.me}: refused a lease state naming holder {st.holder}, "
                                        f"which has no liveliness token")
                return
            if self.lease is not None and st.epoch < self.lease.epoch and now - self.lease_rx <= self.lease_s:
                # An older state arriving late. Only while the newer one is recent: a (forged)
                # future epoch stops being the floor after one lease_s without confirmation, so one
                # bad message cannot make this agent deaf to its bridge for good.
                return
            if st.holder == self.me and self.lease is not None and self.lease.holder not in (None, self.me):
                self.came_from = self.lease.holder  # handed over by that agent
            self.lease = st
            self.lease_rx = now
            if st.holder == self.me:
                self.my_epoch = st.epoch

    def _on_goal(self, sample) -> None:
        goal, err = m.try_decode(m.Goal, sample.payload.to_bytes())
        if err is not None or goal.robot != self.cfg.robot:
            self.warn.warn("goal", f"{self.me}: refused a goal: {err or 'other robot'}")
            return
        with self.lock:
            if goal.goal_id not in self.done_goals:
                self.goal = goal

    def _on_goal_status(self, sample) -> None:
        gs, err = m.try_decode(m.GoalStatus, sample.payload.to_bytes())
        where = keys.of_goal_status_key(str(sample.key_expr))
        if err is None and gs.robot != self.cfg.robot:
            err = f"other robot {gs.robot}"
        elif err is None and where != (gs.robot, gs.agent):  # (None: not a goal_status/<sender> key)
            # the ACL lets only <sender> write .../goal_status/<sender>: the payload must name it
            err = f"it names {gs.robot}/{gs.agent} but came on {str(sample.key_expr)[:100]}"
        if err is not None:
            self.warn.warn("goal_status", f"{self.me}: refused a goal status: {err}")
            return
        if gs.state in ("reached", "failed", "unreachable"):
            with self.lock:
                self.done_goals.add(gs.goal_id)
                if self.goal is not None and self.goal.goal_id == gs.goal_id:
                    self.goal = None

    def _origin_mismatch(self, origin: str, data: bytes) -> str | None:
        """Why a wire record cannot belong to ``origin`` (None: it may). An agent's record names
        that agent (``agent``); a pushed record's origin is derived from its ``policy_id``. Both
        fields are covered by the digest, so checking the peeked (unverified) header here and
        verifying the whole record in ``PolicyStore.offer`` afterwards is sound."""
        header = peek_header(data)
        if header is None:
            return None  # not even a map: offer() names the problem
        if origin.startswith("pushed-"):
            try:
                if keys.pushed_origin(header.get("policy_id")) == origin:
                    return None
            except keys.BadIdError:
                return None  # a bad policy_id: offer() names the problem
            return f"refused record on odvs/policy/{origin}: its policy_id does not give that origin"
        if header.get("agent") != origin:
            shown = repr(header.get("agent"))[:70]
            return f"refused record on odvs/policy/{origin}: it was made by agent {shown}"
        return None

    def _offer(self, origin: str, data: bytes, authoritative: bool = False) -> tuple[bool, str]:
        """(Under the lock.) ``store.offer`` after the origin check (a valid record replayed
        under another origin's key is refused and counted like any bad record). ``authoritative``:
        a put on the origin's own key (``_on_policy``), not a reply relayed by another agent."""
        why = self._origin_mismatch(origin, data)
        if why is not None:
            return False, why
        return self.store.offer(origin, data, authoritative=authoritative)

    def _on_policy(self, sample) -> None:
        origin = keys.origin_of_policy_key(str(sample.key_expr))
        if origin is None:
            self.warn.warn("policy", f"{self.me}: refused a record on {str(sample.key_expr)[:100]}: not a policy key")
            return
        if origin == self.me:
            return  # its own record (held locally), or a forgery of it: ignored
        with self.lock:
            ok, why = self._offer(origin, sample.payload.to_bytes(), authoritative=True)
            if not ok:
                if why != "duplicate":
                    self.warn.warn("policy", f"{self.me}: {why}")
                return
            log.info("%s: %s", self.me, why)
            if origin.startswith("pushed-") and self.cfg.accept_pushed:
                self.pending_adopt = origin
            elif self.policy_origin == "zero" and self.learner is not None and \
                    self.learner.episodes < self.cfg.adopt_until_episodes and self.cfg.adopt != "none":
                self.pending_adopt = origin

    def _on_policy_query(self, query) -> None:
        with query:
            with self.lock:
                held = list(self.store.held().values())
            import zenoh
            for h in held:
                key = keys.policy(h.origin)
                if zenoh.KeyExpr(key).intersects(query.key_expr):
                    query.reply(key, h.wire)

    # ==================================================================== lease
    def _holding(self, now: float) -> bool:
        with self.lock:
            st = self.lease
            return (st is not None and st.holder == self.me and st.epoch == self.my_epoch and not st.estop
                    and now - self.lease_rx <= self.cfg.control.lease_margin * self.lease_s)

    def _request(self, session, op: str, successor: str | None = None, reason: str = "") -> m.LeaseReply | None:
        req = m.LeaseRequest(robot=self.cfg.robot, agent=self.me, op=op, epoch=self.my_epoch if op != "claim" else 0,
                             successor=successor, reason=reason)
        try:
            replies = session.get(keys.lease_request(self.cfg.robot, self.me), payload=m.encode(req),
                                  timeout=self.cfg.control.request_timeout_wall_s)
            for reply in replies:
                if reply.ok is None:
                    continue
                rep, err = m.try_decode(m.LeaseReply, reply.ok.payload.to_bytes())
                if err is not None:
                    self.warn.warn("lease_reply", f"{self.me}: bad lease reply: {err}")
                    continue
                with self.lock:
                    self.lease_s = rep.lease_s or self.lease_s
                    if rep.ok and rep.robot == self.cfg.robot:
                        # the lease after this agent's own request, straight from the bridge: after a
                        # hand-off or a release this agent knows at once that it no longer holds
                        # (the lease state that says so may be late, or refused while the
                        # successor's token has not reached this agent yet)
                        if rep.holder == self.me:
                            self.my_epoch = rep.epoch
                        self.lease = m.LeaseState(robot=self.cfg.robot, epoch=rep.epoch, holder=rep.holder,
                                                  cause=op if op in ("claim", "handoff", "release") else "heartbeat",
                                                  estop=False, t_wall=time.time())
                        self.lease_rx = self.clock.now()
                return rep
        except Exception as exc:  # noqa: BLE001 - a failed query must not stop the agent
            self.warn.warn("lease_request", f"{self.me}: lease {op} failed: {exc}")
        return None

    # ==================================================================== the frame loop
    def run(self, stop: threading.Event, on_ready=None) -> int:
        z = _zenoh()
        cfg = self.cfg
        with open_session(cfg.zenoh) as session:
            self.session_open_wall = time.time()
            if cfg.zenoh.connect:
                wait_for_peers(session, 1, 2.0)
            self._open_frames(session)
            if self.ring is not None:
                self.session_open_wall = time.time()  # the join (adopted_after_s) starts after measuring the ring
            token = session.liveliness().declare_token(keys.alive_agent(self.me))  # held until exit
            subs = [
                session.liveliness().declare_subscriber(keys.ALL_ALIVE_AGENTS, self._on_alive, history=True),
                session.declare_subscriber(keys.ALL_DETECTIONS, self._on_detection),
                session.declare_subscriber(keys.ALL_GATES, self._on_gates),
                session.declare_subscriber(keys.lease(cfg.robot), self._on_lease),
                session.declare_subscriber(keys.goal(cfg.robot), self._on_goal),
                session.declare_subscriber(keys.goal_statuses(cfg.robot), self._on_goal_status),
                session.declare_subscriber(keys.ALL_POLICIES, self._on_policy),
            ]
            self._start_policy(session)
            queryable = session.declare_queryable(keys.ALL_POLICIES, self._on_policy_query, complete=False)
            pubs = {
                "det": session.declare_publisher(keys.detection(self.me), congestion_control=z.CongestionControl.DROP,
                                                 priority=z.Priority.DATA_HIGH, express=True),
                "cmd": session.declare_publisher(keys.command(cfg.robot, self.me), congestion_control=z.CongestionControl.DROP,
                                                 priority=z.Priority.REAL_TIME, express=True),
                "gates": session.declare_publisher(keys.gates(self.me), congestion_control=z.CongestionControl.BLOCK,
                                                   priority=z.Priority.DATA),
                "status": session.declare_publisher(keys.status(self.me), congestion_control=z.CongestionControl.DROP,
                                                    priority=z.Priority.DATA_LOW),
                "goal_status": session.declare_publisher(keys.goal_status(cfg.robot, self.me),
                                                         congestion_control=z.CongestionControl.BLOCK,
                                                         priority=z.Priority.DATA_HIGH),
            }
            self.pubs = pubs
            self.session = session
            saver_stop = threading.Event()  # set only after the final record is queued
            saver = threading.Thread(target=self._saver_loop, args=(session, saver_stop), name="policy-saver",
                                     daemon=True)
            saver.start()
            self.mode = "idle"
            self._publish_status(force=True)
            if on_ready is not None:
                on_ready(self)
            print(f"odvs-agent {self.me}: ready (camera {cfg.camera_id}, robot {cfg.robot}, policy "
                  f"{self.policy_origin} {self.record.policy_id[:19] if self.record else '-'})", flush=True)
            try:
                while not stop.is_set():
                    self._tick(session)
            finally:
                self._shutdown(session)
                self.warn.flush()  # the suppressed refusals and the counts by kind, once
                stop.set()
                saver_stop.set()
                saver.join(timeout=10.0)
                queryable.undeclare()
                for sub in subs:
                    sub.undeclare()
                self.frames.close()
                for pub in pubs.values():
                    pub.undeclare()
                token.undeclare()
                if self.view_worker is not None:
                    self.view_worker.close()
                self.viewer.close()
        return 0

    def _tick(self, session) -> None:
        cfg = self.cfg
        try:
            frame = self.frames.take(timeout=min(0.05, self.clock.wall(cfg.control.frame_timeout_s)))
        except ValueError as exc:
            self.warn.warn("frame", f"{self.me}: {exc}")
            return
        now = self.clock.now()
        if self.pending_adopt is not None and (self.episode is None or self.pending_adopt.startswith("pushed-")):
            with self.lock:
                origin, self.pending_adopt = self.pending_adopt, None
                held = self.store.get(origin)
            if held is not None:
                self._adopt(origin, held.record, join=self.adopted_after_s < 0 and self.policy_origin == "zero")
        if frame is None:
            if now - self.last_frame_clock > cfg.control.frame_timeout_s:
                self._camera_gone(session, now)
            self._periodic(now)
            return
        rx_wall = frame.rx_wall
        self.last_frame_clock = now
        self.last_frame_t = frame.t
        t0 = time.perf_counter()
        seen = self.detector.detect(frame.image)
        self.detect_ms = 0.9 * self.detect_ms + 0.1 * 1000 * (time.perf_counter() - t0) if self.detect_ms else \
            1000 * (time.perf_counter() - t0)
        det = self._detection(frame, seen)
        if det.seen and det.confidence >= cfg.control.min_confidence:
            self.last_seen = det
        self._control(session, frame, det, rx_wall, now)  # the command first: it is what waits
        self.pubs["det"].put(m.encode(det))
        with self.lock:
            self.tracker.on_own(det)
        if self.view is not None:  # after the command and the detection: logging never delays them
            self._show("frame", frame.image, det)
            ep = self.episode
            self._show("target", ep.kind if ep else None, ep.tu if ep else 0.0, ep.tv if ep else 0.0)
        self._periodic(now)

    def _detection(self, frame: Captured, s) -> m.Detection:
        self.det_seq += 1
        if not s.seen:
            return m.Detection(agent=self.me, robot=self.cfg.robot, seq=self.det_seq, frame_seq=frame.seq,
                               t=frame.t, seen=False)
        r = math.hypot(s.u - self.cam.cx, s.v - self.cam.cy)
        return m.Detection(agent=self.me, robot=self.cfg.robot, seq=self.det_seq, frame_seq=frame.seq, t=frame.t,
                           seen=True, u=float(s.u), v=float(s.v), heading=float(s.heading),
                           confidence=float(s.confidence), radius_px=float(r), zone=int(self.st.zone(r)))

    def _event(self, text: str, *args, level: str = "INFO") -> None:
        """An event worth a log line and a line in the recording (claims, hand-overs, adoptions)."""
        message = text % args if args else text
        log.log(logging.WARNING if level == "WARN" else logging.INFO, "%s", message)
        if self.viewer.enabled:
            self._warn_event(message, level)

    def _warn_event(self, line: str, level: str = "WARN") -> None:
        """An event line in the recording: the agent's events, and each refusal the rate-limited log
        printed (bad message, refused record). May run on a Zenoh callback thread: Rerun's time is
        per thread, so it is set here."""
        try:
            self.viewer.time(self.last_frame_t if self.last_frame_t > -math.inf else None)
            self.viewer.text(rv.events(self.me), line, level=level)
        except Exception:  # noqa: BLE001 - the viewer must never take the agent down
            log.debug("%s: rerun logging failed", self.me, exc_info=True)

    def _show(self, what: str, *args) -> None:
        """Hand one AgentView call to the view thread (never blocks; dropped when it lags)."""
        self.view_worker.submit(what, *args)

    def _view_failed(self, what: str, exc: Exception) -> None:
        """A failed AgentView call: logged (rate-limited), never raised. What the viewer shows must
        not stop the robot's controller."""
        self.warn.warn("viewer", f"{self.me}: rerun logging failed in {what}: {exc!r}")

    def _periodic(self, now: float) -> None:
        self._offer_deferred()
        if now - self._last_gates_t >= self.cfg.control.gates_period_s:
            self._last_gates_t = now
            with self.lock:
                rep = self.tracker.report(max(self.last_frame_t, 0.0))
                self.graph.update(rep)
            self.pubs["gates"].put(m.encode(rep))
            if self.view is not None:
                self._show("gates", rep)
        self._publish_status()

    def _publish_status(self, force: bool = False) -> None:
        wall = time.time()
        if not force and wall - self._last_status_wall < self.cfg.control.status_period_wall_s:
            return
        self._last_status_wall = wall
        L = self.learner
        holding = self._holding(self.clock.now())
        with self.lock:
            peers = len(self._teammates())
            gates = len(self.graph.edges())
            goal_id = self.goal.goal_id if self.goal else None
        mission = self.chooser.state().get("mission", -1) if self.chooser else -1
        st = m.AgentStatus(
            agent=self.me, robot=self.cfg.robot, t_wall=wall, mode=self.mode,
            sees_robot=bool(self.last_seen is not None and self.last_seen.t >= self.last_frame_t - 0.3),
            holder=holding, epoch=self.my_epoch if holding else 0,
            policy_id=self.record.policy_id if self.record else None,
            policy_version=self.record.version if self.record else 0, policy_origin=self.policy_origin,
            episodes=L.episodes if L else 0, success_window=float(L.success_rate) if L else 0.0,
            mission=int(mission if mission is not None else -1), frames=self.frames.received if self.frames else 0,
            frames_dropped=self.frames.dropped if self.frames else 0, detect_ms=float(self.detect_ms), peers=peers, gates=gates,
            rejected=self.warn.total, adopted_after_s=float(self.adopted_after_s), goal_id=goal_id)
        self.pubs["status"].put(m.encode(st))

    # ==================================================================== control
    def _send(self, v: float, w: float, rx_wall: float) -> None:
        self.cmd_seq += 1
        self.current_cmd = (v, w)
        cmd = m.Command(robot=self.cfg.robot, agent=self.me, epoch=max(self.my_epoch, 1), seq=self.cmd_seq,
                        v=float(v), w=float(w), t_wall=time.time(), rx_wall=rx_wall)
        self.pubs["cmd"].put(m.encode(cmd))

    def _send_action(self, a: int, rx_wall: float) -> None:
        v, w = self.lcfg.actions.pair(a)
        self._send(v, w, rx_wall)

    def _fresh_peers(self, t: float) -> dict[str, m.Detection]:
        c = self.cfg.control
        with self.lock:
            # |t - d.t|: a detection stamped in the future (a forgery, or a clock far off) is not fresh
            return {a: d for a, d in self.peer_dets.items()
                    if a in self.alive and d.seen and d.confidence >= c.min_confidence and abs(t - d.t) <= c.fresh_s}

    def _route(self, src: str, goal: m.Goal | None) -> list[str] | None:
        if goal is None:
            return None
        with self.lock:
            return self.graph.route(src, goal.agent)

    def _control(self, session, frame: Captured, det: m.Detection, rx_wall: float, now: float) -> None:
        c = self.cfg.control
        if not self._holding(now):
            self._sense_prev = None  # another agent's commands may move the robot now
            self.rim_turn_steps, self._turn_task = 0, None
            if self.episode is not None:
                self._abandon("lease lost")
            if self.mode not in ("starting",):
                self.mode = "idle" if det.seen else "lost"
            if det.seen and det.confidence >= c.min_confidence:
                self._maybe_claim(session, det, now)
            return
        # holder: keep the command alive between decisions, decide on control-step boundaries
        dt = self.lcfg.actions.dt_s
        if frame.t + 1e-9 < self.next_decision_t:
            self._send(*self.current_cmd, rx_wall)
            return
        # Keep the 0.5 s grid, but never less than half a step ahead (after missed frames).
        self.next_decision_t = frame.t + dt if self.next_decision_t == -math.inf else \
            max(self.next_decision_t + dt, frame.t + 0.5 * dt)
        self._decide(session, det, rx_wall)

    def _maybe_claim(self, session, det: m.Detection, now: float) -> None:
        with self.lock:
            st = self.lease
            goal = self.goal
        if st is not None and (st.holder is not None or st.estop):
            return
        if now - self.last_claim < self.cfg.control.claim_retry_s:
            return
        peers = self._fresh_peers(det.t)
        cands = [(self.me, det.zone, self._route_rank(self.me, goal))]
        cands += [(a, d.zone, self._route_rank(a, goal)) for a, d in peers.items()]
        if preferred(cands) != self.me:
            return
        self.last_claim = now
        rep = self._request(session, "claim", reason="sees the robot")
        if rep is not None and rep.ok:
            self._event("%s: granted control of %s, epoch %d", self.me, self.cfg.robot, rep.epoch)
            self.next_decision_t = -math.inf

    def _route_rank(self, agent: str, goal: m.Goal | None) -> int | None:
        route = self._route(agent, goal)
        return None if route is None else len(route) - 1

    def _task(self) -> tuple[str, float, float, Any] | None:
        """(kind, target u, target v, key) for a new episode, or None (hold still)."""
        with self.lock:
            goal = self.goal
        if self.detour:
            # The next agent did not see the robot at the gate: one practice target elsewhere,
            # then the gate again (the robot arrives from another side).
            self.detour = False
            if self.last_seen is not None:
                s = self.last_seen
                choice = self.chooser.choose(s.u, s.v, s.heading, self.learner.q)
                if choice is not None:
                    return ("detour", choice[0], choice[1], -1)
        if goal is not None:
            if goal.agent == self.me:
                return ("goal", goal.u, goal.v, goal.goal_id)
            route = self._route(self.me, goal)
            if route is not None and len(route) >= 2:
                with self.lock:
                    gate = self.graph.gate(self.me, route[1])
                if gate is not None:
                    return ("gate", gate[0], gate[1], route[1])
        if goal is None and self.cfg.control.practice:
            nxt = self._explore_next()
            if nxt is not None:
                with self.lock:
                    gate = self.graph.gate(self.me, nxt)
                if gate is not None:
                    self.explore_to = nxt
                    return ("gate", gate[0], gate[1], nxt)
        if self.cfg.control.practice and self.last_seen is not None:
            s = self.last_seen
            choice = self.chooser.choose(s.u, s.v, s.heading, self.learner.q, self._known_gate_azimuths())
            if choice is not None:
                tu, tv, mission = choice
                return ("practice", tu, tv, mission)
        return None

    def _explore_next(self) -> str | None:
        """While some live agent cannot be reached over the overlap graph, an agent that has
        practised ``explore_budget`` episodes since it got the robot takes it to a neighbour (not
        back where it came from, if it can), so that the robot travels to the unexplored views
        (a depth-first walk; the gates are found there by the next agent's practice)."""
        if self.practice_since_grant < self.cfg.control.explore_budget:
            return None
        unreachable = self._unreachable_peers()
        with self.lock:
            neighbours = [n for n in self.graph.neighbours(self.me) if n in self._teammates()]
        if not unreachable or not neighbours:
            return None
        onward = [n for n in neighbours if n != self.came_from]
        return (onward or neighbours)[0]

    def _teammates(self) -> set[str]:
        """(Under the lock.) The live agents that drive this agent's robot (or have not said yet)."""
        return self.alive - self.other_robot

    def _unreachable_peers(self) -> list[str]:
        with self.lock:
            return sorted(p for p in self._teammates() if self.graph.route(self.me, p) is None)

    def _known_gate_azimuths(self) -> tuple[float, ...]:
        """Image azimuths of this agent's gates, while some live peer still has none (else ())."""
        with self.lock:
            peers = self._teammates()
            known = {p: self.graph.gate(self.me, p) for p in peers}
        if all(g is not None for g in known.values()):
            return ()
        return tuple(math.atan2(g[1] - self.cam.cy, g[0] - self.cam.cx) for g in known.values() if g is not None)

    def _decide(self, session, det: m.Detection, rx_wall: float) -> None:
        """One control decision (``_decide_step``), with what it teaches ``turn_sense``: how the
        image heading changed since the previous decision under the jog commanded then."""
        seen = det.seen and det.confidence >= self.cfg.control.min_confidence
        prev, self._sense_prev = self._sense_prev, None
        w_before = 0.0
        # evidence only from one grant and one step apart (not across a stall or a missed decision)
        if seen and prev is not None and prev[2] == self.my_epoch \
                and det.t - prev[3] <= 1.5 * self.lcfg.actions.dt_s:
            self.turn_sense.observe(prev[0], det.heading, prev[1], det.t - prev[3], prev[4])
            w_before = prev[1]
        turn_steps = self.rim_turn_steps
        self._decide_step(session, det, rx_wall)
        if self.rim_turn_steps == turn_steps:  # a rim turn that did not go on this decision is over (or broken off)
            self.rim_turn_steps, self._turn_task = 0, None
        if seen:
            self._sense_prev = (det.heading, self.current_cmd[1], self.my_epoch, det.t, w_before)

    def _decide_step(self, session, det: m.Detection, rx_wall: float) -> None:
        L = self.learner
        assert L is not None
        if self.my_epoch != self._grant_epoch:  # a new grant: this agent's turn starts now
            self._grant_epoch = self.my_epoch
            self.practice_since_grant = 0
            if self.explore_to is not None and self.episode is None:
                self.explore_to = None
        seen = det.seen and det.confidence >= self.cfg.control.min_confidence
        self.unseen_decisions = 0 if seen else self.unseen_decisions + 1
        ep = self.episode
        if ep is not None and ep.kind == "practice" and self._goal_pending():
            self._abandon("a goal arrived")
            ep = None
        if ep is not None and ep.kind != "practice" and not self._episode_still_wanted(ep):
            self._abandon("the route changed")
            ep = None
        if ep is not None:
            if seen:
                obs = observe_image(self.st, det.u, det.v, det.heading, ep.tu, ep.tv, self.cam.cx, self.cam.cy)
                status, r = step_outcome(self.lcfg, ep.a, obs, None)
            else:
                status, r = step_outcome(self.lcfg, ep.a, None, self._lost_near())
                if status == ol.OCCLUDED:
                    ep.occluded += 1
                    self._send(0.0, 0.0, rx_wall)
                    if ep.occluded > self.cfg.online.occlusion_frames:
                        self._abandon("robot occluded")
                    return
            ep.occluded = 0
            if status == ol.RUNNING:
                ep.steps += 1
                ep.a = L.step(r, obs.state, explore=ep.explore)
                if ep.steps >= self.lcfg.reward.max_steps:  # a truncation, as the kernel's timeout
                    L.end(0.0, terminal=False, outcome=ol.TIMEOUT)
                    self._episode_over(session, ep, ol.TIMEOUT, det, rx_wall)
                    return
                self._send_action(ep.a, rx_wall)
                return
            L.end(r, terminal=True, outcome=status)
            self._episode_over(session, ep, status, det, rx_wall)
            return
        # no episode running: wait at a gate, or start the next episode
        if not seen:
            self._send(0.0, 0.0, rx_wall)
            if self.last_seen is not None and self._lost_near() != ol.OCCLUDED:
                self._let_go(session, "the robot left the view")
            elif self.unseen_decisions > self.cfg.online.occlusion_frames:
                self._let_go(session, "the robot is not seen any more")
            return
        if self._maybe_hand_off(session, det, rx_wall):
            return
        # During a rim turn the task it comes before stands (``_task`` takes a detour only once and
        # draws practice targets at random), unless a goal arrived meanwhile; goals and gates are
        # looked up again (a goal may have been cancelled or the route changed).
        task = self._turn_task
        if task is None or task[0] in ("goal", "gate") or (task[0] == "practice" and self._goal_pending()):
            task = self._task()
        if task is None:
            self.mode = "idle"
            self._send(0.0, 0.0, rx_wall)
            return
        kind, tu, tv, key = task
        try:
            obs = observe_image(self.st, det.u, det.v, det.heading, tu, tv, self.cam.cx, self.cam.cy)
        except ValueError as exc:  # a goal or gate next to the tripod: no state exists for it
            self._bad_target(kind, key, str(exc), rx_wall)
            return
        if obs.d <= self.st.d_edges_px[0]:
            ep = Episode(kind, tu, tv, key)
            self._episode_over(session, ep, ol.SUCCESS, det, rx_wall)
            return
        if obs.state >= self.st.lost_index:
            self._send(0.0, 0.0, rx_wall)
            return
        # At the rim heading out, the policy loses many robots (bench.rim_turn): turn inwards first.
        # One direction for the whole turn (chosen at its first step): turning one way always brings
        # |phi| past the threshold, also when turn_sense is still wrong (it learns from the turn).
        turn = rim_turn_action(self.lcfg, self.cfg.online, obs.r, obs.phi, self.turn_sense.sign, obs.r_target) \
            if self.rim_turn_steps < self.cfg.online.rim_turn_max_steps else None
        if turn is not None:
            if self.rim_turn_steps == 0:
                self.rim_turns += 1
                self._turn_action = turn
                log.debug("%s: robot at the rim (r %.0f px) heading out (phi %.0f deg): turning it inwards "
                          "before the %s episode", self.me, obs.r, math.degrees(obs.phi), kind)
            turn = self._turn_action
            self.rim_turn_steps += 1
            self._turn_task = task
            self.mode = self._MODE_OF_TASK[kind]
            self._send_action(turn, rx_wall)
            return
        explore = kind in ("practice", "detour")
        self.episode = Episode(kind, tu, tv, key, explore=explore)
        self.mode = self._MODE_OF_TASK[kind]
        self.episode.a = L.begin(obs.state, explore=explore)
        self._send_action(self.episode.a, rx_wall)
        if self.view is not None and self.view.policy_due(det.t):  # after the command
            self._show("policy", L.q.copy(), tu, tv, det.heading, det.t)
        if kind in ("gate", "goal"):
            with self.lock:
                goal = self.goal
            if goal is not None:
                self._goal_status(goal, "routing", key if kind == "gate" else None,
                                  f"{self.me} drives to {'its gate towards ' + key if kind == 'gate' else 'the goal'}")

    _MODE_OF_TASK = {"practice": "practice", "detour": "route", "gate": "route", "goal": "goal"}

    def _goal_pending(self) -> bool:
        with self.lock:
            return self.goal is not None

    def _episode_still_wanted(self, ep: Episode) -> bool:
        with self.lock:
            goal = self.goal
        if ep.kind == "detour":
            return True
        if goal is None:
            return ep.kind == "gate" and ep.key == self.explore_to
        if ep.kind == "goal":
            return goal.goal_id == ep.key and goal.agent == self.me
        route = self._route(self.me, goal)
        return route is not None and len(route) >= 2 and route[1] == ep.key

    def _lost_near(self) -> str:
        s = self.last_seen
        if s is None:
            return ol.OCCLUDED
        return classify_lost(self.st, s.radius_px, self.cfg.online.lost_margin_px)

    def _abandon(self, why: str) -> None:
        if self.learner is not None and self.learner.in_episode:
            if self.learner.episode_steps > 0:  # its steps changed the table: it must be saved too
                self.episodes_since_save += 1
            self.learner.end(0.0, terminal=False, outcome=ol.ABANDONED)
            log.debug("%s: episode abandoned: %s", self.me, why)
            self._show_episode(self.episode)
        self.episode = None

    def _show_episode(self, ep: Episode | None) -> None:
        """One point per ended episode (any outcome, abandoned too) on each learning curve."""
        if self.view is not None:
            L = self.learner
            self._show("episode", L.episodes, L.episode_return, L.success_rate,
                       L.epsilon(ep.explore if ep is not None else False),
                       self.chooser.last_mission if ep is not None and ep.kind == "practice" else -1, L.last_td)

    def _bad_target(self, kind: str, key, why: str, rx_wall: float) -> None:
        self._send(0.0, 0.0, rx_wall)
        if kind == "goal":
            with self.lock:
                goal = self.goal
                self.goal = None
            if goal is not None:
                self.done_goals.add(goal.goal_id)
                self._goal_status(goal, "failed", None, why)
        else:
            self.warn.warn("target", f"{self.me}: unusable {kind} target: {why}")

    def _episode_over(self, session, ep: Episode, status: str, det: m.Detection, rx_wall: float) -> None:
        self.episode = None
        self.episodes_since_save += 1
        log.debug("%s: %s episode ended: %s after %d steps (target %.0f,%.0f; key %s)", self.me, ep.kind, status,
                  ep.steps, ep.tu, ep.tv, ep.key)
        if ep.kind == "practice":
            self.chooser.episode_done(ep.key, self.learner.q)
            self.practice_since_grant += 1
        self._show_episode(ep)
        if self.episodes_since_save >= self.cfg.control.publish_every_episodes:
            rec = self._snapshot_record()
            self.record = rec
            self.episodes_since_save = 0
            self._queue_save(rec)
        if status == ol.SUCCESS and ep.kind == "goal":
            self._send(0.0, 0.0, rx_wall)
            with self.lock:
                goal = self.goal
                self.goal = None
                if goal is not None:
                    self.done_goals.add(goal.goal_id)
            if goal is not None:
                self._goal_status(goal, "reached", None, f"reached in {self.me}'s view")
                self._event("%s: goal %s reached", self.me, goal.goal_id)
            self.mode = "idle"
            return
        if status == ol.SUCCESS and ep.kind == "gate":
            self.wait_decisions = 0
            self._send(0.0, 0.0, rx_wall)
            self._maybe_hand_off(session, det, rx_wall)
            return
        if status in (ol.LEFT_VIEW, ol.HIT_TRIPOD):
            self._send(0.0, 0.0, rx_wall)
            self._let_go(session, status)
            return
        if ep.kind == "practice":
            self._maybe_hand_off(session, det, rx_wall)

    def _maybe_hand_off(self, session, det: m.Detection, rx_wall: float) -> bool:
        """Hand the robot to the next agent of the route when it is at the gate and that agent sees
        it, or (no goal) to an agent that sees it clearly more inner. True when handed over."""
        with self.lock:
            goal = self.goal
        peers = self._fresh_peers(det.t)
        successor = None
        if goal is not None and goal.agent != self.me:
            route = self._route(self.me, goal)
            if route is not None and len(route) >= 2:
                verdict = self._at_gate_towards(route[1], det, peers, rx_wall)
                if verdict == "hand":
                    successor = route[1]
                elif verdict == "wait":
                    self.mode = "route"
                    return True
                elif verdict == "gave_up":
                    self.detour = True  # come back to the gate from another side
        elif goal is None and self.explore_to is not None:
            verdict = self._at_gate_towards(self.explore_to, det, peers, rx_wall)
            if verdict == "hand":
                successor = self.explore_to
            elif verdict == "wait":
                return True
            elif verdict == "gave_up":
                self.explore_to = None  # the neighbour does not see it here: practise instead
                self.practice_since_grant = 0
        elif goal is None and peers and self.practice_since_grant >= 1:
            # Practice: pass the robot to a peer that sees it clearly more inner, but only after an
            # episode of one's own (a robot just brought to a gate is inner for both sides), and
            # while exploring never straight back to where it came from.
            exploring = self._unreachable_peers()
            cands = {a: d for a, d in peers.items() if not (exploring and a == self.came_from)}
            if cands:
                best = min(cands.items(), key=lambda kv: (kv[1].zone, kv[0]))
                if should_hand_off(det.zone, best[1].zone, self.cfg.control.handoff_margin_zones):
                    successor = best[0]
        if successor is None:
            return False
        rep = self._request(session, "handoff", successor=successor,
                            reason="route" if goal is not None else "more inner view")
        if rep is None or not rep.ok:
            return False
        self.handovers += 1
        self.wait_decisions = 0
        self.explore_to = None
        self.episode = None
        self.mode = "idle"
        self._event("%s: handed %s to %s (epoch %d)", self.me, self.cfg.robot, successor, rep.epoch)
        if goal is not None:
            self._goal_status(goal, "handover", successor, f"{self.me} -> {successor}")
        return True

    def _at_gate_towards(self, nxt: str, det: m.Detection, peers: dict, rx_wall: float) -> str | None:
        """Is the robot ready to go to ``nxt``? "hand": nxt sees it, at the gate or already more
        inner; "wait": at the gate, nxt does not see it yet, hold still (up to
        ``handoff_wait_decisions`` steps); "gave_up": waited that long; None: not at the gate."""
        with self.lock:
            gate = self.graph.gate(self.me, nxt)
        at_gate = gate is not None and math.hypot(det.u - gate[0], det.v - gate[1]) <= self.st.d_edges_px[1]
        if nxt in peers and (at_gate or peers[nxt].zone <= det.zone - 1):
            return "hand"
        if not at_gate:
            return None
        self.wait_decisions += 1
        if self.wait_decisions <= self.cfg.control.handoff_wait_decisions:
            self._send(0.0, 0.0, rx_wall)
            return "wait"
        self.wait_decisions = 0
        return "gave_up"

    def _let_go(self, session, why: str) -> None:
        if self._holding(self.clock.now()):
            self._request(session, "release", reason=why)
            self._event("%s: released %s: %s", self.me, self.cfg.robot, why)
        self.episode = None
        self.mode = "lost"

    def _camera_gone(self, session, now: float) -> None:
        if self.mode != "lost":
            log.warning("%s: no frame for %.1f s: letting go of control", self.me, now - self.last_frame_clock)
        if self.episode is not None:
            self._abandon("no frames")
        self._sense_prev = None  # what the robot did meanwhile is unknown
        if self._holding(now):
            self._request(session, "release", reason="camera stopped")
        self.mode = "lost"

    def _goal_status(self, goal: m.Goal, state: str, next_agent: str | None, detail: str) -> None:
        gs = m.GoalStatus(robot=self.cfg.robot, goal_id=goal.goal_id, agent=self.me, state=state,
                          next_agent=next_agent, t_wall=time.time(), detail=detail[:200])
        self.pubs["goal_status"].put(m.encode(gs))

    def _shutdown(self, session) -> None:
        try:
            if self._holding(self.clock.now()):
                self._send(0.0, 0.0, time.time())
                self._request(session, "release", reason="agent stopping")
            if self.record is not None and self.episodes_since_save > 0:
                rec = self._snapshot_record()
                self.record = rec
                self._queue_save(rec)
        except Exception as exc:  # noqa: BLE001 - shutting down: report, keep closing
            log.error("%s: error while stopping: %s", self.me, exc)


def _zenoh():
    import zenoh
    return zenoh
