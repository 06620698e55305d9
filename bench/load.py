"""Load: many Vision Agents and several robots on this machine, with what each process costs.

Run:  python -m bench.load [--agents 16] [--robots 2] [--time-scale 1.0] [--duration 120] [--fps 10]
                           [--split-world] [--out docs/bench/load_16x2.json] [--json]

It starts, each as its own process in Zenoh peer mode on 127.0.0.1 (``harness.site.ProcessSite``):
the simulated world (``simworld/worlds/dvs16.toml``, or the part of it that ``--agents`` and
``--robots`` select), one bridge per robot and one agent per camera. Camera ``<robot>c<n>`` belongs
to the group of agents that drive ``<robot>``; the first ``agents / robots`` cameras of each group
are used (grid order, so they overlap). Every agent starts from the trained policy
(``docs/first_agent_best.npz``) and practises while it has no goal. Once every agent reports its
policy and every robot has a lease holder, the measured phase runs ``--duration`` wall seconds:
the operator keeps one goal per robot at a time, in the view of the agent that holds the robot
(or, when the agents have found the gate between them, with ``neighbour_goal_fraction`` in a
neighbour's view, so that it needs a hand-over), and cancels a goal after ``goal_timeout_s``.

``--split-world`` runs one world process per robot's group instead of one for all (the groups'
views never overlap, so nothing one world simulates is seen by the other's cameras): the world is
what limits the scale on 2 cores (docs/load.md), and it renders on one core.

Measured over the measured phase only, from the processes and the traffic:

* CPU per process in % of one core (``/proc/PID/stat`` user + system time over wall time) and RSS
  (``/proc/PID/status`` VmRSS), also of this operator process;
* per agent, from its first and last status report in the phase: frames received, frames dropped
  by the agent (a newer frame replaced an unread one: the agent was busy), frames handled
  (received - dropped), and frames that never reached it (expected ``fps x simulated seconds``
  minus received: the world fell behind, or the transport dropped them);
* per agent, frame -> command latency p50/p99 of its accepted commands (``Forwarded.latency_s``:
  the bridge's accept time minus the wall time the frame behind the command arrived at the agent;
  a holder sends one command per frame);
* per robot: goals sent / reached / failed / timed out, lease changes by cause, and moments with
  two accepted controllers (``controller_violations``; must be 0);
* the world's own count of frames it rendered late (its log line at exit, whole run).

Every process is stopped by its PID at the end, also on Ctrl-C or SIGTERM (``ProcessSite.close``).
Timings are noisy on a shared machine: say what else ran (``uptime``) when quoting them.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import sys
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from protocol import keys
from protocol import messages as m
from .procmem import proc_mem_mb
from harness.observe import controller_violations
from harness.site import DEMO_AGENT_CONFIG, SIM_BRIDGE_PROFILE, ProcessSite
from simworld.world import WorldConfig, camera_view, load_world

ROOT = Path(__file__).resolve().parent.parent
DVS16 = ROOT / "simworld" / "worlds" / "dvs16.toml"
DEFAULT_POLICY = ROOT / "docs" / "first_agent_best.npz"
_GROUP = re.compile(r"^(?P<robot>[A-Za-z0-9_-]+?)c(?P<n>[0-9]+)$")
_WORLD_EXIT = re.compile(r"frames (?P<frames>[0-9]+) \(late (?P<late>[0-9]+)\)")


@dataclass(frozen=True)
class LoadConfig:
    """One load run. Wall seconds unless a name says simulated (sim)."""

    agents: int = 16
    robots: int = 2
    time_scale: float = 1.0  # simulated seconds per wall second
    duration_s: float = 120.0  # wall seconds of the measured phase
    fps: float = 10.0  # every camera's frame rate, per simulated second
    world: str = str(DVS16)
    policy: str = str(DEFAULT_POLICY)
    agent_config: str = str(DEMO_AGENT_CONFIG)
    bridge_config: str = str(SIM_BRIDGE_PROFILE)
    start_timeout_s: float = 180.0  # for every process to come up and every agent to hold its policy
    holder_timeout_s: float = 90.0  # for every robot to have a lease holder
    tick_s: float = 0.1  # the operator's loop period
    sample_s: float = 5.0  # CPU and RSS samples of every process
    goal_timeout_sim_s: float = 60.0  # a goal not reached after this is cancelled
    goal_pause_sim_s: float = 1.0  # between the end of a goal and the next one
    goal_min_px: float = 60.0  # goal pixels lie this far from the image centre ...
    goal_max_px: float = 180.0  # ... and at most this far (inner zones, where a policy succeeds)
    neighbour_goal_fraction: float = 0.5  # share of goals in a neighbour's view (when its gate is known)
    split_world: bool = False  # one world process per robot's group (their views never overlap)
    keep_up_fraction: float = 0.99  # the system keeps up when every agent handles this share of its frames
    shared_memory: bool = False  # Zenoh shared memory in every process (SessionConfig.shared_memory)
    # Environment groups, side by side in one run: each item is "NAME=VALUE[ NAME=VALUE...]"; with k
    # groups the agents in start order take turns: no addition, group 1, ..., group k, no addition, ...
    agent_env_groups: tuple[str, ...] = ()
    memtrace_agents: tuple[str, ...] = ()  # agents run under bench.memtrace (tracemalloc records in logs/)
    memtrace_every_s: float = 30.0  # their record period, wall seconds ...
    memtrace_snapshot_every: int = 20  # ... with the top source lines in every n-th record
    seed: int = 0

    def __post_init__(self) -> None:
        for key in ("agents", "robots"):
            v = getattr(self, key)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"load.{key}: must be an integer >= 1, got {v!r}")
        if self.agents < self.robots:
            raise ValueError(f"load.agents: need at least one agent per robot ({self.robots}), got {self.agents}")
        for key in ("time_scale", "duration_s", "fps", "start_timeout_s", "holder_timeout_s", "tick_s", "sample_s",
                    "goal_timeout_sim_s", "goal_max_px", "memtrace_every_s"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"load.{key}: must be a finite number > 0, got {v!r}")
        if not (0 <= self.goal_pause_sim_s and 0 <= self.goal_min_px < self.goal_max_px):
            raise ValueError(f"load.goal_pause_sim_s must be >= 0 and 0 <= goal_min_px < goal_max_px, got "
                             f"{self.goal_pause_sim_s!r}, {self.goal_min_px!r}, {self.goal_max_px!r}")
        if not 0 < self.keep_up_fraction <= 1:
            raise ValueError(f"load.keep_up_fraction: must be in (0, 1], got {self.keep_up_fraction!r}")
        if not 0 <= self.neighbour_goal_fraction <= 1:
            raise ValueError(f"load.neighbour_goal_fraction: must be in [0, 1], got {self.neighbour_goal_fraction!r}")
        for key in ("world", "policy", "agent_config", "bridge_config"):
            if not Path(getattr(self, key)).is_file():
                raise ValueError(f"load.{key}: no such file: {getattr(self, key)}")
        if not (isinstance(self.agent_env_groups, tuple) and all(isinstance(g, str) for g in self.agent_env_groups)):
            raise ValueError(f"load.agent_env_groups: want a tuple of strings, got {self.agent_env_groups!r}")
        for group in self.agent_env_groups:
            items = group.split()
            for item in items:
                name, eq, _ = item.partition("=")
                if not (eq and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name)):
                    raise ValueError(f"load.agent_env_groups: want NAME=VALUE items, got {item!r} in {group!r}")
            if not items:
                raise ValueError("load.agent_env_groups: an empty group")
        if not (isinstance(self.memtrace_snapshot_every, int) and not isinstance(self.memtrace_snapshot_every, bool)
                and self.memtrace_snapshot_every >= 1):
            raise ValueError(f"load.memtrace_snapshot_every: must be an integer >= 1, got {self.memtrace_snapshot_every!r}")

    def env_of(self, index: int) -> dict[str, str]:
        """The environment added to the agent at ``index`` (0-based, in start order)."""
        g = index % (len(self.agent_env_groups) + 1)
        if g == 0:
            return {}
        return dict(item.partition("=")[::2] for item in self.agent_env_groups[g - 1].split())


# --- pure parts: the layout, the figures --------------------------------------------------------------
def group_of(camera_id: str) -> str:
    """The robot whose group camera ``<robot>c<n>`` belongs to (``r2c7`` -> ``r2``)."""
    match = _GROUP.match(camera_id)
    if match is None:
        raise ValueError(f"camera id {camera_id!r} does not name its group: expected <robot>c<n>, e.g. r1c3")
    return match["robot"]


def select_world(world: WorldConfig, agents: int, robots: int) -> tuple[WorldConfig, dict[str, str]]:
    """The first ``robots`` robots of ``world`` and, for each, the first cameras of its group, so that
    ``agents`` cameras are used in all (spread as evenly as possible). Returns the smaller world and
    camera -> robot."""
    if robots > len(world.robots):
        raise ValueError(f"--robots {robots}: the world has only {len(world.robots)} robots")
    chosen = world.robots[:robots]
    cams, owner = [], {}
    for i, spec in enumerate(chosen):
        want = agents // robots + (1 if i < agents % robots else 0)
        group = [c for c in world.cameras if group_of(c.id) == spec.id]
        if len(group) < want:
            raise ValueError(f"--agents {agents}: robot {spec.id} needs {want} cameras, its group has {len(group)}")
        for c in group[:want]:
            cams.append(c)
            owner[c.id] = spec.id
    return WorldConfig(cameras=tuple(cams), robots=tuple(chosen), physics_hz=world.physics_hz, seed=world.seed,
                       tripod_radius_m=world.tripod_radius_m), owner


def world_toml(world: WorldConfig, fps: float) -> str:
    """``world`` as a world file (``simworld.world.load_world`` reads it back), every camera at ``fps``."""
    out = ["# written by bench.load\n[world]", f"physics_hz = {world.physics_hz!r}", f"seed = {world.seed}"]
    if world.tripod_radius_m is not None:
        out.append(f"tripod_radius_m = {world.tripod_radius_m!r}")
    for c in world.cameras:
        k = c.camera
        out += ["", "[[camera]]", f'id = "{c.id}"', f"x_m = {c.x_m!r}", f"y_m = {c.y_m!r}", f"yaw_deg = {c.yaw_deg!r}",
                f"height_m = {k.height_m!r}", f"xi = {k.xi!r}", f"g_px = {k.g_px!r}",
                f"mirrored = {'true' if k.mirrored else 'false'}", f"fps = {float(fps)!r}",
                f"noise_sigma = {c.noise_sigma!r}", f"jpeg_quality = {c.jpeg_quality}"]
    for r in world.robots:
        p = r.robot
        out += ["", "[[robot]]", f'id = "{r.id}"', f"x_m = {r.x_m!r}", f"y_m = {r.y_m!r}", f"yaw_deg = {r.yaw_deg!r}",
                f"radius_m = {r.radius_m!r}", f"linear_gain = {p.linear_gain!r}", f"angular_gain = {p.angular_gain!r}",
                f"noise = {'true' if p.noise else 'false'}"]
    return "\n".join(out) + "\n"


def percentile(xs, q: float) -> float | None:
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if len(xs) else None


def frame_figures(first: m.AgentStatus, last: m.AgentStatus, fps: float, scale: float) -> dict:
    """Frames of one agent between two of its status reports: expected (``fps`` x simulated seconds),
    received, dropped by the agent, handled, and never arrived."""
    sim_s = (last.t_wall - first.t_wall) * scale
    received = last.frames - first.frames
    dropped = last.frames_dropped - first.frames_dropped
    expected = fps * sim_s
    handled = received - dropped
    return {"sim_s": round(sim_s, 2), "expected": round(expected), "received": received, "dropped_by_agent": dropped,
            "handled": handled, "never_arrived": max(0, round(expected - received)),
            "handled_fraction": round(handled / expected, 4) if expected > 0 else None}


def goal_pixel(world: WorldConfig, cam_id: str, rng, lo_px: float, hi_px: float) -> tuple[float, float]:
    """A random pixel of camera ``cam_id``'s image, ``lo_px``..``hi_px`` from its centre, on visible floor."""
    cam = world.camera(cam_id)
    for _ in range(1000):
        rho = cam.camera.floor_radius(rng.uniform(lo_px, hi_px))
        az = rng.uniform(-math.pi, math.pi)
        vis, u, v, _ = camera_view(cam, cam.x_m + rho * math.cos(az), cam.y_m + rho * math.sin(az), 0.0)
        if vis:
            return float(u), float(v)
    raise ValueError(f"no visible floor pixel {lo_px}-{hi_px} px from {cam_id}'s centre")


def proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a live process (Linux /proc), None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def machine_busy_s() -> float | None:
    """CPU seconds the whole machine has been busy (all cores; /proc/stat minus idle and iowait)."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
        return (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


# --- the run ------------------------------------------------------------------------------------------
@dataclass
class RobotGoals:
    """The operator's goal loop of one robot."""

    current: dict | None = None
    next_wall: float = 0.0
    n: int = 0
    results: list = field(default_factory=list)


class LoadRun:
    """The running system and what the operator measured. ``with LoadRun(cfg, out_dir) as run:``
    starts everything; ``run.measure()`` runs the measured phase; ``run.result()`` after the
    ``with`` block (every process stopped) gives the figures."""

    def __init__(self, cfg: LoadConfig, out_dir: Path) -> None:
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        full = load_world(cfg.world)
        self.world, self.owner = select_world(full, cfg.agents, cfg.robots)
        self.robot_ids = [r.id for r in self.world.robots]
        self.rng = np.random.default_rng(cfg.seed)
        self.site: ProcessSite | None = None
        self.forwarded: dict[str, list] = defaultdict(list)  # robot -> every accepted command, in order
        self.latency_ms: dict[str, list] = defaultdict(list)  # agent -> during the measured phase
        self.lease_events: list[m.LeaseState] = []  # every state that is not a heartbeat
        self.lease_latest: dict[str, tuple[float, m.LeaseState]] = {}
        self.lease_silence_max_s: dict[str, float] = defaultdict(float)
        self.last_cmd_wall: dict[tuple[str, int], float] = {}  # (robot, epoch) -> newest accepted command
        self.epoch_seen_wall: dict[tuple[str, int], float] = {}
        self.suspect_since: dict[str, float | None] = {}
        self.suspect_max_s: dict[str, float] = defaultdict(float)
        self.stuck: list[dict] = []
        self.goal_status: list[m.GoalStatus] = []
        self.goals = {r: RobotGoals() for r in self.robot_ids}
        self.status_first: dict[str, m.AgentStatus] = {}
        self.samples: list[dict] = []  # {wall, procs: {name: {cpu_s, rss_mb, anon_mb, shmem_mb, locked_mb}}}
        self.window: tuple[float, float] | None = None
        self.status_last: dict[str, m.AgentStatus] = {}
        self.codes: dict = {}
        self.pids: dict[str, int] = {}
        self.stopped: dict[str, bool] = {}
        self.measuring = False
        self.lease_s = self._lease_s()
        self.agent_env: dict[str, dict[str, str]] = {}  # agent -> what LoadConfig.env_of added

    def _lease_s(self) -> float:
        from robot_bridge.config import load_bridge_config
        return float(load_bridge_config(self.cfg.bridge_config).lease_s)

    # --- start and stop ---------------------------------------------------------------------------
    def __enter__(self) -> "LoadRun":
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for old in ("state", "logs"):  # a run starts fresh: every agent from the policy file
            shutil.rmtree(self.out_dir / old, ignore_errors=True)
        world_files = {}
        if self.cfg.split_world:  # the groups share no floor that a camera sees: one world each
            for r in self.robot_ids:
                part = WorldConfig(cameras=tuple(c for c in self.world.cameras if self.owner[c.id] == r),
                                   robots=(self.world.robot(r),), physics_hz=self.world.physics_hz,
                                   seed=self.world.seed, tripod_radius_m=self.world.tripod_radius_m)
                world_files[f"world-{r}"] = self.out_dir / f"world-{r}.toml"
                world_files[f"world-{r}"].write_text(world_toml(part, self.cfg.fps))
        else:
            world_files["world"] = self.out_dir / "world.toml"
            world_files["world"].write_text(world_toml(self.world, self.cfg.fps))
        c = self.cfg
        self.site = ProcessSite(self.out_dir, robot=self.robot_ids[0], time_scale=c.time_scale, robots=tuple(self.robot_ids),
                         watch_detections=False, shared_memory=c.shared_memory)
        self.site.__enter__()
        try:
            self._start(world_files)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.site is None:
            return
        self.codes = self.site.close()
        self.pids = {n: p.pid for n, p in self.site.procs.items()}
        self.stopped = {n: p.poll() is not None for n, p in self.site.procs.items()}

    def _start(self, world_files: dict[str, Path]) -> None:
        c, site = self.cfg, self.site
        for name, path in world_files.items():
            site.start_world(path, name=name)
        for r in self.robot_ids:
            site.start_bridge(robot=r, config=c.bridge_config)
        up = [keys.ALIVE_SIM, *(keys.alive_bridge(r) for r in self.robot_ids)]
        site.wait(lambda o: all(k in o.alive for k in up), c.start_timeout_s,
                  f"the world and every bridge (see {self.out_dir / 'logs'})", detail=lambda: sorted(site.obs.alive))
        unknown = set(c.memtrace_agents) - {cam.id for cam in self.world.cameras}
        if unknown:
            raise ValueError(f"load.memtrace_agents: no such agent in this run: {sorted(unknown)}")
        for i, cam in enumerate(self.world.cameras):
            wrap = (["bench.memtrace", "--out", str(self.out_dir / "logs" / f"memtrace-{cam.id}.jsonl"),
                     "--every-s", str(c.memtrace_every_s), "--snapshot-every", str(c.memtrace_snapshot_every), "--"]
                    if cam.id in c.memtrace_agents else [])
            self.agent_env[cam.id] = c.env_of(i)
            site.start_agent(cam.id, policy=c.policy, seed=c.seed * 1000 + i + 1, config=c.agent_config,
                             robot=self.owner[cam.id], env=self.agent_env[cam.id], wrap=wrap)
        ids = [cam.id for cam in self.world.cameras]
        site.wait(lambda o: all(a in o.status and o.status[a].policy_id for a in ids), c.start_timeout_s,
                  "every agent with its policy", on_tick=self._drain,
                  detail=lambda: f"without one: {[a for a in ids if not (a in site.obs.status and site.obs.status[a].policy_id)]}")
        site.wait(lambda o: all(r in self.lease_latest and self.lease_latest[r][1].holder for r in self.robot_ids),
                  c.holder_timeout_s, "a lease holder per robot", on_tick=self._drain,
                  detail=lambda: {r: (s.holder if s else None) for r, (_, s) in self.lease_latest.items()})

    # --- what the operator reads ------------------------------------------------------------------
    def _drain(self) -> None:
        """Take what the site's callbacks stored (and empty its lists, so a long run stays small)."""
        o = self.site.obs
        with o.lock:  # in place: the callbacks hold bound ``append`` methods of these lists
            fwd, leases, gs = list(o.forwarded), list(o.leases), list(o.goal_status)
            del o.forwarded[:], o.leases[:], o.goal_status[:], o.detections[:]
            del o.truth[:-len(self.robot_ids)]
        for f in fwd:
            self.forwarded[f.robot].append(f)
            k = (f.robot, f.epoch)
            self.last_cmd_wall[k] = max(self.last_cmd_wall.get(k, 0.0), f.t_wall)
            if self.measuring and f.latency_s >= 0:
                self.latency_ms[f.agent].append(1000.0 * f.latency_s)
        for wall, st in leases:
            prev = self.lease_latest.get(st.robot)
            if prev is not None:
                self.lease_silence_max_s[st.robot] = max(self.lease_silence_max_s[st.robot], wall - prev[0])
            self.lease_latest[st.robot] = (wall, st)
            self.epoch_seen_wall.setdefault((st.robot, st.epoch), wall)
            if st.cause != "heartbeat":
                self.lease_events.append(st)
        self.goal_status += gs

    def check_leases(self, now: float) -> None:
        """A lease is suspect while its holder has no liveliness token, or has had no command
        accepted (a holder sends one per frame) for longer than the lease; stuck when it stays
        suspect for longer than the lease again (the bridge should have revoked it by then)."""
        lease_wall = self.lease_s / self.cfg.time_scale
        alive = self.site.alive_agents()
        for r in self.robot_ids:
            if r not in self.lease_latest:
                continue
            wall, st = self.lease_latest[r]
            suspect = False
            if st.holder is not None and not st.estop:
                k = (r, st.epoch)
                last = max(self.last_cmd_wall.get(k, 0.0), self.epoch_seen_wall.get(k, wall))
                suspect = st.holder not in alive or now - last > lease_wall
            since = self.suspect_since.get(r)
            if suspect and since is None:
                self.suspect_since[r] = now
            elif suspect:
                self.suspect_max_s[r] = max(self.suspect_max_s[r], now - since)
                if now - since > lease_wall and not any(s["robot"] == r and s["since"] == since for s in self.stuck):
                    self.stuck.append({"robot": r, "holder": st.holder, "epoch": st.epoch, "since": since,
                                       "holder_alive": st.holder in alive})
            else:
                self.suspect_since[r] = None

    def sample(self) -> dict:
        """CPU seconds and RSS of every process now (and of this operator process)."""
        procs = {n: {"cpu_s": proc_cpu_s(p.pid), **proc_mem_mb(p.pid)} for n, p in self.site.procs.items()}
        procs["operator"] = {"cpu_s": proc_cpu_s(os.getpid()), **proc_mem_mb(os.getpid())}
        s = {"wall": time.time(), "procs": procs, "machine_busy_s": machine_busy_s()}
        self.samples.append(s)
        return s

    # --- goals ------------------------------------------------------------------------------------
    def _goals(self, now: float) -> None:
        c = self.cfg
        done_states = ("reached", "failed", "unreachable", "cancelled")
        for r, g in self.goals.items():
            if g.current is not None:
                gid = g.current["goal"]
                ends = [s for s in self.goal_status if s.goal_id == gid and s.state in done_states
                        and s.agent != "operator"]
                timed_out = (now - g.current["sent_wall"]) * c.time_scale > c.goal_timeout_sim_s
                if ends or timed_out:
                    if not ends:
                        self.site.cancel_goal(gid, robot=r)
                    g.current.update(state=ends[0].state if ends else "timeout",
                                     sim_s=round((now - g.current["sent_wall"]) * c.time_scale, 2),
                                     by=sorted({s.agent for s in self.goal_status if s.goal_id == gid
                                                and s.agent != "operator"}))
                    g.results.append(g.current)
                    g.current = None
                    g.next_wall = now + c.goal_pause_sim_s / c.time_scale
                continue
            if now < g.next_wall or r not in self.lease_latest:
                continue
            holder = self.lease_latest[r][1].holder
            if holder is None:
                continue
            cam = holder
            neighbours = sorted({b if a == holder else a for a, b in self.site.edges() if holder in (a, b)}
                                & {k for k, v in self.owner.items() if v == r})
            if neighbours and self.rng.random() < c.neighbour_goal_fraction:
                cam = neighbours[int(self.rng.integers(len(neighbours)))]
            u, v = goal_pixel(self.world, cam, self.rng, c.goal_min_px, c.goal_max_px)
            g.n += 1
            gid = f"{r}-g{g.n}"
            self.site.send_goal(gid, cam, u, v, robot=r)
            g.current = {"goal": gid, "agent": cam, "holder_at_send": holder, "u": round(u, 1), "v": round(v, 1),
                         "sent_wall": now}

    # --- the measured phase -----------------------------------------------------------------------
    def measure(self, duration_s: float | None = None, on_sample=None) -> None:
        """Run the measured phase: goals, lease checks, samples every ``sample_s``; ``on_sample(run,
        sample)`` is called after each sample (soak uses it)."""
        c = self.cfg
        duration_s = c.duration_s if duration_s is None else duration_s
        self._drain()
        with self.site.obs.lock:
            self.status_first = {}
        self.measuring = True
        t0 = time.time()
        first_status_after = t0
        self.sample()
        next_sample = t0 + c.sample_s
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            now = time.time()
            self._drain()
            with self.site.obs.lock:
                for a, st in self.site.obs.status.items():
                    if a not in self.status_first and st.t_wall >= first_status_after:
                        self.status_first[a] = st
            self.check_leases(now)
            self._goals(now)
            for name, p in self.site.procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited with {p.returncode} during the run; see "
                                       f"{self.out_dir / 'logs' / (name + '.log')}")
            if now >= next_sample:
                s = self.sample()
                next_sample += c.sample_s
                if on_sample is not None:
                    on_sample(self, s)
            time.sleep(c.tick_s)  # the operator's loop period
        self._drain()
        self.sample()
        self.measuring = False
        with self.site.obs.lock:
            self.status_last = dict(self.site.obs.status)
        self.window = (t0, time.time())

    # --- the figures ------------------------------------------------------------------------------
    def world_late(self) -> dict | None:
        """The worlds' own frame counts at exit (their last log lines, summed), None when one did not
        print them."""
        total = {"frames": 0, "late": 0}
        for name in (n for n in self.site.procs if n == "world" or n.startswith("world-")):
            log = self.out_dir / "logs" / f"{name}.log"
            found = _WORLD_EXIT.findall(log.read_text(errors="replace")) if log.exists() else []
            if not found:
                return None
            total["frames"] += int(found[-1][0])
            total["late"] += int(found[-1][1])
        return total

    def result(self) -> dict:
        c = self.cfg
        first, last = self.samples[0], self.samples[-1]
        span = last["wall"] - first["wall"]
        procs = {}
        for name, s1 in last["procs"].items():
            s0 = first["procs"].get(name, {})
            cpu = (s1["cpu_s"] - s0["cpu_s"]) / span if s1.get("cpu_s") is not None and s0.get("cpu_s") is not None \
                and span > 0 else None
            rss = [s["procs"][name]["rss_mb"] for s in self.samples if s["procs"].get(name, {}).get("rss_mb")]
            procs[name] = {"cpu_pct_of_core": round(100 * cpu, 1) if cpu is not None else None,
                           "rss_mb": round(rss[-1], 1) if rss else None, "rss_max_mb": round(max(rss), 1) if rss else None,
                           "pid": self.pids.get(name, os.getpid() if name == "operator" else None),
                           "exit_code": self.codes.get(name), "stopped": self.stopped.get(name, name == "operator")}
        agents = {}
        for cam in self.world.cameras:
            a = cam.id
            f0, f1 = self.status_first.get(a), self.status_last.get(a)
            lat = self.latency_ms.get(a, [])
            agents[a] = {"robot": self.owner[a], "env": self.agent_env.get(a, {}),
                         "memtrace": a in c.memtrace_agents,
                         "frames": frame_figures(f0, f1, c.fps, c.time_scale) if f0 and f1 and f1 is not f0 else None,
                         "latency_ms": {"p50": _r(percentile(lat, 50)), "p99": _r(percentile(lat, 99)), "n": len(lat)},
                         "detect_ms": round(f1.detect_ms, 3) if f1 else None,
                         "policy_id": f1.policy_id if f1 else None, "policy_version": f1.policy_version if f1 else None,
                         "episodes": f1.episodes if f1 else None, "mode": f1.mode if f1 else None,
                         "rejected": f1.rejected if f1 else None, "peers": f1.peers if f1 else None}
        robots = {}
        for r in self.robot_ids:
            g = self.goals[r]
            res = g.results + ([{**g.current, "state": "open"}] if g.current is not None else [])
            states = Counter(x["state"] for x in res)
            fwd = self.forwarded.get(r, [])
            robots[r] = {"goals": {"sent": len(res), "reached": states.get("reached", 0),
                                   "failed": states.get("failed", 0) + states.get("unreachable", 0) + states.get("cancelled", 0),
                                   "timeout": states.get("timeout", 0), "open_at_end": states.get("open", 0),
                                   "reached_sim_s_median": _r(percentile([x["sim_s"] for x in res
                                                                          if x["state"] == "reached"], 50)),
                                   "list": res},
                         "commands_accepted": len(fwd),
                         "lease_changes": dict(Counter(x.cause for x in self.lease_events if x.robot == r)),
                         "double_controller_moments": controller_violations(fwd),
                         "stuck_leases": [s for s in self.stuck if s["robot"] == r],
                         "longest_suspect_lease_s": round(self.suspect_max_s.get(r, 0.0), 3),
                         "longest_lease_state_silence_s": round(self.lease_silence_max_s.get(r, 0.0), 3)}
        all_lat = [x for a in agents for x in self.latency_ms.get(a, [])]
        busy = None
        if first.get("machine_busy_s") is not None and last.get("machine_busy_s") is not None and span > 0:
            busy = (last["machine_busy_s"] - first["machine_busy_s"]) / span
        ours = sum(p["cpu_pct_of_core"] or 0 for p in procs.values()) / 100.0
        frames = [v["frames"] for v in agents.values() if v["frames"]]
        exp = sum(f["expected"] for f in frames)
        return {
            "config": asdict(c), "lease_s": self.lease_s,
            "window_wall_s": round(self.window[1] - self.window[0], 1) if self.window else None,
            "window_sim_s": round((self.window[1] - self.window[0]) * c.time_scale, 1) if self.window else None,
            "processes": procs, "agents": agents, "robots": robots,
            "totals": {
                "cpu_pct_of_core": round(sum(p["cpu_pct_of_core"] or 0 for p in procs.values()), 1),
                "latency_ms": {"p50": _r(percentile(all_lat, 50)), "p99": _r(percentile(all_lat, 99)), "n": len(all_lat)},
                "frames_expected": exp, "frames_received": sum(f["received"] for f in frames),
                "frames_dropped_by_agents": sum(f["dropped_by_agent"] for f in frames),
                "frames_handled": sum(f["handled"] for f in frames),
                "frames_never_arrived": sum(f["never_arrived"] for f in frames),
                "handled_fraction": round(sum(f["handled"] for f in frames) / exp, 4) if exp else None,
                "worst_agent_handled_fraction": min((f["handled_fraction"] for f in frames
                                                     if f["handled_fraction"] is not None), default=None),
                "keeps_up": bool(frames) and len(frames) == len(agents) and all(
                    f["handled_fraction"] is not None and f["handled_fraction"] >= c.keep_up_fraction for f in frames),
                "goals_sent": sum(v["goals"]["sent"] for v in robots.values()),
                "goals_reached": sum(v["goals"]["reached"] for v in robots.values()),
                "double_controller_moments": sum(v["double_controller_moments"] for v in robots.values()),
                "stuck_leases": sum(len(v["stuck_leases"]) for v in robots.values()),
            },
            "world_frames_whole_run": self.world_late(),
            "all_stopped": all(p["stopped"] for p in procs.values()),
            "clean_exit": all(code == 0 for code in self.codes.values()),
            "machine": {**machine(), "busy_cores": _r(busy), "others_cores": _r(busy - ours) if busy is not None else None},
        }


def _r(x: float | None, nd: int = 2) -> float | None:
    return None if x is None else round(x, nd)


def machine() -> dict:
    """What else this machine was doing: load averages and CPU count (quote them with the figures)."""
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {"cpus": os.cpu_count(), "loadavg_1_5_15": [round(x, 2) for x in load] if load else None,
            "time": time.strftime("%Y-%m-%d %H:%M:%S")}


def format_report(res: dict) -> str:
    c, t = res["config"], res["totals"]
    lines = [f"load: {c['agents']} agents, {c['robots']} robots, {c['fps']:g} fps per simulated second, time x"
             f"{c['time_scale']:g}; measured {res['window_wall_s']} wall s = {res['window_sim_s']} simulated s "
             f"(machine: {res['machine']['cpus']} cpus, load {res['machine']['loadavg_1_5_15']}, busy "
             f"{res['machine']['busy_cores']} cores of which other users' processes {res['machine']['others_cores']})", "",
             f"{'process':14} {'cpu % core':>10} {'rss MB':>8} {'exit':>5}"]
    for n, p in res["processes"].items():
        lines.append(f"{n:14} {_s(p['cpu_pct_of_core']):>10} {_s(p['rss_mb']):>8} {_s(p['exit_code']):>5}")
    lines.append(f"{'total':14} {t['cpu_pct_of_core']:>10}")
    lines += ["", f"{'agent':8} {'robot':5} {'expected':>8} {'received':>8} {'dropped':>7} {'handled':>7} "
              f"{'missing':>7} {'lat p50':>8} {'lat p99':>8} {'n':>6} {'detect':>7} mode"]
    for a, v in res["agents"].items():
        f = v["frames"] or {}
        la = v["latency_ms"]
        lines.append(f"{a:8} {v['robot']:5} {_s(f.get('expected')):>8} {_s(f.get('received')):>8} "
                     f"{_s(f.get('dropped_by_agent')):>7} {_s(f.get('handled')):>7} {_s(f.get('never_arrived')):>7} "
                     f"{_s(la['p50']):>8} {_s(la['p99']):>8} {la['n']:>6} {_s(v['detect_ms']):>7} {v['mode']}")
    lines += ["", f"frames: expected {t['frames_expected']}, received {t['frames_received']}, dropped by agents "
              f"{t['frames_dropped_by_agents']}, handled {t['frames_handled']} ({_s(t['handled_fraction'])}), "
              f"never arrived {t['frames_never_arrived']}; world (whole run): {res['world_frames_whole_run']}",
              f"frame -> accepted command latency, all agents: p50 {_s(t['latency_ms']['p50'])} ms, p99 "
              f"{_s(t['latency_ms']['p99'])} ms ({t['latency_ms']['n']} commands)"]
    for r, v in res["robots"].items():
        g = v["goals"]
        lines.append(f"robot {r}: goals sent {g['sent']}, reached {g['reached']}, failed {g['failed']}, timed out "
                     f"{g['timeout']} (median {_s(g['reached_sim_s_median'])} simulated s); commands accepted "
                     f"{v['commands_accepted']}; lease changes {v['lease_changes']}; double controllers "
                     f"{v['double_controller_moments']}; stuck leases {len(v['stuck_leases'])} (longest suspect "
                     f"{v['longest_suspect_lease_s']} s)")
    lines.append(f"keeps up (every agent handles >= {c['keep_up_fraction']:g} of its frames): {t['keeps_up']} "
                 f"(worst agent {_s(t['worst_agent_handled_fraction'])})")
    lines.append(f"every process stopped: {res['all_stopped']}; clean exit: {res['clean_exit']}")
    return "\n".join(lines)


def _s(x) -> str:
    return "-" if x is None else f"{x}"


def run(cfg: LoadConfig, out_dir: Path) -> dict:
    with LoadRun(cfg, out_dir) as lr:
        lr.measure()
    return lr.result()


def install_sigterm() -> None:
    """SIGTERM ends a run like Ctrl-C does: through the ``finally`` that stops every process."""
    def on_term(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_term)


def config_from_args(a) -> LoadConfig:
    return LoadConfig(agents=a.agents, robots=a.robots, time_scale=a.time_scale, duration_s=a.duration, fps=a.fps,
                      world=a.world, policy=a.policy, seed=a.seed, sample_s=a.sample_s,
                      neighbour_goal_fraction=a.neighbour_goals, goal_timeout_sim_s=a.goal_timeout,
                      split_world=a.split_world, shared_memory=a.shared_memory == "on",
                      agent_env_groups=tuple(a.agent_env_group),
                      memtrace_agents=tuple(a.memtrace_agent), memtrace_every_s=a.memtrace_every_s,
                      memtrace_snapshot_every=a.memtrace_snapshot_every)


def add_common_args(p: argparse.ArgumentParser) -> None:
    d = LoadConfig
    p.add_argument("--agents", type=int, default=d.agents, help=f"agents (cameras) in all (default {d.agents})")
    p.add_argument("--robots", type=int, default=d.robots, help=f"robots, one bridge each (default {d.robots})")
    p.add_argument("--time-scale", type=float, default=d.time_scale, help="simulated seconds per wall second")
    p.add_argument("--fps", type=float, default=d.fps, help=f"frames per simulated second per camera (default {d.fps:g})")
    p.add_argument("--world", default=d.world, help="world file with <robot>c<n> cameras (default dvs16.toml)")
    p.add_argument("--policy", default=d.policy, help="the agents' starting policy")
    p.add_argument("--sample-s", type=float, default=d.sample_s, help="CPU/RSS sample period, wall s")
    p.add_argument("--neighbour-goals", type=float, default=d.neighbour_goal_fraction,
                   help="share of goals in a neighbour's view, once its gate is known")
    p.add_argument("--goal-timeout", type=float, default=d.goal_timeout_sim_s, help="simulated s per goal")
    p.add_argument("--split-world", action="store_true", help="one world process per robot's group")
    p.add_argument("--shared-memory", choices=("on", "off"), default="on" if d.shared_memory else "off",
                   help="Zenoh shared memory in every process (default off, as in odvs)")
    p.add_argument("--agent-env-group", action="append", default=[], metavar="'NAME=VALUE ...'",
                   help="a group of agents with this added to their environment, side by side with the "
                        "others (repeatable; agents take turns: none, group 1, group 2, ...)")
    p.add_argument("--memtrace-agent", action="append", default=[], metavar="ID",
                   help="run this agent under bench.memtrace (logs/memtrace-ID.jsonl; repeatable)")
    p.add_argument("--memtrace-every-s", type=float, default=d.memtrace_every_s,
                   help="bench.memtrace record period, wall s")
    p.add_argument("--memtrace-snapshot-every", type=int, default=d.memtrace_snapshot_every, metavar="N",
                   help="bench.memtrace: the top source lines in every N-th record")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--workdir", default=None, help="logs and state (default out/load)")
    p.add_argument("--json", action="store_true", help="print the JSON result instead of the report")


# ------------------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_args(p)
    p.add_argument("--duration", type=float, default=LoadConfig.duration_s, help="wall seconds measured")
    p.add_argument("--out", default=None, help="write the JSON result here")
    a = p.parse_args(argv)
    try:
        cfg = config_from_args(a)
    except ValueError as exc:
        p.error(str(exc))
    install_sigterm()
    workdir = Path(a.workdir or ROOT / "out" / "load")
    try:
        res = run(cfg, workdir)
    except KeyboardInterrupt:
        print("bench.load: interrupted; every process was stopped", file=sys.stderr)
        return 130
    emit(res, a.out, a.json, format_report)
    return 0 if res["all_stopped"] and res["totals"]["double_controller_moments"] == 0 else 1


def emit(res: dict, out: str | None, as_json: bool, fmt) -> None:
    """Write the result to ``out`` (JSON) when given, and print it: JSON or ``fmt(res)``."""
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(res, indent=1, sort_keys=True, default=float))
    print(json.dumps(res, indent=1, default=float) if as_json else fmt(res))


if __name__ == "__main__":
    sys.exit(main())
