"""The Vision Agent's policy keeper (agent.policy_keeper) without Zenoh: where its table comes from,
when a new version of its own record is made, and which records it adopts while running."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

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
