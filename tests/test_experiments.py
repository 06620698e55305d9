"""The experiment runner end to end at its smallest size: files, rows, series and the table."""
import json

import pytest

from agent.cli import main
from agent.experiments import episodes_to, run_experiments
from agent.sizes import SIZES

ROW_KEYS = {"experiment", "scenario", "preset", "height_m", "start", "seeds", "episodes_mean", "success_mean",
            "success_std", "success_200_mean", "episodes_to_90", "episodes_to_95"}


def test_episodes_to_reads_the_first_crossing():
    curve = [[0, 0.1], [1000, 0.91], [2000, 0.89], [3000, 0.96]]
    assert episodes_to(curve, 0.90) == 1000 and episodes_to(curve, 0.95) == 3000 and episodes_to(curve, 0.99) is None


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    summary = run_experiments(SIZES["smoke"], out, workers=2, progress=False)
    return out, summary, json.loads((out / "results.json").read_text())


def test_rows_have_the_documented_fields(smoke):
    _, _, res = smoke
    rows = res["rows"]
    # first agent, then per scenario: one re-learning preset and the zero-start control
    assert [r["scenario"] for r in rows] == ["first"] + [s for s in ("T1", "T2", "T3", "T4", "T5", "T6") for _ in (0, 1)]
    for r in rows:
        assert ROW_KEYS <= set(r), ROW_KEYS - set(r)
        assert 0.0 <= r["success_mean"] <= 1.0 and r["episodes_mean"] > 0
    transfer = [r for r in rows if r["experiment"] == "transfer"]
    assert all("jumpstart_success" in r and r["start"].startswith("sha256:") for r in transfer)
    t6 = next(r for r in transfer if r["scenario"] == "T6")
    assert t6["jumpstart_success"] < 0.2 and t6["adopted"] == {"mirrored": 1}
    first = rows[0]
    assert first["missions_empty_skipped"] == 312 and first["paper"]["episodes"].startswith("16,400")


def test_series_and_files(smoke):
    out, summary, res = smoke
    assert res["parameter_study"]["delta_t"][0]["delta_t"] == 14
    assert set(res["curves"]) >= {"first/paper", "T1/short-relearn", "T1/zero"}
    assert len(res["paths"]["first"]) == 3 and res["paths"]["first"][0]["path"]
    for name in ("results.json", "results.md", "first_agent_best.npz", "fig05_06_delta_t.png", "fig_learning_curves.png",
                 "fig11_13_paths.png"):
        assert (out / name).exists(), name
    md = (out / "results.md").read_text()
    assert "| first-agent | first | paper | zero | 1 |" in md and "16,400" in md
    assert summary["table"] in md


def test_experiment_command_prints_the_table(tmp_path, capsys):
    assert main(["experiment", "--size", "smoke", "--out", str(tmp_path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["table"].startswith("| experiment | scenario |") and len(data["rows"]) == 13
