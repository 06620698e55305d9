"""The robot bridge's pure safety core: unit and property tests (no Zenoh, no threads).

What they prove: one holder at a time and strictly increasing epochs (also across an EpochStore
reopen); commands accepted only from the current holder with the current epoch, fenced after a
hand-off; the watchdog brings the output to zero within watchdog_s + ramp time and never sends a
non-zero value after that without a fresh command; limits and ramps hold on every tick; the
e-stop latches until reset; a corrupt epoch store is refused; each agent's claims and refused
requests are budgeted and counted per agent, and the holder's own requests never are.
"""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.messages import Command, EStop, Forwarded, LeaseRequest, LeaseState
from robot_bridge.config import BridgeConfig, BridgeConfigError, bridge_config_from_dict, load_bridge_config
from robot_bridge.core import Arbiter, BridgeCore, Motion
from robot_bridge.drivers import Driver, RecordingDriver
from robot_bridge.epochs import EpochStore, EpochStoreError

CFG = BridgeConfig()
AGENTS = ("va1", "va2", "va3")
EPS = 1e-9
# longest possible ramp from a limit to rest, plus two control periods of tick granularity
RAMP_S = max(CFG.v_max / CFG.a_max, CFG.w_max / CFG.alpha_max)


def req(agent, op, epoch=0, successor=None, robot="r1"):
    return LeaseRequest(robot=robot, agent=agent, op=op, epoch=epoch, successor=successor)


def cmd(agent, epoch, seq, v=0.2, w=0.1, t_wall=1000.0, robot="r1"):
    return Command(robot=robot, agent=agent, epoch=epoch, seq=seq, v=v, w=w, t_wall=t_wall, rx_wall=t_wall)


def arbiter(cfg=CFG, highest=0):
    store = EpochStore(None)
    store._highest = highest
    return Arbiter(cfg, store)


ALL = {"va1", "va2", "va3"}
UNBUDGETED = BridgeConfig(claim_rate_per_s=1000.0, claim_burst=1000)


# --- config -------------------------------------------------------------------------------------------
def test_config_defaults_are_the_documented_safety_values():
    c = BridgeConfig()
    assert (c.robot, c.lease_s, c.watchdog_s, c.stop_burst_s, c.resend_hz) == ("r1", 1.0, 0.5, 0.5, 20.0)
    assert (c.v_max, c.w_max, c.a_max, c.alpha_max) == (0.5, 2.0, 2.5, 3.2)
    assert (c.max_age_s, c.heartbeat_s, c.require_alive) == (0.25, 0.25, True)


def test_config_toml_loads_and_errors_name_the_key(tmp_path):
    p = tmp_path / "b.toml"
    p.write_text('[bridge]\nrobot = "r7"\nwatchdog_s = 0.3\nv_max = 1\n[zenoh]\nlisten = ["tcp/127.0.0.1:7447"]\n')
    c = load_bridge_config(p)
    assert (c.robot, c.watchdog_s, c.v_max) == ("r7", 0.3, 1.0) and isinstance(c.v_max, float)
    assert load_bridge_config(p, robot="r9").robot == "r9"
    p.write_text("[bridge]\nwatchdgo_s = 0.3\n")
    with pytest.raises(BridgeConfigError, match=r"bridge\.watchdgo_s"):
        load_bridge_config(p)
    p.write_text("[bridge]\nwatchdog_s = -1\n")
    with pytest.raises(BridgeConfigError, match=r"bridge\.watchdog_s.*> 0"):
        load_bridge_config(p)
    p.write_text('[bridge]\nrequire_alive = "yes"\n')
    with pytest.raises(BridgeConfigError, match=r"bridge\.require_alive"):
        load_bridge_config(p)
    p.write_text('[bridge]\nrobot = "a/b"\n')
    with pytest.raises(BridgeConfigError, match=r"bridge\.robot"):
        load_bridge_config(p)
    p.write_text("[bridge\n")
    with pytest.raises(BridgeConfigError, match="not valid TOML"):
        load_bridge_config(p)
    with pytest.raises(BridgeConfigError, match=r"bridge\.lease_s"):
        bridge_config_from_dict({"lease_s": True})


# --- arbiter: unit --------------------------------------------------------------------------------------
def test_claim_is_exclusive_and_the_holder_reclaim_is_idempotent():
    a = arbiter(highest=41)
    r1 = a.handle(req("va1", "claim"), 0.0, ALL)
    assert r1.ok and r1.epoch == 42 and r1.holder == "va1" and r1.lease_s == 1.0
    r2 = a.handle(req("va2", "claim"), 0.1, ALL)
    assert not r2.ok and r2.holder == "va1" and "held by va1" in r2.reason
    r3 = a.handle(req("va1", "claim"), 0.2, ALL)
    assert r3.ok and r3.epoch == 42
    assert [e.cause for e in a.pop_events()] == ["start", "claim"]


def test_claim_needs_a_liveliness_token_unless_disabled():
    a = arbiter()
    r = a.handle(req("va1", "claim"), 0.0, set())
    assert not r.ok and "liveliness" in r.reason
    b = arbiter(BridgeConfig(require_alive=False))
    assert b.handle(req("va1", "claim"), 0.0, set()).ok


def test_lease_expires_and_accepted_commands_renew_it():
    a = arbiter()
    e = a.handle(req("va1", "claim"), 0.0, ALL).epoch
    for i, t in enumerate((0.5, 1.2, 1.9)):  # each accepted command renews for lease_s
        assert a.on_command(cmd("va1", e, i + 1), t, 1000.0) == "accepted"
    assert a.tick(2.8) is None and a.holder == "va1"
    ev = a.tick(2.9)
    assert ev is not None and ev.cause == "expired" and ev.previous == "va1" and a.holder is None
    assert a.handle(req("va2", "claim"), 3.0, ALL).epoch == e + 1


def test_renew_release_need_holder_and_epoch():
    a = arbiter()
    e = a.handle(req("va1", "claim"), 0.0, ALL).epoch
    assert not a.handle(req("va1", "renew", e + 1), 0.1, ALL).ok
    assert not a.handle(req("va2", "renew", e), 0.1, ALL).ok
    assert a.handle(req("va1", "renew", e), 0.9, ALL).ok
    assert a.tick(1.8) is None  # renewed at 0.9: lives until 1.9
    assert not a.handle(req("va2", "release", e), 1.0, ALL).ok
    r = a.handle(req("va1", "release", e), 1.0, ALL)
    assert r.ok and r.holder is None and r.epoch == e
    assert a.pop_events()[-1].cause == "release"


def test_handoff_fences_the_old_holder():
    a = arbiter()
    e1 = a.handle(req("va1", "claim"), 0.0, ALL).epoch
    assert a.on_command(cmd("va1", e1, 1), 0.1, 1000.0) == "accepted"
    assert not a.handle(req("va1", "handoff", e1, successor="va9"), 0.2, ALL).ok  # successor not alive
    assert not a.handle(req("va1", "handoff", e1, successor="va1"), 0.2, ALL).ok
    r = a.handle(req("va1", "handoff", e1, successor="va2"), 0.2, ALL)
    assert r.ok and r.holder == "va2" and r.epoch == e1 + 1
    assert a.on_command(cmd("va1", e1, 2), 0.3, 1000.0) == "fenced"
    assert a.on_command(cmd("va1", e1 + 1, 3), 0.3, 1000.0) == "fenced"  # right epoch, wrong agent
    assert a.on_command(cmd("va2", e1, 1), 0.3, 1000.0) == "fenced"  # right agent, old epoch
    assert a.on_command(cmd("va2", e1 + 1, 1), 0.3, 1000.0) == "accepted"  # seq restarts per epoch
    assert a.counters["fenced"] == 3 and a.counters["accepted"] == 2
    ev = a.pop_events()[-1]
    assert (ev.cause, ev.previous, ev.holder, ev.stop) == ("handoff", "va1", "va2", None)
    # the successor's lease timer started at the hand-off
    assert a.tick(1.25) is None and a.tick(1.31) is not None


def test_command_verdicts_out_of_order_stale_bad_robot():
    a = arbiter()
    e = a.handle(req("va1", "claim"), 0.0, ALL).epoch
    assert a.on_command(cmd("va1", e, 5), 0.1, 1000.0) == "accepted"
    assert a.on_command(cmd("va1", e, 5), 0.1, 1000.0) == "out_of_order"
    assert a.on_command(cmd("va1", e, 4), 0.1, 1000.0) == "out_of_order"
    assert a.on_command(cmd("va1", e, 6, t_wall=1000.0), 0.1, 1000.3) == "stale"  # 0.3 s > 0.25
    assert a.on_command(cmd("va1", e, 7, t_wall=1000.3), 0.1, 1000.0) == "stale"  # sender's clock ahead
    assert a.on_command(cmd("va1", e, 8, t_wall=1000.0), 0.1, 1000.2) == "accepted"
    assert a.on_command(cmd("va1", e, 9, robot="r2"), 0.1, 1000.0) == "bad_request"
    assert a.counters == {"accepted": 2, "fenced": 0, "stale": 2, "out_of_order": 2, "estop_dropped": 0,
                          "bad_request": 1}


def test_staleness_is_measured_in_sim_seconds_and_can_be_disabled():
    fast = Arbiter(CFG, EpochStore(None), time_scale=5.0)
    e = fast.handle(req("va1", "claim"), 0.0, ALL).epoch
    assert fast.on_command(cmd("va1", e, 1, t_wall=1000.0), 0.0, 1000.06) == "stale"  # 0.3 sim s
    assert fast.on_command(cmd("va1", e, 2, t_wall=1000.0), 0.0, 1000.04) == "accepted"
    off = arbiter(BridgeConfig(max_age_s=0))
    e = off.handle(req("va1", "claim"), 0.0, ALL).epoch
    assert off.on_command(cmd("va1", e, 1, t_wall=1.0), 0.0, 1e6) == "accepted"


def test_holder_left_revokes_at_once():
    a = arbiter()
    a.handle(req("va1", "claim"), 0.0, ALL)
    assert a.holder_left("va2", 0.1) is None and a.holder == "va1"
    ev = a.holder_left("va1", 0.1)
    assert ev.cause == "holder_left" and ev.stop == "ramp" and a.holder is None


def test_estop_latches_until_reset():
    a = arbiter()
    e = a.handle(req("va1", "claim"), 0.0, ALL).epoch
    ev = a.engage_estop("operator", "test", 0.1)
    assert ev.cause == "estop" and ev.stop == "immediate" and ev.previous == "va1" and a.holder is None
    for t in (0.2, 5.0, 100.0):
        assert not a.handle(req("va2", "claim"), t, ALL).ok
        assert a.on_command(cmd("va1", e, int(t * 10) + 1), t, 1000.0) == "estop"
        a.tick(t)
        assert a.estop
    assert a.pop_events()[-1].cause == "estop"
    assert a.reset_estop("operator", 101.0).cause == "reset" and not a.estop
    assert a.handle(req("va2", "claim"), 101.0, ALL).epoch == e + 1
    assert a.counters["estop_dropped"] == 3


def test_wrong_robot_and_epoch_store_failure_grant_nothing(tmp_path):
    a = arbiter()
    r = a.handle(req("va1", "claim", robot="r2"), 0.0, ALL)
    assert not r.ok and a.counters["bad_request"] == 1 and a.holder is None

    class Failing(EpochStore):
        def next_epoch(self):
            raise EpochStoreError("disk full")

    b = Arbiter(CFG, Failing(None))
    r = b.handle(req("va1", "claim"), 0.0, ALL)
    assert not r.ok and "disk full" in r.reason and b.holder is None and b.epoch == 0


# --- arbiter: property, against a small reference model -----------------------------------------------
class Model:
    """What the lease should be, written as plainly as possible."""

    def __init__(self) -> None:
        self.holder, self.epoch, self.expires, self.estop, self.last_seq = None, 0, -math.inf, False, -1

    def expire(self, now):
        if self.holder is not None and now >= self.expires:
            self.holder = None

    def request(self, r, now, alive):
        self.expire(now)
        if r.op == "claim":
            if self.estop or (self.holder not in (None, r.agent)) or (self.holder is None and r.agent not in alive):
                return False
            if self.holder is None:
                self.epoch += 1
                self.last_seq = -1
            self.holder, self.expires = r.agent, now + CFG.lease_s
            return True
        if self.holder != r.agent or r.epoch != self.epoch or self.holder is None:
            return False
        if r.op == "renew":
            self.expires = now + CFG.lease_s
        elif r.op == "release":
            self.holder = None
        elif r.op == "handoff":
            if r.successor == r.agent or r.successor not in alive:
                return False
            self.epoch += 1
            self.holder, self.expires, self.last_seq = r.successor, now + CFG.lease_s, -1
        return True

    def command(self, c, now, age):
        self.expire(now)
        if self.estop:
            return "estop"
        if self.holder is None or c.agent != self.holder or c.epoch != self.epoch:
            return "fenced"
        if c.seq <= self.last_seq:
            return "out_of_order"
        if abs(age) > CFG.max_age_s:
            return "stale"
        self.last_seq, self.expires = c.seq, now + CFG.lease_s
        return "accepted"


agent_st = st.sampled_from(AGENTS)
# biased towards the interesting paths: the current epoch, rising seqs, fresh commands, short waits
epoch_st = st.one_of(st.just("current"), st.just("current"), st.just("previous"), st.integers(0, 6))
# "holder": whoever holds the lease at that moment (va1 if nobody), so grants get exercised
actor_st = st.one_of(st.just("holder"), st.just("holder"), agent_st)
cmd_st = st.tuples(st.just("cmd"), actor_st, epoch_st, st.sampled_from([1, 1, 1, 2, 0, -1]),
                   st.sampled_from([0.0, 0.0, 0.1, 0.3]))
op_st = st.one_of(
    st.tuples(st.just("advance"), st.one_of(st.floats(0.0, 0.4), st.floats(0.0, 1.5))),
    st.tuples(st.sampled_from(["join", "join", "leave"]), agent_st),
    st.tuples(st.just("claim"), agent_st), st.tuples(st.just("claim"), actor_st),
    st.tuples(st.sampled_from(["renew", "release"]), actor_st, epoch_st),
    st.tuples(st.just("handoff"), actor_st, epoch_st, agent_st),
    cmd_st, cmd_st, cmd_st,
    st.tuples(st.sampled_from(["estop", "reset", "reset", "reset", "tick", "tick"])),
)


def run_arbiter_sequence(ops, store, model=None, start_epoch=0):
    """Apply ops to an Arbiter (and the model); check the invariants at every step. Returns the
    epochs granted, in order."""
    a = Arbiter(UNBUDGETED, store)  # the model knows the lease, not the claim budget (tested apart)
    m = model or Model()
    m.epoch = a.epoch
    assert a.epoch == start_epoch
    alive: set[str] = set(AGENTS)  # all present at first; "leave" and "join" change that
    now, wall = 0.0, 1000.0
    seqs = {ag: 0 for ag in AGENTS}
    granted: list[tuple[int, str]] = []  # (epoch, agent) of every grant

    def pick(choice):
        return {"current": a.epoch, "previous": max(0, a.epoch - 1)}.get(choice, choice)

    for op in ops:
        kind = op[0]
        if len(op) > 1 and op[1] == "holder":
            op = (kind, a.holder or "va1", *op[2:])
        before = (a.epoch, a.holder)
        if kind == "advance":
            now += op[1]
            wall += op[1]
        elif kind == "join":
            alive.add(op[1])
        elif kind == "leave":
            alive.discard(op[1])
            a.holder_left(op[1], now)
            if m.holder == op[1]:
                m.holder = None
        elif kind in ("claim", "renew", "release", "handoff"):
            r = req(op[1], kind, 0 if kind == "claim" else pick(op[2]), op[3] if kind == "handoff" else None)
            reply = a.handle(r, now, alive)
            assert reply.ok == m.request(r, now, alive), (op, reply)
            assert (reply.epoch, reply.holder) == (a.epoch, a.holder)
        elif kind == "cmd":
            seqs[op[1]] += op[3]
            age = op[4]
            c = cmd(op[1], max(1, pick(op[2])), max(0, seqs[op[1]]), t_wall=wall - age)
            verdict = a.on_command(c, now, wall)
            assert verdict == m.command(c, now, age), (op, verdict)
            if verdict == "accepted":  # only the current holder with the current epoch
                assert (c.agent, c.epoch) == (a.holder, a.epoch) == (granted[-1][1], granted[-1][0])
        elif kind == "estop":
            a.engage_estop("test", "", now)
            m.estop, m.holder = True, None
        elif kind == "reset":
            a.reset_estop("test", now)
            m.estop = False
        elif kind == "tick":
            a.tick(now)
            m.expire(now)
        # a new epoch appears only with a grant, to exactly one agent, strictly above all before
        if (a.epoch, a.holder) != before and a.epoch != before[0]:
            assert a.holder is not None and a.epoch > max([start_epoch] + [e for e, _ in granted])
            granted.append((a.epoch, a.holder))
        assert (a.holder, a.epoch, a.estop) == (m.holder, m.epoch, m.estop), op
        assert not (a.estop and a.holder is not None)
    epochs = [e for e, _ in granted]
    assert epochs == sorted(set(epochs))
    causes = {ev.cause for ev in a.pop_events()}
    assert causes <= {"start", "claim", "handoff", "release", "expired", "holder_left", "estop", "reset"}
    return epochs


@given(st.lists(op_st, min_size=10, max_size=60))
def test_property_arbiter_matches_model_one_holder_increasing_epochs(ops):
    run_arbiter_sequence(ops, EpochStore(None))


@settings(max_examples=40)
@given(st.lists(op_st, min_size=5, max_size=30), st.lists(op_st, min_size=5, max_size=30))
def test_property_epochs_increase_across_a_store_reopen(ops1, ops2):
    with tempfile.TemporaryDirectory() as d:
        with EpochStore.in_dir(d, "r1") as s1:
            first = run_arbiter_sequence(ops1, s1)
        with EpochStore.in_dir(d, "r1") as s2:
            assert s2.highest == (first[-1] if first else 0)
            second = run_arbiter_sequence(ops2, s2, start_epoch=s2.highest)
        assert all(e > max(first, default=0) for e in second)


# --- the claim budget ----------------------------------------------------------------------------------------
def test_claims_over_an_agents_budget_are_refused_with_a_reason_and_counted_per_agent():
    """A rogue claiming every 10 ms gets claim_burst claims looked at, then one per
    1/claim_rate_per_s; the rest are refused as rate limited, counted for it alone. Another agent's
    budget is untouched: its claim is granted once the lease is free."""
    a = arbiter()
    assert a.handle(req("va1", "claim"), 0.0, ALL).ok  # va1 holds the robot
    replies = []
    for k in range(200):  # 2 s; va1 renews as its commands would
        assert a.handle(req("va1", "renew", a.epoch), 0.01 * k, ALL).ok
        replies.append(a.handle(req("va2", "claim"), 0.01 * k, ALL))
    assert not any(r.ok for r in replies)
    limited = [r for r in replies if r.reason.startswith("rate limited")]
    looked_at = 200 - len(limited)
    assert looked_at == CFG.claim_burst + int(2.0 * CFG.claim_rate_per_s) - 1 or \
        looked_at == CFG.claim_burst + int(2.0 * CFG.claim_rate_per_s)
    assert "bridge.claim_rate_per_s" in limited[0].reason and "va2" in limited[0].reason
    assert a.by_agent["va2"] == {"claims": 200, "refused": 200, "rate_limited": len(limited)}
    assert a.rate_limited == len(limited) and a.refused["claim"] == 200
    assert a.handle(req("va1", "release", a.epoch), 2.0, ALL).ok  # the holder is never limited
    assert a.handle(req("va3", "claim"), 2.0, ALL).ok  # and va3 has a budget of its own
    assert "va1" in a.by_agent and a.by_agent["va1"]["rate_limited"] == 0


def test_an_honest_claim_rate_is_never_limited_and_refusals_spend_the_budget():
    """An honest agent claims at most once per control.claim_retry_s (0.5 s): the default budget
    (twice that rate) never refuses it, even when every claim is refused. Refused renews and
    hand-offs (a forger guessing epochs) spend the same budget; the holder's own never do."""
    from agent.control import ControlConfig

    retry = ControlConfig().claim_retry_s
    assert CFG.claim_rate_per_s >= 2.0 / retry  # the safety factor: 2
    a = arbiter()
    assert a.handle(req("va1", "claim"), 0.0, ALL).ok
    for k in range(100):  # 50 s of refused claims at the honest rate
        r = a.handle(req("va2", "claim"), retry * k, ALL)
        assert not r.ok and r.reason.startswith("held by va1")
        # the holder renews with its own epoch ten times as often: never limited
        for j in range(10):
            assert a.handle(req("va1", "renew", a.epoch), retry * k + 0.05 * j, ALL).ok
    assert a.rate_limited == 0 and a.by_agent["va2"]["refused"] == 100
    t = 100 * retry
    guesses = [a.handle(req("va2", "renew", a.epoch + k), t, ALL) for k in range(10)]
    assert [g.reason.startswith("rate limited") for g in guesses].count(False) == CFG.claim_burst
    assert a.handle(req("va2", "claim"), t, ALL).reason.startswith("rate limited")
    assert not a.handle(req("va2", "claim"), t + 1.0 / CFG.claim_rate_per_s, ALL).reason.startswith("rate")


def test_per_agent_counters_are_bounded():
    a = arbiter(BridgeConfig(agent_counters_max=3))
    for k in range(10):
        a.handle(req(f"ghost{k}", "claim"), 0.0, ALL)  # no liveliness token: refused
    assert sorted(a.by_agent) == ["ghost0", "ghost1", "ghost2", "others"]
    assert a.by_agent["others"]["claims"] == 7 and sum(c["refused"] for c in a.by_agent.values()) == 10


# --- epoch store --------------------------------------------------------------------------------------------
def test_epoch_store_persists_before_returning(tmp_path):
    with EpochStore.in_dir(tmp_path, "r1") as s:
        assert s.highest == 0
        assert s.next_epoch() == 1
        assert '"highest_epoch": 1' in (tmp_path / "r1.epoch.json").read_text()  # on disk already
        assert s.next_epoch() == 2
    with EpochStore.in_dir(tmp_path, "r1") as s:
        assert s.highest == 2 and s.next_epoch() == 3
    assert not (tmp_path / "r1.epoch.json.tmp").exists()


@pytest.mark.parametrize("content", ["", "{", "[]", '{"schema": "odvs-bridge-epoch/1", "robot": "r1"}',
                                     '{"schema": "odvs-bridge-epoch/1", "robot": "r1", "highest_epoch": -3}',
                                     '{"schema": "other", "robot": "r1", "highest_epoch": 3}',
                                     '{"schema": "odvs-bridge-epoch/1", "robot": "r2", "highest_epoch": 3}'])
def test_corrupt_epoch_store_is_refused_naming_the_file(tmp_path, content):
    p = tmp_path / "r1.epoch.json"
    p.write_text(content)
    with pytest.raises(EpochStoreError, match=str(p).replace(".", r"\.")):
        EpochStore.in_dir(tmp_path, "r1")
    assert p.read_text() == content  # never silently reset


def test_unreadable_store_and_second_bridge_are_refused(tmp_path):
    (tmp_path / "r1.epoch.json").mkdir()  # a directory where the file should be: unreadable
    with pytest.raises(EpochStoreError, match="r1.epoch.json"):
        EpochStore.in_dir(tmp_path, "r1")
    d = tmp_path / "ok"
    with EpochStore.in_dir(d, "r1"):
        with pytest.raises(EpochStoreError, match="another running bridge"):
            EpochStore.in_dir(d, "r1")
    EpochStore.in_dir(d, "r1").close()  # released on close


def test_store_write_failure_raises(tmp_path, monkeypatch):
    s = EpochStore.in_dir(tmp_path, "r1")
    try:
        monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError(28, "No space left")))
        with pytest.raises(EpochStoreError, match="cannot persist epoch 1"):
            s.next_epoch()
        assert s.highest == 0
    finally:
        s.close()


# --- motion ---------------------------------------------------------------------------------------------------
def test_motion_clamps_ramps_and_stops_on_the_watchdog():
    m = Motion(CFG)
    dt = CFG.period_s
    assert m.command(3.0, -9.0, 0.0) == (0.5, -2.0)
    outs = []
    t = 0.0
    while t < 3.0:
        t = round(t + dt, 9)
        outs.append((t, *m.tick(t, dt)))
    vs = [v for _, v, _, _ in outs]
    assert max(vs) == 0.5 and vs[0] == pytest.approx(CFG.a_max * dt)
    last_nonzero = max(t for t, v, w, s in outs if v or w)
    assert CFG.watchdog_s < last_nonzero <= CFG.watchdog_s + RAMP_S + dt
    first_quiet = min(t for t, v, w, s in outs if not s)
    assert first_quiet - last_nonzero == pytest.approx(CFG.stop_burst_s + dt, abs=dt + EPS)
    assert all(s is False for t, v, w, s in outs if t >= first_quiet)
    assert m.watchdog_trips == 1


def test_motion_starts_with_a_stop_burst_and_estop_is_immediate():
    m = Motion(CFG, now=0.0)
    assert m.tick(0.05, 0.05) == (0.0, 0.0, True)
    assert m.tick(0.6, 0.05) == (0.0, 0.0, False)
    m.command(0.5, 2.0, 1.0)
    for i in range(10):
        m.tick(1.0 + 0.05 * (i + 1), 0.05)
    assert m.v == 0.5
    m.stop(1.5, immediate=True)
    assert m.tick(1.55, 0.05) == (0.0, 0.0, True)


tick_ops = st.lists(st.one_of(
    st.tuples(st.just("cmd"), st.floats(-3, 3), st.floats(-6, 6)),
    st.tuples(st.just("tick"), st.floats(0.0, 0.2)),
    st.tuples(st.just("stop"), st.booleans()),
), min_size=10, max_size=120)


@given(tick_ops)
def test_property_motion_limits_ramps_watchdog_and_quiet(ops):
    m = Motion(CFG)
    now, t_cmd, max_dt = 0.0, None, 2 * CFG.period_s
    v_prev, w_prev = 0.0, 0.0
    rest_after_watchdog = False
    immediate = False
    for op in ops:
        if op[0] == "cmd":
            m.command(op[1], op[2], now)
            t_cmd, rest_after_watchdog, immediate = now, False, False
            continue
        if op[0] == "stop":
            m.stop(now, immediate=op[1])
            if op[1]:  # the e-stop zeroes the output at once: no ramp from the previous value
                immediate, v_prev, w_prev = True, 0.0, 0.0
            t_cmd = None
            continue
        dt = op[1]
        now += dt
        v, w, send = m.tick(now, dt)
        assert abs(v) <= CFG.v_max + EPS and abs(w) <= CFG.w_max + EPS
        if immediate:
            assert (v, w) == (0.0, 0.0)
        else:
            step = min(dt, max_dt)
            assert abs(v - v_prev) <= CFG.a_max * step + EPS and abs(w - w_prev) <= CFG.alpha_max * step + EPS
        immediate = False
        if not send:
            assert (v, w) == (0.0, 0.0)
        stale = t_cmd is None or now - t_cmd > CFG.watchdog_s
        if stale and (v, w) != (0.0, 0.0):  # past the watchdog: only a monotone ramp down
            assert abs(v) <= abs(v_prev) + EPS and abs(w) <= abs(w_prev) + EPS and v * v_prev >= 0 and w * w_prev >= 0
            assert not rest_after_watchdog  # never non-zero again once at rest
        if t_cmd is not None and now - t_cmd > CFG.watchdog_s + RAMP_S + max_dt:
            assert (v, w) == (0.0, 0.0)
        if stale and (v, w) == (0.0, 0.0):
            rest_after_watchdog = True
        v_prev, w_prev = v, w


# --- the glue: BridgeCore ------------------------------------------------------------------------------------
def test_bridge_core_publishes_state_on_every_change_and_heartbeats():
    core = BridgeCore(CFG, EpochStore(None))
    out = core.take_outbox(0.0, 1000.0)
    assert [(m.cause, m.holder) for m in out] == [("start", None)]
    core.agent_joined("va1")
    e = core.request(req("va1", "claim"), 0.01).epoch
    assert core.command(cmd("va1", e, 1, v=2.0, w=0.5, t_wall=999.9), 0.02, 1000.0) == "accepted"
    out = core.take_outbox(0.02, 1000.0)
    assert isinstance(out[0], LeaseState) and out[0].cause == "claim" and out[0].holder == "va1"
    fwd = out[1]
    assert isinstance(fwd, Forwarded) and fwd.v_req == 0.5 and fwd.latency_s == pytest.approx(0.1)
    core.tick(0.1)
    assert core.take_outbox(0.1, 1000.0) == []
    core.tick(0.3)
    hb = core.take_outbox(0.3, 1000.0)
    assert [m.cause for m in hb] == ["heartbeat"] and hb[0].accepted == 1 and hb[0].moving
    core.agent_left("va1", 0.31)
    st_ = core.take_outbox(0.31, 1000.0)
    assert [(m.cause, m.holder) for m in st_] == [("holder_left", None)]


def test_bridge_core_estop_zeroes_at_once_and_wrong_robot_is_counted():
    core = BridgeCore(CFG, EpochStore(None))
    core.agent_joined("va1")
    e = core.request(req("va1", "claim"), 0.0).epoch
    core.command(cmd("va1", e, 1, v=0.5, t_wall=1000.0), 0.0, 1000.0)
    for i in range(10):
        core.tick(0.05 * (i + 1))
    assert core.motion.v == 0.5
    assert not core.estop(EStop(robot="r2", engage=True, by="x"), 0.5)
    assert core.estop(EStop(robot="r1", engage=True, by="op", reason="test"), 0.5)
    assert core.urgent
    assert core.tick(0.51) == (0.0, 0.0, True)
    states = [m for m in core.take_outbox(0.51, 1000.0) if isinstance(m, LeaseState)]
    assert states[-1].cause == "estop" and states[-1].estop and states[-1].holder is None
    assert core.counters()["bad_request"] == 1


@given(st.lists(op_st, min_size=10, max_size=60))
def test_property_core_stops_on_estop_and_after_the_last_accepted_command(ops):
    """Over random sequences: under a latched e-stop the output is zero at the next tick, and
    zero from watchdog_s + ramp after the last accepted command."""
    core = BridgeCore(CFG, EpochStore(None))
    for ag in AGENTS:
        core.agent_joined(ag)
    now, wall, last_accept = 0.0, 1000.0, None
    seqs = {ag: 0 for ag in AGENTS}
    for op in ops:
        kind = op[0]
        if len(op) > 1 and op[1] == "holder":
            op = (kind, core.arbiter.holder or "va1", *op[2:])
        if kind == "advance":  # advance in control periods, ticking like the node does
            end = now + op[1]
            while now + CFG.period_s <= end:
                now += CFG.period_s
                wall += CFG.period_s
                v, w, _ = core.tick(now)
                assert abs(v) <= CFG.v_max and abs(w) <= CFG.w_max
                if core.arbiter.estop:
                    assert (v, w) == (0.0, 0.0)
                if last_accept is None or now - last_accept > CFG.watchdog_s + RAMP_S + CFG.period_s:
                    assert (v, w) == (0.0, 0.0)
        elif kind == "join":
            core.agent_joined(op[1])
        elif kind == "leave":
            core.agent_left(op[1], now)
        elif kind == "claim":
            core.request(req(op[1], "claim"), now)
        elif kind in ("renew", "release", "handoff"):
            e = core.arbiter.epoch if op[2] in ("current", "previous") else op[2]
            core.request(req(op[1], kind, e, op[3] if kind == "handoff" else None), now)
        elif kind == "cmd":
            seqs[op[1]] += 1
            if core.command(cmd(op[1], max(1, core.arbiter.epoch), seqs[op[1]], v=0.4, w=1.0, t_wall=wall),
                            now, wall) == "accepted":
                last_accept = now
        elif kind == "estop":
            core.estop(EStop(robot="r1", engage=True, by="t"), now)
            assert core.tick(now)[:2] == (0.0, 0.0)
        elif kind == "reset":
            core.estop(EStop(robot="r1", engage=False, by="t"), now)
        for m in core.take_outbox(now, wall):
            if isinstance(m, LeaseState):
                assert m.estop == core.arbiter.estop or m.cause != "heartbeat"


def test_recording_driver_satisfies_the_driver_protocol():
    d = RecordingDriver()
    assert isinstance(d, Driver)
    d.send(0.1, 0.2)
    d.close()
    assert [(v, w) for _, v, w in d.sent] == [(0.1, 0.2)] and d.closed


def test_bridge_package_does_not_import_agent_or_simworld():
    root = Path(__file__).resolve().parents[1] / "robot_bridge"
    for f in root.glob("*.py"):
        text = f.read_text()
        for name in ("agent", "simworld"):
            assert f"import {name}" not in text and f"from {name}" not in text, f
