"""The Vision Agent's policy keeper (agent.policy_keeper) without Zenoh: where its table comes from,
when a new version of its own record is made, and which records it adopts while running."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.control import ControlConfig
from agent.learner import OnlineLearner
from agent.policy_file import load_policy
from agent.policy_keeper import PolicyKeeper
from agent.policy_store import save_own
from agent.settings import AgentConfig
from agent.situation import EpisodeNote
from protocol import keys
from protocol.policy_record import encode_record, make_record

POLICY = "docs/first_agent_best.npz"


def keeper(tmp_path, **kw) -> tuple[PolicyKeeper, list, list]:
    warned, events = [], []
    cfg = AgentConfig(id="va1", state_dir=str(tmp_path / "state"), **kw)
    return PolicyKeeper(cfg, lambda kind, line: warned.append((kind, line)), events.append), warned, events


class NoPeers:
    """A session whose record queries find nobody (a joiner alone)."""

    def get(self, *args, **kwargs):
        return []


def note(n: int, changed: bool = True) -> list[EpisodeNote]:
    return [EpisodeNote("practice", "success", 5, True, 0, changed) for _ in range(n)]


def replace_wait(k: PolicyKeeper) -> PolicyKeeper:
    k.cfg = replace(k.cfg, adopt_wait_wall_s=0.05)  # alone: do not wait a second for peers that never answer
    return k


def test_start_from_a_policy_file_then_restore_the_own_record(tmp_path, caplog):
    caplog.set_level("INFO", logger="odvs.agent")
    k, _, _ = keeper(tmp_path, policy=POLICY)
    k.start(None)
    src = load_policy(POLICY)
    assert k.origin == "file:first_agent_best.npz" and k.record.version == 1 and k.record.parent == src.policy_id
    assert k.current.generation == 0 and np.array_equal(k.current.q, src.q)
    assert k._saves.get_nowait() is k.record
    save_own(k.cfg.own_policy_path, k.record)
    started = [r.getMessage() for r in caplog.records if "starts from policy file" in r.getMessage()]
    # the file's id and the agent's own record's id, both named, so a user can tell which is which
    assert started and src.policy_id[:19] in started[0] and f"as its own record {k.record.policy_id[:19]}" in started[0]
    caplog.clear()
    again, _, _ = keeper(tmp_path, policy=POLICY)
    again.start(None)
    assert again.origin == "restored" and again.record.policy_id == k.record.policy_id
    ignored = [r for r in caplog.records if "is not used" in r.getMessage()]
    assert ignored and ignored[0].levelname == "WARNING" and POLICY in ignored[0].getMessage()


def test_a_new_version_every_publish_every_episodes_that_changed_the_table(tmp_path):
    k, _, _ = keeper(tmp_path, policy=POLICY, control=replace(ControlConfig(), publish_every_episodes=3))
    k.start(None)
    k._saves.get_nowait()
    learner = OnlineLearner(k.current.q, k.lcfg, k.cfg.online, 0)
    k.note(note(2) + note(4, changed=False), learner)
    assert k.record.version == 1 and k._saves.empty()
    k.note(note(1), learner)
    assert k.record.version == 2 and k.record.episodes == 3 and k.episodes_since_save == 0
    assert k._saves.get_nowait() is k.record and k.record.lineage == (load_policy(POLICY).policy_id,)


def test_a_push_is_adopted_at_once_a_peer_record_only_between_episodes_and_only_by_a_newcomer(tmp_path):
    k, warned, events = keeper(tmp_path)
    k = replace_wait(k)
    k.start(NoPeers())  # a joiner alone: zero knowledge
    assert k.origin == "zero" and k.current.generation == 0
    src = load_policy(POLICY)
    peer = make_record(src.q, src.layout, agent="va2", version=1, success=0.9, success_tests=200, preset="paper")
    k.on_policy(keys.policy("va2"), encode_record(peer))
    assert k.pending == "va2"
    k.apply_pending(between_episodes=False)
    assert k.origin == "zero"  # an episode is running: later
    k.apply_pending(between_episodes=True)
    assert k.origin == "va2" and k.current.generation == 1 and k.record.parent == peer.policy_id
    assert k.adopted_after_s is not None and k.adopted_after_s >= 0 and any("adopted va2's policy" in e for e in events)
    # no longer zero knowledge: a better peer record is stored, not adopted
    better = make_record(src.q * 1.01, src.layout, agent="va3", version=1, success=0.99, success_tests=200,
                         preset="paper")
    k.on_policy(keys.policy("va3"), encode_record(better))
    assert k.pending is None
    # a push is adopted even mid-episode
    pushed = make_record(src.q * 0.5, src.layout, agent=None, version=1, preset="paper")
    k.on_policy(keys.policy(keys.pushed_origin(pushed.policy_id)), encode_record(pushed))
    k.apply_pending(between_episodes=False)
    assert k.origin.startswith("pushed-") and k.current.generation == 2
    assert any("adopted the pushed policy" in e for e in events) and not warned
    line = next(e for e in events if "adopted the pushed policy" in e)  # both ids: the push's and its own record's
    assert pushed.policy_id[:19] in line and f"as its own record {k.record.policy_id[:19]} v{k.record.version}" in line
    assert k.record.parent == pushed.policy_id


def test_records_under_another_origin_and_garbage_are_refused_and_nothing_is_replaced(tmp_path):
    k, warned, _ = keeper(tmp_path)
    k = replace_wait(k)
    k.start(NoPeers())
    src = load_policy(POLICY)
    rec = make_record(src.q, src.layout, agent="va2", version=1, preset="paper")
    k.on_policy(keys.policy("va3"), encode_record(rec))  # va2's record replayed under va3's key
    k.on_policy(keys.policy("va2"), b"\x00not a record")
    assert k.pending is None and k.origin == "zero" and k.store.get("va3") is None and k.store.get("va2") is None
    assert [kind for kind, _ in warned] == ["policy", "policy"] and "made by agent 'va2'" in warned[0][1]


class FakeQuery:
    """What ``on_query`` uses of a Zenoh query: its key expression, ``reply`` and the context."""

    def __init__(self, key: str) -> None:
        import zenoh
        self.key_expr = zenoh.KeyExpr(key)
        self.replies: list[tuple[str, bytes]] = []

    def reply(self, key, payload) -> None:
        self.replies.append((str(key), payload))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def _serving_keeper(tmp_path, **kw):
    """A keeper holding its own record, a pushed one and two peers' (each about 220 KB)."""
    k, warned, _ = keeper(tmp_path, policy=POLICY, **kw)
    k.start(NoPeers())
    k.store.offer_record("va1", k.record, encode_record(k.record))  # what the saver thread does
    src = load_policy(POLICY)
    for origin in ("va2", "va3"):
        rec = make_record(src.q, src.layout, agent=origin, version=1, preset="paper")
        assert k.store.offer(origin, encode_record(rec), authoritative=True)[0]
    pushed = make_record(src.q * 0.5, src.layout, agent=None, version=1, preset="paper")
    push_origin = keys.pushed_origin(pushed.policy_id)
    # (no site key in this keeper's configuration: an unsigned push is stored)
    assert k.store.offer(push_origin, encode_record(pushed), authoritative=True)[0]
    return k, warned, push_origin


def test_a_record_query_is_answered_own_record_first_then_pushed_within_the_reply_cap(tmp_path):
    k, warned, push_origin = _serving_keeper(tmp_path)
    q = FakeQuery(keys.ALL_POLICIES)
    k.on_query(q)
    assert [key for key, _ in q.replies][:2] == [keys.policy("va1"), keys.policy(push_origin)]
    assert len(q.replies) == 4 and not warned  # 0.9 MB: under the 2 MiB cap
    size = len(q.replies[0][1])
    k.cfg = replace(k.cfg, policy_reply_max_bytes=2 * size + 100)
    q = FakeQuery(keys.ALL_POLICIES)
    k.on_query(q)
    assert [key for key, _ in q.replies] == [keys.policy("va1"), keys.policy(push_origin)]
    assert [kind for kind, _ in warned] == ["policy_reply_cap"] and "2 of 4 records" in warned[0][1]
    k.cfg = replace(k.cfg, policy_reply_max_bytes=1024)  # smaller than any record: the first still goes
    q = FakeQuery(keys.policy("va3"))
    k.on_query(q)
    assert [key for key, _ in q.replies] == [keys.policy("va3")]


def test_record_queries_over_the_budget_get_no_reply_and_are_counted(tmp_path):
    k, warned, _ = _serving_keeper(tmp_path, policy_queries_per_s=0.001, policy_query_burst=3)
    answered = []
    for _ in range(10):
        q = FakeQuery(keys.ALL_POLICIES)
        k.on_query(q)
        answered.append(bool(q.replies))
    assert answered == [True] * 3 + [False] * 7
    assert [kind for kind, _ in warned] == ["policy_query"] * 7
    assert "over 0.001 a second (burst 3)" in warned[0][1]


def test_a_token_bucket_refills_at_its_rate_up_to_its_burst():
    from runtime.ratelimit import TokenBucket
    t = [0.0]
    b = TokenBucket(2.0, 3, clock=lambda: t[0])
    assert [b.take() for _ in range(4)] == [True, True, True, False]
    t[0] += 0.5  # one token back
    assert [b.take(), b.take()] == [True, False]
    t[0] += 100.0  # never more than the burst
    assert sum(b.take() for _ in range(10)) == 3
    for bad in ((0, 3), (float("nan"), 3), (1.0, 0), (1.0, True)):
        with pytest.raises(ValueError, match="token bucket"):
            TokenBucket(*bad)


def test_a_record_larger_than_the_layout_allows_is_refused_by_its_size_at_the_join():
    """``AgentConfig.max_record_bytes``: the layout's table at zlib's worst case plus the header
    allowance; a reply over it is refused before it is copied, the others are kept."""
    cfg = AgentConfig()
    raw = cfg.learning.state.n_states * cfg.learning.actions.n * 8
    assert raw < cfg.max_record_bytes == 1_970_470 < 16 * 2**20
    from protocol.policy_record import DEFAULT_MAX_BYTES
    assert replace(cfg, record_header_max_bytes=2**24).max_record_bytes == DEFAULT_MAX_BYTES  # never above

    class Payload:
        def __init__(self, n):
            self.n = n

        def __len__(self):
            return self.n

        def to_bytes(self):
            return bytes(self.n)

    class Reply:
        def __init__(self, origin, n):
            import zenoh
            self.ok = type("S", (), {"key_expr": zenoh.KeyExpr(keys.policy(origin)), "payload": Payload(n)})()

    class Peers:
        def get(self, *args, **kwargs):
            return [Reply("va2", 1000), Reply("va3", cfg.max_record_bytes + 1)]
    from agent.policy_keeper import collect_records
    refused: list[str] = []
    found = collect_records(Peers(), "va1", 0.0, 0.1, cfg.max_record_bytes, refused.append)
    assert [origin for origin, _ in found] == ["va2"]
    assert refused and f"refused a policy record from va3: {cfg.max_record_bytes + 1} bytes exceeds the limit " \
                      f"{cfg.max_record_bytes}" == refused[0]
