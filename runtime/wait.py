"""The one bounded wait every other wait of odvs builds on.

``wait_until(pred, timeout_s, what)`` polls ``pred`` until it returns something truthy and returns
that value. It is bounded twice: by time (``timeout_s``) and by count (at most
``ceil(timeout_s / step_s) + 2`` calls of ``pred``), so neither a slow predicate nor a clock that
jumps can keep it going. When time runs out it raises ``WaitTimeout`` naming what it waited for,
how long, and (``detail``) the state it last saw, so a failure says what did not happen.

A wait is bounded by what it waits for: on a busy machine it simply takes longer to succeed, and
its timeout is only the point at which waiting longer would not help. Give timeouts with room.

Standard library only. The processes' own peer waits (``runtime.session``) and the test and bench
harness (``harness``) build on it.
"""
from __future__ import annotations

import math
import time
from typing import Callable, TypeVar

T = TypeVar("T")


class WaitTimeout(TimeoutError):
    """A bounded wait ended without its condition; the message names what was waited for."""


def wait_until(pred: Callable[[], T], timeout_s: float, what: str, step_s: float = 0.02, *,
               detail: Callable[[], object] | None = None, on_tick: Callable[[], None] | None = None) -> T:
    """The first truthy value of ``pred()`` within ``timeout_s`` seconds, polled every ``step_s``.

    ``pred`` is called at least once and once more at the deadline. ``on_tick()`` runs between
    polls (a status line, a check that the processes still run: what it raises ends the wait).
    On timeout: ``WaitTimeout("timed out after T s waiting for WHAT; last: DETAIL")``.
    """
    if not (timeout_s >= 0 and math.isfinite(timeout_s)):
        raise ValueError(f"wait_until({what!r}): timeout_s must be a finite number >= 0, got {timeout_s!r}")
    if not step_s > 0:
        raise ValueError(f"wait_until({what!r}): step_s must be > 0, got {step_s!r}")
    max_polls = math.ceil(timeout_s / step_s) + 1
    start = time.monotonic()
    deadline = start + timeout_s
    for _ in range(max_polls):
        value = pred()
        if value:
            return value
        if on_tick is not None:
            on_tick()
        left = deadline - time.monotonic()
        if left <= 0:
            break
        time.sleep(min(step_s, left))
    value = pred()  # at the deadline: a condition met while we slept still counts
    if value:
        return value
    msg = f"timed out after {time.monotonic() - start:.1f} s (bound {timeout_s:g} s) waiting for {what}"
    if detail is not None:
        try:
            msg += f"; last: {detail()}"
        except Exception as exc:  # noqa: BLE001 - the timeout is the error to report
            msg += f"; (detail failed: {exc!r})"
    raise WaitTimeout(msg)
