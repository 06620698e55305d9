"""The paper preset's first agent under both test-heading measures (SPEC section 3), over many seeds.

    python -m bench.heading_measures [--seeds 40] [--workers 2] [--preset paper] [--json FILE]

Trains seeds 0..SEEDS-1 of the preset at 1.8 m and scores every table on the same 2000 test starts
(``agent.train.TEST_SEED``) twice: headings uniform on the floor (SPEC's test measure) and uniform
in the image (the older figures' measure); the two give each test the same position and target.
Prints the mean with its 95% confidence interval (Student t) and the sample SD of each, and the
seed-paired t test of floor against image: exactly the section "Test heading" of docs/results.md,
which ``odvs-agent experiment --size paper`` writes from the same seeds.
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from agent.config import preset
from agent.experiments import score_run, heading_comparison, heading_markdown


def run(preset_name: str = "paper", seeds: int = 40, workers: int = 2) -> dict:
    cfg = preset(preset_name)
    with ThreadPoolExecutor(workers) as ex:
        runs = list(ex.map(lambda seed: score_run(cfg, seed), range(seeds)))
    return heading_comparison(runs, cfg)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="The first agent under both test-heading measures.")
    ap.add_argument("--seeds", type=int, default=40, help="training seeds 0..SEEDS-1 (default 40)")
    ap.add_argument("--workers", type=int, default=2, help="parallel trainings (threads; default 2)")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--json", metavar="FILE", help="also write the comparison as JSON")
    a = ap.parse_args(argv)
    if a.seeds < 2 or a.workers < 1:
        ap.error("--seeds must be >= 2 and --workers >= 1")
    t = time.perf_counter()
    h = run(a.preset, a.seeds, a.workers)
    command = f"python -m bench.heading_measures --seeds {a.seeds}" + (
        f" --preset {a.preset}" if a.preset != "paper" else "")
    print("\n".join(heading_markdown(h, command)))
    print(f"\n({time.perf_counter() - t:.0f} s with {a.workers} workers)")
    if a.json:
        Path(a.json).write_text(json.dumps(h, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
