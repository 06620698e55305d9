"""The real ``odvs-bridge`` process on loopback, with this test's Zenoh session playing the agents
(liveliness tokens, lease queries, commands) and the world (subscribing to sim cmd_vel).

Every bridge is started with ``sys.executable -m robot_bridge.cli`` on a free 127.0.0.1 port and
ended by its PID; every loop is bounded; every session is closed. Timing bounds have generous
slack (shared machine); the measured figures are printed (run with ``-s`` to see them).
"""
from __future__ import annotations

import os
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from protocol import keys
from protocol.messages import LeaseReply, LeaseRequest, decode, encode
from runtime.session import free_port

from bridge_peers import BridgePeers as World
from runtime.wait import wait_until

REPO = Path(__file__).resolve().parents[1]
ROBOT = "r1"
WATCHDOG_S, BURST_S, LEASE_S, PERIOD_S = 0.5, 0.5, 1.0, 0.05
SLACK_S = 0.25  # scheduling noise on a shared 2-core machine


class BridgeProcess:
    """One ``odvs-bridge run`` subprocess; stdout lines collected by a reader thread."""

    def __init__(self, tmp: Path, *args: str, port: int | None = None, connect: str | None = None,
                 wait_ready: bool = True) -> None:
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "robot_bridge.cli", "run", "--robot", ROBOT, "--listen", self.endpoint, *args]
        if connect:
            cmd += ["--connect", connect]
        self.stderr_path = tmp / f"bridge-{self.port}-{time.monotonic_ns()}.err"
        self._err = open(self.stderr_path, "w")
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=self._err, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        if wait_ready:
            self.ready_line = wait_until(lambda: next((ln for ln in self.lines if "ready" in ln), None), 60.0,
                                         "the bridge's ready line", detail=self.stderr)

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def stderr(self) -> str:
        self._err.flush()
        return self.stderr_path.read_text()

    def terminate(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5)
            raise
        self._reader.join(timeout=2)
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5)
        self._err.close()


@pytest.fixture
def procs():
    started: list[BridgeProcess] = []
    yield started
    for p in started:
        p.kill()


@pytest.fixture
def bridge(tmp_path, procs):
    # This test's session plays the agents at many times an honest agent's claim rate (races,
    # back-to-back grants): a claim budget far above it keeps these tests about the lease itself.
    # The default budget is tested in tests/test_bridge_core.py and tests/test_system_control.py.
    b = BridgeProcess(tmp_path, "--state-dir", str(tmp_path / "state"), "--set", "bridge.claim_burst=1000",
                      "--set", "bridge.claim_rate_per_s=1000")
    procs.append(b)
    return b


@pytest.fixture
def world(bridge):
    w = World(bridge.endpoint)
    yield w
    w.close()


# --- tests --------------------------------------------------------------------------------------------------
def test_claims_race_commands_forwarded_fenced_watchdog_quiet_expiry(bridge, world):
    assert bridge.ready_line == f"odvs-bridge {ROBOT}: ready (epoch > 0, listening {bridge.endpoint})"
    world.join("va1")
    world.join("va2")
    # both tokens known to the bridge before the race (a claim by an unseen agent is refused)
    for a in ("va1", "va2"):
        r = world.claim(a)
        assert r.ok, r
        assert world.request(a, "release", r.epoch).ok

    # racing claims: exactly one wins, every round
    rtts = []
    for _ in range(5):
        barrier = threading.Barrier(2)
        results: dict[str, LeaseReply] = {}

        def go(agent):
            barrier.wait(timeout=5)
            results[agent] = world.request(agent, "claim")

        threads = [threading.Thread(target=go, args=(a,)) for a in ("va1", "va2")]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=10)
        winners = [a for a, r in results.items() if r.ok]
        assert len(results) == 2 and len(winners) == 1, results
        loser = "va2" if winners == ["va1"] else "va1"
        assert results[loser].holder == winners[0] and "held by" in results[loser].reason
        t0 = time.perf_counter()
        assert world.request(winners[0], "release", results[winners[0]].epoch).ok
        rtts.append(time.perf_counter() - t0)

    t0 = time.perf_counter()
    r = world.claim("va1")
    claim_rtt = time.perf_counter() - t0
    assert r.ok and r.holder == "va1"
    refused = world.request("va2", "claim")
    assert not refused.ok and refused.holder == "va1" and refused.epoch == r.epoch
    renew_rtts = []
    for _ in range(30):
        t0 = time.perf_counter()
        assert world.request("va1", "renew", r.epoch).ok
        renew_rtts.append(time.perf_counter() - t0)
    print(f"\nclaim (grant, epoch fsynced) round trip {claim_rtt * 1e3:.2f} ms; release round trip p50 {statistics.median(rtts) * 1e3:.2f} ms; "
          f"renew round trip p50 {statistics.median(renew_rtts) * 1e3:.2f} ms")

    # the holder drives; va2 (fenced) sends too, with the holder's epoch and with its own guess
    n_before = len(world.wheels)
    end = time.monotonic() + 0.6
    while time.monotonic() < end:
        world.command("va1", r.epoch, 0.2, 0.4)
        world.command("va2", r.epoch, -0.5, -2.0)
        world.command("va2", r.epoch + 1, -0.5, -2.0)
        time.sleep(PERIOD_S)  # pacing: one command each per control period
    t_last = time.monotonic()
    sent_by_holder = world.seq["va1"]
    wheels = [w for _, w in world.wheels[n_before:]]
    assert any(w.v == pytest.approx(0.2) and w.w == pytest.approx(0.4) for w in wheels), wheels[-5:]
    assert all(w.v >= 0 and w.w >= 0 for w in wheels), "a fenced command reached the wheels"
    fwd = wait_until(lambda: len(world.forwarded) >= sent_by_holder and world.forwarded, 10.0,
                     "every command of the holder forwarded")
    assert len(fwd) == sent_by_holder and {f.agent for f in fwd} == {"va1"}
    assert all(f.epoch == r.epoch and 0.0 <= f.latency_s < 1.0 for f in fwd)
    st = world.state_after(t_last, lambda m: m.fenced >= 2 * sent_by_holder - 2, what="every fenced command counted")
    assert st.accepted >= sent_by_holder and st.holder == "va1", world.states[-1]

    # the watchdog: zeros within watchdog + ramp (0.125 s for w 0.4) + a tick, then quiet
    first_zero = wait_until(lambda: next((ta for ta, w in list(world.wheels)
                                          if ta > t_last and w.v == 0 and w.w == 0), None), 10.0,
                            "the watchdog's first zero")
    to_zero = first_zero - t_last
    print(f"watchdog: last command -> first zero {to_zero:.3f} s (bound {WATCHDOG_S + 0.125 + PERIOD_S:.3f} s + slack)")
    assert to_zero <= WATCHDOG_S + 0.125 + PERIOD_S + SLACK_S
    time.sleep(BURST_S + 0.4)  # the stop burst and a little after it (under test)
    after = [(ta, w) for ta, w in list(world.wheels) if ta >= first_zero]
    assert all(w.v == 0 and w.w == 0 for _, w in after), "non-zero after the watchdog stop"
    burst = after[-1][0] - first_zero
    assert BURST_S - SLACK_S <= burst <= BURST_S + SLACK_S, burst
    n = len(world.wheels)
    time.sleep(0.3)  # quiet after the burst: nothing for this long (under test)
    assert len(world.wheels) == n, "not quiet after the stop burst"

    # the lease lapses lease_s after the last accepted command
    exp = world.state_after(t_last, lambda m: m.cause == "expired", what="the lease expiring")
    assert exp.holder is None and exp.epoch == r.epoch and not exp.moving
    assert world.claim("va2").ok


def test_handoff_fences_old_holder_and_holder_left_revokes(bridge, world):
    world.join("va1")
    world.join("va2")
    r1 = world.claim("va1")
    assert r1.ok
    world.drive("va1", r1.epoch, 0.1, 0.0, 0.15)
    assert not world.request("va1", "handoff", r1.epoch, successor="va9").ok  # successor not alive
    t0 = time.monotonic()
    h = world.request("va1", "handoff", r1.epoch, successor="va2")
    assert h.ok and h.holder == "va2" and h.epoch > r1.epoch
    st = world.state_after(t0, lambda m: m.cause == "handoff", what="the hand-off's lease state")
    assert (st.holder, st.epoch) == ("va2", h.epoch)
    fenced0 = st.fenced
    accepted0 = st.accepted
    for _ in range(5):  # the old holder, a frozen loop still sending its old epoch
        world.command("va1", r1.epoch, 0.5, 0.0)
    world.drive("va2", h.epoch, 0.05, 0.0, 0.15)
    t1 = time.monotonic()
    st = world.state_after(t1, lambda m: m.cause == "heartbeat", what="a heartbeat")
    assert st.fenced == fenced0 + 5 and st.accepted > accepted0 and st.holder == "va2"
    assert all(f.agent == "va1" and f.epoch == r1.epoch or f.agent == "va2" and f.epoch == h.epoch
               for f in world.forwarded)

    # the holder's liveliness token goes: revoked at once, robot brought to rest
    t2 = time.monotonic()
    world.leave("va2")
    gone = world.state_after(t2, lambda m: m.cause == "holder_left", what="the holder_left lease state")
    assert gone.holder is None and gone.epoch == h.epoch
    t_gone = next(ta for ta, m in world.states if ta >= t2 and m.cause == "holder_left")
    print(f"\nholder token undeclared -> LeaseState holder_left heard after {(t_gone - t2) * 1e3:.1f} ms")
    r = world.request("va2", "claim")
    assert not r.ok and "liveliness" in r.reason


def test_estop_cli_latches_until_reset(bridge, world, tmp_path):
    world.join("va1")
    r = world.claim("va1")
    assert r.ok
    world.drive("va1", r.epoch, 0.3, 0.0, 0.3)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "robot_bridge.cli", "estop", "--robot", ROBOT, "--connect",
                          bridge.endpoint, "--reason", "test"], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"odvs-bridge {ROBOT}: e-stop ENGAGED (epoch {r.epoch}, holder none)"
    st = world.state_after(t0, lambda m: m.cause == "estop", what="the e-stop's lease state")
    assert st.estop and st.holder is None
    t_e = next(ta for ta, m in world.states if ta >= t0 and m.cause == "estop")
    zero = wait_until(lambda: next((ta for ta, w in list(world.wheels) if ta >= t_e - 0.01 and w.v == 0), None), 10.0,
                      "a zero wheel command after the e-stop")
    assert zero - t_e < 0.1  # immediate zero, no ramp
    # latched: claims refused, commands dropped, and it stays so
    for _ in range(3):
        c = world.request("va1", "claim")
        assert not c.ok and "e-stop" in c.reason
        world.command("va1", r.epoch, 0.3, 0.0)
        time.sleep(0.1)  # pacing
    n = len(world.wheels)
    time.sleep(BURST_S + 0.3)  # it stays so: nothing but zeros for this long (under test)
    assert all(w.v == 0 for _, w in world.wheels[n - 1:])
    hb = world.state_after(time.monotonic(), lambda m: m.cause == "heartbeat", what="a heartbeat")
    assert hb.estop

    out = subprocess.run([sys.executable, "-m", "robot_bridge.cli", "estop", "--robot", ROBOT, "--connect",
                          bridge.endpoint, "--reset", "--json"], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert '"engaged": false' in out.stdout and '"cause": "reset"' in out.stdout
    c = world.claim("va1")
    assert c.ok and c.epoch > r.epoch
    out = subprocess.run([sys.executable, "-m", "robot_bridge.cli", "status", "--robot", ROBOT, "--connect",
                          bridge.endpoint], cwd=REPO, env=env, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    # (the lease may have lapsed meanwhile: nobody commands it)
    assert re.match(rf"odvs-bridge {ROBOT}: epoch {c.epoch}, holder (va1|none), e-stop off, at rest; "
                    r"accepted \d+, fenced \d+, stale \d+$", out.stdout.strip()), out.stdout


def test_malformed_requests_and_commands_are_refused_not_fatal(bridge, world):
    world.join("va1")
    bad = world.request("va1", "claim", payload=b"\x93garbage")
    assert not bad.ok and "bad lease request" in bad.reason
    no_succ = world.request("va1", "claim", payload=encode(LeaseRequest(robot=ROBOT, agent="va1", op="claim"))[:-3])
    assert not no_succ.ok
    wrong_robot = world.request("va1", "claim", payload=encode(LeaseRequest(robot="r2", agent="va1", op="claim")))
    assert not wrong_robot.ok and "'r2'" in wrong_robot.reason
    world.join("va2")
    in_anothers_name = world.request("va1", "claim", payload=encode(LeaseRequest(robot=ROBOT, agent="va2", op="claim")))
    assert not in_anothers_name.ok and "must be the one in the key" in in_anothers_name.reason
    replies = list(world.session.get(keys.lease_request(ROBOT, "va1"), timeout=3.0))  # no payload at all
    assert len(replies) == 1 and not decode(LeaseReply, replies[0].ok.payload.to_bytes()).ok
    for payload in (b"", b"\xc1", encode(LeaseRequest(robot=ROBOT, agent="va1", op="claim"))):
        world.session.put(keys.command(ROBOT, "va1"), payload)
        world.session.put(keys.estop(ROBOT), payload)
    assert world.claim("va1").ok  # still alive and answering
    assert bridge.proc.poll() is None
    wait_until(lambda: "malformed" in bridge.stderr(), 10.0, "the bridge logging the malformed messages")


def test_restart_keeps_epochs_increasing_sigterm_exits_0_with_zero(tmp_path, procs):
    state = tmp_path / "state"
    b1 = BridgeProcess(tmp_path, "--state-dir", str(state))
    procs.append(b1)
    w = World(b1.endpoint)
    try:
        w.join("va1")
        w.join("va2")
        # A second bridge of the same robot is refused (state dir held, and its token is seen). First,
        # as these take seconds under load: longer than a lease, which would expire before the commands.
        other = BridgeProcess(tmp_path, "--state-dir", str(tmp_path / "other"), connect=b1.endpoint,
                              wait_ready=False)
        procs.append(other)
        assert other.proc.wait(timeout=20) == 1
        assert "another bridge" in other.stderr()
        same_dir = BridgeProcess(tmp_path, "--state-dir", str(state), wait_ready=False)
        procs.append(same_dir)
        assert same_dir.proc.wait(timeout=20) == 1 and "another running bridge" in same_dir.stderr()
        r = w.claim("va1")
        h = w.request("va1", "handoff", r.epoch, successor="va2")
        assert r.ok and h.ok and h.epoch > r.epoch

        # SIGTERM while the robot moves: exit 0, the last thing the world hears is a zero
        end = time.monotonic() + 0.4
        while time.monotonic() < end:
            w.command("va2", h.epoch, 0.3, 0.5)
            time.sleep(PERIOD_S)  # pacing
        assert w.wheels[-1][1].v > 0, b1.stderr()[-3000:]
        t0 = time.perf_counter()
        assert b1.terminate() == 0
        print(f"\nSIGTERM -> exit in {time.perf_counter() - t0:.3f} s")
        wait_until(lambda: w.wheels[-1][1].v == 0 and w.wheels[-1][1].w == 0, 10.0, "a zero as the last wheel command")
        assert b1.lines[-1].startswith(f"odvs-bridge {ROBOT}: stopped (epoch {h.epoch}; accepted ")
    finally:
        w.close()

    b2 = BridgeProcess(tmp_path, "--state-dir", str(state))
    procs.append(b2)
    assert f"(epoch > {h.epoch}," in b2.ready_line
    w2 = World(b2.endpoint)
    try:
        w2.join("va3")
        r3 = w2.claim("va3")
        assert r3.ok and r3.epoch > h.epoch
    finally:
        w2.close()
    assert b2.terminate() == 0


def test_time_scale_keeps_safety_proportions(tmp_path, procs):
    """At --time-scale 4 every safety duration is a quarter of the wall time (sim seconds)."""
    scale = 4.0
    b = BridgeProcess(tmp_path, "--time-scale", str(scale))
    procs.append(b)
    w = World(b.endpoint)
    try:
        w.join("va1")
        r = w.claim("va1")
        assert r.ok
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            w.command("va1", r.epoch, 0.2, 0.0)
            time.sleep(PERIOD_S / scale)  # pacing
        t_last = time.monotonic()
        first_zero = wait_until(lambda: next((ta for ta, m in list(w.wheels) if ta > t_last and m.v == 0), None), 10.0,
                                "the watchdog's first zero")
        to_zero = first_zero - t_last
        bound = (WATCHDOG_S + 0.2 / 2.5 + PERIOD_S) / scale
        print(f"\nscale {scale:g}: last command -> first zero {to_zero:.3f} s wall (bound {bound:.3f} s + slack)")
        assert to_zero <= bound + SLACK_S
        w.state_after(t_last, lambda m: m.cause == "expired", what="the lease expiring")
        t_exp = next(ta for ta, m in w.states if ta >= t_last and m.cause == "expired")
        assert LEASE_S / scale - 0.05 <= t_exp - t_last <= LEASE_S / scale + SLACK_S
    finally:
        w.close()
    assert b.terminate() == 0


def test_cli_usage_and_config_errors(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}

    def run(*args):
        return subprocess.run([sys.executable, "-m", "robot_bridge.cli", *args], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=30)

    assert run().returncode == 2
    assert run("run", "--time-scale", "0", "--listen", "tcp/127.0.0.1:1").returncode == 2
    assert run("run", "--robot", "r/1", "--listen", "tcp/127.0.0.1:1").returncode == 3  # a bad value: a config error
    assert run("estop", "--robot", ROBOT).returncode == 2  # --connect is required
    bad = tmp_path / "bad.toml"
    bad.write_text("[bridge]\nwatchdog_s = 0\n")
    out = run("run", "--config", str(bad), "--listen", "tcp/127.0.0.1:1")
    assert out.returncode == 3 and "bridge.watchdog_s" in out.stderr and "Traceback" not in out.stderr
    bad.write_text("[bridge]\nlease = 1\n")
    out = run("run", "--config", str(bad), "--listen", "tcp/127.0.0.1:1")
    assert out.returncode == 3 and "bridge.lease" in out.stderr
    corrupt = tmp_path / "state"
    corrupt.mkdir()
    (corrupt / "r1.epoch.json").write_text("{nope")
    out = run("run", "--state-dir", str(corrupt), "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert out.returncode == 1 and "r1.epoch.json" in out.stderr and "corrupt" in out.stderr
    t0 = time.monotonic()  # nobody there: bounded failure
    out = run("estop", "--robot", ROBOT, "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "1")
    assert out.returncode == 1 and "no bridge answered" in out.stderr and time.monotonic() - t0 < 15
