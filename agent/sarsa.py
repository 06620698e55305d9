"""SARSA(lambda)'s update, shared by the offline trainer (``agent.kernel``) and the live agent
(``agent.learner``): the splitmix64 random stream both draw from, eps-greedy action choice, and
equation (1) on a short list of live eligibility traces. Numba functions over plain arrays and one
named tuple (``LearnParams``), built from a ``LearningConfig`` by ``learn_params``; nothing here
knows the world, the camera or the simulator.

Random numbers come from a splitmix64 stream held in a one-element uint64 array, so the readable
reference implementation (``agent.reference``, plain Python) and the compiled trainer draw the same
numbers in the same order and can be compared Q-table for Q-table.
"""
from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

LearnParams = namedtuple("LearnParams", ["alpha", "gamma", "lam", "singh_sutton", "trace_cutoff",
                                         "mirror", "twin_s", "twin_a"])


def learn_params(cfg) -> LearnParams:
    s = cfg.sarsa
    if s.mirror_sharing:
        twin_s = cfg.state.mirror_states().astype(np.int64)
        twin_a = np.array(cfg.actions.mirror_actions(), dtype=np.int64)
    else:
        twin_s = np.zeros(1, dtype=np.int64)
        twin_a = np.zeros(1, dtype=np.int64)
    return LearnParams(float(s.alpha), float(s.gamma), float(s.lam), s.traces == "singh-sutton",
                       float(s.trace_cutoff), bool(s.mirror_sharing), twin_s, twin_a)


# --- random numbers ------------------------------------------------------------------------------
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)


@njit(cache=True, nogil=True, error_model="numpy")
def rng_next(state):
    s = state[0] + _GOLDEN
    state[0] = s
    z = (s ^ (s >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True, nogil=True, error_model="numpy")
def rng_uniform(state):
    """A double in [0, 1)."""
    return float(rng_next(state) >> _S11) * (1.0 / 9007199254740992.0)


@njit(cache=True, nogil=True, error_model="numpy")
def rng_int(state, n):
    """An integer in [0, n)."""
    k = int(rng_uniform(state) * n)
    return k if k < n else n - 1


@njit(cache=True, nogil=True, error_model="numpy")
def rng_normal(state):
    u1 = 1.0 - rng_uniform(state)
    u2 = rng_uniform(state)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


def new_rng(seed: int) -> np.ndarray:
    """A fresh stream for a seed (any Python int)."""
    st = np.array([np.uint64(seed & 0xFFFFFFFFFFFFFFFF)], dtype=np.uint64)
    rng_next(st)
    return st


# --- policy ------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, error_model="numpy")
def greedy(Q, s, rng):
    """argmax_a Q(s, a), ties broken uniformly at random (a random draw only when there is a tie)."""
    n_a = Q.shape[1]
    best = Q[s, 0]
    ties = 1
    for a in range(1, n_a):
        q = Q[s, a]
        if q > best:
            best = q
            ties = 1
        elif q == best:
            ties += 1
    if ties == 1:
        for a in range(n_a):
            if Q[s, a] == best:
                return a
    k = rng_int(rng, ties)
    for a in range(n_a):
        if Q[s, a] == best:
            if k == 0:
                return a
            k -= 1
    return n_a - 1


@njit(cache=True, nogil=True, error_model="numpy")
def eps_greedy(Q, s, eps, rng):
    if eps > 0.0 and rng_uniform(rng) < eps:
        return rng_int(rng, Q.shape[1])
    return greedy(Q, s, rng)


# --- equation (1) on the live traces ---------------------------------------------------------------
@njit(cache=True, nogil=True, error_model="numpy")
def trace_update(Q, s, a, delta, L, gl, tr_s, tr_a, tr_e, n):
    """Equation (1) on the live traces: e(s, a) = 1 (replacing; Singh-Sutton also clears the
    state's other actions), Q += alpha delta e for every live trace, then e *= gamma lambda and
    traces that fell to ``trace_cutoff`` or below are dropped. The n live traces are
    (tr_s, tr_a, tr_e)[:n]; returns the new n."""
    found = -1
    for i in range(n):
        if tr_s[i] == s:
            if tr_a[i] == a:
                found = i
            elif L.singh_sutton:
                tr_e[i] = 0.0
    if found >= 0:
        tr_e[found] = 1.0
    else:
        tr_s[n] = s
        tr_a[n] = a
        tr_e[n] = 1.0
        n += 1
    ad = L.alpha * delta
    j = 0
    for i in range(n):
        e = tr_e[i]
        si = tr_s[i]
        ai = tr_a[i]
        Q[si, ai] += ad * e
        if L.mirror:
            ms = L.twin_s[si]
            ma = L.twin_a[ai]
            if ms != si or ma != ai:
                Q[ms, ma] += ad * e
        e *= gl
        if e > L.trace_cutoff:
            tr_s[j] = tr_s[i]
            tr_a[j] = tr_a[i]
            tr_e[j] = e
            j += 1
    return j
