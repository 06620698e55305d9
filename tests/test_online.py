"""Online learning: image-space state and reward against the kernel (agent.image_state), the
one-decision learner (agent.learner) and the live episode step (agent.episode) against
kernel.sarsa_episode (same Q-table bit for bit), the rim turn, and LEM by target choice
(agent.practice)."""
import math
from dataclasses import replace

import numpy as np
import pytest

from agent import kernel as K
from agent.config import preset
from agent.episode import Episode, RimTurn, TurnSense, rim_turn_action
from agent.image_state import ABANDONED, OCCLUDED, RUNNING, classify_lost, observe_image, step_outcome
from agent.learner import OnlineLearner
from agent.online import OnlineConfig, live_learning
from agent.settings import agent_config_from_dict
from agent.practice import PracticeChooser
from worldmodel.camera import CameraConfig

STATUS = {K.RUNNING: "running", K.SUCCESS: "success", K.LEFT_VIEW: "left_view", K.HIT_TRIPOD: "hit_tripod"}


def _angle_close(a, b, tol=1e-9):
    return abs(math.remainder(a - b, 2.0 * math.pi)) < tol


def _random_starts(P, n, seed, missions=(-1, 1, 2)):
    """(x, y, psi, tu, tv, s) from the kernel's own start sampler: the test distribution and near
    targets (D4, D8 missions) so that successes occur."""
    rng = K.new_rng(seed)
    out = []
    start = np.empty(5)
    for i in range(n):
        want_d = missions[i % len(missions)]
        s = K.sample_start(P, rng, want_d, -1, -1, -1, 20000, start)
        assert s >= 0
        out.append((*start, s))
    return out


# --- configuration -------------------------------------------------------------------------------
@pytest.mark.parametrize("section,key,value", [
    ("sarsa", "alpha", 0.0), ("sarsa", "alpha", 1.5), ("online", "epsilon_practice", -0.1),
    ("online", "epsilon_route", 2.0), ("online", "curriculum", "hardest-first"), ("lem", "delta_t", 0),
    ("lem", "cap_factor", 0), ("online", "lost_margin_px", -1.0), ("online", "occlusion_frames", 0),
    ("online", "practice_tries", 0), ("online", "success_window", 0), ("lem", "delta_t", 2.5),
    ("online", "learn", "yes"), ("online", "rim_turn_band_px", -1.0), ("online", "rim_turn_band_px", math.inf),
    ("online", "rim_turn_until_deg", 181.0), ("online", "rim_turn_max_steps", 0),
    ("online", "turn_sense_evidence_rad", 0.0), ("online", "rim_turn_band_px", True),
])
def test_config_validation_names_the_key(section, key, value):
    with pytest.raises(ValueError, match=rf"a\.toml: {section}\.{key}:"):
        agent_config_from_dict({section: {key: value}}, source="a.toml")


def test_config_defaults_and_the_live_learning_constants():
    c = OnlineConfig()
    assert (c.learn, c.epsilon_practice, c.epsilon_route, c.curriculum,
            c.lost_margin_px, c.occlusion_frames, c.practice_tries, c.success_window) == \
        (True, 0.05, 0.0, "distance", 30.0, 5, 200, 50)
    # online learning uses the agent's [sarsa] and [lem]: the preset's, with a gentler step and short missions
    a = agent_config_from_dict({})
    assert (a.learning.sarsa.alpha, a.learning.lem.delta_t, a.learning.lem.cap_factor) == (0.1, 3, 10)
    assert a.learning.sarsa.gamma == preset("paper").sarsa.gamma
    a = agent_config_from_dict({"agent": {"preset": "tuned"}, "sarsa": {"alpha": 1}, "online": {"curriculum": "first"}})
    assert (a.learning.sarsa.alpha, a.learning.sarsa.lam, a.online.curriculum) == (1.0, preset("tuned").sarsa.lam, "first")
    with pytest.raises(ValueError, match=r"online\.bogus: unknown key"):
        agent_config_from_dict({"online": {"bogus": 1}})


# --- the state from image quantities ----------------------------------------------------------------
@pytest.mark.parametrize("camera", [CameraConfig(), CameraConfig(height_m=2.4),
                                    CameraConfig(height_m=2.2, xi=0.6, g_px=262.92),
                                    CameraConfig(height_m=2.0, mirrored=True)])
def test_observe_image_matches_kernel(camera):
    cfg = replace(preset("paper"), camera=camera)
    P = K.env_params(cfg)
    st = cfg.state
    rng = np.random.default_rng(11)
    n = 3000
    rho = np.sqrt(rng.uniform(camera.blind_floor_radius_m ** 2, camera.rim_floor_radius_m ** 2, n))
    az = rng.uniform(-math.pi, math.pi, n)
    x, y, psi = rho * np.cos(az), rho * np.sin(az), rng.uniform(-math.pi, math.pi, n)
    u_all, v_all, hd_all = camera.project(x, y, psi)  # simworld's vectorised camera model
    rt = np.sqrt(rng.uniform(40.5 ** 2, 239.5 ** 2, n))
    at = rng.uniform(-math.pi, math.pi, n)
    tu_all, tv_all = 320 + rt * np.cos(at), 240 + rt * np.sin(at)
    for i in range(n):
        tu, tv = float(tu_all[i]), float(tv_all[i])
        u, v, hd, r, d, theta, phi = K.observe(x[i], y[i], psi[i], tu, tv, P)
        assert abs(u - u_all[i]) < 1e-9 and abs(v - v_all[i]) < 1e-9 and _angle_close(hd, hd_all[i])
        obs = observe_image(st, u, v, hd, tu, tv)
        assert abs(obs.d - d) < 1e-9 and abs(obs.r - r) < 1e-9
        assert _angle_close(obs.theta, theta) and _angle_close(obs.phi, phi)
        assert -math.pi <= obs.theta < math.pi and -math.pi <= obs.phi < math.pi
        if st.r_blind_px < r < st.r_rim_px:
            assert obs.state == K.state_index(d, r, math.hypot(tu - 320, tv - 240), theta, phi, P)
        else:
            assert obs.state == st.lost_index


def test_observe_image_refuses_a_target_next_to_the_tripod():
    with pytest.raises(ValueError, match="no target may be"):
        observe_image(preset("paper").state, 400.0, 240.0, 0.0, 330.0, 250.0)


# --- reward and termination from image quantities ----------------------------------------------------
@pytest.mark.parametrize("cfg", [preset("paper"), preset("tuned"),
                                 preset("paper").with_camera(height_m=2.0, mirrored=True)],
                         ids=["paper", "tuned", "mirrored"])
def test_step_outcome_matches_env_step(cfg):
    P = K.env_params(cfg)
    st = cfg.state
    pick = np.random.default_rng(5)
    seen = {}
    arc_hits = 0  # the step's arc crossed the tripod though its end point is visible
    rng = K.new_rng(99)
    for x, y, psi, tu, tv, s in _random_starts(P, 6000, seed=21):
        pose = np.array([x, y, psi])
        a = int(pick.integers(cfg.actions.n))
        status, r, s2 = K.env_step(pose, a, tu, tv, P, rng)
        u, v, hd, r_img = K.observe(pose[0], pose[1], pose[2], tu, tv, P)[:4]
        if status in (K.LEFT_VIEW, K.HIT_TRIPOD):
            # The robot is gone (or stuck at the tripod): the detector reports it unseen.
            arc_hits += status == K.HIT_TRIPOD and st.r_blind_px < r_img < st.r_rim_px
            got = step_outcome(cfg, a, None, "rim" if status == K.LEFT_VIEW else "tripod")
        else:
            obs = observe_image(st, u, v, hd, tu, tv)
            assert obs.state == s2
            got = step_outcome(cfg, a, obs)
        assert got == (STATUS[status], r), (status, r, got)
        seen[STATUS[status]] = seen.get(STATUS[status], 0) + 1
    assert set(seen) == set(STATUS.values()), seen  # every status was exercised
    assert seen["success"] > 50 and seen["running"] > 1000
    assert arc_hits < seen["hit_tripod"]  # (a real robot stops at the tripod: it is reported lost)


def test_step_outcome_edges_and_lost_kinds():
    cfg = live_learning(preset("paper"))
    st = cfg.state
    far = observe_image(st, 320 + 150, 240, 0.0, 320 + 60, 240)  # heading away from the target
    status, r = step_outcome(cfg, 0, far)  # slowest speed at D60: level 1 vs wanted 3
    assert status == RUNNING and r == pytest.approx(0.25 * ((1 - 2 / 2) + (1 - 2 * math.pi / math.pi)))
    assert step_outcome(cfg, 0, None, "occluded") == (OCCLUDED, 0.0)
    assert step_outcome(cfg, 0, None, "rim") == ("left_view", -60.0)
    assert step_outcome(cfg, 0, None, "tripod") == ("hit_tripod", -60.0)
    assert step_outcome(cfg, 0, observe_image(st, 320 + 240, 240, 0.0, 400, 240))[0] == "left_view"
    assert step_outcome(cfg, 0, observe_image(st, 325, 240, 0.0, 400, 240))[0] == "hit_tripod"
    with pytest.raises(ValueError, match="lost_near"):
        step_outcome(cfg, 0, None, None)
    assert classify_lost(st, 225.0, 20.0) == "rim"
    assert classify_lost(st, 25.0, 20.0) == "tripod"
    assert classify_lost(st, 120.0, 20.0) == "occluded"


def test_lost_classification_from_last_seen_radius_agrees_with_the_world():
    """How often 'last seen near the rim/tripod' names the kernel's failure correctly (default margin)."""
    cfg = live_learning(preset("paper"))
    P, st = K.env_params(cfg), cfg.state
    rng, pick = K.new_rng(3), np.random.default_rng(0)
    start = np.empty(5)
    right = {"left_view": 0, "hit_tripod": 0}
    total = {"left_view": 0, "hit_tripod": 0}
    for i in range(12000):
        K.sample_start(P, rng, -1, [0, 4][i % 2], -1, -1, 20000, start)  # Z1 or Z5 starts
        pose = start[:3].copy()
        r0 = K.observe(pose[0], pose[1], pose[2], start[3], start[4], P)[3]
        status, _, _ = K.env_step(pose, int(pick.integers(15)), start[3], start[4], P, rng)
        if status in (K.LEFT_VIEW, K.HIT_TRIPOD):
            name = STATUS[status]
            total[name] += 1
            right[name] += classify_lost(st, r0, OnlineConfig().lost_margin_px) == {"left_view": "rim",
                                                                                     "hit_tripod": "tripod"}[name]
    assert total["left_view"] > 100 and total["hit_tripod"] > 100
    assert right["left_view"] == total["left_view"]  # one step moves a robot a few px near the rim
    assert right["hit_tripod"] >= 0.85 * total["hit_tripod"]  # fast steps from r > 30 px can hit it


# --- the learner against the kernel ---------------------------------------------------------------------
def _variants():
    base = preset("paper")
    return {
        "paper": base,
        "mirror-lam0.5": replace(base, sarsa=replace(base.sarsa, lam=0.5, mirror_sharing=True)),
        "singh-sutton-cutoff0": replace(base, sarsa=replace(base.sarsa, traces="singh-sutton", lam=0.9,
                                                            trace_cutoff=0.0),
                                        reward=replace(base.reward, max_steps=30)),
        "noise-T5": replace(base.with_camera(height_m=2.2, xi=0.6, g_px=262.92),
                            robot=replace(base.robot, linear_gain=0.7, angular_gain=1.3, noise=True),
                            reward=replace(base.reward, max_steps=25)),
        "tuned-mirrored": preset("tuned").with_camera(mirrored=True),
    }


def _kernel_run(cfg, q0, starts, eps, alpha, seed):
    P = K.env_params(cfg)
    L = K.learn_params(cfg)._replace(alpha=alpha)
    Q = q0.copy()
    rng = K.new_rng(seed)
    n_buf = 4 * cfg.reward.max_steps + 2
    tr = np.zeros(n_buf, np.int64), np.zeros(n_buf, np.int64), np.zeros(n_buf)
    outcomes = []
    for x, y, psi, tu, tv, s in starts:
        pose = np.array([x, y, psi])
        outcome, steps, ret = K.sarsa_episode(Q, pose, tu, tv, s, P, L, eps, rng, *tr)
        outcomes.append((K.OUTCOME_NAMES[outcome], steps, ret))
    return Q, outcomes


@pytest.mark.parametrize("name", list(_variants()))
@pytest.mark.parametrize("zero_start", [True, False])
def test_learner_reproduces_sarsa_episode_bit_for_bit(name, zero_start):
    """Same start table, same starts, same seed: stepping OnlineLearner through kernel.env_step
    (passing it the learner's own stream, as the kernel passes its stream to env_step) gives the
    kernel's Q-table exactly, and the same outcomes, steps and returns."""
    cfg = _variants()[name]
    P = K.env_params(cfg)
    shape = (cfg.state.n_states, cfg.actions.n)
    q0 = np.zeros(shape) if zero_start else np.random.default_rng(1).normal(0.0, 1.0, shape)
    starts = _random_starts(P, 60, seed=7)
    cfg = replace(cfg, sarsa=replace(cfg.sarsa, alpha=0.3))
    online = OnlineConfig(epsilon_practice=0.2)
    q_kernel, outcomes = _kernel_run(cfg, q0, starts, 0.2, 0.3, seed=1234)
    learner = OnlineLearner(q0, cfg, online, seed=1234)
    got = []
    for x, y, psi, tu, tv, s in starts:
        pose = np.array([x, y, psi])
        a = learner.begin(s, explore=True)
        for t in range(cfg.reward.max_steps):
            status, r, s2 = K.env_step(pose, a, tu, tv, P, learner.rng)
            if status == K.RUNNING:
                a = learner.step(r, s2, explore=True)
                if t == cfg.reward.max_steps - 1:
                    res = learner.end(0.0, terminal=False, outcome="timeout")
            else:
                res = learner.end(r, terminal=True, outcome=K.OUTCOME_NAMES[status])
                break
        got.append((res.outcome, res.steps, res.ret))
    assert np.array_equal(learner.q, q_kernel)
    assert not np.array_equal(q_kernel, q0)
    assert [(o, n) for o, n, _ in got] == [(o, n) for o, n, _ in outcomes]
    assert np.allclose([g[2] for g in got], [o[2] for o in outcomes], rtol=0, atol=1e-9)
    assert learner.episodes == len(starts)
    assert learner.successes == sum(o == "success" for o, _, _ in outcomes)


@pytest.mark.parametrize("name", ["paper", "noise-T5", "tuned-mirrored"])
def test_image_pipeline_reproduces_sarsa_episode(name):
    """The whole online path: pixel detections -> observe_image -> step_outcome -> Episode (the live
    episode step the controller runs) -> OnlineLearner, fed by the kernel's world, gives
    kernel.sarsa_episode's table bit for bit."""
    cfg = _variants()[name]
    P = K.env_params(cfg)
    st = cfg.state
    shape = (st.n_states, cfg.actions.n)
    q0 = np.random.default_rng(2).normal(0.0, 1.0, shape)
    starts = _random_starts(P, 60, seed=8)
    cfg = replace(cfg, sarsa=replace(cfg.sarsa, alpha=0.2))
    online = OnlineConfig(epsilon_practice=0.1)
    q_kernel, outcomes = _kernel_run(cfg, q0, starts, 0.1, 0.2, seed=77)
    learner = OnlineLearner(q0, cfg, online, seed=77)
    got = []
    for x, y, psi, tu, tv, s in starts:
        pose = np.array([x, y, psi])
        ep = Episode(learner, "practice", (tu, tv), explore=True)
        dec = ep.feed(ep.observe(*K.observe(x, y, psi, tu, tv, P)[:3]))
        assert dec.status == "started" and learner.in_episode
        while True:
            status, r, _ = K.env_step(pose, dec.action, tu, tv, P, learner.rng)
            if status in (K.LEFT_VIEW, K.HIT_TRIPOD):
                dec = ep.feed(None, lost_near="rim" if status == K.LEFT_VIEW else "tripod")
            else:
                dec = ep.feed(ep.observe(*K.observe(pose[0], pose[1], pose[2], tu, tv, P)[:3]))
            assert dec.reward == r
            if dec.done:
                break
        got.append((dec.result.outcome, dec.result.steps))
    assert np.array_equal(learner.q, q_kernel)
    assert got == [(o, n) for o, n, _ in outcomes]


def test_learning_off_never_changes_the_table_and_counts():
    cfg = live_learning(preset("paper"))
    q0 = np.random.default_rng(3).normal(size=(cfg.state.n_states, cfg.actions.n))
    learner = OnlineLearner(q0, cfg, OnlineConfig(learn=False, epsilon_practice=0.5), seed=1)
    P = K.env_params(cfg)
    for x, y, psi, tu, tv, s in _random_starts(P, 20, seed=3):
        pose = np.array([x, y, psi])
        a = learner.begin(s)
        for _ in range(cfg.reward.max_steps):
            status, r, s2 = K.env_step(pose, a, tu, tv, P, learner.rng)
            if status != K.RUNNING:
                learner.end(r, terminal=True)
                break
            a = learner.step(r, s2)
        else:
            learner.end(0.0, terminal=False, outcome="timeout")
    assert np.array_equal(learner.q, q0) and learner.updates == 0
    assert learner.episodes == 20 and learner.steps > 20 and learner.last_td != 0.0
    q0[0, 0] = 123.0  # the learner holds its own copy
    assert learner.q[0, 0] != 123.0


def test_abandoned_episode_makes_no_terminal_update_and_drops_traces():
    cfg = live_learning(preset("paper"))
    st = cfg.state
    q0 = np.zeros((st.n_states, cfg.actions.n))
    learner = OnlineLearner(q0, replace(cfg, sarsa=replace(cfg.sarsa, alpha=0.5)), OnlineConfig(epsilon_practice=0.0), seed=0)
    s0, s1, s2 = st.per_d + 10, st.per_d + 500, 3 * st.per_d + 7
    a0 = learner.begin(s0)
    a1 = learner.step(1.0, s1)  # delta = 1: Q(s0, a0) = 0.5
    assert learner.q[s0, a0] == 0.5
    before = learner.q.copy()
    res = learner.end(-60.0, terminal=False, outcome=ABANDONED)
    assert np.array_equal(learner.q, before)  # no terminal update
    assert res.outcome == ABANDONED and learner.abandoned == 1 and learner.stats()["window"] == 0
    b0 = learner.begin(s2)
    learner.step(2.0, s1)
    changed = np.argwhere(learner.q != before)
    assert changed.tolist() == [[s2, b0]]  # the old (s0, a0), (s1, a1) traces are gone
    assert learner.q[s2, b0] == 1.0 and learner.q[s1, a1] == 0.0


def test_learner_guards_and_success_window():
    cfg = live_learning(preset("paper"))
    st = cfg.state
    learner = OnlineLearner(np.zeros((st.n_states, 15)), cfg, OnlineConfig(success_window=4), seed=0)
    with pytest.raises(ValueError, match="shape"):
        OnlineLearner(np.zeros((10, 15)), cfg)
    with pytest.raises(RuntimeError):
        learner.step(0.0, st.per_d)
    with pytest.raises(ValueError, match="non-terminal"):
        learner.begin(3)  # a D0 (goal) row
    for outcome_r in (10.0, -60.0, 10.0, 10.0, 10.0, 10.0):
        learner.begin(st.per_d + 1)
        learner.end(outcome_r, terminal=True)
    assert learner.successes == 5 and learner.success_rate == 1.0  # the window holds the last 4
    learner.begin(st.per_d + 1)
    with pytest.raises(RuntimeError):
        learner.begin(st.per_d + 1)
    with pytest.raises(RuntimeError):
        learner.replace_table(np.zeros((st.n_states, 15)))


def _fed(ep, pose):
    return ep.feed(None if pose is None else ep.observe(*pose))


def test_episode_occlusion_waits_then_abandons():
    """The occlusion rule (agent.episode): unseen away from the rim and the tripod, the robot is
    held; the episode is abandoned on the occlusion_frames-th such decision in a row."""
    cfg = live_learning(preset("paper"))
    online = OnlineConfig(occlusion_frames=3)
    learner = OnlineLearner(np.zeros((cfg.state.n_states, 15)), cfg, online, seed=0)
    ep = Episode(learner, "practice", (400.0, 240.0))
    assert _fed(ep, None).status == "waiting"
    d = _fed(ep, (320 + 120.0, 240.0, math.pi))
    assert d.status == "started" and d.action is not None
    d = _fed(ep, (320 + 118.0, 240.0, math.pi))
    assert d.status == RUNNING and d.action is not None
    steps = learner.steps
    assert _fed(ep, None).status == OCCLUDED  # lost at r = 118 px: neither rim nor tripod
    assert _fed(ep, None).status == OCCLUDED
    d = _fed(ep, (320 + 116.0, 240.0, math.pi))  # back: the transition spans the gap
    assert d.status == RUNNING and learner.steps == steps + 1
    for _ in range(2):
        assert _fed(ep, None).status == OCCLUDED
    d = _fed(ep, None)
    assert d.done and d.status == ABANDONED and d.result.outcome == ABANDONED and not learner.in_episode
    # lost at the rim: a terminal failure
    ep = Episode(learner, "practice", (400.0, 240.0))
    _fed(ep, (320 + 225.0, 240.0, 0.0))
    d = _fed(ep, None)
    assert d.done and d.status == "left_view" and d.reward == -60.0
    with pytest.raises(ValueError, match="targets lie in"):
        Episode(learner, "practice", (330.0, 240.0))


# --- LEM online ------------------------------------------------------------------------------------------
def _robots(n, seed):
    rng = np.random.default_rng(seed)
    r = np.sqrt(rng.uniform(12 ** 2, 238 ** 2, n))
    a = rng.uniform(-math.pi, math.pi, n)
    return [(320 + r[i] * math.cos(a[i]), 240 + r[i] * math.sin(a[i]), rng.uniform(-math.pi, math.pi))
            for i in range(n)]


def test_distance_targets_land_in_the_current_mission():
    cfg = live_learning(preset("paper"))
    st = cfg.state
    chooser = PracticeChooser(cfg, OnlineConfig(), seed=1)
    q = np.zeros((st.n_states, 15))
    assert [m.d for m in chooser.missions] == list(range(1, 8))
    for k in range(len(chooser.missions)):
        chooser.finished[:k] = ["shift"] * k  # make mission k the current one
        hits = 0
        for u, v, hd in _robots(80, seed=k):
            got = chooser.choose(u, v, hd, q)
            if got is None:
                continue
            tu, tv, idx = got
            assert idx == k
            obs = observe_image(st, u, v, hd, tu, tv)
            m = chooser.missions[k]
            assert m.lo <= obs.state < m.hi and st.d_class(obs.d) == m.d
            assert 40 < obs.r_target < 240 and obs.d > 4
            hits += 1
        assert hits >= 60, (k, hits)  # the far missions need the robot not too central


def test_first_curriculum_targets_match_zone_and_mission():
    cfg = live_learning(preset("paper"))
    st = cfg.state
    chooser = PracticeChooser(cfg, OnlineConfig(curriculum="first"), seed=2)
    assert len(chooser.missions) + chooser.skipped == 1120 and chooser.skipped == 312
    q = np.zeros((st.n_states, 15))
    rng = np.random.default_rng(0)
    chosen = first = 0
    for u, v, hd in _robots(150, seed=9):
        # jump around the curriculum so that many missions are exercised
        chooser.finished = [None] * len(chooser.missions)
        cut = int(rng.integers(0, len(chooser.missions)))
        chooser.finished[:cut] = ["cap"] * cut
        got = chooser.choose(u, v, hd, q)
        zone = st.zone(math.hypot(u - 320, v - 240))
        if got is None:
            continue
        tu, tv, k = got
        obs = observe_image(st, u, v, hd, tu, tv)
        if k < 0:
            assert not chooser.candidates(zone)
            continue
        m = chooser.missions[k]
        assert m.zr == zone and m.lo <= obs.state < m.hi and k in chooser.candidates(zone)
        chosen += 1
        first += k == chooser.candidates(zone)[0]  # later ones only when the first cannot be set up
    assert chosen >= 100 and first >= 30, (chosen, first)
    assert chooser.state()["missions_total"] == 808


def test_curriculum_shifts_on_a_plateau_not_before_delta_t():
    cfg = live_learning(preset("paper"))
    st = cfg.state
    cfg = replace(cfg, lem=replace(cfg.lem, delta_t=3, cap_factor=10))
    chooser = PracticeChooser(cfg, OnlineConfig(), seed=0)
    q = np.ones((st.n_states, 15))  # V_k = 960, constant: a plateau
    u, v, hd = 320 + 120.0, 240.0, 0.5
    for t in range(1, 3):
        _, _, k = chooser.choose(u, v, hd, q)
        assert k == 0 and chooser.episode_done(k, q) is None  # t < delta_t: never
    _, _, k = chooser.choose(u, v, hd, q)
    assert chooser.episode_done(k, q) == "shift" and chooser.episodes_in[0] == 3
    _, _, k = chooser.choose(u, v, hd, q)
    assert k == 1 and chooser.state()["name"] == "D8" and chooser.state()["missions_done"] == 1


def test_curriculum_cap_on_a_growing_value():
    cfg = live_learning(preset("paper"))
    st = cfg.state
    cfg = replace(cfg, lem=replace(cfg.lem, delta_t=3, cap_factor=4))
    chooser = PracticeChooser(cfg, OnlineConfig(), seed=0)
    q = np.ones((st.n_states, 15))
    m = chooser.missions[0]
    u, v, hd = 320 + 120.0, 240.0, 0.5
    results = []
    for _ in range(12):
        _, _, k = chooser.choose(u, v, hd, q)
        q[m.lo:m.hi] *= 1.5  # V_k keeps growing by 50% per episode: eq. (3) never holds
        results.append(chooser.episode_done(k, q))
    assert results == [None] * 11 + ["cap"] and chooser.finished[0] == "cap"
    assert len(chooser.history[0]) == 13  # V_k(0) .. V_k(12)


def test_zero_table_never_plateaus_by_eq3_and_done_means_free_targets():
    cfg = live_learning(preset("paper"))
    st = cfg.state
    chooser = PracticeChooser(replace(cfg, lem=replace(cfg.lem, delta_t=1, cap_factor=2)), OnlineConfig(), seed=4)
    q = np.zeros((st.n_states, 15))
    u, v, hd = 320 + 100.0, 240.0 + 30, -1.0
    ends = []
    while not chooser.done:
        _, _, k = chooser.choose(u, v, hd, q)
        ends.append(chooser.episode_done(k, q))
    assert [e for e in ends if e] == ["cap"] * 7  # |0 - 0| < 0 is false: only the safeguard ends them
    for _ in range(50):
        tu, tv, k = chooser.choose(u, v, hd, q)
        obs = observe_image(st, u, v, hd, tu, tv)
        assert k == -1 and obs.d > 4 and 40 < obs.r_target < 240
        chooser.episode_done(k, q)
    assert chooser.state()["free_episodes"] == 50 and chooser.state()["name"] == "free"


def test_choose_none_outside_ring_and_when_nothing_fits():
    cfg = live_learning(preset("paper"))
    st = cfg.state
    q = np.zeros((st.n_states, 15))
    chooser = PracticeChooser(cfg, OnlineConfig(), seed=0)
    assert chooser.choose(322.0, 241.0, 0.0, q) is None  # in the blind disc
    assert chooser.choose(320 + 250.0, 240.0, 0.0, q) is None  # outside the rim
    # "first": the robot at r = 100.5 px (Z3) and only D240 missions with a target in Z2 left for
    # Z3: no target of Z2 (r <= 100 px) lies more than 200.5 px away
    first = PracticeChooser(cfg, OnlineConfig(curriculum="first"), seed=0)
    left = [k for k, m in enumerate(first.missions) if m.zr == 2 and m.d == 7 and m.zt == 0]
    assert left
    first.finished = ["cap" if k not in left else None for k in range(len(first.missions))]
    assert first.choose(320 + 100.5, 240.0, 0.0, q) is None
    # ... while from r = 150 px (Z3 too) such targets exist
    got = first.choose(320 + 150.0, 240.0, 0.0, q)
    assert got is not None and got[2] in left
    # a robot in a zone with no mission left gets a free target while the curriculum goes on
    got = first.choose(320 + 50.0, 240.0, 0.0, q)
    assert got is not None and got[2] == -1 and not first.done
    none = PracticeChooser(cfg, OnlineConfig(curriculum="none"), seed=0)
    assert none.done and none.choose(320 + 15.0, 240.0, 0.0, q)[2] == -1


def test_outer_practice_targets_and_avoided_sides():
    """Free targets: outer_fraction of them in the outermost zone; with known gates, the share
    that obeys ``avoid`` keeps away from the gates' azimuths."""
    cfg = live_learning(preset("paper"))
    st = cfg.state
    q = np.zeros((st.n_states, cfg.actions.n))
    online = OnlineConfig(curriculum="none", outer_fraction=1.0, explore_fraction=1.0)
    ch = PracticeChooser(cfg, online, seed=3)
    radii, azimuths = [], []
    for _ in range(300):
        tu, tv, k = ch.choose(320.0, 240.0 + 100.0, 0.3, q, avoid=(0.0,))
        assert k == -1
        radii.append(math.hypot(tu - 320.0, tv - 240.0))
        azimuths.append(math.atan2(tv - 240.0, tu - 320.0))
    assert min(radii) > st.zone_edges_px[-2] and max(radii) < st.r_rim_px
    assert min(abs(a) for a in azimuths) >= online.avoid_half_width_rad
    plain = PracticeChooser(cfg, OnlineConfig(curriculum="none"), seed=3)
    r_plain = [math.hypot(t[0] - 320.0, t[1] - 240.0) for t in
               (plain.choose(320.0, 340.0, 0.3, q) for _ in range(300))]
    inner = sum(r <= st.zone_edges_px[-2] for r in r_plain)
    assert inner > 150  # the test distribution: most of the target area lies inside Z5
    half = PracticeChooser(cfg, OnlineConfig(curriculum="none", outer_fraction=0.5), seed=4)
    r_half = [math.hypot(t[0] - 320.0, t[1] - 240.0) for t in (half.choose(320.0, 340.0, 0.3, q) for _ in range(400))]
    share = sum(r > st.zone_edges_px[-2] for r in r_half) / len(r_half)
    plain_share = 1 - inner / len(r_plain)
    assert share > plain_share + 0.25


@pytest.mark.parametrize("key, value", [("outer_fraction", 1.5), ("explore_fraction", -0.1),
                                        ("avoid_half_width_rad", 4.0), ("outer_fraction", True)])
def test_exploration_settings_validated(key, value):
    with pytest.raises(ValueError, match=f"online.{key}"):
        OnlineConfig(**{key: value})


# --- the rim turn before an episode (a takeover at the rim) ------------------------------------------
def test_the_rim_turn_applies_only_at_the_rim_heading_out_and_turns_inwards_slowly():
    cfg, on = live_learning(preset("paper")), OnlineConfig()  # band 30 px (Z5), until |phi| >= 90 deg
    slow_left, slow_right = cfg.actions.pair(4), cfg.actions.pair(0)
    assert slow_left == (0.08, math.radians(60.0)) and slow_right == (0.08, math.radians(-60.0))
    assert rim_turn_action(cfg, on, 235.0, 0.3) == 4  # heading out, left of the radial: turn left (phi grows)
    assert rim_turn_action(cfg, on, 235.0, -0.3) == 0  # right of it: turn right
    assert rim_turn_action(cfg, on, 235.0, 0.3, turn_sign=-1) == 0  # a mirrored image turns the other way
    assert rim_turn_action(cfg, on, 210.0, 0.0) == 4  # the band's inner edge
    assert rim_turn_action(cfg, on, 209.9, 0.0) is None  # inside the band: the policy drives
    assert rim_turn_action(cfg, on, 235.0, math.radians(90.0)) is None  # already heading along the rim or in
    assert rim_turn_action(cfg, on, 235.0, math.radians(-170.0)) is None
    assert rim_turn_action(cfg, replace(on, rim_turn_band_px=0.0), 239.0, 0.0) is None  # switched off
    # from the action set, not from fixed indices
    other = replace(cfg, actions=replace(cfg.actions, v_mps=(0.3, 0.05), w_deg_s=(45.0, -20.0, 0.0)))
    assert other.actions.pair(rim_turn_action(other, on, 235.0, 0.2)) == (0.05, math.radians(45.0))
    assert other.actions.pair(rim_turn_action(other, on, 235.0, -0.2)) == (0.05, math.radians(-20.0))


def test_a_rim_turn_makes_the_heading_point_inwards_within_its_step_budget():
    """Driven by the kernel's own unicycle step: from any outward heading at the rim, at most
    rim_turn_max_steps turns bring |phi| to 90 deg or more, and the robot stays in view."""
    cfg, on = live_learning(preset("paper")), OnlineConfig()
    P = K.env_params(cfg)
    rng = K.new_rng(3)
    for phi0 in np.linspace(-1.5, 1.5, 13):
        u, v, hd = 320.0 + 232.0, 240.0, float(phi0)  # on the +u axis: the outward radial is 0
        x, y, psi = K.unproject(u, v, hd, P)
        pose = np.array([x, y, psi])
        for step in range(on.rim_turn_max_steps + 1):
            o = observe_image(cfg.state, *K.observe(pose[0], pose[1], pose[2], 400.0, 240.0, P)[:3], 400.0, 240.0)
            a = rim_turn_action(cfg, on, o.r, o.phi)
            if a is None:
                break
            assert step < on.rim_turn_max_steps, f"phi0 {phi0:.2f}: still turning after {step} steps"
            status = K.env_step(pose, a, 400.0, 240.0, P, rng)[0]
            assert status == K.RUNNING, f"phi0 {phi0:.2f}: the turn itself lost the robot ({status})"
        assert abs(o.phi) >= math.radians(on.rim_turn_until_deg) or o.r < cfg.state.r_rim_px - on.rim_turn_band_px


def test_the_policy_loses_far_fewer_robots_from_the_rim_with_the_turn_first():
    """bench.rim_turn's comparison, small and seeded: 150 starts 230-240 px from the centre heading
    out. The greedy trained policy alone loses many; with the turn first it loses at most a third
    as many. Turning the wrong way (a wrong turn_sign, as before TurnSense has learnt a mirrored
    image) loses more than the right way, but, since the turn keeps its direction and so still
    comes round, fewer than no turn (measured: 66, 12 and 34 of 150)."""
    import gymnasium

    import agent.gym_env  # noqa: F401  (registers the environment)
    from agent.policy_file import load_policy
    from bench.rim_turn import episode

    cfg, on = live_learning(preset("paper")), OnlineConfig()
    q = load_policy("docs/first_agent_best.npz", expected_layout=cfg.layout_id).q
    env = gymnasium.make("odvs/VisionAgent-v0", config=cfg).unwrapped
    rng = np.random.default_rng(11)
    starts = []
    for _ in range(150):
        r, az = rng.uniform(230.0, 239.5), rng.uniform(-math.pi, math.pi)
        rt, azt = rng.uniform(60.0, 180.0), rng.uniform(-math.pi, math.pi)
        starts.append({"robot": (320 + r * math.cos(az), 240 + r * math.sin(az), az + rng.uniform(-1.5, 1.5)),
                       "target": (320 + rt * math.cos(azt), 240 + rt * math.sin(azt))})

    def lost(sign):
        turn = None if sign is None else RimTurn(cfg, on)
        return sum(episode(env, q, opt, 1000 + i, turn, sign or 1)[0] == "left_view" for i, opt in enumerate(starts))

    alone, turned, wrong = lost(None), lost(1), lost(-1)
    print(f"\nrim starts lost: policy alone {alone}/150, rim turn first {turned}/150, turning the wrong way {wrong}/150")
    assert alone >= 30
    assert turned * 3 <= alone
    assert turned < wrong < alone


def test_turn_sense_follows_the_evidence_from_its_prior():
    s = TurnSense(prior=1, evidence_rad=1.0)
    w = math.radians(30.0)  # 0.26 rad in a 0.5 s step
    assert s.sign == 1
    for _ in range(3):  # a mirrored image: w > 0 turns the image heading clockwise
        assert s.observe(0.5, 0.25, w, 0.5)
    assert s.sign == 1  # 0.75 rad of evidence: not yet past 1 rad
    assert not s.observe(0.0, 3.0, 0.0, 0.5)  # no jog commanded: no evidence
    assert not s.observe(0.0, math.nan, w, 0.5)
    assert not s.observe(0.0, 0.25, -w, 0.5, w_before=w)  # the step after a reversal (the bridge ramps w)
    assert not s.observe(0.0, 0.25, w, 0.0)
    # a jump no commanded turn can make (a detector glitch, a robot carried): discarded
    assert not s.observe(0.0, 2.5, w, 0.5) and s.discarded == 1
    assert s.observe(3.1, -3.1, -w, 0.5, w_before=-w)  # +0.08 rad across the wrap, signed by w < 0: -0.08
    assert s.observe(0.3, 0.5, -w, 0.5)  # -0.2 more: past -1 rad
    assert s.observations == 5 and s.sign == -1
    assert TurnSense(prior=-1).sign == -1
    with pytest.raises(ValueError, match="prior"):
        TurnSense(prior=0)
    with pytest.raises(ValueError, match="evidence_rad"):
        TurnSense(evidence_rad=0.0)


def test_no_rim_turn_when_the_target_itself_lies_in_the_band():
    """A gate can lie in the outermost zone: heading out towards it is then the way."""
    cfg, on = live_learning(preset("paper")), OnlineConfig()
    assert rim_turn_action(cfg, on, 235.0, 0.0, 1, r_target=150.0) == 4
    assert rim_turn_action(cfg, on, 235.0, 0.0, 1, r_target=215.0) is None


def test_the_rim_turn_keeps_its_first_direction_and_its_step_budget():
    """RimTurn, the sequencing the controller and bench.rim_turn share: one direction for the whole
    turn (its first step's), at most rim_turn_max_steps steps, counted turns, and reset."""
    cfg, on = live_learning(preset("paper")), OnlineConfig()
    turn = RimTurn(cfg, on)
    assert turn.next(235.0, 0.3, 1, 100.0) == 4 and turn.steps == 1 and turn.turns == 1
    assert turn.next(235.0, -0.3, 1, 100.0) == 4  # phi changed sign: still the first direction
    for _ in range(on.rim_turn_max_steps - 2):
        assert turn.next(235.0, 0.3, 1, 100.0) == 4
    assert turn.steps == on.rim_turn_max_steps
    assert turn.next(235.0, 0.3, 1, 100.0) is None  # the budget is spent
    turn.reset()
    assert turn.next(235.0, -0.3, 1, 100.0) == 0 and turn.turns == 2  # a new turn, its own direction
    turn.reset()
    assert turn.next(235.0, math.radians(120.0), 1, 100.0) is None and turn.steps == 0 and turn.turns == 2
