"""RBP/1 robots: the reference robot's rules (``RobotModel``, pure, exact times), the ``UdpDriver``
against the in-process ``RobotEmulator`` (motion, stale and corrupt datagrams, TTL stop, e-stop,
seq wrap and restart, bad telemetry), the ``udp`` configuration, and the safety test of issue 5: a
real ``odvs-bridge run --driver udp`` process against an ``odvs-bridge emulate-robot`` process:
agent processes claim and drive; one hangs (the bridge's watchdog stops the robot), one is killed
(at rest within watchdog + TTL), the bridge's e-stop latches the robot's, and finally the bridge is
killed (the robot's own TTL stops it).

Everything is on 127.0.0.1: UDP ports are picked by binding port 0, Zenoh ports with
``free_port``. Every loop is bounded in count and time; every process is ended by its PID; every
socket, driver and emulator is closed. Measured stop times are printed (``-s``).
"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from runtime.session import free_port
from robot_bridge import rbp
from robot_bridge.config import BridgeConfig, BridgeConfigError, load_bridge_config
from robot_bridge.drivers import DRIVER_KINDS, UdpDriver, make_driver
from robot_bridge.emulator import RobotEmulator, RobotModel

from runtime.wait import wait_until

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}
SLACK_S = 0.25  # scheduling noise on a shared 2-core machine




def cmd(seq: int, flags: int = rbp.ENABLE, ttl_ms: int = 300, vx: float = 0.0, wz: float = 0.0) -> bytes:
    return rbp.encode_command(rbp.CommandDatagram(seq=seq, flags=flags, ttl_ms=ttl_ms, vx=vx, wz=wz))


# --- the robot's rules, pure ----------------------------------------------------------------------------
def test_model_applies_velocity_and_stops_exactly_at_the_ttl():
    m = RobotModel(now=10.0)
    assert m.watchdog_stopped and m.status() == rbp.WATCHDOG_STOPPED
    assert m.receive(cmd(1, vx=0.5, ttl_ms=200), 10.0) == ("accepted", True)
    assert (m.v, m.w, m.watchdog_stopped, m.rest_since) == (0.5, 0.0, False, None)
    m.advance(10.1)
    assert m.x == pytest.approx(0.05) and m.v == 0.5
    m.advance(11.0)  # lapsed at 10.2: stopped there, not later
    assert (m.v, m.watchdog_stopped, m.rest_since) == (0.0, True, 10.2)
    assert m.x == pytest.approx(0.1) and m.counters["ttl_stops"] == 1
    t = m.telemetry(11.0)
    assert t.status == rbp.WATCHDOG_STOPPED and t.ack_seq == 1 and t.t_ms == 1000 and t.vx == 0.0
    # a newer command restarts motion; each one extends the deadline from its own arrival
    m.receive(cmd(2, vx=0.2, ttl_ms=300), 12.0)
    m.receive(cmd(3, vx=0.2, ttl_ms=300), 12.25)
    m.advance(12.5)
    assert m.v == pytest.approx(0.2) and not m.watchdog_stopped
    m.advance(12.56)
    assert m.v == 0.0 and m.rest_since == pytest.approx(12.55)


def test_model_integrates_a_unicycle_exactly():
    m = RobotModel(now=0.0)
    m.receive(cmd(1, vx=1.0, wz=1.0, ttl_ms=60000), 0.0)
    m.advance(math.pi)  # half a circle of radius 1, counter-clockwise
    assert (m.x, m.y, abs(m.yaw)) == (pytest.approx(0.0, abs=1e-6), pytest.approx(2.0), pytest.approx(math.pi))
    m.receive(cmd(2, vx=0.0, wz=-2.0, ttl_ms=60000), math.pi)  # turn on the spot
    m.advance(math.pi + math.pi / 4)
    assert m.yaw == pytest.approx(math.pi / 2) and m.y == pytest.approx(2.0)


def test_model_drops_stale_and_malformed_and_counts_them():
    m = RobotModel(now=0.0)
    m.receive(cmd(10, vx=0.3), 0.0)
    for seq in (10, 9, 3, 0x80000010):  # duplicate, replays, half the space ahead = behind
        assert m.receive(cmd(seq, vx=-0.5), 0.01) == ("stale", True)
    assert m.receive(b"RB\x01" + bytes(5), 0.01) == ("length", False)
    assert m.receive(b"XX" + cmd(11)[2:], 0.01) == ("magic", False)
    bad = bytearray(cmd(11, vx=-0.5))
    bad[14] ^= 0x40
    assert m.receive(bytes(bad), 0.01) == ("crc", False)
    zero_seq = rbp.COMMAND_MAGIC + bytes([1, 1]) + bytes(20)
    assert m.receive(zero_seq + rbp.crc32(zero_seq).to_bytes(4, "little"), 0.01) == ("value", True)
    assert m.v == pytest.approx(0.3) and m.last_seq == 10
    assert {k: m.counters[k] for k in ("accepted", "stale", "length", "magic", "crc", "value")} == \
        {"accepted": 1, "stale": 4, "length": 1, "magic": 1, "crc": 1, "value": 1}
    assert m.receive(cmd(11, vx=0.1), 0.02) == ("accepted", True) and m.v == pytest.approx(0.1)


def test_model_seq_wraps_and_seq_1_restarts():
    m = RobotModel(now=0.0)
    for i, seq in enumerate((0xFFFFFFFE, 0xFFFFFFFF, 2, 3)):
        assert m.receive(cmd(seq, vx=0.1), i * 0.01)[0] == "accepted"
    assert m.receive(cmd(0xFFFFFFFF), 0.05)[0] == "stale"
    assert m.receive(cmd(1, flags=0), 0.06)[0] == "accepted"  # the sender restarted
    assert m.counters["restarts"] == 1 and m.last_seq == 1 and m.v == 0.0
    assert m.receive(cmd(2, vx=0.2), 0.07)[0] == "accepted" and m.v == pytest.approx(0.2)


def test_model_estop_latches_until_clear_and_clear_never_moves():
    m = RobotModel(now=0.0)
    m.receive(cmd(1, vx=0.4), 0.0)
    m.receive(cmd(2, flags=rbp.ESTOP | rbp.ENABLE, vx=0.4), 0.1)
    assert m.estopped and m.v == 0.0 and m.rest_since == 0.1
    m.receive(cmd(3, vx=0.4), 0.2)
    m.receive(cmd(4, flags=rbp.ESTOP | rbp.CLEAR_ESTOP), 0.3)  # e-stop wins
    m.receive(cmd(1, vx=0.4), 0.35)  # a restart does not clear the latch
    assert m.estopped and m.v == 0.0 and m.counters["ignored_estopped"] == 2
    m.advance(5.0)  # the latch outlives any TTL lapse
    assert m.estopped and m.status() == rbp.ESTOPPED | rbp.WATCHDOG_STOPPED
    m.receive(cmd(2, flags=rbp.CLEAR_ESTOP | rbp.ENABLE, vx=0.4), 5.0)
    assert not m.estopped and m.v == 0.0 and not m.watchdog_stopped
    m.receive(cmd(3, vx=0.4), 5.1)
    assert m.v == pytest.approx(0.4)
    assert (m.counters["estops"], m.counters["clears"]) == (1, 1)
    m.set_fault(True, 5.2)
    m.receive(cmd(4, vx=0.4), 5.3)
    assert m.v == 0.0 and m.status() & rbp.FAULT


# --- the driver against the in-process emulator ---------------------------------------------------------
@pytest.fixture
def emu():
    e = RobotEmulator(("127.0.0.1", 0), telemetry_hz=50.0).start()
    yield e
    e.stop()


@pytest.fixture
def raw():
    """A plain UDP socket of the test: a second sender (replays, corruption) or a fake robot."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(1.0)
    yield s
    s.close()


def drive(d: UdpDriver, v: float, w: float, seconds: float, period: float = 0.02, emu=None) -> None:
    """Send (v, w) every ``period`` for ``seconds``; with ``emu``, then wait until the emulator has
    taken the last datagram (UDP is asynchronous: on a busy machine it may still be on its way)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        d.send(v, w)
        time.sleep(period)  # pacing: a command every period, as the node sends them
    if emu is not None:
        wait_until(lambda: emu.state().last_seq == d.seq, 10.0, f"the emulator taking seq {d.seq}",
                   detail=emu.state)


def test_driver_moves_the_robot_and_hears_its_telemetry(emu):
    d = UdpDriver(*emu.address, ttl_ms=300)
    try:
        wait_until(lambda: emu.state().last_seq == 1, 10.0, "the driver's seq-1 stop on construction")
        drive(d, 0.3, 0.5, 0.3, emu=emu)
        s = emu.state()
        assert (s.v, s.w) == (pytest.approx(0.3), 0.5) and s.x > 0.03 and s.yaw > 0.05
        assert s.counters["accepted"] == d.seq and s.counters["stale"] == 0
        t = wait_until(lambda: d.telemetry if d.telemetry and d.telemetry.ack_seq == d.seq else None, 10.0,
                       "telemetry acknowledging the last command")
        assert t is not None and t.status == 0 and t.vx == pytest.approx(0.3) and t.x > 0
        assert t.battery_v == pytest.approx(12.6)
        assert d.counters["telemetry"] > 3 and d.counters["sent"] == d.seq
        assert sum(v for k, v in d.counters.items() if k.startswith("bad_")) == 0
    finally:
        d.close()
    assert not d._reader.is_alive()
    # close sent a stop: UDP is asynchronous, so wait (bounded) for the emulator to have taken it
    s = wait_until(lambda: (st := emu.state()).v == 0.0 and st.counters["accepted"] == d.seq and st, 10.0,
                   "the emulator taking close's stop", detail=emu.state)
    assert s and s.v == 0.0 and s.counters["accepted"] == d.seq, emu.state()
    with pytest.raises(RuntimeError, match="after close"):
        d.send(0.1, 0.0)


def test_replayed_and_older_datagrams_are_dropped_and_counted(emu, raw):
    d = UdpDriver(*emu.address)
    try:
        drive(d, 0.2, 0.0, 0.15)
        while d.seq < 8:  # (a loaded machine sends fewer in 0.15 s) enough history for the replays below
            drive(d, 0.2, 0.0, 0.02)
        wait_until(lambda: emu.state().last_seq == d.seq, 10.0, f"the emulator taking seq {d.seq}")
        last = d.seq
        for seq in (last, last - 1, last - 5, 2):  # a duplicate and replays, reversing the robot
            raw.sendto(cmd(seq, vx=-0.5), emu.address)
        wait_until(lambda: emu.state().counters["stale"] == 4, 10.0, "4 stale datagrams counted", detail=emu.state)
        s = emu.state()
        assert s.v == pytest.approx(0.2) and s.last_seq == last and s.counters["accepted"] == last
        d.send(0.2, 0.0)
        wait_until(lambda: emu.state().last_seq == last + 1, 10.0, "the next command accepted")
    finally:
        d.close()


def test_corrupt_datagrams_are_dropped_by_reason(emu, raw):
    d = UdpDriver(*emu.address)
    try:
        drive(d, 0.1, 0.0, 0.1, emu=emu)
        good = cmd(d.seq + 1, vx=-0.4)
        flipped = [bytes(good[:i]) + bytes([good[i] ^ 0x10]) + good[i + 1:] for i in (0, 2, 5, 13, 26)]
        for data in (*flipped, good[:20], good + b"x", b""):
            raw.sendto(data, emu.address)
        want = {"magic": 1, "version": 1, "crc": 3, "length": 3}
        wait_until(lambda: all(emu.state().counters[k] == n for k, n in want.items()), 10.0,
                   f"the corrupt datagrams counted by reason {want}", detail=emu.state)
        assert emu.state().v == pytest.approx(0.1)
        raw.sendto(good, emu.address)  # the same seq, intact: the corrupt copies consumed nothing
        wait_until(lambda: emu.state().v == pytest.approx(-0.4), 10.0, "the intact datagram applied")
    finally:
        d.close()


def test_ttl_lapse_stops_the_robot_within_ttl(emu):
    d = UdpDriver(*emu.address, ttl_ms=200)
    try:
        wait_until(lambda: emu.state().last_seq == 1, 10.0, "the driver's seq-1 stop on construction")
        t_send = time.monotonic()  # the emulator's clock is time.monotonic too
        d.send(0.3, 0.0)  # and then nothing, as if the bridge had died
        wait_until(lambda: emu.state().moving, 10.0, "the robot moving")
        # the TTL is the emulator's own clock; this only bounds how long we look
        s = wait_until(lambda: (lambda st: st if not st.moving else None)(emu.state()), 10.0, "the robot at rest", 0.005)
        t_seen = time.monotonic()
        assert s is not None and s.watchdog_stopped and s.counters["ttl_stops"] == 1
        print(f"\nTTL 200 ms: send -> robot at rest {(s.rest_since - t_send) * 1e3:.1f} ms "
              f"(seen after {(t_seen - t_send) * 1e3:.1f} ms)")
        assert 0.2 <= s.rest_since - t_send <= 0.2 + 0.1
        assert s.x == pytest.approx(0.3 * 0.2, abs=0.3 * 0.1)
        t = wait_until(lambda: d.telemetry if d.telemetry and d.telemetry.watchdog_stopped else None, 10.0,
                       "telemetry reporting the TTL stop")
        assert t is not None and t.vx == 0.0
    finally:
        d.close()


def test_estop_latches_and_clears(emu):
    d = UdpDriver(*emu.address)
    try:
        drive(d, 0.3, 0.0, 0.1)
        d.estop(True)  # the core latched: at once, no send needed
        wait_until(lambda: emu.state().estopped, 10.0, "the emulator e-stopped")
        assert emu.state().v == 0.0
        for _ in range(5):  # the node keeps passing; a send while latched is an e-stop with zeros
            d.estop(True)
            d.send(0.3, 0.0)
            time.sleep(0.02)  # pacing, as the node's loop calls it
        assert emu.state().v == 0.0 and emu.state().estopped
        wait_until(lambda: d.telemetry.estopped, 10.0, "telemetry reporting the e-stop")
        d._sock.send(cmd(rbp.next_seq(d.seq), vx=0.3))  # motion from the robot's view: ignored, latched
        d.seq = rbp.next_seq(d.seq)
        wait_until(lambda: emu.state().counters["ignored_estopped"] == 1, 10.0, "the motion ignored while latched")
        assert emu.state().v == 0.0
        d.estop(False)
        wait_until(lambda: not emu.state().estopped, 10.0, "the e-stop cleared")
        assert emu.state().v == 0.0  # a clear never moves the robot
        for _ in range(5):
            d.estop(False)
            time.sleep(0.02)  # pacing, as the node's loop calls it
        drive(d, 0.25, 0.0, 0.06, emu=emu)
        assert emu.state().v == pytest.approx(0.25)
        c = emu.state().counters
        assert (c["estops"], c["clears"]) == (1, 1)
    finally:
        d.close()


def test_seq_wraps_around(emu):
    d = UdpDriver(*emu.address)
    try:
        for seq in (0x70000000, 0xE0000000, 0xFFFFFFFC):  # as after 6.8 years at 20 Hz, each jump newer
            d.seq = seq
            d.send(0.0, 0.0)
            wait_until(lambda: emu.state().last_seq == seq + 1, 10.0, f"seq {seq + 1} accepted")
        drive(d, 0.1, 0.0, 0.15, emu=emu)
        s = emu.state()
        assert d.seq < 100 and s.last_seq == d.seq and s.counters["stale"] == 0 and s.v == pytest.approx(0.1)
    finally:
        d.close()


def test_a_restarted_bridge_is_heard_even_after_a_high_seq(emu):
    old = UdpDriver(*emu.address)
    old.seq = 50000
    drive(old, 0.1, 0.0, 0.05)
    old.close()
    new = UdpDriver(*emu.address)  # its seq-1 stop restarts the robot's window
    try:
        drive(new, 0.2, 0.0, 0.1, emu=emu)
        s = emu.state()
        assert s.counters["restarts"] == 1 and s.counters["stale"] == 0 and s.v == pytest.approx(0.2)
    finally:
        new.close()


def test_driver_restarts_when_the_robot_acks_a_newer_seq_and_counts_bad_telemetry(raw):
    """A fake robot: the test's socket answers the driver with good and bad telemetry."""
    robot = raw.getsockname()
    d = UdpDriver(*robot)
    try:
        hello, peer = raw.recvfrom(64)
        assert rbp.decode_command(hello) == rbp.CommandDatagram(seq=1, flags=0, ttl_ms=300)
        good = rbp.encode_telemetry(rbp.TelemetryDatagram(status=0, ack_seq=1, t_ms=5))
        bad = [good[:30], b"XX" + good[2:], good[:2] + b"\x07" + good[3:], good[:39] + bytes([good[39] ^ 1]),
               rbp.COMMAND_MAGIC + good[2:]]
        for data in bad:
            raw.sendto(data, peer)
        raw.sendto(good, peer)
        wait_until(lambda: d.telemetry is not None, 10.0, "the good telemetry heard")
        assert {k: d.counters[f"bad_telemetry_{k}"] for k in ("length", "magic", "version", "crc")} == \
            {"length": 1, "magic": 2, "version": 1, "crc": 1}
        for _ in range(3):
            d.send(0.1, 0.0)
        assert [rbp.decode_command(raw.recv(64)).seq for _ in range(3)] == [2, 3, 4]
        time.sleep(UdpDriver.RESTART_HOLDOFF_S)  # telemetry right after a restart is not trusted
        # the robot still remembers a previous bridge's seq 70000: ours would all be dropped as stale
        raw.sendto(rbp.encode_telemetry(rbp.TelemetryDatagram(status=0, ack_seq=70000, t_ms=6)), peer)
        wait_until(lambda: d.telemetry.ack_seq == 70000, 10.0, "telemetry acknowledging seq 70000")
        d.send(0.1, 0.0)
        first, second = rbp.decode_command(raw.recv(64)), rbp.decode_command(raw.recv(64))
        assert (first.seq, first.flags, first.vx) == (1, 0, 0.0)  # a stop with seq 1, then the command
        assert (second.seq, second.flags, second.vx) == (2, rbp.ENABLE, pytest.approx(0.1))
        assert d.counters["restarts"] == 1
    finally:
        d.close()
    last = rbp.decode_command(raw.recv(64))
    assert (last.flags, last.vx, last.wz) == (0, 0.0, 0.0)  # close: a stop


def test_driver_without_a_robot_never_raises():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # then closed: nobody listens there (ICMP port unreachable)
    d = UdpDriver("127.0.0.1", port)
    try:
        for _ in range(10):
            d.send(0.1, 0.0)
            d.estop(False)
            time.sleep(0.01)  # pacing: ICMP "port unreachable" answers come back meanwhile
        assert d.telemetry is None and d.counters["sent"] + d.counters["send_errors"] == 11
    finally:
        d.close()
    assert not d._reader.is_alive()


# --- configuration and CLI ------------------------------------------------------------------------------
def test_udp_config_is_validated_by_key(tmp_path):
    assert DRIVER_KINDS == ("sim", "udp", "ros2")
    ok = BridgeConfig(driver="udp", udp_host="127.0.0.1", udp_port=9000)
    assert (ok.driver, ok.udp_host, ok.udp_port, ok.udp_ttl_ms) == ("udp", "127.0.0.1", 9000, 300)
    for kwargs, words in [
        (dict(driver="udp"), "bridge.udp_host: required"),
        (dict(driver="udp", udp_host="robot.local"), "bridge.udp_port: required"),
        (dict(driver="can"), "bridge.driver: expected one of sim, udp, ros2, got 'can'"),
        (dict(udp_port=9000.0), "bridge.udp_port: expected an integer"),
        (dict(udp_port=70000), "bridge.udp_port: expected an integer <= 65535"),
        (dict(udp_ttl_ms=0), "bridge.udp_ttl_ms: expected an integer >= 1"),
        (dict(udp_ttl_ms=80), "bridge.udp_ttl_ms: at least two control periods (100 ms at resend_hz 20)"),
        (dict(udp_host="bad host!"), "bridge.udp_host: expected a host name or an IP address"),
        (dict(udp_host=5), "bridge.udp_host: expected a string"),
    ]:
        with pytest.raises(BridgeConfigError, match=words.replace("(", r"\(").replace(")", r"\)")):
            BridgeConfig(**kwargs)
    assert BridgeConfig(udp_host="::1").udp_host == "::1"
    f = tmp_path / "robot.toml"
    f.write_text('[bridge]\ndriver = "udp"\nudp_host = "127.0.0.1"\nudp_port = 9001\nudp_ttl_ms = 250\n')
    cfg = load_bridge_config(f)
    assert (cfg.driver, cfg.udp_port, cfg.udp_ttl_ms) == ("udp", 9001, 250)
    f.write_text('[bridge]\ndriver = "udp"\nudp_host = "127.0.0.1"\n')
    with pytest.raises(BridgeConfigError, match=f"{f}: bridge.udp_port: required"):
        load_bridge_config(f)


def test_make_driver_builds_the_udp_driver(emu):
    d = make_driver("udp", None, "r1", BridgeConfig(driver="udp", udp_host="127.0.0.1", udp_port=emu.address[1],
                                                    udp_ttl_ms=400))
    try:
        assert isinstance(d, UdpDriver) and d.ttl_ms == 400
        wait_until(lambda: emu.state().last_seq == 1, 10.0, "the driver's seq-1 stop on construction")
    finally:
        d.close()
    with pytest.raises(ValueError, match="udp_host"):
        make_driver("udp", None, "r1")


def run_cli(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "robot_bridge.cli", *args], cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


def test_cli_udp_errors():
    out = run_cli("run", "--driver", "udp", "--listen", "tcp/127.0.0.1:1")
    assert out.returncode == 3 and "bridge.udp_host: required" in out.stderr and "--robot-addr" in out.stderr
    out = run_cli("run", "--driver", "udp", "--robot-addr", "nonsense", "--listen", "tcp/127.0.0.1:1")
    assert out.returncode == 2 and "--robot-addr" in out.stderr and "HOST:PORT" in out.stderr
    out = run_cli("run", "--driver", "udp", "--robot-addr", "127.0.0.1:0", "--listen", "tcp/127.0.0.1:1")
    assert out.returncode == 2 and "port 0" in out.stderr
    out = run_cli("run", "--driver", "udp", "--robot-addr", "127.0.0.1:9", "--udp-ttl-ms", "20",
                  "--listen", "tcp/127.0.0.1:1")
    assert out.returncode == 3 and "bridge.udp_ttl_ms" in out.stderr
    out = run_cli("emulate-robot", "--telemetry-hz", "0")
    assert out.returncode == 2


# --- processes ------------------------------------------------------------------------------------------
class Proc:
    """A subprocess whose stdout lines a reader thread collects (JSON lines decoded)."""

    def __init__(self, tmp: Path, name: str, argv: list[str]) -> None:
        self.err_path = tmp / f"{name}.err"
        self._err = open(self.err_path, "w")
        self.proc = subprocess.Popen([sys.executable, *argv], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                                     stderr=self._err, text=True)
        self.lines: list[str] = []
        self.json: list[tuple[float, dict]] = []  # (monotonic arrival, object)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            if line.startswith("{"):
                try:
                    self.json.append((time.monotonic(), json.loads(line)))
                except ValueError:
                    pass

    def stderr(self) -> str:
        self._err.flush()
        return self.err_path.read_text()

    def line(self, pred, timeout_s: float):
        return wait_until(lambda: next((ln for ln in list(self.lines) if pred(ln)), None), timeout_s,
                          "a line of the process", detail=lambda: (self.lines[-3:], self.stderr()[-500:]))

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def wait(self, timeout_s: float = 10.0) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        finally:
            self._reader.join(timeout=2)

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5)
        self._err.close()


# An agent process: joins, claims, then commands (v, w) at 20 Hz for at most 30 s, until killed.
AGENT = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, sys.argv[1])
    from bridge_peers import BridgePeers
    peers = BridgePeers(sys.argv[2])
    agent = sys.argv[3]
    peers.join(agent)
    r = peers.claim(agent, timeout_s=20.0)
    if not r.ok:
        print("refused", r.reason, flush=True)
        sys.exit(1)
    print("driving epoch", r.epoch, flush=True)
    end = time.monotonic() + 30.0
    while time.monotonic() < end:
        peers.command(agent, r.epoch, float(sys.argv[4]), float(sys.argv[5]))
        time.sleep(0.05)  # pacing: 20 Hz
    peers.close()
""")


@pytest.fixture
def procs():
    started: list[Proc] = []
    yield started
    for p in reversed(started):
        p.kill()


def test_bridge_and_emulated_robot_stop_when_the_agent_or_the_bridge_dies(tmp_path, procs):
    """The safety test of issue 5: nothing an agent or the bridge does by dying leaves the robot moving."""
    watchdog_s, ttl_s, v = 0.5, 0.3, 0.2
    emu = Proc(tmp_path, "robot", ["-m", "robot_bridge.cli", "emulate-robot", "--listen", "127.0.0.1:0",
                                   "--json-status-every", "0.02", "--json"])
    procs.append(emu)
    ready = wait_until(lambda: next((o for _, o in list(emu.json) if o["event"] == "ready"), None), 30.0,
                       "the emulator's ready line", detail=emu.stderr)
    port = ready["port"]

    def status(pred, after_wall: float, timeout_s: float):
        return wait_until(lambda: next((o for _, o in list(emu.json) if o["event"] == "status"
                                        and o["t_wall"] >= after_wall and pred(o)), None), timeout_s,
                          "an emulator status line", 0.005, detail=lambda: emu.json[-1:])

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bridge = Proc(tmp_path, "bridge", ["-m", "robot_bridge.cli", "run", "--robot", "r1", "--listen", endpoint,
                                       "--state-dir", str(tmp_path / "state"), "--driver", "udp",
                                       "--robot-addr", f"127.0.0.1:{port}", "--udp-ttl-ms", str(int(ttl_s * 1000))])
    procs.append(bridge)
    bridge.line(lambda ln: "ready" in ln, 30.0)
    status(lambda o: o["ack_seq"] >= 1 and o["peer"], time.time() - 60, 20.0)  # the bridge's first stop

    def agent(name: str) -> Proc:
        a = Proc(tmp_path, name, ["-c", AGENT, str(REPO / "tests"), endpoint, name, str(v), "0.0"])
        procs.append(a)
        a.line(lambda ln: ln.startswith("driving"), 60.0)
        t0 = time.time()
        moving = status(lambda o: o["v"] == pytest.approx(v, abs=1e-6), t0, 20.0)
        assert not moving["estopped"], (emu.json[-1:], bridge.stderr())
        time.sleep(0.3)  # the agent drives on a little before the fault (part of the scenario)
        return a

    def at_rest_after(t: float, what: str, bound_s: float) -> dict:
        rest = status(lambda o: not o["moving"] and o["rest_since_wall"] is not None, t, 20.0)
        to_rest = rest["rest_since_wall"] - t
        print(f"{what} -> robot at rest after {to_rest:.3f} s (bound {bound_s:.3f} s + slack)")
        assert to_rest <= bound_s + SLACK_S
        time.sleep(0.4)  # and it stays at rest
        assert all(not o["moving"] for _, o in list(emu.json) if o["event"] == "status" and o["t_wall"] > rest["t_wall"])
        return rest

    print()
    # 1. the agent hangs (SIGSTOP: its token stays, its commands stop): the bridge's watchdog stops it
    a1 = agent("va1")
    t_stop = time.time()
    a1.signal(signal.SIGSTOP)
    at_rest_after(t_stop, "agent hung (SIGSTOP)", watchdog_s + v / 2.5 + 0.05)
    a1.signal(signal.SIGKILL)
    a1.wait()

    # 2. an agent drives, then dies (SIGKILL): at rest within watchdog + TTL
    a2 = agent("va2")
    t_kill = time.time()
    a2.signal(signal.SIGKILL)
    a2.wait()
    at_rest_after(t_kill, "agent killed (SIGKILL)", watchdog_s + ttl_s)

    # 3. the bridge's e-stop latches the robot's e-stop; the reset clears it
    t0 = time.time()
    out = run_cli("estop", "--robot", "r1", "--connect", endpoint, "--reason", "udp test")
    assert out.returncode == 0, out.stderr
    status(lambda o: o["estopped"], t0, 20.0)
    t0 = time.time()
    out = run_cli("estop", "--robot", "r1", "--connect", endpoint, "--reset")
    assert out.returncode == 0, out.stderr
    status(lambda o: not o["estopped"], t0, 20.0)

    # 4. a new agent drives, then the bridge dies (SIGKILL, no zero sent): the robot's own TTL stops it
    agent("va3")
    t_kill = time.time()
    bridge.signal(signal.SIGKILL)
    bridge.wait()
    rest = at_rest_after(t_kill, "bridge killed (SIGKILL), by the robot's TTL", ttl_s)
    assert rest["watchdog_stopped"] and rest["ttl_stops"] == 1
    assert rest["stale"] == 0 and rest["restarts"] == 0 and sum(rest[k] for k in rbp.REASONS) == 0

    emu.signal(signal.SIGTERM)
    assert emu.wait() == 0
    final = emu.json[-1][1]
    assert final["event"] == "stopped" and final["ttl_stops"] >= 1 and final["estops"] == 1 and final["clears"] == 1


def test_emulate_robot_cli_text_lines(tmp_path, procs):
    emu = Proc(tmp_path, "robot", ["-m", "robot_bridge.cli", "emulate-robot", "--listen", "127.0.0.1:0"])
    procs.append(emu)
    ready = emu.line(lambda ln: "ready" in ln, 30.0)
    assert ready.startswith("odvs-bridge emulate-robot: ready (RBP/1 on udp/127.0.0.1:"), emu.stderr()
    assert ready.endswith(", telemetry 20 Hz)")
    port = int(ready.split("udp/127.0.0.1:")[1].split(",")[0])
    d = UdpDriver("127.0.0.1", port)
    try:
        drive(d, 0.1, 0.0, 0.1)
        bad = bytearray(cmd(d.seq + 1))
        bad[20] ^= 1
        d._sock.send(bytes(bad))
        wait_until(lambda: d.telemetry is not None, 10.0, "telemetry heard")
    finally:
        d.close()
    time.sleep(0.1)  # close's stop datagram reaches the emulator before its SIGTERM (text mode shows nothing to wait on)
    emu.signal(signal.SIGTERM)
    assert emu.wait() == 0
    last = emu.lines[-1]
    assert last.startswith(f"odvs-bridge emulate-robot: stopped (accepted {d.seq}, restarts 0, stale 0; "
                           "dropped length 0, magic 0, version 0, crc 1, value 0; ttl_stops 0, estops 0, clears 0; "
                           "telemetry "), last
    assert "; pose x 0.0" in last
