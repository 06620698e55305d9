"""The compiled offline hot loop: one Vision Agent's simulated world (the camera and robot models of
``worldmodel``), SARSA(lambda) episodes, LEM chunks, greedy evaluation. Everything here is a numba
function over plain arrays and two named tuples (``EnvParams`` here, ``LearnParams`` of
``agent.sarsa``) built from a ``LearningConfig`` by ``env_params``/``learn_params``. The update
itself (eps-greedy, equation (1) on the live traces, the random stream) is ``agent.sarsa``'s, the
same code the live agent learns with; its names are re-exported here for the trainer's callers.

Exactness: a trace decays by gamma*lambda per step (0.019 in the paper preset), so only the last
few (state, action) pairs carry a trace above ``trace_cutoff``; they are kept in a short list and
everything else is exactly zero in the dense formulation up to that tolerance. With
``trace_cutoff = 0`` the list keeps every trace and the result is bit-for-bit the dense update
(``agent.reference`` checks this).

Random numbers come from ``agent.sarsa``'s splitmix64 stream, so the readable reference
implementation (plain Python) and this compiled one draw the same numbers in the same order and can
be compared Q-table for Q-table.
"""
from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from worldmodel import camera as _cam
from worldmodel import kinematics as _kin

from . import lem as _lem
from .sarsa import (LearnParams, eps_greedy, greedy, learn_params, new_rng, rng_int, rng_next, rng_normal,  # noqa: F401
                    rng_uniform, trace_update)

# Compiled copies of the simulator's scalar model (the same source). ``observe`` and ``unproject``
# below are the scalar, compiled form of ``worldmodel.camera.project``/``unproject`` (which work on
# numpy arrays); tests/test_camera.py checks that the two agree.
image_radius = njit(cache=True, nogil=True, error_model="numpy")(_cam.image_radius)
floor_radius = njit(cache=True, nogil=True, error_model="numpy")(_cam.floor_radius)
radius_slope = njit(cache=True, nogil=True, error_model="numpy")(_cam.radius_slope)
unicycle_step = _kin.unicycle_step  # already compiled in worldmodel
arc_min_radius = _kin.arc_min_radius
shift_due = njit(cache=True, nogil=True, error_model="numpy")(_lem.shift_due)

RUNNING, SUCCESS, LEFT_VIEW, HIT_TRIPOD, TIMEOUT = 0, 1, 2, 3, 4
OUTCOME_NAMES = ("running", "success", "left_view", "hit_tripod", "timeout")

EnvParams = namedtuple("EnvParams", [
    "cx", "cy", "h", "xi", "g", "mirrored", "r_blind", "r_rim", "rho_blind",
    "v_gain", "w_gain", "noise", "noise_v_rel", "noise_w_rel", "noise_w_abs",
    "dt", "action_v", "action_w", "action_level",
    "d_edges", "zone_edges", "zt_first", "n_zr", "n_zt", "n_th", "n_ph",
    "r_success", "r_failure", "shaping_scale", "level_span", "wanted_level",
    "tripod_along_arc", "max_steps",
])


def env_params(cfg) -> EnvParams:
    cam, rob, st, act, rew = cfg.camera, cfg.robot, cfg.state, cfg.actions, cfg.reward
    av = np.array([act.pair(a)[0] for a in range(act.n)], dtype=np.float64)
    aw = np.array([act.pair(a)[1] for a in range(act.n)], dtype=np.float64)
    al = np.array([act.speed_level(a) for a in range(act.n)], dtype=np.int64)
    return EnvParams(
        float(cam.cx), float(cam.cy), float(cam.height_m), float(cam.xi), float(cam.g_px),
        bool(cam.mirrored), float(cam.r_blind_px), float(cam.r_rim_px), float(cam.blind_floor_radius_m),
        float(rob.linear_gain), float(rob.angular_gain), bool(rob.noise), float(rob.noise_v_rel),
        float(rob.noise_w_rel), math.radians(rob.noise_w_abs_deg_s),
        float(act.dt_s), av, aw, al,
        np.array(st.d_edges_px, dtype=np.float64), np.array(st.zone_edges_px, dtype=np.float64),
        int(st.first_target_zone), int(st.n_zones), int(st.n_target_zones), int(st.theta_sectors),
        int(st.phi_sectors),
        float(rew.success), float(rew.failure), float(rew.shaping_scale), float(rew.level_span),
        np.array((0,) + tuple(rew.wanted_level), dtype=np.int64),
        bool(rew.tripod_along_arc), int(rew.max_steps),
    )


_EPISODE_STRIDE = np.uint64(0xD1B54A32D192ED03)


@njit(cache=True, nogil=True, error_model="numpy")
def episode_rng(base_seed, i, out):
    """Per-episode stream for test episode i: the same starts for every policy evaluated."""
    out[0] = np.uint64(base_seed) + np.uint64(i) * _EPISODE_STRIDE
    rng_next(out)


# --- geometry and state ---------------------------------------------------------------------------
@njit(cache=True, nogil=True, error_model="numpy")
def wrap(a):
    """Wrap to [-pi, pi). Inputs here are sums of a few wrapped angles: loops beat fmod."""
    while a >= math.pi:
        a -= 2.0 * math.pi
    while a < -math.pi:
        a += 2.0 * math.pi
    return a


@njit(cache=True, nogil=True, error_model="numpy")
def observe(x, y, psi, tu, tv, P):
    """Image measurements of a floor pose and an image target: (u, v, heading, r_robot, d, theta, phi)."""
    rho = math.hypot(x, y)
    az = math.atan2(y, x)
    r = image_radius(rho, P.h, P.xi, P.g)
    u = P.cx + r * math.cos(az)
    v = P.cy + r * math.sin(az)
    if rho > 1e-12:
        bf = psi - az
        hd = az + math.atan2((r / rho) * math.sin(bf), radius_slope(rho, P.h, P.xi, P.g) * math.cos(bf))
    else:
        hd = psi
    if P.mirrored:
        u = 2.0 * P.cx - u
        hd = math.pi - hd
    hd = wrap(hd)
    d = math.hypot(tu - u, tv - v)
    theta = wrap(hd - math.atan2(tv - v, tu - u))
    radial = math.pi - az if P.mirrored else az  # outward radial direction in the image
    phi = wrap(hd - radial)
    return u, v, hd, r, d, theta, phi


@njit(cache=True, nogil=True, error_model="numpy")
def unproject(u, v, hd, P):
    if P.mirrored:
        u = 2.0 * P.cx - u
        hd = math.pi - hd
    du = u - P.cx
    dv = v - P.cy
    r = math.hypot(du, dv)
    az = math.atan2(dv, du)
    rho = floor_radius(r, P.h, P.xi, P.g)
    bi = hd - az
    bf = math.atan2(radius_slope(rho, P.h, P.xi, P.g) * math.sin(bi), (r / max(rho, 1e-12)) * math.cos(bi))
    return rho * math.cos(az), rho * math.sin(az), wrap(az + bf)


@njit(cache=True, nogil=True, error_model="numpy")
def count_above(x, edges):
    n = 0
    for e in edges:
        if x > e:
            n += 1
    return n


@njit(cache=True, nogil=True, error_model="numpy")
def sector(angle, n):
    return int(math.floor(angle / (2.0 * math.pi / n) + 0.5)) % n


@njit(cache=True, nogil=True, error_model="numpy")
def classes(d, r_robot, r_target, theta, phi, P):
    """(D, Z_R, Z_T, Theta, Phi) class indices, as ``agent.state.StateConfig.encode``."""
    dc = count_above(d, P.d_edges)
    zr = min(max(count_above(r_robot, P.zone_edges) - 1, 0), P.n_zr - 1)
    zt = min(max(count_above(r_target, P.zone_edges) - 1, 0), P.n_zr - 1) - P.zt_first
    return dc, zr, max(zt, 0), sector(theta, P.n_th), sector(phi, P.n_ph)


@njit(cache=True, nogil=True, error_model="numpy")
def state_index(d, r_robot, r_target, theta, phi, P):
    dc, zr, zt, th, ph = classes(d, r_robot, r_target, theta, phi, P)
    return (((dc * P.n_zr + zr) * P.n_zt + zt) * P.n_th + th) * P.n_ph + ph


# --- the world's step: dynamics, termination, reward (SPEC section 3) -------------------------------
@njit(cache=True, nogil=True, error_model="numpy")
def env_step(pose, a, tu, tv, P, rng):
    """Drive action a for one control step from ``pose`` (x, y, psi; updated in place).
    Returns (status, reward, state index of the new observation, or -1 when terminal by failure)."""
    v = P.action_v[a] * P.v_gain
    w = P.action_w[a] * P.w_gain
    if P.noise:
        v = v * (1.0 + P.noise_v_rel * rng_normal(rng))
        w = w + (P.noise_w_rel * abs(w) + P.noise_w_abs) * rng_normal(rng)
    x0, y0, psi0 = pose[0], pose[1], pose[2]
    x, y, psi = unicycle_step(x0, y0, psi0, v, w, P.dt)
    pose[0], pose[1], pose[2] = x, y, psi
    u, vv, hd, r, d, theta, phi = observe(x, y, psi, tu, tv, P)
    hit = False
    if P.tripod_along_arc:
        # Every point of the arc lies within half its length of an end point, so the exact
        # closest-approach test is needed only near the tripod.
        if min(math.hypot(x0, y0), math.hypot(x, y)) - 0.5 * abs(v) * P.dt <= P.rho_blind:
            hit = arc_min_radius(x0, y0, psi0, v, w, P.dt) <= P.rho_blind
    if hit or r <= P.r_blind:
        return HIT_TRIPOD, P.r_failure, -1
    if r >= P.r_rim:
        return LEFT_VIEW, P.r_failure, -1
    r_t = math.hypot(tu - P.cx, tv - P.cy)
    s = state_index(d, r, r_t, theta, phi, P)
    if d <= P.d_edges[0]:
        return SUCCESS, P.r_success, s
    dc = count_above(d, P.d_edges)
    rho_v = 1.0 - abs(P.action_level[a] - P.wanted_level[dc]) / P.level_span
    rho_th = 1.0 - 2.0 * abs(theta) / math.pi
    return RUNNING, P.shaping_scale * (rho_v + rho_th), s


# --- episode starts ---------------------------------------------------------------------------------
# How a free heading is drawn (SPEC section 3): uniform on the floor (the robot's orientation in the
# world: the test distribution), or uniform in the image (training's starts, and older test figures).
HEADING_FLOOR, HEADING_IMAGE = 0, 1
HEADING_MEASURES = ("floor", "image")


@njit(cache=True, nogil=True, error_model="numpy")
def sample_start(P, rng, want_d, want_zr, want_zt, want_th, max_tries, out):
    """Sample a training start (robot floor pose, image target) whose state has the wanted classes
    (-1: any): target uniform over the image area of its zones (Z2..Z5 when free), robot uniform over
    its zone (the ring when free) with d > 4 px, heading uniform in the image (in its Theta sector
    when fixed). Writes out = (x, y, psi, tu, tv) and returns the state index, or -1 after max_tries
    rejections. The test distribution is ``sample_start_as(..., HEADING_FLOOR, ...)``."""
    return sample_start_as(P, rng, want_d, want_zr, want_zt, want_th, max_tries, HEADING_IMAGE, out)


@njit(cache=True, nogil=True, error_model="numpy")
def sample_start_as(P, rng, want_d, want_zr, want_zt, want_th, max_tries, heading, out):
    """``sample_start`` with the measure of a free heading (want_th = -1) chosen: HEADING_IMAGE draws
    the image heading uniformly, HEADING_FLOOR the floor heading psi. Both draw one number for it
    at the same point of the stream, so for a given stream the two measures give the same robot
    position and target and differ only in the heading. A fixed Theta sector is always drawn in
    the image (it is an image class)."""
    r_t_lo = P.zone_edges[P.zt_first]
    r_t_hi = P.r_rim
    if want_zt >= 0:
        r_t_lo = P.zone_edges[P.zt_first + want_zt]
        r_t_hi = P.zone_edges[P.zt_first + want_zt + 1]
    width = 2.0 * math.pi / P.n_th
    # Robot region: its zone when fixed, else the ring.
    r_r_lo, r_r_hi = P.r_blind, P.r_rim
    if want_zr >= 0:
        r_r_lo, r_r_hi = P.zone_edges[want_zr], P.zone_edges[want_zr + 1]
    d_lo, d_hi = 0.0, 2.0 * P.r_rim
    if want_d >= 1:
        d_lo = P.d_edges[want_d - 1]
        d_hi = P.d_edges[want_d] if want_d < P.d_edges.shape[0] else 2.0 * P.r_rim
    # Two proposals with the same result (uniform over the feasible (target, robot) pairs): the
    # robot in the distance annulus around the target, or the robot in its own region and the
    # distance class checked. Take the one with the smaller proposal area: it accepts more often.
    around_target = want_d >= 1 and (d_hi * d_hi - d_lo * d_lo) < (r_r_hi * r_r_hi - r_r_lo * r_r_lo)
    for _ in range(max_tries):
        rt = math.sqrt(r_t_lo * r_t_lo + rng_uniform(rng) * (r_t_hi * r_t_hi - r_t_lo * r_t_lo))
        at = 2.0 * math.pi * rng_uniform(rng)
        tu = P.cx + rt * math.cos(at)
        tv = P.cy + rt * math.sin(at)
        if around_target:
            dd = math.sqrt(d_lo * d_lo + rng_uniform(rng) * (d_hi * d_hi - d_lo * d_lo))
            ad = 2.0 * math.pi * rng_uniform(rng)
            u = tu + dd * math.cos(ad)
            v = tv + dd * math.sin(ad)
        else:
            rr = math.sqrt(r_r_lo * r_r_lo + rng_uniform(rng) * (r_r_hi * r_r_hi - r_r_lo * r_r_lo))
            ar = 2.0 * math.pi * rng_uniform(rng)
            u = P.cx + rr * math.cos(ar)
            v = P.cy + rr * math.sin(ar)
        r = math.hypot(u - P.cx, v - P.cy)
        if r <= P.r_blind or r >= P.r_rim:
            continue
        if want_zr >= 0 and min(max(count_above(r, P.zone_edges) - 1, 0), P.n_zr - 1) != want_zr:
            continue
        bearing = math.atan2(tv - v, tu - u)
        if want_th >= 0:
            hd = bearing + (want_th + rng_uniform(rng) - 0.5) * width
            x, y, psi = unproject(u, v, wrap(hd), P)
        elif heading == HEADING_FLOOR:
            x, y, _ = unproject(u, v, 0.0, P)  # the floor position does not depend on the heading
            psi = 2.0 * math.pi * rng_uniform(rng) - math.pi
        else:
            hd = 2.0 * math.pi * rng_uniform(rng) - math.pi
            x, y, psi = unproject(u, v, wrap(hd), P)
        # The classes are checked on the forward projection, the agent's own view of the start.
        u2, v2, hd2, r2, d2, theta2, phi2 = observe(x, y, psi, tu, tv, P)
        if r2 <= P.r_blind or r2 >= P.r_rim or d2 <= P.d_edges[0]:
            continue
        dc, zr, zt, th, ph = classes(d2, r2, rt, theta2, phi2, P)
        if (want_d >= 0 and dc != want_d) or (want_zr >= 0 and zr != want_zr) or \
                (want_zt >= 0 and zt != want_zt) or (want_th >= 0 and th != want_th):
            continue
        out[0], out[1], out[2], out[3], out[4] = x, y, psi, tu, tv
        return (((dc * P.n_zr + zr) * P.n_zt + zt) * P.n_th + th) * P.n_ph + ph
    return -1


# --- one learning episode with live traces -----------------------------------------------------------
@njit(cache=True, nogil=True, error_model="numpy")
def sarsa_episode(Q, pose, tu, tv, s, P, L, eps, rng, tr_s, tr_a, tr_e):
    """Run one episode from state s, learning with SARSA(lambda) and replacing traces.
    Returns (outcome, steps, return). Traces start empty (reset at every episode start)."""
    gl = L.gamma * L.lam
    n = 0
    ret = 0.0
    a = eps_greedy(Q, s, eps, rng)
    for t in range(P.max_steps):
        status, r, s2 = env_step(pose, a, tu, tv, P, rng)
        ret += r
        a2 = 0
        if status == RUNNING:
            a2 = eps_greedy(Q, s2, eps, rng)
            delta = r + L.gamma * Q[s2, a2] - Q[s, a]
        else:
            delta = r - Q[s, a]
        n = trace_update(Q, s, a, delta, L, gl, tr_s, tr_a, tr_e, n)
        if status != RUNNING:
            return status, t + 1, ret
        s = s2
        a = a2
    return TIMEOUT, P.max_steps, ret


@njit(cache=True, nogil=True, error_model="numpy")
def mission_value(Q, lo, hi):
    """V_k = sum over the mission's states of max_a Q(s, a) (LEM)."""
    total = 0.0
    for s in range(lo, hi):
        m = Q[s, 0]
        for a in range(1, Q.shape[1]):
            if Q[s, a] > m:
                m = Q[s, a]
        total += m
    return total


@njit(cache=True, nogil=True, error_model="numpy")
def lem_chunk(Q, P, L, mission, lo, hi, delta_t, cap, hist, progress, budget,
              eps_floor, eps_amp, eps_tau, max_tries, rng, tr_s, tr_a, tr_e, stats):
    """Run episodes of one LEM mission until it shifts, hits its cap, or ``budget`` episodes ran.

    mission = (D, Z_R, Z_T, Theta) wanted classes (-1: free); [lo, hi) its state rows.
    hist holds V_k(t mod (delta_t + 1)); progress = [t in mission, global episode n].
    stats accumulates [episodes, steps, successes, return_sum].
    Returns 0 (budget used, mission goes on), 1 (shifted by eq. (3)), 2 (cap), 3 (no start found)."""
    start = np.empty(5)
    pose = np.empty(3)
    for _ in range(budget):
        s = sample_start(P, rng, mission[0], mission[1], mission[2], mission[3], max_tries, start)
        if s < 0:
            return 3
        pose[0], pose[1], pose[2] = start[0], start[1], start[2]
        eps = eps_floor + eps_amp * math.exp(-progress[1] / eps_tau)
        outcome, steps, ret = sarsa_episode(Q, pose, start[3], start[4], s, P, L, eps, rng, tr_s, tr_a, tr_e)
        stats[0] += 1
        stats[1] += steps
        if outcome == SUCCESS:
            stats[2] += 1
        stats[3] += ret
        progress[0] += 1
        progress[1] += 1
        t = progress[0]
        v_now = mission_value(Q, lo, hi)
        hist[t % (delta_t + 1)] = v_now
        if t >= delta_t and shift_due(v_now, hist[(t - delta_t) % (delta_t + 1)], L.alpha, L.gamma):
            return 1
        if t >= cap:
            return 2
    return 0


# --- greedy evaluation -------------------------------------------------------------------------------
@njit(cache=True, nogil=True, error_model="numpy")
def evaluate_greedy(Q, P, n_tests, test_seed, max_tries, heading, outcomes, first_k, first_k_success, flags):
    """Greedy test episodes, learning off; test i always starts from the same configuration for a given
    test_seed (its own stream) and heading measure (HEADING_FLOOR or HEADING_IMAGE: the two give test
    i the same position and target). outcomes[status] counts results; returns total steps.
    first_k_success[0] counts successes among the first ``first_k`` tests; when flags has n_tests
    entries, flags[i] = 1 if test i succeeded (for paired comparisons), else 0."""
    rng = np.empty(1, dtype=np.uint64)
    start = np.empty(5)
    pose = np.empty(3)
    steps_total = 0
    for i in range(n_tests):
        episode_rng(test_seed, i, rng)
        s = sample_start_as(P, rng, -1, -1, -1, -1, max_tries, heading, start)
        if s < 0:  # no start found within max_tries: counted as a timeout, never a success
            outcomes[TIMEOUT] += 1
            steps_total += P.max_steps
            continue
        pose[0], pose[1], pose[2] = start[0], start[1], start[2]
        status = TIMEOUT
        steps = P.max_steps
        for t in range(P.max_steps):
            a = greedy(Q, s, rng)
            status, r, s = env_step(pose, a, start[3], start[4], P, rng)
            if status != RUNNING:
                steps = t + 1
                break
        if status == RUNNING:
            status = TIMEOUT
        outcomes[status] += 1
        if flags.shape[0] == n_tests:
            flags[i] = 1 if status == SUCCESS else 0
        if i < first_k and status == SUCCESS:
            first_k_success[0] += 1
        steps_total += steps
    return steps_total


@njit(cache=True, nogil=True, error_model="numpy")
def greedy_path(Q, P, x, y, psi, tu, tv, rng, out):
    """One greedy episode from a given start, recording (u, v, heading, action) per visited pose.
    Returns (number of rows written, outcome)."""
    pose = np.empty(3)
    pose[0], pose[1], pose[2] = x, y, psi
    u, v, hd, r, d, theta, phi = observe(x, y, psi, tu, tv, P)
    s = state_index(d, r, math.hypot(tu - P.cx, tv - P.cy), theta, phi, P)
    n = 0
    status = TIMEOUT
    for t in range(P.max_steps):
        a = greedy(Q, s, rng)
        out[n, 0], out[n, 1], out[n, 2], out[n, 3] = u, v, hd, a
        n += 1
        status, r_, s = env_step(pose, a, tu, tv, P, rng)
        u, v, hd, r, d, theta, phi = observe(pose[0], pose[1], pose[2], tu, tv, P)
        if status != RUNNING:
            break
    if status == RUNNING:
        status = TIMEOUT
    out[n, 0], out[n, 1], out[n, 2], out[n, 3] = u, v, hd, -1
    return n + 1, status
