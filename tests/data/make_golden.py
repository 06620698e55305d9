"""Regenerate the golden Q-table of tests/test_sarsa.py (run from the repository root)."""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_sarsa import GOLDEN, golden_run  # noqa: E402

from agent.config import preset  # noqa: E402
from agent.reference import reference_train  # noqa: E402

r = golden_run()
q_ref, _, _ = reference_train(preset("paper"), 7, max_episodes=60)
assert np.abs(r.q - q_ref).max() < 1e-8, "compiled learner disagrees with the dense reference"
rows, cols = np.nonzero(r.q)
GOLDEN.write_text(json.dumps({"episodes": r.episodes, "steps": r.steps, "rows": rows.tolist(),
                              "cols": cols.tolist(), "values": r.q[rows, cols].tolist()}))
print(f"wrote {GOLDEN}: {len(rows)} non-zero entries, {r.episodes} episodes, {r.steps} steps")
