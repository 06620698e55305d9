"""The Rerun door (viewer.recording): off costs nothing, save writes what was logged, and a live
agent's recording can be read back without a viewer (rerun.chunk.RrdReader)."""
from __future__ import annotations

import math
import re
import statistics
from pathlib import Path

import pytest

from viewer import recording as rv
from simworld.world import camera_view, load_world

ROOT = Path(__file__).resolve().parent.parent


def read_rrd(path) -> dict:
    """{entity path: [(sim seconds or None, component, value), ...]} of the recordings in path."""
    return {e: [(r.sim, r.component, r.value) for r in rows] for e, rows in rv.read_rrd(path).items()}


@pytest.mark.parametrize("mode", ["save", "save:", "rrd:x", "on", "", "off,save:a.rrd", "save:a.rrd,,"])
def test_bad_modes_are_refused_with_the_forms_that_work(mode):
    with pytest.raises(rv.ViewerModeError, match="save:PATH"):
        rv.Viewer(mode)


@pytest.mark.parametrize("mode, why", [("connect:http://h:9876/proxy", "rerun[+]http://HOST"),
                                       ("connect:rerun+http://h:9876", "rerun[+]http://HOST"),
                                       ("serve:abc", "TCP port"), ("serve:0", "TCP port"),
                                       ("serve:9876,serve:9877", "one serve")])
def test_bad_hub_modes_say_what_is_wrong(mode, why):
    with pytest.raises(rv.ViewerModeError, match=why):
        rv.parse_mode(mode)


def test_modes_parse_into_sinks():
    assert rv.parse_mode("off") == []
    assert rv.parse_mode("connect") == [("connect", "rerun+http://127.0.0.1:9876/proxy")]
    assert rv.parse_mode("serve") == [("serve", "9876")]
    assert rv.parse_mode("save:out/a.rrd, connect:rerun+http://10.0.0.5:9876/proxy") == [
        ("save", "out/a.rrd"), ("connect", "rerun+http://10.0.0.5:9876/proxy")]
    assert rv.save_path("connect,save:x.rrd") == "x.rrd"
    with pytest.raises(ValueError, match="agent.rerun: "):
        rv.check_mode("bogus", "agent.rerun")


def test_off_does_nothing():
    v = rv.Viewer("off")
    assert not v.enabled
    v.time(1.0)
    v.point(rv.detection("va1"), 1.0, 2.0)
    v.text(rv.events("va1"), "x")
    v.close()


def test_save_writes_what_was_logged(tmp_path):
    path = tmp_path / "a.rrd"
    v = rv.Viewer(f"save:{path}", recording_id="t1")
    for i in range(3):
        v.time(0.5 * i)
        v.point(rv.detection("va1"), 10.0 + i, 20.0)
        v.scalar(rv.learning("va1", "episodes"), i)
    v.text(rv.events("va1"), "hello")
    v.state(rv.driver("r1"), "va1")
    v.close()
    data = read_rrd(path)
    pts = [(t, val) for t, k, val in data[rv.detection("va1")] if k == "Points2D:positions"]
    assert pts == [(0.0, [[10.0, 20.0]]), (0.5, [[11.0, 20.0]]), (1.0, [[12.0, 20.0]])]
    assert [val for _, k, val in data[rv.learning("va1", "episodes")] if k == "Scalars:scalars"] == [[0.0], [1.0], [2.0]]
    assert any(val == ["hello"] for _, k, val in data[rv.events("va1")] if k == "TextLog:text")
    assert any(val == ["va1"] for _, k, val in data[rv.driver("r1")] if k == "StateChange:state")


@pytest.mark.timeout(300)
def test_a_live_agent_records_its_detections_and_decisions(tmp_path, make_site):
    path = tmp_path / "va1.rrd"
    site = make_site(time_scale=4.0)
    site.start_world(ROOT / "tests" / "data" / "world_two.toml")
    site.start_bridge()
    site.wait_up(timeout_s=60)
    site.start_agent("va1", policy=ROOT / "docs" / "first_agent_best.npz",
                     extra=["--rerun", f"save:{path}", "--rerun-id", "test-run"])
    site.wait(lambda o: o.leases and o.leases[-1][1].holder == "va1" and "va1" in o.status
              and o.status["va1"].frames > 80, 90, "driving for 80 frames")
    with site.obs.lock:
        truth = list(site.obs.truth)
    assert site.stop("agent-va1") == 0
    data = read_rrd(path)
    dets = [(t, val[0]) for t, k, val in data[rv.detection("va1")] if k == "Points2D:positions"]
    assert len(dets) > 20
    # every recorded sighting is where the world says the robot was (same simulated time)
    by_t = {round(tr.t, 3): tr for tr in truth}
    checked = 0
    for t, (u, v) in dets:
        tr = by_t.get(round(t, 3))
        cam = tr and next(c for c in tr.cameras if c.camera == "va1")
        if cam and cam.visible:
            assert math.hypot(u - cam.u, v - cam.v) < 3.0
            checked += 1
    assert checked >= 5
    texts = [val[0] for _, k, val in data[rv.events("va1")] if k == "TextLog:text"]
    assert any("granted control of r1" in x for x in texts), texts
    assert rv.heading("va1") in data


LEASE_LINE = re.compile(r"lease r1: holder (\S+) epoch (\d+) \((\w+)\)$")


@pytest.mark.timeout(300)
def test_the_whole_system_forms_one_recording_that_matches_the_bridges_lease_log(tmp_path, make_site):
    """World, bridge and two agents each save their part of one recording; read back, the files
    hold every entity of the layout, the image stream runs at its reduced rate, and the driving
    agent's lane is exactly the bridge's lease log, in step with the agents' own grant events."""
    rdir = tmp_path / "rerun"
    world = load_world(ROOT / "tests" / "data" / "world_two.toml")
    only = {"va1": (-1.0, 0.5), "va2": (8.0, 1.0)}
    for va, (x, y) in only.items():
        other = next(c for c in world.cameras if c.id != va)
        assert camera_view(world.camera(va), x, y, 0.0)[0] and not camera_view(other, x, y, 0.0)[0]
    site = make_site(time_scale=4.0, rerun_dir=rdir, rerun_id="sys-test")
    site.start_world(ROOT / "tests" / "data" / "world_two.toml")
    site.start_bridge()
    site.wait_up(timeout_s=60)
    site.place(2.75, 0.0, 0.0)  # both views: the agents find their gate
    for i, va in enumerate(("va1", "va2")):
        site.start_agent(va, policy=ROOT / "docs" / "first_agent_best.npz", seed=i + 3)
    site.wait(lambda o: o.leases and o.leases[-1][1].holder in ("va1", "va2") and
              all(a in o.status and o.status[a].frames > 60 for a in ("va1", "va2")), 90, "one drives")
    first = site.obs.leases[-1][1].holder
    second = "va2" if first == "va1" else "va1"
    site.wait(lambda o: o.status[first].episodes >= 2, 90, f"{first} ends two episodes")
    site.place(*only[second], 0.0)  # only the other agent sees it now: the first lets go, the other claims
    site.wait(lambda o: o.leases[-1][1].holder == second, 90, f"{second} drives")
    site.wait_sim_s(8.0, 60, f"8 simulated s of {second} driving")
    codes = site.close()
    assert all(c == 0 for c in codes.values()), codes
    files = {p.stem: p for p in rdir.glob("*.rrd")}
    assert set(files) == {"world", "bridge", "agent-va1", "agent-va2"}
    from rerun.chunk import RrdReader
    for p in files.values():
        ids = {(e.application_id, e.recording_id) for e in RrdReader(str(p)).recordings()}
        assert ids == {(rv.APP_ID, "sys-test")}, (p, ids)  # one recording across processes
    data = rv.read_rrd(*files.values())

    # the world's map: static geometry once, the robot at 5 Hz of simulated time
    for name in ("cameras", "views", "tripods"):
        rows = rv.values(data, rv.world(name), "Points2D:positions" if name != "views" else "LineStrips2D:strips")
        assert len(rows) == 1 and rows[0].sim is None, name
    robot = rv.values(data, rv.world("robot/r1"), "Points2D:positions")
    gaps = [b.sim - a.sim for a, b in zip(robot, robot[1:])]
    assert len(robot) > 50 and abs(statistics.median(gaps) - 0.2) < 0.03

    for va in ("va1", "va2"):
        images = rv.values(data, rv.image(va), "EncodedImage:blob")
        dets = rv.values(data, rv.detection(va), "Points2D:positions")
        assert len(images) > 10 and len(dets) > 50
        assert bytes(images[0].value[0][:2]) == b"\xff\xd8"  # JPEG
        # one JPEG per 5 frames the agent handles (10 fps), whatever else the machine does: typically
        # 0.5 s sim apart (more when a busy machine makes the agent drop frames; the world's frame
        # times jitter when it runs late), and at least one per 5 frames with a sighting
        assert statistics.median(b.sim - a.sim for a, b in zip(images, images[1:])) > 0.5 - 0.06
        assert len(images) >= len(dets) / 5 - 1, (len(images), len(dets))
        assert len(rv.values(data, rv.ring(va), "LineStrips2D:strips")) == 1
        assert rv.values(data, rv.heading(va), "Arrows2D:vectors")
        assert rv.values(data, rv.track(va), "LineStrips2D:strips")
        assert rv.values(data, rv.gates(va), "Points2D:labels")[-1].value == [f"gate to {'va2' if va == 'va1' else 'va1'}"]
        texts = [r.value[0] for r in rv.values(data, rv.events(va), "TextLog:text")]
        assert any(f"{va}: granted control of r1" in t for t in texts), texts
    for va in ("va1", "va2"):  # one point per ended episode, as many as the agent says it ended at exit
        ended = int(re.search(rf"odvs-agent {va}: stopped; episodes (\d+)",
                              (tmp_path / "logs" / f"agent-{va}.log").read_text()).group(1))
        counts = [r.value[0] for r in rv.values(data, rv.learning(va, "episodes"), "Scalars:scalars")]
        assert counts == list(range(1, ended + 1)), (va, counts, ended)
        for name in rv.LEARNING_SERIES:
            assert len(rv.values(data, rv.learning(va, name), "Scalars:scalars")) == ended, (va, name)
    assert len(rv.values(data, rv.learning(first, "episodes"), "Scalars:scalars")) >= 2  # waited for above
    assert rv.values(data, rv.policy(first), "Arrows2D:vectors")

    # who drives: the bridge's lane is its lease log, holder by holder
    lane = [r.value[0] for r in sorted(rv.values(data, rv.driver("r1"), "StateChange:state"), key=lambda r: r.wall)]
    log_holders = [mt.group(1) for line in (tmp_path / "logs" / "bridge.log").read_text().splitlines()
                   if (mt := LEASE_LINE.search(line))]
    assert [h if h != "none" else "-" for h in log_holders] == lane
    assert lane[0] == "-" and first in lane and lane[-1] in (second, "-")
    assert lane.index(first) < len(lane) - 1 - lane[::-1].index(second)
    # ... and in step with the agents' own events on the shared wall timeline
    lane_rows = sorted(rv.values(data, rv.driver("r1"), "StateChange:state"), key=lambda r: r.wall)
    for va in ("va1", "va2"):
        grants = [r.wall for r in rv.values(data, rv.events(va), "TextLog:text") if "granted control" in r.value[0]]
        changes = [r.wall for r in lane_rows if r.value[0] == va]
        for g in grants:
            assert min(abs(g - c) for c in changes) < 0.5
