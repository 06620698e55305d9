"""Vision Agent processes on loopback: discovery, detections, policy adoption, restore, hostile
records, and the live tools (``odvs-agent status | policy push/list/pull``).

Every test owns one ``harness.site.ProcessSite`` (the ``make_site`` fixture: its Zenoh session is
the seed every process connects to; at teardown it ends every process it started, by PID). Every
wait is bounded (``runtime.wait.wait_until``) by what it waits for. The tools run as
``sys.executable -m agent.cli ...`` with a subprocess timeout.

What the agents hold is read through the protocol itself: a ``get`` on ``odvs/policy/*`` with
target ALL and consolidation NONE from the operator's session (already linked to every process),
which is what a joining agent and ``policy list`` do.

Some tests were written against bugs found while writing them (now fixed; the tests stay as
regression tests). Only the assertion about such a bug raises ``KnownBug``; a broken setup (a process that never starts, a timeout) raises
something else and fails the test normally. Measured figures are printed (run with ``-s``).
"""
from __future__ import annotations

import json
import re
import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from agent.config import preset
from agent.policy_file import load_policy, save_policy
from protocol import keys
from protocol.policy_record import (DigestMismatchError, LayoutMismatchError, MalformedRecordError, check_layout,
                                    decode_record, encode_record, make_record)
from harness.site import DEMO_AGENT_CONFIG, ProcessSite
from runtime.wait import WaitTimeout, wait_until

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
WORLD = ROOT / "tests" / "data" / "world_two.toml"
POLICY = ROOT / "docs" / "first_agent_best.npz"
LAYOUT = preset("paper").layout_id
SCALE = 4.0
START_S = 40.0  # wall seconds for processes to start (numba cache load on a shared 2-core machine)
MODES = {"starting", "idle", "practice", "route", "goal", "lost"}


class KnownBug(AssertionError):
    """Raised only by the assertion that demonstrates a product bug (see the xfail reasons)."""


def bug_unless(cond: bool, text: str) -> None:
    if not cond:
        raise KnownBug(text)


# ------------------------------------------------------------------------------------------ helpers
def cli(site: ProcessSite, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``odvs-agent ARGS --connect <the operator's endpoint>`` as a subprocess (bounded)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "agent.cli", *args, *site.tool_args()],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def served_records(site: ProcessSite, timeout: float = 1.0) -> dict[str, list]:
    """origin -> every verified copy the agents serve (one per replica), via the operator session."""
    out: dict[str, list] = {}
    replies = site.session.get(keys.ALL_POLICIES, target=zenoh.QueryTarget.ALL,
                               consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
    for reply in replies:
        if reply.ok is None:
            continue
        origin = keys.origin_of_policy_key(str(reply.ok.key_expr))
        assert origin is not None, f"a reply on a key that is not a policy key: {reply.ok.key_expr}"
        out.setdefault(origin, []).append(decode_record(reply.ok.payload.to_bytes()))
    return out


def wait_served(site: ProcessSite, pred, timeout: float, what: str) -> dict[str, list]:
    """The served records once ``pred(records)`` holds (each poll is one query of every replica)."""
    last: dict[str, list] = {}

    def served():
        last.clear()
        last.update(served_records(site))
        return dict(last) if pred(last) else None
    return wait_until(served, timeout, what, 0.1,
                      detail=lambda: {o: [(r.version, r.policy_id[:19]) for r in rs] for o, rs in last.items()})


def put_policy(site: ProcessSite, origin: str, payload: bytes) -> None:
    site.session.put(keys.policy(origin), payload, congestion_control=zenoh.CongestionControl.BLOCK,
                     priority=zenoh.Priority.DATA_LOW)


# ------------------------------------------------------------------------------------------ 1
def test_discovery_and_leave(tmp_path, make_site):
    """Two agents see each other (status peers == 1, both tokens at the operator); a clean stop
    removes the token and the survivor's peer count drops to 0."""
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"])
    site.start_agent("va2", policy=POLICY, extra=["--no-practice"], seed=2)
    t0 = time.monotonic()
    site.wait(lambda o: all(a in o.status and o.status[a].peers == 1 for a in ("va1", "va2")),
              START_S, "both agents report one peer", detail=lambda: dict(site.obs.status))
    site.wait(lambda o: {"odvs/alive/va/va1", "odvs/alive/va/va2"} <= o.alive, 10.0, "tokens")
    assert site.alive_agents() == {"va1", "va2"}
    print(f"\n[discovery] both agents report peers == 1 {time.monotonic() - t0:.2f} s after start")

    t_stop = time.time()
    assert site.stop("agent-va2") == 0
    site.wait(lambda o: "odvs/alive/va/va2" not in o.alive, 10.0, "va2's token gone", detail=lambda: site.obs.alive)
    assert site.alive_agents() == {"va1"}
    st = site.wait_status("va1", lambda s: s.t_wall > t_stop and s.peers == 0, 20.0, "va1 peers == 0")
    assert st.peers == 0
    # the survivor keeps running and reporting
    assert site.procs["agent-va1"].poll() is None


# ------------------------------------------------------------------------------------------ 2
def test_detections_match_ground_truth(tmp_path, make_site):
    """va1's detections agree with the world's ground truth for camera va1 (nearest truth sample in
    time, within 0.02 s) to 3 px; nothing is published for va2 (no such agent); out of every view
    the agent reports seen False, and the truth agrees that va1 does not see the robot then."""
    site = make_site(time_scale=SCALE)
    site.start_world(WORLD)
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"])
    def matched(o) -> list[tuple]:
        """(detection, va1's truth) pairs: seen detections with a truth sample within 0.02 s."""
        truth = sorted(o.truth, key=lambda x: x.t)
        pairs = []
        for d in o.detections:
            if d.agent == "va1" and d.seen and truth:
                tr = min(truth, key=lambda x: abs(x.t - d.t))
                if abs(tr.t - d.t) <= 0.02:
                    pairs.append((d, {c.camera: c for c in tr.cameras}["va1"]))
        return pairs

    site.wait(lambda o: len(matched(o)) >= 10, START_S, "10 detections of va1 matched to the truth",
              detail=lambda: (len(site.obs.detections), len(site.obs.truth)))
    with site.obs.lock:
        pairs = matched(site.obs)
        others = {d.agent for d in site.obs.detections} - {"va1"}
    assert others == set(), f"detections from agents that were never started: {others}"
    errs = []
    for d, cam in pairs:
        assert cam.visible, f"va1 reports the robot at t={d.t} but the truth says va1 cannot see it"
        assert d.robot == "r1" and 0.5 <= d.confidence <= 1.0 and d.zone >= 0, d
        errs.append(max(abs(d.u - cam.u), abs(d.v - cam.v)))
    print(f"\n[detections] {len(errs)} matched; pixel error max {max(errs):.2f} px, "
          f"median {float(np.median(errs)):.2f} px")
    assert max(errs) <= 3.0

    # out of every view: seen False (the world's operator puts it back after 2 s sim)
    with site.obs.lock:
        n0 = len(site.obs.detections)
        t_last = max(d.t for d in site.obs.detections if d.agent == "va1")
    site.place(-8.0, 0.0, 0.0)
    site.wait(lambda o: any(d.agent == "va1" and not d.seen and d.t > t_last for d in o.detections[n0:]),
              20.0, "va1 reporting the robot out of view (a seen False detection)")
    with site.obs.lock:
        unseen = [d for d in site.obs.detections[n0:] if d.agent == "va1" and not d.seen]
    t_need = max(d.t for d in unseen) + 0.1  # truth (DROP, its own rate) may trail the detections
    site.wait(lambda o: o.truth and o.truth[-1].t >= t_need, 20.0, "truth covering the detections")
    with site.obs.lock:
        truth = list(site.obs.truth)
    for d in unseen:
        assert d.zone == -1 and d.u == 0.0 and d.v == 0.0 and d.confidence == 0.0, d
    # The truth's samples are 0.06-0.08 s apart when the world runs behind; the robot jumped
    # between two of them. A frame without the robot lies after the jump and more than 1.9 s
    # before the world's rescue, so one of the two truth samples around it (<= 0.1 s away)
    # must show va1 not seeing the robot.
    def va1_visible(tr) -> bool:
        return {c.camera: c for c in tr.cameras}["va1"].visible

    unmatched = []
    for d in unseen:
        before = [tr for tr in truth if d.t - 0.1 <= tr.t <= d.t]
        after = [tr for tr in truth if d.t <= tr.t <= d.t + 0.1]
        around = ([max(before, key=lambda x: x.t)] if before else []) + \
                 ([min(after, key=lambda x: x.t)] if after else [])
        if not any(not va1_visible(tr) for tr in around):
            unmatched.append((d.t, [(round(tr.t, 3), va1_visible(tr)) for tr in around]))
    assert not unmatched, f"va1 reported seen False while the truth says it sees the robot: {unmatched[:3]}"
    print(f"[detections] {len(unseen)} seen False detections after placing the robot at x=-8")


# ------------------------------------------------------------------------------------------ 3
def test_late_joiner_adopts_the_peer_policy(tmp_path, make_site):
    """va2 starts without a policy and adopts va1's record: origin "va1", its own new record whose
    parent is va1's record and whose lineage contains the file's id; stored in state/va2."""
    src = load_policy(POLICY, expected_layout=LAYOUT)
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"])
    s1 = site.wait_status("va1", lambda s: s.policy_id is not None, START_S, "va1 has its policy")
    assert s1.policy_origin == f"file:{POLICY.name}" and s1.adopted_after_s is None
    site.start_agent("va2", extra=["--no-practice"], seed=2)
    s2 = site.wait_status("va2", lambda s: s.policy_id is not None, START_S, "va2 has a policy")
    print(f"\n[adopt] va2 adopted after {1000 * s2.adopted_after_s:.0f} ms (session open -> adoption)")
    assert s2.policy_origin == "va1"
    assert s2.policy_id != s1.policy_id and s2.policy_version == 1
    assert 0.0 <= s2.adopted_after_s < 10.0
    s1 = site.status("va1")  # va1 does not change its own record because a peer joined
    assert s1.policy_origin == f"file:{POLICY.name}"

    recs = wait_served(site, lambda r: "va2" in r and "va1" in r, 20.0, "va1's and va2's records served")
    va1_rec = next(r for r in recs["va1"] if r.policy_id == s1.policy_id)
    va2_rec = next(r for r in recs["va2"] if r.policy_id == s2.policy_id)
    assert va1_rec.parent == src.policy_id and va1_rec.agent == "va1"
    assert va2_rec.agent == "va2" and va2_rec.parent == va1_rec.policy_id
    assert va2_rec.lineage == (src.policy_id, va1_rec.policy_id)
    assert va2_rec.episodes_total == src.episodes_total and va2_rec.episodes == 0
    assert va2_rec.notes.get("adopted_from") == "va1"
    np.testing.assert_array_equal(va2_rec.q, src.q)

    stored = site.workdir / "state" / "va2" / "policy.npz"
    site.wait(lambda o: stored.exists(), 20.0, "va2 storing its table in state/va2/policy.npz")
    assert load_policy(stored, expected_layout=LAYOUT).policy_id == s2.policy_id


# ------------------------------------------------------------------------------------------ 4
def test_restart_restores_the_stored_table(tmp_path, make_site):
    """A stopped agent's stored table is valid, and a restart from the same state dir without
    --policy restores it (origin "restored", same policy_id) instead of adopting again."""
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"])
    site.wait_status("va1", lambda s: s.policy_id is not None, START_S, "va1 has its policy")
    site.start_agent("va2", extra=["--no-practice"], seed=2)
    s2 = site.wait_status("va2", lambda s: s.policy_origin == "va1", START_S, "va2 adopted")
    stored = site.workdir / "state" / "va2" / "policy.npz"
    site.wait(lambda o: stored.exists(), 20.0, "state/va2/policy.npz")

    assert site.stop("agent-va2") == 0
    rec = load_policy(stored, expected_layout=LAYOUT)
    assert rec.policy_id == s2.policy_id and rec.agent == "va2"

    t_restart = time.time()
    site.start_agent("va2", extra=["--no-practice"], seed=2)
    s2b = site.wait_status("va2", lambda s: s.t_wall > t_restart and s.policy_id is not None, START_S,
                           "the restarted va2 reports a policy")
    assert s2b.policy_origin == "restored"
    assert s2b.policy_id == rec.policy_id and s2b.policy_version == rec.version
    assert s2b.adopted_after_s is None
    # a late record from va1 must not replace a restored table: one more second of va2 linked to va1
    s2c = site.wait_status("va2", lambda s: s.t_wall > s2b.t_wall + 1.0 and s.peers == 1, 20.0,
                           "va2 reporting, linked to va1, a second later")
    assert s2c.policy_origin == "restored" and s2c.policy_id == rec.policy_id
    assert load_policy(stored).policy_id == rec.policy_id


# ------------------------------------------------------------------------------------------ 5
def _tampered_records(src) -> dict[str, bytes]:
    """Bad wire records, each refused by a strict decoder for a different reason."""
    good = make_record(src.q, LAYOUT, episodes=5, success=0.5, success_tests=10, preset="paper", agent="evil")
    wire = encode_record(good)
    header_flip = msgpack.unpackb(wire, raw=False)
    header_flip["episodes"] += 1
    header_flip["episodes_total"] += 1  # still a well-formed header: only the digest can tell
    body_flip = msgpack.unpackb(wire, raw=False)
    raw = bytearray(zlib.decompress(body_flip["body"]))
    raw[0] ^= 0x01  # lowest mantissa byte of q[0, 0]: still a finite float
    body_flip["body"] = zlib.compress(bytes(raw))
    other = make_record(np.zeros((10, 3)), "some-other-layout/1", preset="other", agent="evil")
    return {
        "random bytes": np.random.default_rng(5).bytes(3000),
        "truncated": wire[: len(wire) // 2],
        "header byte flipped": msgpack.packb(header_flip, use_bin_type=True),
        "body byte flipped": msgpack.packb(body_flip, use_bin_type=True),
        "another layout": encode_record(other),
    }


def test_corrupt_and_hostile_records_are_refused(tmp_path, make_site):
    """Garbage, truncated, tampered (digest mismatch) and foreign-layout records on odvs/policy/evil,
    and a tampered higher version claiming origin va1, change nothing: va1 keeps running with its
    record, counts the refusals, and serves neither the evil origin nor a changed va1 record."""
    src = load_policy(POLICY, expected_layout=LAYOUT)
    bad = _tampered_records(src)
    expected = {"random bytes": MalformedRecordError, "truncated": MalformedRecordError,
                "header byte flipped": DigestMismatchError, "body byte flipped": DigestMismatchError,
                "another layout": LayoutMismatchError}
    for why, data in bad.items():  # the premise: each one is refused, for the reason it was made for
        with pytest.raises(expected[why]):
            check_layout(decode_record(data), LAYOUT)
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"])
    s1 = site.wait_status("va1", lambda s: s.policy_id is not None, START_S, "va1 has its policy")
    before = wait_served(site, lambda r: "va1" in r, 20.0, "va1's record served")["va1"]
    assert [r.policy_id for r in before] == [s1.policy_id]
    base = s1.rejected
    for data in bad.values():
        put_policy(site, "evil", data)
    forged = make_record(src.q, LAYOUT, parent=src.policy_id, lineage=(src.policy_id,), episodes=0,
                         episodes_total=src.episodes_total, success=1.0, success_tests=100000, preset="paper",
                         agent="va1", version=99)
    forged_wire = msgpack.unpackb(encode_record(forged), raw=False)
    forged_wire["success_tests"] = 100001  # no longer hashes to its policy_id
    put_policy(site, "va1", msgpack.packb(forged_wire, use_bin_type=True))

    st = site.wait_status("va1", lambda s: s.rejected >= base + len(bad), 20.0, "va1 counts the refusals")
    print(f"\n[hostile] rejected counter {base} -> {st.rejected} after {len(bad)} bad records on evil "
          f"and 1 forged va1 record")
    assert site.procs["agent-va1"].poll() is None
    assert st.policy_id == s1.policy_id and st.policy_version == s1.policy_version
    assert st.policy_origin == f"file:{POLICY.name}"
    after = served_records(site)
    assert set(after) == {"va1"}, f"served origins after the attack: {sorted(after)}"
    assert [(r.policy_id, r.version) for r in after["va1"]] == [(s1.policy_id, s1.policy_version)]

    # The tool: nothing evil listed, nothing it refused, va1's record as before.
    out = cli(site, "policy", "list", "--json")
    data = json.loads(out.stdout)
    assert data["refused"] == [], data["refused"]
    assert all(r["origin"] != "evil" for r in data["records"]), data
    assert [(r["origin"], r["policy_id"], r["version"]) for r in data["records"]] == \
        [("va1", s1.policy_id, s1.policy_version)], data
    assert site.procs["agent-va1"].poll() is None and site.status("va1").policy_id == s1.policy_id


def test_the_tools_refuse_a_served_record_that_its_origin_does_not_report_running(tmp_path, make_site):
    """A rogue replier answers record queries for va1 with a well-formed record of its own making
    (valid digest, version 99, success 1.0). `policy list` and `policy pull` hear every replier and
    check each agent origin's records against what that agent reports running: the forgery is
    refused and named, and va1's genuine record is listed and pulled."""
    src = load_policy(POLICY, expected_layout=LAYOUT)
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"])
    s1 = site.wait_status("va1", lambda s: s.policy_id is not None, START_S, "va1 has its policy")
    forged = make_record(src.q * 0.0, LAYOUT, parent=src.policy_id, lineage=(src.policy_id,), episodes=0,
                         episodes_total=10**6, success=1.0, success_tests=10**6, preset="paper", agent="va1",
                         version=99)
    payload = encode_record(forged)
    rogue = site.session.declare_queryable(keys.policy("va1"), lambda q: q.reply(keys.policy("va1"), payload))
    # and two different records of one version for an origin that does not report: replicas disagree
    twins = [encode_record(make_record(src.q * k, LAYOUT, preset="paper", agent="va9", version=3)) for k in (0.5, 2.0)]

    def serve_twins(q):
        for w in twins:
            q.reply(keys.policy("va9"), w)
    rogue2 = site.session.declare_queryable(keys.policy("va9"), serve_twins)
    try:
        data = json.loads(cli(site, "policy", "list", "--json").stdout)
        assert [(r["origin"], r["policy_id"], r["version"]) for r in data["records"]] == \
            [("va1", s1.policy_id, s1.policy_version)], data
        assert any(f"v99 {forged.policy_id[:19]} served by 1 replier(s) is not what va1 reports running" in line
                   for line in data["refused"]), data["refused"]
        assert any(line.startswith("va9: 2 different records of version v3 are served") and "replicas disagree" in line
                   for line in data["refused"]), data["refused"]
        pulled = tmp_path / "pulled.npz"
        out = cli(site, "policy", "pull", "va1", "--out", str(pulled), "--json")
        assert out.returncode == 0 and json.loads(out.stdout)["policy_id"] == s1.policy_id, out.stdout + out.stderr
    finally:
        rogue.undeclare()
        rogue2.undeclare()


def test_rejected_counts_each_refused_record_once(tmp_path, make_site):
    src = load_policy(POLICY, expected_layout=LAYOUT)
    bad = list(_tampered_records(src).values())[:3]
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"])
    s1 = site.wait_status("va1", lambda s: s.policy_id is not None, START_S, "va1 has its policy")
    base = s1.rejected
    for data in bad:
        put_policy(site, "evil", data)
    site.wait_status("va1", lambda s: s.rejected >= base + len(bad), 20.0, "va1 counts the refusals")
    t_seen = time.time()
    site.wait_status("va1", lambda s: s.t_wall > t_seen + 1.0, 20.0, "two more status reports")
    got = site.status("va1").rejected - base
    print(f"\n[rejected] {len(bad)} refused records -> rejected counter +{got}")
    bug_unless(got == len(bad), f"{len(bad)} refused records raised 'rejected' by {got}")


# ------------------------------------------------------------------------------------------ 6
def test_policy_push_reaches_present_and_future_agents(tmp_path, make_site):
    """A pushed policy is adopted by every running agent (origin pushed-<id>), served by every
    replica, and adopted by an agent that starts after the push (the pushing tool has exited)."""
    src = load_policy(POLICY, expected_layout=LAYOUT)
    pushed = make_record(src.q * 1.01, LAYOUT, parent=src.policy_id, lineage=(src.policy_id,), episodes=0,
                         episodes_total=src.episodes_total, success=0.99, success_tests=2000, preset="paper")
    push_file = tmp_path / "pushed.npz"
    save_policy(push_file, pushed)
    origin = keys.pushed_origin(pushed.policy_id)
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"])
    site.start_agent("va2", policy=POLICY, extra=["--no-practice"], seed=2)
    site.wait(lambda o: all(a in o.status and o.status[a].peers == 1 and o.status[a].policy_id
                            for a in ("va1", "va2")), START_S, "two agents with policies")
    t_push = time.time()
    out = cli(site, "policy", "push", str(push_file), "--json", "--wait-s", "3")
    # Its exit code and adopted_by are unreliable (see test_policy_push_counts_every_adopter);
    # what it pushed is checked here, whether the agents took it through their own reports.
    assert out.returncode in (0, 1), out.stderr
    data = json.loads(out.stdout)
    assert data["origin"] == origin and data["policy_id"] == pushed.policy_id
    print(f"\n[push] tool: exit {out.returncode}, agents {data['agents']}, adopted_by {data['adopted_by']}")
    site.wait(lambda o: all(o.status[a].policy_origin == origin for a in ("va1", "va2")), 20.0,
              "both agents adopt the pushed policy", detail=lambda: dict(site.obs.status))
    print(f"[push] both agents drive with {origin} {time.time() - t_push:.2f} s after the push started")
    for a in ("va1", "va2"):
        st = site.status(a)
        assert st.policy_origin.startswith("pushed-") and st.policy_version == 2
        assert st.adopted_after_s is None  # a push while running is not a join (they began from a file)
    recs = wait_served(site, lambda r: len(r.get(origin, [])) == 2, 20.0, "both replicas serve the pushed record")
    assert all(r.policy_id == pushed.policy_id for r in recs[origin])
    for a in ("va1", "va2"):  # each agent's own new record descends from the pushed one
        own = [r for r in recs[a] if r.policy_id == site.status(a).policy_id]
        assert own and own[0].parent == pushed.policy_id and own[0].version == 2

    site.start_agent("va3", extra=["--no-practice"], seed=3)
    s3 = site.wait_status("va3", lambda s: s.policy_id is not None, START_S, "va3 has a policy")
    print(f"[push] va3 (started after the push) adopted {s3.policy_origin} after "
          f"{1000 * s3.adopted_after_s:.0f} ms")
    assert s3.policy_origin == origin and s3.adopted_after_s is not None and s3.adopted_after_s >= 0.0
    recs = wait_served(site, lambda r: any(x.policy_id == s3.policy_id for x in r.get("va3", [])), 20.0,
                       "va3's record served")
    assert next(x for x in recs["va3"] if x.policy_id == s3.policy_id).parent == pushed.policy_id


# ------------------------------------------------------------------------------------------ 7
def test_status_tool_lists_the_running_agents(tmp_path, make_site):
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"])
    site.start_agent("va2", extra=["--no-practice"], seed=2)
    site.wait(lambda o: all(a in o.status and o.status[a].peers == 1 and o.status[a].policy_id
                            for a in ("va1", "va2")), START_S, "two agents with policies")
    out = cli(site, "status", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert set(data["agents"]) == {"va1", "va2"}
    for a, s in data["agents"].items():
        assert s["agent"] == a and s["mode"] in MODES
        assert s["mode"] == site.status(a).mode  # no world: both "lost" throughout
        assert s["policy_id"] == site.status(a).policy_id and s["peers"] == 1
    assert data["agents"]["va2"]["policy_origin"] == "va1"

    text = cli(site, "status")
    assert text.returncode == 0, text.stderr
    lines = text.stdout.splitlines()
    head = next((ln for ln in lines if "agent" in ln.split() and "mode" in ln.split()), None)
    assert head is not None, text.stdout
    rows = {ln.split()[0]: ln.split() for ln in lines[lines.index(head) + 1:] if ln.split()}
    assert rows["va1"][1] == data["agents"]["va1"]["mode"] and rows["va2"][1] == data["agents"]["va2"]["mode"]
    print("\n" + text.stdout)


def test_a_goal_lives_as_long_as_its_client_unless_kept_and_can_be_replaced_or_cancelled(tmp_path, make_site):
    """Two agents and no world (nobody can drive, so no goal is ever reached): a goal the command gives
    up on is cancelled (every agent drops it); with --keep it stays, status shows it with its age,
    and `goal --cancel ID` ends it; a new goal replaces a pending one and the replaced goal's
    client is told by the agent it named."""
    site = make_site(time_scale=SCALE)
    for i, a in enumerate(("va1", "va2")):
        site.start_agent(a, policy=POLICY, extra=["--no-practice"], seed=i + 1)
    site.wait(lambda o: all(a in o.status and o.status[a].peers == 1 for a in ("va1", "va2")), START_S, "two agents")

    def goal_at_every_agent(gid):
        return lambda o: all(o.status[a].goal_id == gid for a in ("va1", "va2"))

    def dropped_by_every_agent(gid, since):
        return lambda o: all(o.status[a].goal_id != gid and o.status[a].t_wall > since for a in ("va1", "va2"))

    # gives up: cancelled (exit 1), and the agents drop it
    p = cli(site, "goal", "--agent", "va2", "300", "250", "--goal-id", "g-give-up", "--timeout-s", "2")
    assert p.returncode == 1, p.stderr
    assert "gave up after 2 s; no agent answered; cancelled it (--keep would leave it to the agents)" in p.stdout
    site.wait(dropped_by_every_agent("g-give-up", time.time()), 20, "the agents dropping the abandoned goal")
    assert any(g.goal_id == "g-give-up" and g.state == "cancelled" and g.agent == "operator"
               for g in site.obs.goal_status)

    # kept: pending, shown by status with its age, then cancelled by id
    p = cli(site, "goal", "--agent", "va2", "300", "250", "--goal-id", "g-kept", "--timeout-s", "1", "--keep")
    assert p.returncode == 1 and "left to the agents (--keep): cancel it with odvs-agent goal --cancel g-kept" \
        in p.stdout, p.stdout + p.stderr
    site.wait(goal_at_every_agent("g-kept"), 20, "g-kept pending at both agents")
    site.wait(lambda o: all((o.status[a].goal_age_s or 0) >= 1.0 for a in ("va1", "va2")), 20, "an age of 1 s")
    st = cli(site, "status")
    assert re.search(r"^goal g-kept: pending for \d+ s at va1, va2 \(cancel: odvs-agent goal --cancel g-kept\)$",
                     st.stdout, re.M), st.stdout
    data = json.loads(cli(site, "status", "--json").stdout)
    assert data["goals"]["g-kept"]["agents"] == ["va1", "va2"] and data["goals"]["g-kept"]["age_s"] >= 1.0
    c = cli(site, "goal", "--cancel", "g-kept")
    assert c.returncode == 0 and "goal g-kept: cancelled; va1, va2 no longer work on it" in c.stdout, c.stdout + c.stderr
    c = cli(site, "goal", "--cancel", "g-kept")  # over already: nothing to cancel
    assert c.returncode == 1 and "no agent works on it (pending goals: none)" in c.stdout, c.stdout

    # replaced: the first goal's client (here the harness) hears from va1, which its goal named
    site.send_goal("g-first", "va1", 300.0, 250.0)
    site.wait(goal_at_every_agent("g-first"), 20, "g-first pending at both agents")
    p = cli(site, "goal", "--agent", "va2", "300", "250", "--goal-id", "g-second", "--timeout-s", "3")
    assert "goal g-second: replaces goal g-first, which was pending" in p.stdout, p.stdout + p.stderr
    told = [g for g in site.obs.goal_status if g.goal_id == "g-first"]
    assert [(g.agent, g.state, g.detail) for g in told] == [("va1", "cancelled", "replaced by g-second")]
    assert p.returncode == 1 and "gave up after 3 s; no agent answered; cancelled it" in p.stdout, p.stdout + p.stderr
    site.wait(dropped_by_every_agent("g-second", time.time()), 20, "the agents dropping g-second (its client gave up)")

    # interrupted (Ctrl-C): cancelled too, exit 130
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    tool = subprocess.Popen([sys.executable, "-m", "agent.cli", "goal", "--agent", "va1", "300", "250", "--goal-id",
                             "g-ctrl-c", *site.tool_args()], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        site.wait(goal_at_every_agent("g-ctrl-c"), 30, "g-ctrl-c pending at both agents")
        tool.send_signal(signal.SIGINT)
        out, err = tool.communicate(timeout=30)
    finally:
        if tool.poll() is None:
            tool.kill()
            tool.communicate(timeout=10)
    assert tool.returncode == 130 and "interrupted (SIGINT); no agent answered; cancelled it" in out, out + err
    site.wait(dropped_by_every_agent("g-ctrl-c", time.time()), 20, "the agents dropping the interrupted goal")


# ------------------------------------------------------------------------------------------ bugs
def cli_while_agents_lag(site: ProcessSite, agents: tuple[str, ...], *args: str, lag_s: float = 0.05):
    """Run a tool while the agents answer a new link late: they are held (SIGSTOP) from before the
    tool starts until ``lag_s`` after its session has linked to the seed (the operator), then
    resumed. This pins down the order that otherwise happens only by chance: the seed's link
    first, the agents' gossip-made links a little later (here 50 ms instead of a few ms)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    base = len(list(site.session.info.peers_zid()))
    for a in agents:
        site.signal(f"agent-{a}", signal.SIGSTOP)
    try:
        p = subprocess.Popen([sys.executable, "-m", "agent.cli", *args, *site.tool_args()],
                             cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            wait_until(lambda: p.poll() is not None or len(list(site.session.info.peers_zid())) > base, 30.0,
                       "the tool's link to the seed", 0.002)
        except WaitTimeout:
            pass  # what the tool then found is in its output, which the test checks
        time.sleep(lag_s)  # the lag under test: the agents answer the new link this much later
    finally:
        for a in agents:
            site.signal(f"agent-{a}", signal.SIGCONT)
    try:
        out, err = p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate(timeout=5)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def test_cli_tools_reach_the_agents_behind_the_seed(tmp_path, make_site):
    """status / policy list / pull / push with --connect at the operator's session (a peer that
    serves no records and holds no agent token), while the agents' links come up 50 ms after the
    seed's: the tools must wait for the agents behind the seed (runtime.session.settle_peers)
    instead of acting on the first link. Before settle_peers they found nothing: list/pull no
    record, status nothing alive, push no agent (exit 0, the record put to nobody)."""
    src = load_policy(POLICY, expected_layout=LAYOUT)
    pushed = make_record(src.q * 0.99, LAYOUT, parent=src.policy_id, lineage=(src.policy_id,), episodes=0,
                         episodes_total=src.episodes_total, success=0.98, success_tests=2000, preset="paper")
    push_file = tmp_path / "pushed.npz"
    save_policy(push_file, pushed)
    origin = keys.pushed_origin(pushed.policy_id)
    agents = ("va1", "va2")
    problems: list[str] = []
    # The agents are held (SIGSTOP) while a tool starts, which can take longer than the default 1 s
    # Zenoh link lease on a loaded machine: their peers would then rightly drop them as hung. A lease
    # of 10 s keeps this test about the order of links, not about hang detection.
    patient = ["--no-practice", "--lease-ms", "10000"]
    site = make_site(time_scale=SCALE)
    site.start_agent("va1", policy=POLICY, extra=patient)
    s1 = site.wait_status("va1", lambda s: s.policy_id is not None, START_S, "va1 has its policy")
    site.start_agent("va2", extra=patient, seed=2)
    s2 = site.wait_status("va2", lambda s: s.policy_origin == "va1" and s.peers == 1, START_S, "va2 adopted")
    wait_served(site, lambda r: len(r.get("va1", [])) == 2 and len(r.get("va2", [])) == 2, 20.0,
                "both records on both replicas")

    out = cli_while_agents_lag(site, agents, "status", "--json")
    data = json.loads(out.stdout) if out.stdout.strip() else {"agents": {}, "alive": []}
    assert set(data["agents"]) == set(agents), out  # status reports arrive by subscription: fine
    if not {"odvs/alive/va/va1", "odvs/alive/va/va2"} <= set(data["alive"]):
        problems.append(f"status: alive {data['alive']} (expected both agents' tokens)")

    out = cli_while_agents_lag(site, agents, "policy", "list", "--json")
    rows = {r["origin"]: r for r in json.loads(out.stdout)["records"]} if out.stdout.strip() else {}
    if out.returncode != 0 or set(rows) != {"va1", "va2"}:
        problems.append(f"policy list: exit {out.returncode}, origins {sorted(rows)} (expected va1, va2)")
    elif rows["va1"]["policy_id"] != s1.policy_id or rows["va2"]["policy_id"] != s2.policy_id:
        problems.append(f"policy list: {rows}")

    pulled = tmp_path / "va2.npz"
    out = cli_while_agents_lag(site, agents, "policy", "pull", "va2", "--out", str(pulled), "--json")
    if out.returncode != 0:
        problems.append(f"policy pull va2: exit {out.returncode}: {out.stderr.strip()[-120:]}")
    else:
        rec = load_policy(pulled, expected_layout=LAYOUT)
        if rec.policy_id != s2.policy_id or rec.parent != s1.policy_id or src.policy_id not in rec.lineage:
            problems.append(f"policy pull va2: wrong record {rec.policy_id[:19]} parent {rec.parent}")

    out = cli_while_agents_lag(site, agents, "policy", "push", str(push_file), "--json")
    data = json.loads(out.stdout) if out.stdout.strip() else {}
    try:  # the tool's own verdict is checked above; here whether the agents really took it
        adopted = bool(site.wait(lambda o: all(o.status[a].policy_origin == origin for a in agents), 10.0, "adoption"))
    except WaitTimeout:
        adopted = False
    if data.get("agents") != list(agents) or not adopted:
        problems.append(f"policy push: exit {out.returncode}, agents {data.get('agents')}, adopted_by "
                        f"{data.get('adopted_by')}; the agents adopted it: {adopted}")
    if not adopted:  # give the agents the record the tool failed to deliver, to test pull anyway
        put_policy(site, origin, encode_record(pushed))
        site.wait(lambda o: all(o.status[a].policy_origin == origin for a in agents), 20.0, "adopt")

    pulled = tmp_path / "pushed_pull.npz"
    out = cli_while_agents_lag(site, agents, "policy", "pull", origin, "--out", str(pulled))
    if out.returncode != 0:
        problems.append(f"policy pull {origin}: exit {out.returncode}: {out.stderr.strip()[-120:]}")
    elif load_policy(pulled).policy_id != pushed.policy_id:
        problems.append(f"policy pull {origin}: wrong record")
    assert all(site.procs[f"agent-{a}"].poll() is None for a in agents)
    print("\n[tools] " + ("\n[tools] ".join(problems) if problems else "every tool reached every agent"))
    assert not problems, "; ".join(problems)


def test_policy_push_counts_every_adopter(tmp_path, make_site):
    """A deterministic fleet played by the operator's session: two agents (tokens fa1, fa2) that
    report the pushed origin in every status, at 1.2 s periods offset by 0.6 s (both "about 1 Hz").
    Both have adopted the push all along, so push must exit 0 with adopted_by [fa1, fa2]."""
    import threading

    from protocol import messages as m

    src = load_policy(POLICY, expected_layout=LAYOUT)
    pushed = make_record(src.q * 1.02, LAYOUT, parent=src.policy_id, lineage=(src.policy_id,), episodes=0,
                         episodes_total=src.episodes_total, success=0.97, success_tests=2000, preset="paper")
    push_file = tmp_path / "pushed.npz"
    save_policy(push_file, pushed)
    origin = keys.pushed_origin(pushed.policy_id)
    stop = threading.Event()
    site = make_site(time_scale=SCALE)
    tokens = [site.session.liveliness().declare_token(keys.alive_agent(a)) for a in ("fa1", "fa2")]

    def report(agent: str) -> None:
        st = m.AgentStatus(agent=agent, robot="r1", t_wall=time.time(), mode="idle", sees_robot=False,
                           holder=False, epoch=0, policy_id=pushed.policy_id, policy_version=2,
                           policy_origin=origin, episodes=0, success_window=0.0, mission=-1, frames=0,
                           frames_dropped=0, detect_ms=0.0, peers=1, gates=0, rejected=0, adopted_after_s=0.1,
                           goal_id=None)
        site.session.put(keys.status(agent), m.encode(st), congestion_control=zenoh.CongestionControl.DROP,
                         priority=zenoh.Priority.DATA_LOW)

    def fleet() -> None:
        t0 = time.monotonic()
        k = 0
        while not stop.is_set() and k < 100:
            report("fa1" if k % 2 == 0 else "fa2")
            k += 1
            stop.wait(max(0.0, t0 + 0.6 * k - time.monotonic()))

    th = threading.Thread(target=fleet, name="fake-fleet", daemon=True)
    th.start()
    try:
        out = cli(site, "policy", "push", str(push_file), "--json", "--wait-s", "3")
    finally:
        stop.set()
        th.join(5.0)
        for t in tokens:
            t.undeclare()
    data = json.loads(out.stdout)
    print(f"\n[push verdict] exit {out.returncode}, agents {data['agents']}, adopted_by {data['adopted_by']}")
    assert data["agents"] == ["fa1", "fa2"], data  # the tokens are on the seed itself: no race here
    bug_unless(out.returncode == 0 and data["adopted_by"] == ["fa1", "fa2"],
               f"both agents report {origin}, push says exit {out.returncode}, adopted_by {data['adopted_by']}")


def test_policy_push_that_reaches_no_agent_fails(tmp_path, make_site):
    """Pushing through a reachable seed with no agent behind it must not report success."""
    src = load_policy(POLICY, expected_layout=LAYOUT)
    push_file = tmp_path / "pushed.npz"
    save_policy(push_file, make_record(src.q * 1.03, LAYOUT, preset="paper"))
    site = make_site(time_scale=SCALE)
    out = cli(site, "policy", "push", str(push_file), "--json", "--wait-s", "1")
    data = json.loads(out.stdout)
    print(f"\n[push to nobody] exit {out.returncode}, agents {data['agents']}, adopted_by {data['adopted_by']}")
    assert data["agents"] == [] and data["adopted_by"] == []
    bug_unless(out.returncode != 0, "push exited 0 although no agent received the record")


def test_restored_agent_keeps_episode_totals(tmp_path, make_site):
    """An agent restored from its state file (10 own episodes on top of the first agent's file)
    learns on; its next record's episodes_total must be the file's total plus its own episodes."""
    src = load_policy(POLICY, expected_layout=LAYOUT)
    own = make_record(src.q, LAYOUT, parent=src.policy_id, lineage=(src.policy_id,), episodes=10,
                      episodes_total=src.episodes_total + 10, success=src.success, success_tests=src.success_tests,
                      preset="paper", agent="va1", version=3)
    stored = tmp_path / "state" / "va1" / "policy.npz"
    stored.parent.mkdir(parents=True)
    save_policy(stored, own)
    conf = tmp_path / "agent.toml"  # the demo's agent settings, plus a record after every episode
    conf.write_text(DEMO_AGENT_CONFIG.read_text() + "\n[control]\npublish_every_episodes = 1\n")
    site = make_site(time_scale=SCALE)
    site.start_world(WORLD)
    site.start_bridge()
    site.start_agent("va1", config=conf)
    st = site.wait_status("va1", lambda s: s.policy_id is not None, START_S, "va1 has a policy")
    assert st.policy_origin == "restored" and st.policy_id == own.policy_id
    # a new record after every finished episode, saved while running (not at shutdown: see
    # test_final_record_survives_a_slow_shutdown)
    site.wait(lambda o: load_policy(stored).version > own.version, 90.0, "a new stored version (a practice episode "
              "finished)", detail=lambda: f"status {site.status('va1')}")
    assert site.stop("agent-va1") == 0
    rec = load_policy(stored, expected_layout=LAYOUT)
    print(f"\n[restore] v{rec.version} episodes {rec.episodes} "
          f"episodes_total {rec.episodes_total} (source file {src.episodes_total}); parent {rec.parent[:19]}")
    assert rec.version > own.version and rec.episodes >= own.episodes + 1
    bug_unless(rec.episodes_total == src.episodes_total + rec.episodes,
               f"episodes_total {rec.episodes_total} != source {src.episodes_total} + own {rec.episodes}")


def test_final_record_survives_a_slow_shutdown(tmp_path):
    """In-process reproduction of a race seen with real processes (an agent stopped by SIGTERM
    after a finished practice episode printed "policy v4" but left v3 on disk): run the agent's
    own run() loop on a loopback session, let it have unsaved episodes, set the stop event as
    the SIGTERM handler does, and make the final snapshot take 0.3 s (a slow disk or a busy
    core). The record built at shutdown must still reach the disk."""
    import threading

    from agent.node import VisionAgent
    from agent.settings import AgentConfig
    from runtime.session import SessionConfig, free_port

    src = load_policy(POLICY, expected_layout=LAYOUT)
    own = make_record(src.q, LAYOUT, parent=src.policy_id, lineage=(src.policy_id,), episodes=0,
                      episodes_total=src.episodes_total, preset="paper", agent="va1", version=1)
    stored = tmp_path / "state" / "va1" / "policy.npz"
    stored.parent.mkdir(parents=True)
    save_policy(stored, own)
    cfg = AgentConfig(id="va1", state_dir=str(tmp_path / "state"), time_scale=SCALE,
                      zenoh=SessionConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    agent = VisionAgent(cfg)
    keeper = agent.keeper
    ready = threading.Event()
    stop = threading.Event()
    original = agent._shutdown

    def slow_shutdown(session):
        time.sleep(0.3)  # the slow final snapshot under test
        original(session)

    agent._shutdown = slow_shutdown
    result: dict = {}
    th = threading.Thread(target=lambda: result.setdefault("rc", agent.run(stop, on_ready=lambda a: ready.set())),
                          name="agent-run", daemon=True)
    th.start()
    try:
        assert ready.wait(30.0), "the agent never became ready"
        assert keeper.origin == "restored" and keeper.record.version == 1
        keeper.episodes_since_save = 1  # as PolicyKeeper.note leaves it after a finished episode
    finally:
        stop.set()  # what the SIGTERM handler of `odvs-agent run` does
        th.join(20.0)
    assert not th.is_alive() and result.get("rc") == 0
    assert keeper.record.version == 2, "the shutdown did not build a final record"
    on_disk = load_policy(stored, expected_layout=LAYOUT)
    print(f"\n[shutdown] final record v{keeper.record.version}; on disk v{on_disk.version}")
    bug_unless(on_disk.policy_id == keeper.record.policy_id,
               f"the final record v{keeper.record.version} was built at shutdown but the disk holds v{on_disk.version}")
