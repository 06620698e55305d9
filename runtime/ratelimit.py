"""One log limiter for every odvs process: a hostile or broken peer cannot flood a log.

Each kind of problem (a refused detection, a fenced command, a malformed wheel command...) is
counted, always. The first ``burst`` of a kind each get a line; after that, at most one line per
kind every ``interval_s`` wall seconds, saying how many were suppressed since the last one:

    va1: refused a lease state: ... (lease #1)
    va1: refused a lease state: ... (lease #4; 2 more suppressed)

``flush`` (at exit) writes one line per kind with suppressed lines still unreported and, when
``totals_label`` is set, the counts by kind. Thread-safe: every Zenoh callback thread of a
process shares one limiter. Only the standard library is used.

``TokenBucket`` is the budget of a served resource (an agent's record queries): ``rate_per_s``
tokens a second, at most ``burst`` saved up; ``take()`` spends one or says no.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class LogLimits:
    """How often a process writes a line about one kind of problem."""

    burst: int = 3  # the first this many of a kind are each logged
    interval_s: float = 5.0  # after that, at most one line per kind per this many wall seconds

    def __post_init__(self) -> None:
        if isinstance(self.burst, bool) or not isinstance(self.burst, int) or self.burst < 1:
            raise ValueError(f"log limits: burst must be an int >= 1, got {self.burst!r}")
        if not (isinstance(self.interval_s, (int, float)) and self.interval_s > 0):
            raise ValueError(f"log limits: interval_s must be > 0, got {self.interval_s!r}")


class RateLimitedLog:
    """Counts every problem by kind; logs a bounded number of lines about them (module docstring)."""

    def __init__(self, logger: logging.Logger, limits: LogLimits = LogLimits(), *, prefix: str = "",
                 echo: Callable[[str], None] | None = None, totals_label: str | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.logger = logger
        self.limits = limits
        self.prefix = prefix  # put before every line (e.g. "world: ")
        self.echo = echo  # also called with each line that is logged (e.g. a recording's event log)
        self.totals_label = totals_label  # flush() ends with "<label>: kind n, ..." when set
        self.clock = clock
        self.counts: dict[str, int] = {}
        self._last_line: dict[str, float] = {}  # kind -> clock time of its last line
        self._suppressed: dict[str, int] = {}  # kind -> problems since its last line, not logged
        self._lock = threading.Lock()

    def warn(self, kind: str, text: str) -> str | None:
        """Count one problem of ``kind``; log ``text`` unless the limit says not now. Returns the
        line written, or None when it was suppressed."""
        now = self.clock()
        with self._lock:
            n = self.counts.get(kind, 0) + 1
            self.counts[kind] = n
            if n > self.limits.burst and now - self._last_line.get(kind, -math.inf) < self.limits.interval_s:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return None
            skipped = self._suppressed.pop(kind, 0)
            self._last_line[kind] = now
        line = f"{self.prefix}{text} ({kind} #{n}" + (f"; {skipped} more suppressed" if skipped else "") + ")"
        self.logger.warning("%s", line)
        if self.echo is not None:
            self.echo(line)
        return line

    def flush(self) -> None:
        """One line per kind with suppressed problems still unreported, then the totals by kind."""
        with self._lock:
            pending, self._suppressed = self._suppressed, {}
            counts = dict(self.counts)
        for kind, skipped in sorted(pending.items()):
            self.logger.warning("%s%d more %s lines suppressed (%d in all)", self.prefix, skipped, kind, counts[kind])
        if self.totals_label and counts:
            self.logger.info("%s%s: %s", self.prefix, self.totals_label, self.summary())

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def summary(self) -> str:
        """``kind n, kind n, ...`` sorted by kind, or ``none``."""
        with self._lock:
            return ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items())) or "none"


class TokenBucket:
    """``rate_per_s`` tokens a second, at most ``burst`` held (full at the start); thread-safe."""

    def __init__(self, rate_per_s: float, burst: int, clock: Callable[[], float] = time.monotonic) -> None:
        if not (isinstance(rate_per_s, (int, float)) and rate_per_s > 0 and math.isfinite(rate_per_s)):
            raise ValueError(f"token bucket: rate_per_s must be a finite number > 0, got {rate_per_s!r}")
        if isinstance(burst, bool) or not isinstance(burst, int) or burst < 1:
            raise ValueError(f"token bucket: burst must be an int >= 1, got {burst!r}")
        self.rate_per_s, self.burst, self.clock = float(rate_per_s), burst, clock
        self._tokens = float(burst)
        self._at = clock()
        self._lock = threading.Lock()

    def take(self) -> bool:
        """Spend one token: True, or False (nothing spent) when none is left."""
        with self._lock:
            now = self.clock()
            self._tokens = min(float(self.burst), self._tokens + (now - self._at) * self.rate_per_s)
            self._at = now
            if self._tokens < 1.0:
                return False
            self._tokens -= 1.0
            return True
