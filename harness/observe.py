"""What the operator's session hears a site say about itself, and the one check made on it everywhere.

``Observed`` is plain data: presence (liveliness keys), each agent's latest status, lease states,
accepted commands, goal reports, gate reports, detections and ground truth, appended as they
arrive. ``subscribe`` declares the operator's subscribers that fill it; each callback only decodes
and appends under ``Observed.lock`` (Zenoh runs every callback subscriber on its own thread, and a
slow callback would hold up the whole session). A message that does not decode is counted in
``bad``, never stored.

``controller_violations`` is the safety check every process-level test, the demo and the benches
make on the accepted commands: no moment with two controllers.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from protocol import keys
from protocol import messages as m


@dataclass
class Observed:
    """What the operator heard; read it with ``lock`` held (the callbacks append concurrently)."""

    lock: threading.RLock = field(default_factory=threading.RLock)
    alive: set = field(default_factory=set)  # liveliness keys present now
    status: dict = field(default_factory=dict)  # agent -> its latest AgentStatus
    first_policy_wall: dict = field(default_factory=dict)  # agent -> wall time of its first status with a policy
    leases: list = field(default_factory=list)  # (wall time heard, LeaseState)
    forwarded: list = field(default_factory=list)  # Forwarded: every command a bridge accepted
    goal_status: list = field(default_factory=list)
    truth: list = field(default_factory=list)  # the world's ground truth
    detections: list = field(default_factory=list)
    gates: dict = field(default_factory=dict)  # agent -> its latest GateReport
    bad: int = 0  # messages that did not decode
    keep_detections: bool = True  # False: count nothing, keep nothing (a long run stays small)


def subscribe(session, o: Observed, robots: tuple[str, ...], watch_detections: bool = True) -> list:
    """Declare the operator's subscribers on ``session`` that fill ``o`` (for every robot in
    ``robots``); returns them, for the caller to undeclare. ``watch_detections`` False: no
    subscriber on the agents' detections (with many agents decoding them costs a core)."""
    import zenoh

    def store(cls, sink):
        def cb(sample):
            msg, err = m.try_decode(cls, sample.payload.to_bytes())
            with o.lock:
                if err is not None:
                    o.bad += 1
                else:
                    sink(msg)
        return cb

    def on_alive(sample):
        with o.lock:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                o.alive.add(key)
            else:
                o.alive.discard(key)

    def on_status(msg):
        o.status[msg.agent] = msg
        if msg.policy_id and msg.agent not in o.first_policy_wall:
            o.first_policy_wall[msg.agent] = time.time()

    def on_det(msg):
        if o.keep_detections:
            o.detections.append(msg)

    subs = [
        session.liveliness().declare_subscriber(keys.ALL_ALIVE, on_alive, history=True),
        session.declare_subscriber(keys.ALL_STATUS, store(m.AgentStatus, on_status)),
    ]
    for r in robots:
        subs += [
            session.declare_subscriber(keys.lease(r), store(m.LeaseState, lambda x: o.leases.append((time.time(), x)))),
            session.declare_subscriber(keys.forwarded(r), store(m.Forwarded, o.forwarded.append)),
            session.declare_subscriber(keys.goal_statuses(r), store(m.GoalStatus, o.goal_status.append)),
            session.declare_subscriber(keys.sim_truth(r), store(m.Truth, o.truth.append)),
        ]
    if watch_detections:
        subs.append(session.declare_subscriber(keys.ALL_DETECTIONS, store(m.Detection, on_det)))
    subs.append(session.declare_subscriber(keys.ALL_GATES, store(m.GateReport, lambda x: o.gates.__setitem__(x.agent, x))))
    return subs


def controller_violations(forwarded: list[m.Forwarded]) -> int:
    """Moments at which two controllers' commands were accepted: an accepted command of an older
    epoch after a newer one, or two agents accepted under one epoch."""
    violations, newest, owner = 0, 0, {}
    for f in forwarded:
        if f.epoch < newest or owner.setdefault(f.epoch, f.agent) != f.agent:
            violations += 1
        newest = max(newest, f.epoch)
    return violations
