"""Transport limits against a peer's oversized messages and connection floods (docs/security.md,
"Transport limits"; docs/reliability.md, "Floods and oversized messages").

* ``SessionConfig`` puts its limits into every session's Zenoh configuration, and each one takes
  effect on a live session: a message over ``max_message_bytes`` is dropped by Zenoh while it is
  reassembled (the link stays up and the next message arrives), the protocol's largest
  legitimate message (a 16 MiB policy record) still arrives.
* A running site (world, bridge, two agents as processes on 127.0.0.1) gets 50 MB messages on
  every key an agent may write, on the world's keys, and as query payloads to the bridge's and
  the agents' queryables. Each process's resident memory (``/proc/PID/status`` VmRSS) stays within
  ``RSS_BOUND_MB`` of what it held before, no liveliness token leaves, the agents keep reporting,
  the bridge keeps forwarding the holder's commands and the world keeps simulating.
* Connection floods: idle TCP connections that never start a handshake, against a plain-TCP peer
  and a mutual-TLS one, and a certified node that gets back within a stated bound.

Measured figures are printed (``pytest -s``).
"""
from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest
import zenoh

from bench.procmem import proc_mem_mb
from protocol import keys
from protocol.policy_record import DEFAULT_MAX_BYTES as RECORD_MAX_BYTES
from runtime.session import MAX_MESSAGE_BYTES, SessionConfig, free_port, open_session, wait_for_peers, zenoh_config
from runtime.wait import WaitTimeout, wait_until

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parent.parent
WORLD = ROOT / "tests" / "data" / "world_two.toml"
POLICY = ROOT / "docs" / "first_agent_best.npz"
SCALE = 4.0
PLACE = (2.75, 0.0, 0.5)  # seen by both va1 and va2 (tests/test_system_control.py)
BIG = 50 * 10**6  # bytes of each oversized message (the attack measured in docs/reliability.md)
REPEAT = 3  # oversized messages per key
# How much a process's resident memory may grow under the attack. Measured with the limits on:
# +14 to +28 MB at the peak; with Zenoh's 1 GiB default, +573 to +942 MB, kept (docs/reliability.md,
# "Floods and oversized messages"). The bound leaves room for the processes' own ups and downs at 4x.
RSS_BOUND_MB = 64.0
START_S = 120.0  # wall seconds for the processes to start and an agent to drive (2 shared cores)
SETTLE_S = 60.0  # bound for the processes to show they are past the attack


ARRIVE_S = 20.0  # bound for a message or a link that should come (they take ms here)
REFUSED_WATCH_S = 2.0  # how long a message that must not arrive is watched after a later one did
FLOOD = 300  # idle TCP connections of the measured flood


# ------------------------------------------------------------------------------ the settings
def test_every_limit_is_in_the_zenoh_configuration_of_every_session():
    conf = zenoh_config(SessionConfig(listen=("tcp/127.0.0.1:7447",)))
    assert conf.get_json("transport/link/rx/max_message_size") == str(MAX_MESSAGE_BYTES)
    assert conf.get_json("transport/unicast/accept_timeout") == "2000"
    assert conf.get_json("transport/unicast/accept_pending") == "1000"
    assert conf.get_json("transport/unicast/max_sessions") == "128"
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:7447"]'  # plain TCP has no TLS handshake
    # the protocol's largest message fits, with room for Zenoh's headers
    assert RECORD_MAX_BYTES < MAX_MESSAGE_BYTES <= RECORD_MAX_BYTES + 2**20
    tls = SessionConfig(listen=("tls/127.0.0.1:7447", "tls/127.0.0.1:7448#so_rcvbuf=65536"), tls_dir="d",
                        acl="off", tls_handshake_timeout_ms=1500)
    from runtime.session import listen_endpoint
    assert [listen_endpoint(e, tls) for e in tls.listen] == [
        "tls/127.0.0.1:7447#tls_handshake_timeout_ms=1500",
        "tls/127.0.0.1:7448#so_rcvbuf=65536;tls_handshake_timeout_ms=1500"]
    assert listen_endpoint("tls/127.0.0.1:7447#tls_handshake_timeout_ms=900", tls) == \
        "tls/127.0.0.1:7447#tls_handshake_timeout_ms=900"  # its own timeout is kept


@pytest.mark.parametrize(("kwargs", "key"), [
    ({"max_message_bytes": 1000}, "zenoh.max_message_bytes"),
    ({"max_message_bytes": 2**31}, "zenoh.max_message_bytes"),
    ({"accept_timeout_ms": 0}, "zenoh.accept_timeout_ms"),
    ({"accept_pending": 0}, "zenoh.accept_pending"),
    ({"max_sessions": 0}, "zenoh.max_sessions"),
    ({"tls_handshake_timeout_ms": 10}, "zenoh.tls_handshake_timeout_ms"),
])
def test_a_limit_out_of_range_is_refused_naming_its_key(kwargs, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        SessionConfig(**kwargs)


class _Payload:
    """A Zenoh payload stand-in that counts copies (``to_bytes``)."""

    def __init__(self, n: int) -> None:
        self.n, self.copies = n, 0

    def __len__(self) -> int:
        return self.n

    def to_bytes(self) -> bytes:
        self.copies += 1
        return bytes(self.n)


def test_an_oversized_payload_is_refused_by_its_size_before_it_is_copied():
    from protocol import messages as m
    from runtime.session import sized_payload
    big = _Payload(m.Detection.MAX_BYTES + 1)
    assert sized_payload(big, m.Detection.MAX_BYTES, "refused a detection on odvs/va/va3/detection") == \
        (None, f"refused a detection on odvs/va/va3/detection: {m.Detection.MAX_BYTES + 1} bytes exceeds the limit "
               f"{m.Detection.MAX_BYTES}")
    assert big.copies == 0
    ok = _Payload(m.Detection.MAX_BYTES)
    assert sized_payload(ok, m.Detection.MAX_BYTES, "x") == (bytes(m.Detection.MAX_BYTES), None) and ok.copies == 1
    # the agent's camera source: the refusal reaches the frame loop as a ValueError naming the size
    from agent.camera_source import ZenohCameraSource

    class _Sample:
        payload = _Payload(m.Frame.MAX_BYTES + 1)
    src = ZenohCameraSource.__new__(ZenohCameraSource)
    from agent.camera_source import LatestFrame
    src.camera, src._box = "va1", LatestFrame()
    src._on_frame(_Sample)
    with pytest.raises(ValueError, match=f"refused a frame of camera va1: frame: {m.Frame.MAX_BYTES + 1} bytes "
                                         f"exceeds the limit {m.Frame.MAX_BYTES}"):
        src.take(0.1)
    assert _Sample.payload.copies == 0


def _pair():
    """A listening receiver and a sender linked to it, both with the default limits."""
    port = free_port()
    rx = open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    tx = open_session(SessionConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    assert wait_for_peers(tx, 1, ARRIVE_S) and wait_for_peers(rx, 1, ARRIVE_S)
    return rx, tx


def test_a_message_over_the_limit_is_dropped_the_largest_legitimate_one_arrives_and_the_link_stays():
    rx, tx = _pair()
    got: list[int] = []
    try:
        sub = rx.declare_subscriber("odvs/test/big", lambda s: got.append(len(s.payload)))
        pub = tx.declare_publisher("odvs/test/big", congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, ARRIVE_S, "the receiver's subscriber known to the sender")
        for n in (RECORD_MAX_BYTES, MAX_MESSAGE_BYTES + 1, 1, 50 * 10**6, 2):
            pub.put(bytes(n))
        wait_until(lambda: 2 in got, ARRIVE_S, "the last, small message", detail=lambda: got)
        assert got == [RECORD_MAX_BYTES, 1, 2], got  # over the limit: dropped; the link carried on
        # a record-sized query reply (how agents serve their records) and a query payload over the limit
        asked: list[int] = []

        def serve(query):
            with query:
                asked.append(0 if query.payload is None else len(query.payload))
                query.reply(query.key_expr, bytes(RECORD_MAX_BYTES))
        qbl = rx.declare_queryable("odvs/test/q", serve)
        querier = tx.declare_querier("odvs/test/q")
        wait_until(lambda: querier.matching_status.matching, ARRIVE_S, "the queryable known to the querier")
        replies = [r.ok for r in tx.get("odvs/test/q", timeout=ARRIVE_S) if r.ok is not None]
        assert [len(r.payload) for r in replies] == [RECORD_MAX_BYTES]
        oversized = tx.get("odvs/test/q", payload=bytes(MAX_MESSAGE_BYTES + 1), timeout=REFUSED_WATCH_S)
        assert [r for r in oversized if r.ok is not None] == []  # (Zenoh answers the querier with a timeout)
        assert asked == [0], asked  # the oversized query never reached the queryable
        querier.undeclare()
        qbl.undeclare()
        pub.undeclare()
        sub.undeclare()
    finally:
        tx.close()
        rx.close()


def _idle(port: int, n: int) -> list[socket.socket]:
    """``n`` TCP connections to ``port`` that send nothing (the caller closes them)."""
    socks: list[socket.socket] = []
    try:
        for _ in range(n):
            socks.append(socket.create_connection(("127.0.0.1", port), timeout=5))
    except BaseException:
        for s in socks:
            s.close()
        raise
    return socks


def _closed_by_peer(s: socket.socket) -> bool:
    s.setblocking(False)
    try:
        return s.recv(1) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


def test_accept_timeout_pending_sessions_and_the_tls_handshake_timeout_take_effect(site_authority):
    """Each setting reaches Zenoh under the right key: set low, its effect shows at once."""
    port = free_port()
    # accept_timeout_ms: an idle connection is closed by the node after it (Zenoh's own: 10 s)
    with open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{port}",), accept_timeout_ms=300)):
        socks = _idle(port, 1)
        try:
            wait_until(lambda: _closed_by_peer(socks[0]), 5.0, "the idle connection closed after accept_timeout_ms")
        finally:
            socks[0].close()
    # accept_pending: beyond it, a new connection is closed at once (the others wait for the timeout)
    port = free_port()
    with open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{port}",), accept_pending=5, accept_timeout_ms=60_000)):
        socks = _idle(port, 12)
        try:
            wait_until(lambda: sum(_closed_by_peer(s) for s in socks) >= 7, 5.0,
                       "the connections beyond accept_pending closed at once")
        finally:
            for s in socks:
                s.close()
    # max_sessions: a second peer gets no session while one is linked
    port = free_port()
    with open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{port}",), max_sessions=1)) as node, \
            open_session(SessionConfig(connect=(f"tcp/127.0.0.1:{port}",))) as first:
        assert wait_for_peers(first, 1, ARRIVE_S)
        with open_session(SessionConfig(connect=(f"tcp/127.0.0.1:{port}",))) as second:
            assert not wait_for_peers(second, 1, REFUSED_WATCH_S)
        assert len(list(node.info.peers_zid())) == 1
    # tls_handshake_timeout_ms: an idle connection to a TLS port is dropped after it (Zenoh's own: 10 s)
    port = free_port()
    tls = SessionConfig(listen=(f"tls/127.0.0.1:{port}",), tls_dir=str(site_authority / "nodes" / "bridge-r1"),
                        tls_handshake_timeout_ms=300)
    with open_session(tls):
        socks = _idle(port, 1)
        try:
            wait_until(lambda: _closed_by_peer(socks[0]), 5.0, "the idle TLS connection dropped after the timeout")
        finally:
            socks[0].close()


# ------------------------------------------------------------------------------ oversized messages
def _rss(site, names) -> dict[str, float]:
    out = {}
    for name in names:
        mb = proc_mem_mb(site.procs[name].pid)["rss_mb"]
        assert mb is not None, f"{name} is gone"
        out[name] = mb
    return out


@pytest.mark.slow
def test_fifty_megabyte_messages_to_every_process_kind_leave_memory_and_links_alone(make_site):
    site = make_site(time_scale=SCALE)
    site.start_world(WORLD)
    site.start_bridge()
    site.wait_up(timeout_s=START_S)
    site.place_and_wait(*PLACE)
    for i, va in enumerate(("va1", "va2")):
        site.start_agent(va, policy=POLICY, seed=i + 1)
    site.wait(lambda o: sum(1 for f in o.forwarded if f.agent in ("va1", "va2")) > 20, START_S,
              "an agent driving the robot")
    names = ["world", "bridge", "agent-va1", "agent-va2"]
    tokens = {keys.ALIVE_SIM, keys.alive_bridge("r1"), keys.alive_agent("va1"), keys.alive_agent("va2")}
    site.wait_alive(*tokens)

    left: list[str] = []  # liveliness leaves seen during the attack: a lost link shows up here

    def on_alive(sample):
        if sample.kind == zenoh.SampleKind.DELETE:
            left.append(str(sample.key_expr))
    watch = site.session.liveliness().declare_subscriber(keys.ALL_ALIVE, on_alive)
    rogue_id = "va3"  # an agent id no process runs (on a plain site anyone may write its keys)
    puts = [keys.detection(rogue_id), keys.gates(rogue_id), keys.status(rogue_id), keys.policy(rogue_id),
            keys.goal_status("r1", rogue_id), keys.command("r1", rogue_id),  # keys an agent may write
            keys.sim_cmd_vel("r1"), keys.sim_control("r1")]  # the world's (the bridge's and the operator's)
    queries = [keys.lease_request("r1", rogue_id), keys.ALL_POLICIES]  # the bridge's and the agents' queryables
    big = bytes(BIG)
    t_attack = time.time()
    try:
        with open_session(SessionConfig(connect=(site.seed,))) as rogue, _PeakRss(site, names) as mem:
            assert wait_for_peers(rogue, 5, 20.0), "the rogue did not link to every process"
            pubs = [rogue.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in puts]
            wait_until(lambda: all(p.matching_status.matching for p in pubs), 20.0, "a subscriber of every key",
                       detail=lambda: [str(p.key_expr) for p in pubs if not p.matching_status.matching])
            for _ in range(REPEAT):
                for p in pubs:
                    p.put(big)
                for k in queries:
                    list(rogue.get(k, payload=big, target=zenoh.QueryTarget.ALL, timeout=2.0))
            for p in pubs:
                p.undeclare()
            t_end = time.time()
            # past the attack: every agent reports again, the bridge forwards the holder's commands,
            # the world simulates
            for va in ("va1", "va2"):
                site.wait_status(va, lambda st: st.t_wall > t_end, SETTLE_S, f"{va} reporting after the attack")
            with site.obs.lock:
                n = len(site.obs.forwarded)
            site.wait(lambda o: len(o.forwarded) > n + 10, SETTLE_S, "commands forwarded after the attack")
            site.wait_sim_s(1.0, SETTLE_S, "the world simulating after the attack")
    finally:
        watch.undeclare()
    before, peak = mem.before, mem.peak
    after = _rss(site, names)
    rows = {n: (before[n], peak[n], after[n]) for n in names}
    print(f"\n{REPEAT} x {BIG // 10**6} MB on {len(puts)} keys and {len(queries)} queryables, "
          f"{time.time() - t_attack:.1f} s:")
    for n, (b, p, a) in rows.items():
        print(f"  {n:<10} RSS {b:7.1f} MB before, peak {p:7.1f} MB (+{p - b:.1f}), after {a:7.1f} MB")
    assert not left, f"links lost during the attack: {left}"
    grown = {n: round(p - b, 1) for n, (b, p, a) in rows.items() if p - b > RSS_BOUND_MB}
    assert not grown, f"resident memory grew by more than {RSS_BOUND_MB} MB: {grown}"


# ------------------------------------------------------------------------------ connection floods
RELINK_BOUND_S = 5.0  # a new link under the flood must come up within this (Zenoh's old defaults: 11 s)


def test_idle_connections_do_not_shut_a_plain_tcp_node_to_new_links():
    """300 idle TCP connections (no Zenoh handshake) held open against a plain-TCP node: with
    Zenoh's 100 pending links and 10 s accept timeout every new link was closed for 11 s; with
    ``accept_pending`` above the flood and ``accept_timeout_ms`` 2 s a new peer links at once."""
    port = free_port()
    with open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{port}",))) as node:
        socks = _idle(port, FLOOD)
        try:
            t0 = time.monotonic()
            with open_session(SessionConfig(connect=(f"tcp/127.0.0.1:{port}",))) as peer:
                linked = wait_for_peers(peer, 1, RELINK_BOUND_S)
                took = time.monotonic() - t0
            print(f"\nplain TCP node, {FLOOD} idle connections: a new peer linked {linked} in {took:.2f} s")
            assert linked, f"no link within {RELINK_BOUND_S} s under {FLOOD} idle connections"
            # and the flood does not stay: the node closes the idle connections after accept_timeout_ms
            wait_until(lambda: all(_closed_by_peer(s) for s in socks), 30.0, "the idle connections closed",
                       detail=lambda: sum(_closed_by_peer(s) for s in socks))
        finally:
            for s in socks:
                s.close()
        assert len(list(node.info.peers_zid())) == 0


RECONNECT_BOUND_S = 10.0  # a certified node back in the mesh, linked to the flooded node (measured: 0.01-0.05 s)
STALL_WATCH_S = 3.0  # how long a direct link to the flooded node is waited for while its TLS listener stalls


def test_a_certified_node_gets_back_to_a_tls_node_under_an_idle_flood_through_the_mesh(site_authority):
    """300 idle TCP connections against a mutual-TLS node B. When their TLS handshakes time out,
    Zenoh's TLS listener sleeps 100 ms after each failed handshake before it accepts anything else
    (upstream eclipse-zenoh/zenoh#2685): for about 30 s no new link reaches B through its own
    listener, whatever accept_timeout_ms and accept_pending say (a direct dial, shown here). A
    certified node that dropped its link and comes back through another seed of the mesh is linked
    to B again at once: B hears of it by gossip and dials it itself (``RECONNECT_BOUND_S``)."""
    nodes = site_authority / "nodes"

    def tls(name, listen=True, connect=()):
        ep = (f"tls/127.0.0.1:{free_port()}",) if listen else ()
        return SessionConfig(listen=ep, connect=tuple(connect), tls_dir=str(nodes / name))
    seed_cfg = tls("world")
    seed = open_session(seed_cfg)
    b_cfg = tls("bridge-r1", connect=seed_cfg.listen)
    flooded = open_session(b_cfg)
    port = int(b_cfg.listen[0].rsplit(":", 1)[1])
    socks: list[socket.socket] = []
    try:
        assert wait_for_peers(flooded, 1, ARRIVE_S)

        def b_peers() -> set[str]:
            return {str(z) for z in flooded.info.peers_zid()}
        a_cfg = tls("va1", connect=seed_cfg.listen)
        with open_session(a_cfg) as agent:  # linked to B through the mesh before the flood ...
            zid = str(agent.info.zid())
            wait_until(lambda: zid in b_peers(), ARRIVE_S, "va1 linked to the bridge")
        wait_until(lambda: zid not in b_peers(), ARRIVE_S, "va1's link gone")  # ... then it dropped its link
        socks = _idle(port, FLOOD)
        t_flood = time.monotonic()
        # the stall starts when the idle handshakes time out: B starts closing them, one per 100 ms
        wait_until(lambda: any(_closed_by_peer(s) for s in socks[:20]), 60.0, "the idle TLS handshakes timing out")
        t_stall = time.monotonic()
        with open_session(tls("va1", connect=seed_cfg.listen)) as agent:
            zid = str(agent.info.zid())
            wait_until(lambda: zid in b_peers(), RECONNECT_BOUND_S, "va1 linked to the flooded bridge again")
            back = time.monotonic() - t_stall
        t_direct = time.monotonic()
        direct_linked = _direct_dial(b_cfg.listen[0], nodes / "va2")
        direct_s = time.monotonic() - t_direct
        print(f"\nTLS node, {FLOOD} idle connections: handshakes timed out after {t_stall - t_flood:.1f} s; "
              f"va1 back through the mesh in {back:.3f} s; a direct dial linked {direct_linked} "
              f"(watched {direct_s:.1f} s)")
        # if this fails, Zenoh's listener no longer stalls: docs/security.md ("Transport limits") is out of date
        assert not direct_linked, "a direct dial linked during the stall"
        assert str(seed.info.zid()) in b_peers(), "the flooded node lost an established link"
    finally:
        flooded.close()
        for s in socks:
            s.close()
        seed.close()


_DIAL = """
import os, sys
from runtime.session import SessionConfig, open_session, wait_for_peers
s = open_session(SessionConfig(connect=(sys.argv[1],), tls_dir=sys.argv[2]))
print("linked" if wait_for_peers(s, 1, float(sys.argv[3])) else "no link", flush=True)
os._exit(0)  # no close: closing while Zenoh still dials the stalled listener can wait out its own timeout
"""


def _direct_dial(endpoint: str, node_dir) -> bool:
    """Does a certified session that dials only ``endpoint`` get a link within ``STALL_WATCH_S``?
    In a process of its own (ended by its PID), so a dial still pending cannot hold up this one."""
    import subprocess
    import sys
    p = subprocess.Popen([sys.executable, "-c", _DIAL, endpoint, str(node_dir), str(STALL_WATCH_S)], cwd=ROOT,
                         stdout=subprocess.PIPE, text=True)
    try:
        out, _ = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate(timeout=10)
    return out.strip() == "linked"


RECORD_FLOOD = 40  # valid-looking records of 15 MB (the protocol allows 16 MiB) on a key an agent may write


class _PeakRss:
    """The largest VmRSS of some of a site's processes while the block runs, read every 50 ms."""

    def __init__(self, site, names) -> None:
        self.site, self.names = site, names
        self.before = _rss(site, names)
        self.peak = dict(self.before)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            for name, mb in _rss(self.site, self.names).items():
                self.peak[name] = max(self.peak[name], mb)

    def __enter__(self) -> "_PeakRss":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@pytest.mark.slow
def test_records_larger_than_the_agents_layout_allows_are_refused_before_they_are_copied(make_site):
    """A record of the agent's layout is at most ``AgentConfig.max_record_bytes`` (1.97 MB for the
    paper's); ``RECORD_FLOOD`` well-formed records of 15 MB (under the transport limit) on a key an
    agent may write are each refused by their size before they are copied, and counted."""
    import numpy as np

    from agent.settings import AgentConfig
    from protocol.policy_record import encode_record, make_record
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY)
    st = site.wait_status("va1", lambda st: st.policy_id is not None, START_S, "va1 running with its policy")
    rec = make_record(np.random.default_rng(1).random((133_000, 15)), "another-layout", agent="va3", version=1)
    wire = encode_record(rec)
    assert AgentConfig().max_record_bytes < len(wire) < RECORD_MAX_BYTES
    with open_session(SessionConfig(connect=(site.seed,))) as rogue, _PeakRss(site, ["agent-va1"]) as mem:
        assert wait_for_peers(rogue, 2, ARRIVE_S)
        pub = rogue.declare_publisher(keys.policy("va3"), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, ARRIVE_S, "va1's policy subscriber known to the rogue")
        for _ in range(RECORD_FLOOD):
            pub.put(wire)
        site.wait_status("va1", lambda s: s.rejected >= st.rejected + RECORD_FLOOD, SETTLE_S,
                         f"va1 counting the {RECORD_FLOOD} records it refused")
        pub.undeclare()
    b, pk = mem.before["agent-va1"], mem.peak["agent-va1"]
    print(f"\n{RECORD_FLOOD} records of {len(wire) / 1e6:.1f} MB on va3's policy key: va1 RSS {b:.1f} MB before, "
          f"peak {pk:.1f} MB (+{pk - b:.1f})")
    assert pk - b <= RSS_BOUND_MB, f"va1 grew by {pk - b:.1f} MB"


# ------------------------------------------------------------------------------ record queries
QUERY_FLOOD = 180  # record queries of the measured attack (about 30 bytes each)
PEER_RECORDS = 4  # records the agent holds besides its own (incompressible tables: 870 KB each)


def _status(site, agent: str):
    st = site.status(agent)
    assert st is not None, f"no status from {agent}"
    return st


@pytest.mark.slow
def test_record_queries_are_rate_limited_and_each_reply_is_capped(make_site):
    """An agent holding five records (about 3.7 MB) gets ``QUERY_FLOOD`` queries on
    ``odvs/policy/*`` as fast as one session sends them. It answers at most its burst plus its rate
    over the flood's duration, each answer at most ``policy_reply_max_bytes`` (its own record first),
    counts every refused query in its status ``rejected``, and answers an honest query once its
    budget has refilled."""
    import numpy as np

    from agent.config import preset
    from agent.settings import AgentConfig
    from protocol.policy_record import encode_record, make_record
    cfg = AgentConfig()
    layout = preset("paper")
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY)
    site.wait_status("va1", lambda st: st.policy_id is not None, START_S, "va1 running with its policy")
    rng = np.random.default_rng(7)
    for i in range(PEER_RECORDS):  # records of other origins, which va1 stores and re-serves
        rec = make_record(rng.random((layout.state.n_states, layout.actions.n)), layout.layout_id,
                          agent=f"va{5 + i}", version=1)
        site.put(keys.policy(f"va{5 + i}"), encode_record(rec), "va1's policy subscriber")

    origins = ["va1", *(f"va{5 + i}" for i in range(PEER_RECORDS))]

    def served() -> dict[str, int]:  # one query per origin: each answer is one record, under the cap
        return {str(r.ok.key_expr): len(r.ok.payload) for o in origins
                for r in site.session.get(keys.policy(o), timeout=5.0) if r.ok is not None}
    wait_until(lambda: len(served()) == len(origins), ARRIVE_S, "va1 serving every record", 1.0, detail=served)
    held = sum(served().values())
    rejected0 = _status(site, "va1").rejected
    time.sleep(cfg.policy_query_burst / cfg.policy_queries_per_s)  # the budget the queries above used, back
    with open_session(SessionConfig(connect=(site.seed,))) as rogue:
        assert wait_for_peers(rogue, 2, ARRIVE_S)
        got = [0] * QUERY_FLOOD
        ended: list[int] = []  # queries Zenoh has finished (every reply in, or the timeout)
        t0 = time.monotonic()
        for i in range(QUERY_FLOOD):  # each get returns at once; the replies come on Zenoh's threads
            def on_reply(reply, i=i):
                if reply.ok is not None:
                    got[i] += len(reply.ok.payload)
            rogue.get(keys.ALL_POLICIES, zenoh.handlers.Callback(on_reply, lambda i=i: ended.append(i)), timeout=5.0)
        flood_s = time.monotonic() - t0
        wait_until(lambda: len(ended) == QUERY_FLOOD, 60.0, "every query finished", detail=lambda: len(ended))
    answered = sum(1 for n in got if n)
    total = sum(got)
    print(f"\n{QUERY_FLOOD} record queries in {flood_s:.2f} s to an agent holding {held / 1e6:.2f} MB of records: "
          f"{answered} answered, {total / 1e6:.1f} MB sent back (largest answer {max(got) / 1e6:.2f} MB)")
    allowed = cfg.policy_query_burst + cfg.policy_queries_per_s * (flood_s + 1.0)
    assert answered <= allowed, f"{answered} queries answered, at most {allowed:.0f} allowed"
    assert max(got) <= cfg.policy_reply_max_bytes, f"an answer of {max(got)} bytes"
    refused = QUERY_FLOOD - answered
    site.wait_status("va1", lambda st: st.rejected >= rejected0 + refused, ARRIVE_S,
                     f"va1 counting the {refused} refused queries")
    # an honest query is answered again once the budget refills (one query per 1/rate s)
    def honest() -> int:
        return sum(len(r.ok.payload) for r in site.session.get(keys.ALL_POLICIES, timeout=5.0) if r.ok is not None)
    wait_until(honest, 10.0, "va1 answering an honest query again", 1.0 / cfg.policy_queries_per_s)
