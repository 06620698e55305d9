"""SARSA(lambda) with replacing traces: a hand-worked example, the dense formulation, a golden table."""
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent import kernel as K
from agent.config import preset
from agent.reference import reference_train
from agent.train import train

NO_TWIN = np.zeros(1, dtype=np.int64)
GOLDEN = Path(__file__).parent / "data" / "golden_q_paper_seed7_60ep.json"


def _traces(n=8):
    return np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n)


@pytest.mark.parametrize("singh_sutton,q00", [(False, 0.71875), (True, 0.75)])
def test_replacing_traces_hand_worked(singh_sutton, q00):
    # alpha = 0.5, gamma = lambda = 0.5, so gamma*lambda = 0.25.
    L = K.LearnParams(0.5, 0.5, 0.5, singh_sutton, 0.0, False, NO_TWIN, NO_TWIN)
    Q = np.zeros((3, 2))
    ts, ta, te = _traces()
    n = K.trace_update(Q, 0, 0, 1.0, L, 0.25, ts, ta, te, 0)   # step 1: (s0, a0), delta = 1
    assert Q[0, 0] == 0.5 and n == 1 and te[0] == 0.25
    n = K.trace_update(Q, 1, 1, 2.0, L, 0.25, ts, ta, te, n)   # step 2: (s1, a1), delta = 2
    assert Q[0, 0] == 0.5 + 0.5 * 2 * 0.25 == 0.75
    assert Q[1, 1] == 1.0
    n = K.trace_update(Q, 0, 1, -1.0, L, 0.25, ts, ta, te, n)  # step 3: back to s0, other action
    # paper variant: e(s0, a0) = 0.0625 still decays and takes 0.5 * -1 * 0.0625;
    # Singh-Sutton: visiting s0 clears e(s0, a0), so Q(s0, a0) stays 0.75.
    assert Q[0, 0] == q00
    assert Q[1, 1] == 1.0 - 0.5 * 0.25 == 0.875
    assert Q[0, 1] == -0.5


def test_replacing_trace_resets_to_one_not_accumulates():
    L = K.LearnParams(1.0, 0.5, 1.0, False, 0.0, False, NO_TWIN, NO_TWIN)
    Q = np.zeros((2, 2))
    ts, ta, te = _traces()
    n = K.trace_update(Q, 0, 0, 0.0, L, 0.5, ts, ta, te, 0)
    n = K.trace_update(Q, 0, 0, 1.0, L, 0.5, ts, ta, te, n)  # revisit: e = 1, not 1.5
    assert n == 1 and Q[0, 0] == 1.0


def test_cutoff_drops_small_traces():
    L = K.LearnParams(0.5, 0.95, 0.02, False, 1e-4, False, NO_TWIN, NO_TWIN)
    Q = np.zeros((10, 2))
    ts, ta, te = _traces()
    n = 0
    for s in range(5):
        n = K.trace_update(Q, s, 0, 1.0, L, 0.95 * 0.02, ts, ta, te, n)
    assert n == 2  # 0.019^3 < 1e-4: only the last two traces survive


@pytest.mark.parametrize("traces", ["paper", "singh-sutton"])
def test_sparse_learning_equals_dense_formulation(traces):
    cfg = preset("paper")
    cfg = replace(cfg, sarsa=replace(cfg.sarsa, trace_cutoff=0.0, traces=traces),
                  lem=replace(cfg.lem, delta_t=3, cap_factor=2))
    q_ref, episodes, steps = reference_train(cfg, 5, max_episodes=150)
    fast = train(cfg, 5, max_episodes=150)
    assert (fast.episodes, fast.steps) == (episodes, steps)
    assert np.array_equal(fast.q, q_ref)  # bit for bit
    assert np.count_nonzero(q_ref) > 100


def test_default_cutoff_is_exact_to_tolerance():
    cfg = preset("paper")
    exact = replace(cfg, sarsa=replace(cfg.sarsa, trace_cutoff=0.0))
    a = train(exact, 3, max_episodes=200)
    b = train(cfg, 3, max_episodes=200)
    assert np.abs(a.q - b.q).max() < 1e-6


def golden_run():
    return train(preset("paper"), 7, max_episodes=60)


def test_golden_q_table_after_seeded_short_run():
    """Regression guard: a seeded 60-episode run of the paper preset. The stored table was
    produced by this run and checked against the dense reference (test above) when it was made;
    regenerate with `python tests/data/make_golden.py` only after a deliberate change of the
    world, the sampler or the learner."""
    got = golden_run()
    want = json.loads(GOLDEN.read_text())
    assert got.episodes == want["episodes"] and got.steps == want["steps"]
    idx = np.array(want["rows"]), np.array(want["cols"])
    assert np.count_nonzero(got.q) == len(want["values"])
    np.testing.assert_allclose(got.q[idx], want["values"], rtol=0, atol=1e-12)


def tiny_config(**sarsa):
    """A coarse state space (48 rows, 16 missions) so the dense reference runs a whole curriculum."""
    from agent.state import StateConfig
    cfg = preset("paper")
    return replace(cfg, state=StateConfig(d_edges_px=(4.0, 30.0), zone_edges_px=(10.0, 100.0, 240.0),
                                          theta_sectors=4, phi_sectors=2),
                   reward=replace(cfg.reward, wanted_level=(1, 3)),
                   sarsa=replace(cfg.sarsa, trace_cutoff=0.0, **sarsa),
                   lem=replace(cfg.lem, delta_t=3, cap_factor=3, zone_order=(0, 1), polish_episodes=50,
                               polish_alpha=0.1))


@pytest.mark.parametrize("mirror", [False, True])
def test_whole_curriculum_and_polish_equal_the_dense_formulation(mirror):
    cfg = tiny_config(mirror_sharing=mirror)
    q_ref, episodes, steps = reference_train(cfg, 9)
    fast = train(cfg, 9)
    assert fast.missions_run == 16 and fast.episodes > 16 * 3 + 50
    assert (fast.episodes, fast.steps) == (episodes, steps)
    if mirror:  # sums of two traces are added in another order: equal to rounding
        np.testing.assert_allclose(fast.q, q_ref, rtol=0, atol=1e-12)
        twin_s, twin_a = cfg.state.mirror_states(), np.array(cfg.actions.mirror_actions())
        assert np.array_equal(fast.q, fast.q[twin_s][:, twin_a])  # Q(s, a) == Q(M s, M a) exactly
    else:
        assert np.array_equal(fast.q, q_ref)


def test_polish_phase_runs_after_the_curriculum():
    cfg = preset("paper")
    short = replace(cfg, lem=replace(cfg.lem, delta_t=1, cap_factor=1))
    base = train(short, 4)
    polished = train(replace(short, lem=replace(short.lem, polish_episodes=500)), 4)
    assert polished.episodes == base.episodes + 500
    assert np.array_equal(train(short, 4).q, base.q)  # determinism


def test_mirror_sharing_keeps_a_copied_tables_asymmetry():
    cfg = preset("paper")
    cfg = replace(cfg, sarsa=replace(cfg.sarsa, mirror_sharing=True))
    q0 = np.random.default_rng(1).normal(size=(cfg.state.n_states, cfg.actions.n))
    out = train(cfg, 2, q0=q0, max_episodes=50).q
    twin_s, twin_a = cfg.state.mirror_states(), np.array(cfg.actions.mirror_actions())
    assert not np.array_equal(out, q0)  # it learned
    # a value and its twin moved by the same amount: their difference is the copy's
    np.testing.assert_allclose(out - out[twin_s][:, twin_a], q0 - q0[twin_s][:, twin_a], rtol=0, atol=1e-9)


def test_keep_best_without_checkpoints_still_judges_the_learned_table():
    cfg = preset("paper")
    cfg = replace(cfg, evaluation=replace(cfg.evaluation, keep_best=True, checkpoint_every=0, checkpoint_tests=300))
    zero = np.zeros((cfg.state.n_states, cfg.actions.n))
    r = train(cfg, 0, q0=zero, max_episodes=3000)
    assert [c.episode for c in r.curve] == [0, 3000]
    assert r.best_episode == 3000 and np.count_nonzero(r.q) > 0  # the learned table won, not the zero start


def test_acceptance_keeps_the_start_unless_the_kept_table_is_better():
    from agent.train import ACCEPTANCE_SEED, evaluate
    cfg = preset("paper")
    start = train(cfg, 0, max_episodes=8000).q
    relearn = replace(cfg, sarsa=replace(cfg.sarsa, alpha=0.9),
                      evaluation=replace(cfg.evaluation, keep_best=True, keep_best_margin=0.0, checkpoint_every=200,
                                         checkpoint_tests=300, acceptance_tests=2000))
    r = train(relearn, 1, q0=start, max_episodes=1000)
    start_s = evaluate(start, cfg, 2000, ACCEPTANCE_SEED).success_rate
    final_s = evaluate(r.q, cfg, 2000, ACCEPTANCE_SEED).success_rate
    assert final_s >= start_s
    if r.best_episode == 0:
        assert np.array_equal(r.q, start)


def test_paired_acceptance_test():
    from agent.train import significantly_better
    cfg = preset("paper")
    cfg = replace(cfg, evaluation=replace(cfg.evaluation, acceptance_tests=1000))
    good = train(cfg, 0, max_episodes=8000).q
    weak = train(cfg, 0, max_episodes=1500).q
    assert significantly_better(good, weak, cfg)
    assert not significantly_better(weak, good, cfg)
    assert not significantly_better(good, good.copy(), cfg)  # equal tables: no replacement
