"""The agent's policy store: what it accepts, what it refuses, what it adopts (unit tests)."""
from __future__ import annotations

import numpy as np
import pytest

from agent.policy_file import PolicyFileError, save_policy
from agent.policy_store import PolicyStore, load_own, rank_key, save_own
from protocol.policy_record import encode_record, make_record

LAYOUT = "test-layout/1"


def rec(value=1.0, *, version=1, success=None, tests=None, episodes=10, layout=LAYOUT, agent="va1", created=1.0):
    q = np.full((4, 3), value)
    return make_record(q, layout, episodes=episodes, success=success, success_tests=tests, agent=agent,
                       version=version, created_unix=created)


def test_stores_a_valid_record_and_reserves_its_exact_bytes():
    store = PolicyStore(LAYOUT)
    r = rec()
    wire = encode_record(r)
    ok, why = store.offer("va1", wire)
    assert ok, why
    assert store.get("va1").record == r
    assert store.get("va1").wire == wire


@pytest.mark.parametrize("mangle, needle", [
    (lambda b: b[:-7], "msgpack"),
    (lambda b: b"\x00" + b[1:], "msgpack"),
    (lambda b: b.replace(b"odvs-policy/1", b"odvs-policy/9"), "schema"),
])
def test_refuses_damaged_records_without_touching_the_held_one(mangle, needle):
    store = PolicyStore(LAYOUT)
    good = rec(1.0, version=1)
    store.offer("va1", encode_record(good))
    newer = rec(2.0, version=2)
    ok, why = store.offer("va1", mangle(encode_record(newer)))
    assert not ok and "refused" in why
    assert needle in why.lower() or "record" in why.lower()
    assert store.get("va1").record == good
    assert store.refused == 1


def test_refuses_a_forged_table_by_its_digest():
    store = PolicyStore(LAYOUT)
    r = rec(1.0)
    wire = bytearray(encode_record(r))
    # change the agent name inside the header without re-signing
    i = wire.find(b"va1")
    wire[i:i + 3] = b"va9"
    ok, why = store.offer("va1", bytes(wire))
    assert not ok and "digest" in why
    assert store.get("va1") is None


def test_refuses_another_layout():
    store = PolicyStore(LAYOUT)
    ok, why = store.offer("va1", encode_record(rec(layout="other/1")))
    assert not ok and "layout" in why


def test_older_or_equal_versions_are_stale_and_duplicates_harmless():
    store = PolicyStore(LAYOUT)
    assert store.offer("va1", encode_record(rec(1.0, version=3)))[0]
    ok, why = store.offer("va1", encode_record(rec(2.0, version=2)))
    assert not ok and why.startswith("stale")
    ok, why = store.offer("va1", encode_record(rec(1.0, version=3)))
    assert not ok and why == "duplicate"
    assert store.offer("va1", encode_record(rec(5.0, version=4)))[0]
    assert store.get("va1").record.version == 4


def test_a_relayed_record_never_outranks_the_origins_own_put():
    """Another agent's reply (relayed) can forge a record of origin va2 with a huge version; the
    ACL lets only va2 put on its own key. va2's put replaces the relayed record whatever the
    versions, and no relayed record replaces one that va2 put itself."""
    store = PolicyStore(LAYOUT)
    forged = rec(9.0, version=999, agent="va2")
    assert store.offer("va2", encode_record(forged))[0]  # at join, from a reply: stored, provisional
    real = rec(1.0, version=3, agent="va2")
    ok, why = store.offer("va2", encode_record(real), authoritative=True)
    assert ok, why
    assert store.get("va2").record.policy_id == real.policy_id and store.get("va2").authoritative
    ok, why = store.offer("va2", encode_record(rec(8.0, version=1000, agent="va2")))  # a later relay
    assert not ok and why.startswith("relayed record") and store.get("va2").record.policy_id == real.policy_id
    assert store.offer("va2", encode_record(rec(2.0, version=4, agent="va2")), authoritative=True)[0]
    assert not store.offer("va2", encode_record(rec(2.0, version=2, agent="va2")), authoritative=True)[0]  # stale
    # the same record first relayed, then put: it becomes authoritative without a new version
    store2 = PolicyStore(LAYOUT)
    wire = encode_record(rec(1.0, version=3, agent="va1"))
    assert store2.offer("va1", wire)[0] and not store2.get("va1").authoritative
    assert store2.offer("va1", wire, authoritative=True) == (False, "duplicate")
    assert store2.get("va1").authoritative


def test_choose_best_prefers_pushed_then_rank():
    store = PolicyStore(LAYOUT)
    store.offer("va1", encode_record(rec(1.0, success=0.9, tests=2000, agent="va1")))
    store.offer("va2", encode_record(rec(2.0, success=0.95, tests=2000, agent="va2")))
    assert store.choose("rank").origin == "va2"
    assert store.choose("best").origin == "va2"
    store.offer("pushed-abc", encode_record(rec(3.0, success=0.5, tests=100, agent=None)))
    assert store.choose("best").origin == "pushed-abc"  # the operator's explicit choice
    assert store.choose("rank").origin == "va2"
    assert store.choose("none") is None
    assert store.choose("origin:va1").origin == "va1"
    assert store.choose("rank", exclude="va2").origin == "va1"  # 0.90 over 2000 tests beats 0.50 over 100
    with pytest.raises(ValueError, match="adopt strategy"):
        store.choose("favourite")


def test_rank_unknown_success_below_any_measured_one():
    assert rank_key(rec(success=0.0, tests=10)) > rank_key(rec(success=None))


def test_own_table_round_trip_and_corrupt_file_refused(tmp_path):
    path = tmp_path / "va1" / "policy.npz"
    assert load_own(path, LAYOUT) is None
    r = rec(7.0)
    save_own(path, r)
    assert load_own(path, LAYOUT) == r
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(PolicyFileError):
        load_own(path, LAYOUT)


def test_save_is_atomic_old_file_survives_a_refused_write(tmp_path):
    path = tmp_path / "policy.npz"
    good = rec(1.0)
    save_policy(path, good)
    import dataclasses
    forged = dataclasses.replace(rec(2.0), episodes=5)  # digest no longer matches
    with pytest.raises(PolicyFileError):
        save_own(path, forged)
    assert load_own(path, LAYOUT) == good
    assert [p.name for p in tmp_path.iterdir()] == ["policy.npz"]  # no temporary file left behind


def test_candidates_are_ordered_as_choose_ranks_them_without_verifying():
    from agent.policy_store import candidate_order, peek_header
    a = rec(1.0, success=0.90, tests=2000, agent="va1")
    b = rec(2.0, success=0.97, tests=2000, agent="va2")
    pushed = rec(3.0, success=0.5, tests=100, agent=None, created=5.0)
    cands = [("va1", encode_record(a)), ("pushed-abc", encode_record(pushed)), ("va2", encode_record(b)),
             ("junk", b"\x00garbage")]
    assert [o for o, _ in candidate_order(cands, "rank")][:2] == ["va2", "va1"]
    assert [o for o, _ in candidate_order(cands, "best")][0] == "pushed-abc"
    assert [o for o, _ in candidate_order(cands, "origin:va1")][0] == "va1"
    assert peek_header(b"\x00garbage") is None
    assert peek_header(encode_record(a))["success"] == 0.90
    # the order agrees with what the store would choose once everything is verified
    store = PolicyStore(LAYOUT)
    for origin, data in cands:
        store.offer(origin, data)
    for strategy in ("rank", "best"):
        first = next(o for o, d in candidate_order(cands, strategy) if store.get(o) is not None)
        assert store.choose(strategy).origin == first
