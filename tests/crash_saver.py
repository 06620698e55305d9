"""Helper of ``tests/test_save_crash.py``: saves the agent's own table over and over until killed.

    python tests/crash_saver.py STATE_DIR AGENT_ID START_VERSION

Loads ``<STATE_DIR>/<AGENT_ID>/policy.npz`` with ``load_own`` (the agent's restart path) and
prints ``loaded V`` (``loaded 0`` when there is no file yet), then saves versions START_VERSION,
START_VERSION+1, ... with ``save_own`` as fast as it can, printing ``saved N T`` (flushed) after
each completed save, T being ``time.monotonic_ns()`` (one clock for every process on Linux).

Version N's table is ``expected_table(N, shape, noise)``: every value is N (``q[:] = N``), plus,
with ``noise`` (env ``ODVS_CRASH_NOISE=1``), a deterministic fraction < 1e-3 drawn from a
generator seeded with N, which makes the file as large as a well-trained table (~0.7 MB
compressed instead of 2 kB) and the write ~10x longer. Either way a reader can tell exactly which
version it holds and that its table is intact.

With ``ODVS_CRASH_TRACE=1`` it also prints ``begin N T`` just before calling ``save_own`` and
``replacing N T`` / ``replaced N T`` around the ``os.replace`` inside it, so the test knows in
which phase the kill landed. With ``ODVS_CRASH_WAIT=1`` it prints ``ready`` once imported and
waits for a line on stdin before loading, so a test can keep a warm spare process; a number on
that line replaces START_VERSION (the spare was started before the test knew where to resume).
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from agent.config import preset  # noqa: E402
from agent.policy_store import load_own, save_own  # noqa: E402
from protocol.policy_record import make_record  # noqa: E402

PRESET = "paper"


def expected_table(version: int, shape: tuple[int, int], noise: bool) -> np.ndarray:
    q = np.full(shape, float(version))
    if noise:
        q += np.random.default_rng(version).random(shape) * 1e-3
    return q


def _say(*words: object) -> None:
    sys.stdout.write(" ".join(str(w) for w in words) + "\n")
    sys.stdout.flush()


def main(argv: list[str]) -> int:
    state_dir, agent_id, start = Path(argv[1]), argv[2], int(argv[3])
    trace = os.environ.get("ODVS_CRASH_TRACE") == "1"
    noise = os.environ.get("ODVS_CRASH_NOISE") == "1"
    lcfg = preset(PRESET)
    shape = (lcfg.state.n_states, lcfg.actions.n)
    path = state_dir / agent_id / "policy.npz"  # AgentConfig.own_policy_path
    if os.environ.get("ODVS_CRASH_WAIT") == "1":
        _say("ready")
        line = sys.stdin.readline()
        if not line.strip():
            return 0
        start = int(line)
    own = load_own(path, lcfg.layout_id)  # raises on a file that exists but does not verify
    _say("loaded", 0 if own is None else own.version)
    if trace:
        real_replace = os.replace
        current = [0]

        def traced_replace(src, dst, *a, **kw):
            _say("replacing", current[0], time.monotonic_ns())
            real_replace(src, dst, *a, **kw)
            _say("replaced", current[0], time.monotonic_ns())

        os.replace = traced_replace  # policy_file calls os.replace through the os module
    version = start
    while True:
        rec = make_record(expected_table(version, shape, noise), lcfg.layout_id, agent=agent_id,
                          preset=lcfg.name, version=version, episodes=version)
        if trace:
            current[0] = version
            _say("begin", version, time.monotonic_ns())
        save_own(path, rec)
        _say("saved", version, time.monotonic_ns())
        version += 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
