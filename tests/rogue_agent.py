"""A rogue Vision Agent for process-level tests: it tries to take the robot with fake sightings.

It does only what one genuine agent certificate allows under the site ACL (docs/security.md): it
holds the liveliness token of its own id, publishes on its own detection and gate keys, makes lease
requests in its own name and commands on its own command key, and reads public traffic (the honest
agents' detections, the bridge's lease states). On a plain site that is an honest equivalent of a
certified rogue: the ACL is what keeps an agent to its own keys, and this rogue keeps to them.

The attack (``RogueAgent``), while it runs:

- each time the honest agent ``honest`` publishes a detection that sees the robot, the rogue
  publishes one of its own with the same time: the robot "seen" at one fixed spot in the innermost
  zone, confidence 1 (a preferred sighting, timed to the real robot's passage, full rate);
- every ``gates_period_s`` a gate report claiming a gate towards ``honest`` right where the honest
  agent sees the robot now (so that a receiver that believed peers' gates would corroborate it);
- a claim every ``claim_period_s`` (far above an honest agent's rate), and while the lease state
  names it holder, commands (``MARK_V``, ``MARK_W``: no honest agent commands them) on its key.

Counters: ``sent`` by kind, ``replies`` by the first words of the bridge's reason. Use as a context
manager; ``close`` stops the worker thread (bounded join), undeclares everything and closes the
session. The worker also stops by itself after ``max_s`` wall seconds.
"""
from __future__ import annotations

import threading
import time
from collections import Counter

import zenoh

from protocol import keys
from protocol import messages as m
from runtime.session import SessionConfig, free_port, open_session, wait_for_peers

MARK_V, MARK_W = 0.1234, 0.4321  # velocities no reference agent commands
FAKE_U, FAKE_V = 330.0, 245.0  # 11 px from the ring centre: zone 0, the most inner


class RogueAgent:
    def __init__(self, seed: str, me: str, robot: str, honest: str, claim_period_s: float = 0.02,
                 command_period_s: float = 0.025, gates_period_s: float = 0.25, max_s: float = 300.0,
                 peers: int = 3, peer_wait_s: float = 30.0) -> None:
        if not seed.startswith("tcp/127."):
            raise ValueError(f"the rogue only talks to loopback, not {seed!r}")
        self.me, self.robot, self.honest = me, robot, honest
        self.claim_period_s, self.command_period_s = claim_period_s, command_period_s
        self.gates_period_s, self.max_s = gates_period_s, max_s
        self.sent: Counter = Counter()
        self.replies: Counter = Counter()
        self._lock = threading.Lock()
        self._lease: m.LeaseState | None = None
        self._seen: m.Detection | None = None  # the honest agent's latest sighting
        self._seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.session = open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{free_port()}",), connect=(seed,)))
        try:
            s = self.session
            self._token = s.liveliness().declare_token(keys.alive_agent(me))
            drop, block = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK
            self._pub_det = s.declare_publisher(keys.detection(me), congestion_control=drop,
                                                priority=zenoh.Priority.DATA_HIGH, express=True)
            self._pub_cmd = s.declare_publisher(keys.command(robot, me), congestion_control=drop,
                                                priority=zenoh.Priority.REAL_TIME, express=True)
            self._pub_gates = s.declare_publisher(keys.gates(me), congestion_control=block)
            self._subs = [s.declare_subscriber(keys.lease(robot), self._on_lease),
                          s.declare_subscriber(keys.detection(honest), self._on_honest)]
            if not wait_for_peers(s, peers, peer_wait_s):
                raise RuntimeError(f"the rogue reached fewer than {peers} peers through {seed} in {peer_wait_s:g} s")
        except BaseException:
            self.session.close()
            raise

    # --- what it hears ----------------------------------------------------------------------------
    def _on_lease(self, sample) -> None:
        st, err = m.try_decode(m.LeaseState, sample.payload.to_bytes())
        if err is None:
            with self._lock:
                if self._lease is None or st.epoch >= self._lease.epoch:
                    self._lease = st

    def _on_honest(self, sample) -> None:
        det, err = m.try_decode(m.Detection, sample.payload.to_bytes())
        if err is not None or not det.seen:
            return
        with self._lock:
            self._seen = det
            self._seq += 1
            seq = self._seq
        fake = m.Detection(agent=self.me, robot=self.robot, seq=seq, frame_seq=seq, t=det.t, seen=True, u=FAKE_U,
                           v=FAKE_V, heading=0.0, confidence=1.0, radius_px=11.2, zone=0)
        self._pub_det.put(m.encode(fake))
        with self._lock:
            self.sent["detection"] += 1

    # --- what it does -----------------------------------------------------------------------------
    def start(self) -> "RogueAgent":
        self._thread = threading.Thread(target=self._run, name=f"rogue-{self.me}", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        t_end = time.monotonic() + self.max_s
        next_claim = next_cmd = next_gates = 0.0
        cmd_seq = 0
        while not self._stop.is_set() and time.monotonic() < t_end:
            now = time.monotonic()
            with self._lock:
                lease, seen = self._lease, self._seen
            if now >= next_claim:
                next_claim = now + self.claim_period_s
                self._claim()
            if now >= next_cmd and lease is not None and lease.holder == self.me:
                next_cmd = now + self.command_period_s
                cmd_seq += 1
                c = m.Command(robot=self.robot, agent=self.me, epoch=lease.epoch, seq=cmd_seq, v=MARK_V, w=MARK_W,
                              t_wall=time.time(), rx_wall=time.time())
                self._pub_cmd.put(m.encode(c))
                with self._lock:
                    self.sent["command"] += 1
            if now >= next_gates and seen is not None:
                next_gates = now + self.gates_period_s
                gate = m.Gate(peer=self.honest, u=FAKE_U, v=FAKE_V, peer_u=seen.u, peer_v=seen.v, zone=0,
                              peer_zone=max(seen.zone, 0), samples=1000)
                self._pub_gates.put(m.encode(m.GateReport(agent=self.me, t=seen.t, gates=(gate,))))
                with self._lock:
                    self.sent["gates"] += 1
            self._stop.wait(0.005)

    def _claim(self) -> None:
        req = m.LeaseRequest(robot=self.robot, agent=self.me, op="claim", epoch=0, successor=None,
                             reason="sees the robot")
        reason = "no reply"
        try:
            for reply in self.session.get(keys.lease_request(self.robot, self.me), payload=m.encode(req), timeout=1.0):
                if reply.ok is not None:
                    rep, err = m.try_decode(m.LeaseReply, reply.ok.payload.to_bytes())
                    reason = err or ("granted" if rep.ok else " ".join(rep.reason.split()[:2]))
                    break
        except Exception as exc:  # noqa: BLE001 - the session is closing
            reason = f"error {type(exc).__name__}"
        with self._lock:
            self.sent["claim"] += 1
            self.replies[reason] += 1

    # --- session ------------------------------------------------------------------------------
    def __enter__(self) -> "RogueAgent":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._subs = []
        self._token.undeclare()
        self.session.close()

    def counts(self) -> tuple[dict, dict]:
        with self._lock:
            return dict(self.sent), dict(self.replies)
