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


def test_shared_memory_flag_on_every_cli():
    """``--shared-memory on|off`` comes with the TLS flags on every command; absent, nothing is overridden."""
    import argparse
    p = argparse.ArgumentParser()
    session.add_tls_options(p)
    assert "shared_memory" not in session.tls_overrides(p.parse_args([]))
    assert session.tls_overrides(p.parse_args(["--shared-memory", "on"]))["shared_memory"] is True
    assert session.tls_overrides(p.parse_args(["--shared-memory", "OFF"]))["shared_memory"] is False
    with pytest.raises(SystemExit):
        p.parse_args(["--shared-memory", "yes"])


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
