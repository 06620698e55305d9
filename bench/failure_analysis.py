"""Where greedy policies fail, and how many test starts no policy can save.

    python -m bench.failure_analysis [--preset paper] [--seeds 3] [--depth 3]

1. Ceiling: for each of the 2000 test starts, a depth-limited search over the slow and medium turning
   actions (8 of 15) asks whether any action sequence survives ``depth`` steps (or reaches the goal).
   A start where none does is doomed for every policy: the robot at the rim heading out, or touching
   the tripod. (A lower bound on doom: the search omits the fast actions, which never help there.)
2. Failures of trained policies, by outcome and by the zone the episode started in.
"""
from __future__ import annotations

import argparse
import collections

import numpy as np
from numba import njit

from agent import kernel as K
from agent.config import preset
from agent.train import TEST_SEED, train

SEARCH_ACTIONS = np.array([0, 4, 2, 1, 3, 5, 9, 7], dtype=np.int64)  # slow turns first, then medium


@njit(cache=True)
def _survives(P, x, y, psi, tu, tv, depth, rng, actions):
    if depth == 0:
        return True
    pose = np.empty(3)
    for a in actions:
        pose[0], pose[1], pose[2] = x, y, psi
        st, r, s = K.env_step(pose, a, tu, tv, P, rng)
        if st == K.SUCCESS:
            return True
        if st == K.RUNNING and _survives(P, pose[0], pose[1], pose[2], tu, tv, depth - 1, rng, actions):
            return True
    return False


@njit(cache=True)
def doomed_starts(P, n, seed, depth, actions, max_tries):
    rng = np.empty(1, dtype=np.uint64)
    start = np.empty(5)
    flags = np.zeros(n, np.int64)
    for i in range(n):
        K.episode_rng(seed, i, rng)
        K.sample_start(P, rng, -1, -1, -1, -1, max_tries, start)
        if not _survives(P, start[0], start[1], start[2], start[3], start[4], depth, rng, actions):
            flags[i] = 1
    return flags


def failures(cfg, seeds: int, tests: int = 2000):
    P = K.env_params(cfg)
    by_outcome: collections.Counter = collections.Counter()
    by_start_zone: collections.Counter = collections.Counter()
    for seed in range(seeds):
        q = train(cfg, seed).q
        rng = np.empty(1, dtype=np.uint64)
        start = np.empty(5)
        buf = np.empty((cfg.reward.max_steps + 2, 4))
        for i in range(tests):
            K.episode_rng(TEST_SEED, i, rng)
            s0 = K.sample_start(P, rng, -1, -1, -1, -1, cfg.lem.max_start_tries, start)
            _, status = K.greedy_path(q, P, start[0], start[1], start[2], start[3], start[4], rng, buf)
            if status != K.SUCCESS:
                name = K.OUTCOME_NAMES[status]
                by_outcome[name] += 1
                by_start_zone[(name, f"Z{cfg.state.decode(s0)[1] + 1}")] += 1
    return by_outcome, by_start_zone


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--depth", type=int, default=3)
    ap.add_argument("--tests", type=int, default=2000)
    args = ap.parse_args(argv)
    cfg = preset(args.preset)
    flags = doomed_starts(K.env_params(cfg), args.tests, TEST_SEED, args.depth, SEARCH_ACTIONS, cfg.lem.max_start_tries)
    print(f"ceiling: {int(flags.sum())} of {args.tests} test starts ({100 * flags.mean():.2f}%) cannot survive "
          f"{args.depth} steps with any slow or medium action sequence")
    outcome, zones = failures(cfg, args.seeds, args.tests)
    print(f"failures of preset {args.preset} over {args.seeds} seeds x {args.tests} tests: {dict(outcome)}")
    for (name, zone), n in sorted(zones.items()):
        print(f"  {name:10s} starting in {zone}: {n}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
