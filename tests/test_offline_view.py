"""Offline runs in a Rerun recording (agent.offline_view through odvs-agent --rerun): what is logged
is what the run's results hold, off costs nothing, and a bad mode is refused before any training."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import pytest

from agent.cli import main
from agent.config import preset
from agent.offline_view import MissionLog, curve_row, path_home, safe_id
from viewer import recording as rv

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results.json"  # a real experiments results file, checked in


def read_rrd(path) -> dict:
    """{entity path: [(episode or None (static), component, value), ...]} of every recording in path."""
    from rerun.chunk import RrdReader
    out = defaultdict(list)
    reader = RrdReader(str(path))
    for entry in reader.recordings():
        for ch in reader.stream(store=entry).to_chunks():
            for row in ch.to_record_batch().to_pylist():
                t = row.get(rv.EPISODE_TIMELINE)
                for k, v in row.items():
                    if k != "rerun.controls.RowId" and k not in ch.timeline_names:
                        out[ch.entity_path].append((t, k, v))
    return dict(out)


def scalars(data: dict, path: str) -> list[tuple[int, float]]:
    return sorted((t, v[0]) for t, k, v in data.get(path, []) if k == "Scalars:scalars")


def component(data: dict, path: str, name: str) -> list:
    return [v for _, k, v in data.get(path, []) if k == name]


def test_safe_ids_and_where_results_go():
    assert safe_id("a b", "c.d/e") == "a_b/c_d/e" and safe_id("T1", "paper-relearn") == "T1/paper-relearn"
    assert curve_row("first/tuned") == ("first-agent", "first", "tuned")
    assert curve_row("T3/zero") == ("control-from-zero", "T3", "paper")
    assert curve_row("T3/short-relearn") == ("transfer", "T3", "short-relearn")
    assert path_home("first") == ("first-agent/first/paper", "paths")
    assert path_home("T2/after") == ("transfer/T2/paper-relearn", "paths/after")


def test_train_logs_its_curve_missions_and_test_success(tmp_path, capsys):
    rrd = tmp_path / "rec" / "train.rrd"
    assert main(["train", "--seed", "1", "--max-episodes", "300", "--tests", "50", "--curve-every", "100",
                 "--curve-tests", "50", "--rerun", f"save:{rrd}", "--rerun-id", "t-offline", "--json"]) == 0
    out, err = capsys.readouterr()
    data = json.loads(out)  # stdout stays one JSON object; the rerun line goes to stderr
    assert f"rerun: saved {rrd} (open with: rerun {rrd})" in err
    assert data["rerun"]["mode"] == f"save:{rrd}" and data["rerun"]["seconds"] < 10

    # the same training again, in process: what the recording must hold
    from agent.train import train
    cfg = preset("paper")
    cfg = replace(cfg, evaluation=replace(cfg.evaluation, checkpoint_every=100, checkpoint_tests=50))
    missions = MissionLog()
    tr = train(cfg, 1, max_episodes=300, on_mission=missions)
    assert [c.episode for c in tr.curve] == [0, 100, 200, 300]

    rec = read_rrd(rrd)
    run = "/train/paper-seed1"
    assert scalars(rec, f"{run}/success_rate") == [(c.episode, c.success) for c in tr.curve]
    assert scalars(rec, f"{run}/missions") == [(ep, float(done)) for done, ep in missions.points]
    eps = [ep for _, ep in missions.points]
    assert scalars(rec, f"{run}/mission_episodes") == [(b, float(b - a)) for a, b in zip([0] + eps, eps)]
    assert scalars(rec, f"{run}/test_success_rate") == [(300, data["success_rate"])]
    assert f"{run}/success_rate_std" not in rec  # one run: no spread over seeds
    assert component(rec, f"{run}/success_rate", "SeriesLines:names") == [["paper-seed1: success (validation)"]]
    assert "300 episodes" in component(rec, f"{run}/events", "TextLog:text")[0][0]
    assert all(p.startswith("/train/") or p == "/__properties" for p in rec)


def test_experiment_results_are_logged_as_curves_and_paths(tmp_path, capsys):
    shutil.copy(RESULTS, tmp_path / "results.json")
    results = json.loads(RESULTS.read_text())
    rrd = tmp_path / "exp.rrd"
    assert main(["experiment", "--out", str(tmp_path), "--render-only", "--rerun", f"save:{rrd}"]) == 0
    out = capsys.readouterr().out
    assert f"rerun: saved {rrd} (open with: rerun {rrd})" in out and (tmp_path / "fig11_13_paths.png").exists()
    rec = read_rrd(rrd)

    for key, curve in results["curves"].items():
        run = "/train/" + "/".join(curve_row(key))
        assert scalars(rec, f"{run}/success_rate") == [(int(ep), m) for ep, m, _ in curve], key
        assert scalars(rec, f"{run}/success_rate_std") == [(int(ep), s) for ep, _, s in curve], key
    row = next(r for r in results["rows"] if r["scenario"] == "T2" and r["preset"] == "short-relearn")
    text = component(rec, "/train/transfer/T2/short-relearn/events", "TextLog:text")[0][0]
    assert f"{row['seeds']} seeds" in text and f"{100 * row['success_mean']:.1f}%" in text

    edges = preset("paper").state.zone_edges_px
    for key, paths in results["paths"].items():
        row_id, group = path_home(key)
        g = f"/train/{row_id}/{group}"
        ring = component(rec, f"{g}/ring", "LineStrips2D:strips")
        assert len(ring) == 1 and len(ring[0]) == len(edges)  # rim + zone circles, static
        rim = ring[0][-1]
        assert max(abs(((u - 320) ** 2 + (v - 240) ** 2) ** 0.5 - edges[-1]) for u, v in rim) < 1e-3
        for i, p in enumerate(paths):
            strips = [(t, v) for t, k, v in rec[f"{g}/{i}"] if k == "LineStrips2D:strips"]
            assert len(strips) == 1 and strips[0][0] is None  # static, one strip
            pts = strips[0][1][0]
            assert len(pts) == len(p["path"]), (key, i)
            assert pts[0] == pytest.approx(p["path"][0][:2]) and pts[-1] == pytest.approx(p["path"][-1][:2])
            assert len(component(rec, f"{g}/{i}/poses", "Points2D:positions")[0]) == len(p["path"])
            assert component(rec, f"{g}/{i}/target", "Points2D:positions") == [[pytest.approx(p["target"])]]


def test_off_writes_nothing_and_never_imports_rerun(tmp_path):
    code = (
        "import sys, json\n"
        "from agent.cli import main\n"
        "from agent.offline_view import log_experiments, log_training\n"
        "from viewer.recording import Viewer\n"
        "assert main(['train', '--max-episodes', '50', '--tests', '10', '--curve-every', '25', '--json']) == 0\n"
        "v = Viewer('off')\n"
        f"r = json.load(open({str(RESULTS)!r}))\n"
        "assert log_experiments(v, r) == {} and log_training(v, 'x', {'curve': [[0, 0.5]]}) == {}\n"
        "assert 'rerun' not in sys.modules, 'rerun imported'\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120,
                       env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert p.returncode == 0, p.stderr
    data = json.loads(p.stdout)
    assert "rerun" not in data and "rerun:" not in p.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [["train", "--max-episodes", "10"], ["experiment", "--size", "smoke"]])
@pytest.mark.parametrize("mode", ["save", "save:", "rrd:x.rrd", "serve:http"])
def test_a_bad_mode_is_refused_before_running(argv, mode, tmp_path, capsys):
    assert main(argv + ["--out", str(tmp_path / "o"), "--rerun", mode]) == 2
    err = capsys.readouterr().err
    assert "--rerun" in err and ("save:PATH" in err or "PORT" in err)
    assert not (tmp_path / "o").exists()
