"""The experiment runner end to end at its smallest size: files, rows, series and the table."""
import json

import pytest

from agent.cli import main
from agent.experiments import episodes_to, run_experiments
from agent.sizes import SIZES

ROW_KEYS = {"experiment", "scenario", "preset", "height_m", "start", "seeds", "episodes_mean", "success_mean",
            "success_sd", "success_ci95", "success_200_mean", "episodes_to_90", "episodes_to_95", "test_heading",
            "success_floor_mean", "success_image_mean", "success_image_ci95"}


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
    # the figures are on floor-uniform headings; the image-uniform ones are on the same starts beside them
    assert first["test_heading"] == "floor" and first["success_mean"] == first["success_floor_mean"]
    assert first["success_image_mean"] != first["success_floor_mean"]
    assert first["success_sd"] is None and first["success_ci95"] is None  # one seed: no spread, no interval
    assert res["test_heading"] == "floor" and res["source_policy"]["test_heading"] == "floor"
    assert res["heading"]["seeds"] == 1 and "floor_vs_image" not in res["heading"]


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
    assert "success % (2000 tests, floor heading), mean [95% CI]" in md and "sample SD" in md
    assert "## Test heading: uniform on the floor against uniform in the image" in md
    from agent.policy_file import load_policy
    assert load_policy(out / "first_agent_best.npz").notes["test_heading"] == "floor"


def _run(seed, success, success_image, episodes=20000):
    return {"seed": seed, "episodes": episodes, "success": success, "success_200": success,
            "success_floor": success, "success_image": success_image}


def test_rows_give_the_t_interval_and_the_sample_sd():
    from agent.config import preset
    from agent.experiments import _row, heading_comparison, heading_markdown, results_table
    runs = [_run(0, 0.93, 0.92), _run(1, 0.95, 0.94), _run(2, 0.97, 0.955)]
    row = _row("first-agent", "first", "paper", preset("paper"), "zero", runs)
    h = 4.302653 * 0.02 / 3 ** 0.5  # t_{0.975, 2} * sample SD / sqrt(3)
    assert row["success_mean"] == pytest.approx(0.95) and row["success_sd"] == pytest.approx(0.02)
    assert row["success_ci95"] == pytest.approx([0.95 - h, 0.95 + h], abs=1e-6)
    table = results_table({"rows": [row], "test_heading": "floor"})
    assert "| 95.0 [90.0, 100.0] | 2.0 | 93.8 [" in table
    cmp = heading_comparison(runs, preset("paper"))
    d = cmp["floor_vs_image"]  # differences 0.01, 0.01, 0.015: mean 0.011667
    assert d["diff"] == pytest.approx(0.035 / 3) and d["n"] == 3 and 0 < d["p"] < 0.05
    text = "\n".join(heading_markdown(cmp, "CMD"))
    assert "`CMD`" in text and "| uniform on the floor (SPEC) | 3 | 95.0 [90.0, 100.0] | 2.0 |" in text
    assert "floor-uniform scores higher at p < 0.05" in text


def test_an_older_results_file_still_renders():
    from agent.experiments import results_table
    old = {"experiment": "first-agent", "scenario": "first", "preset": "paper", "start": "zero", "seeds": 20,
           "episodes_mean": 22291.0, "episodes_std": 440.0, "success_mean": 0.939, "success_std": 0.02,
           "success_200_mean": 0.946, "episodes_to_90": 11650, "reached_90": 20, "episodes_to_95": None,
           "reached_95": 0}
    table = results_table({"rows": [old]})
    assert "success % (2000 tests, image heading)" in table and "| 22,291 ± 440 | - | 93.9 ± 2.0 | - | - |" in table


def test_heading_bench_prints_the_comparison(capsys):
    from bench.heading_measures import main as bench_main
    assert bench_main(["--seeds", "2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("`python -m bench.heading_measures --seeds 2`")
    assert "| uniform on the floor (SPEC) | 2 |" in out and "| uniform in the image (older figures) | 2 |" in out
    assert "Floor minus image, paired by seed:" in out


def test_experiment_command_prints_the_table(tmp_path, capsys):
    assert main(["experiment", "--size", "smoke", "--out", str(tmp_path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["table"].startswith("| experiment | scenario |") and len(data["rows"]) == 13
