"""Network faults with real hosts, measured: goals under loss and delay, and the Zenoh lease.

    python -m bench.netfault goals [--goals 6] [--loss 10] [--delay-ms 50] [--camera-local] [--out FILE.json]
    python -m bench.netfault lease [--leases 500,1000,2000] [--cycles 5] [--soak-s 120] [--out FILE.json]

Needs root, ``ip`` and ``nft``. Every process runs in its own network namespace (``harness.netns``
and ``harness.site.ProcessSite`` with ``net=``: world, bridge, va1, va2 on one switch, the
operator's session on the switch side), at time scale 1
(a real robot's clock: the bridge drops commands older than 0.25 s sim, so a delay must not be
multiplied by a time scale).

``goals``: the same route twice, first with no impairment, then with ``--loss`` % random packet loss
(nftables, in and out) and ``--delay-ms`` in each direction (a relay that every TCP connection of the
host goes through) on **both agents' hosts**; ``--delay-ms 50`` adds 100 ms to every round trip of
an agent (what ``netem delay 100ms`` on its interface adds). The route: ``--goals`` points where both
views overlap, alternately in va1's and in va2's image, so each goal also moves control to the
other agent. Prints time to goal per goal, the impaired/clean ratio, goals reached, and the lease
events (grants, expiries, holders gone, agent tokens lost). ``--camera-local`` leaves the world's
links alone (a real camera is wired to its agent's host; only the agents' network links are impaired).

``lease``: for each lease value (ms, every process's ``--lease-ms``): ``--cycles`` times, cut the
driving agent's host and time the moment its liveliness token is gone at the observer and the
bridge's next lease state; then ``--soak-s`` seconds with both agents driving under the impairment,
counting spurious link drops (an agent's token lost although nothing was cut).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from harness.netns import Net, NetConfig, unavailable
from harness.observe import controller_violations
from harness.site import ProcessSite
from protocol import keys
from simworld.world import camera_view, load_world

ROOT = Path(__file__).resolve().parent.parent
WORLD = ROOT / "tests" / "data" / "world_two.toml"
POLICY = ROOT / "docs" / "first_agent_best.npz"
HOSTS = {"world": "world", "bridge": "bridge", "agent-va1": "va1", "agent-va2": "va2"}
AGENTS = ("va1", "va2")


@dataclass(frozen=True)
class BenchConfig:
    """Every tunable of the runs (wall seconds unless marked sim)."""

    time_scale: float = 1.0
    lease_ms: int = 1000
    loss_percent: float = 10.0
    delay_ms: float = 50.0  # each direction
    goals: int = 6
    seed: int = 7
    overlap_box: tuple[float, float, float, float] = (2.0, 3.6, -1.0, 1.0)  # x0, x1, y0, y1 m, both views
    min_step_m: float = 1.0  # consecutive goals at least this far apart
    start_xy_yaw: tuple[float, float, float] = (2.75, 0.0, 0.5)
    start_timeout_s: float = 60.0
    goal_timeout_s: float = 90.0  # wall, per goal
    goal_clear_timeout_s: float = 30.0  # wall: after a goal, until every agent reports it has none
    cycles: int = 5
    detect_timeout_s: float = 10.0
    rejoin_timeout_s: float = 30.0
    soak_s: float = 120.0
    # the camera is wired to its agent's machine in a real site: the simulated world's frames to the
    # agents are then not impaired (only the agents' network links are); False: every link is
    camera_local: bool = False


def goal_route(cfg: BenchConfig) -> list[tuple[str, float, float, float, float]]:
    """(agent, u, v, x, y) for each goal: floor points both cameras see, alternating the agent."""
    world = load_world(WORLD)
    cams = {c.id: c for c in world.cameras}
    rng = np.random.default_rng(cfg.seed)
    x0, x1, y0, y1 = cfg.overlap_box
    out, last = [], cfg.start_xy_yaw[:2]
    for i in range(cfg.goals):
        agent = AGENTS[(i + 1) % 2]  # the robot starts with va1 driving: the first goal is va2's
        for _ in range(10_000):
            x, y = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
            if math.hypot(x - last[0], y - last[1]) < cfg.min_step_m:
                continue
            views = {a: camera_view(cams[a], x, y, 0.0) for a in AGENTS}
            if all(v[0] for v in views.values()):
                break
        else:
            raise RuntimeError("no goal point in the overlap box")
        _, u, v, _ = views[agent]
        out.append((agent, float(u), float(v), x, y))
        last = (x, y)
    return out


class Watch:
    """Liveliness events (wall, kind, key) seen by the operator's session."""

    def __init__(self, site) -> None:
        self.lock = threading.Lock()
        self.events: list[tuple[float, str, str]] = []
        self.sub = site.session.liveliness().declare_subscriber(keys.ALL_ALIVE, self._on, history=True)

    def _on(self, sample) -> None:
        with self.lock:
            self.events.append((time.time(), "DELETE" if "DELETE" in str(sample.kind) else "PUT",
                                str(sample.key_expr)))

    def since(self, t: float, kind: str, key: str | None = None) -> list[float]:
        with self.lock:
            return [w for w, k, key_ in self.events if w >= t and k == kind and (key is None or key_ == key)]

    def close(self) -> None:
        self.sub.undeclare()


def _impair(net: Net, cfg: BenchConfig, impaired: bool) -> None:
    if impaired:
        exempt = ("world",) if cfg.camera_local else ()
        for a in AGENTS:
            net.delay(a, cfg.delay_ms, exempt=exempt)
            net.loss(a, cfg.loss_percent, exempt=exempt)


def _start(site, cfg: BenchConfig, agents=AGENTS, practice: bool = False) -> None:
    site.start_world(WORLD, extra=["--encoding", "jpeg"])
    site.start_bridge()
    site.wait_up(timeout_s=60)
    site.place(*cfg.start_xy_yaw)
    for i, a in enumerate(agents):
        # the same fixed policy in every run (no on-line learning), so the runs compare the network only
        site.start_agent(a, policy=POLICY, seed=i + 1, extra=["--no-learn", *([] if practice else ["--no-practice"])])
    site.wait(lambda o: o.leases and o.leases[-1][1].holder and set(agents) <= set(o.status),
              cfg.start_timeout_s, f"an agent taking control (see {site.workdir}/logs)")


def _lease_events(site, t0: float) -> dict:
    with site.obs.lock:
        causes = [x.cause for w, x in site.obs.leases if w >= t0 and x.cause != "heartbeat"]
        states = [x for w, x in site.obs.leases if w >= t0]
    return {"causes": {c: causes.count(c) for c in sorted(set(causes))},
            "fenced": (states[-1].fenced - states[0].fenced) if states else 0,
            "stale": (states[-1].stale - states[0].stale) if states else 0}


def run_goals(cfg: BenchConfig, impaired: bool, work: Path) -> dict:
    route = goal_route(cfg)
    net = Net(["world", "bridge", *AGENTS], f"g{os.getpid() % 10000}{int(impaired)}", NetConfig(), workdir=work)
    try:
        net.up()
        _impair(net, cfg, impaired)
        with ProcessSite(work, net=net, hosts=HOSTS, lease_ms=cfg.lease_ms, time_scale=cfg.time_scale) as site:
            watch = Watch(site)
            try:
                _start(site, cfg)
                t0 = time.time()
                goals = []
                for i, (agent, u, v, x, y) in enumerate(route):
                    gid = f"g{i + 1}"
                    n0 = len(site.obs.goal_status)
                    t = time.time()
                    site.send_goal(gid, agent, u, v)
                    ok = site.saw(lambda o: any(g.goal_id == gid and g.state == "reached" for g in o.goal_status[n0:]),
                                  cfg.goal_timeout_s, gid)
                    took = (time.time() - t) * cfg.time_scale
                    if not ok:
                        site.cancel_goal(gid)
                    with site.obs.lock:
                        tr = site.obs.truth[-1]
                    goals.append({"goal": gid, "agent": agent, "x": round(x, 2), "y": round(y, 2), "reached": ok,
                                  "sim_s": round(took, 2), "miss_m": round(math.hypot(tr.x - x, tr.y - y), 3)})
                    print(f"  {'impaired' if impaired else 'clean   '} {gid} in {agent}'s view at ({x:.2f}, {y:.2f}): "
                          f"{'reached' if ok else 'NOT reached'} after {took:.1f} s", file=sys.stderr, flush=True)
                    t_end = time.time()  # the next goal once every agent has dropped this one
                    site.wait(lambda o: all(a in o.status and o.status[a].t_wall > t_end and o.status[a].goal_id is None
                                            for a in AGENTS), cfg.goal_clear_timeout_s, f"every agent done with {gid}")
                lost = {a: len(watch.since(t0, "DELETE", keys.alive_agent(a))) for a in AGENTS}
                events = _lease_events(site, t0)
                relayed = {a: net.relayed(a) for a in AGENTS} if impaired else {}
                dropped = {a: net.dropped(a) for a in AGENTS} if impaired else {}
                with site.obs.lock:
                    violations = controller_violations(site.obs.forwarded)
                    accepted = len([f for f in site.obs.forwarded if f.t_wall >= t0])
            finally:
                watch.close()
                codes = site.close()
    finally:
        net.down()
    peers = {a: sorted({dst for _, dst in relayed.get(a, [])} | {src for src, _ in relayed.get(a, [])})
             for a in relayed}
    return {"impaired": impaired, "goals": goals, "reached": sum(g["reached"] for g in goals),
            "lease_events": events, "agent_tokens_lost": lost, "violations": violations, "accepted": accepted,
            "relayed_connections": {a: len(v) for a, v in relayed.items()}, "relayed_endpoints": peers,
            "dropped_packets": dropped, "exit_codes": codes}


def cmd_goals(cfg: BenchConfig, out: Path | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="odvs-nf-bench-") as tmp:
        clean = run_goals(cfg, False, Path(tmp) / "clean")
        bad = run_goals(cfg, True, Path(tmp) / "impaired")
    pairs = [(c["sim_s"], b["sim_s"]) for c, b in zip(clean["goals"], bad["goals"]) if c["reached"] and b["reached"]]
    ratios = [b / c for c, b in pairs if c > 0]
    res = {"config": asdict(cfg), "clean": clean, "impaired": bad,
           "ratio_per_goal": [round(r, 2) for r in ratios],
           "ratio_total": round(sum(b for _, b in pairs) / sum(c for c, _ in pairs), 2) if pairs else None,
           "ratio_median": round(statistics.median(ratios), 2) if ratios else None,
           "load_before": os.getloadavg()}
    print(f"\ngoals reached: clean {clean['reached']}/{cfg.goals}, impaired {bad['reached']}/{cfg.goals} "
          f"({cfg.loss_percent:g} % loss, +{cfg.delay_ms:g} ms each way on both agents' hosts)")
    for c, b in zip(clean["goals"], bad["goals"]):
        print(f"  {c['goal']} ({c['agent']}): clean {c['sim_s']:6.1f} s  impaired {b['sim_s']:6.1f} s"
              + (f"  x{b['sim_s'] / c['sim_s']:.2f}" if c["reached"] and b["reached"] and c["sim_s"] else ""))
    print(f"time to goal, impaired / clean: total x{res['ratio_total']}, median x{res['ratio_median']}")
    for name, r in (("clean", clean), ("impaired", bad)):
        print(f"  {name}: lease events {r['lease_events']}, agent tokens lost {r['agent_tokens_lost']}, "
              f"accepted {r['accepted']}, violations {r['violations']}, relayed connections "
              f"{r['relayed_connections']}, dropped packets {r['dropped_packets']}")
    if out:
        out.write_text(json.dumps(res, indent=2, sort_keys=True))
    return res


def run_lease(cfg: BenchConfig, lease_ms: int, work: Path) -> dict:
    """Detection of a cut, then a soak under impairment, both at ``lease_ms``."""
    c = BenchConfig(**{**asdict(cfg), "lease_ms": lease_ms})
    detect, bridge_seen = [], []
    net = Net(["world", "bridge", *AGENTS], f"l{os.getpid() % 10000}{lease_ms // 100}", NetConfig(),
              workdir=work / f"detect{lease_ms}")
    try:
        net.up()
        with ProcessSite(work / f"detect{lease_ms}", net=net, hosts={k: v for k, v in HOSTS.items() if k != "agent-va2"},
                         lease_ms=lease_ms, time_scale=c.time_scale) as site:
            watch = Watch(site)
            try:
                _start(site, c, agents=("va1",), practice=True)
                for _ in range(c.cycles):
                    holds = lambda o: o.leases and o.leases[-1][1].holder == "va1"  # noqa: E731
                    if not site.saw(holds, c.rejoin_timeout_s / 2, "va1 holds", check_procs=False):
                        site.place(*c.start_xy_yaw)  # practice may have left the robot where va1 cannot see it
                        if not site.saw(holds, c.rejoin_timeout_s / 2, "va1 holds", check_procs=False):
                            detect.append(None)
                            bridge_seen.append("va1 did not hold before the cut")
                            continue
                    n = len(site.obs.leases)
                    t = time.time()
                    net.cut("va1")
                    site.saw(lambda o: keys.alive_agent("va1") not in o.alive, c.detect_timeout_s, "gone",
                             check_procs=False)
                    gone = watch.since(t, "DELETE", keys.alive_agent("va1"))
                    detect.append(round(gone[0] - t, 3) if gone else None)
                    # the bridge's own reaction may come a little after the observer's (bounded wait)
                    site.saw(lambda o: any(x.cause != "heartbeat" for _, x in o.leases[n:]), c.detect_timeout_s,
                             "the bridge's next lease state", check_procs=False)
                    with site.obs.lock:
                        ch = [(w, x.cause) for w, x in site.obs.leases[n:] if x.cause != "heartbeat"]
                    bridge_seen.append((round(ch[0][0] - t, 3), ch[0][1]) if ch else None)
                    net.heal("va1")
                    site.saw(lambda o: keys.alive_agent("va1") in o.alive, c.rejoin_timeout_s, "back",
                             check_procs=False)
            finally:
                watch.close()
                for h in AGENTS:
                    net.heal(h)
                site.close()
    finally:
        net.down()
    print(f"  lease {lease_ms} ms: token gone at the observer {detect} s after the cut; bridge's next lease "
          f"state {bridge_seen}", file=sys.stderr, flush=True)
    soak = {}
    if c.soak_s > 0:
        net = Net(["world", "bridge", *AGENTS], f"s{os.getpid() % 10000}{lease_ms // 100}", NetConfig(),
                  workdir=work / f"soak{lease_ms}")
        try:
            net.up()
            _impair(net, c, True)
            with ProcessSite(work / f"soak{lease_ms}", net=net, hosts=HOSTS, lease_ms=lease_ms,
                             time_scale=c.time_scale) as site:
                watch = Watch(site)
                try:
                    _start(site, c, practice=True)
                    t0 = time.time()
                    site.run_for(c.soak_s, "the soak under impairment")
                    lost = {a: len(watch.since(t0, "DELETE", keys.alive_agent(a))) for a in AGENTS}
                    others = len(watch.since(t0, "DELETE")) - sum(lost.values())
                    soak = {"seconds": c.soak_s, "agent_tokens_lost": lost, "other_tokens_lost": others,
                            "lease_events": _lease_events(site, t0),
                            "dropped_packets": {a: net.dropped(a) for a in AGENTS},
                            "relayed_connections": {a: len(net.relayed(a)) for a in AGENTS}}
                finally:
                    watch.close()
                    site.close()
        finally:
            net.down()
        print(f"  lease {lease_ms} ms, {c.soak_s:g} s under {c.loss_percent:g} % loss + {c.delay_ms:g} ms each way: "
              f"agent tokens lost {soak['agent_tokens_lost']}, lease events {soak['lease_events']}",
              file=sys.stderr, flush=True)
    ok = [d for d in detect if d is not None]
    return {"lease_ms": lease_ms, "detect_s": detect, "detect_max_s": max(ok) if ok else None,
            "detect_median_s": statistics.median(ok) if ok else None, "bridge_next_state": bridge_seen, "soak": soak}


def cmd_lease(cfg: BenchConfig, leases: list[int], out: Path | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="odvs-nf-bench-") as tmp:
        rows = []
        for ms in leases:
            rows.append(run_lease(cfg, ms, Path(tmp)))
            res = {"config": asdict(cfg), "leases": rows, "load_after": os.getloadavg()}
            if out:  # after each value: a later failure keeps what was measured
                out.write_text(json.dumps(res, indent=2, sort_keys=True))
    print("\nlease ms | cut -> token gone (median, max) s | spurious agent-token losses in the soak | lease events")
    for r in rows:
        s = r["soak"]
        print(f"  {r['lease_ms']:6d} | {r['detect_median_s']}, {r['detect_max_s']} | "
              f"{s.get('agent_tokens_lost')} in {s.get('seconds')} s | {s.get('lease_events')}")
    if out:
        out.write_text(json.dumps(res, indent=2, sort_keys=True))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.netfault", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("goals", help="a goal route, clean and under loss + delay")
    g.add_argument("--goals", type=int, default=BenchConfig.goals)
    g.add_argument("--lease-ms", type=int, default=BenchConfig.lease_ms)
    l_ = sub.add_parser("lease", help="cut detection and spurious drops per lease value")
    l_.add_argument("--leases", default="500,1000,2000")
    l_.add_argument("--cycles", type=int, default=BenchConfig.cycles)
    l_.add_argument("--soak-s", type=float, default=BenchConfig.soak_s)
    for sp in (g, l_):
        sp.add_argument("--loss", type=float, default=BenchConfig.loss_percent, help="percent, each agent host")
        sp.add_argument("--delay-ms", type=float, default=BenchConfig.delay_ms, help="each direction")
        sp.add_argument("--out", type=Path, default=None, help="write the result as JSON here")
        sp.add_argument("--camera-local", action="store_true",
                        help="leave the world's frames to the agents unimpaired (a camera wired to its agent's host)")
    a = p.parse_args(argv)
    why = unavailable()
    if why:
        print(f"bench.netfault: {why}", file=sys.stderr)
        return 2
    print(f"load average before: {os.getloadavg()}", file=sys.stderr)
    if a.cmd == "goals":
        cfg = BenchConfig(goals=a.goals, lease_ms=a.lease_ms, loss_percent=a.loss, delay_ms=a.delay_ms,
                          camera_local=a.camera_local)
        cmd_goals(cfg, a.out)
    else:
        try:
            leases = [int(x) for x in a.leases.split(",")]
        except ValueError:
            p.error(f"--leases: comma-separated ints, got {a.leases!r}")
        cfg = BenchConfig(cycles=a.cycles, soak_s=a.soak_s, loss_percent=a.loss, delay_ms=a.delay_ms,
                          camera_local=a.camera_local)
        cmd_lease(cfg, leases, a.out)
    print(f"load average after: {os.getloadavg()}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
