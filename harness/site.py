"""A site of odvs processes on this machine, started, watched and stopped as its operator would.

``ProcessSite`` starts the simulated world, robot bridges and Vision Agents as programs
(``python -m simworld.cli run``, ``robot_bridge.cli``, ``agent.cli``), each with its output in
``<workdir>/logs/<name>.log``, and ends each one by its PID (SIGCONT, SIGTERM, then SIGKILL after a
bound). It owns one Zenoh session, the operator's: the seed every process connects to, and the
observer that records what the system says about itself (``harness.observe.Observed``). It never
imports the processes' packages: what it knows of them comes over Zenoh, as for any operator.

How the processes are linked, chosen when the site is made:

- plain (the default): every process on 127.0.0.1, plain TCP on free ports; the demo, most tests
  and the benches;
- ``tls_site=DIR`` (a site authority made by ``odvs-site init``): every link mutual TLS with the
  site ACL; the operator's session is node ``operator``, every process gets its own node's
  ``--tls-dir`` (world: ``world``, bridge of robot R: ``bridge-R``, agent A: ``A``);
- ``net=`` a ``harness.netns.Net`` (root only) and ``hosts=`` process name -> host: each process
  runs inside its host's network namespace and listens on ``tcp/<host address>:<zenoh_port>``;
  the operator's session listens on the Net's observer address, on the switch side, so it sees
  every host without being cut, delayed or dropped with them.

``lease_ms`` gives the operator's session and every process that Zenoh link lease
(``--lease-ms``): how soon a hung or cut-off peer is dropped.

Waiting: ``wait(cond, timeout_s, what)`` is ``runtime.wait.wait_until`` over ``Observed`` (read
under its lock) that also fails at once, naming the log, when a process exits unexpectedly.
Puts of the operator (``place``, ``send_goal``, ``put``) first wait until the operator's session
knows a matching subscriber: a put before the subscriber's declaration has arrived is lost.

Threads: the caller's thread does everything here; the operator session's callback threads
(Zenoh's, one per subscriber) only decode and append (``harness.observe``).
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from protocol import keys
from protocol import messages as m
from runtime.session import SessionConfig, free_port, open_session, wait_for_peers

from .observe import Observed, subscribe
from runtime.wait import WaitTimeout, wait_until

ROOT = Path(__file__).resolve().parent.parent
WORLDS = ROOT / "simworld" / "worlds"
SIM_BRIDGE_PROFILE = WORLDS / "sim_robot_bridge.toml"  # the simulated robot's bridge settings
DEMO_AGENT_CONFIG = WORLDS / "demo_agent.toml"  # the demo's agent settings
MATCH_TIMEOUT_S = 20.0  # bound for a subscriber to become known before an operator put


class ProcessSite:
    """World, bridges and agents as processes, and the operator's session that watches them.

    ``with ProcessSite(workdir, time_scale=4.0) as site:`` opens the session; leaving the block
    (or ``close()``) stops every process by its PID and closes the session.
    """

    def __init__(self, workdir: str | Path, *, robot: str = "r1", robots: tuple[str, ...] | None = None,
                 time_scale: float = 1.0, port: int | None = None, rerun_dir: str | Path | None = None,
                 rerun_url: str | None = None, rerun_id: str = "odvs", watch_detections: bool = True,
                 shared_memory: bool = False, lease_ms: int | None = None, tls_site: str | Path | None = None,
                 net=None, hosts: dict[str, str] | None = None, zenoh_port: int = 7447) -> None:
        """``rerun_dir``: every process saves its part of one recording (id ``rerun_id``) to
        ``<rerun_dir>/<process>.rrd``; ``rerun_url``: and sends it to that hub.

        ``robots``: every robot of the site (default just ``robot``); lease states, accepted
        commands, goal reports and ground truth of all of them land in the same ``Observed`` lists
        (each message names its robot). ``watch_detections`` False: do not subscribe to the agents'
        detections at all. ``shared_memory``: Zenoh shared memory on in every process and the
        operator's session (``SessionConfig.shared_memory``; off by default, as in every odvs
        process). ``tls_site``, ``net``/``hosts``/``zenoh_port`` and ``lease_ms``: see the module
        docstring."""
        if net is not None and tls_site is not None:
            raise ValueError("ProcessSite: tls_site and net together are not supported (the site's certificates "
                             "name 127.0.0.1, the Net's hosts have their own addresses)")
        if (net is None) != (hosts is None):
            raise ValueError("ProcessSite: net and hosts go together (hosts maps each process name to a host)")
        if net is not None and net.observer_addr is None:
            raise ValueError("ProcessSite: the Net needs an observer address (NetConfig.observer) and must be up")
        if lease_ms is not None and (isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms <= 0):
            raise ValueError(f"ProcessSite: lease_ms must be an int > 0, got {lease_ms!r}")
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
        self.lease_ms = lease_ms
        self.tls_site = Path(tls_site) if tls_site is not None else None
        self.net, self.hosts, self.zenoh_port = net, dict(hosts or {}), zenoh_port
        self.port = port or free_port(net.observer_addr if net is not None else "127.0.0.1")
        self.obs = Observed()
        self.procs: dict[str, subprocess.Popen] = {}  # name -> its latest process
        self.started: list[tuple[str, subprocess.Popen]] = []  # every process ever started, in order
        self.started_wall: dict[str, float] = {}
        self.stopped_wall: dict[str, float] = {}
        self.cpu: dict[str, float | None] = {}
        self._expected_exit: set[int] = set()  # PIDs allowed to exit on their own (killed by the test)
        self._node: dict[str, str] = {}  # process name -> its node in the site authority (TLS)
        self._logs: list = []
        self._publishers: dict[str, object] = {}
        self.session = None
        self._subs: list = []

    # --- the operator's session ------------------------------------------------------------------
    @property
    def seed(self) -> str:
        """The endpoint every process and tool connects to: the operator's session."""
        if self.net is not None:
            return f"tcp/{self.net.observer_addr}:{self.port}"
        return f"{'tls' if self.tls_site else 'tcp'}/127.0.0.1:{self.port}"

    def node_dir(self, node: str) -> Path:
        """A node's directory in the site authority (``tls_site``)."""
        if self.tls_site is None:
            raise ValueError("node_dir: this site runs without TLS")
        from security.authority import NODES_DIR
        return self.tls_site / NODES_DIR / node

    def tool_args(self) -> list[str]:
        """What an ``odvs-agent``/``odvs-bridge`` tool needs to reach this site as the operator."""
        tls = ["--tls-dir", str(self.node_dir("operator"))] if self.tls_site else []
        return ["--connect", self.seed, *tls]

    def session_config(self) -> SessionConfig:
        kw = {"lease_ms": self.lease_ms} if self.lease_ms else {}
        tls = {"tls_dir": str(self.node_dir("operator"))} if self.tls_site else {}
        return SessionConfig(listen=(self.seed,), shared_memory=self.shared_memory, **kw, **tls)

    def open(self) -> "ProcessSite":
        self.session = open_session(self.session_config())
        self._subs = subscribe(self.session, self.obs, self.robots, self.watch_detections)
        return self

    def __enter__(self) -> "ProcessSite":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> dict[str, int | None]:
        """Stop every process (agents first, then bridges, then the rest) and close the session;
        returns each process's exit code (None: it had to be killed). Safe to call again."""
        # A second Ctrl-C while stopping would leave processes behind: ignore it until they are gone.
        main = threading.current_thread() is threading.main_thread()
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            codes = self.stop_all()
        finally:
            if main:
                signal.signal(signal.SIGINT, old)
        if self.session is not None:
            for e in [*self._publishers.values(), *self._subs]:
                try:
                    e.undeclare()
                except Exception:  # noqa: BLE001 - closing anyway
                    pass
            self._publishers, self._subs = {}, []
            self.session.close()
            self.session = None
        for f in self._logs:
            f.close()
        self._logs = []
        return codes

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

    def zenoh_args(self, name: str) -> list[str]:
        """Where process ``name`` listens and whom it connects to (and its lease, TLS node)."""
        if self.net is not None:
            if name not in self.hosts:
                raise ValueError(f"ProcessSite: no host for process {name!r}; hosts: {sorted(self.hosts)}")
            listen = f"tcp/{self.net.addr(self.hosts[name])}:{self.zenoh_port}"
        else:
            listen = f"{'tls' if self.tls_site else 'tcp'}/127.0.0.1:{free_port()}"
        out = ["--listen", listen, "--connect", self.seed, "--shared-memory", "on" if self.shared_memory else "off"]
        if self.lease_ms:
            out += ["--lease-ms", str(self.lease_ms)]
        if self.tls_site:
            out += ["--tls-dir", str(self.node_dir(self._node.get(name, name.removeprefix("agent-"))))]
        return out

    def spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
        """``python -m argv...`` as process ``name``, its output appended to ``logs/<name>.log``;
        ``env`` adds to (or overrides) this process's environment. A name may be reused once its
        process has ended."""
        old = self.procs.get(name)
        if old is not None and old.poll() is None:
            raise ValueError(f"ProcessSite: {name!r} is still running (pid {old.pid}); stop it first")
        log_path = self.workdir / "logs" / f"{name}.log"
        full_env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                    "PYTHONUNBUFFERED": "1", **(env or {})}
        if self.net is not None:
            p = self.net.python(self.hosts[name], ["-m", *argv], log_path, env=full_env)
        else:
            logf = open(log_path, "a")
            self._logs.append(logf)
            p = subprocess.Popen([sys.executable, "-m", *argv], stdout=logf, stderr=subprocess.STDOUT,
                                 cwd=str(ROOT), env=full_env)
        self.procs[name] = p
        self.started.append((name, p))
        self.started_wall[name] = time.time()
        return p

    def start_world(self, world: str | Path, extra: list[str] = (), name: str = "world") -> None:
        """The simulated world (process ``name``; a site may run several, each with its own part)."""
        self._node[name] = "world"
        self.spawn(name, ["simworld.cli", "run", "--world", str(world), "--time-scale", str(self.scale),
                          *self.rerun_args(name), *extra, *self.zenoh_args(name)])

    def start_bridge(self, extra: list[str] = (), config: str | Path | None = SIM_BRIDGE_PROFILE,
                     robot: str | None = None) -> None:
        """The bridge of ``robot`` (default the site's robot: process "bridge"; another robot's
        bridge is process "bridge-<robot>", with its own state directory)."""
        if config is not None:
            extra = ["--config", str(config), *extra]
        name = "bridge" if robot is None else f"bridge-{robot}"
        self._node[name] = f"bridge-{robot or self.robot}"
        self.spawn(name, ["robot_bridge.cli", "run", "--robot", robot or self.robot, "--time-scale", str(self.scale),
                          "--state-dir", str(self.workdir / "state" / name), *self.rerun_args(name), *extra,
                          *self.zenoh_args(name)])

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
        name = f"agent-{agent}"
        self._node[name] = agent
        self.spawn(name, [*wrap, *argv, *self.rerun_args(name), *extra, *self.zenoh_args(name)], env=env)

    def signal(self, name: str, sig: int) -> None:
        p = self.procs[name]
        if p.poll() is None:
            os.kill(p.pid, sig)

    def expect_exit(self, name: str) -> None:
        """Process ``name`` may end on its own from now on (the test is about to kill it)."""
        self._expected_exit.add(self.procs[name].pid)

    def cpu_seconds(self, name: str) -> float | None:
        """User + system CPU time of a running process (Linux /proc), None when unknown."""
        p = self.procs[name]
        try:
            fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            return None

    def stop(self, name: str, timeout_s: float = 15.0) -> int | None:
        """SIGTERM process ``name`` by its PID and wait for it (SIGKILL after ``timeout_s``); its
        exit code, or None when it had to be killed."""
        p = self.procs[name]
        if p.poll() is None:
            self.cpu[name] = self.cpu_seconds(name)
            self.stopped_wall[name] = time.time()
            os.kill(p.pid, signal.SIGCONT)  # a stopped process cannot handle SIGTERM
            p.send_signal(signal.SIGTERM)
        try:
            return p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)
            return None

    def stop_all(self) -> dict[str, int | None]:
        def bridge(n: str) -> bool:
            return n == "bridge" or n.startswith("bridge-")
        order = [n for n in self.procs if n.startswith("agent")] + [n for n in self.procs if bridge(n)] + \
                [n for n in self.procs if not n.startswith("agent") and not bridge(n)]
        codes = {name: self.stop(name) for name in order}
        for name, p in self.started:  # an earlier process of a reused name (normally long gone)
            if p.poll() is None:
                p.kill()
                p.wait(timeout=5)
        return codes

    def running(self) -> list[str]:
        """``name (pid N)`` of every process this site started that still runs."""
        return [f"{name} (pid {p.pid})" for name, p in self.started if p.poll() is None]

    def check_procs(self) -> None:
        """Raise ``RuntimeError`` naming the log when a process has exited with an error and the
        test did not say it would (``expect_exit``)."""
        for name, p in self.procs.items():
            if p.poll() is not None and p.returncode != 0 and p.pid not in self._expected_exit:
                raise RuntimeError(f"{name} exited with {p.returncode}; see {self.workdir / 'logs' / (name + '.log')}")

    # --- waiting ---------------------------------------------------------------------------------
    def wait(self, cond, timeout_s: float, what: str, check_procs: bool = True, on_tick=None, detail=None,
             step_s: float = 0.05):
        """``cond(observed)``'s first truthy value (read under the lock), within ``timeout_s``;
        ``WaitTimeout`` naming ``what`` (and ``detail()``) otherwise. With ``check_procs`` a process
        that exits with an error ends the wait at once (``check_procs``); ``on_tick()`` runs
        between polls."""
        def pred():
            with self.obs.lock:
                return cond(self.obs)

        def tick():
            if check_procs:
                self.check_procs()
            if on_tick is not None:
                on_tick()
        return wait_until(pred, timeout_s, what, step_s, detail=detail, on_tick=tick)

    def saw(self, cond, timeout_s: float, what: str, **wait_kw) -> bool:
        """``wait`` that answers instead of failing: True once ``cond`` held within ``timeout_s``,
        False when it did not (a goal not reached is a result, not an error)."""
        try:
            self.wait(cond, timeout_s, what, **wait_kw)
            return True
        except WaitTimeout:
            return False

    def run_for(self, duration_s: float, what: str, on_tick=None) -> None:
        """Let the site run for ``duration_s`` (a soak), failing at once if a process exits with
        an error."""
        try:
            self.wait(lambda o: False, duration_s, what, on_tick=on_tick, step_s=0.2)
        except WaitTimeout:
            pass  # the duration is what was asked for

    def wait_alive(self, *tokens: str, timeout_s: float = 60.0) -> None:
        """Until every liveliness key in ``tokens`` is present at the operator."""
        self.wait(lambda o: set(tokens) <= o.alive, timeout_s, f"liveliness tokens {sorted(tokens)}",
                  detail=lambda: sorted(self.obs.alive))

    def wait_up(self, timeout_s: float = 60.0) -> None:
        """Until the world and the bridge of every robot started so far announce themselves."""
        bridges = [keys.alive_bridge(r) for r in self.robots
                   if ("bridge" if r == self.robot else f"bridge-{r}") in self.procs]
        self.wait_alive(*([keys.ALIVE_SIM] if "world" in self.procs else []), *bridges, timeout_s=timeout_s)

    def status(self, agent: str) -> m.AgentStatus | None:
        with self.obs.lock:
            return self.obs.status.get(agent)

    def wait_status(self, agent: str, pred, timeout_s: float, what: str) -> m.AgentStatus:
        """The first status of ``agent`` seen to satisfy ``pred`` (the last one is in the error)."""
        def cond(o):
            st = o.status.get(agent)
            return st if st is not None and pred(st) else None
        return self.wait(cond, timeout_s, what, detail=lambda: f"status of {agent}: {self.status(agent)}")

    def wait_sim_s(self, sim_s: float, timeout_s: float, what: str = "") -> float:
        """Until the world's ground truth has advanced ``sim_s`` simulated seconds from now
        (a world that runs late on a busy machine takes longer in wall time); the truth's time then."""
        with self.obs.lock:
            t0 = self.obs.truth[-1].t if self.obs.truth else None
        if t0 is None:
            t0 = self.wait(lambda o: o.truth[-1].t if o.truth else None, timeout_s, "the world's ground truth")
        return self.wait(lambda o: o.truth[-1].t if o.truth[-1].t >= t0 + sim_s else None, timeout_s,
                         what or f"{sim_s:g} simulated s", detail=lambda: f"truth at {self.obs.truth[-1].t:.2f} s, "
                         f"from {t0:.2f} s")

    def alive_agents(self) -> set[str]:
        with self.obs.lock:
            return {k.rsplit("/", 1)[-1] for k in self.obs.alive if "/alive/va/" in k}

    def wait_peers(self, n: int = 1, timeout_s: float = 5.0) -> bool:
        return wait_for_peers(self.session, n, timeout_s)

    # --- acting ----------------------------------------------------------------------------------
    def put(self, key: str, payload: bytes, what: str = "", timeout_s: float = MATCH_TIMEOUT_S) -> None:
        """Put ``payload`` on ``key`` (congestion BLOCK) once the operator's session knows a
        subscriber for it (``WaitTimeout`` naming ``what`` otherwise): before the subscriber's
        declaration has arrived the put would reach nobody."""
        import zenoh

        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, timeout_s, what or f"a subscriber of {key}", 0.005)
        pub.put(payload)

    def place(self, x: float, y: float, yaw: float, robot: str | None = None) -> None:
        """Put the robot at (x, y, yaw) in the world (the world's operator control)."""
        r = robot or self.robot
        self.put(keys.sim_control(r), m.encode(m.SimControl(robot=r, op="place", x=x, y=y,
                                                           yaw=math.remainder(yaw, 2 * math.pi))),
                 f"the world's control subscriber of {r}")

    def place_and_wait(self, x: float, y: float, yaw: float, timeout_s: float = 20.0, robot: str | None = None,
                       tol_m: float = 0.05) -> None:
        """``place`` and wait until the ground truth shows the robot there (an agent may be driving
        it away already: any pose near the spot after the put counts)."""
        with self.obs.lock:
            n = len(self.obs.truth)
        self.place(x, y, yaw, robot)
        r = robot or self.robot
        self.wait(lambda o: any(t.robot == r and math.hypot(t.x - x, t.y - y) < tol_m for t in o.truth[n:]),
                  timeout_s, f"{r} placed at ({x:g}, {y:g})",
                  detail=lambda: self.obs.truth[-1] if self.obs.truth else "no truth")

    def send_goal(self, goal_id: str, agent: str, u: float, v: float, robot: str | None = None) -> None:
        r = robot or self.robot
        self.put(keys.goal(r), m.encode(m.Goal(robot=r, goal_id=goal_id, agent=agent, u=u, v=v, t_wall=time.time())),
                 f"an agent subscribed to {r}'s goals")

    def cancel_goal(self, goal_id: str, detail: str = "cancelled by the operator: timed out",
                    robot: str | None = None) -> None:
        import zenoh

        r = robot or self.robot  # no wait: with no agent listening there is nothing to cancel
        self.session.put(keys.goal_status(r, "operator"), m.encode(m.GoalStatus(
            robot=r, goal_id=goal_id, agent="operator", state="cancelled", next_agent=None,
            t_wall=time.time(), detail=detail)), congestion_control=zenoh.CongestionControl.BLOCK)

    # --- reading ---------------------------------------------------------------------------------
    def holder(self, robot: str | None = None) -> str | None:
        """The holder in the newest lease state (of ``robot``; default: of any robot, as with one)."""
        with self.obs.lock:
            for _, st in reversed(self.obs.leases):
                if robot is None or st.robot == robot:
                    return st.holder
            return None

    def edges(self, min_samples: int = 3) -> set[tuple[str, str]]:
        """The overlap graph the agents report: pairs of agents with a gate of ``min_samples``."""
        with self.obs.lock:
            reps = list(self.obs.gates.values())
        out = set()
        for rep in reps:
            for g in rep.gates:
                if g.samples >= min_samples:
                    out.add(tuple(sorted((rep.agent, g.peer))))
        return out
