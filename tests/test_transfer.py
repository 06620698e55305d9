"""Knowledge transfer: scenarios, the mirror image of a table, adoption, re-learning."""
from dataclasses import replace

import numpy as np
import pytest

import math

from agent import kernel as K
from agent.config import preset
from agent.train import TEST_SEED, evaluate, train
from agent.config import SCENARIOS, scenario_config
from agent.transfer import adopt, mirror_table, relearn


@pytest.fixture(scope="module")
def source():
    cfg = preset("paper")
    return train(cfg, 0, max_episodes=6000).q


def test_scenarios_match_spec_section_6():
    t3 = scenario_config(preset("paper"), "T3").camera
    assert float(t3.floor_radius(240.0)) == pytest.approx(5.0, abs=1e-3)  # rim sees 5.0 m
    t5 = scenario_config(preset("paper"), "T5")
    assert t5.camera == t3 and t5.robot.linear_gain == 0.7 and t5.robot.angular_gain == 1.3 and t5.robot.noise
    t6 = scenario_config(preset("paper"), "T6").camera
    assert t6.mirrored and t6.height_m == 2.0
    assert set(SCENARIOS) == {"first", "T1", "T2", "T3", "T4", "T5", "T6"}
    with pytest.raises(ValueError, match="unknown scenario"):
        scenario_config(preset("paper"), "T9")


def test_mirror_table_is_an_involution_and_exact_on_a_flipped_camera(source):
    cfg = preset("paper")
    assert np.array_equal(mirror_table(mirror_table(source, cfg), cfg), source)
    plain, flipped = scenario_config(cfg, "T1"), scenario_config(cfg, "T6")
    assert evaluate(source, plain, 1000).success_rate > 0.5
    assert evaluate(source, flipped, 1000).success_rate < 0.2  # the copy as it is fails
    # The flip is an exact symmetry: the flipped camera sees the same floor situation as the mirror
    # image of the plain camera's view, and the mirrored table drives it as the source drives the
    # plain camera, test start for test start (up to rounding on a class boundary).
    Pp, Pf = K.env_params(plain), K.env_params(flipped)
    q_mirror = mirror_table(source, cfg)
    rng, start = np.empty(1, dtype=np.uint64), np.empty(5)
    buf_p, buf_f = np.empty((cfg.reward.max_steps + 2, 4)), np.empty((cfg.reward.max_steps + 2, 4))
    same = successes = 0
    for i in range(300):
        K.episode_rng(TEST_SEED, i, rng)
        assert K.sample_start_as(Pp, rng, -1, -1, -1, -1, 20000, K.HEADING_FLOOR, start) >= 0
        u, v, hd = K.observe(start[0], start[1], start[2], start[3], start[4], Pp)[:3]
        x, y, psi = K.unproject(2 * Pf.cx - u, v, K.wrap(math.pi - hd), Pf)  # the flipped view of that start
        n_p, out_p = K.greedy_path(source, Pp, start[0], start[1], start[2], start[3], start[4], K.new_rng(i), buf_p)
        n_f, out_f = K.greedy_path(q_mirror, Pf, x, y, psi, 2 * Pf.cx - start[3], start[4], K.new_rng(i), buf_f)
        same += (n_p, out_p) == (n_f, out_f)
        successes += out_p == K.SUCCESS
    assert same >= 297 and successes > 150


def test_adoption_copy_mirror_or_zero(source):
    cfg = preset("short-relearn")
    assert adopt(source, scenario_config(cfg, "T1")).choice == "copy"
    ad = adopt(source, scenario_config(cfg, "T6"))
    assert ad.choice == "mirrored" and ad.probe_episodes == 2 * cfg.adopt.probe_tests
    junk = np.random.default_rng(0).normal(size=source.shape)
    assert adopt(junk, scenario_config(cfg, "T1")).choice == "zero"


def test_relearning_keeps_the_best_and_never_ends_below_the_copy(source):
    cfg = scenario_config(preset("short-relearn"), "T3")
    res = relearn(source, cfg, 0)
    assert res.adoption.choice == "copy"
    kept = evaluate(res.train.q, cfg, 2000).success_rate
    assert kept >= res.jumpstart - 0.005
    assert res.train.curve[0].episode == res.adoption.probe_episodes  # curves count the probes
    assert res.episodes_total == res.train.episodes + res.adoption.probe_episodes


def test_zero_fallback_learns_from_scratch():
    cfg = replace(scenario_config(preset("short-relearn"), "T1"),
                  adopt=replace(preset("short-relearn").adopt, probe_tests=20))
    zero_cfg = replace(scenario_config(preset("paper"), "T1"), lem=replace(preset("paper").lem, delta_t=1, cap_factor=1))
    junk = np.full((cfg.state.n_states, cfg.actions.n), -5.0)
    junk[:, 0] = 1.0  # always the slowest hard turn: never reaches a target
    res = relearn(junk, cfg, 0, zero_cfg=zero_cfg)
    assert res.adoption.choice == "zero" and res.train.missions_run > 700
