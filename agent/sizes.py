"""How big a run of the paper's experiments is (``odvs-agent experiment --size``): plain data, so the
command line can offer the sizes without loading the experiments themselves."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Size:
    name: str
    first_presets: tuple[str, ...]
    first_seeds: int
    transfer_presets: tuple[str, ...]
    transfer_seeds: int
    delta_t_grid: tuple[int, ...]
    delta_t_seeds: int
    alphas: tuple[float, ...]
    lambdas: tuple[float, ...]  # at gamma = 0.95 (paper Figs. 7-8)
    gammas: tuple[float, ...]  # at lambda = 0.1 (paper Figs. 9-10)
    triplet_seeds: int
    curve_every: int = 1000
    curve_tests: int = 1000


SIZES = {
    "smoke": Size("smoke", ("paper",), 1, ("short-relearn",), 1, (14,), 1, (0.5,), (0.02,), (0.9,), 1,
                  curve_every=2000, curve_tests=200),
    "demo": Size("demo", ("paper", "tuned"), 4, ("paper-relearn", "short-relearn"), 2,
                 (4, 8, 14, 20), 3, (0.2, 0.5, 0.8), (0.02, 0.1), (0.8, 0.9), 2),
    "paper": Size("paper", ("paper", "tuned"), 20, ("paper-relearn", "short-relearn"), 10,
                  (2, 4, 6, 8, 10, 12, 14, 16, 18, 20), 25,
                  (0.1, 0.3, 0.5, 0.7, 0.9), (0.0, 0.02, 0.1, 0.3), (0.8, 0.9, 0.95), 20),
}
