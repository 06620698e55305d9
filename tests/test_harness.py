"""The harness every process-level test and benchmark stands on (``harness/``, and the one bounded
wait ``runtime.wait``):

- ``wait_until``: returns the predicate's value, is bounded in time and in calls, and names what it
  waited for (and the last state) when it gives up;
- ``ProcessSite``: a process that dies ends a wait at once, naming its log; every process is
  stopped by its PID on close; an operator put waits for a subscriber instead of being lost;
- ``Net`` (root): two nets at once never share a /24 (a run beside another run on one machine).

The harness's place in the layering (it imports no process's package) is in ``tests/test_layering.py``.
"""
from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import pytest

from runtime.wait import WaitTimeout, wait_until

ROOT = Path(__file__).resolve().parent.parent


# --- wait_until -----------------------------------------------------------------------------------------
def test_wait_until_returns_the_first_truthy_value():
    calls = []

    def pred():
        calls.append(1)
        return len(calls) >= 3 and {"n": len(calls)}
    assert wait_until(pred, 5.0, "three calls", 0.001) == {"n": 3}
    assert len(calls) == 3


def test_wait_until_gives_up_naming_what_it_waited_for_and_the_last_state():
    t0 = time.monotonic()
    with pytest.raises(WaitTimeout, match=r"waiting for the bridge's token; last: \['odvs/alive/sim'\]"):
        wait_until(lambda: None, 0.2, "the bridge's token", 0.01, detail=lambda: ["odvs/alive/sim"])
    assert 0.2 <= time.monotonic() - t0 < 2.0
    assert issubclass(WaitTimeout, TimeoutError)


def test_wait_until_is_bounded_in_calls_as_well_as_time():
    calls = []
    with pytest.raises(WaitTimeout):
        wait_until(lambda: calls.append(1), 0.1, "never", 0.02)
    assert 2 <= len(calls) <= math.ceil(0.1 / 0.02) + 2


def test_wait_until_sees_a_condition_met_at_the_deadline():
    flag = threading.Event()
    threading.Timer(0.05, flag.set).start()
    assert wait_until(flag.is_set, 0.06, "the flag", 1.0)  # one sleep past the set, then the last look


def test_wait_until_refuses_bad_bounds_and_passes_on_what_a_tick_raises():
    with pytest.raises(ValueError, match="timeout_s"):
        wait_until(lambda: True, float("nan"), "x")
    with pytest.raises(ValueError, match="step_s"):
        wait_until(lambda: True, 1.0, "x", 0.0)

    def tick():
        raise RuntimeError("agent-va1 exited with 3")
    with pytest.raises(RuntimeError, match="exited with 3"):
        wait_until(lambda: False, 5.0, "x", 0.01, on_tick=tick)


# --- ProcessSite ----------------------------------------------------------------------------------------
def test_a_process_that_dies_ends_a_wait_at_once_naming_its_log(make_site):
    site = make_site()
    site.spawn("doomed", ["json.tool", str(ROOT / "no-such-file.json")])  # exits 2 at once (usage)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"doomed exited with 2; see .*logs/doomed\.log"):
        site.wait(lambda o: False, 60.0, "something that never comes")
    assert time.monotonic() - t0 < 30.0
    assert "no-such-file.json" in (site.workdir / "logs" / "doomed.log").read_text()


def test_close_stops_every_process_by_its_pid_and_a_running_name_is_not_reused(make_site):
    site = make_site()
    p = site.spawn("sleeper", ["timeit", "-n", "1", "import time; time.sleep(120)"])
    with pytest.raises(ValueError, match="still running"):
        site.spawn("sleeper", ["timeit", "-n", "1", "pass"])
    assert site.running() == [f"sleeper (pid {p.pid})"]
    t0 = time.monotonic()
    codes = site.close()
    assert codes == {"sleeper": -15} and p.returncode == -15  # SIGTERM, by its PID
    assert site.running() == [] and time.monotonic() - t0 < 15.0
    assert site.close() == {"sleeper": -15}  # idempotent


def test_an_operator_put_waits_for_a_subscriber_and_then_arrives(make_site):
    from runtime.session import SessionConfig, open_session

    site = make_site()
    with pytest.raises(WaitTimeout, match="a subscriber of odvs/test/x"):
        site.put("odvs/test/x", b"lost", timeout_s=0.3)
    got: list[bytes] = []
    with open_session(SessionConfig(connect=(site.seed,))) as peer:
        sub = peer.declare_subscriber("odvs/test/*", lambda s: got.append(s.payload.to_bytes()))
        site.put("odvs/test/x", b"first")  # no settle sleep: the put waits for the declaration
        wait_until(lambda: got, 10.0, "the put")
        sub.undeclare()
    assert got == [b"first"]


def test_options_that_do_not_go_together_are_refused(tmp_path):
    from harness.site import ProcessSite

    with pytest.raises(ValueError, match="net and hosts go together"):
        ProcessSite(tmp_path, hosts={"world": "w"})
    with pytest.raises(ValueError, match="lease_ms"):
        ProcessSite(tmp_path, lease_ms=0)


# --- Net (root) -----------------------------------------------------------------------------------------
def test_two_nets_at_once_claim_different_subnets(tmp_path):
    from harness.netns import Net, NetConfig, NetError, leftovers, unavailable

    why = unavailable()
    if why:
        pytest.skip(why)
    cfg = NetConfig(auto_subnets=(200, 201))
    a = Net(["h"], f"{__import__('os').getpid() % 100000}sa", cfg, workdir=tmp_path / "a")
    b = Net(["h"], f"{__import__('os').getpid() % 100000}sb", cfg, workdir=tmp_path / "b")
    c = Net(["h"], f"{__import__('os').getpid() % 100000}sc", cfg, workdir=tmp_path / "c")
    try:
        a.up()
        b.up()
        assert {a.subnet, b.subnet} == {200, 201}
        assert a.addr("h") != b.addr("h") and a.observer_addr != b.observer_addr
        with pytest.raises(NetError, match="no free subnet"):
            c.up()
        a.down()
        c.up()  # a's /24 is free again
        assert c.subnet == a.subnet
    finally:
        for n in (a, b, c):
            n.down()
    assert not [ns for ns in leftovers() if any(ns.startswith(f"{n.cfg.prefix}{n.suffix}") for n in (a, b, c))]


def test_the_demo_status_line_counts_world_and_bridges_and_fits_the_terminal():
    from simworld.demo import status_line

    class Lease:
        holder, epoch = "va1", 3

    alive = {"odvs/alive/sim", "odvs/alive/bridge/r1", "odvs/alive/va/va2", "odvs/alive/va/va1"}
    line = status_line("goals", alive, Lease, {"va1": "v2", "va2": "v1"}, "goal3", 2)
    assert line == ("[goals] alive: world, bridge r1, va1,va2 | drives: va1 (epoch 3) | goal: goal3 | "
                    "policies: va1:v2 va2:v1 | gates: 2")
    assert status_line("discovery", {"odvs/alive/sim", "odvs/alive/bridge/r1"}, None, {}, "-", 0).startswith(
        "[discovery] alive: world, bridge r1 | drives: -")  # starting up: world and bridge already count
    for width in (40, 79, 200):
        cut = status_line("goals", alive, Lease, {"va1": "v2", "va2": "v1"}, "goal3", 2, width)
        assert len(cut) <= width and (cut == line or cut.endswith("~"))


def test_the_demo_summary_reads_late_frames_and_watchdog_trips_from_the_processes_last_lines(tmp_path):
    from simworld.demo import stop_figures
    (tmp_path / "world.log").write_text("odvs-sim: ready\nodvs-sim: stopped at t=612.0 s; frames 18000 (late 4680); "
                                        "rescues 1; collisions 0; bad messages 0 ()\n")
    (tmp_path / "bridge.log").write_text("odvs-bridge r1: stopped (epoch 9; accepted 900, fenced 3, stale 0, "
                                         "out_of_order 0, estop_dropped 0, bad_request 0, watchdog_trips 2)\n")
    got = stop_figures({"world": tmp_path / "world.log", "bridge": tmp_path / "bridge.log",
                        "va1": tmp_path / "missing.log"})
    assert got == {"world_frames": {"sent": 18000, "late": 4680, "late_fraction": 0.26}, "watchdog_trips": 2}
    assert stop_figures({}) == {"world_frames": {"sent": None, "late": None, "late_fraction": None},
                                "watchdog_trips": None}
