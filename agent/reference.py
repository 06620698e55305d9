"""A plain, readable SARSA(lambda) + LEM learner: the textbook dense formulation.

This is the reference the compiled learner (``agent.kernel`` driven by ``agent.train``) is checked
against: the same world functions and the same random stream, but every step updates the whole
table with a dense eligibility matrix E, exactly as equation (1) of the paper reads:

    delta = r + gamma Q(s', a') - Q(s, a)
    E(s, a) = 1                      (replacing trace; Singh-Sutton also clears E(s, other actions))
    Q <- Q + alpha delta E           (every entry)
    E <- gamma lambda E

It is slow (about 10^4 steps per second) and meant to be read and to be compared with, nothing else.
With ``trace_cutoff = 0`` the compiled learner gives the same Q-table bit for bit.

``reference_test_start`` and ``reference_evaluate`` are the greedy evaluation written out the same
way, with both measures of a test start's heading (SPEC section 3): "floor", the robot's
orientation on the floor uniform (as a person would place it), and "image", the heading seen in
the image uniform. The compiled ``agent.train.evaluate`` gives the same outcomes test for test.
"""
from __future__ import annotations

import math

import numpy as np

from . import kernel as K
from .config import LearningConfig
from .lem import missions_for, shift_due


def mirror_sharing_maps(cfg: LearningConfig):
    """(twin states, twin actions, mask of entries that are not their own twin) for mirror sharing."""
    twin_s = cfg.state.mirror_states()
    twin_a = np.array(cfg.actions.mirror_actions())
    not_self = ~((twin_s[:, None] == np.arange(cfg.state.n_states)[:, None])
                 & (twin_a[None, :] == np.arange(cfg.actions.n)[None, :]))
    return twin_s, twin_a, not_self


def dense_sarsa_episode(Q, E, pose, target, s, P, cfg: LearningConfig, eps, rng, alpha=None):
    """One learning episode, dense traces. Returns (outcome, steps).

    With mirror sharing, Q(s, a) and Q(M s, M a) are one value: every entry moves by
    alpha delta (E(s, a) + E(M s, M a)), the twin counted once where an entry is its own twin."""
    alpha = cfg.sarsa.alpha if alpha is None else alpha
    gamma, lam = cfg.sarsa.gamma, cfg.sarsa.lam
    singh_sutton = cfg.sarsa.traces == "singh-sutton"
    twins = mirror_sharing_maps(cfg) if cfg.sarsa.mirror_sharing else None
    E[:] = 0.0  # traces reset at each episode start
    a = K.eps_greedy(Q, s, eps, rng)
    for t in range(cfg.reward.max_steps):
        status, r, s_next = K.env_step(pose, a, target[0], target[1], P, rng)
        if status == K.RUNNING:
            a_next = K.eps_greedy(Q, s_next, eps, rng)
            delta = r + gamma * Q[s_next, a_next] - Q[s, a]
        else:
            delta = r - Q[s, a]  # terminal: the goal layer and "lost" have no value
        if singh_sutton:
            E[s, :] = 0.0
        E[s, a] = 1.0
        if twins is None:
            Q += (alpha * delta) * E
        else:
            twin_s, twin_a, not_self = twins
            Q += (alpha * delta) * (E + E[twin_s][:, twin_a] * not_self)
        E *= gamma * lam
        if status != K.RUNNING:
            return status, t + 1
        s, a = s_next, a_next
    return K.TIMEOUT, cfg.reward.max_steps


def reference_train(cfg: LearningConfig, seed: int, q0=None, max_episodes: int | None = None):
    """LEM curriculum with dense SARSA(lambda). Returns (Q, episodes, steps)."""
    P = K.env_params(cfg)
    Q = np.zeros((cfg.state.n_states, cfg.actions.n)) if q0 is None else np.array(q0, dtype=np.float64)
    E = np.zeros_like(Q)
    rng = K.new_rng(seed)
    start = np.empty(5)
    delta_t, cap = cfg.lem.delta_t, cfg.lem.cap_factor * cfg.lem.delta_t
    episodes = steps = 0
    limit = math.inf if max_episodes is None else max_episodes
    for m in missions_for(cfg):
        if not m.reachable and cfg.lem.skip_empty:
            continue
        if episodes >= limit:
            break
        values = [K.mission_value(Q, m.lo, m.hi)]  # V_k(0), before the mission's first episode
        t = 0
        while episodes < limit:
            s = K.sample_start(P, rng, m.d, m.zr, m.zt, m.theta, cfg.lem.max_start_tries, start)
            if s < 0:
                break  # no start state found: the mission is skipped
            pose = start[:3].copy()
            eps = cfg.epsilon.floor + cfg.epsilon.amplitude * math.exp(-episodes / cfg.epsilon.tau_episodes)
            _, n = dense_sarsa_episode(Q, E, pose, start[3:5], s, P, cfg, eps, rng)
            episodes += 1
            steps += n
            t += 1
            values.append(K.mission_value(Q, m.lo, m.hi))
            if t >= delta_t and shift_due(values[t], values[t - delta_t], cfg.sarsa.alpha, cfg.sarsa.gamma):
                break
            if t >= cap:
                break
    # Polish (beyond the paper): episodes from free starts (image-uniform headings, as training's
    # every start), no shift rule.
    n_polish = min(cfg.lem.polish_episodes, max(0, limit - episodes)) if episodes < limit else 0
    for _ in range(int(n_polish)):
        s = K.sample_start(P, rng, -1, -1, -1, -1, cfg.lem.max_start_tries, start)
        if s < 0:
            break
        pose = start[:3].copy()
        eps = cfg.epsilon.floor + cfg.epsilon.amplitude * math.exp(-episodes / cfg.epsilon.tau_episodes)
        if cfg.lem.polish_epsilon >= 0:
            eps = cfg.lem.polish_epsilon
        _, n = dense_sarsa_episode(Q, E, pose, start[3:5], s, P, cfg, eps, rng, alpha=cfg.lem.polish_alpha)
        episodes += 1
        steps += n
    return Q, episodes, steps


# --- greedy evaluation ------------------------------------------------------------------------------
def reference_test_start(P, rng, heading: str, max_tries: int):
    """One test start, written out: the target uniform over the image area of the target zones, the
    robot uniform over the ring's image area, then its heading: for "floor" the floor heading psi is
    uniform in [-pi, pi); for "image" the image heading is, and psi is what it is on the floor. A
    start already at the target (d <= 4 px) or off the ring is drawn again.
    Returns (state index, (x, y, psi, tu, tv)), or (-1, None) after max_tries draws."""
    if heading not in ("floor", "image"):
        raise ValueError(f"heading: 'floor' or 'image', got {heading!r}")
    r_t_lo, r_t_hi = P.zone_edges[P.zt_first], P.r_rim
    r_lo, r_hi = P.r_blind, P.r_rim
    for _ in range(max_tries):
        r_t = math.sqrt(r_t_lo ** 2 + K.rng_uniform(rng) * (r_t_hi ** 2 - r_t_lo ** 2))  # area-uniform
        a_t = 2.0 * math.pi * K.rng_uniform(rng)
        tu, tv = P.cx + r_t * math.cos(a_t), P.cy + r_t * math.sin(a_t)
        r = math.sqrt(r_lo ** 2 + K.rng_uniform(rng) * (r_hi ** 2 - r_lo ** 2))
        a = 2.0 * math.pi * K.rng_uniform(rng)
        u, v = P.cx + r * math.cos(a), P.cy + r * math.sin(a)
        if not r_lo < math.hypot(u - P.cx, v - P.cy) < r_hi:
            continue
        one = 2.0 * math.pi * K.rng_uniform(rng) - math.pi  # the one number the heading takes
        if heading == "floor":
            x, y, _ = K.unproject(u, v, 0.0, P)  # where the robot stands; then its orientation there
            psi = one
        else:
            x, y, psi = K.unproject(u, v, one, P)  # the floor heading that looks like ``one`` in the image
        _, _, _, r_seen, d, theta, phi = K.observe(x, y, psi, tu, tv, P)  # the agent's own view
        if r_seen <= P.r_blind or r_seen >= P.r_rim or d <= P.d_edges[0]:
            continue
        return int(K.state_index(d, r_seen, r_t, theta, phi, P)), (x, y, psi, tu, tv)
    return -1, None


def reference_evaluate(Q, cfg: LearningConfig, tests: int, seed: int, heading: str):
    """Greedy test episodes, learning off, each from its own stream ``K.episode_rng(seed, i)``.
    Returns (outcome counts by name, success flag of each test)."""
    P = K.env_params(cfg)
    counts = {name: 0 for name in K.OUTCOME_NAMES[1:]}
    flags = []
    rng = np.empty(1, dtype=np.uint64)
    for i in range(tests):
        K.episode_rng(seed, i, rng)
        s, start = reference_test_start(P, rng, heading, cfg.lem.max_start_tries)
        status = K.TIMEOUT  # also when no start was found: never a success
        if start is not None:
            pose = np.array(start[:3])
            for _ in range(cfg.reward.max_steps):
                status, _, s = K.env_step(pose, K.greedy(Q, s, rng), start[3], start[4], P, rng)
                if status != K.RUNNING:
                    break
            if status == K.RUNNING:
                status = K.TIMEOUT
        counts[K.OUTCOME_NAMES[status]] += 1
        flags.append(int(status == K.SUCCESS))
    return counts, flags
