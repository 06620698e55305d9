"""Smoke test of ``bench.codec``: a tiny run (``--quick``) times every message type with both codecs
and prints a well-formed table and JSON object. Timings are not asserted: they are the benchmark's
output (docs/bench/codec.txt); what is asserted is that both codecs were run on the same bytes."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from bench import codec as B
from protocol.messages import MESSAGE_TYPES

REPO = Path(__file__).resolve().parents[1]


def _run(*args: str) -> str:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    return subprocess.run([sys.executable, "-m", "bench.codec", "--quick", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300, check=True).stdout


def test_quick_json_covers_every_message_type_with_both_codecs():
    res = json.loads(_run("--json"))  # exactly one JSON object on stdout
    assert res["quick"] is True and res["repeat"] == 1
    assert [r["type"] for r in res["rows"]] == list(MESSAGE_TYPES)
    for r in res["rows"]:
        assert r["bytes"] > 0
        for op in ("decode", "encode", "build"):
            t = r[op]
            assert t["old_us"] > 0 and t["new_us"] > 0
            assert abs(t["ratio"] - t["old_us"] / t["new_us"]) < 1e-6 * t["ratio"]
    assert [r["case"] for r in res["refused"]] == ["NaN in u", "key seq twice", "a command on this key"]
    text = B.format_report(res)
    for r in res["rows"]:
        assert f"| `{r['type']}` |" in text
    for word in ("ratio = old / new", "load average", "decode old", "build new", "refused detections"):
        assert word in text


def test_quick_table_is_printed():
    out = _run()
    assert out.count("\n| `") == len(MESSAGE_TYPES) and "refused detections" in out


def test_the_refusal_cases_are_refused_by_both_codecs():
    for label, data in B._refusals():
        for codec in (B.old, B.new):
            B._refuse(codec, data)()  # raises AssertionError if the codec accepted it
