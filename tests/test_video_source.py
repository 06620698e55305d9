"""Video files of the simulator (simworld.video) read back as an agent's camera (agent.video_source),
the ring measured in them, and the [camera] configuration and ``run`` flags that choose them."""
from __future__ import annotations

import functools
import http.server
import json
import math
import threading
import time

import cv2
import numpy as np
import pytest

from agent.camera_source import CaptureConfig, locate_ring, parse_source
from agent.perception import Detector, DetectorConfig
from agent.ring_finder import RingNotFound, find_ring
from agent.settings import AgentConfig, agent_config_from_dict
from agent.video_source import VideoCaptureSource, VideoSourceError, to_agent_image
from simworld.video import record_video, truth_path
from simworld.world import DEMO_WORLD, load_world

OFFSET = (7.0, -4.0)
SECONDS, FPS = 3.0, 10.0


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    out = tmp_path_factory.mktemp("video") / "va1.avi"
    truth = record_video(load_world(DEMO_WORLD), "va1", SECONDS, out, fps=FPS, centre_offset=OFFSET)
    return out, truth


def _drain(src, limit_s=5.0):
    """Every frame the source offers until it is exhausted (taking each as it comes)."""
    got = []
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        c = src.take(timeout=0.05)
        if c is not None:
            got.append(c)
        elif src.exhausted:
            break
    return got


def test_record_video_file_and_ground_truth(video, tmp_path):
    out, truth = video
    assert json.loads(truth_path(out).read_text()) == truth
    assert truth_path(out) == out.with_suffix(".json")
    assert truth["frames"] == 30 and len(truth["truth"]) == 30 and truth["fourcc"] == "MJPG"
    assert truth["ring"]["cx"] == 327.0 and truth["ring"]["cy"] == 236.0
    assert all(f["visible"] for f in truth["truth"])
    steps = [math.hypot(b["x_m"] - a["x_m"], b["y_m"] - a["y_m"]) for a, b in zip(truth["truth"], truth["truth"][1:])]
    assert steps == pytest.approx([0.4 / FPS] * 29, rel=1e-3)  # 0.4 m/s on its circle
    cap = cv2.VideoCapture(str(out))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(FPS)
    n = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        assert img.shape == (480, 640, 3)
        n += 1
    cap.release()
    assert n == 30
    with pytest.raises(ValueError, match="no camera 'nope'.*va1"):
        record_video(load_world(DEMO_WORLD), "nope", 1.0, tmp_path / "x.avi")
    with pytest.raises(ValueError, match="cannot write .* codec 'ZZZZ'"):
        record_video(load_world(DEMO_WORLD), "va1", 0.2, tmp_path / "x.avi", fourcc="ZZZZ")
    (tmp_path / "a_file").write_text("")
    with pytest.raises(ValueError, match="not a directory"):
        record_video(load_world(DEMO_WORLD), "va1", 0.2, tmp_path / "a_file" / "x.avi")
    record_video(load_world(DEMO_WORLD), "va1", 0.2, tmp_path / "new" / "dir" / "x.avi")  # folders are made
    assert (tmp_path / "new" / "dir" / "x.avi").stat().st_size > 0


def test_record_video_command(tmp_path, capsys):
    from simworld.cli import main
    out = tmp_path / "c.avi"
    assert main(["record-video", "--camera", "va2", "--seconds", "0.5", "--out", str(out), "--fps", "8",
                 "--centre-offset=-3,4.5", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 4 and summary["ring"]["cx"] == 317.0 and summary["ring"]["cy"] == 244.5
    assert json.loads(truth_path(out).read_text())["camera"] == "va2"
    assert main(["record-video", "--seconds", "0", "--out", str(out)]) == 3
    assert "--seconds must be > 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["record-video", "--seconds", "1", "--out", str(out), "--centre-offset", "3"])


def test_reads_every_frame_paced_then_exhausted(video):
    out, truth = video
    src = VideoCaptureSource(f"file:{out}", fps=40.0)
    try:
        assert src.fps == 40.0 and src.frame_count == 30 and src.native_size == (640, 480)
        t0 = time.monotonic()
        got = _drain(src)
        wall = time.monotonic() - t0
        assert src.exhausted and src.end_reason == "end of file after 30 frames"
        assert src.received == 30 and len(got) + src.dropped == 30
        seqs = [c.seq for c in got]
        assert seqs == sorted(set(seqs)) and seqs[-1] == 29
        assert [c.t for c in got] == pytest.approx([s / 40.0 for s in seqs])
        assert wall >= 0.9 * 29 / 40.0  # paced: frame k is offered k / fps after the first
        assert all(c.image.shape == (480, 640, 3) and c.image.dtype == np.uint8 for c in got)
        assert all(abs(c.rx_wall - time.time()) < 10 for c in got)
        t1 = time.monotonic()
        assert src.take(timeout=0.1) is None  # exhausted: waits its timeout, returns None
        assert time.monotonic() - t1 >= 0.09
    finally:
        src.close()
    src = VideoCaptureSource(f"file:{out}")  # the file's own rate
    try:
        assert src.fps == pytest.approx(FPS) and "10 fps, 30 frames" in src.describe()
        c = src.take(timeout=1.0)
        assert c is not None and c.seq == 0 and c.t == 0.0
    finally:
        src.close()


def test_loop_keeps_counting(video):
    out, _ = video
    src = VideoCaptureSource(f"file:{out}", fps=200.0, loop=True)
    try:
        deadline = time.monotonic() + 5.0
        last = None
        while time.monotonic() < deadline and (last is None or last.seq < 45):
            last = src.take(timeout=0.1) or last
        assert last is not None and last.seq >= 45 and last.t == pytest.approx(last.seq / 200.0)
        assert not src.exhausted
    finally:
        src.close()
    assert src.exhausted and src.end_reason == "closed"


def test_detector_and_ring_on_the_video(video):
    """The agent-side helper (``locate_ring``, what ``ring = "auto"`` runs) finds the shifted ring; the
    detector with that ring finds the robot within a few px of the ground truth in every frame."""
    out, truth = video
    src = VideoCaptureSource(f"file:{out}", fps=60.0)
    try:
        ring = locate_ring(src, frames=5, timeout_s=5.0)
        assert math.hypot(ring.cx - 327.0, ring.cy - 236.0) < 1.0 and abs(ring.r - 240.0) < 2.0
        assert ring.frames == 5
        det = Detector(DetectorConfig(cx=ring.cx, cy=ring.cy, r_rim_px=min(ring.r, 240.0)))
        errs = []
        for c in _drain(src):
            s = det.detect(c.image)
            g = truth["truth"][c.seq]
            assert s.seen, c.seq
            errs.append(math.hypot(s.u - g["u"], s.v - g["v"]))
        assert len(errs) >= 10 and max(errs) < 2.0, errs
    finally:
        src.close()
    with pytest.raises(RingNotFound, match="no frame to measure it in"):
        locate_ring(src, frames=3, timeout_s=0.2)  # an exhausted source


def test_bad_sources_are_clear_errors(tmp_path):
    with pytest.raises(VideoSourceError, match=r"file:.*nope\.avi: no such file"):
        VideoCaptureSource(f"file:{tmp_path / 'nope.avi'}")
    with pytest.raises(VideoSourceError, match="is a directory"):
        VideoCaptureSource(f"file:{tmp_path}")
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video" * 100)
    with pytest.raises(VideoSourceError, match=r"junk\.avi: (cannot open the video file|opened, but no frame)"):
        VideoCaptureSource(f"file:{junk}")
    with pytest.raises(VideoSourceError, match="device:97: cannot open camera device 97 .*devices here"):
        VideoCaptureSource("device:97")
    with pytest.raises(VideoSourceError, match="cannot open the stream .*URL"):
        VideoCaptureSource("url:rtsp://127.0.0.1:9/none", open_timeout_s=1.0)
    for spec in ("file", "file:", "camera:0", "device:abc", "url:127.0.0.1/x", "", "zenoh:x"):
        with pytest.raises(ValueError, match="camera.source"):
            parse_source(spec)
    assert parse_source("device:/dev/video2") == ("device", "/dev/video2")
    assert parse_source("url:http://cam/video.mjpg") == ("url", "http://cam/video.mjpg")
    with pytest.raises(VideoSourceError, match="not an OpenCV source"):
        VideoCaptureSource("zenoh")


def test_frames_are_converted_to_the_agent_size():
    """Another size is scaled uniformly after cutting to 4:3 about the centre: a ring stays a circle."""
    wide = np.zeros((720, 1280, 3), np.uint8)
    cv2.circle(wide, (650, 360), 340, (140, 140, 140), -1, cv2.LINE_AA)
    img = to_agent_image(wide, (640, 480))
    assert img.shape == (480, 640, 3)
    ring = find_ring(img)  # the 960x720 centre, scaled by 2/3
    assert ring.cx == pytest.approx((650.5 - 160) * 2 / 3, abs=1.0)
    assert ring.cy == pytest.approx(360.5 * 2 / 3, abs=1.0)
    assert ring.r == pytest.approx(340 * 2 / 3, abs=2.0)
    tall = np.full((960, 640), 50, np.uint16) * 257
    out = to_agent_image(tall, (640, 480))
    assert out.shape == (480, 640, 3) and out.dtype == np.uint8 and int(out[0, 0, 0]) == 50
    bgra = np.zeros((480, 640, 4), np.uint8)
    assert to_agent_image(bgra, (640, 480)).shape == (480, 640, 3)


class _Quiet(http.server.SimpleHTTPRequestHandler):
    served = 0
    limit = 10**9

    def do_GET(self):  # noqa: N802 - http.server's name
        type(self).served += 1
        if type(self).served > type(self).limit:
            self.send_error(404)
            return
        super().do_GET()

    def log_message(self, *args):  # noqa: ARG002
        pass


def test_network_stream_and_bounded_reconnect(video):
    """A stream over HTTP (a file served by a local server): read to its end; with ``reconnect`` the
    source reopens it, at most that many times in a row, then it is exhausted."""
    out, _ = video

    class Once(_Quiet):
        served = 0
        limit = 1

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Once, directory=str(out.parent)))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        url = f"url:http://127.0.0.1:{srv.server_address[1]}/{out.name}"
        src = VideoCaptureSource(url, reconnect=2, reconnect_wait_s=0.05, open_timeout_s=2.0)
        try:
            got = _drain(src, limit_s=8.0)
            assert src.exhausted and "gave up after 2 reopen attempts" in src.end_reason
            assert got and src.received == 30 and src.reconnects == 0
            assert all(c.image.shape == (480, 640, 3) for c in got)
            ts = [c.t for c in got]
            assert ts == sorted(ts)  # the agent's clock when each frame was read
        finally:
            src.close()
    finally:
        srv.shutdown()
        srv.server_close()


# --- configuration: [camera] and the run flags -----------------------------------------------------------
def test_camera_section_parses_and_validates():
    cfg = agent_config_from_dict({"agent": {"camera": "va2"},
                                  "camera": {"source": "file:/v/a.avi", "fps": 20, "loop": True, "ring": "auto",
                                             "ring_frames": 4}}, source="a.toml")
    assert cfg.camera == "va2" and cfg.camera_id == "va2"  # agent.camera stays the camera's id
    assert cfg.capture == CaptureConfig(source="file:/v/a.avi", fps=20.0, loop=True, ring="auto", ring_frames=4)
    assert cfg.capture.kind == "file"
    assert AgentConfig().capture == CaptureConfig() and CaptureConfig().source == "zenoh"
    assert CaptureConfig().ring == "config"
    bad = {
        "camera.source": {"source": "webcam"},
        "camera.ring: expected one of config, auto": {"ring": "yes"},
        "camera.loop: only a file": {"loop": True},
        "camera.fps: applies to a file": {"fps": 5.0},
        "camera.fps: expected a number >= 0": {"source": "device:0", "fps": -1.0},
        "camera.ring_frames": {"ring_frames": 0},
        "camera.reconnect": {"source": "url:rtsp://c/s", "reconnect": -1},
        "camera.ring_timeout_s": {"ring_timeout_s": 0.0},
        "camera.nope: unknown key": {"nope": 1},
        "camera.loop: expected true or false": {"source": "file:x", "loop": 1},
    }
    for what, values in bad.items():
        with pytest.raises(ValueError, match="^a.toml: " + what.replace(".", r"\.")):
            agent_config_from_dict({"camera": values}, source="a.toml")
    with pytest.raises(ValueError, match="agent.capture: unknown key"):
        agent_config_from_dict({"agent": {"capture": {}}}, source="a.toml")


def test_run_flags(tmp_path):
    from agent.cli import build_parser
    from agent.live_cli import agent_config_from_args
    p = build_parser()
    args = p.parse_args(["run", "--source", "file:/v/a.avi", "--ring", "auto", "--fps", "25", "--loop",
                         "--ring-frames", "3"])
    cap = agent_config_from_args(args)[0].capture
    assert cap == CaptureConfig(source="file:/v/a.avi", fps=25.0, loop=True, ring="auto", ring_frames=3)
    f = tmp_path / "a.toml"
    f.write_text('[camera]\nsource = "device:1"\nring = "auto"\n')
    cfg, prov = agent_config_from_args(p.parse_args(["run", "--config", str(f)]))
    assert cfg.capture == CaptureConfig(source="device:1", ring="auto")  # no flag: the file's section as it is
    assert prov.of("camera.source") == str(f) and prov.of("camera.fps") == "default"
    cfg, prov = agent_config_from_args(p.parse_args(["run", "--config", str(f), "--ring", "config"]))
    assert cfg.capture.ring == "config" and prov.of("camera.ring") == "--ring"  # a flag wins over the file
    with pytest.raises(ValueError, match="camera.loop: only a file"):
        agent_config_from_args(p.parse_args(["run", "--loop"]))
    with pytest.raises(SystemExit):
        p.parse_args(["run", "--ring", "maybe"])


def test_agent_measures_its_ring_before_driving(video, tmp_path):
    """``ring = "auto"``: the agent opens its source, measures the ring, and every image-space quantity
    (detector ring, state radius/zone, practice targets, gate depths) is measured from that centre."""
    from agent.node import VisionAgent
    from agent.perception import Sighting
    out, truth = video
    cfg = agent_config_from_dict({"agent": {"state_dir": str(tmp_path / "state")},
                                  "camera": {"source": f"file:{out}", "fps": 50.0, "ring": "auto", "ring_frames": 5}})
    agent = VisionAgent(cfg)
    assert agent.ring is None and agent.cam.cx == 320.0
    agent.open_frames(None)
    try:
        ring = agent.ring
        assert ring is not None and agent.cam is ring
        assert math.hypot(ring.cx - 327.0, ring.cy - 236.0) < 1.0
        assert (agent.detector.cfg.cx, agent.detector.cfg.cy) == (ring.cx, ring.cy)
        assert agent.detector.cfg.r_rim_px == min(ring.r, 240.0)
        assert (agent.controller.chooser.cx, agent.controller.chooser.cy) == (ring.cx, ring.cy)
        assert (agent.controller.driving.cx, agent.controller.driving.cy) == (ring.cx, ring.cy)
        assert (agent.peers.tracker.cx, agent.peers.tracker.cy) == (ring.cx, ring.cy)
        frame = agent.frames.take(timeout=1.0)
        g = truth["truth"][frame.seq]
        det = agent.detection(frame, Sighting(True, g["u"], g["v"], g["heading"], 1.0, 100, 16))
        assert det.radius_px == pytest.approx(math.hypot(g["u"] - 327.0, g["v"] - 236.0), abs=1.0)
    finally:
        agent.frames.close()
    missing = agent_config_from_dict({"camera": {"source": f"file:{tmp_path / 'gone.avi'}", "ring": "auto"}})
    with pytest.raises(VideoSourceError, match="no such file"):
        VisionAgent(missing).open_frames(None)
