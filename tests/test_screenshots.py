"""docs/screenshots.py: the layouts it writes show the right views of the right entities, it finds
agents, robots, world and bridge from a run's files, the copies it opens have no blueprint of their
own, and a missing input or tool is refused with a message saying what to do. The last tests run the
headless viewer: one without a graphics adapter (it must say what to install), and one that takes
pictures (it needs a Vulkan driver, e.g. Mesa's software one)."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from viewer import recording as rv

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "docs" / "screenshots.py"


def load_script():
    spec = importlib.util.spec_from_file_location("docs_screenshots", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


S = load_script()


def views(part) -> list:
    """Every view of a blueprint or container, depth first."""
    root = getattr(part, "root_container", part)
    if hasattr(root, "contents") and not hasattr(root, "class_identifier"):
        return [v for c in root.contents for v in views(c)]
    return [root]


def kinds(bp) -> list[tuple[str, str]]:
    return [(type(v).__name__, str(v.origin)) for v in views(bp)]


def run(*args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120,
                          cwd=ROOT, env=env)


# --- synthetic recordings: the layout of viewer.recording, a few rows each ------------------------------
T0 = 1_800_000_000.0  # the first wall time of the synthetic runs (Unix seconds)


def write_run(where: Path, agents=("va1", "va2"), bridge=True, rid="t-shots") -> Path:
    where.mkdir(parents=True, exist_ok=True)
    t0 = T0
    world = rv.Viewer(f"save:{where / 'world.rrd'}", recording_id=rid, process="world")
    world.blueprint(list(agents), ["r1"])  # world.rrd carries the default layout, as in a demo
    world.points(rv.world("cameras"), [[0, 0], [2, 0]], labels=list(agents), static=True)
    for k in range(5):
        world.time(sim_s=k, wall_s=t0 + k)
        world.point(rv.world("robot/r1"), 0.1 * k, 0.0, label="r1")
    world.close()
    for n, a in enumerate(agents):
        v = rv.Viewer(f"save:{where / f'agent-{a}.rrd'}", recording_id=rid, process=a)
        v.strips(rv.ring(a), [[[0, 0], [640, 480]]], static=True)
        for k in range(3 + 2 * n):  # the second agent learns more
            v.time(sim_s=k, wall_s=t0 + k)
            v.point(rv.detection(a), 300 + k, 200)
            v.scalar(rv.learning(a, "return"), float(k))
            v.scalar(rv.learning(a, "epsilon"), 0.1)
        v.text(rv.events(a), f"{a}: granted control of r1")
        v.close()
    if bridge:
        b = rv.Viewer(f"save:{where / 'bridge.rrd'}", recording_id=rid, process="bridge")
        for k, who in enumerate(agents):
            b.time(wall_s=t0 + k)
            b.state(rv.driver("r1"), who)
            b.scalar(rv.command("r1", "v"), 0.2)
        b.text(rv.robot_events("r1"), "granted r1")
        b.close()
    return where


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    return write_run(tmp_path_factory.mktemp("demo") / "rerun")


def test_a_run_is_read_from_its_entity_paths(demo):
    inp = S.scan(S.find_recordings(demo))
    assert inp.agents == ["va1", "va2"] and inp.robots == ["r1"] and inp.world and inp.bridge
    assert inp.recording_ids == {"t-shots"}
    assert S.main_agent(inp) == "va2"  # the one with most learning points
    assert S.main_agent(inp, "va1") == "va1"
    with pytest.raises(S.Missing, match="va9"):
        S.main_agent(inp, "va9")
    assert S.event_entities(inp) == [rv.events("va1"), rv.events("va2"), rv.robot_events("r1")]


def test_the_layouts_show_the_right_views(demo):
    inp = S.scan(S.find_recordings(demo))
    shots, notes = S.plan(inp)
    by = {s.name: s for s in shots}
    assert list(by) == ["overview", "camera", "world", "drives", "learning", "events"] and not notes
    ov = kinds(by["overview"].blueprint)
    assert ("Spatial2DView", rv.camera("va1")) in ov and ("Spatial2DView", rv.camera("va2")) in ov
    assert ("Spatial2DView", rv.WORLD) in ov and ("StateTimelineView", "/robots") in ov
    assert ("TextLogView", "/") in ov
    assert kinds(by["camera"].blueprint) == [("Spatial2DView", rv.camera("va2"))]
    assert kinds(by["world"].blueprint) == [("Spatial2DView", rv.WORLD)]
    assert kinds(by["drives"].blueprint) == [("StateTimelineView", "/robots"), ("TimeSeriesView", "/robots")]
    assert kinds(by["learning"].blueprint) == [("TimeSeriesView", rv.learning("va2", s))
                                               for s in ("return", "epsilon")]  # the series it logged
    assert kinds(by["events"].blueprint) == [("TextLogView", "/")]
    for s in shots:  # every picture: the end of the wall timeline, panels out of the way
        bp = s.blueprint
        assert s.timeline == rv.WALL_TIMELINE, s.name
        assert bp.time_panel.timeline == rv.WALL_TIMELINE, s.name
        assert bp.blueprint_panel.state == "collapsed" and bp.selection_panel.state == "collapsed"
        assert bp.top_panel.state == ("expanded" if s.name == "overview" else "hidden"), s.name
    assert by["camera"].content == (rv.camera("va2") + "/**",) and by["overview"].content is None
    # what the viewer must report before a picture is taken: the layout's views, in any order
    assert S.layout_views(by["drives"].blueprint) == [("StateTimeline", "/robots"), ("TimeSeries", "/robots")]
    assert sorted(S.layout_views(by["overview"].blueprint)) == sorted(
        (v.class_identifier, str(v.origin)) for v in views(by["overview"].blueprint))
    import rerun.blueprint as rrb  # origins as the viewer reports them: no trailing slash

    assert S.layout_views(rrb.Blueprint(rrb.Horizontal(rrb.TimeSeriesView(origin="/train/first-agent/"),
                                                       rrb.TextLogView(origin="/")))) == [
        ("TimeSeries", "/train/first-agent"), ("TextLog", "/")]


def test_without_bridge_or_world_those_pictures_are_left_out(tmp_path):
    d = write_run(tmp_path / "rerun", agents=("va1",), bridge=False)
    (d / "world.rrd").unlink()
    inp = S.scan(S.find_recordings(d))
    shots, notes = S.plan(inp)
    assert [s.name for s in shots] == ["overview", "camera", "learning", "events"]
    assert any(n.startswith("drives:") for n in notes) and any(n.startswith("world:") for n in notes)
    assert ("Spatial2DView", rv.WORLD) not in kinds(shots[0].blueprint)


def test_the_copies_have_no_blueprint_and_only_the_entities_asked_for(demo, tmp_path):
    from rerun.chunk import RrdReader

    files = S.find_recordings(demo)
    assert RrdReader(str(demo / "world.rrd")).blueprints()  # the world's layout is in its file
    everything = S.recordings_only(files, tmp_path, "all")
    assert len(everything) == 1 and not RrdReader(str(everything[0])).blueprints()
    rows, ids = S.entity_rows(everything[0])
    assert ids == {"t-shots"} and rv.camera("va1") + "/detection" in rows and rv.driver("r1") in rows
    cam = S.recordings_only(files, tmp_path, "cam", (rv.camera("va1") + "/**",))
    rows, _ = S.entity_rows(cam[0])
    assert set(rows) == {rv.ring("va1"), rv.detection("va1")}
    # compacted by `rerun rrd optimize` (no viewer window): the same rows in fewer chunks
    small = S.recordings_only(files, tmp_path, "opt", rerun=S.rerun_binary())
    def data_rows(f):
        return {e: n for e, n in S.entity_rows(f)[0].items() if e != "/__properties"}

    assert data_rows(small[0]) == data_rows(everything[0]) and not RrdReader(str(small[0])).blueprints()
    chunks = [sum(1 for _ in RrdReader(str(f)).stream().to_chunks()) for f in (everything[0], small[0])]
    assert chunks[1] < chunks[0]
    assert not list(tmp_path.glob("*.raw.rrd"))


def test_offline_layouts(tmp_path):
    path = tmp_path / "run.rrd"
    v = rv.Viewer(f"save:{path}", recording_id="off")
    for run, last in (("first-agent/first/paper", 300), ("transfer/T1/paper-relearn", 200),
                      ("transfer/T1/short-relearn", 50), ("control-from-zero/T1/paper", 300)):
        for ep in range(0, last + 1, 50):
            v.step(rv.EPISODE_TIMELINE, ep)
            v.scalar(rv.train(run, "success_rate"), ep / 300)
    v.strips(rv.train("first-agent/first/paper", "paths/ring"), [[[0, 0], [1, 1]]], static=True)
    v.strips(rv.train("transfer/T1/paper-relearn", "paths/after/ring"), [[[0, 0], [1, 1]]], static=True)
    v.close()
    off = S.scan_offline(path)
    assert off.runs == ["control-from-zero/T1/paper", "first-agent/first/paper", "transfer/T1/paper-relearn",
                        "transfer/T1/short-relearn"]
    assert off.last_episode["transfer/T1/short-relearn"] == 50
    assert S.paths_group(off.path_groups) == "/train/first-agent/first/paper/paths"
    shots, notes = S.plan(None, off)
    assert [s.name for s in shots] == ["offline_curves", "offline_paths"] and not notes
    curves = views(shots[0].blueprint)
    assert [str(c.name) for c in curves] == ["first-agent", "transfer, paper-relearn", "transfer, short-relearn"]
    assert all(type(c).__name__ == "TimeSeriesView" for c in curves)
    assert kinds(shots[1].blueprint) == [("Spatial2DView", "/train/first-agent/first/paper/paths")]
    assert shots[0].blueprint.time_panel.timeline == rv.EPISODE_TIMELINE
    assert shots[0].timeline == shots[1].timeline == rv.EPISODE_TIMELINE


# --- what is missing is said ---------------------------------------------------------------------------------
def test_no_recordings_says_run_make_demo(tmp_path):
    for d in (tmp_path, tmp_path / "absent"):
        r = run("--recordings", str(d), "--out", str(tmp_path / "img"))
        assert r.returncode == 2, r.stderr
        assert "no recordings" in r.stderr and "make demo" in r.stderr and str(d) in r.stderr
    assert not (tmp_path / "img").exists()


def test_a_missing_offline_file_or_unknown_picture_is_refused(demo, tmp_path):
    r = run("--recordings", str(demo), "--offline", str(tmp_path / "none.rrd"), "--out", str(tmp_path / "img"))
    assert r.returncode == 2 and "no offline recording" in r.stderr
    r = run("--recordings", str(demo), "--only", "overview,selfie")
    assert r.returncode == 2 and "selfie" in r.stderr


def test_no_graphics_adapter_says_what_to_install(demo, tmp_path):
    """Vulkan only, and no Vulkan driver: the headless viewer exits at once; the script says what to install."""
    env = dict(os.environ, WGPU_BACKEND="vulkan", VK_ICD_FILENAMES=str(tmp_path / "none.json"),
               VK_DRIVER_FILES=str(tmp_path / "none.json"))
    r = run("--recordings", str(demo), "--out", str(tmp_path / "img"), "--only", "world", "--timeout", "60", env=env)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "no graphics adapter" in r.stderr and "apt-get install mesa-vulkan-drivers" in r.stderr
    assert "trying world once more" not in r.stderr  # a missing tool is not retried
    assert not (tmp_path / "img" / "world.png").exists()


# --- the viewer itself -------------------------------------------------------------------------------------------
@pytest.mark.skipif(not S.vulkan_drivers(), reason="needs a Vulkan driver (apt-get install mesa-vulkan-drivers)")
def test_pictures_are_taken_at_the_end_of_the_run(demo, tmp_path):
    from PIL import Image

    out = tmp_path / "img"
    shots = {s.name: s for s in S.plan(S.scan(S.find_recordings(demo)))[0]}
    r = run("--recordings", str(demo), "--out", str(out), "--only", "world,events", "--timeout", "90")
    if r.returncode == 2 and "no graphics adapter" in r.stderr:
        pytest.skip("the Vulkan driver found gives no graphics adapter here")
    assert r.returncode == 0, r.stdout + r.stderr
    for name in ("world", "events"):
        assert f"{name}.png: {shots[name].what} (cursor at the end of wall;" in r.stdout
        img = Image.open(out / f"{name}.png").convert("L")
        assert img.size == shots[name].size
        lo, hi = img.getextrema()
        assert hi - lo > 100, name  # something is drawn, not a blank window
    # in-process: the layout the viewer showed is the picture's, and the cursor is at the world's last time
    shot = shots["world"]
    shot.files = S.recordings_only(shot.files, tmp_path / "data", "w", shot.content, rerun=S.rerun_binary())
    got = S.take(shot, tmp_path / "again", tmp_path / "work", rerun=S.rerun_binary(), timeout=90)
    assert got.views == [("2D", rv.WORLD)]
    assert got.cursor == got.end and abs(got.end - (T0 + 4) * 1e9) < 1e3  # the last of the 5 world points (ns)
    assert (tmp_path / "again" / "world.png").is_file()
