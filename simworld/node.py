"""The simulated world as a process (``odvs-sim run``): it plays every camera and the robot platform.

* Cameras: each renders its synthetic 640x480 frame at its own rate on the world's clock and
  publishes it on ``odvs/cam/<id>/frame`` (latest wins: congestion DROP).
* The platform: each robot integrates the body velocities it receives from its bridge's
  simulated-platform driver (``odvs/sim/robot/<r>/cmd_vel``) with the exact unicycle step at
  ``physics_hz``. Like a real robot's firmware it stops by itself when no command arrived for
  ``platform_ttl_s`` (the RBP/1 TTL idea), whatever the bridge does. A tripod is an obstacle: a
  step that would enter one is refused and the robot stops (counted as a collision).
* The operator: a robot that no camera sees whole (outside every view, or cut by every rim or
  blind disc), or
  that stays pinned against a tripod, for ``rescue_after_s`` is put back by hand
  (placed inside the nearest view, counted as a rescue): a sensorless robot nobody sees cannot be
  driven back by anyone.
* Robots are obstacles to each other: a step that would make two robots' bodies touch while closing
  in is refused and stops both (a contact, counted for each; a step that separates them is
  allowed). The ground truth reports each robot's contacts, its gap to the nearest other robot and
  the closest gap so far.
* Ground truth (``odvs/sim/robot/<r>/truth``) is for evaluation and viewers only.

The clock is a ``ScaledClock``: ``--time-scale 5`` runs five simulated seconds per wall second.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import field
from typing import Annotated, Literal

import numpy as np
from msgspec import Meta

from protocol import keys
from protocol import messages as m
from viewer import recording as rv
from runtime.ratelimit import LogLimits, RateLimitedLog
from runtime.clock import ScaledClock
from runtime.config import NonNegative, Positive, PositiveInt, Schema, positive_up_to, section
from runtime.session import SessionConfig, open_session, sized_payload

from worldmodel.camera import wrap_angle
from worldmodel.kinematics import unicycle_step
from .render import Renderer, frame_message
from .view import WorldView
from .world import WorldConfig, camera_view, tripods

log = logging.getLogger("odvs.sim")


@section("sim")
class SimRunConfig:
    """The world process's configuration [ours] ([sim] and [zenoh] of its file); the world itself
    (cameras, robots) is the world file's ``WorldConfig``."""

    world: str = ""  # the world file (TOML); "": the demo world (simworld/worlds/demo.toml)
    duration_s: NonNegative = 0.0  # stop after this many simulated seconds (0: run until stopped)
    time_scale: positive_up_to(1000) = 1.0
    encoding: Literal["bgr8", "jpeg"] = "bgr8"  # bgr8 on one machine (shared memory); jpeg across a network
    platform_ttl_s: positive_up_to(3600) = 0.3  # the platform stops when its last command is older than this
    rescue_after_s: positive_up_to(1e6) = 2.0  # a robot no camera sees whole for this long is put back by the operator
    rescue_band_px: NonNegative = 8.0  # "whole": its centre this far inside some camera's rim (the body's image radius)
    # ... and this far outside the blind disc: next to the camera's foot the robot is large in the
    # image and the self-reflection disc hides part of it, so it is seen only with low confidence.
    rescue_blind_band_px: NonNegative = 15.0
    truth_hz: positive_up_to(1000) = 20.0
    # Two robots stop a step short of touching (the step that would touch is refused): they are in
    # contact until their gap grows past this, so one contact counts once, not at every refused step.
    contact_clear_m: positive_up_to(10) = 0.02
    # A wheel command whose t_wall is further than this from the world's wall clock (scaled to
    # simulated seconds, either way) is refused as stale: a replayed old command (0: no check).
    # Generous on purpose: it catches replays, not slow links (the bridge bounds command age).
    cmd_max_age_s: NonNegative = 1.0
    log_burst: PositiveInt = 3  # the first refusals of each kind are each logged ...
    log_interval_s: Positive = 5.0  # ... then at most one line per kind per this many wall seconds
    rerun: str = "off"  # live viewing (viewer.recording): off | save:PATH | connect[:URL] | serve[:PORT]
    rerun_id: str = "odvs"  # the recording id shared by every process of one run
    rerun_hz: positive_up_to(1000) = 5.0  # top-down map updates per simulated second
    rerun_path_points: Annotated[int, Meta(ge=2)] = 600  # poses kept in each robot's drawn path
    rerun_path_every: PositiveInt = 5  # the path is redrawn every n-th map update (1 Hz at rerun_hz 5)
    rerun_blueprint: bool = True  # the world sends the default layout (it knows every camera)
    zenoh: SessionConfig = field(default_factory=SessionConfig)

    def __post_init__(self) -> None:
        rv.check_mode(self.rerun, "sim.rerun")


SCHEMA = Schema(SimRunConfig, root="sim")


class RobotBody:
    def __init__(self, spec) -> None:
        self.spec = spec
        self.x, self.y, self.yaw = spec.x_m, spec.y_m, math.radians(spec.yaw_deg)
        self.v_cmd = self.w_cmd = 0.0
        self.cmd_t = -math.inf
        self.v = self.w = 0.0
        self.collided = False
        self.collisions = 0  # with a tripod
        self.contacts = 0  # with another robot
        self.touching: set[str] = set()  # the robots it is in contact with now
        self.closest_gap: float | None = None  # the smallest gap to another robot so far (m)
        self.stopped_at = -math.inf  # the step on which another robot touched it (it does not move then)
        self.rescues = 0
        self.unseen_since: float | None = None
        self.stuck_since = 0.0
        self.cmd_seq = -1


def Refusals(logger: logging.Logger, burst: int, interval_s: float, clock=time.monotonic) -> RateLimitedLog:
    """The world's refused messages, counted by kind and logged without flooding (``world: `` lines)."""
    return RateLimitedLog(logger, LogLimits(burst, interval_s), prefix="world: ", clock=clock)


class World:
    """The world's state and its step; no Zenoh here, so tests can drive it directly."""

    def __init__(self, world: WorldConfig, run: SimRunConfig) -> None:
        self.world = world
        self.run = run
        self.robots = {spec.id: RobotBody(spec) for spec in world.robots}
        self.obstacles = [(t.x_m, t.y_m, t.radius_m) for t in tripods(world)]
        self.rng = np.random.default_rng(world.seed)
        self.t = 0.0
        self.lock = threading.Lock()

    def command(self, cmd: m.WheelCommand, now: float) -> bool:
        with self.lock:
            body = self.robots.get(cmd.robot)
            if body is None:
                return False
            body.v_cmd, body.w_cmd, body.cmd_t = cmd.v, cmd.w, now
            body.cmd_seq = cmd.seq
            return True

    def judge(self, cmd: m.WheelCommand, now: float, now_wall: float) -> str:
        """The platform's own checks on a decoded wheel command: "ok", or why it is refused:
        "other_robot" (no such robot here), "stale" (t_wall further than ``cmd_max_age_s``
        simulated seconds from now, either way: a replay of an old command), "out_of_order" (seq
        not above the last applied one while that one is still live; a restarted driver starts a
        new count only after the platform has stopped on its TTL)."""
        with self.lock:
            body = self.robots.get(cmd.robot)
            if body is None:
                return "other_robot"
            limit = self.run.cmd_max_age_s
            if limit > 0 and abs(now_wall - cmd.t_wall) * self.run.time_scale > limit:
                return "stale"
            if cmd.seq <= body.cmd_seq and now - body.cmd_t <= self.run.platform_ttl_s:
                return "out_of_order"
            return "ok"

    def place(self, robot: str, x: float, y: float, yaw: float) -> bool:
        with self.lock:
            body = self.robots.get(robot)
            if body is None:
                return False
            body.x, body.y, body.yaw = x, y, yaw
            body.v = body.w = 0.0
            body.unseen_since = None
            return True

    def _blocked(self, x: float, y: float) -> bool:
        return any(math.hypot(x - ox, y - oy) <= r for ox, oy, r in self.obstacles)

    def _gap(self, a: RobotBody, b: RobotBody, x: float | None = None, y: float | None = None) -> float:
        """The floor distance between two robots' bodies (``a`` at (x, y) when given); < 0: overlapping."""
        ax, ay = (a.x, a.y) if x is None else (x, y)
        return math.hypot(ax - b.x, ay - b.y) - a.spec.radius_m - b.spec.radius_m

    def _bumps(self, body: RobotBody, x: float, y: float) -> list[RobotBody]:
        """The other robots that the step of ``body`` to (x, y) would touch while closing in: a robot
        is an obstacle to the others, and a step that separates two touching robots is allowed."""
        return [o for o in self.robots.values() if o is not body and self._gap(body, o, x, y) <= 0.0
                and self._gap(body, o, x, y) < self._gap(body, o)]

    def _contact(self, body: RobotBody, others: list[RobotBody]) -> None:
        """A contact stops both robots; each new one is counted once for each robot."""
        for o in others:
            if o.spec.id not in body.touching:
                body.touching.add(o.spec.id)
                o.touching.add(body.spec.id)
                body.contacts += 1
                o.contacts += 1
                o.v = o.w = 0.0
                o.stopped_at = self.t  # it does not move on this step either
                log.info("world: robots %s and %s touched at t=%.2f s", body.spec.id, o.spec.id, self.t)
        body.v = body.w = 0.0

    def step(self, dt: float) -> None:
        """Advance every robot by dt simulated seconds."""
        with self.lock:
            self.t += dt
            for body in self.robots.values():
                live = self.t - body.cmd_t <= self.run.platform_ttl_s
                v, w = (body.v_cmd, body.w_cmd) if live else (0.0, 0.0)
                rc = body.spec.robot
                v, w = v * rc.linear_gain, w * rc.angular_gain
                if rc.noise and (v or w):
                    v *= 1.0 + rc.noise_v_rel * self.rng.standard_normal() * math.sqrt(dt / 0.5)
                    w += (rc.noise_w_rel * abs(w) + math.radians(rc.noise_w_abs_deg_s)) * \
                        self.rng.standard_normal() * math.sqrt(dt / 0.5)
                if body.stopped_at == self.t:
                    continue  # a robot that another one touched on this step
                x, y, yaw = unicycle_step(body.x, body.y, body.yaw, v, w, dt)
                bumped = self._bumps(body, x, y) if len(self.robots) > 1 else []
                if bumped:
                    self._contact(body, bumped)
                    continue
                if self._blocked(x, y):
                    if not body.collided:
                        body.collisions += 1
                        body.stuck_since = self.t
                    body.collided = True
                    body.v = body.w = 0.0
                    if self.t - body.stuck_since >= self.run.rescue_after_s:
                        self._put_back(body, "pinned against a tripod")
                    continue
                body.collided = False
                body.x, body.y, body.yaw = x, y, float(wrap_angle(yaw))
                body.v, body.w = v, w
                self._rescue_if_lost(body)
            if len(self.robots) > 1:
                self._gaps()

    def _gaps(self) -> None:
        """Contacts that ended, and each robot's closest approach so far."""
        for body in self.robots.values():
            for oid in list(body.touching):
                if self._gap(body, self.robots[oid]) > self.run.contact_clear_m:
                    body.touching.discard(oid)
            g = self.nearest_gap(body)
            if g is not None and (body.closest_gap is None or g < body.closest_gap):
                body.closest_gap = g

    def nearest_gap(self, body: RobotBody) -> float | None:
        gaps = [self._gap(body, o) for o in self.robots.values() if o is not body]
        return max(0.0, min(gaps)) if gaps else None

    def _drivable(self, body: RobotBody) -> bool:
        """Some camera sees the whole robot: its centre inside the ring by more than ``rescue_band_px``
        (and clear of the blind disc by ``rescue_blind_band_px``).
        A robot whose body is cut by every rim is detected only now and then (its heading marker
        comes and goes), so no agent can take it back: for the operator it is as good as lost."""
        for cam in self.world.cameras:
            vis, u, v, _ = camera_view(cam, body.x, body.y, body.yaw)
            r = math.hypot(u - cam.camera.cx, v - cam.camera.cy)
            if vis and cam.camera.r_blind_px + self.run.rescue_blind_band_px < r < cam.camera.r_rim_px - self.run.rescue_band_px:
                return True
        return False

    def _rescue_if_lost(self, body: RobotBody) -> None:
        seen = self._drivable(body)
        if seen:
            body.unseen_since = None
            return
        if body.unseen_since is None:
            body.unseen_since = self.t
            return
        if self.t - body.unseen_since < self.run.rescue_after_s:
            return
        self._put_back(body, "out of every view (or cut by every rim)")

    def _put_back(self, body: RobotBody, why: str) -> None:
        # The operator carries the robot back: to half-way between the nearest camera's foot and
        # its rim, on the side where the robot was, facing inwards.
        cam = min(self.world.cameras, key=lambda c: math.hypot(body.x - c.x_m, body.y - c.y_m))
        az = math.atan2(body.y - cam.y_m, body.x - cam.x_m)
        rho = 0.5 * cam.camera.rim_floor_radius_m
        body.x, body.y = cam.x_m + rho * math.cos(az), cam.y_m + rho * math.sin(az)
        body.yaw = float(wrap_angle(az + math.pi))
        body.v = body.w = 0.0
        body.v_cmd = body.w_cmd = 0.0
        body.unseen_since = None
        body.collided = False
        body.rescues += 1
        log.info("operator: robot %s was %s for %.1f s: put back into %s's view",
                 body.spec.id, why, self.run.rescue_after_s, cam.id)

    def poses(self) -> list[tuple]:
        with self.lock:
            return [(b.spec, b.x, b.y, b.yaw) for b in self.robots.values()]

    def truth(self, robot: str) -> m.Truth:
        with self.lock:
            b = self.robots[robot]
            cams = []
            for cam in self.world.cameras:
                vis, u, v, hd = camera_view(cam, b.x, b.y, b.yaw)
                cams.append(m.CameraTruth(camera=cam.id, visible=bool(vis), u=float(u) if vis else 0.0,
                                          v=float(v) if vis else 0.0, heading=float(hd) if vis else 0.0))
            gap = self.nearest_gap(b)
            return m.Truth(robot=robot, t=self.t, x=b.x, y=b.y, yaw=float(wrap_angle(b.yaw)), v=b.v, w=b.w,
                           collided=b.collided or bool(b.touching), rescues=b.rescues, cameras=tuple(cams),
                           contacts=b.contacts, gap_m=gap,
                           closest_gap_m=gap if gap is None or b.closest_gap is None else min(gap, b.closest_gap))


def run_world(world: WorldConfig, run: SimRunConfig, zenoh_cfg: SessionConfig, stop: threading.Event,
              duration_s: float | None = None) -> int:
    import zenoh

    clock = ScaledClock(run.time_scale)
    state = World(world, run)
    renderers = {cam.id: Renderer(cam, world) for cam in world.cameras}
    rng = np.random.default_rng(world.seed + 1)
    refusals = Refusals(log, run.log_burst, run.log_interval_s)
    viewer = rv.Viewer(run.rerun, run.rerun_id, "world")
    view = WorldView(viewer, world, run.rerun_path_points, run.rerun_path_every)
    if viewer.enabled:
        for name, url in viewer.urls.items():
            print(f"odvs-sim: rerun hub {name}: {url}", flush=True)
        view.static()
        if run.rerun_blueprint:
            viewer.blueprint([c.id for c in world.cameras], [r.id for r in world.robots])
    next_view = 0.0

    def on_cmd(sample) -> None:
        try:
            data, err = sized_payload(sample.payload, m.WheelCommand.MAX_BYTES, "wheel command")
            cmd, err = (None, err) if data is None else m.try_decode(m.WheelCommand, data)
            if err is not None:
                refusals.warn("cmd_vel_malformed", f"refused a wheel command: {err}")
                return
            verdict = state.judge(cmd, state.t, time.time())
            if verdict != "ok":
                refusals.warn(f"cmd_vel_{verdict}", f"refused a wheel command for {cmd.robot} seq {cmd.seq} "
                                                      f"({verdict})")
                return
            state.command(cmd, state.t)
        except Exception as exc:  # noqa: BLE001 - a callback must never die
            refusals.warn("cmd_vel_error", f"wheel command callback failed: {exc!r}")

    def on_control(sample) -> None:
        try:
            data, err = sized_payload(sample.payload, m.SimControl.MAX_BYTES, "control request")
            ctl, err = (None, err) if data is None else m.try_decode(m.SimControl, data)
            if err is not None:
                refusals.warn("control_malformed", f"refused a control request: {err}")
                return
            if not state.place(ctl.robot, ctl.x, ctl.y, ctl.yaw):
                refusals.warn("control_other_robot", f"refused a control request for robot {ctl.robot}")
        except Exception as exc:  # noqa: BLE001
            refusals.warn("control_error", f"control callback failed: {exc!r}")

    with open_session(zenoh_cfg) as session:
        token = session.liveliness().declare_token(keys.ALIVE_SIM)
        subs = []
        pubs_truth = {}
        for spec in world.robots:
            subs.append(session.declare_subscriber(keys.sim_cmd_vel(spec.id), on_cmd))
            subs.append(session.declare_subscriber(keys.sim_control(spec.id), on_control))
            pubs_truth[spec.id] = session.declare_publisher(keys.sim_truth(spec.id),
                                                            congestion_control=zenoh.CongestionControl.DROP,
                                                            priority=zenoh.Priority.DATA_LOW)
        pubs_frame = {cam.id: session.declare_publisher(keys.frame(cam.id),
                                                        congestion_control=zenoh.CongestionControl.DROP,
                                                        priority=zenoh.Priority.DATA)
                      for cam in world.cameras}
        seq = {cam.id: 0 for cam in world.cameras}
        next_frame = {cam.id: 0.0 for cam in world.cameras}
        late = {cam.id: 0 for cam in world.cameras}
        dt = 1.0 / world.physics_hz
        next_truth = 0.0
        print(f"odvs-sim: ready ({len(world.cameras)} cameras: {', '.join(c.id for c in world.cameras)}; "
              f"robots: {', '.join(r.id for r in world.robots)}; time x{run.time_scale:g})", flush=True)
        try:
            while not stop.is_set():
                now = clock.now()
                if duration_s is not None and now >= duration_s:
                    break
                while state.t + dt <= now:
                    state.step(dt)
                poses = None
                for cam in world.cameras:
                    if state.t + 1e-9 >= next_frame[cam.id]:
                        if poses is None:
                            poses = state.poses()
                        img = renderers[cam.id].render(poses, rng)
                        msg = frame_message(cam.id, seq[cam.id], state.t, img, run.encoding, cam.jpeg_quality)
                        pubs_frame[cam.id].put(m.encode(msg))
                        seq[cam.id] += 1
                        next_frame[cam.id] += 1.0 / cam.fps
                        if next_frame[cam.id] < state.t:  # fell behind: skip frames rather than burst
                            late[cam.id] += 1
                            next_frame[cam.id] = state.t + 1.0 / cam.fps
                if state.t >= next_truth:
                    next_truth = state.t + 1.0 / run.truth_hz
                    show = viewer.enabled and state.t >= next_view
                    if show:  # on a fixed grid (no drift); skip what a stall missed
                        next_view = max(next_view + 1.0 / run.rerun_hz, state.t)
                    for rid, pub in pubs_truth.items():
                        tr = state.truth(rid)
                        pub.put(m.encode(tr))
                        if show:
                            view.update(tr)
                wake = min(min(next_frame.values()), state.t + dt, next_truth)
                clock.sleep(max(0.0, wake - clock.now()))
        finally:
            for sub in subs:
                sub.undeclare()
            token.undeclare()
            viewer.close()
        refusals.flush()
        skipped = sum(late.values())
        print(f"odvs-sim: stopped at t={state.t:.1f} s; frames {sum(seq.values())} (late {skipped}); "
              f"rescues {sum(b.rescues for b in state.robots.values())}; collisions "
              f"{sum(b.collisions for b in state.robots.values())}; "
              + (f"robot contacts {sum(b.contacts for b in state.robots.values()) // 2}; "
                 if len(state.robots) > 1 else "")
              + f"bad messages {refusals.total} "
              f"({refusals.summary()})", flush=True)
    return 0
