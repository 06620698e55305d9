"""Smoke test of ``bench.learning_throughput``: a tiny run (``--quick``) prints a well-formed table and
JSON object, and the dense compiled baseline runs exactly the episodes of the reference learner (the
fairness the benchmark's ratios rest on). Timings are not asserted: they are the benchmark's output."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from agent.config import preset
from agent.reference import reference_train
from bench import learning_throughput as B

REPO = Path(__file__).resolve().parents[1]
KEYS = ["ours", "dense_compiled", "dense_numpy", "env_only"]


def test_quick_json_cli():
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    out = subprocess.run([sys.executable, "-m", "bench.learning_throughput", "--quick", "--json"], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=120, check=True)
    res = json.loads(out.stdout)  # exactly one JSON object on stdout
    assert res["quick"] is True and res["preset"] == "paper" and res["table_shape"] == [7680, 15]
    assert res["machine"]["cores_used"] == 1 and res["machine"]["numba_threads_config"] == 1
    assert res["machine"]["cpu_time_over_wall"] < 1.5  # one thread: CPU time cannot run far ahead of wall time
    assert "noisy" in res["note"]
    methods = {m["key"]: m for m in res["methods"]}
    assert list(methods) == KEYS
    for m in methods.values():
        assert m["steps"] > 0 and m["episodes"] > 0 and m["seconds"] > 0
        assert m["steps_per_s"] > 0 and m["ratio_vs_dense_numpy"] > 0
    assert methods["dense_numpy"]["ratio_vs_dense_numpy"] == 1.0
    assert res["compile"]["warmup_seconds"] > 0 and res["compile"]["cold_start_seconds"] is None
    assert res["training"]["whole"] is False and len(res["training"]["runs"]) == 3
    for a in res["agreement"].values():  # same seed, same prefix: the same episodes
        assert a["steps_ours"] == a["steps_baseline"]
        assert a["max_abs_q_diff"] < 1e-6
    assert res["agreement"]["dense_numpy_exact"]["identical"]
    assert set(res["targets"]) == {"ratio_vs_dense_numpy", "steps_per_s", "training_seconds_seed0"}

    text = B.format_report(res)
    for m in methods.values():
        assert m["method"] in text
    for word in ("steps/s", "x dense numpy", "cores used: 1", "noisy", "QUICK", "targets"):
        assert word in text


def test_dense_compiled_matches_reference():
    cfg = preset("paper")
    q_ref, ep_ref, st_ref = reference_train(cfg, 3, max_episodes=40)
    q, ep, st = B.dense_compiled_train(cfg, 3, max_episodes=40)
    assert (ep, st) == (ep_ref, st_ref)
    np.testing.assert_array_equal(q, q_ref)


def test_time_budget_stops_dense_compiled():
    assert B.dense_compiled_train(preset("paper"), 0, seconds=0.0)[1:] == (0, 0)
    _, ep, st = B.dense_compiled_train(preset("paper"), 0, seconds=0.05)
    assert ep >= 1 and st >= ep


def test_viewer_overhead_smoke():
    """``bench.viewer_overhead`` with tiny settings: it runs real agents with the viewer off and on,
    prints the table, the on/off ratio lines and the verdict, the on-agent's recording holds JPEG
    frames and detections (else the ratios would measure nothing), and both agents took the same
    decisions. Timings are not asserted."""
    import re

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    out = subprocess.run([sys.executable, "-m", "bench.viewer_overhead", "--frames", "30", "--repeats", "1",
                          "--loop", "40", "--breakdown", "20"], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout
    rows = {line.split()[0]: line for line in text.splitlines() if re.match(r"(off|on) +30 \|", line)}
    assert set(rows) == {"off", "on"}, text
    ratio = re.search(r"^ratio on/off: tick mean ([0-9.]+)x .*latency p50 ([0-9.]+)x +p99 ([0-9.]+)x"
                      r" .*CPU/tick ([0-9.]+)x", text, re.M)
    assert ratio and all(float(x) > 0 for x in ratio.groups()), text
    assert re.search(r"^  on: tick time (MET|MISSED) .*latency (MET|MISSED)", text, re.M), text
    rec = re.search(r"^recording on \(.*\): (\d+) EncodedImage frames, (\d+) detections, (\d+) headings", text, re.M)
    assert rec, text
    images, detections, headings = map(int, rec.groups())
    # 30 warm-up + 30 timed + 20 breakdown ticks, the robot always in view; JPEGs at a reduced rate.
    # Back to back the agent's view thread may lag and drop calls (by design), so at most 80.
    assert 0 < detections <= 80 and detections == headings and 0 < images <= detections, text
    assert "-> OK" in text and "same decisions in every variant: yes" in text
    assert "where the time goes" in text and "cv2.imencode" in text
