"""The process runtime every node shares (runtime/): the Zenoh session settings and the Zenoh config
they build, the scaled clock, and the log limiter."""
from __future__ import annotations

import math
import re

import pytest

from runtime import clock as clock_module
from runtime import session
from runtime.clock import ScaledClock


# --- session ------------------------------------------------------------------------------------------
def test_session_config_defaults_and_normalisation():
    sc = session.SessionConfig()
    assert (sc.mode, sc.listen, sc.connect, sc.multicast, sc.lease_ms, sc.keep_alive) == ("peer", (), (), False, 1000, 4)
    sc = session.SessionConfig(listen=["tcp/127.0.0.1:7447"], connect=["tcp/127.0.0.1:7448"])
    assert sc.listen == ("tcp/127.0.0.1:7447",) and sc.connect == ("tcp/127.0.0.1:7448",)
    assert session.SessionConfig(mode="client", connect=("tcp/127.0.0.1:7447",)).mode == "client"
    assert session.SessionConfig(mode="router", lease_ms=500).lease_ms == 500


@pytest.mark.parametrize(("kwargs", "key"), [
    ({"mode": "bogus"}, "zenoh.mode"),
    ({"mode": "Peer"}, "zenoh.mode"),
    ({"listen": "tcp/127.0.0.1:7447"}, "zenoh.listen"),
    ({"listen": ("127.0.0.1:7447",)}, "zenoh.listen"),
    ({"listen": (7447,)}, "zenoh.listen"),
    ({"connect": "tcp/127.0.0.1:7447"}, "zenoh.connect"),
    ({"connect": ("localhost",)}, "zenoh.connect"),
    ({"mode": "client"}, "zenoh.connect"),
    ({"lease_ms": -1}, "zenoh.lease_ms"),
    ({"lease_ms": 1.5}, "zenoh.lease_ms"),
    ({"lease_ms": "500"}, "zenoh.lease_ms"),
    ({"keep_alive": 0}, "zenoh.keep_alive"),
    ({"keep_alive": True}, "zenoh.keep_alive"),
    ({"shared_memory": "on"}, "zenoh.shared_memory"),
    ({"shared_memory": 1}, "zenoh.shared_memory"),
])
def test_session_config_errors_name_the_key(kwargs, key):
    with pytest.raises(ValueError, match=re.escape(key)):
        session.SessionConfig(**kwargs)


def test_zenoh_config_is_never_bare():
    pytest.importorskip("zenoh")
    conf = session.zenoh_config(session.SessionConfig(listen=("tcp/127.0.0.1:7447",), lease_ms=500))
    assert conf.get_json("mode") == '"peer"'
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert conf.get_json("connect/endpoints") == "[]"
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/delay") == "0"
    assert conf.get_json("transport/link/tx/lease") == "500"
    assert conf.get_json("transport/link/tx/keep_alive") == "4"
    assert conf.get_json("transport/shared_memory/enabled") == "false"  # Zenoh's own default is true
    on = session.zenoh_config(session.SessionConfig(shared_memory=True))
    assert on.get_json("transport/shared_memory/enabled") == "true"


def _subparsers(parser):
    import argparse
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return {}


def test_every_command_that_opens_a_session_takes_the_same_session_options():
    """One function (runtime.options.add_session_options) adds them everywhere: every flag of
    SESSION_FLAGS parses on every process and tool, and sets its zenoh.* key."""
    from agent.cli import build_parser as agent_parser
    from robot_bridge.cli import build_parser as bridge_parser
    from runtime.options import SESSION_FLAGS, session_values
    from simworld.cli import main as sim_main  # noqa: F401 - its parser is built inside main

    argv = ["--mode", "client", "--listen", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2", "--multicast",
            "--lease-ms", "900", "--tls-dir", "d", "--tls-ca", "a", "--tls-cert", "c", "--tls-key", "k",
            "--acl", "off", "--shared-memory", "ON"]
    assert {f for _, f in SESSION_FLAGS.values()} == {a for a in argv if a.startswith("--")}
    want = {"zenoh.mode": "client", "zenoh.listen": ["tcp/127.0.0.1:1"], "zenoh.connect": ["tcp/127.0.0.1:2"],
            "zenoh.multicast": True, "zenoh.lease_ms": 900, "zenoh.tls_dir": "d", "zenoh.tls_ca": "a",
            "zenoh.tls_cert": "c", "zenoh.tls_key": "k", "zenoh.acl": "off", "zenoh.shared_memory": True}
    agent, bridge = agent_parser(), bridge_parser()
    commands = [(agent, ["run"]), (agent, ["config"]), (agent, ["status"]), (agent, ["policy", "list"]),
                (agent, ["policy", "push", "f.npz"]), (agent, ["policy", "pull", "va1", "--out", "x"]),
                (agent, ["goal", "--agent", "va1", "1", "2"]), (bridge, ["run"]), (bridge, ["config"]),
                (bridge, ["estop", "--robot", "r1"]), (bridge, ["status", "--robot", "r1"])]
    for parser, head in commands:
        assert session_values(parser.parse_args([*head, *argv])) == want, head
    assert session_values(agent.parse_args(["status"])) == {}  # absent: nothing overridden
    with pytest.raises(SystemExit):
        agent.parse_args(["status", "--shared-memory", "yes"])
    import subprocess
    import sys
    plain = ["--mode", "client", "--connect", "tcp/127.0.0.1:2", "--multicast", "--lease-ms", "900",
             "--shared-memory", "on", "--listen", "tcp/127.0.0.1:1"]
    out = subprocess.run([sys.executable, "-m", "simworld.cli", "config", "--json", *plain], capture_output=True,
                         text=True, timeout=60)
    import json
    got = json.loads(out.stdout)["sources"]
    assert {k: v for k, v in got.items() if k.startswith("zenoh.") and v != "default"} == \
        {d: f for d, f in SESSION_FLAGS.values() if f in plain}


class _FakeTime:
    def __init__(self) -> None:
        self.t = 1000.0
        self.slept: list[float] = []

    def monotonic(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += s


@pytest.mark.parametrize("scale", [0, 0.0, -1.0, math.nan, -math.inf])
def test_scaled_clock_refuses_bad_scale(scale):
    with pytest.raises(ValueError, match="time scale must be > 0"):
        ScaledClock(scale)


def test_scaled_clock_runs_scale_times_faster(monkeypatch):
    fake = _FakeTime()
    monkeypatch.setattr(clock_module, "time", fake)
    clock = ScaledClock(5.0, start=10.0)
    assert clock.now() == 10.0
    fake.t += 2.0
    assert clock.now() == pytest.approx(20.0)
    assert clock.wall(1.0) == pytest.approx(0.2)
    clock.sleep(1.0)
    assert fake.slept == [pytest.approx(0.2)] and clock.now() == pytest.approx(21.0)
    clock.sleep(0.0)
    clock.sleep(-1.0)
    assert len(fake.slept) == 1  # no sleep for zero or negative durations
    assert ScaledClock(1).scale == 1.0 and type(ScaledClock(2).scale) is float


def test_scaled_clock_is_monotonic_on_the_real_clock():
    clock = ScaledClock(50.0)
    readings = [clock.now() for _ in range(2000)]
    assert readings[0] >= 0.0
    assert all(b >= a for a, b in zip(readings, readings[1:]))
    before = clock.now()
    clock.sleep(0.05)  # 1 ms of wall time
    assert clock.now() - before >= 0.05 * 0.9


# --- the shared log limiter ------------------------------------------------------------------------
def test_log_limits_refuse_nonsense_and_a_burst_of_one_logs_the_first_then_one_per_interval():
    import logging

    from runtime.ratelimit import LogLimits, RateLimitedLog

    for bad in ({"burst": 0}, {"burst": True}, {"interval_s": 0}, {"interval_s": "5"}):
        with pytest.raises(ValueError, match="log limits"):
            LogLimits(**bad)
    clock = {"t": 0.0}
    rl = RateLimitedLog(logging.getLogger("odvs.test"), LogLimits(burst=1, interval_s=5.0), prefix="b: ",
                        clock=lambda: clock["t"])
    lines = []
    for i in range(100):  # 10 s of one problem every 0.1 s
        clock["t"] = i * 0.1
        lines.append(rl.warn("cmd_fenced", "dropped"))
    shown = [x for x in lines if x is not None]
    assert shown == ["b: dropped (cmd_fenced #1)", "b: dropped (cmd_fenced #51; 49 more suppressed)"]
    assert rl.counts == {"cmd_fenced": 100} and rl.total == 100 and rl.summary() == "cmd_fenced 100"


def test_a_port_in_use_is_said_in_words_without_rust_source_paths():
    port = session.free_port()
    first = session.open_session(session.SessionConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    try:
        with pytest.raises(RuntimeError) as info:
            session.open_session(session.SessionConfig(listen=(f"tcp/127.0.0.1:{port}",)))
        text = str(info.value)
        assert "Address already in use" in text and "another process listens on that port" in text
        assert ".rs:" not in text and "/root/" not in text and "cargo" not in text
    finally:
        first.close()
