"""Probe candidate tables on the learning problem, in a child process of a joining agent (offline
side: it runs the compiled kernel, which the live agent's process never loads).

``python -m agent.probe --preset NAME --max-start-tries N --tests K`` loads the kernel (numba
compiles it on a machine's first run, else loads it from its cache), probes a zero table, prints
one JSON line ``{"ready": true, "zero": Z}``, then answers each request line on stdin, the path of an
``.npy`` file holding a stack of tables (n, n_states, n_actions), with one JSON line
``{"success": [s_1, ..., s_n]}`` (greedy success of each table over K episodes of the probe stream,
``agent.transfer.PROBE_SEED``), or ``{"error": "..."}``. It exits at the end of stdin.
``agent.prober`` is the live side's handle on it.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

import numpy as np


def probe(q: np.ndarray, cfg, tests: int) -> float:
    """Greedy success of table ``q`` over ``tests`` episodes of the probe stream on ``cfg``'s
    learning problem. A writable copy: a record's table is read-only, and numba would load
    another specialisation of the kernel for a read-only array."""
    from .train import evaluate
    from .transfer import PROBE_SEED
    return evaluate(np.array(q, dtype=np.float64, order="C"), cfg, tests, PROBE_SEED).success_rate


def main(argv: list[str] | None = None) -> int:
    from .config import preset
    ap = argparse.ArgumentParser(prog="python -m agent.probe", description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", required=True)
    ap.add_argument("--max-start-tries", type=int, required=True)
    ap.add_argument("--tests", type=int, required=True)
    a = ap.parse_args(argv)
    cfg = preset(a.preset)
    cfg = replace(cfg, lem=replace(cfg.lem, max_start_tries=a.max_start_tries))
    zero = probe(np.zeros((cfg.state.n_states, cfg.actions.n)), cfg, a.tests)
    print(json.dumps({"ready": True, "zero": zero}), flush=True)
    for line in sys.stdin:
        try:
            tables = np.load(line.strip(), allow_pickle=False)
            if tables.ndim != 3 or tables.shape[1:] != (cfg.state.n_states, cfg.actions.n):
                raise ValueError(f"expected tables of shape (n, {cfg.state.n_states}, {cfg.actions.n}), "
                                 f"got {tables.shape}")
            out = {"success": [probe(q, cfg, a.tests) for q in tables]}
        except (OSError, ValueError) as exc:
            out = {"error": str(exc)[:300]}
        print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
