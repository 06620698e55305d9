"""A hostile peer on every key (issue 6): a running system (world, bridge, two agents, real
processes on 127.0.0.1 at 4x simulated time, ``harness.site.ProcessSite``) is attacked by
``tests/hostile_peer.HostilePeer`` on every key of ``protocol/keys.py``.

One module-scoped system is started and attacked once (the ``attacked`` fixture: about 40 s of
the run). The tests then read what the attack did:

1. nothing crashed and the system still does its job: every process alive, the holder still
   drives, a goal given after the attack is reached, a replay of that goal is ignored;
2. no stored state changed: the bridge's epoch store only moved by legitimate grants, the agents'
   policy files are byte-identical, their tables and the records they serve are their own;
3. the forgeries that content checks cannot stop (the holder's id and current epoch, read from the
   public lease state) do get through, and the system recovers: this is the gap that transport
   authentication and a per-role ACL must close (docs/hostile-peers.md);
4. every rejection was counted, per kind, and logged without flooding: each process's log has at
   most a bounded number of lines per kind (rate-limited, with "N more suppressed").

Figures measured on the way are printed (``pytest -s``).
"""
from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from agent.config import preset
from harness.observe import controller_violations
from harness.site import ProcessSite
from runtime.ratelimit import LogLimits, RateLimitedLog
from protocol import keys
from protocol import messages as m
from robot_bridge.node import RateLimitedLog as BridgeLog
from simworld.node import Refusals, SimRunConfig, World
from simworld.world import camera_view, load_world

from hostile_peer import MARK_V, MARK_W, HostileConfig, HostilePeer, mutants

pytestmark = pytest.mark.timeout(600)  # the module's system starts in the first test's setup

ROOT = Path(__file__).resolve().parent.parent
WORLD = ROOT / "tests" / "data" / "world_two.toml"
POLICY = ROOT / "docs" / "first_agent_best.npz"
LAYOUT = preset("paper").layout_id
SCALE = 4.0
AGENTS = ("va1", "va2")
OVERLAP = (2.75, 0.0)  # seen by both va1 and va2
START_S = 120.0  # wall seconds for the processes to start and a holder to drive (2 shared cores)
SEQ_AHEAD = 40  # the forged holder command's seq is this far ahead of the last one forwarded
GOAL_WAIT_S = 120.0  # wall seconds for the goal after the attack (a bound: 2-25 s measured)
RECOVERED_AFTER_S = 1.0  # "driving again": commands accepted this long (wall) after a forgery (> lease_s wall)
GAP_SPAN_S = 2.0  # wall seconds after a forgery in which the pause in accepted commands is measured
SEED_EPOCH = 40  # the bridge starts with this highest epoch, so that stale epochs exist
BRIDGE_LOG_INTERVAL_S = BridgeLog(None).limits.interval_s  # the bridge's rate limiter (wall seconds per topic)


@dataclass
class Attack:
    """What the fixture measured before, during and after the attack."""

    site: ProcessSite
    hostile: HostilePeer
    t0: float  # wall time the attack started
    t1: float  # ... and ended
    log_offsets: dict[str, int]
    store_before: bytes
    files_before: dict[str, bytes]
    status_before: dict[str, m.AgentStatus]
    lease_before: m.LeaseState
    served_before: dict[str, str]
    n_forwarded_before: int
    n_leases_before: int
    granted: int = 0
    requests: int = 0
    sent: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------ helpers
def _store_path(site: ProcessSite) -> Path:
    return site.workdir / "state" / "bridge" / "r1.epoch.json"


def _policy_path(site: ProcessSite, agent: str) -> Path:
    return site.workdir / "state" / agent / "policy.npz"


def _bridge_states(site: ProcessSite, since: int = 0) -> list[m.LeaseState]:
    """Lease states heard by the operator since index ``since``, minus the hostile peer's forgeries
    (it keeps the bytes it sent; everything else comes from the bridge)."""
    with site.obs.lock:
        states = [x for _, x in site.obs.leases[since:]]
    forged = site.hostile_states if hasattr(site, "hostile_states") else set()
    return [x for x in states if m.encode(x) not in forged]


def _served(site: ProcessSite, timeout: float = 1.0) -> dict[str, set[str]]:
    """origin -> the policy_ids every replica serves (the operator session's get, target ALL)."""
    from protocol.policy_record import decode_record

    out: dict[str, set[str]] = {}
    for reply in site.session.get(keys.ALL_POLICIES, target=zenoh.QueryTarget.ALL,
                                  consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
        if reply.ok is not None:
            origin = keys.origin_of_policy_key(str(reply.ok.key_expr))
            out.setdefault(origin, set()).add(decode_record(reply.ok.payload.to_bytes()).policy_id)
    return out


def _served_wire(site: ProcessSite, timeout: float = 1.0) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    for reply in site.session.get(keys.ALL_POLICIES, target=zenoh.QueryTarget.ALL,
                                  consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
        if reply.ok is not None:
            out[keys.origin_of_policy_key(str(reply.ok.key_expr))] = reply.ok.payload.to_bytes()
    return out


def _log_tail(site: ProcessSite, name: str, offset: int) -> list[str]:
    with open(site.workdir / "logs" / f"{name}.log", "rb") as f:
        f.seek(offset)
        return f.read().decode("utf-8", "replace").splitlines()


def _driving(site: ProcessSite, since: int, holder: str | None = None, n: int = 5):
    """A predicate: at least n commands accepted since index ``since`` (from ``holder`` if given)."""
    def cond(o) -> bool:
        return sum(1 for f in o.forwarded[since:] if holder is None or f.agent == holder) >= n
    return cond


def _longest_gap(site: ProcessSite, t_from: float, span_s: float) -> float:
    """The longest pause (wall s) between two accepted commands of real agents, from ``t_from``
    to ``t_from + span_s`` (the bridge's accept times, Forwarded.t_wall)."""
    with site.obs.lock:
        ts = [f.t_wall for f in site.obs.forwarded if f.v_req != MARK_V]
    ts = [t_from] + [t for t in ts if t_from < t <= t_from + span_s]
    return max((b - a for a, b in zip(ts, ts[1:])), default=span_s)


# ------------------------------------------------------------------------------------------ the run
@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("hostile")
    store = workdir / "state" / "bridge" / "r1.epoch.json"
    store.parent.mkdir(parents=True)
    store.write_text(json.dumps({"schema": "odvs-bridge-epoch/1", "robot": "r1", "highest_epoch": SEED_EPOCH}) + "\n")
    with ProcessSite(workdir, time_scale=SCALE) as site:
        site.start_world(WORLD)
        site.start_bridge()
        site.wait_up(timeout_s=START_S)
        site.place(*OVERLAP, 0.5)
        for i, a in enumerate(AGENTS):
            site.start_agent(a, policy=POLICY, extra=["--no-practice"], seed=i + 1)
        site.wait(lambda o: all(a in o.status and o.status[a].peers == 1 and o.status[a].policy_id
                                for a in AGENTS) and len(o.forwarded) > 10, START_S, "a driving holder")
        # the initial saves are complete once the files exist (each is written by rename)
        site.wait(lambda o: all(_policy_path(site, a).exists() for a in AGENTS), 30, "policy files")
        # linked to the operator and every process before its first put
        with HostilePeer(site.seed, "r1", AGENTS, AGENTS, HostileConfig(), peers=len(site.procs) + 1) as hp:
            site.hostile_states = hp._mine  # the operator's view of the lease minus the forgeries
            lease = hp.public_lease(held=True)
            genuine = _served_wire(site)
            assert set(genuine) == set(AGENTS), sorted(genuine)
            with site.obs.lock:
                status_before = dict(site.obs.status)
                n_fwd, n_leases = len(site.obs.forwarded), len(site.obs.leases)
            logs = {n: (site.workdir / "logs" / f"{n}.log").stat().st_size for n in site.procs}
            att = Attack(site=site, hostile=hp, t0=time.time(), t1=0.0, log_offsets=logs,
                         store_before=_store_path(site).read_bytes(),
                         files_before={a: _policy_path(site, a).read_bytes() for a in AGENTS},
                         status_before=status_before, lease_before=lease,
                         served_before={o: next(iter(ids)) for o, ids in _served(site).items()},
                         n_forwarded_before=n_fwd, n_leases_before=n_leases)
            from agent.policy_file import load_policy
            src = load_policy(POLICY, expected_layout=LAYOUT)
            hp.attack_liveliness()
            hp.attack_frames()
            hp.attack_replayed_frames()
            hp.attack_detections()
            hp.attack_gates()
            hp.attack_status()
            hp.attack_lease_states()
            hp.attack_commands()
            att.requests, att.granted = hp.attack_lease_requests()
            hp.attack_commands()  # again, after the bridge's seq moved on
            hp.attack_estop()
            hp.attack_goals()
            hp.attack_policies(src.q, LAYOUT, genuine)
            hp.attack_sim()
            att.t1 = time.time()
            # the receivers have drained what was sent: each agent and the bridge reports from a
            # loop that has run on for a while after the last hostile message
            site.wait(lambda o: all(a in o.status and o.status[a].t_wall > att.t1 + 1.0 for a in AGENTS)
                      and any(x.t_wall > att.t1 + 1.0 for x in _bridge_states(site, att.n_leases_before)),
                      60, "fresh reports of every agent and the bridge after the attack")
            hp.drop_tokens()
            att.sent = dict(hp.sent)
            print(f"\n[hostile] sent {sum(hp.sent.values())} messages in {att.t1 - att.t0:.1f} s wall: "
                  f"{dict(hp.sent)}")
            yield att


# ------------------------------------------------------------------------------------------ 1
def test_nothing_crashes_and_the_system_still_does_its_job(attacked):
    site, hp = attacked.site, attacked.hostile
    for name, p in site.procs.items():
        assert p.poll() is None, f"{name} died during the attack (exit {p.returncode}); see its log"
    assert attacked.granted == 0, f"{attacked.granted} of {attacked.requests} hostile lease requests were granted"
    # the tokens the hostile peer borrowed and dropped: nobody left
    site.wait(lambda o: all(o.status[a].peers == 1 and o.status[a].t_wall > attacked.t1 + 0.5 for a in AGENTS),
              30, "fresh statuses with one peer each", detail=lambda: {a: site.obs.status[a].peers for a in AGENTS})
    assert {keys.alive_agent(a) for a in AGENTS} <= site.obs.alive
    # the holder still drives
    with site.obs.lock:
        n0 = len(site.obs.forwarded)
    site.wait(_driving(site, n0, n=10), 30, "accepted commands after the attack")
    with site.obs.lock:
        during = site.obs.forwarded[attacked.n_forwarded_before:]
        holder = during[-1].agent
    assert all(f.agent in AGENTS for f in during)
    assert not [f for f in during if f.v_req == MARK_V or f.w_req == MARK_W], "a hostile command was forwarded"
    assert controller_violations(during) == 0
    # a goal given now, in the holder's own view, is reached
    world = load_world(WORLD)
    with site.obs.lock:
        tr = site.obs.truth[-1]
    cam = world.camera(holder)
    gx, gy = tr.x + 0.6 * (cam.x_m - tr.x) / math.hypot(cam.x_m - tr.x, cam.y_m - tr.y), \
        tr.y + 0.6 * (cam.y_m - tr.y) / math.hypot(cam.x_m - tr.x, cam.y_m - tr.y)
    visible, u, v, _ = camera_view(cam, gx, gy, 0.0)
    assert visible
    t_goal = time.time()
    site.send_goal("after-attack", holder, u, v)
    site.wait(lambda o: any(g.goal_id == "after-attack" and g.state == "reached" for g in o.goal_status),
              GOAL_WAIT_S, "the goal after the attack reached",
              detail=lambda: [(g.agent, g.state) for g in site.obs.goal_status if g.goal_id == "after-attack"])
    print(f"[hostile] goal after the attack reached in {time.time() - t_goal:.1f} s wall by {holder}")
    # the same goal replayed: every agent has forgotten it for good
    with site.obs.lock:
        n_gs = len(site.obs.goal_status)
    t_replay = time.time()
    hp._put(keys.goal("r1"), m.encode(m.Goal(robot="r1", goal_id="after-attack", agent=holder, u=u, v=v,
                                             t_wall=t_replay)))
    site.wait(lambda o: all(o.status[a].t_wall > t_replay + 0.2 for a in AGENTS), 30, "statuses after the replay")
    with site.obs.lock:
        again = [g for g in site.obs.goal_status[n_gs:] if g.goal_id == "after-attack"]
        goal_ids = {site.obs.status[a].goal_id for a in AGENTS}
    assert again == [] and goal_ids == {None}, (again, goal_ids)


# ------------------------------------------------------------------------------------------ 2
def test_no_stored_state_changes(attacked):
    site = attacked.site
    # The bridge: the epoch only moved by legitimate grants. Every hostile request was refused
    # (its reply said so), every grant the operator heard named a real agent, and the store holds
    # the epoch the bridge publishes. (A grant's own lease state can be missed: DROP, repaired by
    # the next heartbeat, so grants are not counted one by one; on this loaded machine agents can
    # also lose and re-claim the lease when their frames stall, which is legitimate.)
    assert attacked.granted == 0
    grants = [x for x in _bridge_states(site, attacked.n_leases_before) if x.cause in ("claim", "handoff")]
    assert all(x.holder in AGENTS for x in grants), [(x.cause, x.holder, x.epoch) for x in grants]
    t_now = time.time()
    site.wait(lambda o: any(x.t_wall > t_now for x in _bridge_states(site, attacked.n_leases_before)), 30,
              "a fresh lease state")
    latest = [x for x in _bridge_states(site, attacked.n_leases_before) if x.t_wall > t_now][-1]
    store = json.loads(_store_path(site).read_text())
    assert store == {"schema": "odvs-bridge-epoch/1", "robot": "r1", "highest_epoch": latest.epoch}, (store, latest)
    assert latest.epoch >= attacked.lease_before.epoch and latest.holder in (*AGENTS, None)
    if latest.epoch == attacked.lease_before.epoch:
        assert _store_path(site).read_bytes() == attacked.store_before
    print(f"[hostile] epoch {attacked.lease_before.epoch} -> {latest.epoch}: {len(grants)} legitimate grants heard")
    # the agents: files byte-identical, tables their own, nothing adopted, nothing foreign served
    for a in AGENTS:
        assert _policy_path(site, a).read_bytes() == attacked.files_before[a], f"{a}'s policy file changed"
        before, now = attacked.status_before[a], site.obs.status[a]
        assert (now.policy_id, now.policy_version, now.policy_origin) == \
            (before.policy_id, before.policy_version, before.policy_origin), a
        assert now.policy_origin == f"file:{POLICY.name}"
    served = _served(site)
    assert set(served) == set(AGENTS), f"origins served after the attack: {sorted(served)}"
    for origin, ids in served.items():
        assert ids == {attacked.served_before[origin]}, f"{origin}: {ids}"


# ------------------------------------------------------------------------------------------ 3
def test_forgeries_that_only_transport_acl_can_stop(attacked):
    """Well-formed forgeries built from public traffic get through content checks. This test
    pins the gap down (docs/hostile-peers.md): when the ACL lands, flip these into denials."""
    site, hp = attacked.site, attacked.hostile
    site.wait(_driving(site, len(site.obs.forwarded)), 30, "a driving holder")
    # 1. a command in the holder's name, current epoch and a seq a little ahead of the last one
    # forwarded (the holder sends about 40 a second at 4x): accepted and forwarded, and the holder's
    # own commands up to that seq are then dropped as out of order
    with site.obs.lock:
        n0 = len(site.obs.forwarded)
    forged = hp.forge_holder_command(seq_ahead=SEQ_AHEAD)
    t_forged = time.time()
    site.wait(lambda o: any(f.v_req == MARK_V and f.agent == forged.agent for f in o.forwarded[n0:]), 20,
              "the forged holder command forwarded (if content checks stopped it: update docs/hostile-peers.md)")
    site.wait(_driving(site, n0 + 1), 30, "driving again after the forged command")
    time.sleep(GAP_SPAN_S)  # the window in which the pause is measured (a printed figure)
    print(f"[hostile] forged holder command (seq +{SEQ_AHEAD}): accepted; longest pause in accepted commands "
          f"{_longest_gap(site, t_forged, GAP_SPAN_S):.2f} s wall")
    # 2. a release in the holder's name: the bridge frees the robot; the agents take it back
    with site.obs.lock:
        n_leases = len(site.obs.leases)
    rep = hp.forge_release()
    assert rep is not None and rep.ok, rep
    t_forged = time.time()
    site.wait(lambda o: any(x.cause == "claim" for x in _bridge_states(site, n_leases)), 30,
              "a new claim after the forged release")
    with site.obs.lock:
        n1 = len(site.obs.forwarded)
    site.wait(_driving(site, n1), 30, "driving again")
    time.sleep(GAP_SPAN_S)  # the window in which the pause is measured (a printed figure)
    print(f"[hostile] forged release: accepted; longest pause in accepted commands "
          f"{_longest_gap(site, t_forged, GAP_SPAN_S):.2f} s wall")
    # 3. a lease state at a far future epoch naming the other agent as holder: the real holder stops
    # (it no longer holds), the named agent's commands are fenced by the bridge, and nobody claims
    # (the lease looks held). A denial of service, never a second driver. The agents recover by
    # themselves because a newer epoch is a floor only while it is recent (lease_s); before that
    # fix this one message stopped the robot for good.
    st = hp.public_lease(held=True)
    other = next(a for a in AGENTS if a != st.holder)
    with site.obs.lock:
        n2 = len(site.obs.forwarded)
    hp.forge_lease_state(holder=other)
    t_forged = time.time()
    site.wait(lambda o: sum(f.t_wall > t_forged + RECOVERED_AFTER_S for f in o.forwarded[n2:]) >= 5, 40,
              "driving again after the forged lease state")
    with site.obs.lock:
        violations = controller_violations(site.obs.forwarded[attacked.n_forwarded_before:])
    assert violations == 0
    print(f"[hostile] forged future-epoch lease state naming {other}: longest pause in accepted commands "
          f"{_longest_gap(site, t_forged, GAP_SPAN_S):.2f} s wall")


# ------------------------------------------------------------------------------------------ 4
_AGENT_LINE = re.compile(r"\((\w+) #(\d+)(?:; (\d+) more suppressed)?\)$")
_WORLD_LINE = re.compile(r"world: .*\((\w+) #(\d+)(?:; (\d+) more suppressed)?\)$")
_BRIDGE_LINE = _AGENT_LINE


def _count_lines(lines: list[str], pattern: re.Pattern) -> dict[str, int]:
    out: dict[str, int] = {}
    for line in lines:
        mt = pattern.search(line)
        if mt is not None:
            out[mt.group(1)] = out.get(mt.group(1), 0) + 1
    return out


def test_every_rejection_is_counted_per_kind_and_logged_without_flooding(attacked):
    site, hp = attacked.site, attacked.hostile
    # live: each agent's status counts at least what it had to refuse
    for a in AGENTS:
        want = sum(n for k, n in hp.agent_expected(a).items())
        site.wait(lambda o: o.status[a].rejected - attacked.status_before[a].rejected >= want, 30,
                  f"{a} counts its {want} refusals", detail=lambda: site.obs.status[a].rejected)
    # stop everything (SIGTERM): each process writes its counts by kind on the way out
    for name in [f"agent-{a}" for a in AGENTS] + ["bridge", "world"]:
        assert site.stop(name) == 0, f"{name} did not stop cleanly"
    window = time.time() - attacked.t0
    logs = {n: _log_tail(site, n, off) for n, off in attacked.log_offsets.items()}
    total_sent = sum(attacked.sent.values())
    limits = LogLimits()
    per_kind_max = limits.burst + math.ceil(window / limits.interval_s) + 2  # + the flush line
    for a in AGENTS:
        lines = logs[f"agent-{a}"]
        counts_line = [x for x in lines if "refused messages by kind:" in x]
        assert counts_line, f"agent {a} logged no counts at exit"
        counts = dict((k, int(v)) for k, v in re.findall(r"(\w+) (\d+)", counts_line[-1].split("by kind:", 1)[1]))
        for kind, n in hp.agent_expected(a).items():
            assert counts.get(kind, 0) >= n, f"{a}: {kind} counted {counts.get(kind, 0)} of {n} sent"
        assert counts.get("frame", 0) >= 1  # the frames it took (the one-slot mailbox drops the rest)
        per_kind = _count_lines(lines, _AGENT_LINE)
        print(f"[hostile] agent {a}: refused by kind {counts}; log lines by kind {per_kind}; "
              f"{len(lines)} log lines in all")
        assert per_kind and max(per_kind.values()) <= per_kind_max, per_kind
        assert any(re.search(r"more (\w+ lines )?suppressed", x) for x in lines)
        assert len(lines) < total_sent / 20, f"{a}: {len(lines)} log lines for {total_sent} hostile messages"
    # the bridge: its exit counters, and at most one line per topic per interval
    blines = logs["bridge"]
    counters = [x for x in blines if "counters:" in x]
    assert counters, "the bridge logged no counters at exit"
    bc = dict((k, int(v)) for k, v in re.findall(r"(\w+) (\d+)", counters[-1].split("counters:", 1)[1]))
    # malformed commands, requests and e-stops, and those for another robot: bad_request
    assert bc["bad_request"] >= hp.expected_total(("bad_request",)), (bc, hp.expected_total(("bad_request",)))
    # a well-formed command meant to be out of order or stale is fenced instead when the lease moved
    # on meanwhile (agents re-claim when their frames stall on this loaded machine): count them together
    dropped = ("fenced", "out_of_order", "stale")
    assert sum(bc[k] for k in dropped) >= hp.expected_total(dropped), (bc, hp.expected_total(dropped))
    refused = ("refused_claim", "refused_renew", "refused_release", "refused_handoff")
    for label in refused:
        assert bc.get(label, 0) >= hp.expected_total((label,)), f"bridge {label}: {bc.get(label, 0)}"
    bridge_kinds = _count_lines(blines, _BRIDGE_LINE)
    print(f"[hostile] bridge: counters {bc}; log lines by topic {bridge_kinds}; {len(blines)} lines in all")
    assert bridge_kinds and max(bridge_kinds.values()) <= math.ceil(window / BRIDGE_LOG_INTERVAL_S) + 2, bridge_kinds
    assert len(blines) < total_sent / 20
    # the world: counts by kind in its exit line, bounded lines per kind
    wlines = logs["world"]
    stopped = [x for x in wlines if x.startswith("odvs-sim: stopped")]
    assert stopped, "the world printed no exit line"
    wc = dict((k, int(v)) for k, v in re.findall(r"(\w+) (\d+)", stopped[-1].split("bad messages", 1)[1]))
    for label in ("cmd_vel_malformed", "cmd_vel_other_robot", "cmd_vel_stale", "control_malformed",
                  "control_other_robot"):
        assert wc.get(label, 0) >= hp.expected_total((label,)), f"world {label}: {wc.get(label, 0)}"
    sim = SimRunConfig()
    world_kinds = _count_lines(wlines, _WORLD_LINE)
    print(f"[hostile] world: {stopped[-1]}; log lines by kind {world_kinds}")
    assert world_kinds and max(world_kinds.values()) <= sim.log_burst + math.ceil(window / sim.log_interval_s) + 2
    assert len(wlines) < total_sent / 20


# ------------------------------------------------------------------------------------------ units
def test_the_agent_log_limiter_counts_everything_and_bounds_the_lines():
    class Sink:
        def __init__(self):
            self.lines = []

        def warning(self, fmt, *args):
            self.lines.append(fmt % args)

        def info(self, fmt, *args):
            self.lines.append(fmt % args)

    clock = {"t": 0.0}
    sink = Sink()
    rl = RateLimitedLog(sink, limits=LogLimits(burst=3, interval_s=5.0), totals_label="refused messages by kind",
                        clock=lambda: clock["t"])
    for i in range(5000):
        clock["t"] = i * 0.002  # 10 s of a flood
        rl.warn("detection", "bad detection")
        rl.warn("lease", "bad lease")
    assert rl.counts == {"detection": 5000, "lease": 5000} and rl.total == 10000
    # per kind: 3 at once, then one each 5 s (t = 0: part of the burst; t = 5, 10 s excluded: 9.998 s)
    assert len(sink.lines) == 2 * (3 + 1)
    assert any("more suppressed" in x for x in sink.lines)
    rl.flush()
    suppressed = [int(re.search(r"^(\d+) more", x).group(1)) for x in sink.lines if re.match(r"^\d+ more", x)]
    shown = [int(mt.group(3) or 0) for x in sink.lines if (mt := _AGENT_LINE.search(x))]
    assert sum(suppressed) + sum(shown) + len([x for x in sink.lines if _AGENT_LINE.search(x)]) == 10000
    assert "detection 5000, lease 5000" in sink.lines[-1]


def test_the_world_refuses_replayed_and_out_of_order_wheel_commands():
    w = World(load_world(WORLD), SimRunConfig(time_scale=SCALE))
    now = time.time()
    ok = m.WheelCommand(robot="r1", seq=5, v=0.2, w=0.0, t_wall=now)
    assert w.judge(ok, 0.0, now) == "ok"
    w.command(ok, 0.0)
    assert w.judge(m.WheelCommand(robot="r1", seq=5, v=0.2, w=0.0, t_wall=now), 0.1, now) == "out_of_order"
    assert w.judge(m.WheelCommand(robot="r1", seq=6, v=0.2, w=0.0, t_wall=now - 1.0), 0.1, now) == "stale"
    assert w.judge(m.WheelCommand(robot="r1", seq=6, v=0.2, w=0.0, t_wall=now + 1.0), 0.1, now) == "stale"
    assert w.judge(m.WheelCommand(robot="r9", seq=6, v=0.2, w=0.0, t_wall=now), 0.1, now) == "other_robot"
    # a restarted driver (seq from 0) is accepted once the platform has stopped on its TTL
    assert w.judge(m.WheelCommand(robot="r1", seq=0, v=0.0, w=0.0, t_wall=now), 0.1, now) == "out_of_order"
    assert w.judge(m.WheelCommand(robot="r1", seq=0, v=0.0, w=0.0, t_wall=now), 0.5, now) == "ok"
    rf = Refusals(__import__("logging").getLogger("test"), 3, 5.0, clock=lambda: 0.0)
    for _ in range(100):
        rf.warn("cmd_vel_stale", "x")
    assert rf.counts == {"cmd_vel_stale": 100} and rf.total == 100 and rf.summary() == "cmd_vel_stale 100"


def test_every_mutant_is_refused_by_the_strict_decoder():
    """The premise of the attack families: each malformed variant the hostile peer sends is refused
    with a typed error (a MessageError), never accepted and never an untyped crash."""
    now = time.time()
    examples = [
        m.Command(robot="r1", agent="va1", epoch=3, seq=1, v=0.1, w=0.0, t_wall=now, rx_wall=now),
        m.LeaseState(robot="r1", epoch=3, holder="va1", cause="heartbeat", estop=False, t_wall=now),
        m.LeaseRequest(robot="r1", agent="va1", op="claim", epoch=0, successor=None, reason=""),
        m.EStop(robot="r1", engage=True, by="x", reason="y"),
        m.Goal(robot="r1", goal_id="g", agent="va1", u=1.0, v=2.0, t_wall=now),
        m.WheelCommand(robot="r1", seq=1, v=0.1, w=0.0, t_wall=now),
        m.SimControl(robot="r1", op="place", x=1.0, y=1.0, yaw=0.0),
        m.Frame(camera="va1", seq=1, t=1.0, width=4, height=2, encoding="bgr8", data=bytes(24)),
    ]
    for msg in examples:
        for why, data in mutants(msg, big_field=None).items():
            decoded, err = m.try_decode(type(msg), data)
            assert decoded is None and isinstance(err, m.MessageError), (type(msg).__name__, why)
