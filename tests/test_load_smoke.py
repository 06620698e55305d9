"""The load layout and the load and soak benches (issue 6, load and soak).

Unit: the 16-camera world (``simworld/worlds/dvs16.toml``) has the shape the benches rely on, the
layout helpers of ``bench.load`` and the figures of ``bench.soak`` compute what they say.
Process-level (smoke): a tiny ``bench.load`` run (4 agents, 2 robots) and a tiny ``bench.soak`` run
(2 agents, 2 robots, 0.3 minutes) as programs, asserting on the JSON they write: well-formed, sane
(commands accepted, zero double controllers, no stuck lease, records kept) and every process they
started ended. The figures of the real runs are in docs/load.md, not asserted here.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bench.load import LoadConfig, group_of, select_world, world_toml
from bench.soak import group_figures, memory_figures, records_compare, status_compare
from protocol import messages as m
from simworld.render import Renderer
from simworld.world import camera_view, load_world, views_overlap

ROOT = Path(__file__).resolve().parent.parent
DVS16 = ROOT / "simworld" / "worlds" / "dvs16.toml"


@pytest.fixture(scope="module")
def dvs16():
    return load_world(DVS16)


# --- the layout -----------------------------------------------------------------------------------------
def test_dvs16_has_16_cameras_in_two_groups_of_8_and_2_robots(dvs16):
    assert len(dvs16.cameras) == 16
    assert [r.id for r in dvs16.robots] == ["r1", "r2"]
    groups = {r.id: [c.id for c in dvs16.cameras if group_of(c.id) == r.id] for r in dvs16.robots}
    assert {k: len(v) for k, v in groups.items()} == {"r1": 8, "r2": 8}


def test_each_robot_starts_inside_its_own_groups_views_only(dvs16):
    for r in dvs16.robots:
        seen_by = {c.id for c in dvs16.cameras if camera_view(c, r.x_m, r.y_m, 0.0)[0]}
        assert seen_by, f"{r.id} starts outside every view"
        assert {group_of(c) for c in seen_by} == {r.id}, f"{r.id} is seen by {seen_by}"


def test_neighbouring_views_overlap_and_no_view_overlaps_the_other_group(dvs16):
    pairs = views_overlap(dvs16)
    assert all(group_of(a) == group_of(b) for a, b in pairs), "a camera sees into the other robot's group"
    for r in dvs16.robots:
        group = [c for c in dvs16.cameras if group_of(c.id) == r.id]
        # grid neighbours (6 m apart) overlap
        for a in group:
            for b in group:
                if a.id < b.id and math.isclose(math.hypot(a.x_m - b.x_m, a.y_m - b.y_m), 6.0):
                    assert (a.id, b.id) in pairs or (b.id, a.id) in pairs, (a.id, b.id)
        # the overlap graph of the group is connected (every hand-over route exists)
        reach, todo = {group[0].id}, [group[0].id]
        while todo:
            x = todo.pop()
            for a, b in pairs:
                for u, v in ((a, b), (b, a)):
                    if u == x and v not in reach:
                        reach.add(v)
                        todo.append(v)
        assert reach == {c.id for c in group}


def test_two_robots_in_one_view_look_alike_which_is_why_the_groups_do_not_overlap(dvs16):
    # The world draws every robot in view in the same colours: an agent (one robot per view)
    # could not tell them apart. Measured: two red bodies in one frame.
    cam = dvs16.camera("r1c1")
    r1, r2 = dvs16.robots
    img = Renderer(cam, dvs16).render([(r1, 1.5, 0.0, 0.0), (r2, -1.5, 0.0, 0.0)], np.random.default_rng(0))
    red = ((img[:, :, 2] > 180) & (img[:, :, 1] < 90)).astype(np.uint8)
    import cv2
    _, _, stats, _ = cv2.connectedComponentsWithStats(red)
    bodies = [a for a in stats[1:, cv2.CC_STAT_AREA] if a >= 30]  # not single noise pixels
    assert len(bodies) == 2


def test_select_world_takes_the_first_cameras_of_each_group_and_round_trips(dvs16, tmp_path):
    small, owner = select_world(dvs16, 4, 2)
    assert [c.id for c in small.cameras] == ["r1c1", "r1c2", "r2c1", "r2c2"]
    assert owner == {"r1c1": "r1", "r1c2": "r1", "r2c1": "r2", "r2c2": "r2"}
    f = tmp_path / "w.toml"
    f.write_text(world_toml(small, 5.0))
    back = load_world(f)
    assert [c.id for c in back.cameras] == [c.id for c in small.cameras]
    assert all(c.fps == 5.0 for c in back.cameras)
    assert [(c.x_m, c.y_m, c.yaw_deg, c.camera.height_m) for c in back.cameras] == \
        [(c.x_m, c.y_m, c.yaw_deg, c.camera.height_m) for c in small.cameras]
    assert back.robots == small.robots


@pytest.mark.parametrize("agents, robots, match", [(17, 2, "group has 8"), (4, 3, "only 2 robots")])
def test_select_world_refuses_what_the_world_cannot_give(dvs16, agents, robots, match):
    with pytest.raises(ValueError, match=match):
        select_world(dvs16, agents, robots)


def test_a_camera_id_that_names_no_group_is_refused():
    with pytest.raises(ValueError, match="expected <robot>c<n>"):
        group_of("va1")


# --- the soak figures -------------------------------------------------------------------------------
def test_memory_growth_is_the_slope_over_the_second_half():
    # 0-30 min: warm-up from 100 to 160 MB; 30-60 min: +6 MB in 30 min = 12 MB/h
    samples = []
    for i in range(61):
        t = 60.0 * i
        rss = 100 + 2 * i if i <= 30 else 160 + 0.2 * (i - 30)
        samples.append({"wall": 1e9 + t, "procs": {"p": {"rss_mb": rss, "cpu_s": 0.0}}})
    fig = memory_figures(samples, threshold_mb_h=10.0, min_samples=3, min_span_s=300.0)["p"]
    assert fig["growth_mb_per_h"] == pytest.approx(12.0, abs=0.01)
    assert fig["verdict"] == "grows"
    assert memory_figures(samples, 15.0, 3, 300.0)["p"]["verdict"] == "ok"
    assert memory_figures(samples[:6], 15.0, 3, 300.0)["p"]["verdict"] == "too short"


def test_peer_memory_growth_is_per_generation_over_the_second_half():
    from bench.peer_memory import PeerMemoryConfig, per_generation

    # a first climb of 10 MB, then +2 MB per generation in shared memory only
    samples = [{"rss_mb": 100.0 + (10 if i else 0) + 2 * i, "anon_mb": 50.0 + (10 if i else 0),
                "shmem_mb": 2.0 * i, "locked_mb": 0.0} for i in range(9)]
    g = per_generation(samples)
    assert g == {"rss_mb": 2.0, "anon_mb": 0.0, "shmem_mb": 2.0, "locked_mb": 0.0}
    for bad in ({"generations": 1}, {"versions": 0}, {"gap_s": 0}, {"generations": 2.5}):
        with pytest.raises(ValueError, match="peer_memory."):
            PeerMemoryConfig(**bad)


def _status(agent, pid, version):
    return m.AgentStatus(agent=agent, robot="r1", t_wall=1.0, mode="idle", sees_robot=False, holder=False, epoch=0,
                         policy_id=pid, policy_version=version, policy_origin="file", episodes=0, success_window=0.0,
                         mission=-1, frames=0, frames_dropped=0, detect_ms=0.0, peers=0, gates=0, rejected=0)


def test_environment_groups_take_turns_in_start_order_and_bad_items_are_refused():
    c = LoadConfig(agent_env_groups=("A=1", "A=2 B=x=y"))
    assert [c.env_of(i) for i in range(5)] == [{}, {"A": "1"}, {"A": "2", "B": "x=y"}, {}, {"A": "1"}]
    assert LoadConfig().env_of(3) == {}
    for bad, match in (("A", "want NAME=VALUE"), ("1A=2", "want NAME=VALUE"), ("  ", "an empty group")):
        with pytest.raises(ValueError, match=rf"load\.agent_env_groups: {match}"):
            LoadConfig(agent_env_groups=(bad,))
    with pytest.raises(ValueError, match=r"load\.agent_env_groups: want a tuple of strings"):
        LoadConfig(agent_env_groups="A=1")
    for bad in (0, True):
        with pytest.raises(ValueError, match=r"load\.memtrace_snapshot_every"):
            LoadConfig(memtrace_snapshot_every=bad)


def test_group_figures_are_medians_per_environment_with_the_traced_agent_apart():
    def fig(slope, last):
        return {"growth_mb_per_h": slope, "rss_last_mb": last}
    memory = {"agent-a": fig(1.0, 200), "agent-b": fig(3.0, 210), "agent-c": fig(20.0, 190), "agent-d": fig(9.0, 300),
              "agent-e": fig(None, None)}
    private = {k: fig(v["growth_mb_per_h"] and v["growth_mb_per_h"] / 2, v["rss_last_mb"]) for k, v in memory.items()}
    agents = {"a": {"env": {}}, "b": {"env": {}}, "c": {"env": {"M": "2"}}, "d": {"env": {}, "memtrace": True},
              "e": {"env": {"M": "2"}}}
    procs = {"agent-a": {"cpu_pct_of_core": 5.0}, "agent-b": {"cpu_pct_of_core": 7.0}}
    g = group_figures(memory, private, agents, procs)
    assert g["default"] == {"agents": ["a", "b"], "growth_mb_per_h_median": 2.0, "growth_mb_per_h_max": 3.0,
                            "private_growth_mb_per_h_median": 1.0, "rss_last_mb_median": 205.0, "cpu_pct_median": 6.0}
    assert g["M=2"]["agents"] == ["c", "e"] and g["M=2"]["growth_mb_per_h_median"] == 20.0
    assert g["M=2"]["cpu_pct_median"] is None
    assert g["memtrace"]["agents"] == ["d"]


def test_memtrace_runs_a_module_records_what_python_holds_and_keeps_its_exit_code(tmp_path):
    from bench.memtrace import read, summary

    out = tmp_path / "m.jsonl"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    # the traced program: holds 8 MB for 1.2 s (memtrace records every 0.2 s), then exits 3
    code = "import time\nx = [bytearray(1 << 20) for _ in range(8)]\ntime.sleep(1.2)\nraise SystemExit(3)\n"
    (tmp_path / "holdmem.py").write_text(code)
    env["PYTHONPATH"] += os.pathsep + str(tmp_path)
    p = subprocess.run([sys.executable, "-m", "bench.memtrace", "--out", str(out), "--every-s", "0.2",
                        "--snapshot-every", "2", "--", "holdmem"], env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 3, p.stderr
    lines = read(out)
    assert len(lines) >= 3 and all(r["traced_mb"] >= 8.0 and r["rss_mb"] > r["traced_mb"] for r in lines), lines
    assert "top" in lines[0] and "top" not in lines[1] and "top" in lines[2]
    assert any(row[0].endswith("holdmem.py:2") and row[1] >= 8.0 for row in lines[0]["top"]), lines[0]["top"]
    s = summary(lines)
    assert s["records"] == len(lines) and s["traced_mb"][0] >= 8.0
    bad = subprocess.run([sys.executable, "-m", "bench.memtrace", "--out", str(out)], env=env, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "usage" in bad.stderr


def test_lost_records_are_named():
    start = {"a": {"version": 3}, "b": {"version": 1}}
    assert records_compare(start, {"a": {"version": 4}, "b": {"version": 1}}) == []
    lost = records_compare(start, {"a": {"version": 2}})
    assert lost == ["a: v2 at the end, v3 at the start", "b: no replica at the end (had v1)"]
    assert status_compare({"a": _status("a", "sha256:x", 2)}, {"a": _status("a", None, 0)}) == \
        ["a: no policy in its last status"]


# --- the benches as programs ------------------------------------------------------------------------
def _run(argv: list[str], out: Path, timeout: float) -> tuple[dict, subprocess.CompletedProcess]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-m", *argv, "--out", str(out)], cwd=str(ROOT), env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert out.exists(), f"no result; exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    return json.loads(out.read_text()), proc


def _assert_every_process_ended(res: dict) -> None:
    assert res["all_stopped"]
    for name, p in res["processes"].items():
        if name == "operator":
            continue
        assert p["exit_code"] == 0, (name, p)
        with pytest.raises(ProcessLookupError):
            os.kill(p["pid"], 0)


@pytest.mark.timeout(150)
def test_a_tiny_load_run_drives_both_robots_with_one_controller_each(tmp_path):
    res, proc = _run(["bench.load", "--agents", "4", "--robots", "2", "--duration", "10", "--sample-s", "2",
                      "--workdir", str(tmp_path / "w")], tmp_path / "load.json", 120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert set(res["agents"]) == {"r1c1", "r1c2", "r2c1", "r2c2"}
    assert set(res["processes"]) == {"world", "bridge-r1", "bridge-r2", "agent-r1c1", "agent-r1c2", "agent-r2c1",
                                     "agent-r2c2", "operator"}
    for name, p in res["processes"].items():
        assert p["cpu_pct_of_core"] is not None and 0 <= p["cpu_pct_of_core"] <= 200, (name, p)
        assert p["rss_mb"] and p["rss_mb"] > 10, (name, p)
    for r, v in res["robots"].items():
        assert v["commands_accepted"] > 0, r
        assert v["double_controller_moments"] == 0, r
        assert v["stuck_leases"] == [], r
        assert v["goals"]["sent"] >= 1, r
        assert v["lease_changes"].get("claim", 0) + v["lease_changes"].get("handoff", 0) >= 1, r
    holders = [a for a, v in res["agents"].items() if v["latency_ms"]["n"] > 0]
    assert {res["agents"][a]["robot"] for a in holders} == {"r1", "r2"}
    for a in holders:
        lat = res["agents"][a]["latency_ms"]
        assert 0 < lat["p50"] <= lat["p99"]
    for a, v in res["agents"].items():
        f = v["frames"]
        assert f is not None and f["received"] > 0, a
        assert f["handled"] == f["received"] - f["dropped_by_agent"]
        # the other robot's agents are normal traffic, not refusals, and not peers to hand over to
        # (a few refusals at start-up are lease states heard before their holder's token)
        assert v["rejected"] is not None and v["rejected"] <= 5, (a, v["rejected"])
        assert v["peers"] == 1, (a, v["peers"])
    _assert_every_process_ended(res)


@pytest.mark.timeout(150)
def test_a_tiny_soak_keeps_its_records_and_samples_memory(tmp_path):
    res, proc = _run(["bench.soak", "--agents", "2", "--robots", "2", "--minutes", "0.3", "--sample-s", "2",
                      "--peer-version-every-s", "4", "--workdir", str(tmp_path / "w"),
                      "--agent-env-group", "ODVS_SOAK_MARK=1", "--memtrace-agent", "r1c1", "--memtrace-every-s", "2",
                      "--memtrace-snapshot-every", "3"], tmp_path / "soak.json", 120)
    s = res["soak"]
    # side by side: r1c1 (first in start order) under bench.memtrace, r2c1 in the environment group
    groups = s["memory_groups"]
    assert groups["memtrace"]["agents"] == ["r1c1"] and groups["ODVS_SOAK_MARK=1"]["agents"] == ["r2c1"], groups
    assert res["agents"]["r2c1"]["env"] == {"ODVS_SOAK_MARK": "1"} and res["agents"]["r1c1"]["memtrace"]
    assert s["not_judged"] == ["agent-r1c1", "operator"]
    trace = s["memtrace"]["r1c1"]
    assert trace["records"] >= 2 and 10.0 < trace["traced_mb"][-1] < trace["rss_mb"][-1], trace
    # the stand-in peer's versions reached the agents: they re-serve its latest one
    assert s["peer_versions_published"] >= 3
    assert s["records_end"]["origins"]["soakpeer"]["version"] >= s["peer_versions_published"] - 1
    assert s["samples"] >= 8
    assert set(s["memory"]) == set(res["processes"])
    for name, v in s["memory"].items():
        assert v["rss_first_mb"] > 10 and v["growth_mb_per_h"] is not None, (name, v)
        assert v["verdict"] == "too short"  # 18 s cannot tell growth from warm-up (min_fit_span_s)
        private = s["memory_private"][name]
        assert 0 < private["rss_last_mb"] <= v["rss_last_mb"], (name, private, v)  # RssAnon is part of VmRSS
    # Zenoh shared memory is off (the default): no process maps another's pool (docs/load.md)
    for name, mem in s["mem_samples"][-1].items():
        if name != "wall":
            assert mem["shmem_mb"] is not None and mem["shmem_mb"] < 1.0, (name, mem)
    # (r1c1 runs under tracemalloc and may publish its first record after the start query)
    assert "r2c1" in s["records_start"]["origins"] and {"r1c1", "r2c1"} <= set(s["records_end"]["origins"])
    assert s["lost_records"] == []
    assert s["records_end"]["unverified_replies"] == 0
    assert s["stuck_leases"] == 0
    assert s["verdict"] == "ok" and proc.returncode == 0, proc.stderr[-3000:]
    _assert_every_process_ended(res)
