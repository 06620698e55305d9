"""The robot bridge in the shared Rerun recording: its driver lane (``/robots/<r>/driver``) follows
the holders of the LeaseStates it publishes and the lines of its lease log, its events name the
grants, hand-offs, releases, e-stops, watchdog stops and dropped commands (rate-limited), its command
series is the velocity given to the driver, and off costs nothing (rerun is never imported).

The bridge runs as ``run_bridge`` in a thread with ``--rerun save:...``; this test's own Zenoh session
plays the agents. Everything is on 127.0.0.1 with free ports; every loop is bounded; every session
is closed and the bridge thread joined.
"""
from __future__ import annotations

import contextlib
import logging
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from protocol import keys
from viewer import recording as rv
from protocol.messages import EStop, encode
from runtime.session import SessionConfig, free_port
from robot_bridge.config import BridgeConfig

from bridge_peers import BridgePeers as Agents, bridge_in_thread as run_in_thread
from runtime.wait import WaitTimeout

REPO = Path(__file__).resolve().parents[1]
ROBOT = "r1"
PERIOD_S = 0.05
LEASE_LINE = re.compile(rf"^lease {ROBOT}: holder (\S+) epoch (\d+) \((\w+)\)$")


def read_rrd(path) -> dict:
    """{entity path: [(wall s, component, value), ...]} in the order logged (viewer.recording.read_rrd)."""
    return {e: [(r.wall, r.component, r.value) for r in rows] for e, rows in rv.read_rrd(path).items()}


def component(data: dict, path: str, name: str) -> list:
    return [(t, v) for t, k, v in data.get(path, []) if k == name]


def distinct(seq: list) -> list:
    """Consecutive repeats collapsed: the sequence of changes."""
    return [x for i, x in enumerate(seq) if i == 0 or x != seq[i - 1]]


@contextlib.contextmanager
def bridge_in_thread(tmp_path: Path, rerun: str, cfg: BridgeConfig):
    """``run_bridge`` in a thread on a free loopback port, recording with ``rerun``; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with run_in_thread(cfg, SessionConfig(listen=(endpoint,)), state_dir=tmp_path / "state", rerun=rerun,
                       rerun_id="test-bridge"):
        yield endpoint


def lease_log(caplog) -> list[tuple[str, int, str]]:
    out = []
    for rec in caplog.records:
        m = LEASE_LINE.match(rec.getMessage()) if rec.name == "odvs.bridge" else None
        if m:
            out.append((m.group(1), int(m.group(2)), m.group(3)))
    return out


def driver_lane(data: dict) -> list[str]:
    return [v[0] for _, v in component(data, rv.driver(ROBOT), "StateChange:state")]


def events(data: dict, with_time: bool = False) -> list[tuple]:
    """[(text, level)] or [(wall seconds, text, level)] of the robot's events."""
    texts = component(data, rv.robot_events(ROBOT), "TextLog:text")
    levels = component(data, rv.robot_events(ROBOT), "TextLog:level")
    assert len(texts) == len(levels)
    if with_time:
        return [(t, x[0], lv[0]) for (t, x), (_, lv) in zip(texts, levels)]
    return [(x[0], lv[0]) for (_, x), (_, lv) in zip(texts, levels)]


# --- tests --------------------------------------------------------------------------------------------------
@pytest.mark.timeout(90)
def test_driver_lane_events_and_commands_follow_what_the_bridge_publishes(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="odvs.bridge")
    rrd = tmp_path / "bridge.rrd"
    cfg = BridgeConfig(robot=ROBOT, lease_s=3.0)  # the lease outlives the watchdog pause below by far
    with bridge_in_thread(tmp_path, f"save:{rrd}", cfg) as endpoint:
        agents = Agents(endpoint)
        try:
            agents.join("va1")
            agents.join("va2")
            r1 = agents.claim("va1")
            assert r1.ok, r1
            n_fenced, end = 0, time.monotonic() + 1.3
            while time.monotonic() < end:  # va1 drives; va2, not the holder, is fenced all along
                agents.command("va1", r1.epoch, 0.2, 0.4)
                agents.command("va2", r1.epoch, -0.5, 0.0)
                n_fenced += 1
                time.sleep(PERIOD_S)  # pacing: one command each per control period
            # all judged before the hand-off (a query may overtake puts: they take other threads)
            agents.heard(lambda m: m.fenced >= n_fenced, what="every fenced command counted")
            h = agents.request("va1", "handoff", r1.epoch, successor="va2")
            assert h.ok and h.holder == "va2", h
            agents.drive("va2", h.epoch, 0.1, 0.0, 0.3)
            time.sleep(cfg.watchdog_s + 0.3)  # silent past the watchdog, well within the lease
            assert agents.request("va2", "release", h.epoch).ok
            agents.heard(lambda m: m.cause == "heartbeat" and m.holder is None, what="a heartbeat after the release")
            states = agents.lease_states
        finally:
            agents.close()
    data = read_rrd(rrd)

    # the driver lane is the sequence of holders published, and the lease log says the same
    published = distinct(["-" if m.holder is None else m.holder for m in states])
    assert published == ["-", "va1", "va2", "-"]
    assert driver_lane(data) == published
    assert lease_log(caplog) == [("none", 0, "start"), ("va1", r1.epoch, "claim"), ("va2", h.epoch, "handoff"),
                                 ("none", h.epoch, "release")]

    ev = events(data)
    texts = [t for t, _ in ev]
    assert f"granted {ROBOT} to va1 (epoch {r1.epoch})" in texts
    assert f"hand-off of {ROBOT}: va1 -> va2 (epoch {h.epoch})" in texts
    assert f"va2 released {ROBOT} (epoch {h.epoch})" in texts
    assert any(t.startswith("watchdog: ") and lv == "WARN" for t, lv in ev), texts
    fenced = [(t, x) for t, x, lv in events(data, with_time=True) if x.startswith("fenced: ") and lv == "WARN"]
    assert 2 <= len(fenced) <= 3, fenced  # 1.3 s of drops: a line at once, one a second later, the rest
    assert all(b - a >= 0.9 for (a, _), (b, _) in zip(fenced, fenced[1:])), fenced  # at most one a second
    assert all(f"from va2 epoch {r1.epoch}" in x and f"(holder va1, epoch {r1.epoch})" in x for _, x in fenced)
    reported = sum(1 + int(m.group(1)) if (m := re.search(r"\(\+(\d+) suppressed\)", x)) else 1 for _, x in fenced)
    assert reported == states[-1].fenced == n_fenced  # every dropped command counted, none lost at exit

    # the command series: the velocity given to the driver, from rest to the commands and back to rest
    v = [(t, x[0]) for t, x in component(data, rv.command(ROBOT, "v"), "Scalars:scalars")]
    w = [x[0] for _, x in component(data, rv.command(ROBOT, "w"), "Scalars:scalars")]
    assert len(v) == len(w) >= 4
    assert v[0][1] == 0.0 and v[-1][1] == 0.0 and w[-1] == 0.0
    assert any(x == pytest.approx(0.2) for _, x in v) and any(x == pytest.approx(0.4) for x in w)
    gaps = [b - a for (a, _), (b, _) in zip(v[:-1], v[1:-1])]  # the final zero is forced at exit
    assert min(gaps) > 0.07, gaps  # at most 10 a second, though the ramps change it every 0.05 s tick


@pytest.mark.timeout(90)
def test_estop_and_holder_left_change_the_driver_lane_like_the_lease_log(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="odvs.bridge")
    rrd = tmp_path / "bridge.rrd"
    with bridge_in_thread(tmp_path, f"save:{rrd}", BridgeConfig(robot=ROBOT)) as endpoint:
        agents = Agents(endpoint)
        try:
            agents.join("va1")
            agents.join("va2")
            r1 = agents.claim("va1")
            assert r1.ok, r1
            for engage in (True, False):
                msg = encode(EStop(robot=ROBOT, engage=engage, by="tester", reason="drill" if engage else ""))
                cause = "estop" if engage else "reset"
                heard = None
                for _ in range(10):  # repeated until confirmed, as odvs-bridge estop does
                    agents.session.put(keys.estop(ROBOT), msg)
                    try:
                        heard = agents.heard(lambda m: m.cause == cause, 0.3, f"the {cause} confirmed")
                        break
                    except WaitTimeout:
                        continue
                assert heard is not None, f"no {cause} confirmed"
            r2 = agents.claim("va2")
            assert r2.ok and r2.epoch > r1.epoch, r2
            agents.leave("va2")
            agents.heard(lambda m: m.cause == "holder_left", what="the holder_left lease state")
            agents.heard(lambda m: m.cause == "heartbeat", what="a heartbeat after holder_left")
            states = agents.lease_states
        finally:
            agents.close()
    data = read_rrd(rrd)
    published = distinct(["-" if m.holder is None else m.holder for m in states])
    assert published == ["-", "va1", "-", "va2", "-"]
    assert driver_lane(data) == published
    log_lines = lease_log(caplog)
    assert [("-" if h == "none" else h) for h, _, _ in log_lines] == published
    assert [c for _, _, c in log_lines] == ["start", "claim", "estop", "claim", "holder_left"]
    ev = events(data)
    assert (f"E-STOP latched by tester: drill (holder was va1, epoch {r1.epoch})", "WARN") in ev
    assert (f"e-stop cleared by tester: {ROBOT} is free, an agent must claim (epoch {r1.epoch})", "WARN") in ev
    assert sum(1 for t, _ in ev if t.startswith("E-STOP latched")) == 1  # repeats of the engage add nothing
    assert (f"va2 left (its liveliness token is gone): lease revoked (epoch {r2.epoch})", "INFO") in ev


def test_a_bad_rerun_mode_is_refused_naming_the_option():
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for mode in ("bogus", "save:", "serve:x"):
        out = subprocess.run([sys.executable, "-m", "robot_bridge.cli", "run", "--listen",
                              f"tcp/127.0.0.1:{free_port()}", "--rerun", mode], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=30)
        assert out.returncode == 3, (mode, out.stderr)  # a configuration error
        assert "--rerun: bridge.rerun" in out.stderr and "Traceback" not in out.stderr, out.stderr


@pytest.mark.timeout(60)
def test_off_never_imports_rerun():
    """The whole ``odvs-bridge run`` path with the default --rerun (off), SIGTERM once it runs."""
    script = textwrap.dedent(f"""
        import os, signal, sys, threading
        from robot_bridge import cli

        class Watched:  # a stream that notes when a line it passes on contains ``needle``
            def __init__(self, stream, needle):
                self.stream, self.needle, self.seen = stream, needle, threading.Event()

            def write(self, text):
                if self.needle in text:
                    self.seen.set()
                return self.stream.write(text)

            def flush(self):
                self.stream.flush()

        # running: its ready line printed and its first lease state logged (the test reads both)
        sys.stdout = Watched(sys.__stdout__, ": ready (")
        sys.stderr = Watched(sys.__stderr__, "(start)")

        def stop_when_running():
            sys.stdout.seen.wait(30)  # bounded; SIGTERM then, running or not
            sys.stderr.seen.wait(30)
            os.kill(os.getpid(), signal.SIGTERM)

        threading.Thread(target=stop_when_running, daemon=True).start()
        rc = cli.main(["run", "--listen", "tcp/127.0.0.1:{free_port()}"])
        print("rc", rc, "rerun imported", "rerun" in sys.modules, flush=True)
    """)
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                         capture_output=True, text=True, timeout=45)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "rc 0 rerun imported False", out.stdout
    assert f"lease {ROBOT}: holder none epoch 0 (start)" in out.stderr  # the lease log is there without rerun
