"""The robot bridge's safety core, pure: who may drive (``Arbiter``) and what reaches the wheels
(``Motion``), glued by ``BridgeCore``. No Zenoh, no threads, no clock: every call takes the time.

Times: ``now`` is simulated seconds on the bridge's ``ScaledClock`` (scale 1: monotonic wall
seconds); ``now_wall`` is Unix time, used only for staleness and for message stamps.

``Arbiter`` — the lease state machine of one robot::

    (free) --claim--> (held: holder, epoch E) --renew / accepted command--> (held, expiry extended)
    (held) --release--> (free)               robot brought to rest (ramp)
    (held) --handoff(S)--> (held by S, epoch E' > E)   the motion continues; watchdog still applies
    (held) --lease lapses--> (free) "expired"          robot brought to rest (ramp)
    (held) --holder's liveliness token gone--> (free) "holder_left"   (ramp)
    (any)  --e-stop--> (free, latched)  robot zeroed at once; claims refused until "reset"

Every agent's lease requests are budgeted (``ClaimBudget``, a token bucket per agent): a claim, or
any refused request, takes a token; without one the request is refused ("rate limited") before
anything else is looked at, except the holder's own requests under its current epoch. Claims,
refusals and rate-limited requests are counted per agent (``Arbiter.by_agent``).

Every grant (claim or hand-off) takes a new epoch from the ``EpochStore`` (persisted before the
grant is returned), so epochs strictly increase across grants and restarts. A command is accepted
iff it names this robot, comes from the holder with the current epoch, has a seq greater than the
last accepted seq of this epoch, is not stale and no e-stop is latched.

``Motion`` — the actuator side: clamp, ramp, watchdog, stop burst, quiet (see its docstring).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.messages import Command, EStop, Forwarded, LeaseReply, LeaseRequest, LeaseState

from .config import BridgeConfig
from .epochs import EpochStore, EpochStoreError
from .odometry import OdometryReport, finite_or_none

CAUSES = ("start", "claim", "handoff", "release", "expired", "holder_left", "estop", "reset")
LEASE_OPS = ("claim", "renew", "release", "handoff")
VERDICTS = ("accepted", "fenced", "out_of_order", "stale", "estop", "bad_request")
COUNTERS = ("accepted", "fenced", "stale", "out_of_order", "estop_dropped", "bad_request")
_VERDICT_COUNTER = {"accepted": "accepted", "fenced": "fenced", "out_of_order": "out_of_order",
                    "stale": "stale", "estop": "estop_dropped", "bad_request": "bad_request"}


@dataclass(frozen=True)
class LeaseEvent:
    """One change of the lease: the node publishes a LeaseState for each.

    ``stop``: what the actuator must do now: "ramp" (controlled stop), "immediate" (zero at once)
    or None (keep going)."""

    cause: str
    epoch: int
    holder: str | None
    previous: str | None
    estop: bool
    now: float
    stop: str | None = None
    detail: str = ""


AGENT_COUNTERS = ("claims", "refused", "rate_limited")


class ClaimBudget:
    """One token bucket per agent: ``rate_per_s`` tokens a (sim) second, at most ``burst`` held.
    Pure; buckets that are full again are forgotten, so memory follows the agents active lately."""

    def __init__(self, rate_per_s: float, burst: int) -> None:
        self.rate_per_s, self.burst = float(rate_per_s), float(burst)
        self._buckets: dict[str, tuple[float, float]] = {}  # agent -> (tokens, when)

    def tokens(self, agent: str, now: float) -> float:
        tokens, when = self._buckets.get(agent, (self.burst, now))
        return min(self.burst, tokens + max(0.0, now - when) * self.rate_per_s)

    def take(self, agent: str, now: float) -> bool:
        """Take one token of ``agent``'s (True), or there is none (False, nothing taken)."""
        tokens = self.tokens(agent, now)
        if tokens < 1.0:
            return False
        self._buckets[agent] = (tokens - 1.0, now)
        if len(self._buckets) > 64:
            self._buckets = {a: b for a, b in self._buckets.items() if self.tokens(a, now) < self.burst}
        return True


class Arbiter:
    """The single authority over one robot's control (compare-and-set under the caller's lock)."""

    def __init__(self, cfg: BridgeConfig, store: EpochStore, time_scale: float = 1.0, now: float = 0.0) -> None:
        if not time_scale > 0:
            raise ValueError(f"time scale must be > 0, got {time_scale!r}")
        self.cfg = cfg
        self.store = store
        self.time_scale = float(time_scale)
        self.epoch = store.highest  # the current (last granted) epoch; 0: never granted
        self.holder: str | None = None
        self.expires_at = -math.inf
        self.estop = False
        self.estop_by = ""
        self.estop_reason = ""
        self.last_seq = -1  # highest accepted seq of the current epoch
        self.counters = {name: 0 for name in COUNTERS}
        # Well-formed lease requests that were refused (not the holder, wrong epoch, held by another,
        # no liveliness token, e-stop), by op: a forger guessing ids and epochs shows up here.
        self.refused = {op: 0 for op in LEASE_OPS}
        self.budget = ClaimBudget(cfg.claim_rate_per_s, cfg.claim_burst)
        self.rate_limited = 0  # requests refused for want of a token (also in refused[op])
        # per agent: claims, refused requests (rate-limited ones included), rate-limited requests
        self.by_agent: dict[str, dict[str, int]] = {}
        self._events: list[LeaseEvent] = []
        self._record("start", None, now, detail=f"highest epoch ever granted {store.highest}")

    # --- events ---------------------------------------------------------------------------------
    def _record(self, cause: str, previous: str | None, now: float, stop: str | None = None,
                detail: str = "") -> LeaseEvent:
        ev = LeaseEvent(cause, self.epoch, self.holder, previous, self.estop, now, stop, detail)
        self._events.append(ev)
        return ev

    def pop_events(self) -> list[LeaseEvent]:
        out, self._events = self._events, []
        return out

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    # --- lease ----------------------------------------------------------------------------------
    def remaining(self, now: float) -> float:
        return max(0.0, self.expires_at - now) if self.holder is not None else 0.0

    def _grant(self, agent: str, now: float) -> int:
        epoch = self.store.next_epoch()  # persisted before anything changes; raises on failure
        self.epoch = epoch
        self.holder = agent
        self.expires_at = now + self.cfg.lease_s
        self.last_seq = -1
        return epoch

    def _revoke(self, cause: str, now: float, stop: str) -> LeaseEvent:
        previous = self.holder
        self.holder = None
        self.expires_at = -math.inf
        return self._record(cause, previous, now, stop=stop)

    def tick(self, now: float) -> LeaseEvent | None:
        """Expire a lapsed lease (no accepted command or renew for lease_s)."""
        if self.holder is not None and now >= self.expires_at:
            return self._revoke("expired", now, "ramp")
        return None

    def holder_left(self, agent: str, now: float) -> LeaseEvent | None:
        """The liveliness token of ``agent`` went away: revoke at once if it holds the lease."""
        if self.holder is not None and agent == self.holder:
            return self._revoke("holder_left", now, "ramp")
        return None

    def _reply(self, ok: bool, reason: str) -> LeaseReply:
        return LeaseReply(robot=self.cfg.robot, ok=ok, epoch=self.epoch, holder=self.holder,
                          reason=reason[:256], lease_s=self.cfg.lease_s)

    def refuse(self, reason: str) -> LeaseReply:
        """The reply to a request that could not even be decoded (counted as bad_request)."""
        self.count("bad_request")
        return self._reply(False, reason)

    def handle(self, req: LeaseRequest, now: float, alive: set[str] | frozenset[str]) -> LeaseReply:
        """Apply one lease request; the reply tells the lease after it (epoch, holder). A refusal
        of a well-formed request for this robot is counted in ``refused[op]``."""
        bad_before = self.counters["bad_request"]
        own = self.holder is not None and req.agent == self.holder and req.epoch == self.epoch \
            and req.robot == self.cfg.robot and req.op != "claim"
        if req.op == "claim" and req.robot == self.cfg.robot:
            self._count_agent(req.agent, "claims")
        if not own and self.budget.tokens(req.agent, now) < 1.0:
            reply = self._rate_limited(req, now)
        else:
            reply = self._handle(req, now, alive)
            if not own and (req.op == "claim" or not reply.ok):
                self.budget.take(req.agent, now)
        if not reply.ok and self.counters["bad_request"] == bad_before and req.op in self.refused:
            self.refused[req.op] += 1
            self._count_agent(req.agent, "refused")
        return reply

    def _rate_limited(self, req: LeaseRequest, now: float) -> LeaseReply:
        self.tick(now)
        self.rate_limited += 1
        self._count_agent(req.agent, "rate_limited")
        c = self.cfg
        return self._reply(False, f"rate limited: {req.agent} made more than {c.claim_burst} claims or refused "
                                  f"requests at {c.claim_rate_per_s:g} per s (bridge.claim_rate_per_s)")

    def _count_agent(self, agent: str, name: str) -> None:
        counts = self.by_agent.get(agent)
        if counts is None:
            if len(self.by_agent) >= self.cfg.agent_counters_max:
                agent = "others"
            counts = self.by_agent.setdefault(agent, {k: 0 for k in AGENT_COUNTERS})
        counts[name] += 1

    def _handle(self, req: LeaseRequest, now: float, alive: set[str] | frozenset[str]) -> LeaseReply:
        self.tick(now)
        if req.robot != self.cfg.robot:
            return self.refuse(f"this is the bridge of robot {self.cfg.robot}, not {req.robot}")
        op, agent = req.op, req.agent
        held = self.holder is not None
        matches = held and self.holder == agent and req.epoch == self.epoch

        def mismatch() -> str:
            if not held:
                return f"no lease is held (last epoch {self.epoch})"
            if self.holder != agent:
                return f"held by {self.holder} (epoch {self.epoch}), not by {agent}"
            return f"epoch {req.epoch} is not the current epoch {self.epoch}"

        if op == "claim":
            if self.estop:
                return self._reply(False, f"e-stop engaged by {self.estop_by or '?'}: {self.estop_reason}".rstrip(": "))
            if held and self.holder == agent:  # an idempotent retry: same epoch, lease renewed
                self.expires_at = now + self.cfg.lease_s
                return self._reply(True, "already the holder")
            if held:
                return self._reply(False, f"held by {self.holder} (epoch {self.epoch}, "
                                          f"expires in {self.remaining(now):.3f} s unless renewed)")
            if self.cfg.require_alive and agent not in alive:
                return self._reply(False, f"{agent} has no liveliness token (odvs/alive/va/{agent})")
            try:
                self._grant(agent, now)
            except EpochStoreError as exc:
                return self._reply(False, f"epoch store failure, nothing granted: {exc}")
            self._record("claim", None, now)
            return self._reply(True, "granted")
        if op == "renew":
            if not matches:
                return self._reply(False, mismatch())
            self.expires_at = now + self.cfg.lease_s
            return self._reply(True, "renewed")
        if op == "release":
            if not matches:
                return self._reply(False, mismatch())
            self._revoke("release", now, "ramp")
            return self._reply(True, "released")
        if op == "handoff":
            successor = req.successor
            if not matches:
                return self._reply(False, mismatch())
            if successor is None or successor == agent:
                return self._reply(False, "handoff needs a successor other than the holder")
            if self.cfg.require_alive and successor not in alive:
                return self._reply(False, f"successor {successor} has no liveliness token (odvs/alive/va/{successor})")
            try:
                self._grant(successor, now)
            except EpochStoreError as exc:
                return self._reply(False, f"epoch store failure, lease unchanged: {exc}")
            self._record("handoff", agent, now)
            return self._reply(True, f"handed off to {successor}")
        return self.refuse(f"unknown op {op!r}")  # unreachable: the codec checks the enum

    # --- commands -------------------------------------------------------------------------------
    def age_s(self, cmd: Command, now_wall: float) -> float:
        """Sim seconds from the command's send time to now (negative: sender's clock is ahead)."""
        return (now_wall - cmd.t_wall) * self.time_scale

    def on_command(self, cmd: Command, now: float, now_wall: float) -> str:
        """The verdict on one command (counted): see ``VERDICTS``. Accepted renews the lease."""
        self.tick(now)
        verdict = self._judge(cmd, now_wall)
        self.counters[_VERDICT_COUNTER[verdict]] += 1
        if verdict == "accepted":
            self.last_seq = cmd.seq
            self.expires_at = now + self.cfg.lease_s
        return verdict

    def _judge(self, cmd: Command, now_wall: float) -> str:
        if cmd.robot != self.cfg.robot:
            return "bad_request"
        if self.estop:
            return "estop"
        if self.holder is None or cmd.agent != self.holder or cmd.epoch != self.epoch:
            return "fenced"
        if cmd.seq <= self.last_seq:
            return "out_of_order"
        # |age|: a command stamped further in the future than max_age means unsynchronized
        # clocks, which would make the staleness bound meaningless: refuse it as well.
        if self.cfg.max_age_s > 0 and abs(self.age_s(cmd, now_wall)) > self.cfg.max_age_s:
            return "stale"
        return "accepted"

    # --- e-stop ---------------------------------------------------------------------------------
    def engage_estop(self, by: str, reason: str = "", now: float = 0.0) -> LeaseEvent:
        """Latch the e-stop (outranks every agent) and revoke the lease. Idempotent."""
        previous = self.holder
        self.estop = True
        self.estop_by, self.estop_reason = by, reason
        self.holder = None
        self.expires_at = -math.inf
        return self._record("estop", previous, now, stop="immediate", detail=f"by {by}: {reason}")

    def reset_estop(self, by: str = "", now: float = 0.0) -> LeaseEvent:
        """The only way to clear the e-stop. The robot stays free: an agent must claim anew."""
        was = self.estop
        self.estop = False
        self.estop_by = self.estop_reason = ""
        return self._record("reset", None, now, detail=f"by {by}" + ("" if was else " (was not engaged)"))


def _approach(x: float, target: float, step: float) -> float:
    if abs(target - x) <= step:
        return target
    return x + math.copysign(step, target - x)


class Motion:
    """What the driver gets, tick by tick.

    - An accepted command (v, w) is clamped to |v| <= v_max, |w| <= w_max and becomes the target.
    - Each tick moves the output towards the target by at most a_max*dt (v) and alpha_max*dt (w);
      dt is clamped to [0, 2 periods], so a stalled loop cannot turn into one big jump.
    - The live target is re-sent every tick. When no fresh command has been accepted for
      watchdog_s, the target is dropped (it never comes back) and the output ramps to zero.
    - From the tick the output is at rest, zeros are sent for stop_burst_s, then send=False (quiet)
      until the next command. The process starts with a stop burst too (whatever a previous
      bridge left the robot doing).
    - ``stop(now)``: release, expiry, holder gone: the target is dropped, the output ramps down.
      ``stop(now, immediate=True)``: e-stop: the output is zero on the next tick, no ramp (a
      deceleration limit must never delay an emergency stop; the platform brakes as it can).
    """

    def __init__(self, cfg: BridgeConfig, now: float = 0.0) -> None:
        self.cfg = cfg
        self.v = 0.0
        self.w = 0.0
        self.target: tuple[float, float] | None = None
        self.t_cmd = -math.inf
        self.rest_since: float | None = now
        self.watchdog_trips = 0
        self._max_dt = 2.0 / cfg.resend_hz

    @property
    def moving(self) -> bool:
        return self.v != 0.0 or self.w != 0.0

    def clamp(self, v: float, w: float) -> tuple[float, float]:
        c = self.cfg
        return max(-c.v_max, min(c.v_max, v)), max(-c.w_max, min(c.w_max, w))

    def command(self, v: float, w: float, now: float) -> tuple[float, float]:
        """A freshly accepted command; returns it after the limits."""
        self.target = self.clamp(v, w)
        self.t_cmd = now
        return self.target

    def stop(self, now: float, immediate: bool = False) -> None:
        self.target = None
        if immediate:
            self.v = self.w = 0.0
            self.rest_since = now

    def watchdog_due(self, now: float) -> bool:
        return self.target is not None and now - self.t_cmd > self.cfg.watchdog_s

    def tick(self, now: float, dt: float) -> tuple[float, float, bool]:
        """(v, w, send): the output for this tick and whether to send it to the driver."""
        c = self.cfg
        dt = min(max(dt, 0.0), self._max_dt)
        if self.watchdog_due(now):
            self.target = None
            self.watchdog_trips += 1
        tv, tw = self.target if self.target is not None else (0.0, 0.0)
        self.v = _approach(self.v, tv, c.a_max * dt)
        self.w = _approach(self.w, tw, c.alpha_max * dt)
        if self.target is not None or self.moving:
            self.rest_since = None
            return self.v, self.w, True
        if self.rest_since is None:
            self.rest_since = now
        return 0.0, 0.0, now - self.rest_since <= c.stop_burst_s


class BridgeCore:
    """Arbiter + Motion + the set of live agents + what the node must publish: one object the node
    guards with one lock. Pure: the node passes time in and sends ``take_outbox()`` out."""

    def __init__(self, cfg: BridgeConfig, store: EpochStore, time_scale: float = 1.0, now: float = 0.0) -> None:
        self.cfg = cfg
        self.arbiter = Arbiter(cfg, store, time_scale, now)
        self.motion = Motion(cfg, now)
        self.alive: set[str] = set()
        self.urgent = False  # an immediate stop is waiting for the next tick
        self._forwarded: list[Forwarded] = []
        self._last_state = -math.inf  # sim time of the last LeaseState queued
        self._heartbeat_due = False
        self._last_tick: float | None = None
        self._events: list[LeaseEvent] = []
        self._collect()

    def _collect(self) -> None:
        for ev in self.arbiter.pop_events():
            if ev.stop == "immediate":
                self.motion.stop(ev.now, immediate=True)
                self.urgent = True
            elif ev.stop == "ramp":
                self.motion.stop(ev.now)
            self._events.append(ev)

    # --- inputs ---------------------------------------------------------------------------------
    def agent_joined(self, agent: str) -> None:
        self.alive.add(agent)

    def agent_left(self, agent: str, now: float) -> None:
        self.alive.discard(agent)
        self.arbiter.holder_left(agent, now)
        self._collect()

    def request(self, req: LeaseRequest, now: float) -> LeaseReply:
        reply = self.arbiter.handle(req, now, self.alive)
        self._collect()
        return reply

    def command(self, cmd: Command, now: float, now_wall: float) -> str:
        verdict = self.arbiter.on_command(cmd, now, now_wall)
        if verdict == "accepted":
            v, w = self.motion.command(cmd.v, cmd.w, now)
            self._forwarded.append(Forwarded(robot=cmd.robot, agent=cmd.agent, epoch=cmd.epoch, seq=cmd.seq,
                                             v_req=v, w_req=w, t_wall=now_wall,
                                             latency_s=now_wall - cmd.rx_wall))
        self._collect()
        return verdict

    def estop(self, msg: EStop, now: float) -> bool:
        """Apply an EStop message; False (counted bad_request) if it names another robot."""
        if msg.robot != self.cfg.robot:
            self.arbiter.count("bad_request")
            return False
        if msg.engage:
            self.arbiter.engage_estop(msg.by, msg.reason, now)
        else:
            self.arbiter.reset_estop(msg.by, now)
        self._collect()
        return True

    def tick(self, now: float) -> tuple[float, float, bool]:
        """One control step: lease expiry, then the actuator; also schedules the heartbeat."""
        dt = 0.0 if self._last_tick is None else now - self._last_tick
        self._last_tick = now
        self.arbiter.tick(now)
        self._collect()
        self.urgent = False
        out = self.motion.tick(now, dt)
        if not self._events and now - self._last_state >= self.cfg.heartbeat_s:
            self._heartbeat_due = True
        return out

    # --- outputs --------------------------------------------------------------------------------
    def state(self, cause: str, epoch: int, holder: str | None, estop: bool, now_wall: float,
              odom: OdometryReport | None = None) -> LeaseState:
        """The LeaseState to publish; ``odom``: what the driver read of the robot's odometry (None:
        the driver reads none, the ``odom_*`` fields are nil)."""
        c = self.arbiter.counters
        extra = {} if odom is None else dict(
            odom_received=odom.received,
            odom_age_s=None if odom.age_s is None else min(max(0.0, odom.age_s), 1e9),
            odom_x=finite_or_none(odom.x), odom_y=finite_or_none(odom.y),
            odom_yaw=finite_or_none(odom.yaw, math.pi))
        return LeaseState(robot=self.cfg.robot, epoch=epoch, holder=holder, cause=cause, estop=estop,
                          t_wall=now_wall, accepted=c["accepted"], fenced=c["fenced"], stale=c["stale"],
                          moving=self.motion.moving, **extra)

    def take_outbox(self, now: float, now_wall: float, odom: OdometryReport | None = None) -> list:
        """Messages to publish, in order: a LeaseState per lease event (or a heartbeat when one is
        due and nothing changed), then one Forwarded per accepted command. ``odom`` goes into every
        LeaseState (``state``)."""
        out: list = []
        for ev in self._events:
            out.append(self.state(ev.cause, ev.epoch, ev.holder, ev.estop, now_wall, odom))
        if out:
            self._last_state = now
        elif self._heartbeat_due:
            a = self.arbiter
            out.append(self.state("heartbeat", a.epoch, a.holder, a.estop, now_wall, odom))
            self._last_state = now
        self._heartbeat_due = False
        self._events = []
        out.extend(self._forwarded)
        self._forwarded = []
        return out

    def counters(self) -> dict[str, int]:
        return dict(self.arbiter.counters)
