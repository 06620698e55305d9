"""What a Vision Agent shows in the shared Rerun recording (entity paths from ``viewer.recording``).

In its camera's image space (pixels): the JPEG frame every ``image_every``-th frame, the ring and
zone circles (static), the detection with its heading, the robot's recent track, the current target,
the gates found so far, and the greedy policy for the current target (``policy_field``). Beside it:
learning curves per episode and the agent's events (``agent.reporting.Reporter.event``).

``AgentView`` runs on its own thread (``ViewWorker``): the frame loop only hands it a call (a few
microseconds) after the command has been sent, so logging never delays a command, and when the
worker falls behind, calls are dropped (counted), never queued without bound. When the viewer is
off, neither is built (``agent.reporting.Reporter`` keeps None).
"""
from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque

import numpy as np

from protocol import messages as m
from runtime.config import Positive, PositiveInt, int_between, section
from viewer import recording as rv

from .config import LearningConfig
from .image_state import observe_image


@section("view")
class ViewConfig:
    """How much an agent logs when its viewer is on [ours]: enough to see, cheap enough to keep
    the control loop within 5% (BENCHMARKS.md, "Rerun overhead")."""

    image_every: PositiveInt = 5  # log every n-th camera frame as a JPEG (2 Hz at 10 fps)
    jpeg_quality: int_between(1, 100) = 70
    path_points: PositiveInt = 150  # detections kept in the drawn track (15 s at 10 fps)
    policy_period_s: Positive = 5.0  # at most one greedy-policy picture per this many simulated seconds
    policy_step_px: PositiveInt = 32  # grid spacing of the policy picture


def ring_strips(lcfg: LearningConfig, cx: float, cy: float, n: int = 96) -> list[list[list[float]]]:
    """The rim, the blind disc and every zone edge as closed circles in the image."""
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    return [np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)]).tolist() for r in lcfg.state.zone_edges_px]


def _jog_colour(w: float, w_max: float) -> tuple[int, int, int]:
    """White for straight on, red for w > 0, blue for w < 0 (full colour at |w| = w_max)."""
    f = max(-1.0, min(1.0, w / w_max)) if w_max > 0 else 0.0
    if f >= 0:
        return 255, int(255 * (1 - f)), int(255 * (1 - f))
    return int(255 * (1 + f)), int(255 * (1 + f)), 255


def policy_field(q: np.ndarray, lcfg: LearningConfig, tu: float, tv: float, heading: float,
                 cx: float = 320.0, cy: float = 240.0, step_px: int = 32, length_px: float = 22.0):
    """The greedy action at grid points of the image, for target (tu, tv) and a robot facing
    ``heading`` (image radians) everywhere: one arrow per point with a row in the table that has
    been learned (not all zeros), along the heading, its length proportional to the action's speed
    v, its colour the jog w (``_jog_colour``). Returns (origins, vectors, colours) as lists."""
    st, acts = lcfg.state, lcfg.actions
    v_max = max(acts.v_mps)
    w_max = math.radians(max(abs(w) for w in acts.w_deg_s))
    hx, hy = math.cos(heading), math.sin(heading)
    origins, vectors, colours = [], [], []
    half = step_px / 2.0
    for v in np.arange(cy - st.r_rim_px + half, cy + st.r_rim_px, step_px):
        for u in np.arange(cx - st.r_rim_px + half, cx + st.r_rim_px, step_px):
            obs = observe_image(st, float(u), float(v), heading, tu, tv, cx, cy)
            if obs.state >= st.lost_index or obs.d <= st.d_edges_px[0]:
                continue
            row = q[obs.state]
            if not row.any():
                continue
            a = int(np.argmax(row))
            speed, w = acts.pair(a)
            k = length_px * speed / v_max
            origins.append([float(u), float(v)])
            vectors.append([k * hx, k * hy])
            colours.append(_jog_colour(w, w_max))
    return origins, vectors, colours


class AgentView:
    def __init__(self, viewer: rv.Viewer, me: str, lcfg: LearningConfig, cx: float, cy: float,
                 cfg: ViewConfig | None = None) -> None:
        self.v = viewer
        self.me = me
        self.lcfg = lcfg
        self.cx, self.cy = cx, cy
        self.cfg = cfg or ViewConfig()
        self.track: deque = deque(maxlen=self.cfg.path_points)
        self.frames = 0
        self._gates: tuple = ()
        self._target: tuple | None = None
        self._policy_t = -math.inf
        self.static()

    def static(self) -> None:
        strips = ring_strips(self.lcfg, self.cx, self.cy)
        colours = [rv.COLOURS["zone"]] * (len(strips) - 1) + [rv.COLOURS["ring"]]
        self.v.strips(rv.ring(self.me), strips, colours=colours, radius=0.6, static=True)
        # styling once (static); per frame only positions are logged (half the cost)
        self.v.fields(rv.detection(self.me), "points", static=True, colors=[rv.COLOURS["robot"]], radii=[5.0])
        self.v.fields(rv.heading(self.me), "arrows", static=True, colors=[rv.COLOURS["robot"]])
        self.v.fields(rv.track(self.me), "strips", static=True, colors=[rv.COLOURS["path"]], radii=[0.8])
        names = {rv.learning(self.me, s): f"{self.me} {s}" for s in rv.LEARNING_SERIES}
        self.v.series_names(names)

    def frame(self, image: np.ndarray, det: m.Detection) -> None:
        """Per camera frame (after the command went out): image at a reduced rate, the sighting."""
        v = self.v
        v.time(det.t)
        self.frames += 1
        if (self.frames - 1) % self.cfg.image_every == 0:
            import cv2

            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
            if ok:
                v.jpeg(rv.image(self.me), buf.tobytes())
        if det.seen:
            uv = np.array([[det.u, det.v]], np.float32)
            v.fields(rv.detection(self.me), "points", positions=uv)
            v.fields(rv.heading(self.me), "arrows", origins=uv, vectors=np.array(
                [[24.0 * math.cos(det.heading), 24.0 * math.sin(det.heading)]], np.float32))
            self.track.append((det.u, det.v))
            if len(self.track) >= 2 and (self.frames - 1) % self.cfg.image_every == 0:
                v.fields(rv.track(self.me), "strips", strips=[np.array(self.track, np.float32)])

    def target(self, kind: str | None, tu: float = 0.0, tv: float = 0.0) -> None:
        """The current target, or none (kind None) when no episode runs."""
        new = None if kind is None else (kind, round(tu, 1), round(tv, 1))
        if new == self._target:
            return
        self._target = new
        if kind is None:
            self.v.clear(rv.target(self.me))
        else:
            self.v.point(rv.target(self.me), tu, tv, radius=7.0, colour=rv.COLOURS["target"], label=kind)

    def gates(self, report: m.GateReport) -> None:
        gates = tuple((g.peer, round(g.u), round(g.v)) for g in report.gates)
        if gates == self._gates:
            return
        self._gates = gates
        if gates:
            self.v.points(rv.gates(self.me), [[g.u, g.v] for g in report.gates], radii=[8.0] * len(gates),
                          colours=[rv.COLOURS["gate"]] * len(gates), labels=[f"gate to {g.peer}" for g in report.gates])
        else:
            self.v.clear(rv.gates(self.me))

    def policy_due(self, now: float) -> bool:
        """True (and the clock restarts) when a policy picture may be drawn: at most one per
        ``policy_period_s``. Asked on the frame loop, so that the table is copied only then."""
        if now - self._policy_t < self.cfg.policy_period_s:
            return False
        self._policy_t = now
        return True

    def policy(self, q: np.ndarray, tu: float, tv: float, heading: float, t: float) -> None:
        """The greedy policy of table ``q`` (a copy: this runs beside the learning) for this target."""
        self.v.time(t)
        origins, vectors, colours = policy_field(q, self.lcfg, tu, tv, heading, self.cx, self.cy,
                                                 self.cfg.policy_step_px)
        if origins:
            self.v.arrows(rv.policy(self.me), origins, vectors, colours=colours)
        else:
            self.v.clear(rv.policy(self.me))

    def episode(self, episodes: int, ret: float, success_rate: float, epsilon: float, mission: int,
                td: float) -> None:
        for name, value in (("episodes", episodes), ("return", ret), ("success_rate", success_rate),
                            ("epsilon", epsilon), ("mission", mission), ("td_error", td)):
            self.v.scalar(rv.learning(self.me, name), value)


class ViewWorker:
    """Runs ``AgentView`` calls on one thread, fed by a bounded queue. ``submit`` never blocks: a
    call that finds the queue full is dropped and counted (``dropped``); a call that raises is
    counted (``failed``) and reported through ``on_error`` (rate-limited by the caller), and the
    worker goes on. Rerun's time is per thread, so every AgentView call sets its own."""

    def __init__(self, view: AgentView, capacity: int = 64, on_error=None) -> None:
        self.view = view
        self.on_error = on_error
        self.dropped = 0
        self.failed = 0
        self.done = 0
        self._q: queue.Queue = queue.Queue(maxsize=capacity)
        self._thread = threading.Thread(target=self._run, name="rerun-view", daemon=True)
        self._thread.start()

    def submit(self, what: str, *args) -> None:
        try:
            self._q.put_nowait((what, args))
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                self._q.task_done()
                return
            what, args = item
            try:
                getattr(self.view, what)(*args)
                self.done += 1
            except Exception as exc:  # noqa: BLE001 - what the viewer shows must never stop the agent
                self.failed += 1
                if self.on_error is not None:
                    self.on_error(what, exc)
                else:
                    logging.getLogger("odvs.agent").debug("view call %s failed", what, exc_info=True)
            finally:
                self._q.task_done()

    def drain(self, timeout_s: float = 5.0) -> bool:
        """Wait (bounded) until every queued call has run; True if it did."""
        end = time.monotonic() + timeout_s
        while self._q.unfinished_tasks and time.monotonic() < end:
            time.sleep(0.001)
        return not self._q.unfinished_tasks

    def close(self, timeout_s: float = 5.0) -> None:
        """Let the queued calls finish (bounded), then stop the thread."""
        try:
            self._q.put(None, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout=timeout_s)
