"""The robot bridge process: the pure ``BridgeCore`` wired to Zenoh, a clock and a driver.

Threads and the one lock
------------------------
- Zenoh callback threads (one per subscriber/queryable, owned by zenoh-python): the liveliness
  subscriber, the lease queryable, the command and e-stop subscribers. Each callback only decodes,
  calls the core under ``self._lock``, (queryable) replies, and sets ``self._wake``. Nothing in a
  callback blocks or publishes, except the query reply (which must come from there).
- The control loop (the thread that calls ``run_bridge``, the main thread in the CLI): every
  ``1/resend_hz`` simulated seconds, or at once when woken for an e-stop, it runs
  ``core.tick`` under the lock, then, outside the lock, sends the driver output and publishes
  what ``core.take_outbox`` returned (LeaseState on every change and heartbeat, one Forwarded per
  accepted command). The driver is only ever called from this thread.

Publications use congestion DROP: a blocked publication must never stall the control loop (the
loop is what stops the robot); LeaseState is re-published every ``heartbeat_s`` anyway.

The lease log and the recording
-------------------------------
Every change of the lease holder (and the start) gives one INFO line on the ``odvs.bridge`` logger,
``lease <robot>: holder <agent|none> epoch <E> (<cause>)``, written where the control loop
publishes the LeaseState, so the lines follow the published holders exactly. With ``--rerun`` on,
the same place logs the driver lane (``/robots/<r>/driver``, one StateChange per holder change) and
the lease events into the shared Rerun recording (``viewer.recording``); the loop adds the
watchdog stops, the dropped commands (at most one line per verdict per ``DROP_LINE_S`` wall
seconds, with the count) and the velocity given to the driver (at most ``COMMAND_HZ`` per wall
second). The viewer is only used from the control-loop thread: callbacks merely note a dropped
command or an applied e-stop (who, why), under the lock, and only when the viewer is on. Off,
nothing is built and rerun is never imported.

The robot's odometry
--------------------
When the driver reads the robot's odometry (``odometry()``, ``robot_bridge.odometry``), the control
loop asks it on every pass, outside the lock, and puts it into every LeaseState it publishes
(``odom_*``: ``odvs-bridge status`` shows it). ``OdomWatch`` decides the log lines (first sample,
stopped for longer than the driver's ``timeout_s``, arriving again; rate-limited), which also go
to the recording's robot events; with the viewer on, the pose goes to ``/world/top/odom/<r>``
(at most ``ODOM_HZ`` per wall second, only when a new sample has arrived).
"""
from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from protocol import keys
from runtime.ratelimit import LogLimits
from runtime.ratelimit import RateLimitedLog as _Limiter
from viewer import recording as rv
from protocol.messages import Command, EStop, Forwarded, LeaseRequest, LeaseState, encode, try_decode
from runtime.clock import ScaledClock
from runtime.session import SessionConfig, open_session, sized_payload, wait_for_peers

from .config import BridgeConfig
from .core import BridgeCore
from .drivers import Driver, make_driver
from .epochs import EpochStore
from .odometry import OdometryReport, OdomWatch

log = logging.getLogger("odvs.bridge")
MSGPACK = "application/msgpack"
DROP_LINE_S = 1.0  # wall seconds between two recorded lines about dropped commands of one verdict
COMMAND_HZ = 10.0  # at most this many recorded driver velocities per wall second
ODOM_HZ = 10.0  # at most this many recorded odometry poses per wall second



def _key_mismatch(key_ids: tuple[str, str] | None, robot: str, agent: str, what: str) -> str | None:
    """Why a command or lease request must be refused because its key does not name the robot and
    the agent its payload names (None: they agree). The agent's id is in the key so that the site's
    access control can bind it to that agent's certificate; the payload must then say the same."""
    if key_ids is None:
        return f"a {what} on a key without an agent id"
    if key_ids != (robot, agent):
        return (f"a {what} from {agent!r} for {robot!r} sent on the key of {key_ids[1]!r} for {key_ids[0]!r} "
                f"(the agent in the payload must be the one in the key)")
    return None

class BridgeConflictError(RuntimeError):
    """Another bridge of the same robot is alive on the network."""


def RateLimitedLog(logger: logging.Logger, interval_s: float = 5.0) -> _Limiter:
    """The bridge's problems: the first of each topic logged, then at most one line per topic every
    ``interval_s`` wall seconds, with the number suppressed (``runtime.ratelimit``)."""
    return _Limiter(logger, LogLimits(burst=1, interval_s=interval_s))


# The robot's events in the recording, by LeaseState cause ({before}: the previous holder).
_LEASE_TEXT = {
    "start": "bridge of {r} started: nobody drives, epoch {e} is the highest ever granted",
    "claim": "granted {r} to {holder} (epoch {e})",
    "handoff": "hand-off of {r}: {before} -> {holder} (epoch {e})",
    "release": "{before} released {r} (epoch {e})",
    "expired": "the lease of {before} expired: no command or renew for {lease:g} s (epoch {e})",
    "holder_left": "{before} left (its liveliness token is gone): lease revoked (epoch {e})",
    "estop": "E-STOP latched by {by} (holder was {before}, epoch {e})",
    "reset": "e-stop cleared by {by}: {r} is free, an agent must claim (epoch {e})",
}


_Drops = tuple[int, Command, str | None, int]  # (count, the last dropped Command, holder then, epoch then)


@dataclass(frozen=True)
class _Noted:
    """What the recording needs from under the lock, taken once per control-loop pass."""

    estops: dict[bool, EStop]  # engage -> the last applied EStop of that kind: who and why
    watchdog_trips: int
    holder: str | None
    drops: dict[str, _Drops]  # verdict -> its dropped commands, due for a line


@dataclass(frozen=True)
class ReadyInfo:
    robot: str
    highest_epoch: int
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    time_scale: float
    state_file: str | None


class BridgeNode:
    """The Zenoh edge around one ``BridgeCore``. Use through ``run_bridge``."""

    def __init__(self, cfg: BridgeConfig, session, clock: ScaledClock, store: EpochStore, driver: Driver,
                 viewer: rv.Viewer | None = None) -> None:
        import zenoh

        self.cfg = cfg
        self.session = session
        self.clock = clock
        self.driver = driver
        self._driver_estop = getattr(driver, "estop", None)  # optional: estop(latched) every pass
        self._driver_odometry = getattr(driver, "odometry", None)  # optional: odometry() every pass
        self._odom_watch = OdomWatch()
        self._odom_logged: tuple[int, float] = (0, -math.inf)  # (received, monotonic time) last recorded
        self.viewer = viewer if viewer is not None else rv.Viewer()
        self.core = BridgeCore(cfg, store, clock.scale, clock.now())
        self._last_state: LeaseState | None = None  # the last LeaseState published: holder changes
        # recording state, touched only while the viewer is on
        self._drops: dict[str, _Drops] = {}  # verdict -> dropped since its last line (command callback)
        self._drop_line_at: dict[str, float] = {}  # verdict -> monotonic time of its last line
        self._estops: dict[bool, EStop] = {}  # written by the e-stop callback
        self._trips = 0  # watchdog trips already recorded
        self._given: tuple[float, float] | None = None  # the last velocity given to the driver
        self._given_logged: tuple[float, float] | None = None
        self._given_at = -math.inf  # monotonic time it was recorded
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._rl = RateLimitedLog(log)
        self._seen_live: set[str] = set()  # agents the liveliness subscriber reported (join or leave)
        self._entities: list = []
        self._token = None
        r = cfg.robot
        enc = zenoh.Encoding(MSGPACK)
        self._state_pub = session.declare_publisher(
            keys.lease(r), encoding=enc, congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.INTERACTIVE_HIGH)
        self._fwd_pub = session.declare_publisher(
            keys.forwarded(r), encoding=enc, congestion_control=zenoh.CongestionControl.DROP)
        self._entities += [self._state_pub, self._fwd_pub]

    # --- declarations ---------------------------------------------------------------------------
    def start(self, snapshot_timeout_s: float = 1.0) -> None:
        """Declare everything; the bridge's liveliness token last, so whoever sees it can talk."""
        s, r = self.session, self.cfg.robot
        self._entities.append(s.liveliness().declare_subscriber(keys.ALL_ALIVE_AGENTS, self._on_alive, history=True))
        self._snapshot_agents(snapshot_timeout_s)
        self._entities.append(s.declare_queryable(keys.lease_requests(r), self._on_query))
        self._entities.append(s.declare_subscriber(keys.commands(r), self._on_command))
        self._entities.append(s.declare_subscriber(keys.estop(r), self._on_estop))
        self._token = s.liveliness().declare_token(keys.alive_bridge(r))  # held until close()
        if self.viewer.enabled:
            self.viewer.series_names({rv.command(r, "v"): "v (m/s)", rv.command(r, "w"): "w (rad/s)"})

    def _snapshot_agents(self, timeout_s: float) -> None:
        """One liveliness get (the rmw_zenoh graph-cache pattern); the subscriber is authoritative
        for any agent it already reported, so a leave seen meanwhile is not undone."""
        try:
            replies = self.session.liveliness().get(keys.ALL_ALIVE_AGENTS, timeout=timeout_s)
            for reply in replies:
                sample = reply.ok
                if sample is None:
                    continue
                agent = keys.agent_of_alive_key(str(sample.key_expr))
                if agent is None:
                    continue
                with self._lock:
                    if agent not in self._seen_live:
                        self.core.agent_joined(agent)
        except Exception as exc:  # noqa: BLE001 - the subscriber still tracks presence
            log.warning("liveliness snapshot failed (%s); relying on the subscriber", exc)

    # --- callbacks (Zenoh threads): decode, core call under the lock, wake ----------------------------
    def _on_alive(self, sample) -> None:
        import zenoh

        try:
            agent = keys.agent_of_alive_key(str(sample.key_expr))
            if agent is None:
                return
            with self._lock:
                self._seen_live.add(agent)
                if sample.kind == zenoh.SampleKind.PUT:
                    self.core.agent_joined(agent)
                else:
                    self.core.agent_left(agent, self.clock.now())
            self._wake.set()
        except Exception as exc:  # noqa: BLE001 - a callback must never die
            self._rl.warn("alive", f"liveliness callback failed: {exc!r}")

    def _on_query(self, query) -> None:
        with query:  # always answered or dropped, so the querier never waits out its timeout
            try:
                payload = query.payload
                data, err = (None, "empty payload") if payload is None else \
                    sized_payload(payload, LeaseRequest.MAX_BYTES, "lease request")
                req, err = (None, err) if data is None else try_decode(LeaseRequest, data)
                if req is not None:
                    err = _key_mismatch(keys.of_lease_request_key(query.key_expr), req.robot, req.agent, "lease request")
                    if err is not None:
                        req = None
                with self._lock:
                    if req is None:
                        reply = self.core.arbiter.refuse(f"bad lease request: {err}")
                    else:
                        reply = self.core.request(req, self.clock.now())
                if req is None:
                    self._rl.warn("bad_request", f"refused a malformed lease request: {err}")
                elif reply.ok:
                    log.debug("%s %s -> ok epoch %d", req.agent, req.op, reply.epoch)
                else:
                    self._rl.warn(f"lease_{req.op}", f"refused a lease {req.op} from {req.agent} "
                                                       f"(epoch {req.epoch}): {reply.reason}")
                query.reply(query.key_expr, encode(reply), encoding=MSGPACK)
                self._wake.set()
            except Exception as exc:  # noqa: BLE001
                self._rl.warn("query", f"lease request handling failed: {exc!r}")

    def _on_command(self, sample) -> None:
        try:
            data, err = sized_payload(sample.payload, Command.MAX_BYTES, "command")
            cmd, err = (None, err) if data is None else try_decode(Command, data)
            if cmd is not None:
                err = _key_mismatch(keys.of_command_key(sample.key_expr), cmd.robot, cmd.agent, "command")
                if err is not None:
                    cmd = None
            if cmd is None:
                with self._lock:
                    self.core.arbiter.count("bad_request")
                self._rl.warn("bad_command", f"dropped a malformed command: {err}")
                return
            with self._lock:
                verdict = self.core.command(cmd, self.clock.now(), time.time())
                if verdict != "accepted" and self.viewer.enabled:
                    self._note_drop(verdict, cmd)
            if verdict == "accepted":
                self._wake.set()
            else:
                self._rl.warn(f"cmd_{verdict}", f"dropped a command ({verdict}) from {cmd.agent} "
                                                   f"epoch {cmd.epoch} seq {cmd.seq}")
        except Exception as exc:  # noqa: BLE001
            self._rl.warn("cmd", f"command callback failed: {exc!r}")

    def _on_estop(self, sample) -> None:
        try:
            data, err = sized_payload(sample.payload, EStop.MAX_BYTES, "e-stop")
            msg, err = (None, err) if data is None else try_decode(EStop, data)
            if msg is None:
                with self._lock:
                    self.core.arbiter.count("bad_request")
                self._rl.warn("bad_estop", f"dropped a malformed e-stop message: {err}")
                return
            with self._lock:
                applied = self.core.estop(msg, self.clock.now())
                if applied and self.viewer.enabled:
                    self._estops[msg.engage] = msg
            if applied:
                log.warning("e-stop %s by %s%s", "ENGAGED" if msg.engage else "reset", msg.by or "?",
                            f": {msg.reason}" if msg.reason else "")
            self._wake.set()
        except Exception as exc:  # noqa: BLE001
            self._rl.warn("estop", f"e-stop callback failed: {exc!r}")

    def _note_drop(self, verdict: str, cmd: Command) -> None:
        """(Under the lock, viewer on.) Count a dropped command; the control loop records the line."""
        n = self._drops[verdict][0] if verdict in self._drops else 0
        self._drops[verdict] = (n + 1, cmd, self.core.arbiter.holder, self.core.arbiter.epoch)

    # --- the control loop -----------------------------------------------------------------------
    def _publish(self, out: list, estops: dict[bool, EStop]) -> None:
        for msg in out:
            try:
                if isinstance(msg, LeaseState):
                    self._state_pub.put(encode(msg))
                elif isinstance(msg, Forwarded):
                    self._fwd_pub.put(encode(msg))
            except Exception as exc:  # noqa: BLE001
                self._rl.warn("publish", f"publishing {type(msg).__name__} failed: {exc!r}")
            if isinstance(msg, LeaseState):
                self._lease_published(msg, estops)

    def _lease_published(self, msg: LeaseState, estops: dict[bool, EStop]) -> None:
        """The lease log line and the driver lane on a holder change; robot events on every change of
        holder or e-stop latch (a repeated e-stop or a heartbeat changes nothing)."""
        prev, self._last_state = self._last_state, msg
        changed = prev is None or msg.holder != prev.holder
        if changed:
            log.info("lease %s: holder %s epoch %d (%s)", self.cfg.robot, msg.holder or "none", msg.epoch, msg.cause)
        if self.viewer.enabled and (changed or msg.estop != prev.estop):
            r = self.cfg.robot
            es = estops.get(msg.estop)  # the EStop that latched (estop) or cleared (reset) it
            by = "?" if es is None else (es.by or "?") + (f": {es.reason}" if es.reason else "")
            text = _LEASE_TEXT.get(msg.cause, "lease {cause}: holder {holder} (epoch {e})").format(
                r=r, e=msg.epoch, cause=msg.cause, holder=msg.holder or "none", lease=self.cfg.lease_s,
                before=(prev.holder if prev is not None else None) or "none", by=by)
            self.viewer.time()
            if changed:
                self.viewer.state(rv.driver(r), msg.holder)
            self.viewer.text(rv.robot_events(r), text, "WARN" if msg.cause in ("estop", "reset") else "INFO")

    def _take_noted(self, mono: float, flush: bool = False) -> _Noted:
        """(Under the lock, viewer on.) The drop lines due (one per verdict per DROP_LINE_S, every
        pending one when ``flush``) and the state the recording compares with its last pass."""
        due = [k for k in self._drops if flush or mono - self._drop_line_at.get(k, -math.inf) >= DROP_LINE_S]
        for k in due:
            self._drop_line_at[k] = mono
        return _Noted(dict(self._estops), self.core.motion.watchdog_trips, self.core.arbiter.holder,
                      {k: self._drops.pop(k) for k in due})

    def _record_pass(self, noted: _Noted, send: tuple[float, float] | None, mono: float) -> None:
        """(Viewer on.) Watchdog stops, dropped commands and the velocity given to the driver."""
        v, r = self.viewer, self.cfg.robot
        if noted.watchdog_trips > self._trips:
            n, self._trips = noted.watchdog_trips - self._trips, noted.watchdog_trips
            v.time()
            v.text(rv.robot_events(r), f"watchdog: no fresh command for {self.cfg.watchdog_s:g} s (holder "
                                       f"{noted.holder or 'none'}): bringing {r} to rest"
                                       + (f" ({n} trips)" if n > 1 else ""), "WARN")
        for verdict, (n, cmd, holder, epoch) in noted.drops.items():
            v.time()
            v.text(rv.robot_events(r), f"{verdict}: dropped a command from {cmd.agent} epoch {cmd.epoch} seq "
                                       f"{cmd.seq} (holder {holder or 'none'}, epoch {epoch})"
                                       + (f" (+{n - 1} suppressed)" if n > 1 else ""), "WARN")
        if send is not None:
            self._given = send
        if self._given is not None and self._given != self._given_logged and mono - self._given_at >= 1 / COMMAND_HZ:
            self._record_given(self._given, mono)

    def _record_given(self, given: tuple[float, float], mono: float) -> None:
        self.viewer.time()
        self.viewer.scalar(rv.command(self.cfg.robot, "v"), given[0])
        self.viewer.scalar(rv.command(self.cfg.robot, "w"), given[1])
        self._given_logged, self._given_at = given, mono

    def _read_odometry(self) -> OdometryReport | None:
        """(Control loop.) The driver's odometry report, or None (no odometry, or it failed)."""
        if self._driver_odometry is None:
            return None
        try:
            report = self._driver_odometry()
        except Exception as exc:  # noqa: BLE001 - the lease state goes out without it
            self._rl.warn("odometry", f"reading the driver's odometry failed: {exc!r}")
            return None
        return report if isinstance(report, OdometryReport) else None

    def _odometry_pass(self, report: OdometryReport | None, mono: float) -> None:
        """(Control loop.) The odometry log lines due, and the pose into the recording."""
        if report is None:
            return
        r = self.cfg.robot
        for level, text in self._odom_watch.check(report, mono):
            getattr(log, level)("%s", text)
            if self.viewer.enabled:
                self.viewer.time()
                self.viewer.text(rv.robot_events(r), text, "WARN" if level == "warning" else "INFO")
        n, at = self._odom_logged
        if (self.viewer.enabled and report.received != n and report.x is not None and report.y is not None
                and mono - at >= 1 / ODOM_HZ):
            self._odom_logged = (report.received, mono)
            yaw = report.yaw or 0.0
            x, y = report.x, -report.y  # the world map's convention: (x, -y), north up
            self.viewer.time()
            self.viewer.point(rv.odometry(r), x, y, radius=0.1, colour=rv.COLOURS["odom"],
                              label=f"{r}: odometry ({report.received} received)")
            self.viewer.arrow(rv.odometry_heading(r), x, y, 0.3 * math.cos(yaw), -0.3 * math.sin(yaw),
                              colour=rv.COLOURS["odom"])

    def run(self, stop_event: threading.Event) -> None:
        period_wall = self.clock.wall(self.cfg.period_s)
        next_tick = time.monotonic()
        while not stop_event.is_set():
            self._wake.wait(max(0.0, next_tick - time.monotonic()))
            self._wake.clear()
            mono = time.monotonic()
            send = None
            odom = self._read_odometry()
            with self._lock:
                due = mono >= next_tick
                if due or self.core.urgent:
                    v, w, ok = self.core.tick(self.clock.now())
                    send = (v, w) if ok else None
                out = self.core.take_outbox(self.clock.now(), time.time(), odom)
                noted = self._take_noted(mono) if self.viewer.enabled else None
                latched = self.core.arbiter.estop
            if self._driver_estop is not None:  # a platform with its own e-stop latch (RBP/1)
                try:
                    self._driver_estop(latched)
                except Exception as exc:  # noqa: BLE001
                    self._rl.warn("driver_estop", f"driver e-stop failed: {exc!r}")
            if send is not None:
                try:
                    self.driver.send(*send)
                except Exception as exc:  # noqa: BLE001 - keep looping: the next tick retries
                    self._rl.warn("driver", f"driver send failed: {exc!r}")
            self._publish(out, noted.estops if noted is not None else {})
            if noted is not None:
                self._record_pass(noted, send, mono)
            self._odometry_pass(odom, mono)
            if due:
                next_tick += period_wall
                if next_tick < mono:  # fell behind (stall): no burst of catch-up ticks
                    next_tick = mono + period_wall

    def close(self) -> None:
        """Zero to the driver, then undeclare everything (token first: we are leaving). The recording
        gets the pending drop lines and the final zero (the caller closes the viewer)."""
        with self._lock:
            self.core.motion.stop(self.clock.now(), immediate=True)
            noted = self._take_noted(time.monotonic(), flush=True) if self.viewer.enabled else None
        for _ in range(3):  # DROP congestion: repeat the zero
            try:
                self.driver.send(0.0, 0.0)
            except Exception as exc:  # noqa: BLE001
                log.warning("final zero to the driver failed: %r", exc)
                break
        if noted is not None:
            mono = time.monotonic()
            self._record_pass(noted, None, mono)
            if self._given_logged != (0.0, 0.0):
                self._record_given((0.0, 0.0), mono)
            self.viewer.time()
            r = self.cfg.robot
            self.viewer.text(rv.robot_events(r), f"bridge of {r} stopping: zero sent to the driver")
        self._rl.flush()
        summary = self.summary()
        log.info("counters: %s", ", ".join(f"{k} {v}" for k, v in summary.items()
                                          if k not in ("robot", "epoch", "holder", "estop")))
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._entities = []
        try:
            self.driver.close()
        except Exception as exc:  # noqa: BLE001
            log.warning("driver close failed: %r", exc)

    def summary(self) -> dict:
        odom = self._read_odometry()
        with self._lock:
            a = self.core.arbiter
            out = {"robot": self.cfg.robot, "epoch": a.epoch, "holder": a.holder, "estop": a.estop,
                   "watchdog_trips": self.core.motion.watchdog_trips, **a.counters,
                   "lease_refused": sum(a.refused.values()),
                   **{f"refused_{op}": n for op, n in a.refused.items()},
                   "rate_limited": a.rate_limited,
                   **{f"{name}_by_{agent}": n for agent, counts in sorted(a.by_agent.items())
                      for name, n in counts.items()}}
        if odom is not None:  # a driver that reads the robot's odometry
            out.update(odom_received=odom.received, odom_bad=odom.bad)
        return out


def _other_bridge_alive(session, robot: str, timeout_s: float) -> bool:
    try:
        return any(r.ok is not None for r in session.liveliness().get(keys.alive_bridge(robot), timeout=timeout_s))
    except Exception:  # noqa: BLE001
        return False


def _open_viewer(mode: str, recording_id: str, robot: str) -> rv.Viewer:
    try:
        return rv.Viewer(mode, recording_id, process=f"bridge-{robot}")
    except OSError as exc:  # e.g. save:PATH in a directory that cannot be made
        raise RuntimeError(f"rerun {mode!r}: cannot open the recording: {exc}") from None


def run_bridge(cfg: BridgeConfig, session_cfg: SessionConfig, time_scale: float = 1.0,
               state_dir: str | Path | None = None, driver_kind: str | None = None,
               stop_event: threading.Event | None = None,
               on_ready: Callable[[ReadyInfo], None] | None = None,
               driver_factory: Callable[[object, str], Driver] | None = None,
               peer_wait_s: float = 2.0, rerun: str = "off", rerun_id: str = "odvs") -> dict:
    """Run the bridge of ``cfg.robot`` until ``stop_event`` is set; return the final counters.

    ``rerun``/``rerun_id``: the ``viewer.recording`` mode and the recording id shared by the
    processes of one run (off: nothing recorded, rerun never imported). ``driver_kind`` overrides
    ``cfg.driver`` (``driver_factory`` overrides both). The viewer is opened once
    no other bridge of this robot is found, and closed after the node's last log.

    Raises ``EpochStoreError`` (bad state dir / store), ``RuntimeError`` (session, Rerun sink or
    hub), ``ValueError`` (unknown driver, bad ``rerun`` mode), ``BridgeConflictError`` (a bridge of
    this robot is already alive)."""
    stop_event = stop_event or threading.Event()
    clock = ScaledClock(time_scale)
    with contextlib.ExitStack() as stack:
        store = EpochStore.in_dir(state_dir, cfg.robot)
        stack.callback(store.close)
        session = open_session(session_cfg)
        stack.callback(session.close)
        if session_cfg.connect:
            if not wait_for_peers(session, 1, peer_wait_s):
                log.warning("no peer reached yet at %s; continuing (peers may join later)",
                            ", ".join(session_cfg.connect))
        # the query ends as soon as every peer answered; the bound only matters on a loaded machine,
        # where 0.5 s once let a second bridge of the same robot start
        if _other_bridge_alive(session, cfg.robot, max(0.5, peer_wait_s)):
            raise BridgeConflictError(f"another bridge of robot {cfg.robot} is alive "
                                      f"({keys.alive_bridge(cfg.robot)}): one arbiter per robot")
        viewer = _open_viewer(rerun, rerun_id, cfg.robot)
        stack.callback(viewer.close)
        driver = driver_factory(session, cfg.robot) if driver_factory else \
            make_driver(driver_kind or cfg.driver, session, cfg.robot, cfg)
        node = BridgeNode(cfg, session, clock, store, driver, viewer)
        try:
            node.start()
            if on_ready is not None:
                on_ready(ReadyInfo(cfg.robot, store.highest, session_cfg.listen, session_cfg.connect,
                                   clock.scale, str(store.path) if store.path else None))
            node.run(stop_event)
        finally:
            node.close()
        return node.summary()
