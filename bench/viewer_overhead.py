"""How much Rerun logging slows a Vision Agent's control loop (target: at most 5%).

Run:  python -m bench.viewer_overhead [--frames N] [--repeats R] [--loop L] [--variants off,on]
                                      [--pace-ms MS] [--breakdown TICKS] [--profile TICKS] [--json]

Default: 10 rounds of 200 ticks per variant (2000 timed ticks each, a few seconds).

Real ``agent.node.VisionAgent`` objects run their own frame loop body (``VisionAgent.tick``) in this
process, side by side; nothing else runs (no Zenoh session, no world, no bridge):

* ``off``: ``rerun="off"`` (the viewer is off, ``AgentView`` is never built);
* ``on``: ``rerun="save:<tmp>/on.rrd"`` with the default ``ViewConfig`` (what ``--rerun save:...``
  logs: a JPEG every ``image_every``-th frame, detection, heading, track, target, policy field,
  curves, events);
* optional (``--variants``): ``devnull`` (the same, into ``save:/dev/null``: no file growth, no
  page cache) and ``every`` (``image_every=1``: a JPEG of every frame, to show what images cost).

Each agent gets a fake environment, the same for every variant:

* frames: a closed loop of L frames (default 300, 10 fps) of robot r1 driving a wavy circle
  around camera va1's foot (demo world), rendered by ``simworld.render.Renderer`` *before* any
  timing; the robot stays in the ring band, so the agent tracks it and never loses it. The loop
  is closed, so the detector keeps tracking when it wraps around. The agent's commands do not move
  the robot (open loop): the agent still runs practice episodes (targets, SARSA steps, ends by
  success or timeout) on what it sees;
* the lease: the agent holds it (``lease``/``my_epoch`` as ``_on_lease`` sets them; ``lease_rx``
  refreshed before each tick, as the bridge's heartbeat does), so ``_holding()`` is true;
* the policy: ``docs/first_agent_best.npz`` through the agent's own ``_start_policy`` (policy file,
  no own record yet): the same record, learner and practice chooser as ``odvs-agent run --policy``;
* publishers: fakes whose ``put`` records ``time.perf_counter()`` (the first "cmd" put of a tick
  ends its frame -> command latency) and keeps the command bytes;
* the session: a fake whose ``get`` (a lease request: only release or hand-off could happen here)
  returns no reply and is counted; the saver thread is not started (its queue keeps the newest
  record, as ``_queue_save`` does while a save is running);
* the clock: the agent's ``clock`` is replaced by one that reads the frame time (simulated seconds),
  so per-frame periods (gates every 1 s = every 10th frame, the 0.5 s control step) happen at the
  rate of a real 10 fps camera although the ticks run back to back. Status reports stay on the
  wall clock (once per wall second, as in the agent).

Both agents see the same frames with the same seed, so they take the same decisions: the run
checks that their command sequences and final Q-tables are identical (the comparison is fair).

Timing, interleaved: one untimed warm-up block per variant, then R rounds; each round runs a block
of N ticks of every variant, in the order A B ... in even rounds and reversed in odd rounds (ABBA),
so that slow drifts of a noisy shared machine fall on both. Per tick: wall time of ``_tick``
(perf_counter), frame -> command latency (perf_counter just before ``_tick`` to the first cmd
``put``), process CPU time (``time.process_time``: all threads, including Rerun's native
background threads that encode and write) and the main thread's CPU time (``time.thread_time``).
At the end of each ``on`` block the viewer is flushed (``Viewer.flush``): its wall time is not in
any tick, but its CPU is in the block's process CPU, so the background work of a block is charged
to it. The per-round ratio on/off of the mean tick time is printed with its spread.

Back to back (the default) every tick runs with warm caches, so the ``off`` tick is at its fastest
and the ratio is the largest; a camera leaves the loop idle for ~100 ms between frames, which
``--pace-ms`` imitates (a sleep between ticks, outside the timing; on a shared VM it adds a lot of
noise: tens of ms p99 from wake-ups). The extra milliseconds per tick are printed beside the ratio,
also as a share of the 100 ms frame period.

``--breakdown`` (default on, min(N, 1000) ticks): after the timing, more ticks of the first logging
variant with every ``AgentView`` call, every ``Viewer`` call, each one's ``RecordingStream.log`` and
``cv2.imencode`` timed by thin wrappers: where the logging time goes, per call and per tick.

After the run every viewer is closed and its ``.rrd`` read back (``viewer.recording.read_rrd``):
the entity counts must show EncodedImage frames and detections, else the run is meaningless.

``--profile TICKS``: cProfile over that many more ticks of the first logging variant; prints the top
40 functions by cumulative time (cProfile inflates Python-heavy calls: use it for the call tree, the
breakdown for the times). Timings on this 2-core shared machine are noisy: compare several runs.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import os
import platform
import pstats
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
POLICY = ROOT / "docs" / "first_agent_best.npz"
TARGET = 0.05  # logging may cost at most 5% of the control loop
NOISE_NOTE = ("Timings are noisy (2 shared cores, CPU frequency scaling, other processes): "
              "repeat the run and compare.")
VARIANTS = ("off", "on", "devnull", "every")
PUB_NAMES = ("det", "cmd", "gates", "status", "goal_status")


# --- the fake environment --------------------------------------------------------------------------------
class FrameClock:
    """Stands in for the agent's ``ScaledClock``: ``now()`` is the time of the newest frame taken."""

    def __init__(self) -> None:
        self.t = 0.0
        self.scale = 1.0

    def now(self) -> float:
        return self.t

    def wall(self, sim_seconds: float) -> float:
        return sim_seconds

    def sleep(self, sim_seconds: float) -> None:  # never called on the tick path
        pass


class FrameLoop:
    """A camera source (``agent.camera_source.CameraSource``) replaying pre-rendered images in a loop,
    one new frame per ``take`` at ``fps``, with increasing sequence numbers and capture times."""

    def __init__(self, images: list[np.ndarray], fps: float, clock: FrameClock) -> None:
        from agent.camera_source import Captured

        self._captured = Captured
        self.images = images
        self.dt = 1.0 / fps
        self.clock = clock
        self.i = 0
        self.received = 0
        self.dropped = 0

    @property
    def next_t(self) -> float:
        return self.i * self.dt

    def take(self, timeout: float):
        i = self.i
        self.i += 1
        self.received += 1
        t = i * self.dt
        self.clock.t = t
        return self._captured(self.images[i % len(self.images)], t, i, time.time())

    def close(self) -> None:
        pass


class FakePublisher:
    def __init__(self, keep: bool = False) -> None:
        self.first: float | None = None  # perf_counter of the first put since reset
        self.n = 0
        self.keep = keep
        self.payloads: list[bytes] = []

    def put(self, payload) -> None:
        t = time.perf_counter()
        if self.first is None:
            self.first = t
        self.n += 1
        if self.keep:
            self.payloads.append(bytes(payload))

    def undeclare(self) -> None:
        pass


class FakeSession:
    """What ``_tick`` may call on a session: ``get`` (lease requests). No bridge answers."""

    def __init__(self) -> None:
        self.gets: list[str] = []

    def get(self, key, *args, **kwargs):
        self.gets.append(str(key))
        return []


# --- frames -----------------------------------------------------------------------------------------------
def render_loop(n: int, seed: int = 0):
    """n frames (10 fps) of the robot driving a closed wavy circle around camera va1's foot:
    floor radius 1.8 +- 0.8 m (image radius 90-184 px: zones Z3-Z5), one lap in n frames (300: 0.51 m/s,
    the top speed of the paper's actions is 0.5 m/s)."""
    from simworld.render import Renderer
    from simworld.world import DEMO_WORLD, camera_view, load_world

    world = load_world(DEMO_WORLD)
    pose = world.camera("va1")
    spec = world.robot("r1")
    rend = Renderer(pose, world)
    rng = np.random.default_rng(seed)

    def xy(a: float) -> tuple[float, float]:
        rho = 1.8 + 0.8 * math.sin(3.0 * a)
        return pose.x_m + rho * math.cos(a), pose.y_m + rho * math.sin(a)

    images, truth = [], []
    for k in range(n):
        a = 2.0 * math.pi * k / n
        x, y = xy(a)
        x2, y2 = xy(a + 1e-4)
        yaw = math.atan2(y2 - y, x2 - x)
        images.append(rend.render([(spec, x, y, yaw)], rng))
        truth.append(camera_view(pose, x, y, yaw))
    speed = sum(math.dist(xy(2 * math.pi * k / n), xy(2 * math.pi * (k + 1) / n)) for k in range(n)) / n * pose.fps
    return images, pose.fps, {"frames": n, "camera": pose.id, "fps": pose.fps, "speed_mps": speed,
                              "visible": sum(t[0] for t in truth)}


# --- the agents -------------------------------------------------------------------------------------------
@dataclass
class Variant:
    name: str
    rerun: str
    agent: object = None
    frames: FrameLoop | None = None
    session: FakeSession = field(default_factory=FakeSession)
    tick_ms: list = field(default_factory=list)
    lat_ms: list = field(default_factory=list)
    cpu_ms: list = field(default_factory=list)  # process CPU per tick
    thread_ms: list = field(default_factory=list)  # main thread CPU per tick
    block_cpu_s: float = 0.0  # process CPU over the timed blocks, flushes included
    block_wall_s: float = 0.0  # wall time of the timed blocks, flushes included
    flush_ms: list = field(default_factory=list)
    round_mean_ms: list = field(default_factory=list)
    no_cmd: int = 0
    rrd: str | None = None


def make_agent(v: Variant, images, fps: float, state_dir: Path, view_cfg, seed: int = 0) -> None:
    from agent.node import VisionAgent
    from agent.settings import AgentConfig
    from protocol import messages as m

    cfg = AgentConfig(id="va1", robot="r1", policy=str(POLICY), state_dir=str(state_dir), adopt="none",
                      rerun=v.rerun, rerun_id="bench-viewer-overhead", view=view_cfg, seed=seed)
    agent = VisionAgent(cfg)
    clock = FrameClock()
    agent.clock = clock
    agent.keeper.start(v.session)  # policy file -> own record v1 -> the controller's table (a save queued)
    agent.frames = v.frames = FrameLoop(images, fps, clock)
    agent.pubs = {name: FakePublisher(keep=(name == "cmd")) for name in PUB_NAMES}
    agent.started = True
    # holding the lease, as _on_lease leaves it after the bridge's state naming this agent
    lease = agent.peers.lease
    lease.my_epoch = 1
    lease.state = m.LeaseState(robot=cfg.robot, epoch=1, holder=agent.me, cause="claim", estop=False,
                               t_wall=time.time())
    lease.rx = clock.now()
    agent.publish_status(force=True)  # as run() does before the loop
    v.agent = agent


def run_block(v: Variant, n: int, pace_s: float = 0.0) -> dict:
    """n ticks of v's agent; the block's measurements (not yet added to v)."""
    agent, session, frames = v.agent, v.session, v.frames
    cmd = agent.pubs["cmd"]
    perf, ptime, ttime = time.perf_counter, time.process_time, time.thread_time
    tick, lat, cpu, thr = [], [], [], []
    no_cmd = 0
    w0, c0 = perf(), ptime()
    for _ in range(n):
        agent.peers.lease.rx = frames.next_t  # the bridge's heartbeat: the lease is confirmed
        cmd.first = None
        p0, th0 = ptime(), ttime()
        t0 = perf()
        agent.tick(session)
        t1 = perf()
        p1, th1 = ptime(), ttime()
        tick.append(1e3 * (t1 - t0))
        cpu.append(1e3 * (p1 - p0))
        thr.append(1e3 * (th1 - th0))
        if cmd.first is None:
            no_cmd += 1
        else:
            lat.append(1e3 * (cmd.first - t0))
        if pace_s:
            time.sleep(pace_s)  # between frames, as a camera paces the loop (not in any tick)
    flush_ms = None
    if agent.report.viewer.enabled:  # the block's background work (view thread, encoding, writing) is charged to it
        f0 = perf()
        agent.report.view_worker.drain()
        agent.report.viewer.flush()
        flush_ms = 1e3 * (perf() - f0)
    return {"tick": tick, "lat": lat, "cpu": cpu, "thr": thr, "no_cmd": no_cmd, "flush_ms": flush_ms,
            "wall_s": perf() - w0, "cpu_s": ptime() - c0}


def add_block(v: Variant, b: dict) -> None:
    v.block_wall_s += b["wall_s"]
    v.block_cpu_s += b["cpu_s"]
    v.tick_ms += b["tick"]
    v.lat_ms += b["lat"]
    v.cpu_ms += b["cpu"]
    v.thread_ms += b["thr"]
    v.no_cmd += b["no_cmd"]
    if b["flush_ms"] is not None:
        v.flush_ms.append(b["flush_ms"])
    v.round_mean_ms.append(statistics.fmean(b["tick"]))


# --- the recording ----------------------------------------------------------------------------------------
def rrd_counts(path: str) -> dict[str, dict[str, int]]:
    """{entity: {component: rows}} of a saved recording."""
    from viewer.recording import read_rrd

    out: dict[str, dict[str, int]] = {}
    for entity, rows in read_rrd(path).items():
        c = out.setdefault(entity, {})
        for r in rows:
            c[r.component] = c.get(r.component, 0) + 1
    return out


def count(counts: dict, entity: str, prefix: str) -> int:
    return sum(n for comp, n in counts.get(entity, {}).items() if comp.startswith(prefix))


# --- statistics and report --------------------------------------------------------------------------------
def _pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs, float), q)) if xs else float("nan")


def summary(v: Variant) -> dict:
    n = len(v.tick_ms)
    return {
        "variant": v.name, "rerun": v.rerun, "ticks": n,
        "tick_ms": {"mean": statistics.fmean(v.tick_ms), "p50": _pct(v.tick_ms, 50), "p99": _pct(v.tick_ms, 99)},
        "latency_ms": {"n": len(v.lat_ms), "mean": statistics.fmean(v.lat_ms) if v.lat_ms else float("nan"),
                       "p50": _pct(v.lat_ms, 50), "p99": _pct(v.lat_ms, 99)},
        "cpu_ms_per_tick": 1e3 * v.block_cpu_s / n,  # process CPU, all threads, flushes included
        "cpu_ms_per_tick_in_ticks": statistics.fmean(v.cpu_ms),  # process CPU inside the ticks only
        "main_thread_cpu_ms_per_tick": statistics.fmean(v.thread_ms),
        "flush_ms_per_block": statistics.fmean(v.flush_ms) if v.flush_ms else 0.0,
        "round_mean_tick_ms": v.round_mean_ms,
        "ticks_without_command": v.no_cmd,
        "lease_requests": len(v.session.gets),
    }


def ratios(on: dict, off: dict, on_v: Variant, off_v: Variant) -> dict:
    per_round = [a / b for a, b in zip(on_v.round_mean_ms, off_v.round_mean_ms)]
    return {
        "tick_mean": on["tick_ms"]["mean"] / off["tick_ms"]["mean"],
        "tick_p50": on["tick_ms"]["p50"] / off["tick_ms"]["p50"],
        "tick_p99": on["tick_ms"]["p99"] / off["tick_ms"]["p99"],
        "latency_p50": on["latency_ms"]["p50"] / off["latency_ms"]["p50"],
        "latency_p99": on["latency_ms"]["p99"] / off["latency_ms"]["p99"],
        "cpu_per_tick": on["cpu_ms_per_tick"] / off["cpu_ms_per_tick"],
        "main_thread_cpu_per_tick": on["main_thread_cpu_ms_per_tick"] / off["main_thread_cpu_ms_per_tick"],
        "tick_mean_per_round": {"median": statistics.median(per_round), "min": min(per_round),
                                "max": max(per_round), "values": per_round},
        "extra_ms_per_tick": on["tick_ms"]["mean"] - off["tick_ms"]["mean"],
    }


def verdict(r: dict) -> dict:
    tick_ok = r["tick_mean"] <= 1 + TARGET
    lat_ok = r["latency_p50"] <= 1 + TARGET  # the p99 of a few thousand ticks is noise here: reported, not judged
    return {"tick_time_met": tick_ok, "latency_met": lat_ok, "met": tick_ok and lat_ok}


def format_report(res: dict) -> str:
    L = []
    w = res["workload"]
    period = res["frame_period_ms"]
    pace = f"{res['pace_ms']:g} ms sleep between ticks" if res["pace_ms"] else "ticks back to back"
    L.append(f"Rerun logging overhead in VisionAgent._tick ({res['ticks_per_variant']} timed ticks per variant: "
             f"{res['repeats']} interleaved rounds (ABBA) of {res['frames']}, after {res['warmup']} warm-up ticks; "
             f"{pace}; {res['timed_seconds']:.0f} s)")
    L.append(f"frames: {w['frames']}-frame closed loop, camera {w['camera']} at {w['fps']:g} fps, robot at "
             f"{w['speed_mps']:.2f} m/s, visible in {w['visible']}/{w['frames']}; rendered in {w['render_s']:.1f} s "
             f"before timing")
    L.append("")
    hdr = (f"{'variant':8s} {'ticks':>6s} | {'tick mean':>9s} {'p50':>6s} {'p99':>6s} ms | {'latency p50':>11s} "
           f"{'p99':>6s} ms | {'CPU/tick':>8s} {'main thr':>8s} ms | no cmd")
    L.append(hdr)
    L.append("-" * len(hdr))
    for s in res["variants"]:
        t, la = s["tick_ms"], s["latency_ms"]
        L.append(f"{s['variant']:8s} {s['ticks']:6d} | {t['mean']:9.3f} {t['p50']:6.3f} {t['p99']:6.3f}    | "
                 f"{la['p50']:11.3f} {la['p99']:6.3f}    | {s['cpu_ms_per_tick']:8.3f} "
                 f"{s['main_thread_cpu_ms_per_tick']:8.3f}    | {s['ticks_without_command']}")
    L.append("")
    for name, r in res["ratios"].items():
        pr = r["tick_mean_per_round"]
        extra = r["extra_ms_per_tick"]
        L.append(f"ratio {name}/off: tick mean {r['tick_mean']:.3f}x  p50 {r['tick_p50']:.3f}x  "
                 f"p99 {r['tick_p99']:.3f}x  | latency p50 {r['latency_p50']:.3f}x  p99 {r['latency_p99']:.3f}x"
                 f"  | CPU/tick {r['cpu_per_tick']:.3f}x  main thread {r['main_thread_cpu_per_tick']:.3f}x")
        L.append(f"    per round, tick mean: median {pr['median']:.3f}x (min {pr['min']:.3f}x, max {pr['max']:.3f}x); "
                 f"extra {extra:+.3f} ms per tick = {100 * extra / period:+.2f}% of the {period:.0f} ms frame period")
    L.append("")
    L.append("CPU/tick = process CPU (all threads, Rerun's native background threads included) over the timed "
             "blocks, the wait for the view thread and the flush at the end of each block included; main thr = the frame loop's own thread.")
    for s in res["variants"]:
        if s["flush_ms_per_block"]:
            L.append(f"  {s['variant']}: view-thread drain + flush at the end of a block {s['flush_ms_per_block']:.2f} ms "
                     f"(not in any tick)")
    L.append("")
    for name, rec in res["recordings"].items():
        c = rec["counts"]
        L.append(f"recording {name} ({rec['path']}, {rec['bytes'] / 1e6:.2f} MB): {rec['images']} EncodedImage "
                 f"frames, {rec['detections']} detections, {rec['headings']} headings, {rec['policy']} policy "
                 f"fields, {rec['scalars']} scalars, {rec['events']} events over {rec['ticks']} ticks "
                 f"-> {'OK' if rec['ok'] else 'NOT LOGGING: the run is meaningless'}")
        short = {e: (e.rsplit("/", 2)[-2] + "/" if e.count("/") > 3 else "") + e.rsplit("/", 1)[-1] for e in c}
        L.append("  entities: " + ", ".join(f"{short[e]} {max(n.values())}" for e, n in sorted(c.items())))
    a = res["agreement"]
    L.append(f"same decisions in every variant: {'yes' if a['identical'] else 'NO'} "
             f"({a['commands']} commands, Q-tables equal: {a['q_equal']}); episodes per agent {a['episodes']}, "
             f"lease requests {a['lease_requests']}")
    L.append("")
    L.append(f"target: logging costs at most {100 * TARGET:.0f}% of the control loop (mean tick time; frame -> "
             f"command latency p50)")
    for name, v in res["verdicts"].items():
        r = res["ratios"][name]
        L.append(f"  {name}: tick time {'MET' if v['tick_time_met'] else 'MISSED'} "
                 f"({100 * (r['tick_mean'] - 1):+.1f}%), latency {'MET' if v['latency_met'] else 'MISSED'} "
                 f"(p50 {100 * (r['latency_p50'] - 1):+.1f}%; p99 {100 * (r['latency_p99'] - 1):+.1f}%, noisy); "
                 f"against the {period:.0f} ms frame period: {100 * r['extra_ms_per_tick'] / period:+.2f}%")
    if res.get("breakdown"):
        L.append("")
        L.append(format_breakdown(res["breakdown"], res["variants"][0]["tick_ms"]["mean"],
                                  res["ratios"][res["variants"][1]["variant"]]["extra_ms_per_tick"]))
    m = res["machine"]
    L.append("measured code: " + ", ".join(f"{f} {d}" for f, d in res["sources"].items()) + " (sha256)")
    L.append(f"machine: {m['cpus']} CPUs, Python {m['python']}, rerun {m['rerun']}, OpenCV {m['opencv']} "
             f"({m['opencv_threads']} threads, as the agent leaves it). {NOISE_NOTE}")
    if res.get("profile"):
        L.append("")
        L.append(res["profile"])
    return "\n".join(L)


def profile_ticks(v: Variant, n: int, top: int = 40) -> str:
    prof = cProfile.Profile()
    prof.enable()
    run_block(v, n)
    prof.disable()
    buf = io.StringIO()
    st = pstats.Stats(prof, stream=buf)
    st.sort_stats("cumulative").print_stats(top)
    text = buf.getvalue()
    return f"cProfile of {n} ticks of '{v.name}' (cumulative; cProfile inflates Python-heavy calls):\n" + \
        text[text.find("   ncalls"):]


VIEW_CALLS = ("frame", "target", "policy", "episode", "gates")
VIEWER_CALLS = ("time", "point", "points", "arrow", "arrows", "strips", "jpeg", "clear", "scalar", "text")


def breakdown(v: Variant, n: int, pace_s: float = 0.0) -> dict:
    """Where a logging agent's extra time goes: n more ticks with every ``AgentView`` call, every
    ``Viewer`` call (and, inside each, its ``RecordingStream.log``) and ``cv2.imencode`` timed by
    wrappers (about a microsecond each). {name: {calls, ms_per_call (mean), ms_per_call_p50, ms_per_tick
    (mean)}}; names nest as
    "view.frame", "view.frame/viewer.point", "view.frame/viewer.point/rr.log"."""
    import cv2

    acc: dict[str, list[float]] = {}
    stack: list[str] = []
    view, viewer = v.agent.report.view, v.agent.report.viewer

    def wrap(fn, name):
        def timed(*args, **kwargs):
            key = "/".join(stack + [name])
            stack.append(name)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                stack.pop()
                acc.setdefault(key, []).append(dt)
        return timed

    for name in VIEW_CALLS:
        setattr(view, name, wrap(getattr(view, name), f"view.{name}"))
    for name in VIEWER_CALLS:
        setattr(viewer, name, wrap(getattr(viewer, name), f"viewer.{name}"))
    viewer._log = wrap(viewer._log, "rr.log")
    imencode = cv2.imencode
    cv2.imencode = wrap(imencode, "cv2.imencode")
    try:
        block = run_block(v, n, pace_s)
    finally:
        cv2.imencode = imencode
        for name in VIEW_CALLS:
            del view.__dict__[name]
        for name in VIEWER_CALLS + ("_log",):
            del viewer.__dict__[name]
    tick_mean = statistics.fmean(block["tick"])
    calls = {k: {"calls": len(ts), "ms_per_call": 1e3 * statistics.fmean(ts),
                 "ms_per_call_p50": 1e3 * statistics.median(ts), "ms_per_tick": 1e3 * sum(ts) / n}
             for k, ts in sorted(acc.items())}
    return {"ticks": n, "tick_mean_ms": tick_mean, "calls": calls}


def format_breakdown(b: dict, off_tick_ms: float, extra_ms: float) -> str:
    L = [f"where the time goes: {b['ticks']} more ticks of 'on', every AgentView / Viewer call timed "
         f"(tick mean {b['tick_mean_ms']:.3f} ms here; 'off' {off_tick_ms:.3f} ms)"]
    L.append(f"  {'call':50s} {'calls':>6s} {'ms/call mean':>12s} {'p50':>6s} {'ms/tick':>8s} {'% of off tick':>13s}")
    for k, c in b["calls"].items():
        depth = k.count("/")
        name = "  " * depth + k.rsplit("/", 1)[-1]
        L.append(f"  {name:50s} {c['calls']:6d} {c['ms_per_call']:12.3f} {c['ms_per_call_p50']:6.3f} "
                 f"{c['ms_per_tick']:8.3f} "
                 f"{100 * c['ms_per_tick'] / off_tick_ms:12.1f}%")
    logged = sum(c["ms_per_tick"] for k, c in b["calls"].items() if "/" not in k)
    L.append(f"  the AgentView calls take {logged:.3f} ms per tick here; the interleaved timing measured "
             f"{extra_ms:+.3f} ms per tick on - off (a difference is the rest of the tick running slower beside the "
             f"logging, or machine noise: this one block is not interleaved)")
    return "\n".join(L)


# --- the run ----------------------------------------------------------------------------------------------
def run(frames: int = 200, repeats: int = 10, loop: int = 300, variants=("off", "on"), warmup: int | None = None,
        pace_ms: float = 0.0, breakdown_ticks: int | None = None, profile: int = 0, seed: int = 0) -> dict:
    import cv2
    import rerun

    from agent.view import ViewConfig
    from protocol import messages as m

    variants = tuple(variants)
    if (len(variants) < 2 or variants[0] != "off" or len(set(variants)) != len(variants)
            or not set(variants) <= set(VARIANTS)):
        raise ValueError(f"variants: off first, then one or more of {', '.join(VARIANTS[1:])}; got {variants}")
    warmup = min(100, frames) if warmup is None else warmup
    breakdown_ticks = min(frames, 1000) if breakdown_ticks is None else breakdown_ticks
    pace_s = pace_ms / 1e3
    t0 = time.perf_counter()
    images, fps, workload = render_loop(loop, seed)
    workload["render_s"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="odvs-viewer-bench-") as tmp:
        tmp = Path(tmp)
        vs = []
        for name in variants:
            rerun_mode = {"off": "off", "on": f"save:{tmp / 'on.rrd'}", "devnull": "save:/dev/null",
                          "every": f"save:{tmp / 'every.rrd'}"}[name]
            view_cfg = ViewConfig(image_every=1) if name == "every" else ViewConfig()
            v = Variant(name, rerun_mode)
            v.rrd = rerun_mode[5:] if name != "off" and name != "devnull" else None
            make_agent(v, images, fps, tmp / "state" / name, view_cfg, seed)
            vs.append(v)
        t_timed = time.perf_counter()
        for v in vs:
            run_block(v, warmup, pace_s)
        for r in range(repeats):
            for v in (vs if r % 2 == 0 else vs[::-1]):  # ABBA: a drift of the machine falls on both
                add_block(v, run_block(v, frames, pace_s))
        timed_s = time.perf_counter() - t_timed
        # fairness: the same frames and seed must give the same decisions in every variant
        cmds = [[(c.seq, c.v, c.w) for c in (m.decode(m.Command, p) for p in v.agent.pubs["cmd"].payloads)]
                for v in vs]
        agreement = {"identical": all(c == cmds[0] for c in cmds[1:]),
                     "q_equal": all(np.array_equal(v.agent.controller.learner.q, vs[0].agent.controller.learner.q)
                                    for v in vs[1:]),
                     "commands": len(cmds[0]), "episodes": [v.agent.controller.learner.episodes for v in vs],
                     "lease_requests": [len(v.session.gets) for v in vs]}
        sums = [summary(v) for v in vs]
        bd = breakdown(vs[1], breakdown_ticks, pace_s) if breakdown_ticks else None
        prof_text = profile_ticks(vs[1], profile) if profile else ""
        recordings = {}
        for v in vs:
            if v.agent.report.view_worker is not None:  # the calls still queued on the view thread first
                v.agent.report.view_worker.close()
            v.agent.report.viewer.close()  # flushes and closes the file
            if v.rrd is None:
                continue
            counts = rrd_counts(v.rrd)
            me = v.agent.me
            rec = {
                "path": v.rrd, "bytes": Path(v.rrd).stat().st_size, "counts": counts,
                "ticks": v.frames.i,
                "images": count(counts, f"/agents/{me}/camera/image", "EncodedImage:blob"),
                "detections": count(counts, f"/agents/{me}/camera/detection", "Points2D:positions"),
                "headings": count(counts, f"/agents/{me}/camera/heading", "Arrows2D:vectors"),
                "policy": count(counts, f"/agents/{me}/camera/policy", "Arrows2D:vectors"),
                "scalars": sum(count(counts, e, "Scalars") for e in counts if e.startswith(f"/agents/{me}/learning/")),
                "events": count(counts, f"/agents/{me}/events", "TextLog:text"),
            }
            rec["ok"] = rec["images"] > 0 and rec["detections"] > 0
            recordings[v.name] = rec
    off = sums[0]
    rat = {s["variant"]: ratios(s, off, v, vs[0]) for s, v in zip(sums[1:], vs[1:])}
    return {
        "frames": frames, "repeats": repeats, "warmup": warmup, "ticks_per_variant": frames * repeats,
        "pace_ms": pace_ms, "timed_seconds": timed_s,
        "frame_period_ms": 1e3 / fps, "workload": workload, "variants": sums, "ratios": rat,
        "verdicts": {k: verdict(r) for k, r in rat.items()}, "target": TARGET, "recordings": recordings,
        "agreement": agreement, "breakdown": bd,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "rerun": rerun.__version__,
                    "opencv": cv2.__version__, "opencv_threads": cv2.getNumThreads(), "platform": platform.platform()},
        "sources": source_digests(), "note": NOISE_NOTE, "profile": prof_text,
    }


def source_digests() -> dict[str, str]:
    """sha256 (first 12 hex digits) of the files whose code is measured: other work changes them."""
    import hashlib

    files = ("agent/node.py", "agent/view.py", "viewer/recording.py", "agent/perception.py")
    return {f: hashlib.sha256((ROOT / f).read_bytes()).hexdigest()[:12] for f in files}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=200, help="ticks per variant per round (default 200)")
    p.add_argument("--repeats", type=int, default=10, help="interleaved rounds (default 10)")
    p.add_argument("--loop", type=int, default=300, help="pre-rendered frames in the robot's loop (default 300)")
    p.add_argument("--warmup", type=int, default=None,
                   help="untimed ticks per variant first (default min(100, frames))")
    p.add_argument("--variants", default="off,on", help=f"comma-joined, off first; of {', '.join(VARIANTS)}")
    p.add_argument("--pace-ms", type=float, default=0.0, help="sleep this long between ticks (not timed), as a "
                   "camera's frame period leaves the loop idle; default 0: back to back")
    p.add_argument("--breakdown", type=int, default=None, metavar="TICKS", help="ticks of the per-call breakdown "
                   "after the timing (default min(frames, 1000); 0: none)")
    p.add_argument("--profile", type=int, default=0, metavar="TICKS", help="cProfile this many extra ticks of the "
                   "first logging variant")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    a = p.parse_args(argv)
    if a.frames < 1 or a.repeats < 1 or a.loop < 2 or a.pace_ms < 0:
        p.error("--frames and --repeats must be >= 1, --loop >= 2, --pace-ms >= 0")
    try:
        res = run(a.frames, a.repeats, a.loop, [x.strip() for x in a.variants.split(",")], a.warmup, a.pace_ms,
                  a.breakdown, a.profile, a.seed)
    except ValueError as exc:
        p.error(str(exc))
    if a.json:
        json.dump(res, sys.stdout, indent=1, default=float)
        print()
    else:
        print(format_report(res))
    return 0 if all(r["ok"] for r in res["recordings"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
