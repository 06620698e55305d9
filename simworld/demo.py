"""``odvs-sim demo``: the whole system on this machine, as separate processes, with a summary.

It plays the site operator: starts the simulated world (three cameras at 1.8, 2.0 and 2.4 m with
overlapping views), the robot's bridge and three Vision Agents, each its own process in Zenoh peer
mode on 127.0.0.1. The first agent brings a policy; the other two join and adopt it from their
peers. While no goal is given the agents practise, and so find where their views overlap; then
the operator sends the robot to goals that need all three views, one after the other, and
measures what happened from the traffic itself (leases, accepted commands, goal reports, ground
truth). Every process is stopped by its PID at the end and must exit cleanly.

The processes are started and watched by ``harness.site.ProcessSite``, as programs (``python -m
agent.cli run``); this module does not import the agent package (simworld never does).
"""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from harness.observe import controller_violations
from harness.site import ProcessSite
from protocol import keys

from .world import camera_view, load_world

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_WORLD = Path(__file__).resolve().parent / "worlds" / "demo.toml"
DEFAULT_POLICY = ROOT / "docs" / "first_agent_best.npz"


def _percentile(xs, q):
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if xs else float("nan")


def stop_figures(logs: dict) -> dict:
    """What the processes' last lines say about keeping up: the world's frames and late frames
    (``odvs-sim: stopped ...; frames N (late L)``) and the bridges' watchdog trips
    (``odvs-bridge R: stopped (...; watchdog_trips N)``). None where a log holds no such line."""
    import re
    sent = late = trips = None
    for name, path in logs.items():
        try:
            text = Path(path).read_text(errors="replace")
        except OSError:
            continue
        for m in re.finditer(r"odvs-sim: stopped at .*?; frames (\d+) \(late (\d+)\)", text):
            sent, late = int(m.group(1)), int(m.group(2))
        for m in re.finditer(r"odvs-bridge \S+: stopped \(.*?watchdog_trips (\d+)\)", text):
            trips = (trips or 0) + int(m.group(1))
    frac = late / sent if sent else None
    return {"world_frames": {"sent": sent, "late": late, "late_fraction": frac}, "watchdog_trips": trips}


def status_line(phase: str, alive: set[str], lease, policies: dict[str, str], goal: str, gates: int,
                width: int = 0) -> str:
    """The demo's live line: who is alive (the world, the bridges, the agents), who drives, the goal,
    the policies, the gates; cut to ``width`` characters when it is given (a terminal's)."""
    names = (["world"] if keys.ALIVE_SIM in alive else []) + \
        [f"bridge {k.rsplit('/', 1)[-1]}" for k in sorted(alive) if "/alive/bridge/" in k]
    agents = sorted(k.rsplit("/", 1)[-1] for k in alive if "/va/" in k)
    if agents:
        names.append(",".join(agents))
    line = (f"[{phase}] alive: {', '.join(names) or '-'} | drives: {(lease.holder or 'nobody') if lease else '-'} "
            f"(epoch {lease.epoch if lease else 0}) | goal: {goal} | policies: "
            f"{' '.join(f'{a}:{v}' for a, v in policies.items()) or '-'} | gates: {gates}")
    return line if not width or len(line) <= width else line[:max(width - 1, 0)] + "~"



class Demo:
    def __init__(self, args) -> None:
        self.args = args
        self.out = Path(args.out)
        self.world = load_world(args.world)
        self.scale = args.time_scale
        self.ids = [c.id for c in self.world.cameras]
        self.robot = self.world.robots[0].id
        self.site: ProcessSite | None = None

    @property
    def obs(self):
        return self.site.obs

    def _wait(self, what: str, cond, timeout_wall: float) -> bool:
        """Did ``cond()`` hold within ``timeout_wall`` seconds (the status line ticking meanwhile)?"""
        return self.site.saw(lambda o: cond(), timeout_wall, what, on_tick=lambda: self._status_line(what))

    def _edges(self) -> set:
        return self.site.edges()

    def _connected(self) -> bool:
        edges = self._edges()
        return all(tuple(sorted(p)) in edges for p in zip(self.ids, self.ids[1:]))

    _last_line = 0.0
    _last_phase = ""

    def _status_line(self, phase: str) -> None:
        """A status line on the first tick of each phase, then every 5 s (0.5 s on a terminal)."""
        if self.args.json or (phase == self._last_phase and
                              time.time() - self._last_line < (0.5 if sys.stderr.isatty() else 5.0)):
            return
        self._last_line, self._last_phase = time.time(), phase
        o = self.obs
        with o.lock:
            alive = set(o.alive)
            lease = o.leases[-1][1] if o.leases else None
            pols = {a: f"v{s.policy_version}" for a, s in sorted(o.status.items())}
            goal = next((g.goal_id for g in reversed(o.goal_status)), "-")
        tty = sys.stderr.isatty()
        width = shutil.get_terminal_size((100, 24)).columns - 1 if tty else 0
        line = status_line(phase, alive, lease, pols, goal, len(self._edges()), width)
        print("\r" + line.ljust(width) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)


    # --- goals -----------------------------------------------------------------------------------
    def _goal_pixel(self, cam_id: str, rng) -> tuple[float, float]:
        """A pixel of cam_id's image whose floor point no other camera sees, 60-180 px from the
        centre: reaching it needs that agent."""
        cam = next(c for c in self.world.cameras if c.id == cam_id)
        others = [c for c in self.world.cameras if c.id != cam_id]
        for _ in range(10_000):
            rho = cam.camera.floor_radius(rng.uniform(60.0, 180.0))
            az = rng.uniform(-math.pi, math.pi)
            x, y = cam.x_m + rho * math.cos(az), cam.y_m + rho * math.sin(az)
            if any(camera_view(c, x, y, 0.0)[0] for c in others):
                continue
            vis, u, v, _ = camera_view(cam, x, y, 0.0)
            if vis:
                return float(u), float(v)
        raise RuntimeError(f"no pixel of {cam_id} lies outside every other view")

    def _run_goals(self, site: ProcessSite) -> list[dict]:
        rng = np.random.default_rng(self.args.seed)
        ends = [self.ids[-1], self.ids[0]]
        results = []
        for i in range(self.args.goals):
            cam_id = ends[i % 2]
            u, v = self._goal_pixel(cam_id, rng)
            gid = f"goal{i + 1}"
            t0 = time.time()
            n_before = len(self.obs.goal_status)
            site.send_goal(gid, cam_id, u, v)
            reached = self._wait(f"goal {i + 1}/{self.args.goals} in {cam_id}",
                                 lambda: any(g.goal_id == gid and g.state == "reached"
                                             for g in self.obs.goal_status[n_before:]),
                                 self.args.goal_timeout / self.scale)
            took = (time.time() - t0) * self.scale
            with self.obs.lock:
                by = [g.agent for g in self.obs.goal_status[n_before:] if g.goal_id == gid]
            if not reached:  # tell the agents to drop it
                site.cancel_goal(gid)
            results.append({"goal": gid, "agent": cam_id, "u": round(u, 1), "v": round(v, 1), "reached": reached,
                            "sim_s": round(took, 1), "agents": sorted(set(by))})
            if not self.args.json:
                print("\n" + goal_line(gid, reached, cam_id, took, by), file=sys.stderr, flush=True)
        return results

    # --- summary ---------------------------------------------------------------------------------
    def _summary(self, goals, codes, adopt) -> dict:
        o = self.obs
        with o.lock:
            fwd = list(o.forwarded)
            leases = [x for _, x in o.leases]
            dets = list(o.detections)
            truth = list(o.truth)
            status = dict(o.status)
        violations = controller_violations(fwd)
        longest = 0.0
        handoffs = sum(1 for x in leases if x.cause == "handoff")
        epochs_handoff = {x.epoch for x in leases if x.cause == "handoff"}
        ho_gaps = [(b.t_wall - a.t_wall) * self.scale for a, b in zip(fwd, fwd[1:])
                   if b.epoch != a.epoch and b.epoch in epochs_handoff]
        long_gaps = []
        for a, b in zip(fwd, fwd[1:]):
            if b.epoch == a.epoch:
                gap = (b.t_wall - a.t_wall) * self.scale
                longest = max(longest, gap)
                if gap > 0.5:
                    long_gaps.append({"agent": a.agent, "epoch": a.epoch, "gap_s": round(gap, 3),
                                      "after_wall": round(a.t_wall - self.site.started_wall.get("world", 0.0), 2)})
        lat = [1000 * f.latency_s for f in fwd if f.latency_s >= 0]
        # detector error against ground truth (matched by simulated time, same camera)
        err_px, err_deg = [], []
        if truth:
            tt = np.array([t.t for t in truth])
            for d in dets:
                if not d.seen:
                    continue
                i = int(np.clip(np.searchsorted(tt, d.t), 0, len(tt) - 1))
                tr = truth[i]
                if abs(tr.t - d.t) > 0.02:
                    continue
                ct = next((c for c in tr.cameras if c.camera == d.agent), None)
                if ct is None or not ct.visible:
                    continue
                err_px.append(math.hypot(d.u - ct.u, d.v - ct.v))
                dh = (d.heading - ct.heading + math.pi) % (2 * math.pi) - math.pi
                err_deg.append(abs(math.degrees(dh)))
        last = leases[-1] if leases else None
        reached = sum(1 for g in goals if g["reached"])
        return {
            "goals": {"reached": reached, "total": len(goals), "rate": reached / len(goals) if goals else None,
                      "list": goals},
            "handovers": handoffs,
            "command_gap_at_handover_s": {"max": max(ho_gaps) if ho_gaps else None, "all": [round(g, 3) for g in ho_gaps],
                                          "control_step_s": 0.5},
            "longest_command_gap_same_holder_s": round(longest, 3),
            "command_gaps_over_watchdog": long_gaps,
            "adoption": adopt,
            "fenced_commands": last.fenced if last else 0,
            "stale_commands": last.stale if last else 0,
            "accepted_commands": last.accepted if last else 0,
            "two_controller_moments": violations,
            "latency_ms": {"p50": _percentile(lat, 50), "p99": _percentile(lat, 99), "n": len(lat)},
            "detector": {"px_median": _percentile(err_px, 50), "px_p95": _percentile(err_px, 95),
                         "heading_deg_median": _percentile(err_deg, 50), "heading_deg_p95": _percentile(err_deg, 95),
                         "n": len(err_px)},
            "rescues": truth[-1].rescues if truth else 0,
            **stop_figures({n: (self.out / "logs" / f"{n}.log") for n in self.site.started_wall}),
            "agents": {a: {"episodes": s.episodes, "policy_version": s.policy_version, "policy_origin": s.policy_origin,
                           "detect_ms": round(s.detect_ms, 3), "frames": s.frames, "frames_dropped": s.frames_dropped}
                       for a, s in sorted(status.items())},
            "exit_codes": codes,
            "cpu": {n: {"cpu_s": round(c, 2), "wall_s": round(self.site.stopped_wall[n] - self.site.started_wall[n], 1),
                        "core_fraction": round(c / (self.site.stopped_wall[n] - self.site.started_wall[n]), 3),
                        "core_fraction_per_real_time": round(
                            c / ((self.site.stopped_wall[n] - self.site.started_wall[n]) * self.scale), 4)}
                    for n, c in self.site.cpu.items() if c is not None},
            "clean_exit": all(c == 0 for c in codes.values()),
            "bad_messages_seen_by_operator": o.bad,
            "time_scale": self.scale,
        }

    # --- the run ---------------------------------------------------------------------------------
    def run(self) -> dict:
        a = self.args
        self.out.mkdir(parents=True, exist_ok=True)
        state = self.out / "state"
        shutil.rmtree(state, ignore_errors=True)  # a demo starts fresh: the joiners must adopt
        shutil.rmtree(self.out / "logs", ignore_errors=True)
        policy = Path(a.policy) if a.policy else DEFAULT_POLICY
        if not policy.exists():
            policy = self._train_quickly()
        self.rerun_dir: Path | None = None
        self.rerun_id = ""
        hub = self._start_viewing()
        try:
            return self._run(a, policy, hub)
        finally:
            if hub is not None:
                hub.stop()

    def _start_viewing(self):
        """``--view hub`` (default): a Rerun hub the user can open while the demo runs, and every
        process's own file in out/demo/rerun/; ``files``: only the files; ``off``: nothing."""
        a = self.args
        self.rerun_dir = self.out / "rerun"
        shutil.rmtree(self.rerun_dir, ignore_errors=True)
        if a.view == "off":
            self.rerun_dir = None
            return None
        hub = None
        if a.view == "hub":
            from viewer.hub import Hub

            hub = Hub(port=a.rerun_port, bind=a.rerun_bind, log_path=self.out / "logs" / "rerun-hub.log")
            (self.out / "logs").mkdir(parents=True, exist_ok=True)
            hub.start()
            urls = hub.urls()
            print(viewing_text(urls), file=sys.stderr, flush=True)
        return hub

    def _run(self, a, policy: Path, hub) -> dict:
        self.rerun_id = f"odvs-demo-{time.strftime('%Y%m%d-%H%M%S')}"
        with ProcessSite(self.out, robot=self.robot, time_scale=self.scale, port=a.listen_port,
                         rerun_dir=self.rerun_dir, rerun_url=hub.grpc_url if hub is not None else None,
                         rerun_id=self.rerun_id) as site:
            self.site = site
            site.start_world(a.world)
            site.start_bridge()
            if not self._wait("world and bridge", lambda: keys.ALIVE_SIM in self.obs.alive and
                              keys.alive_bridge(self.robot) in self.obs.alive, 30):
                raise RuntimeError(f"the world or the bridge did not come up within 30 s; see {self.out}/logs")
            first, joiners = self.ids[0], self.ids[1:]
            site.start_agent(first, policy=policy, seed=1)
            if not self._wait(f"{first} with its policy", lambda: first in self.obs.status and
                              self.obs.status[first].policy_id is not None, 60):
                raise RuntimeError(f"{first} did not report a policy within 60 s; see {self.out}/logs")
            for i, va in enumerate(joiners):
                site.start_agent(va, seed=i + 2)
            self._wait("joiners adopt", lambda: all(v in self.obs.status and self.obs.status[v].policy_id
                                                    for v in joiners), 60)
            adopt = {}
            with self.obs.lock:
                for va in joiners:
                    s = self.obs.status.get(va)
                    adopt[va] = {"origin": s.policy_origin if s else None,
                                 "after_session_open_ms": round(1000 * s.adopted_after_s, 1) if s and s.adopted_after_s is not None else None,
                                 "after_process_start_s": round(self.obs.first_policy_wall[va] -
                                                                site.started_wall[f"agent-{va}"], 2)
                                 if va in self.obs.first_policy_wall else None}
            if not self._wait("agents practise and find their gates", self._connected,
                              a.discover_timeout / self.scale):
                raise RuntimeError(f"the overlap graph did not connect within {a.discover_timeout:g} simulated s "
                                   f"(edges: {sorted(self._edges())})")
            discovered_wall = time.time()
            goals = self._run_goals(site)
            goals_wall = time.time() - discovered_wall
            codes = site.close()
        summary = self._summary(goals, codes, adopt)
        summary["goals_phase_sim_s"] = round(goals_wall * self.scale, 1)
        # world.rrd first: it carries the layout, which the viewer applies reliably only when the
        # file that holds it opens first (docs/views.md)
        files = sorted((str(p) for p in self.rerun_dir.glob("*.rrd")), key=lambda f: (Path(f).name != "world.rrd", f)) \
            if self.rerun_dir else []
        summary["rerun"] = {"recording_id": self.rerun_id if self.rerun_dir else None, "files": files,
                            "hub": hub.urls() if hub is not None else None}
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
        return summary

    def _train_quickly(self) -> Path:
        out = self.out / "first_agent.npz"
        print(f"no policy at {DEFAULT_POLICY}: training one (paper preset, a few minutes) ...", file=sys.stderr)
        subprocess.run([sys.executable, "-m", "agent.cli", "train", "--preset", "paper", "--seed", "2",
                        "--out", str(out)], check=True, cwd=str(ROOT))
        return out


def viewing_text(urls: dict[str, str]) -> str:
    """What the demo prints once its hub is up (``Hub.urls()``): how to open the live view."""
    return ("\nlive view (Rerun hub, open either while the demo runs):\n"
            f"  native viewer: {urls['native']}\n"
            f"  browser:       {urls['web']}\n")


def goal_line(gid: str, reached: bool, cam_id: str, sim_s: float, by: list[str]) -> str:
    """The demo's line on one goal: reached or not, in whose view, after how long, driven by whom."""
    return (f"{gid}: {'reached' if reached else 'NOT reached'} in {cam_id}'s view after {sim_s:.1f} "
            f"simulated s (driven by {', '.join(dict.fromkeys(by)) or '-'})")


def written_line(out: str | Path) -> str:
    """The demo's last line: where the summary and the logs are."""
    return f"summary written to {out}/summary.json; process logs in {out}/logs/"


def format_summary(s: dict) -> str:
    g = s["goals"]
    d = s["detector"]
    lat = s["latency_ms"]
    gap = s["command_gap_at_handover_s"]["max"]
    wf = s["world_frames"]
    late_pct = "-" if wf["late_fraction"] is None else f"{100 * wf['late_fraction']:.1f}%"
    lines = [
        f"goals reached: {g['reached']}/{g['total']}",
        f"hand-overs: {s['handovers']}; longest command gap at a hand-over: "
        f"{'-' if gap is None else f'{gap:.3f}'} s (one control step = 0.5 s)",
        f"longest command gap while one agent drove: {s['longest_command_gap_same_holder_s']:.3f} s",
        "join -> adopted policy: " + "; ".join(f"{a}: {v['after_session_open_ms']} ms after its session opened "
                                               f"(from {v['origin']})" for a, v in s["adoption"].items()),
        f"commands accepted {s['accepted_commands']}, fenced {s['fenced_commands']}, stale {s['stale_commands']}; "
        f"moments with two accepted controllers: {s['two_controller_moments']}",
        f"frame -> accepted command latency: p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms ({lat['n']} commands)",
        f"detector vs ground truth: {d['px_median']:.2f} px median, {d['px_p95']:.2f} px p95; heading "
        f"{d['heading_deg_median']:.1f} deg median, {d['heading_deg_p95']:.1f} deg p95 ({d['n']} sightings)",
        f"operator rescues: {s['rescues']}",
        f"world frames: {wf['sent']}, late {wf['late']} ({late_pct}: the world fell behind its clock); "
        f"bridge watchdog trips: {s['watchdog_trips']}",
        *([f"recording {s['rerun']['recording_id']}: replay with: rerun {' '.join(s['rerun']['files'])}"]
          if s.get("rerun", {}).get("files") else []),
        "CPU (fraction of one core at this time scale; per real-time second): " + ", ".join(
            f"{k} {v['core_fraction']:.2f} ({v['core_fraction_per_real_time']:.3f})" for k, v in s["cpu"].items()),
        "exit codes: " + ", ".join(f"{k} {v}" for k, v in s["exit_codes"].items()),
    ]
    return "\n".join(lines)
