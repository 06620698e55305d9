"""The Gymnasium wrapper of one Vision Agent's world (agent.gym_env): API conformance, seeding,
pickling, fixed starts, termination/truncation, and equality with the trainer's kernel."""
from __future__ import annotations

import math
import pickle
import warnings
from dataclasses import replace

import gymnasium
import numpy as np
import pytest
from gymnasium.utils import seeding
from gymnasium.utils.env_checker import check_env

from agent import gym_env
from agent import kernel as K
from agent.config import preset
from agent.gym_env import VisionAgentEnv

CX, CY = 320.0, 240.0
SLOW_STRAIGHT = 2  # v = 0.08 m/s, w = 0
FAST_STRAIGHT = 12  # v = 0.50 m/s, w = 0
SLOW_SPIN = 0  # v = 0.08 m/s, w = -60 deg/s: a circle of 7.6 cm radius


def rollout(env, seed, actions, episodes):
    """(obs, reward, terminated, truncated, info) of every reset and step, over several episodes."""
    out = []
    k = 0
    for ep in range(episodes):
        obs, info = env.reset(seed=seed if ep == 0 else None)
        out.append(("reset", obs, info))
        while True:
            obs, r, term, trunc, info = env.step(int(actions[k % len(actions)]))
            k += 1
            out.append(("step", obs, r, term, trunc, info))
            if term or trunc:
                break
    return out


def test_registered_and_reimport_is_silent():
    assert gym_env.ENV_ID in gymnasium.registry
    spec = gymnasium.registry[gym_env.ENV_ID]
    assert spec.entry_point == "agent.gym_env:VisionAgentEnv"
    assert spec.max_episode_steps is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_env.register()
    assert gym_env.ENV_ID in gymnasium.registry


def test_check_env_passes_without_user_warnings():
    for mode in (None, "rgb_array"):
        env = gymnasium.make(gym_env.ENV_ID, render_mode=mode)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
        problems = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
        assert problems == []
        env.close()


def test_make_adds_no_time_limit_and_applies_kwargs():
    env = gymnasium.make(gym_env.ENV_ID, height_m=2.4)
    w = env
    while w is not w.unwrapped:
        assert not isinstance(w, gymnasium.wrappers.TimeLimit)
        w = w.env
    base = env.unwrapped
    assert isinstance(base, VisionAgentEnv)
    assert base.config.camera.height_m == 2.4 and base._P.h == 2.4
    assert base.observation_space == gymnasium.spaces.Discrete(7681)
    assert base.action_space == gymnasium.spaces.Discrete(15)
    # The same image start and action move the robot fewer pixels under the higher camera.
    opts = {"robot": (CX + 100.0, CY, math.pi / 2), "target": (CX - 150.0, CY)}
    moved = []
    for e in (env, gymnasium.make(gym_env.ENV_ID)):
        _, i0 = e.reset(seed=0, options=opts)
        _, _, _, _, i1 = e.step(FAST_STRAIGHT)
        moved.append(math.hypot(i1["u"] - i0["u"], i1["v"] - i0["v"]))
    assert moved[0] < moved[1]
    assert moved[1] / moved[0] == pytest.approx(2.4 / 1.8, rel=0.1)


def test_overrides_and_bad_arguments():
    env = VisionAgentEnv(xi=0.6, g_px=262.92, linear_gain=0.7, angular_gain=1.3, noise=True, mirrored=True)
    c = env.config
    assert (c.camera.xi, c.camera.g_px, c.camera.mirrored) == (0.6, 262.92, True)
    assert (c.robot.linear_gain, c.robot.angular_gain, c.robot.noise) == (0.7, 1.3, True)
    cfg = preset("paper").with_camera(height_m=2.0)
    assert VisionAgentEnv(preset="no-such", config=cfg).config.camera.height_m == 2.0
    with pytest.raises(ValueError, match="unknown preset"):
        VisionAgentEnv(preset="no-such")
    with pytest.raises(ValueError, match="render_mode"):
        VisionAgentEnv(render_mode="human")
    env = VisionAgentEnv()
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(0)
    env.reset(seed=0)
    for bad in (-1, 15, 2.5, "3"):
        with pytest.raises(gymnasium.error.InvalidAction):
            env.step(bad)
    env.step(np.int64(3))  # numpy integers are fine


def test_seeded_rollouts_are_identical_and_observations_match_the_state():
    actions = np.random.default_rng(0).integers(0, 15, size=600)
    a, b = VisionAgentEnv(noise=True), VisionAgentEnv(noise=True)
    ra, rb = rollout(a, 42, actions, 6), rollout(b, 42, actions, 6)
    assert ra == rb
    st = a.config.state
    for rec in ra:
        obs, info = rec[1], rec[-1]
        assert 0 <= obs < a.observation_space.n
        if info["outcome"] in ("left_view", "hit_tripod"):
            assert obs == st.lost_index and rec[3] and rec[2] == -60.0
            continue
        r_t = math.hypot(info["target"][0] - CX, info["target"][1] - CY)
        assert obs == st.encode(info["d"], info["r_robot"], r_t, info["theta"], info["phi"])
        if info["outcome"] == "success":
            assert obs < st.per_d and rec[2] == 10.0


def test_different_seeds_give_different_starts():
    env = VisionAgentEnv()
    starts = set()
    for seed in range(5):
        _, info = env.reset(seed=seed)
        starts.add((info["u"], info["v"], info["target"]))
        assert info["outcome"] == "running" and info["steps"] == 0
        assert 10.0 < info["r_robot"] < 240.0 and info["d"] > 4.0
        r_t = math.hypot(info["target"][0] - CX, info["target"][1] - CY)
        assert 40.0 < r_t < 240.0
    assert len(starts) == 5
    # Unseeded resets after a seeded one continue the generator: new starts, reproducibly.
    _, i1 = env.reset(seed=0)
    _, i2 = env.reset()
    assert i1 != i2


def test_pickle_round_trip_continues_identically():
    actions = np.random.default_rng(1).integers(0, 15, size=300)
    env = VisionAgentEnv(noise=True, render_mode="rgb_array")
    env.reset(seed=5)
    for a in actions[:3]:
        env.step(int(a))
    clone = pickle.loads(pickle.dumps(env))
    assert clone.config == env.config and clone._P.h == env._P.h
    for a in actions[3:]:
        ra, rb = env.step(int(a)), clone.step(int(a))
        assert ra == rb
        if ra[2] or ra[3]:
            break
    assert np.array_equal(env.render(), clone.render())
    assert rollout(env, None, actions, 3) == rollout(clone, None, actions, 3)
    made = gymnasium.make(gym_env.ENV_ID)
    made.reset(seed=2)
    made2 = pickle.loads(pickle.dumps(made))
    assert made.step(4) == made2.step(4)


def test_fixed_start_driven_at_the_target_reaches_it():
    env = VisionAgentEnv()
    tu, tv = CX + 60.0, CY + 80.0  # r_T = 100 px
    ang = 2.0  # robot 6 px from the target, heading straight at it
    u, v = tu + 6.0 * math.cos(ang), tv + 6.0 * math.sin(ang)
    heading = math.atan2(tv - v, tu - u)
    obs, info = env.reset(seed=0, options={"robot": (u, v, heading), "target": (tu, tv)})
    assert info["d"] == pytest.approx(6.0, abs=1e-6) and abs(info["theta"]) < 1e-6
    assert env.config.state.decode(obs)[0] == 1  # D4
    for t in range(3):
        obs, r, term, trunc, info = env.step(SLOW_STRAIGHT)
        if term:
            break
    assert term and not trunc and r == 10.0 and info["outcome"] == "success"
    assert obs < env.config.state.per_d
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(SLOW_STRAIGHT)


def test_driving_outward_leaves_the_view_and_inward_hits_the_tripod():
    env = VisionAgentEnv()
    target = (CX + 100.0, CY)
    env.reset(options={"robot": (CX - 225.0, CY, math.pi), "target": target})  # outward along -u
    for _ in range(10):
        obs, r, term, trunc, info = env.step(FAST_STRAIGHT)
        if term:
            break
    assert term and not trunc and r == -60.0 and info["outcome"] == "left_view"
    assert obs == env.config.state.lost_index and info["r_robot"] >= 240.0
    env.reset(options={"robot": (CX - 30.0, CY, 0.0), "target": target})  # inward, at the tripod
    for _ in range(10):
        obs, r, term, trunc, info = env.step(FAST_STRAIGHT)
        if term:
            break
    assert term and r == -60.0 and info["outcome"] == "hit_tripod" and obs == env.config.state.lost_index


@pytest.mark.parametrize("max_steps", [3, 200])
def test_truncation_at_the_step_limit(max_steps):
    cfg = preset("paper")
    cfg = replace(cfg, reward=replace(cfg.reward, max_steps=max_steps))
    env = VisionAgentEnv(config=cfg)
    env.reset(seed=0, options={"robot": (CX + 150.0, CY, 0.5), "target": (CX - 150.0, CY)})
    for t in range(1, max_steps + 1):
        obs, r, term, trunc, info = env.step(SLOW_SPIN)
        assert not term and info["steps"] == t
        assert trunc == (t == max_steps)
        assert info["outcome"] == ("timeout" if t == max_steps else "running")
        assert obs != env.config.state.lost_index
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(SLOW_SPIN)


def test_transitions_equal_the_kernel():
    cfg = preset("paper").with_robot(noise=True).with_camera(height_m=2.0)
    env = VisionAgentEnv(config=cfg)
    P = K.env_params(cfg)
    actions = np.random.default_rng(3).integers(0, 15, size=200)
    for seed in range(4):
        obs, info = env.reset(seed=seed)
        # The kernel's own episode start: the same generator, the same draw, the same sampler.
        g, _ = seeding.np_random(seed)
        rng = K.new_rng(int(g.integers(0, 2**64, dtype=np.uint64)))
        start = np.empty(5)
        s = K.sample_start(P, rng, -1, -1, -1, -1, cfg.lem.max_start_tries, start)
        assert obs == s
        assert env.floor_pose == tuple(start[:3]) and env.target == tuple(start[3:])
        pose = start[:3].copy()
        for t, a in enumerate(actions):
            status, reward, s2 = K.env_step(pose, int(a), start[3], start[4], P, rng)
            obs, r, term, trunc, info = env.step(int(a))
            assert (obs, r, term) == (cfg.state.lost_index if s2 < 0 else s2, reward, status != K.RUNNING)
            assert info["outcome"] == K.OUTCOME_NAMES[status] or (trunc and status == K.RUNNING)
            assert env.floor_pose == tuple(pose)
            if term or trunc:
                break


def test_fixed_start_validation():
    env = VisionAgentEnv()
    good_t = (CX + 100.0, CY)
    cases = {
        "outside the visible ring": {"robot": (CX + 5.0, CY, 0.0), "target": good_t},
        "outside the visible ring ": {"robot": (CX + 240.0, CY, 0.0), "target": good_t},
        "outside the target zones": {"robot": (CX + 100.0, CY, 0.0), "target": (CX + 20.0, CY)},
        "already at the target": {"robot": (CX + 103.0, CY, 0.0), "target": good_t},
        "unknown keys": {"robot": (CX + 150.0, CY, 0.0), "target": good_t, "speed": 1},
        "needs both": {"robot": (CX + 150.0, CY, 0.0)},
        "must be \\(u, v, heading": {"robot": (CX, CY), "target": good_t},
        "non-finite": {"robot": (CX + 150.0, CY, math.nan), "target": good_t},
    }
    for message, opts in cases.items():
        with pytest.raises(ValueError, match=message.strip()):
            env.reset(options=opts)
    obs, info = env.reset(options={})  # empty options: a random start
    assert info["outcome"] == "running"


def test_render():
    env = VisionAgentEnv(render_mode="rgb_array")
    empty = env.render()
    assert empty.shape == (480, 640, 3) and empty.dtype == np.uint8
    env.reset(seed=1)
    frame = env.render()
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
    assert not np.array_equal(frame, empty)
    env.step(FAST_STRAIGHT)
    assert env.render().shape == (480, 640, 3)
    assert VisionAgentEnv().render() is None
