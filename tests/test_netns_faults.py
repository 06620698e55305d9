"""Network faults with real hosts: the world, the bridge and two agents each in its own network
namespace on one switch (``harness.netns``), with their own addresses, and the test's own Zenoh
session on the switch side as the observer (``harness.site.ProcessSite`` with ``net=``).

First the harness itself is checked (a cut really cuts, the nftables loss really drops about the
share asked for, the delay relay really adds its delay to a round trip, both ways). Then one
partition run (module fixture, about 12 s at 4x simulated time) provides what the scenario tests
assert, from the traffic itself (lease states, accepted commands, ground truth, liveliness):

1. both agents see the robot, the holder drives;
2. the holder's host is cut off: (c) the robot comes to rest; (a) the bridge fences the holder
   (a new epoch or an empty lease), and the observer measures the Zenoh lease detection;
3. the link heals: the healed agent rejoins; then the other agent's host is cut, so only the
   healed agent can drive: (d) it is granted a new epoch and its commands are accepted;
4. over the whole run (b): at no moment are two controllers accepted.

Needs root, ``ip`` and ``nft``; skipped with the reason otherwise. Namespaces are named
``odvs-nf<pid>...`` and deleted in ``finally``. Rerun: ``.venv/bin/pytest -s tests/test_netns_faults.py``.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from harness.netns import Net, NetConfig, leftovers, unavailable
from harness.site import ProcessSite

pytestmark = [pytest.mark.timeout(600), pytest.mark.skipif(unavailable() is not None, reason=str(unavailable()))]

ROOT = Path(__file__).resolve().parent.parent
WORLD = ROOT / "tests" / "data" / "world_two.toml"
POLICY = ROOT / "docs" / "first_agent_best.npz"
HOSTS = {"world": "world", "bridge": "bridge", "agent-va1": "va1", "agent-va2": "va2"}


@dataclass(frozen=True)
class Scenario:
    """Every tunable of the partition run (simulated seconds where marked sim)."""

    time_scale: float = 4.0
    lease_ms: int = 1000  # Zenoh link lease of every process (see docs/network-faults.md)
    overlap_xy: tuple[float, float] = (2.75, 0.0)  # world_two: seen by va1 and va2
    overlap_yaw: float = 0.5
    start_timeout_s: float = 120.0  # wall, until the holder drives with both agents up
    moving_v: float = 0.05  # m/s: "the robot is moving"
    watchdog_s: float = 0.5  # sim, the bridge's default
    bridge_lease_s: float = 1.0  # sim, the bridge's default
    fence_timeout_s: float = 20.0  # wall
    partition_s: float = 2.0  # wall, the holder stays cut off this long after it was fenced
    rejoin_timeout_s: float = 40.0  # wall, heal -> the healed agent's token is back
    resume_timeout_s: float = 60.0  # wall, the healed agent drives again
    detect_slack_s: float = 0.5  # wall, on top of the lease, for the detection bound
    inflight_s: float = 0.2  # wall: a command already sent when the link went down may still be accepted this late


S = Scenario()


# --- the harness ----------------------------------------------------------------------------------
_ECHO = """
import socket, sys
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("0.0.0.0", int(sys.argv[1]))); s.listen()
print("up", flush=True)
while True:
    c, _ = s.accept()
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    while (d := c.recv(256)):
        c.sendall(d)
    c.close()
"""

_UDP_COUNT = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("0.0.0.0", int(sys.argv[1]))); s.settimeout(1.0)
print("up", flush=True)
n = 0
try:
    while True:
        s.recv(64); n += 1
except socket.timeout:
    print(n, flush=True)
"""


def _suffix(tag: str) -> str:
    return f"{os.getpid() % 100000}{tag}"


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


def _round_trips(addr: str, port: int, n: int, timeout_s: float = 10.0) -> list[float]:
    with socket.create_connection((addr, port), timeout=timeout_s) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        out = []
        for _ in range(n):
            t = time.monotonic()
            s.sendall(b"x")
            assert s.recv(8) == b"x"
            out.append(time.monotonic() - t)
        return out


@pytest.fixture
def net(tmp_path):
    n = Net(["a", "b"], _suffix("h"), NetConfig(), workdir=tmp_path)
    try:
        n.up()
    except Exception as exc:  # noqa: BLE001 - a sandbox without namespaces is a skip, not a failure
        n.down()
        pytest.skip(f"cannot make network namespaces here: {exc}")
    try:
        yield n
    finally:
        n.down()
    assert not [ns for ns in leftovers() if ns.startswith(f"{n.cfg.prefix}{n.suffix}")]


def test_cut_stops_all_traffic_and_heal_restores_it(net):
    echo = net.run("b", [sys.executable, "-c", _ECHO, "9100"], stdout=subprocess.PIPE)
    try:
        assert echo.stdout.readline().strip() == b"up"
        assert len(_round_trips(net.addr("b"), 9100, 3)) == 3
        net.cut("b")
        with pytest.raises(OSError):
            socket.create_connection((net.addr("b"), 9100), timeout=1.0)
        net.heal("b")
        assert len(_round_trips(net.addr("b"), 9100, 3)) == 3
    finally:
        _stop(echo)


def test_loss_rule_drops_about_the_share_asked_for(net):
    n_sent, percent = 400, 30.0
    rx = net.run("b", [sys.executable, "-c", _UDP_COUNT, "9101"], stdout=subprocess.PIPE)
    try:
        assert rx.stdout.readline().strip() == b"up"
        net.loss("a", percent, direction="out")
        # a datagram dropped by an output rule fails its sendto with EPERM: count on
        send = (f"import socket,time\ns=socket.socket(socket.AF_INET,socket.SOCK_DGRAM)\n"
                f"for i in range({n_sent}):\n try: s.sendto(b'x',('{net.addr('b')}',9101))\n"
                f" except PermissionError: pass\n time.sleep(0.001)\n")  # pacing: 1 kHz
        subprocess.run([*net.exec_prefix("a"), sys.executable, "-c", send], check=True, timeout=30)
        got = int(rx.communicate(timeout=10)[0].split()[-1])
        dropped = net.dropped("a")
    finally:
        _stop(rx)
    share = 1 - got / n_sent
    print(f"\nloss {percent:g} % asked: {n_sent - got}/{n_sent} datagrams lost ({100 * share:.1f} %), "
          f"nft counted {dropped}")
    assert 0 <= dropped - (n_sent - got) <= 2  # every loss is the rule's (IPv6 is off: little else crosses)
    assert abs(share - percent / 100) < 0.1  # 400 draws: sd 2.3 points
    net.clear("a")
    assert net.dropped("a") == 0


def test_delay_relay_adds_its_delay_to_every_round_trip_both_ways(net):
    delay_ms = 40.0
    echo_b = net.run("b", [sys.executable, "-c", _ECHO, "9102"], stdout=subprocess.PIPE)
    try:
        assert echo_b.stdout.readline().strip() == b"up"
        clean = min(_round_trips(net.addr("b"), 9102, 5))
        net.delay("b", delay_ms)
        inbound = _round_trips(net.addr("b"), 9102, 5)  # the observer connects to b: b's prerouting rule
        probe = ("import socket,time\ns=socket.create_connection(('%s',9102));s.setsockopt(6,1,1)\nfor _ in range(5):\n"
                 " t=time.monotonic();s.sendall(b'x');s.recv(8);print(time.monotonic()-t)\n" % net.addr("b"))
        net.delay("a", delay_ms)  # a connects to b: a's output rule, then b's prerouting rule
        out = subprocess.run([*net.exec_prefix("a"), sys.executable, "-c", probe], capture_output=True, text=True,
                             timeout=30, check=True).stdout
        both = [float(x) for x in out.split()]
        relayed_b, relayed_a = net.relayed("b"), net.relayed("a")
    finally:
        _stop(echo_b)
    d = delay_ms / 1000
    print(f"\nround trip: clean {1000 * clean:.2f} ms; through b's relay (+{delay_ms:g} ms each way) "
          f"min {1000 * min(inbound):.1f} ms; through a's and b's relays min {1000 * min(both):.1f} ms")
    assert clean < d
    assert 2 * d <= min(inbound) and 4 * d <= min(both)
    assert max(inbound) < 2 * d + 1.0 and max(both) < 4 * d + 1.0
    assert all(dst == f"{net.addr('b')}:9102" for _, dst in relayed_b) and len(relayed_b) == 2
    assert [dst for _, dst in relayed_a] == [f"{net.addr('b')}:9102"]


# --- the partition run ------------------------------------------------------------------------------
def _holder(o):
    return o.leases[-1][1].holder if o.leases else None




@pytest.fixture(scope="module")
def partition(tmp_path_factory):
    """Run the partition scenario once; return what was observed (plain data)."""
    import zenoh

    from protocol import keys

    why = unavailable()
    if why:
        pytest.skip(why)
    work = tmp_path_factory.mktemp("netns_partition")
    net = Net(["world", "bridge", "va1", "va2"], _suffix("p"), NetConfig(), workdir=work)
    try:
        net.up()
    except Exception as exc:  # noqa: BLE001
        net.down()
        pytest.skip(f"cannot make network namespaces here: {exc}")
    rec: dict = {"lease_ms": S.lease_ms, "time_scale": S.time_scale}
    alive_log: list = []  # (wall, kind, key)
    lock = threading.Lock()
    try:
        with ProcessSite(work, net=net, hosts=HOSTS, lease_ms=S.lease_ms, time_scale=S.time_scale) as site:
            def on_alive(sample):
                with lock:
                    alive_log.append((time.time(), str(sample.kind), str(sample.key_expr)))

            alive_sub = site.session.liveliness().declare_subscriber(keys.ALL_ALIVE_AGENTS, on_alive, history=True)
            try:
                _run_partition(site, net, rec, alive_log, lock, zenoh)
            finally:
                alive_sub.undeclare()
                for h in ("va1", "va2"):
                    net.heal(h)
                rec["exit_codes"] = site.close()
    finally:
        net.down()
    rec["leftover_namespaces"] = [ns for ns in leftovers() if ns.startswith(f"{net.cfg.prefix}{net.suffix}")]
    return rec


def _run_partition(site, net, rec, alive_log, lock, zenoh) -> None:
    from protocol import keys

    site.start_world(WORLD, extra=["--encoding", "jpeg"])
    site.start_bridge()
    site.wait_up(timeout_s=60)
    site.place(*S.overlap_xy, S.overlap_yaw)
    for i, va in enumerate(("va1", "va2")):
        site.start_agent(va, policy=POLICY, seed=i + 1)
    site.wait(lambda o: _holder(o) is not None and o.truth and abs(o.truth[-1].v) > S.moving_v
              and {"va1", "va2"} <= set(o.status), S.start_timeout_s, "a driving holder, both agents up")
    # 1. cut the driving holder off
    with site.obs.lock:
        first = site.obs.leases[-1][1]
        rec["first_holder"], rec["first_epoch"] = first.holder, first.epoch
        rec["both_saw_robot"] = all(site.obs.status[a].sees_robot for a in ("va1", "va2"))
        n_truth, n_lease, n_fwd = len(site.obs.truth), len(site.obs.leases), len(site.obs.forwarded)
        rec["t_cut_sim"] = site.obs.truth[-1].t
        rec["v_at_cut"] = site.obs.truth[-1].v
    h1 = rec["first_holder"]
    h2 = "va2" if h1 == "va1" else "va1"
    rec["t_cut_wall"] = time.time()
    net.cut(h1)
    rec["t_cut_done_wall"] = time.time()  # the `ip` command has returned: the link is down
    # (c) the robot comes to rest; (a) the bridge fences the holder
    # (each wait answers: each scenario test asserts what it needs from the record, so one missed
    # step does not hide the others)
    site.saw(lambda o: any(t.v == 0.0 and t.w == 0.0 for t in o.truth[n_truth:]), S.fence_timeout_s,
             "robot at rest", check_procs=False)
    site.saw(lambda o: any(x.epoch > rec["first_epoch"] or x.holder != h1 for _, x in o.leases[n_lease:]),
             S.fence_timeout_s, "fenced", check_procs=False)
    site.saw(lambda o: keys.alive_agent(h1) not in o.alive, S.fence_timeout_s, "token gone", check_procs=False)
    time.sleep(S.partition_s)  # the partition itself: the holder stays cut off this long (under test)
    with site.obs.lock:
        rest = next((t.t for t in site.obs.truth[n_truth:] if t.v == 0.0 and t.w == 0.0), None)
        rec["rest_after_cut_sim"] = None if rest is None else rest - rec["t_cut_sim"]
        after = [(w, x) for w, x in site.obs.leases[n_lease:] if x.epoch > rec["first_epoch"] or x.holder != h1]
        rec["fence"] = None if not after else {"wall_after_cut": after[0][0] - rec["t_cut_wall"],
                                               "wall": after[0][0],
                                               "cause": after[0][1].cause, "holder": after[0][1].holder,
                                               "epoch": after[0][1].epoch}
        rec["fwd_during_partition"] = [(f.agent, f.epoch) for f in site.obs.forwarded[n_fwd:]]
        n_fwd_heal = len(site.obs.forwarded)
        rec["max_epoch_before_heal"] = max(x.epoch for _, x in site.obs.leases)
    with lock:
        gone = [w for w, k, key in alive_log if key == keys.alive_agent(h1) and "DELETE" in k and w > rec["t_cut_wall"]]
    rec["token_gone_after_cut_s"] = gone[0] - rec["t_cut_wall"] if gone else None
    # 2. heal; the healed agent rejoins; then cut the other one, so only the healed agent can drive
    rec["t_heal_wall"] = time.time()
    net.heal(h1)
    site.saw(lambda o: keys.alive_agent(h1) in o.alive, S.rejoin_timeout_s, "rejoined", check_procs=False)
    with lock:
        back = [w for w, k, key in alive_log if key == keys.alive_agent(h1) and "PUT" in k and w > rec["t_heal_wall"]]
    rec["rejoined_after_heal_s"] = back[0] - rec["t_heal_wall"] if back else None
    with site.obs.lock:
        rec["fwd_after_heal_before_cut2"] = [(f.agent, f.epoch) for f in site.obs.forwarded[n_fwd_heal:]]
        n_lease2 = len(site.obs.leases)
    net.cut(h2)
    rec["t_cut2_wall"] = time.time()
    site.place(*S.overlap_xy, S.overlap_yaw)

    def resumed(o):
        grants = [x for _, x in o.leases[n_lease2:] if x.holder == h1 and x.epoch > rec["max_epoch_before_heal"]]
        return bool(grants) and any(f.agent == h1 and f.epoch == grants[0].epoch for f in o.forwarded[n_fwd_heal:])

    site.saw(resumed, S.resume_timeout_s, "the healed agent drives", check_procs=False)
    with site.obs.lock:
        grants = [(w, x) for w, x in site.obs.leases[n_lease2:] if x.holder == h1 and
                  x.epoch > rec["max_epoch_before_heal"]]
        rec["resume"] = None if not grants else {
            "epoch": grants[0][1].epoch, "cause": grants[0][1].cause,
            "wall_after_heal": grants[0][0] - rec["t_heal_wall"],
            "accepted": sum(1 for f in site.obs.forwarded[n_fwd_heal:]
                            if f.agent == h1 and f.epoch == grants[0][1].epoch)}
        rec["forwarded"] = [(f.agent, f.epoch, f.t_wall) for f in site.obs.forwarded]
        rec["leases"] = [(w, x.epoch, x.holder, x.cause) for w, x in site.obs.leases]
        rec["h1"], rec["h2"] = h1, h2
    print(f"\npartition run: holder {h1} cut at v={rec['v_at_cut']:.2f} m/s; rest after "
          f"{rec['rest_after_cut_sim']} s sim; fence {rec['fence']}; token gone after "
          f"{rec['token_gone_after_cut_s']} s wall; rejoined {rec['rejoined_after_heal_s']} s after heal; "
          f"resume {rec['resume']}")


def holder_violations(leases: list[tuple], forwarded: list[tuple]) -> list[str]:
    """Every moment at which two controllers were accepted, as text (empty: none).

    ``leases``: (wall, epoch, holder, cause) in arrival order; ``forwarded``: (agent, epoch, t_wall)
    in arrival order. A violation is: two holders announced under one epoch; a grant whose epoch
    is not above every earlier one; an accepted command of an epoch older than one already
    accepted (interleaving); an accepted command from an agent other than its epoch's holder."""
    out, holder_of, newest_grant = [], {}, 0
    for _, epoch, holder, cause in leases:
        if holder is None:
            continue
        if holder_of.setdefault(epoch, holder) != holder:
            out.append(f"epoch {epoch} announced for {holder_of[epoch]} and {holder}")
        if cause in ("claim", "handoff"):
            if epoch <= newest_grant:
                out.append(f"grant of epoch {epoch} after epoch {newest_grant}")
            newest_grant = max(newest_grant, epoch)
    newest = 0
    for agent, epoch, _ in forwarded:
        if epoch < newest:
            out.append(f"accepted {agent}'s command of epoch {epoch} after one of epoch {newest}")
        newest = max(newest, epoch)
        if epoch in holder_of and holder_of[epoch] != agent:
            out.append(f"accepted {agent}'s command under epoch {epoch} held by {holder_of[epoch]}")
    return out


def test_holder_violations_finds_interleaving():
    leases = [(0, 1, "va1", "claim"), (1, 2, "va2", "claim")]
    assert holder_violations(leases, [("va1", 1, 0), ("va2", 2, 1)]) == []
    assert holder_violations(leases, [("va1", 1, 0), ("va2", 2, 1), ("va1", 1, 2)])  # old epoch after new
    assert holder_violations(leases, [("va2", 1, 0)])  # not its epoch
    assert holder_violations([*leases, (2, 2, "va1", "claim")], [])  # one epoch, two holders; epoch not above


def test_a_partitioned_holder_is_fenced(partition):
    r = partition
    assert r["fence"] is not None, "the bridge never moved the lease away from the cut-off holder"
    assert r["fence"]["cause"] in ("expired", "holder_left", "claim"), r["fence"]
    assert r["fence"]["holder"] != r["h1"]
    # of the cut-off holder's old epoch, only commands already in flight at the cut were accepted,
    # and none after the bridge fenced it
    old = [t for a, e, t in r["forwarded"] if a == r["h1"] and e == r["first_epoch"] and t > r["t_cut_done_wall"]]
    assert all(t <= r["t_cut_done_wall"] + S.inflight_s for t in old), \
        [round(t - r["t_cut_done_wall"], 3) for t in old]
    assert all(t < r["fence"]["wall"] for t in old)
    after_fence = [(a, e) for a, e, t in r["forwarded"] if a == r["h1"] and e <= r["first_epoch"] and
                   t >= r["fence"]["wall"]]
    assert after_fence == [], after_fence
    print(f"\n(a) fenced {r['fence']['wall_after_cut']:.3f} s wall after the cut ({r['fence']['cause']}; "
          f"bridge lease {S.bridge_lease_s} s sim = {S.bridge_lease_s / S.time_scale:.2f} s wall); "
          f"{len(old)} of its commands in flight at the cut accepted "
          f"{[round(t - r['t_cut_done_wall'], 3) for t in old]} s after it, none after the fence")


def test_at_no_moment_are_two_controllers_accepted(partition):
    r = partition
    from harness.observe import controller_violations

    found = holder_violations(r["leases"], r["forwarded"])
    assert found == [], found
    epochs = [e for _, e, h, c in r["leases"] if c in ("claim", "handoff")]
    assert epochs == sorted(set(epochs)) and len(epochs) >= 2, epochs  # control moved at least once
    from protocol import messages as m

    fwd = [m.Forwarded(robot="r1", agent=a, epoch=e, seq=0, v_req=0.0, w_req=0.0, t_wall=t, latency_s=0.0)
           for a, e, t in r["forwarded"]]
    assert controller_violations(fwd) == 0
    print(f"\n(b) {len(r['forwarded'])} accepted commands under epochs {sorted(set(epochs))}: one holder at a time")


def test_the_robot_stops_when_its_controller_is_cut_off(partition):
    r = partition
    assert abs(r["v_at_cut"]) > S.moving_v, "the robot was not moving when its holder was cut off"
    assert r["rest_after_cut_sim"] is not None, "the robot never came to rest after the cut"
    bound = S.watchdog_s + S.bridge_lease_s
    assert r["rest_after_cut_sim"] <= bound, f"at rest only {r['rest_after_cut_sim']:.2f} s sim after the cut"
    print(f"\n(c) robot at rest {r['rest_after_cut_sim']:.3f} s sim after the cut (bound watchdog + lease {bound} s)")


def test_control_resumes_after_the_heal(partition):
    r = partition
    assert r["rejoined_after_heal_s"] is not None, "the healed agent's token never came back"
    assert r["resume"] is not None, "the healed agent was not granted again"
    assert r["resume"]["accepted"] >= 1
    print(f"\n(d) {r['h1']} rejoined {r['rejoined_after_heal_s']:.2f} s after the heal; granted epoch "
          f"{r['resume']['epoch']} ({r['resume']['cause']}) {r['resume']['wall_after_heal']:.2f} s after the heal, "
          f"{r['resume']['accepted']} commands accepted")


def test_zenoh_lease_notices_the_cut_within_the_lease(partition):
    r = partition
    gone = r["token_gone_after_cut_s"]
    assert gone is not None, "the observer never saw the cut-off agent's token go"
    assert gone <= S.lease_ms / 1000 + S.detect_slack_s, f"token gone only {gone:.2f} s after the cut"
    print(f"\nZenoh lease {S.lease_ms} ms: the cut-off agent's token gone {gone:.3f} s after the cut")


def test_every_process_exited_cleanly_and_no_namespace_is_left(partition):
    assert partition["leftover_namespaces"] == []
    assert all(c == 0 for c in partition["exit_codes"].values()), partition["exit_codes"]


# --- smoke of bench/netfault.py: control through loss and delay -------------------------------------
@dataclass(frozen=True)
class Impaired:
    """The impaired control smoke: one agent behind loss and delay, at a real robot's clock."""

    time_scale: float = 1.0  # the bridge drops commands older than 0.25 s sim: no scaling of a delay
    lease_ms: int = 1000
    loss_percent: float = 10.0
    delay_ms: float = 50.0  # each direction: +100 ms on every round trip of the agent
    accepted: int = 20  # accepted commands to wait for
    timeout_s: float = 120.0


def test_control_works_through_loss_and_delay_and_every_link_goes_through_the_relay(tmp_path):
    c = Impaired()
    net = Net(["world", "bridge", "va1"], _suffix("i"), NetConfig(), workdir=tmp_path)
    try:
        net.up()
    except Exception as exc:  # noqa: BLE001
        net.down()
        pytest.skip(f"cannot make network namespaces here: {exc}")
    try:
        net.delay("va1", c.delay_ms)
        net.loss("va1", c.loss_percent)
        hosts = {k: v for k, v in HOSTS.items() if k != "agent-va2"}
        with ProcessSite(tmp_path, net=net, hosts=hosts, lease_ms=c.lease_ms, time_scale=c.time_scale) as site:
            site.start_world(WORLD, extra=["--encoding", "jpeg"])
            site.start_bridge()
            site.wait_up(timeout_s=60)
            site.place(*S.overlap_xy, S.overlap_yaw)
            site.start_agent("va1", policy=POLICY, seed=1)
            t0 = time.monotonic()
            site.wait(lambda o: sum(f.agent == "va1" for f in o.forwarded) >= c.accepted, c.timeout_s,
                      "va1 drives through the impairment")
            took = time.monotonic() - t0
            with site.obs.lock:
                latency = sorted(f.latency_s for f in site.obs.forwarded if f.agent == "va1")
                moved = max(abs(t.v) for t in site.obs.truth)
            relayed = net.relayed("va1")
            dropped = net.dropped("va1")
    finally:
        net.down()
    dsts = {d.rsplit(":", 1)[0] for _, d in relayed} | {s.rsplit(":", 1)[0] for s, _ in relayed}
    # the agent's links to the world, the bridge and the observer all went through the relay
    assert {net.addr("world"), net.addr("bridge"), net.observer_addr} <= dsts, relayed
    assert dropped > 0 and moved > S.moving_v
    # one way through the relay takes at least its delay (latency_s: the bridge's receive - t_wall)
    assert latency[0] >= c.delay_ms / 1000 * 0.9, latency[:3]
    print(f"\nimpaired ({c.loss_percent:g} % loss, +{c.delay_ms:g} ms each way): {c.accepted} commands accepted "
          f"{took:.1f} s after va1 started; command latency p50 {1000 * latency[len(latency) // 2]:.0f} ms; "
          f"{len(relayed)} connections relayed, {dropped} packets dropped")
