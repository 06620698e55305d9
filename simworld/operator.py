"""The site operator's view of a running system: start processes, watch the traffic, place the robot.

Used by ``odvs-sim demo`` and by the process-level tests. A ``Site`` owns one Zenoh session (the
seed every process it starts connects to) and records, through callbacks that only decode and
append, what the system says about itself: presence, agent status, lease changes, accepted
commands, goal reports, gate reports, detections and ground truth. Processes are started as
programs (``python -m ...``) and ended by their PID; simworld never imports the agent.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from protocol import keys
from protocol import messages as m
from runtime.session import SessionConfig, free_port, open_session, wait_for_peers

ROOT = Path(__file__).resolve().parent.parent
SIM_BRIDGE_PROFILE = Path(__file__).resolve().parent / "worlds" / "sim_robot_bridge.toml"
DEMO_AGENT_CONFIG = Path(__file__).resolve().parent / "worlds" / "demo_agent.toml"


@dataclass
class Observed:
    lock: threading.RLock = field(default_factory=threading.RLock)
    alive: set = field(default_factory=set)
    status: dict = field(default_factory=dict)
    first_policy_wall: dict = field(default_factory=dict)
    leases: list = field(default_factory=list)  # (wall, LeaseState)
    forwarded: list = field(default_factory=list)
    goal_status: list = field(default_factory=list)
    truth: list = field(default_factory=list)
    detections: list = field(default_factory=list)
    gates: dict = field(default_factory=dict)
    bad: int = 0
    keep_detections: bool = True


class Site:
    def __init__(self, workdir: Path, robot: str = "r1", time_scale: float = 1.0, port: int | None = None,
                 rerun_dir: str | Path | None = None, rerun_url: str | None = None, rerun_id: str = "odvs",
                 robots: tuple[str, ...] | None = None, watch_detections: bool = True,
                 shared_memory: bool = False) -> None:
        """``rerun_dir``: every process saves its part of one recording (id ``rerun_id``) to
        ``<rerun_dir>/<process>.rrd``; ``rerun_url``: and sends it to that hub.

        ``robots``: every robot of the site (default just ``robot``); lease states, accepted
        commands, goal reports and ground truth of all of them land in the same ``Observed`` lists
        (each message names its robot). ``watch_detections`` False: do not subscribe to the agents'
        detections at all (with many agents, decoding them would cost the operator a core).
        ``shared_memory``: Zenoh shared memory on in every process and the operator's session
        (``SessionConfig.shared_memory``; off by default, as in every odvs process)."""
        self.workdir = Path(workdir)
        self.rerun_dir = Path(rerun_dir) if rerun_dir else None
        self.rerun_url = rerun_url
        self.rerun_id = rerun_id
        (self.workdir / "logs").mkdir(parents=True, exist_ok=True)
        self.robot = robot
        self.robots = tuple(robots) if robots else (robot,)
        self.watch_detections = watch_detections
        self.shared_memory = shared_memory
        self.scale = time_scale
        self.port = port or free_port()
        self.obs = Observed()
        self.procs: dict[str, subprocess.Popen] = {}
        self.started_wall: dict[str, float] = {}
        self.stopped_wall: dict[str, float] = {}
        self.cpu: dict[str, float | None] = {}
        self._logs: list = []
        self.session = None
        self._subs: list = []

    # --- session ---------------------------------------------------------------------------------
    def __enter__(self) -> "Site":
        self.session = open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{self.port}",),
                                                  shared_memory=self.shared_memory))
        self._subscribe()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> dict[str, int | None]:
        # A second Ctrl-C while stopping would leave processes behind: ignore it until they are gone.
        main = threading.current_thread() is threading.main_thread()
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            codes = self.stop_all()
        finally:
            if main:
                signal.signal(signal.SIGINT, old)
        if self.session is not None:
            for s in self._subs:
                try:
                    s.undeclare()
                except Exception:  # noqa: BLE001 - closing anyway
                    pass
            self.session.close()
            self.session = None
        for f in self._logs:
            f.close()
        self._logs = []
        return codes

    def _subscribe(self) -> None:
        o = self.obs

        def store(cls, sink):
            def cb(sample):
                msg, err = m.try_decode(cls, sample.payload.to_bytes())
                with o.lock:
                    if err is not None:
                        o.bad += 1
                    else:
                        sink(msg)
            return cb

        def on_alive(sample):
            with o.lock:
                key = str(sample.key_expr)
                if sample.kind == zenoh.SampleKind.PUT:
                    o.alive.add(key)
                else:
                    o.alive.discard(key)

        def on_status(msg):
            o.status[msg.agent] = msg
            if msg.policy_id and msg.agent not in o.first_policy_wall:
                o.first_policy_wall[msg.agent] = time.time()

        def on_det(msg):
            if o.keep_detections:
                o.detections.append(msg)

        s = self.session
        self._subs = [
            s.liveliness().declare_subscriber(keys.ALL_ALIVE, on_alive, history=True),
            s.declare_subscriber(keys.ALL_STATUS, store(m.AgentStatus, on_status)),
        ]
        for r in self.robots:
            self._subs += [
                s.declare_subscriber(keys.lease(r), store(m.LeaseState, lambda x: o.leases.append((time.time(), x)))),
                s.declare_subscriber(keys.forwarded(r), store(m.Forwarded, o.forwarded.append)),
                s.declare_subscriber(keys.goal_statuses(r), store(m.GoalStatus, o.goal_status.append)),
                s.declare_subscriber(keys.sim_truth(r), store(m.Truth, o.truth.append)),
            ]
        if self.watch_detections:
            self._subs.append(s.declare_subscriber(keys.ALL_DETECTIONS, store(m.Detection, on_det)))
        self._subs.append(s.declare_subscriber(keys.ALL_GATES, store(m.GateReport,
                                                                     lambda x: o.gates.__setitem__(x.agent, x))))

    # --- processes -------------------------------------------------------------------------------
    def rerun_args(self, name: str) -> list[str]:
        """The ``--rerun`` flags of process ``name`` (none when the site does not record)."""
        sinks = []
        if self.rerun_dir is not None:
            self.rerun_dir.mkdir(parents=True, exist_ok=True)
            sinks.append(f"save:{self.rerun_dir / (name + '.rrd')}")
        if self.rerun_url:
            sinks.append(f"connect:{self.rerun_url}")
        return ["--rerun", ",".join(sinks), "--rerun-id", self.rerun_id] if sinks else []

    def zenoh_args(self) -> list[str]:
        return ["--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", f"tcp/127.0.0.1:{self.port}",
                "--shared-memory", "on" if self.shared_memory else "off"]

    def spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
        """``python -m argv...`` as process ``name``, its output in ``logs/<name>.log``; ``env``
        adds to (or overrides) this process's environment."""
        logf = open(self.workdir / "logs" / f"{name}.log", "a")
        self._logs.append(logf)
        env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               "PYTHONUNBUFFERED": "1", **(env or {})}
        p = subprocess.Popen([sys.executable, "-m", *argv], stdout=logf, stderr=subprocess.STDOUT,
                             cwd=str(ROOT), env=env)
        self.procs[name] = p
        self.started_wall[name] = time.time()
        return p

    def start_world(self, world: str | Path, extra: list[str] = (), name: str = "world") -> None:
        """The simulated world (process ``name``; a site may run several, each with its own part)."""
        self.spawn(name, ["simworld.cli", "run", "--world", str(world), "--time-scale", str(self.scale),
                          *self.rerun_args(name), *extra, *self.zenoh_args()])

    def start_bridge(self, extra: list[str] = (), config: str | Path | None = SIM_BRIDGE_PROFILE,
                     robot: str | None = None) -> None:
        """The bridge of ``robot`` (default the site's robot: process "bridge"; another robot's
        bridge is process "bridge-<robot>", with its own state directory)."""
        if config is not None:
            extra = ["--config", str(config), *extra]
        name = "bridge" if robot is None else f"bridge-{robot}"
        self.spawn(name, ["robot_bridge.cli", "run", "--robot", robot or self.robot, "--time-scale", str(self.scale),
                          "--state-dir", str(self.workdir / "state" / name), *self.rerun_args(name), *extra,
                          *self.zenoh_args()])

    def start_agent(self, agent: str, policy: str | Path | None = None, extra: list[str] = (), seed: int = 1,
                    config: str | Path | None = DEMO_AGENT_CONFIG, robot: str | None = None,
                    env: dict[str, str] | None = None, wrap: list[str] = ()) -> None:
        """Agent ``agent`` (process "agent-<agent>") driving ``robot`` (default the site's robot),
        with ``env`` added to its environment; ``wrap`` (a module and its arguments, ending in
        "--") runs the agent's module under another, e.g. ``bench.memtrace``."""
        argv = ["agent.cli", "run", "--id", agent, "--robot", robot or self.robot,
                "--state-dir", str(self.workdir / "state"),
                "--time-scale", str(self.scale), "--seed", str(seed)]
        if config is not None:
            argv += ["--config", str(config)]
        if policy is not None:
            argv += ["--policy", str(policy)]
        self.spawn(f"agent-{agent}", [*wrap, *argv, *self.rerun_args(f"agent-{agent}"), *extra, *self.zenoh_args()],
                   env=env)

    def signal(self, name: str, sig: int) -> None:
        p = self.procs[name]
        if p.poll() is None:
            os.kill(p.pid, sig)

    def cpu_seconds(self, name: str) -> float | None:
        """User + system CPU time of a running process (Linux /proc), None when unknown."""
        p = self.procs[name]
        try:
            fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            return None

    def stop(self, name: str, timeout: float = 15.0) -> int | None:
        p = self.procs[name]
        if p.poll() is None:
            self.cpu[name] = self.cpu_seconds(name)
            self.stopped_wall[name] = time.time()
            os.kill(p.pid, signal.SIGCONT)  # a stopped process cannot handle SIGTERM
            p.send_signal(signal.SIGTERM)
        try:
            return p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)
            return None

    def stop_all(self) -> dict[str, int | None]:
        def bridge(n: str) -> bool:
            return n == "bridge" or n.startswith("bridge-")
        order = [n for n in self.procs if n.startswith("agent")] + [n for n in self.procs if bridge(n)] + \
                [n for n in self.procs if not n.startswith("agent") and not bridge(n)]
        codes = {}
        for name in order:
            if self.procs[name].returncode is not None and name in codes:
                continue
            codes[name] = self.stop(name)
        return codes

    # --- waiting and acting ----------------------------------------------------------------------
    def wait(self, cond, timeout_wall: float, what: str = "", check_procs: bool = True, tick=None) -> bool:
        deadline = time.monotonic() + timeout_wall
        while time.monotonic() < deadline:
            with self.obs.lock:
                if cond(self.obs):
                    return True
            if check_procs:
                for name, p in self.procs.items():
                    if p.poll() is not None and p.returncode != 0 and not getattr(p, "_expected_exit", False):
                        raise RuntimeError(f"{name} exited with {p.returncode} while waiting for {what}; "
                                           f"see {self.workdir / 'logs' / (name + '.log')}")
            if tick is not None:
                tick()
            time.sleep(0.05)
        return False

    def expect_exit(self, name: str) -> None:
        self.procs[name]._expected_exit = True  # type: ignore[attr-defined]

    def alive_agents(self) -> set[str]:
        with self.obs.lock:
            return {k.rsplit("/", 1)[-1] for k in self.obs.alive if "/alive/va/" in k}

    def wait_peers(self, n: int = 1, timeout: float = 5.0) -> bool:
        return wait_for_peers(self.session, n, timeout)

    def place(self, x: float, y: float, yaw: float, robot: str | None = None) -> None:
        import zenoh
        r = robot or self.robot
        self.session.put(keys.sim_control(r), m.encode(m.SimControl(robot=r, op="place", x=x, y=y,
                                                                    yaw=math.remainder(yaw, 2 * math.pi))),
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def send_goal(self, goal_id: str, agent: str, u: float, v: float, robot: str | None = None) -> None:
        import zenoh
        r = robot or self.robot
        self.session.put(keys.goal(r), m.encode(m.Goal(robot=r, goal_id=goal_id, agent=agent,
                                                       u=u, v=v, t_wall=time.time())),
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def cancel_goal(self, goal_id: str, detail: str = "operator timeout", robot: str | None = None) -> None:
        import zenoh
        r = robot or self.robot
        self.session.put(keys.goal_status(r, "operator"), m.encode(m.GoalStatus(
            robot=r, goal_id=goal_id, agent="operator", state="failed", next_agent=None,
            t_wall=time.time(), detail=detail)), congestion_control=zenoh.CongestionControl.BLOCK)

    def holder(self, robot: str | None = None) -> str | None:
        """The holder in the newest lease state (of ``robot``; default: of any robot, as with one)."""
        with self.obs.lock:
            for _, st in reversed(self.obs.leases):
                if robot is None or st.robot == robot:
                    return st.holder
            return None

    def edges(self, min_samples: int = 3) -> set[tuple[str, str]]:
        with self.obs.lock:
            reps = list(self.obs.gates.values())
        out = set()
        for rep in reps:
            for g in rep.gates:
                if g.samples >= min_samples:
                    out.add(tuple(sorted((rep.agent, g.peer))))
        return out


def controller_violations(forwarded: list[m.Forwarded]) -> int:
    """Moments at which two controllers' commands were accepted: an accepted command of an older
    epoch after a newer one, or two agents accepted under one epoch."""
    violations, newest, owner = 0, 0, {}
    for f in forwarded:
        if f.epoch < newest or owner.setdefault(f.epoch, f.agent) != f.agent:
            violations += 1
        newest = max(newest, f.epoch)
    return violations
