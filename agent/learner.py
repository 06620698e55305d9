"""SARSA(lambda) on the live agent, one decision at a time (``OnlineLearner``), with the offline
kernel's own update (``agent.sarsa``).

Equivalence with the offline learner: the learner calls ``sarsa.eps_greedy`` and
``sarsa.trace_update`` on its table with its own splitmix64 stream (``OnlineLearner.rng``), and
computes the TD errors with the same floating-point expressions as ``kernel.sarsa_episode``. Driving
it (or an ``agent.episode.Episode``) through ``kernel.env_step`` with that stream reproduces
``kernel.sarsa_episode``'s Q-table bit for bit (tests/test_online.py).
"""
from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np

from . import sarsa
from .config import LearningConfig
from .image_state import ABANDONED, FAILURE, SUCCESS, TRUNCATED
from .online import OnlineConfig

__all__ = ["OnlineLearner", "EpisodeResult"]


class EpisodeResult(NamedTuple):
    outcome: str  # success, left_view, hit_tripod, failure, timeout, truncated, abandoned
    steps: int  # actions executed
    ret: float  # sum of rewards


class OnlineLearner:
    """SARSA(lambda) with the kernel's traces, one decision at a time.

    Call order per episode::

        a = learner.begin(s)                       # new episode: traces reset, first action
        a = learner.step(r, s_next, explore)       # per non-terminal transition (s, a) -> (r, s_next)
        learner.end(r, terminal=True)              # success/failure: delta = r - Q(s, a)
        learner.end(0.0, terminal=False, outcome=) # timeout/abandoned: no terminal update, traces dropped

    ``q`` is the live table: a private float64 copy of the table given (the caller's array is never
    written). With ``online.learn`` False it never changes. The step size,
    gamma, lambda, the trace variant, the cutoff and mirror sharing come from ``cfg.sarsa``.
    ``rng`` is the splitmix64 stream (the kernel's) from which action choices are drawn."""

    def __init__(self, q: np.ndarray, cfg: LearningConfig, online: OnlineConfig | None = None, seed: int = 0):
        self.cfg = cfg
        self.online = online or OnlineConfig()
        shape = (cfg.state.n_states, cfg.actions.n)
        q = np.asarray(q)
        if q.shape != shape:
            raise ValueError(f"q: shape {q.shape} does not match the layout {shape} of {cfg.layout_id!r}")
        self._q = np.array(q, dtype=np.float64, order="C", copy=True)
        if not np.all(np.isfinite(self._q)):
            raise ValueError("q: contains non-finite values")
        self._L = sarsa.learn_params(cfg)
        self._gl = self._L.gamma * self._L.lam
        n_buf = cfg.reward.max_steps + 2
        self._tr_s = np.zeros(n_buf, np.int64)
        self._tr_a = np.zeros(n_buf, np.int64)
        self._tr_e = np.zeros(n_buf)
        self._n = 0
        self.rng = sarsa.new_rng(seed)
        self._s = -1
        self._a = -1
        self._lo = cfg.state.per_d  # first non-terminal row
        # counters
        self.episodes = 0  # episodes ended (any outcome)
        self.steps = 0  # transitions learned from (or seen, when learning is off), all episodes
        self.successes = 0
        self.abandoned = 0
        self.updates = 0  # TD updates applied to the table
        self.return_sum = 0.0  # sum of the returns of every ended episode
        self.last_td = 0.0
        self.episode_steps = 0
        self.episode_return = 0.0
        self._window: deque[bool] = deque(maxlen=self.online.success_window)

    # --- table -----------------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """The live table (do not write to it; copy it to publish or persist)."""
        return self._q

    def replace_table(self, q: np.ndarray) -> None:
        """Swap in another table (an adopted policy), between episodes only."""
        if self.in_episode:
            raise RuntimeError("replace_table: an episode is in progress; end() it first")
        if np.asarray(q).shape != self._q.shape:
            raise ValueError(f"q: shape {np.asarray(q).shape} does not match {self._q.shape}")
        self._q = np.array(q, dtype=np.float64, order="C", copy=True)

    @property
    def in_episode(self) -> bool:
        return self._s >= 0

    @property
    def success_rate(self) -> float:
        """Successes among the last ``success_window`` finished (not abandoned) episodes; 0 if none."""
        return sum(self._window) / len(self._window) if self._window else 0.0

    def epsilon(self, explore: bool) -> float:
        return float(self.online.epsilon_practice if explore else self.online.epsilon_route)

    def stats(self) -> dict:
        return {"episodes": self.episodes, "steps": self.steps, "successes": self.successes,
                "abandoned": self.abandoned, "updates": self.updates,
                "success_rate": self.success_rate, "window": len(self._window),
                "last_td": self.last_td, "return_sum": self.return_sum,
                "episode_steps": self.episode_steps, "in_episode": self.in_episode}

    # --- one decision at a time ------------------------------------------------------------------
    def _check_state(self, s: int, what: str) -> int:
        s = int(s)
        if not self._lo <= s < self._q.shape[0]:
            raise ValueError(f"{what}: state {s} is not a non-terminal row [{self._lo}, {self._q.shape[0]}) "
                             "(a goal or lost observation ends the episode: call end())")
        return s

    def begin(self, s: int, explore: bool = True) -> int:
        """Start an episode in state s: traces reset; returns the first action."""
        if self.in_episode:
            raise RuntimeError("begin: an episode is in progress; end() it first")
        s = self._check_state(s, "begin")
        self._n = 0
        self.episode_steps = 0
        self.episode_return = 0.0
        a = int(sarsa.eps_greedy(self._q, s, self.epsilon(explore), self.rng))
        self._s, self._a = s, a
        return a

    def _update(self, delta: float) -> None:
        self.last_td = delta
        if not self.online.learn:
            return
        if self._n + 1 >= self._tr_s.shape[0]:  # cutoff 0 on a long episode: grow the trace list
            grow = self._tr_s.shape[0]
            self._tr_s = np.concatenate([self._tr_s, np.zeros(grow, np.int64)])
            self._tr_a = np.concatenate([self._tr_a, np.zeros(grow, np.int64)])
            self._tr_e = np.concatenate([self._tr_e, np.zeros(grow)])
        self._n = int(sarsa.trace_update(self._q, self._s, self._a, delta, self._L, self._gl,
                                     self._tr_s, self._tr_a, self._tr_e, self._n))
        self.updates += 1

    def step(self, r: float, s_next: int, explore: bool = True) -> int:
        """A non-terminal transition: reward r, next state s_next. Chooses a' eps-greedily, updates
        Q with delta = r + gamma Q(s', a') - Q(s, a) on the live traces, returns a'."""
        if not self.in_episode:
            raise RuntimeError("step: no episode in progress; begin() first")
        s2 = self._check_state(s_next, "step")
        r = float(r)
        a2 = int(sarsa.eps_greedy(self._q, s2, self.epsilon(explore), self.rng))
        q = self._q
        delta = r + self._L.gamma * q[s2, a2] - q[self._s, self._a]  # kernel.sarsa_episode's expression
        self._update(float(delta))
        self.steps += 1
        self.episode_steps += 1
        self.episode_return += r
        self._s, self._a = s2, a2
        return a2

    def end(self, r: float = 0.0, terminal: bool = True, outcome: str | None = None) -> EpisodeResult:
        """End the episode. terminal: the last action led to a terminal state with reward r
        (delta = r - Q(s, a)). Not terminal (timeout, abandoned, hand-off mid-episode): no update,
        r only counts in the return. Traces are dropped either way.

        outcome names the result for the counters; by default "success" for a terminal r equal to
        the success reward, "failure" for another terminal r, "truncated" otherwise. "abandoned"
        episodes do not enter the moving success rate."""
        if not self.in_episode:
            raise RuntimeError("end: no episode in progress")
        r = float(r)
        if terminal:
            delta = r - self._q[self._s, self._a]
            self._update(float(delta))
            self.steps += 1
            self.episode_steps += 1
        if outcome is None:
            outcome = (SUCCESS if r == self.cfg.reward.success else FAILURE) if terminal else TRUNCATED
        self.episode_return += r
        self._n = 0
        self._s = self._a = -1
        self.episodes += 1
        self.return_sum += self.episode_return
        if outcome == ABANDONED:
            self.abandoned += 1
        else:
            self._window.append(outcome == SUCCESS)
        if outcome == SUCCESS:
            self.successes += 1
        return EpisodeResult(outcome, self.episode_steps, self.episode_return)
