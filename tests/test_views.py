"""What the agent and the world show in Rerun, tested as plain functions (no processes): the policy
picture, the ring, the world map, the blueprint, and the hub's start/stop."""
from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.wait import wait_until
from agent.config import preset
from agent.image_state import observe_image
from agent.view import AgentView, ViewConfig, policy_field, ring_strips
from protocol import messages as m
from viewer import recording as rv
from simworld.view import WorldView, map_xy
from simworld.world import load_world
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LCFG = preset("paper")


def test_policy_field_shows_the_greedy_action_of_every_learned_row():
    st, acts = LCFG.state, LCFG.actions
    q = np.zeros((st.n_states, acts.n))
    tu, tv, heading = 420.0, 240.0, 0.0
    # learn (by hand) only the rows of the grid points left of the camera centre: best action = fast, straight
    fast_straight = acts.n - 1 - len(acts.w_deg_s) // 2
    assert acts.pair(fast_straight) == (max(acts.v_mps), 0.0)
    rows = set()
    for v in np.arange(240 - 240 + 16, 240 + 240, 32):
        for u in np.arange(320 - 240 + 16, 320, 32):
            obs = observe_image(st, float(u), float(v), heading, tu, tv)
            if obs.state < st.lost_index:
                rows.add(obs.state)
    for s in rows:
        q[s, fast_straight] = 1.0
    origins, vectors, colours = policy_field(q, LCFG, tu, tv, heading, step_px=32)
    # arrows exactly at the grid points whose state was learned (some right of centre share a class)
    drawn = {tuple(o) for o in origins}
    for v in np.arange(16, 480, 32):
        for u in np.arange(80 + 16, 560, 32):
            obs = observe_image(st, float(u), float(v), heading, tu, tv)
            want = obs.state < st.lost_index and obs.d > st.d_edges_px[0] and obs.state in rows
            assert ((float(u), float(v)) in drawn) == want, (u, v)
    assert any(o[0] < 320 for o in origins) and len(drawn) < 150
    for (du, dv), c in zip(vectors, colours):
        assert du == pytest.approx(22.0) and dv == pytest.approx(0.0)  # full speed along the heading
        assert c == (255, 255, 255)  # straight on
    # a turning action is coloured by its jog's sign
    q2 = np.zeros_like(q)
    slow_left = 0  # v_min, w = -60 deg/s
    for s in rows:
        q2[s, slow_left] = 1.0
    _, vec2, col2 = policy_field(q2, LCFG, tu, tv, heading, step_px=32)
    assert all(c == (0, 0, 255) for c in col2)
    assert all(math.hypot(*v) == pytest.approx(22.0 * min(LCFG.actions.v_mps) / max(LCFG.actions.v_mps)) for v in vec2)


def test_policy_field_of_an_empty_table_is_empty():
    q = np.zeros((LCFG.state.n_states, LCFG.actions.n))
    assert policy_field(q, LCFG, 400.0, 300.0, 1.0) == ([], [], [])


def test_ring_strips_are_the_zone_circles():
    strips = ring_strips(LCFG, 320.0, 240.0)
    assert len(strips) == len(LCFG.state.zone_edges_px)
    for r, strip in zip(LCFG.state.zone_edges_px, strips):
        radii = [math.hypot(u - 320.0, v - 240.0) for u, v in strip]
        assert max(radii) == pytest.approx(r) and min(radii) == pytest.approx(r)
        assert strip[0] == pytest.approx(strip[-1])


def test_view_config_refuses_bad_values():
    with pytest.raises(ValueError, match="view.image_every"):
        ViewConfig(image_every=0)
    with pytest.raises(ValueError, match="view.jpeg_quality"):
        ViewConfig(jpeg_quality=101)


def test_agent_view_logs_image_at_the_reduced_rate_and_only_changed_gates(tmp_path):
    path = tmp_path / "a.rrd"
    viewer = rv.Viewer(f"save:{path}", "t")
    view = AgentView(viewer, "va1", LCFG, 320.0, 240.0, ViewConfig(image_every=4))
    img = np.zeros((480, 640, 3), np.uint8)
    for i in range(12):
        det = m.Detection(agent="va1", robot="r1", seq=i + 1, frame_seq=i, t=0.1 * i, seen=True, u=300.0 + i, v=200.0,
                          heading=0.5, confidence=0.9, radius_px=40.0, zone=1)
        view.frame(img, det)
    gate = m.Gate(peer="va2", u=500.0, v=240.0, peer_u=100.0, peer_v=240.0, zone=4, peer_zone=4, samples=5)
    for _ in range(3):
        view.gates(m.GateReport(agent="va1", t=1.0, gates=(gate,)))
    view.target("practice", 400.0, 300.0)
    view.target("practice", 400.0, 300.0)
    view.target(None)
    viewer.close()
    data = rv.read_rrd(path)
    assert len(rv.values(data, rv.image("va1"), "EncodedImage:blob")) == 3  # frames 1, 5, 9
    assert len(rv.values(data, rv.detection("va1"), "Points2D:positions")) == 12
    assert len(rv.values(data, rv.gates("va1"), "Points2D:positions")) == 1
    assert rv.values(data, rv.gates("va1"), "Points2D:labels")[0].value == ["gate to va2"]
    assert len(rv.values(data, rv.target("va1"), "Points2D:positions")) == 1
    ring = rv.values(data, rv.ring("va1"), "LineStrips2D:strips")
    assert len(ring) == 1 and ring[0].sim is None  # static
    track = rv.values(data, rv.track("va1"), "LineStrips2D:strips")
    # redrawn with the image (frames 5 and 9; at frame 1 one point is no line), holding every sighting so far
    assert [len(t.value[0]) for t in track] == [5, 9]


def test_world_view_draws_the_map_from_truth(tmp_path):
    world = load_world(ROOT / "tests" / "data" / "world_two.toml")
    path = tmp_path / "w.rrd"
    viewer = rv.Viewer(f"save:{path}", "t")
    view = WorldView(viewer, world, path_points=5)
    view.static()
    for i in range(8):
        cams = tuple(m.CameraTruth(camera=c.id, visible=(i % 2 == 0), u=1.0, v=2.0, heading=0.0) for c in world.cameras)
        view.update(m.Truth(robot="r1", t=0.2 * i, x=0.1 * i, y=0.5, yaw=0.0, v=0.1, w=0.0, collided=False,
                            rescues=0, cameras=cams))
    viewer.close()
    data = rv.read_rrd(path)
    cams = rv.values(data, rv.world("cameras"), "Points2D:positions")
    assert cams[0].value == [map_xy(c.x_m, c.y_m) for c in world.cameras]
    assert rv.values(data, rv.world("cameras"), "Points2D:labels")[0].value == [c.id for c in world.cameras]
    robot = rv.values(data, rv.world("robot/r1"), "Points2D:positions")
    assert [r.value[0] for r in robot] == [pytest.approx(map_xy(0.1 * i, 0.5)) for i in range(8)]
    assert [r.sim for r in robot] == pytest.approx([0.2 * i for i in range(8)])
    labels = [r.value[0] for r in rv.values(data, rv.world("robot/r1"), "Points2D:labels")]
    assert "nobody" in labels[1] and all(c.id in labels[0] for c in world.cameras)
    paths = rv.values(data, rv.world("path/r1"), "LineStrips2D:strips")
    assert len(paths[-1].value[0]) == 5  # bounded by path_points


def _views(node):
    if hasattr(node, "class_identifier"):
        yield node
    for child in getattr(node, "contents", None) or ():
        if not isinstance(child, str):
            yield from _views(child)


def test_blueprint_lays_out_every_agent_robot_and_the_world():
    views = {(v.class_identifier, v.origin) for v in _views(rv.system_blueprint(["va1", "va2"], ["r1"]).root_container)}
    for a in ("va1", "va2"):
        assert ("2D", rv.camera(a)) in views
        assert all(("TimeSeries", rv.learning(a, s)) in views for s in rv.LEARNING_SERIES)
        assert ("TextLog", rv.events(a)) in views
    assert ("2D", rv.WORLD) in views
    assert ("StateTimeline", "/robots") in views
    assert ("TextLog", rv.robot_events("r1")) in views


def test_hub_serves_and_stops(tmp_path):
    from viewer.hub import Hub, HubError
    from runtime.session import free_port
    import urllib.request

    port = free_port()
    hub = Hub(port=port, web_port=free_port(), bind="127.0.0.1", log_path=tmp_path / "hub.log").start()
    try:
        urls = hub.urls()
        assert urls["grpc"] == f"rerun+http://127.0.0.1:{port}/proxy"
        assert urls["web"].endswith("?url=" + "rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" + f"{port}%2Fproxy")
        assert "--cors-allow-origin" in hub.command() and f"http://127.0.0.1:{hub.web_port}" in hub.command()
        page = urllib.request.urlopen(f"http://127.0.0.1:{hub.web_port}/", timeout=5).read()
        assert b"<html" in page.lower() or b"<!doctype" in page.lower()
        with pytest.raises(HubError, match="already in use"):
            Hub(port=port, web_port=hub.web_port, bind="127.0.0.1").start()
    finally:
        code = hub.stop()
    assert code is not None  # it exited
    assert hub.stop() is None


def test_the_view_worker_never_blocks_drops_when_full_and_survives_a_failing_call():
    import threading
    import time

    from agent.view import ViewWorker

    entered, gate = threading.Event(), threading.Event()
    calls, errors = [], []

    class Slow:
        def frame(self, i):
            entered.set()
            gate.wait(5.0)
            calls.append(i)

        def boom(self):
            raise RuntimeError("bad archetype")

    w = ViewWorker(Slow(), capacity=3, on_error=lambda what, exc: errors.append((what, str(exc))))
    w.submit("frame", 0)
    assert entered.wait(5.0)  # the thread is stuck in call 0
    t0 = time.perf_counter()
    for i in range(1, 9):  # 3 fit in the queue, 5 are dropped
        w.submit("frame", i)
    w.submit("boom")  # dropped too: the queue is full
    assert time.perf_counter() - t0 < 0.05  # submit never waited
    assert w.dropped == 6
    gate.set()
    wait_until(lambda: len(calls) == 4, 10.0, "the call in progress and the 3 queued ones run")
    w.submit("boom")
    w.submit("frame", 99)
    w.close()
    assert calls == [0, 1, 2, 3, 99]
    assert errors == [("boom", "bad archetype")] and w.failed == 1


def test_an_agent_with_the_viewer_off_never_imports_rerun():
    import subprocess
    import sys

    code = ("import sys\n"
            "from agent.node import VisionAgent\n"
            "from agent.settings import AgentConfig\n"
            "a = VisionAgent(AgentConfig())\n"
            "r = a.report\n"
            "assert r.view is None and r.view_worker is None and not r.viewer.enabled\n"
            "r.viewer.close()\n"
            "print('rerun' in sys.modules, 'rerun_bindings' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=str(ROOT), capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]


def _cors(port: int, origin: str) -> str | None:
    """The Access-Control-Allow-Origin the hub's gRPC-web endpoint answers a browser's preflight with."""
    import urllib.request

    req = urllib.request.Request(f"http://127.0.0.1:{port}/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages",
                                 method="OPTIONS", headers={"Origin": origin, "Access-Control-Request-Method": "POST",
                                                            "Access-Control-Request-Headers": "content-type,x-grpc-web"})
    with urllib.request.urlopen(req, timeout=5) as r:
        return r.headers.get("access-control-allow-origin")


@pytest.mark.parametrize("bind", ["127.0.0.1", "0.0.0.0"])
def test_the_hub_lets_its_own_web_page_in_and_nobody_else(tmp_path, bind):
    """The browser loads the viewer from the web port and talks to the gRPC port: another origin, so
    the hub must allow exactly the page's origins (a preflight is what the browser asks)."""
    from viewer.hub import Hub
    from runtime.session import free_port

    port, web = free_port(), free_port()
    with Hub(port=port, web_port=web, bind=bind, cors=("https://ops.example:8443",)) as hub:
        for origin in (f"http://127.0.0.1:{web}", f"http://localhost:{web}", "https://ops.example:8443"):
            assert _cors(hub.port, origin) == origin
        assert _cors(hub.port, "http://evil.example:1234") is None
        # reachable from other machines: the page under whatever name they use, on the web port only
        lan = _cors(hub.port, f"http://camera-3.lab:{web}")
        assert lan == (f"http://camera-3.lab:{web}" if bind == "0.0.0.0" else None)
        assert _cors(hub.port, f"http://camera-3.lab:{web + 1}") is None
