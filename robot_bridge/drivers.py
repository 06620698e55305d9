"""Drivers: the last step from the safety core's output (v, w) to a platform.

A driver only transports what ``Motion`` decided (already clamped, ramped, watchdogged); it never
decides anything itself, so every driver gets the same safety core. The node calls ``send`` from
its control-loop thread only.

- ``SimDriver``: the simulated platform, ``WheelCommand`` on ``odvs/sim/robot/<r>/cmd_vel``.
  Congestion DROP (a late velocity is worse than none: the next one follows within a period),
  priority REAL_TIME, express (no batching delay).
- ``UdpDriver``: a custom WLAN robot speaking RBP/1 (``rbp.py``): one 28-byte datagram per ``send``,
  telemetry read by a background thread.
- ``RecordingDriver``: in memory, for tests.

Optional method ``estop(latched)``: the node calls it on every control-loop pass, before ``send``,
with the core's e-stop latch, if the driver has it. A platform with its own latch (RBP/1) uses it to
latch and clear the robot's e-stop; ``SimDriver`` has none (the zeros suffice).

Optional method ``odometry() -> robot_bridge.odometry.OdometryReport | None``: the robot's own
odometry as the driver reads it; the node asks on every pass and shows it (lease state, log,
recording). ``Ros2Driver`` (``robot_bridge.ros2``, rmw_zenoh and zenoh-bridge-ros2dds) has it.
"""
from __future__ import annotations

import logging
import math
import socket
import threading
import time
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from protocol import keys
from protocol.messages import WheelCommand, encode

from . import rbp

if TYPE_CHECKING:
    from .config import BridgeConfig

DRIVER_KINDS = ("sim", "udp", "ros2")
log = logging.getLogger("odvs.bridge")


@runtime_checkable
class Driver(Protocol):
    def send(self, v: float, w: float) -> None:
        """Apply body velocities v (m/s) and w (rad/s) now."""

    def close(self) -> None:
        """Release the driver's resources (the node sends a zero command before)."""


class SimDriver:
    """Publishes ``WheelCommand`` for the simulated world (simworld subscribes to it)."""

    def __init__(self, session, robot: str) -> None:
        import zenoh

        self.robot = keys.check_id("robot", robot)
        self.seq = 0
        self._pub = session.declare_publisher(
            keys.sim_cmd_vel(robot), encoding=zenoh.Encoding("application/msgpack"),
            congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME, express=True)

    def send(self, v: float, w: float) -> None:
        if self._pub is None:
            raise RuntimeError("SimDriver: send after close")
        self.seq += 1
        self._pub.put(encode(WheelCommand(robot=self.robot, seq=self.seq, v=float(v), w=float(w),
                                          t_wall=time.time())))

    def close(self) -> None:
        if self._pub is not None:
            self._pub.undeclare()
            self._pub = None


class RecordingDriver:
    """Keeps every (v, w) sent, with the monotonic time of sending (tests)."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, float, float]] = []
        self.closed = False

    def send(self, v: float, w: float) -> None:
        self.sent.append((time.monotonic(), float(v), float(w)))

    def close(self) -> None:
        self.closed = True


class UdpDriver:
    """RBP/1 over UDP to one robot at ``(host, port)``.

    - ``send(v, w)``: one command datagram: the next seq, ``ttl_ms``, ENABLE, (v, 0, w); while the
      e-stop is latched, ESTOP and zeros instead, whatever was asked.
    - On construction a seq-1 stop datagram (flags 0, zeros): the robot restarts its sequence
      window (rule 2 of ``rbp``). If the robot's telemetry later acknowledges a seq newer than any
      this driver sent (it remembers a previous bridge's higher seq and drops ours as stale), the
      driver restarts the same way, at most once per ``RESTART_HOLDOFF_S``.
    - ``estop(latched)``: on the change to latched, an ESTOP datagram at once; on the change to
      clear, a CLEAR_ESTOP datagram at once (it never moves the robot). Each is repeated on the
      following passes (at most ``ESTOP_REPEATS``) until the telemetry confirms the robot's latch,
      a clear only while the output is at rest.
    - ``close()``: a stop datagram (flags 0, zeros; ESTOP if latched), then the reader is stopped and
      the socket closed.
    - A reader thread (daemon, stopped by ``close``) keeps ``telemetry`` (the last good one) and
      ``telemetry_at`` (monotonic). Bad datagrams and send errors are counted in ``counters`` and
      logged at most once per ``LOG_EVERY_S`` per kind; nothing raises into the control loop.
    """

    RESTART_HOLDOFF_S = 0.5
    ESTOP_REPEATS = 20
    LOG_EVERY_S = 5.0
    SILENT_S = 1.0  # no telemetry for this long: logged once, as is its return

    def __init__(self, host: str, port: int, ttl_ms: int = 300, robot: str = "r1") -> None:
        if not 1 <= int(port) <= 65535:
            raise ValueError(f"UdpDriver: port must be in 1..65535, got {port!r}")
        if not 1 <= int(ttl_ms) <= rbp.TTL_MAX_MS:
            raise ValueError(f"UdpDriver: ttl_ms must be in 1..{rbp.TTL_MAX_MS}, got {ttl_ms!r}")
        try:
            family, _, _, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        except socket.gaierror as exc:
            raise RuntimeError(f"UdpDriver: cannot resolve robot address {host}:{port}: {exc}") from None
        self.robot = robot
        self.target = (host, int(port))
        self.ttl_ms = int(ttl_ms)
        self.seq = 0  # the last seq sent
        self.counters = {"sent": 0, "send_errors": 0, "restarts": 0, "telemetry": 0,
                         **{f"bad_telemetry_{r}": 0 for r in rbp.REASONS}, "receive_errors": 0}
        self.telemetry: rbp.TelemetryDatagram | None = None
        self.telemetry_at: float | None = None
        self._lock = threading.Lock()  # seq, counters, telemetry: the reader thread and the control loop
        self._latched = False
        self._estop_seq = 0  # seq of the last ESTOP / CLEAR_ESTOP datagram sent
        self._estop_left = 0  # repeats left until the telemetry confirms
        self._resting = True  # the last velocity sent was zero
        self._restart = False
        self._restarted_at = -math.inf
        self._logged_at: dict[str, float] = {}
        self._silent = False
        self._closed = threading.Event()
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.connect(addr)  # only the robot's datagrams reach us
            self._sock.settimeout(0.1)
        except OSError as exc:
            self._sock.close()
            raise RuntimeError(f"UdpDriver: cannot reach {host}:{port}: {exc}") from None
        self._reader = threading.Thread(target=self._read, name=f"rbp-telemetry-{robot}", daemon=True)
        self._reader.start()
        log.info("driver udp: RBP/1 to %s:%d (ttl %d ms), from %s:%d", host, port, self.ttl_ms,
                 *self._sock.getsockname()[:2])
        self._transmit(0, 0.0, 0.0, restart=True)

    # --- sending (the control-loop thread) ------------------------------------------------------
    def _log_limited(self, kind: str, msg: str, *args) -> None:
        now = time.monotonic()
        if now - self._logged_at.get(kind, -math.inf) >= self.LOG_EVERY_S:
            self._logged_at[kind] = now
            log.warning(msg, *args)

    def _transmit(self, flags: int, v: float, w: float, restart: bool = False) -> int:
        with self._lock:
            if restart or self._restart:
                if not restart:  # a stop first, with seq 1, then this datagram
                    self.counters["restarts"] += 1
                self._restarted_at = time.monotonic()  # telemetry in flight still shows the old ack
                self._restart = False
                self.seq = 1
                datagrams = [rbp.CommandDatagram(seq=1, flags=0, ttl_ms=self.ttl_ms)]
                if not restart:
                    self.seq = 2
                    datagrams.append(rbp.CommandDatagram(seq=2, flags=flags, ttl_ms=self.ttl_ms, vx=v, wz=w))
            else:
                self.seq = rbp.next_seq(self.seq)
                datagrams = [rbp.CommandDatagram(seq=self.seq, flags=flags, ttl_ms=self.ttl_ms, vx=v, wz=w)]
            seq = self.seq
        for d in datagrams:
            try:
                self._sock.send(rbp.encode_command(d))
                ok = True
            except OSError as exc:  # e.g. ECONNREFUSED from an earlier ICMP: the next tick retries
                ok = False
                self._log_limited("send", "driver udp: send to %s:%d failed: %r", *self.target, exc)
            with self._lock:
                self.counters["sent" if ok else "send_errors"] += 1
        return seq

    def send(self, v: float, w: float) -> None:
        if self._closed.is_set():
            raise RuntimeError("UdpDriver: send after close")
        if self._latched:
            self._transmit(rbp.ESTOP, 0.0, 0.0)
            self._resting = True
            return
        v, w = float(v), float(w)
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError(f"UdpDriver: non-finite velocity ({v!r}, {w!r})")
        self._transmit(rbp.ENABLE, v, w)
        self._resting = v == 0.0 and w == 0.0

    def estop(self, latched: bool) -> None:
        """The core's e-stop latch, on every control-loop pass."""
        if self._closed.is_set():
            return
        latched = bool(latched)
        if latched != self._latched:
            self._latched = latched
            self._estop_left = self.ESTOP_REPEATS
            self._estop_seq = self._transmit(rbp.ESTOP if latched else rbp.CLEAR_ESTOP, 0.0, 0.0)
            log.warning("driver udp: %s the robot's e-stop (seq %d)", "latching" if latched else "clearing",
                        self._estop_seq)
            return
        if self._estop_left <= 0 or self._confirmed() or (not latched and not self._resting):
            return
        self._estop_left -= 1
        self._estop_seq = self._transmit(rbp.ESTOP if latched else rbp.CLEAR_ESTOP, 0.0, 0.0)

    def _confirmed(self) -> bool:
        with self._lock:
            t = self.telemetry
        if t is None or rbp.seq_newer(self._estop_seq, t.ack_seq):
            return False  # no telemetry yet about that datagram
        if t.estopped == self._latched:
            self._estop_left = 0
            return True
        return False

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._transmit(rbp.ESTOP if self._latched else 0, 0.0, 0.0)
        self._closed.set()
        self._reader.join(timeout=1.0)
        self._sock.close()
        c = self.counters
        bad = sum(c[f"bad_telemetry_{r}"] for r in rbp.REASONS)
        t = self.telemetry
        log.info("driver udp: closed; sent %d datagrams (%d send errors, %d restarts); telemetry %d (%d bad)%s",
                 c["sent"], c["send_errors"], c["restarts"], c["telemetry"], bad,
                 "" if t is None else f"; robot last acked seq {t.ack_seq}, status 0x{t.status:02x}")

    # --- telemetry (the reader thread) ----------------------------------------------------------
    def _read(self) -> None:
        while not self._closed.is_set():
            try:
                data = self._sock.recv(2048)
            except socket.timeout:
                self._check_silence()
                continue
            except OSError as exc:  # ECONNREFUSED: nobody listens at the robot's address (yet)
                if self._closed.is_set():
                    return
                with self._lock:
                    self.counters["receive_errors"] += 1
                self._log_limited("recv", "driver udp: no robot at %s:%d? (%r)", *self.target, exc)
                self._closed.wait(0.05)
                continue
            try:
                t = rbp.decode_telemetry(data)
            except rbp.RbpError as exc:
                with self._lock:
                    self.counters[f"bad_telemetry_{exc.reason}"] += 1
                self._log_limited(f"bad_{exc.reason}", "driver udp: dropped bad telemetry: %s", exc)
                continue
            self._take(t)

    def _take(self, t: rbp.TelemetryDatagram) -> None:
        now = time.monotonic()
        with self._lock:
            prev = self.telemetry
            self.telemetry, self.telemetry_at = t, now
            self.counters["telemetry"] += 1
            if (rbp.seq_newer(t.ack_seq, self.seq) and not self._restart
                    and now - self._restarted_at >= self.RESTART_HOLDOFF_S):
                self._restart = True  # the robot remembers a newer seq than ours: start over at 1
                self._restarted_at = now
            restart, seq = self._restart, self.seq
        if prev is None or self._silent:
            log.info("driver udp: robot at %s:%d answers (status 0x%02x, acked seq %d)", *self.target,
                     t.status, t.ack_seq)
            self._silent = False
        elif t.status & (rbp.ESTOPPED | rbp.FAULT) != prev.status & (rbp.ESTOPPED | rbp.FAULT):
            log.warning("driver udp: robot status now%s%s", " E-STOPPED" if t.estopped else "",
                        " FAULT" if t.fault else "" if t.estopped else " ok")
        if restart:
            log.warning("driver udp: the robot acknowledged seq %d, newer than ours (%d): restarting at seq 1",
                        t.ack_seq, seq)

    def _check_silence(self) -> None:
        at = self.telemetry_at
        if at is not None and not self._silent and time.monotonic() - at > self.SILENT_S:
            self._silent = True
            log.warning("driver udp: no telemetry from %s:%d for %.1f s", *self.target, self.SILENT_S)


def make_driver(kind: str, session, robot: str, cfg: "BridgeConfig | None" = None, ros2=None) -> Driver:
    """The driver ``kind`` for ``robot``; ``udp`` takes its target and TTL from ``cfg``, ``ros2``
    its robot from ``ros2`` (a ``robot_bridge.ros2.Ros2Config``, the ``[ros2]`` table)."""
    if kind == "sim":
        return SimDriver(session, robot)
    if kind == "ros2":
        from .ros2 import Ros2Config, make_ros2_driver
        return make_ros2_driver(session, ros2 if ros2 is not None else Ros2Config())
    if kind == "udp":
        if cfg is None or not cfg.udp_host or not cfg.udp_port:
            raise ValueError("driver 'udp' needs bridge.udp_host and bridge.udp_port")
        return UdpDriver(cfg.udp_host, cfg.udp_port, ttl_ms=cfg.udp_ttl_ms, robot=robot)
    raise ValueError(f"driver {kind!r} is not built (available: {', '.join(DRIVER_KINDS)})")
