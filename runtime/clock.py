"""The scaled clock every odvs process measures durations on (``--time-scale``)."""
from __future__ import annotations

import time


class ScaledClock:
    """Simulated seconds that run ``scale`` times faster than the wall clock, from 0 at creation
    (or from ``start``). Every duration in the safety core and the agent's control loop (lease,
    watchdog, control step) is measured on this clock, so a demo at 5x keeps its proportions.
    With scale 1 it is the plain monotonic clock: what a real robot uses."""

    def __init__(self, scale: float = 1.0, start: float = 0.0) -> None:
        if not scale > 0:
            raise ValueError(f"time scale must be > 0, got {scale!r}")
        self.scale = float(scale)
        self._m0 = time.monotonic()
        self._start = float(start)

    def now(self) -> float:
        return self._start + (time.monotonic() - self._m0) * self.scale

    def wall(self, sim_seconds: float) -> float:
        """Wall seconds that ``sim_seconds`` of this clock take."""
        return sim_seconds / self.scale

    def sleep(self, sim_seconds: float) -> None:
        if sim_seconds > 0:
            time.sleep(sim_seconds / self.scale)
