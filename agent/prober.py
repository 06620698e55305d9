"""The live agent's handle on its probe child (``agent.probe``): candidate tables are probed on the
learning problem in a child process, so the agent's own process never loads the offline kernel.

``Prober.start()`` spawns ``python -m agent.probe`` (it loads the kernel and probes a zero table
while the agent starts); ``probe(tables)`` sends one request and waits, at most ``timeout_s``, for
its answer: the success of each table and of the zero table, or None (the child failed, is not
ready in time, or answered garbage: the caller says so and decides). ``close()`` ends the child (the
one this object started, by its PID). Threads: one caller at a time (the frame loop).
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("odvs.agent")


class Prober:
    def __init__(self, preset: str, max_start_tries: int, tests: int, timeout_s: float) -> None:
        self.argv = [sys.executable, "-m", "agent.probe", "--preset", preset, "--max-start-tries",
                     str(max_start_tries), "--tests", str(tests)]
        self.timeout_s = timeout_s
        self.proc: subprocess.Popen | None = None
        self.zero: float | None = None
        self.why = ""  # why the last probe gave no answer
        self._lines: list[str] = []
        self._cv = threading.Condition()
        self._dir = tempfile.TemporaryDirectory(prefix="odvs-probe-")

    def start(self) -> None:
        root = str(Path(__file__).resolve().parent.parent)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True, env=env)
        threading.Thread(target=self._read, name="probe-reader", daemon=True).start()

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cv:
                self._lines.append(line)
                self._cv.notify_all()
        with self._cv:
            self._lines.append("")  # end of output: the child is gone
            self._cv.notify_all()

    def _next(self, deadline: float) -> dict | None:
        with self._cv:
            while not self._lines:
                left = deadline - time.monotonic()
                if left <= 0 or not self._cv.wait(left):
                    self.why = f"no answer within {self.timeout_s:g} s"
                    return None
            line = self._lines.pop(0)
        if not line:
            self.why = f"the probe process exited (code {self.proc.poll() if self.proc else None})"
            self._lines.append("")
            return None
        try:
            out = json.loads(line)
        except ValueError:
            self.why = f"the probe process answered {line[:80]!r}"
            return None
        return out if isinstance(out, dict) else None

    def probe(self, tables: list[np.ndarray]) -> tuple[list[float], float] | None:
        """The probe success of each table and of the zero table, or None (``why`` says why)."""
        if self.proc is None:
            self.why = "the probe process was not started"
            return None
        deadline = time.monotonic() + self.timeout_s
        if self.zero is None:
            ready = self._next(deadline)
            if ready is None or not isinstance(ready.get("zero"), (int, float)):
                self.why = self.why or f"the probe process did not get ready ({ready})"
                return None
            self.zero = float(ready["zero"])
        path = Path(self._dir.name) / "tables.npy"
        np.save(path, np.stack([np.asarray(q, dtype=np.float64) for q in tables]))
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write(f"{path}\n")
            self.proc.stdin.flush()
        except (OSError, ValueError) as exc:
            self.why = f"cannot reach the probe process: {exc}"
            return None
        out = self._next(deadline)
        if out is None:
            return None
        got = out.get("success")
        if not (isinstance(got, list) and len(got) == len(tables) and all(isinstance(v, (int, float)) for v in got)):
            self.why = f"the probe process answered {str(out)[:120]}"
            return None
        return [float(v) for v in got], self.zero

    def close(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            try:
                proc.stdin.close()  # end of requests: it exits by itself
                proc.wait(timeout=5.0)
            except (OSError, subprocess.TimeoutExpired):
                proc.kill()
                proc.wait(timeout=5.0)
        self._dir.cleanup()
