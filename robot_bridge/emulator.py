"""A reference robot that obeys RBP/1 (``rbp.py``): for tests, and for firmware authors to compare with.

- ``RobotModel`` is the robot's logic, pure (time passed in, bytes in and out): the drop rules, the
  sequence window with its seq-1 restart, the TTL stop, the latched e-stop and a unicycle
  (differential-drive) body integrated exactly (arcs) from the applied vx and wz; vy is ignored.
  Every dropped datagram is counted by its reason.
- ``RobotEmulator`` puts it on a UDP socket with one thread: receives commands, answers with
  telemetry at a fixed rate to the source of the last command datagram that passed the CRC.
  Use ``start()``/``stop()`` (or ``with``), read ``state()``.
- ``odvs-bridge emulate-robot --listen 127.0.0.1:9000`` runs one as a process (``cli.py``).

The model applies a velocity at once (no ramp): the bridge's ``Motion`` already limits it, and an
instant response makes the stop times in tests exact.
"""
from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import dataclass, field

from . import rbp

COUNTERS = ("accepted", "restarts", "stale", *rbp.REASONS, "ttl_stops", "estops", "clears", "ignored_estopped",
            "telemetry_sent", "telemetry_errors")


@dataclass(frozen=True)
class EmulatorState:
    """A snapshot. Times are the emulator's clock (monotonic seconds); ``rest_since`` is when the
    robot last came to rest (None while it moves), e.g. exactly the TTL deadline after a lapse."""

    t: float
    x: float
    y: float
    yaw: float
    v: float
    w: float
    estopped: bool
    watchdog_stopped: bool
    fault: bool
    last_seq: int | None
    rest_since: float | None
    peer: tuple[str, int] | None
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def moving(self) -> bool:
        return self.v != 0.0 or self.w != 0.0


class RobotModel:
    """The robot side of RBP/1, rules 1-6 of ``rbp``'s docstring. Not thread-safe (the emulator locks)."""

    def __init__(self, now: float, battery_v: float = 12.6) -> None:
        self.t0 = now
        self.t = now  # integrated up to here
        self.battery_v = battery_v
        self.x = self.y = self.yaw = 0.0
        self.v = self.w = 0.0
        self.last_seq: int | None = None
        self.deadline = -math.inf  # TTL of the last accepted command
        self.estopped = False
        self.fault = False
        self.watchdog_stopped = True  # nothing commanded yet
        self.rest_since: float | None = now
        self.counters = {name: 0 for name in COUNTERS}

    # --- the body ----------------------------------------------------------------------------------
    def _integrate(self, until: float) -> None:
        dt = until - self.t
        if dt <= 0:
            return
        v, w, th = self.v, self.w, self.yaw
        if v or w:
            if abs(w) < 1e-9:
                self.x += v * math.cos(th) * dt
                self.y += v * math.sin(th) * dt
            else:  # exact arc of radius v/w
                th2 = th + w * dt
                self.x += v / w * (math.sin(th2) - math.sin(th))
                self.y -= v / w * (math.cos(th2) - math.cos(th))
                self.yaw = math.atan2(math.sin(th2), math.cos(th2))
        self.t = until

    def _set_velocity(self, v: float, w: float, now: float) -> None:
        if (v or w) and not (self.v or self.w):
            self.rest_since = None
        elif not (v or w) and (self.v or self.w):
            self.rest_since = now
        self.v, self.w = v, w

    def advance(self, now: float) -> None:
        """Integrate to ``now``, stopping exactly at the TTL deadline if it passed."""
        if now >= self.deadline and not self.watchdog_stopped:
            self._integrate(self.deadline)
            if self.v or self.w:
                self.counters["ttl_stops"] += 1
            self._set_velocity(0.0, 0.0, self.deadline)
            self.watchdog_stopped = True
        self._integrate(now)

    # --- datagrams ---------------------------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> tuple[str, bool]:
        """(verdict, passed_crc): verdict ``accepted``, ``stale`` or an ``rbp.REASONS`` drop reason;
        ``passed_crc`` says whether its sender should get the telemetry (rule 6)."""
        self.advance(now)
        try:
            c = rbp.decode_command(data)
        except rbp.RbpError as exc:
            self.counters[exc.reason] += 1
            return exc.reason, exc.reason == "value"
        restart = c.seq == 1
        if not restart and self.last_seq is not None and not rbp.seq_newer(c.seq, self.last_seq):
            self.counters["stale"] += 1
            return "stale", True
        if restart and self.last_seq is not None:
            self.counters["restarts"] += 1
        self.counters["accepted"] += 1
        self.last_seq = c.seq
        self.deadline = now + c.ttl_ms / 1000.0
        self.watchdog_stopped = False
        if c.estop:
            if not self.estopped:
                self.counters["estops"] += 1
            self.estopped = True
            self._set_velocity(0.0, 0.0, now)
        elif c.clear_estop:
            if self.estopped:
                self.counters["clears"] += 1
            self.estopped = False
            self._set_velocity(0.0, 0.0, now)  # clearing never moves the robot
        elif self.estopped or self.fault:
            if c.enable and (c.vx or c.wz):
                self.counters["ignored_estopped"] += 1
            self._set_velocity(0.0, 0.0, now)
        elif c.enable:
            self._set_velocity(float(c.vx), float(c.wz), now)
        else:
            self._set_velocity(0.0, 0.0, now)
        return "accepted", True

    def set_fault(self, on: bool, now: float) -> None:
        """A platform fault (tests): at rest and FAULT reported while on."""
        self.advance(now)
        self.fault = bool(on)
        if on:
            self._set_velocity(0.0, 0.0, now)

    def status(self) -> int:
        return ((rbp.ESTOPPED if self.estopped else 0) | (rbp.WATCHDOG_STOPPED if self.watchdog_stopped else 0)
                | (rbp.FAULT if self.fault else 0))

    def telemetry(self, now: float) -> rbp.TelemetryDatagram:
        self.advance(now)
        return rbp.TelemetryDatagram(status=self.status(), ack_seq=self.last_seq or 0,
                                     t_ms=int((now - self.t0) * 1000) % rbp.SEQ_MOD, x=self.x, y=self.y,
                                     yaw=self.yaw, vx=self.v, wz=self.w, battery_v=self.battery_v)


class RobotEmulator:
    """``RobotModel`` on a UDP socket, in one daemon thread.

    ``listen``: (host, port); port 0 picks a free one (read ``address`` after ``start``).
    ``telemetry_hz``: telemetry rate (0: none)."""

    def __init__(self, listen: tuple[str, int] = ("127.0.0.1", 0), telemetry_hz: float = 20.0,
                 battery_v: float = 12.6, clock=time.monotonic) -> None:
        if not (telemetry_hz >= 0 and math.isfinite(telemetry_hz)):
            raise ValueError(f"telemetry_hz must be >= 0, got {telemetry_hz!r}")
        self.listen = listen
        self.telemetry_hz = float(telemetry_hz)
        self.clock = clock
        self.model = RobotModel(clock(), battery_v)
        self.peer: tuple[str, int] | None = None
        self._wall_offset = time.time() - clock()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self.address: tuple[str, int] | None = None

    def __enter__(self) -> "RobotEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> "RobotEmulator":
        host, port = self.listen
        info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        sock = socket.socket(info[0], socket.SOCK_DGRAM)
        try:
            sock.bind(info[4])
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self.address = sock.getsockname()[:2]
        self._thread = threading.Thread(target=self._run, name="rbp-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def wall(self, t: float) -> float:
        """An emulator clock time as Unix time."""
        return t + self._wall_offset

    def set_fault(self, on: bool) -> None:
        with self._lock:
            self.model.set_fault(on, self.clock())

    def state(self) -> EmulatorState:
        with self._lock:
            m = self.model
            now = self.clock()
            m.advance(now)
            return EmulatorState(t=now, x=m.x, y=m.y, yaw=m.yaw, v=m.v, w=m.w, estopped=m.estopped,
                                 watchdog_stopped=m.watchdog_stopped, fault=m.fault, last_seq=m.last_seq,
                                 rest_since=m.rest_since, peer=self.peer, counters=dict(m.counters))

    def _run(self) -> None:
        sock = self._sock
        assert sock is not None
        period = 1.0 / self.telemetry_hz if self.telemetry_hz > 0 else math.inf
        next_telemetry = self.clock() + period
        while not self._stop.is_set():
            now = self.clock()
            sock.settimeout(max(0.001, min(next_telemetry - now, 0.1)))
            try:
                data, addr = sock.recvfrom(2048)
            except socket.timeout:
                data, addr = None, None
            except OSError:
                if self._stop.is_set():
                    return
                time.sleep(0.01)
                continue
            now = self.clock()
            out = None
            with self._lock:
                if data is not None:
                    _, reply = self.model.receive(data, now)
                    if reply:
                        self.peer = addr[:2]
                if now >= next_telemetry:
                    next_telemetry += period
                    if next_telemetry < now:  # fell behind: no burst of catch-up telemetry
                        next_telemetry = now + period
                    if self.peer is not None:
                        out = (rbp.encode_telemetry(self.model.telemetry(now)), self.peer)
            if out is not None:
                try:
                    sock.sendto(*out)
                    ok = True
                except OSError:
                    ok = False
                with self._lock:
                    self.model.counters["telemetry_sent" if ok else "telemetry_errors"] += 1
