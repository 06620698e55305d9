"""What a Vision Agent tells people: log lines, events in the recording, what it shows in Rerun
(``agent.view``), and its status report (``odvs/va/<id>/status``, ``AgentStatus``).

``Reporter`` owns the agent's viewer door (``viewer.recording.Viewer``; off by default, then
nothing is built and rerun is never imported), the rate-limited log every refusal goes through
(``runtime.ratelimit``), and the view worker thread (``agent.view.ViewWorker``) that draws without
ever delaying a command. Any thread may call ``warn`` and ``event``; ``show`` only hands a call to
the view thread.
"""
from __future__ import annotations

import logging
import math
import time

from protocol import messages as m
from runtime.ratelimit import RateLimitedLog
from viewer import recording as rv

from .config import LearningConfig
from .view import AgentView, ViewConfig, ViewWorker

log = logging.getLogger("odvs.agent")

_LOG_LEVEL = {"DEBUG": logging.DEBUG, "INFO": logging.INFO, "WARN": logging.WARNING}


class Reporter:
    def __init__(self, me: str, rerun: str = "off", rerun_id: str = "odvs") -> None:
        self.me = me
        self.viewer = rv.Viewer(rerun, rerun_id, me)
        self.limiter = RateLimitedLog(log, echo=self._recorded if self.viewer.enabled else None,
                                      totals_label="refused messages by kind")
        for name, url in self.viewer.urls.items():
            print(f"odvs-agent {me}: rerun hub {name}: {url}", flush=True)
        # what the agent shows in the recording; None when the viewer is off (nothing is built)
        self.view: AgentView | None = None
        self.view_worker: ViewWorker | None = None
        self.frame_t = -math.inf  # the newest frame's time: events are placed there in the recording
        self._status_wall = 0.0

    def build_view(self, lcfg: LearningConfig, cx: float, cy: float, cfg: ViewConfig) -> None:
        """The agent's view, drawn around the ring centre (cx, cy) (again when the ring is measured)."""
        if not self.viewer.enabled:
            return
        if self.view_worker is not None:
            self.view_worker.close()
        self.view = AgentView(self.viewer, self.me, lcfg, cx, cy, cfg)
        self.view_worker = ViewWorker(self.view, on_error=self._view_failed)

    # --- lines ---------------------------------------------------------------------------------------
    def warn(self, kind: str, line: str) -> None:
        """A refusal (a peer's bad message, a refused record): counted by kind, logged rate-limited."""
        self.limiter.warn(kind, line)

    def event(self, text: str, level: str = "INFO") -> None:
        """An event worth a log line and (INFO, WARN) a line in the recording: claims, hand-overs,
        adoptions. DEBUG events are log lines only."""
        log.log(_LOG_LEVEL.get(level, logging.INFO), "%s", text)
        if self.viewer.enabled and level != "DEBUG":
            self._recorded(text, level)

    def _recorded(self, line: str, level: str = "WARN") -> None:
        """An event line in the recording. May run on a Zenoh callback thread: Rerun's time is per
        thread, so it is set here."""
        try:
            self.viewer.time(self.frame_t if self.frame_t > -math.inf else None)
            self.viewer.text(rv.events(self.me), line, level=level)
        except Exception:  # noqa: BLE001 - the viewer must never take the agent down
            log.debug("%s: rerun logging failed", self.me, exc_info=True)

    # --- the view ----------------------------------------------------------------------------------
    def show(self, what: str, *args) -> None:
        """Hand one AgentView call to the view thread (never blocks; dropped when it lags)."""
        if self.view_worker is not None:
            self.view_worker.submit(what, *args)

    def policy_due(self, t: float) -> bool:
        return self.view is not None and self.view.policy_due(t)

    def _view_failed(self, what: str, exc: Exception) -> None:
        """What the viewer shows must not stop the robot's controller: logged (rate-limited), never raised."""
        self.limiter.warn("viewer", f"{self.me}: rerun logging failed in {what}: {exc!r}")

    # --- status --------------------------------------------------------------------------------------
    def status_due(self, period_wall_s: float, force: bool = False) -> bool:
        wall = time.time()
        if not force and wall - self._status_wall < period_wall_s:
            return False
        self._status_wall = wall
        return True

    def close(self) -> None:
        self.limiter.flush()  # the suppressed refusals and the counts by kind, once
        if self.view_worker is not None:
            self.view_worker.close()
        self.viewer.close()


def agent_status(agent, t_wall: float) -> m.AgentStatus:
    """The status report of a running ``agent.node.VisionAgent``."""
    c, keeper, frames = agent.controller, agent.keeper, agent.frames
    L = c.learner
    lease = agent.peers.snapshot(agent.clock.now()).lease
    peers, gates, goal_id, goal_age_s = agent.peers.counts(time.monotonic())
    record = keeper.record
    seen = c.last_seen
    mission = c.chooser.state().get("mission", -1)
    return m.AgentStatus(
        agent=agent.me, robot=agent.cfg.robot, t_wall=t_wall, mode=agent.mode,
        sees_robot=bool(seen is not None and seen.t >= agent.report.frame_t - 0.3),
        holder=lease.holding, epoch=lease.epoch if lease.holding else 0,
        policy_id=record.policy_id if record else None, policy_version=record.version if record else 0,
        policy_origin=keeper.origin, episodes=L.episodes, success_window=float(L.success_rate),
        mission=int(mission if mission is not None else -1), frames=frames.received if frames else 0,
        frames_dropped=frames.dropped if frames else 0, detect_ms=float(agent.detect_ms), peers=peers, gates=gates,
        rejected=agent.report.limiter.total, adopted_after_s=keeper.adopted_after_s,
        goal_id=goal_id, goal_age_s=goal_age_s)
