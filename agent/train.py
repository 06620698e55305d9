"""Offline training and evaluation of one Vision Agent: SARSA(lambda) + LEM over the simulated world.

``train`` drives the curriculum (which mission, when to checkpoint) in Python and runs the episodes in
the compiled kernel (``agent.kernel``); ``evaluate`` runs greedy test episodes with learning off.

Seeds: the training stream comes from ``seed``; learning-curve checkpoints use a fixed validation
stream (``VALIDATION_SEED``) and reported figures a different fixed test stream (``TEST_SEED``), so a
table chosen on checkpoints is never scored on the episodes it was chosen with, and every policy is
scored on the same test starts. Every evaluation (report, checkpoints, keep-best, acceptance) draws its
starts' headings as ``evaluation.test_heading`` says (uniform on the floor by default, SPEC section 3);
training's own starts keep their image-uniform headings, so learning is the same under either.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import kernel as K
from .config import LearningConfig
from .lem import Mission, missions_for

TEST_SEED = 0x0D5_2004  # reported figures (paper-style 200 tests are the first 200 of these)
VALIDATION_SEED = 0x0D5_1001  # checkpoints and "keep best" choices
ACCEPTANCE_SEED = 0x0D5_3003  # the final check of a kept table against a copied start


@dataclass
class EvalResult:
    tests: int
    successes: int
    steps: int
    outcomes: dict[str, int]
    first_200_successes: int
    first_200_tests: int
    heading: str = "floor"  # how the test starts' headings were drawn: "floor" or "image" (SPEC section 3)

    @property
    def success_rate(self) -> float:
        return self.successes / self.tests if self.tests else 0.0

    @property
    def success_200(self) -> float:
        return self.first_200_successes / self.first_200_tests if self.first_200_tests else 0.0

    def to_dict(self) -> dict:
        return {"tests": self.tests, "successes": self.successes, "success_rate": self.success_rate,
                "success_200": self.success_200, "steps": self.steps,
                "mean_steps": self.steps / self.tests if self.tests else 0.0, "outcomes": dict(self.outcomes),
                "test_heading": self.heading}


@dataclass
class Checkpoint:
    episode: int
    success: float  # on the validation stream


@dataclass
class TrainResult:
    q: np.ndarray
    episodes: int
    steps: int
    seconds: float
    learning_successes: int
    missions_total: int
    missions_run: int
    missions_empty_skipped: int
    missions_unsampleable: int
    missions_capped: int
    curve: list[Checkpoint] = field(default_factory=list)
    best_episode: int | None = None  # episode of the kept table when keep_best
    seed: int = 0
    mission_episodes: list[int] = field(default_factory=list)  # episodes each run mission took
    polish_episodes: int = 0

    def to_dict(self) -> dict:
        return {
            "episodes": self.episodes, "steps": self.steps, "seconds": self.seconds,
            "learning_success_rate": self.learning_successes / self.episodes if self.episodes else 0.0,
            "missions_total": self.missions_total, "missions_run": self.missions_run,
            "missions_empty_skipped": self.missions_empty_skipped,
            "missions_unsampleable": self.missions_unsampleable, "missions_capped": self.missions_capped,
            "best_episode": self.best_episode, "seed": self.seed, "polish_episodes": self.polish_episodes,
            "episodes_per_mission_mean": (sum(self.mission_episodes) / len(self.mission_episodes)
                                          if self.mission_episodes else None),
            "curve": [[c.episode, c.success] for c in self.curve],
        }


def evaluate(q: np.ndarray, cfg: LearningConfig, tests: int | None = None, seed: int = TEST_SEED,
             flags: np.ndarray | None = None, heading: str | None = None) -> EvalResult:
    """Greedy success over ``tests`` test episodes (default: the config's report_tests). If ``flags``
    (int64, one per test) is given, it receives 1 for each test that succeeded. ``heading`` is the
    measure the start headings are drawn from, "floor" or "image" (default: the config's
    ``evaluation.test_heading``); test i has the same position and target under both."""
    tests = cfg.evaluation.report_tests if tests is None else int(tests)
    if tests < 1:
        raise ValueError(f"tests: must be >= 1, got {tests}")
    heading = cfg.evaluation.test_heading if heading is None else heading
    if heading not in K.HEADING_MEASURES:
        raise ValueError(f"heading: one of {', '.join(K.HEADING_MEASURES)}, got {heading!r}")
    check_table(q, cfg)
    P = K.env_params(cfg)
    outcomes = np.zeros(5, dtype=np.int64)
    first = np.zeros(1, dtype=np.int64)
    k = min(cfg.evaluation.tests, tests)  # the paper's test count: the first k of the same starts
    steps = K.evaluate_greedy(np.ascontiguousarray(q, dtype=np.float64), P, tests, seed,
                              cfg.lem.max_start_tries, K.HEADING_MEASURES.index(heading), outcomes, k, first,
                              flags if flags is not None else np.zeros(0, dtype=np.int64))
    named = {K.OUTCOME_NAMES[i]: int(outcomes[i]) for i in range(1, 5)}
    return EvalResult(tests, named["success"], int(steps), named, int(first[0]), k, heading)


def significantly_better(q_new: np.ndarray, q_old: np.ndarray, cfg: LearningConfig) -> bool:
    """Paired test on ``acceptance_tests`` fresh episodes (the same starts for both tables): is the
    new table's success higher by more than ``acceptance_z`` standard errors of the paired difference?"""
    n = cfg.evaluation.acceptance_tests
    a, b = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    evaluate(q_new, cfg, n, ACCEPTANCE_SEED, flags=a)
    evaluate(q_old, cfg, n, ACCEPTANCE_SEED, flags=b)
    d = (a - b).astype(np.float64)
    se = d.std(ddof=1) / np.sqrt(n) if n > 1 else 0.0
    return bool(d.mean() > 0 and d.mean() > cfg.evaluation.acceptance_z * se)


def check_table(q: np.ndarray, cfg: LearningConfig) -> None:
    want = (cfg.state.n_states, cfg.actions.n)
    if not isinstance(q, np.ndarray) or q.shape != want:
        raise ValueError(f"Q-table shape {getattr(q, 'shape', None)} does not match the layout {want}")


def warm_up(cfg: LearningConfig) -> tuple[float, int]:
    """Make the compiled kernel ready (numba compiles it, or loads it from its cache) on throwaway
    data: a one-episode training and a one-test evaluation. Returns (seconds, functions compiled)
    so that a timed run after it counts learning only; nothing of ``cfg``'s runs is touched."""
    from numba.core.registry import CPUDispatcher

    t0 = time.perf_counter()
    train(cfg, 0, max_episodes=1)
    evaluate(np.zeros((cfg.state.n_states, cfg.actions.n)), cfg, 1, 0)
    compiled = sum(sum(f.stats.cache_misses.values()) for f in vars(K).values() if isinstance(f, CPUDispatcher))
    return time.perf_counter() - t0, compiled


def train(cfg: LearningConfig, seed: int, q0: np.ndarray | None = None,
          max_episodes: int | None = None,
          on_mission: Callable[[int, int, int], None] | None = None) -> TrainResult:
    """Learn with SARSA(lambda) + LEM from ``q0`` (zero knowledge when None).

    on_mission(missions_done, missions_total, episodes) is called after every mission (progress bars).
    max_episodes stops early (for budgets and tests); the curriculum otherwise runs to its end."""
    t0 = time.perf_counter()
    P, L = K.env_params(cfg), K.learn_params(cfg)
    q = np.zeros((cfg.state.n_states, cfg.actions.n)) if q0 is None else np.array(q0, dtype=np.float64, copy=True)
    check_table(q, cfg)
    # (With mirror sharing a copied table keeps its left-right asymmetry: docs/tuning.md.)
    missions = missions_for(cfg)
    rng = K.new_rng(seed)
    n_buf = cfg.reward.max_steps + 2
    tr_s, tr_a, tr_e = np.zeros(n_buf, np.int64), np.zeros(n_buf, np.int64), np.zeros(n_buf)
    delta_t = cfg.lem.delta_t
    cap = cfg.lem.cap_factor * delta_t
    eps = cfg.epsilon
    ev = cfg.evaluation
    stats = np.zeros(4)
    progress = np.zeros(2, dtype=np.int64)
    hist = np.zeros(delta_t + 1)
    limit = max_episodes if max_episodes is not None else np.iinfo(np.int64).max
    every = ev.checkpoint_every
    curve: list[Checkpoint] = []
    best = {"success": -1.0, "q": None, "episode": None}

    def checkpoint() -> None:
        r = evaluate(q, cfg, ev.checkpoint_tests, VALIDATION_SEED)
        curve.append(Checkpoint(int(progress[1]), r.success_rate))
        if ev.keep_best and (best["q"] is None or r.success_rate > best["success"] + ev.keep_best_margin):
            best.update(success=r.success_rate, q=q.copy(), episode=int(progress[1]))

    if every or ev.keep_best:
        checkpoint()
    next_ck = every if every else None

    def run_until(want, lo, hi, dt, cap_, hist_, L_, eps_floor, eps_amp, end) -> int:
        """Chunks of one mission until it ends or episode ``end``, checkpointing on the way;
        returns the kernel's code for how the mission ended (0: ``end`` reached)."""
        nonlocal next_ck
        while True:
            budget = end - int(progress[1])
            if next_ck is not None:
                budget = min(budget, next_ck - int(progress[1]))
            code = K.lem_chunk(q, P, L_, want, lo, hi, dt, cap_, hist_, progress, budget, eps_floor, eps_amp,
                               eps.tau_episodes, cfg.lem.max_start_tries, rng, tr_s, tr_a, tr_e, stats)
            if next_ck is not None and progress[1] >= next_ck:
                checkpoint()
                next_ck += every
            if code != 0 or progress[1] >= end:
                return code

    counts = {"run": 0, "empty": 0, "unsampleable": 0, "capped": 0}
    mission_episodes: list[int] = []
    polished = 0
    reachable = [m for m in missions if m.reachable or not cfg.lem.skip_empty]
    counts["empty"] = len(missions) - len(reachable)
    for done, m in enumerate(reachable):
        if progress[1] >= limit:
            break
        progress[0] = 0
        hist[0] = K.mission_value(q, m.lo, m.hi)
        code = run_until(np.array(m.wanted, dtype=np.int64), m.lo, m.hi, delta_t, cap, hist, L,
                         eps.floor, eps.amplitude, limit)
        if code in (1, 2):
            mission_episodes.append(int(progress[0]))
        counts["run"] += code in (1, 2)
        counts["capped"] += code == 2
        counts["unsampleable"] += code == 3
        if on_mission is not None:
            on_mission(done + 1, len(reachable), int(progress[1]))
    if cfg.lem.polish_episodes and progress[1] < limit:
        # Polish: episodes from free starts (the test distribution's positions and targets, headings
        # uniform in the image as in every training start), no mission value and no shift rule
        # (delta_t > cap), a fixed epsilon if one is set.
        n = min(cfg.lem.polish_episodes, limit - int(progress[1]))
        fixed = cfg.lem.polish_epsilon >= 0
        progress[0] = 0
        start = int(progress[1])
        run_until(np.full(4, -1, dtype=np.int64), 0, 0, n + 1, n, np.zeros(n + 2),
                  L._replace(alpha=cfg.lem.polish_alpha), cfg.lem.polish_epsilon if fixed else eps.floor,
                  0.0 if fixed else eps.amplitude, start + n)
        polished = int(progress[1]) - start
    if (every or ev.keep_best) and (not curve or curve[-1].episode != progress[1]):
        checkpoint()
    final_q = q
    best_episode = None
    if ev.keep_best and best["q"] is not None:
        final_q, best_episode = best["q"], best["episode"]
        if q0 is not None and best_episode != curve[0].episode and ev.acceptance_tests:
            # Selection on checkpoints is noisy: a fresh paired test decides whether the copy goes.
            if not significantly_better(final_q, np.asarray(q0, dtype=np.float64), cfg):
                final_q, best_episode = np.array(q0, dtype=np.float64, copy=True), curve[0].episode
    return TrainResult(
        q=final_q, episodes=int(progress[1]), steps=int(stats[1]), seconds=time.perf_counter() - t0,
        learning_successes=int(stats[2]), missions_total=len(missions), missions_run=counts["run"],
        missions_empty_skipped=counts["empty"], missions_unsampleable=counts["unsampleable"],
        missions_capped=counts["capped"], curve=curve, best_episode=best_episode, seed=seed,
        mission_episodes=mission_episodes, polish_episodes=polished,
    )


__all__ = ["train", "evaluate", "TrainResult", "EvalResult", "Checkpoint", "Mission", "TEST_SEED", "VALIDATION_SEED"]
