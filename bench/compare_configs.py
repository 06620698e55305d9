"""Compare learning configurations over seeds: mean greedy success (2000 tests) and episodes.

    python -m bench.compare_configs '{"NAME": {TOML-like overrides}, ...}' [SEEDS] [WORKERS]
           [--first-seed N] [--stream test|validation]

Each value is a dict as ``agent.config.config_from_dict`` takes it (``{"preset": "paper", "sarsa":
{"lam": 0.5}}``); every configuration trains SEEDS seeds (0..SEEDS-1) and prints one line:
mean episodes, mean and spread of success, the worst seed, and the mean failure counts. This is how
the ``tuned`` preset was chosen (docs/tuning.md). ``--stream validation`` scores on the validation
starts instead of the test starts, and ``--first-seed`` moves to seeds never used before: a choice
made on one set of seeds and starts is confirmed on others.
"""
from __future__ import annotations

import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from agent.config import config_from_dict
from agent.train import TEST_SEED, VALIDATION_SEED, evaluate, train

FRESH_SEED = 0x0D5_5005  # starts that no training, checkpoint or report uses


def compare(variants: dict, seeds: int = 5, workers: int = 1, first_seed: int = 0,
            stream_seed: int = TEST_SEED) -> list[dict]:
    rows = []
    for name, over in variants.items():
        cfg = config_from_dict(over, source=name)

        def run(seed, cfg=cfg):
            r = train(cfg, seed)
            e = evaluate(r.q, cfg, 2000, stream_seed)
            return r.episodes, e.success_rate, e.outcomes

        t = time.time()
        with ThreadPoolExecutor(workers) as ex:
            res = list(ex.map(run, range(first_seed, first_seed + seeds)))
        s = [x[1] for x in res]
        row = {"name": name, "seeds": seeds, "episodes_mean": float(np.mean([x[0] for x in res])),
               "success_mean": float(np.mean(s)), "success_std": float(np.std(s)), "success_min": min(s),
               "fails_mean": {k: float(np.mean([x[2][k] for x in res])) for k in ("left_view", "hit_tripod", "timeout")},
               "seconds": time.time() - t}
        rows.append(row)
        f = row["fails_mean"]
        print(f"{name:28s} episodes {row['episodes_mean']:8.0f}  success {100 * row['success_mean']:6.2f} "
              f"± {100 * row['success_std']:4.2f}  min {100 * row['success_min']:5.1f}  "
              f"failures: left view {f['left_view']:.0f}, tripod {f['hit_tripod']:.0f}, timeout {f['timeout']:.0f} "
              f"({row['seconds']:.0f} s)", flush=True)
    return rows


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser(description="Compare learning configurations over seeds.")
    ap.add_argument("variants", help='JSON: {"NAME": {overrides}, ...}')
    ap.add_argument("seeds", nargs="?", type=int, default=5)
    ap.add_argument("workers", nargs="?", type=int, default=1)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--stream", choices=("test", "validation", "fresh"), default="test",
                    help="which starts score the runs: the report's test starts, the validation starts, or a "
                         "third set used by neither")
    a = ap.parse_args()
    compare(json.loads(a.variants), a.seeds, a.workers, a.first_seed,
            {"test": TEST_SEED, "validation": VALIDATION_SEED, "fresh": FRESH_SEED}[a.stream])
