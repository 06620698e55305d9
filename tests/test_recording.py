"""The Rerun door (protocol.recording): off costs nothing, save writes what was logged, and a live
agent's recording can be read back without a viewer (rerun.chunk.RrdReader)."""
from __future__ import annotations

import datetime
import math
from collections import defaultdict
from pathlib import Path

import pytest

from protocol import recording as rv
from simworld.operator import Site

ROOT = Path(__file__).resolve().parent.parent


def read_rrd(path) -> dict:
    """{entity path: [(sim seconds or None, component, value), ...]} of every recording in path."""
    from rerun.chunk import RrdReader
    out = defaultdict(list)
    reader = RrdReader(str(path))
    for entry in reader.recordings():
        for ch in reader.stream(store=entry).to_chunks():
            for row in ch.to_record_batch().to_pylist():
                t = row.get(rv.TIMELINE)
                if isinstance(t, datetime.timedelta):
                    t = t.total_seconds()
                for k, v in row.items():
                    if k != "rerun.controls.RowId" and k not in ch.timeline_names:
                        out[ch.entity_path].append((t, k, v))
    return dict(out)


@pytest.mark.parametrize("mode", ["save", "save:", "connect", "rrd:x", "on"])
def test_bad_modes_are_refused_with_the_forms_that_work(mode):
    with pytest.raises(rv.ViewerModeError, match="save:PATH"):
        rv.Viewer(mode)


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


@pytest.mark.timeout(120)
def test_a_live_agent_records_its_detections_and_decisions(tmp_path):
    path = tmp_path / "va1.rrd"
    with Site(tmp_path, time_scale=4.0) as site:
        site.start_world(ROOT / "tests" / "data" / "world_two.toml")
        site.start_bridge()
        assert site.wait(lambda o: "odvs/alive/sim" in o.alive and "odvs/alive/bridge/r1" in o.alive, 30, "up")
        site.start_agent("va1", policy=ROOT / "docs" / "first_agent_best.npz",
                         extra=["--rerun", f"save:{path}", "--rerun-id", "test-run"])
        assert site.wait(lambda o: o.leases and o.leases[-1][1].holder == "va1" and "va1" in o.status
                         and o.status["va1"].frames > 80, 40, "driving for 80 frames")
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
