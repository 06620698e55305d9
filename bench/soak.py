"""Soak: the load system (bench.load) for a long time, watching memory, policy records and leases.

Run:  python -m bench.soak [--minutes 30] [--sample-s 10] [--agents 16] [--robots 2] [--time-scale 1.0]
                           [--out docs/bench/soak_30min.json]

The same processes, goals and measurements as ``bench.load`` (see its docstring), run for
``--minutes`` wall minutes, and in addition:

* memory: every process's RSS (``/proc/PID/status`` VmRSS) every ``--sample-s`` wall seconds; the
  growth figure of a process is the slope of a least-squares line through its samples of the
  second half of the run (the first half holds start-up and warm-up: imports, caches, the JIT),
  in MB per hour; verdict ``ok`` when it is at most ``growth_threshold_mb_h`` (stated before the
  run: 10 MB/h, i.e. under 0.25 GB a day for a camera machine that runs for weeks);
* no lost record: just after the start and at the end the operator queries ``odvs/policy/*``
  (target ALL, consolidation NONE: every replica every agent holds) and decodes and verifies each
  record; every origin seen at the start must still be served at the end with a version at least
  as new, and every agent's status must still name a policy of at least the version it had;
  The operator (this process) is reported but not judged: it keeps every accepted command;
* optionally (``--peer-version-every-s S``) a stand-in peer, origin ``soakpeer``, publishes a new
  version of its record every S wall seconds (the agents' table with 0.01 noise): every agent
  stores each version, so a memory cost per stored version shows as a slope within the run
  instead of the three versions the agents' own learning publishes in 30 minutes;
* no stuck lease: a lease is suspect while its holder has no liveliness token or has had no
  command accepted for longer than the lease (a holder sends one per frame); stuck when it stays
  suspect for longer than the lease again (``bench.load.LoadRun.check_leases``, checked every tick).

Every process is stopped by its PID at the end, also on Ctrl-C or SIGTERM.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import zenoh

from protocol import keys
from protocol.policy_record import PolicyRecordError, decode_record

from .load import ROOT, LoadRun, add_common_args, config_from_args, emit, format_report, install_sigterm


@dataclass(frozen=True)
class SoakConfig:
    """What the soak adds to a load run."""

    minutes: float = 30.0  # wall minutes of the measured phase
    sample_s: float = 10.0  # RSS / CPU sample period, wall seconds
    growth_threshold_mb_h: float = 10.0  # a process growing faster than this fails the memory verdict
    min_fit_samples: int = 3  # fewer samples in the second half: no growth figure (verdict "too short")
    min_fit_span_s: float = 300.0  # a second half shorter than this: slope shown, verdict "too short"
    query_timeout_s: float = 10.0  # the policy record queries at the start and the end
    progress_s: float = 60.0  # a progress line this often (wall seconds)
    peer_version_every_s: float = 0.0  # > 0: the stand-in peer publishes a new version this often
    peer_origin: str = "soakpeer"  # the stand-in peer's origin (an agent id no process uses)

    def __post_init__(self) -> None:
        for key in ("minutes", "sample_s", "growth_threshold_mb_h", "min_fit_span_s", "query_timeout_s", "progress_s"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"soak.{key}: must be a number > 0, got {v!r}")
        if not (isinstance(self.peer_version_every_s, (int, float)) and self.peer_version_every_s >= 0):
            raise ValueError(f"soak.peer_version_every_s: must be a number >= 0, got {self.peer_version_every_s!r}")
        if not (isinstance(self.min_fit_samples, int) and self.min_fit_samples >= 2):
            raise ValueError(f"soak.min_fit_samples: must be an integer >= 2, got {self.min_fit_samples!r}")


# --- pure parts ---------------------------------------------------------------------------------------
def growth_mb_per_h(walls: list[float], rss_mb: list[float]) -> float:
    """Slope of the least-squares line through (wall seconds, MB), in MB per hour."""
    t = (np.asarray(walls, dtype=float) - walls[0]) / 3600.0
    return float(np.polyfit(t, np.asarray(rss_mb, dtype=float), 1)[0])


def memory_figures(samples: list[dict], threshold_mb_h: float, min_samples: int, min_span_s: float = 0.0,
                   key: str = "rss_mb") -> dict:
    """Per process: first, last and max of ``key`` (resident memory; ``anon_mb``: private only), and
    its growth over the second half of ``samples`` (verdict "too short" with fewer than
    ``min_samples`` there, or when they span < ``min_span_s``)."""
    if not samples:
        return {}
    mid = samples[0]["wall"] + 0.5 * (samples[-1]["wall"] - samples[0]["wall"])
    out = {}
    for name in samples[-1]["procs"]:
        pts = [(s["wall"], s["procs"][name][key]) for s in samples
               if s["procs"].get(name, {}).get(key) is not None]
        half = [p for p in pts if p[0] >= mid]
        slope = growth_mb_per_h([p[0] for p in half], [p[1] for p in half]) if len(half) >= min_samples else None
        short = slope is None or half[-1][0] - half[0][0] < min_span_s
        out[name] = {"rss_first_mb": round(pts[0][1], 1) if pts else None, "rss_last_mb": round(pts[-1][1], 1) if pts else None,
                     "rss_max_mb": round(max(p[1] for p in pts), 1) if pts else None, "fit_samples": len(half),
                     "growth_mb_per_h": None if slope is None else round(slope, 2),
                     "verdict": "too short" if short else ("ok" if slope <= threshold_mb_h else "grows")}
    return out


def group_figures(memory: dict, private: dict, agents: dict, processes: dict | None = None) -> dict:
    """Median second-half growth (RSS and private) of the agents grouped by what was added to
    their environment (``bench.load`` ``--agent-env-group``), agents under ``bench.memtrace`` apart:
    a side-by-side comparison within one run."""
    groups: dict[str, list[str]] = {}
    for a, info in agents.items():
        label = "memtrace" if info.get("memtrace") else \
            (" ".join(f"{k}={v}" for k, v in sorted(info.get("env", {}).items())) or "default")
        groups.setdefault(label, []).append(a)
    def values(table: dict, names: list[str], key: str) -> list[float]:
        return [v for v in (table.get(f"agent-{a}", {}).get(key) for a in names) if v is not None]

    def median(xs: list[float], nd: int) -> float | None:
        return round(float(np.median(xs)), nd) if xs else None

    out = {}
    for label, names in sorted(groups.items()):
        rss = values(memory, names, "growth_mb_per_h")
        out[label] = {"agents": sorted(names),
                      "growth_mb_per_h_median": median(rss, 2),
                      "growth_mb_per_h_max": round(max(rss), 2) if rss else None,
                      "private_growth_mb_per_h_median": median(values(private, names, "growth_mb_per_h"), 2),
                      "rss_last_mb_median": median(values(memory, names, "rss_last_mb"), 1),
                      "cpu_pct_median": median(values(processes or {}, names, "cpu_pct_of_core"), 1)}
    return out


def records_compare(start: dict, end: dict) -> list[str]:
    """Origins served at the start but not at the end, or only in an older version."""
    lost = []
    for origin, s in sorted(start.items()):
        e = end.get(origin)
        if e is None:
            lost.append(f"{origin}: no replica at the end (had v{s['version']})")
        elif e["version"] < s["version"]:
            lost.append(f"{origin}: v{e['version']} at the end, v{s['version']} at the start")
    return lost


def status_compare(first: dict, last: dict) -> list[str]:
    """Agents whose last status has no policy, or an older one than their first status in the run."""
    lost = []
    for a, s0 in sorted(first.items()):
        s1 = last.get(a)
        if s1 is None or s1.policy_id is None:
            lost.append(f"{a}: no policy in its last status")
        elif s1.policy_version < s0.policy_version:
            lost.append(f"{a}: policy v{s1.policy_version} at the end, v{s0.policy_version} at the start")
    return lost


# --- the edge: Zenoh ----------------------------------------------------------------------------------
def query_records(session, timeout_s: float) -> dict:
    """Every replica of every policy record the agents serve: origin -> newest version, its id and
    how many replicas answered; plus the count of replies that did not verify."""
    got: dict[str, dict] = {}
    bad = 0
    for reply in session.get(keys.ALL_POLICIES, target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s):
        if reply.ok is None:
            continue
        origin = keys.origin_of_policy_key(str(reply.ok.key_expr))
        try:
            rec = decode_record(reply.ok.payload.to_bytes())
        except PolicyRecordError:
            bad += 1
            continue
        if origin is None:
            bad += 1
            continue
        e = got.setdefault(origin, {"version": rec.version, "policy_id": rec.policy_id, "replicas": 0})
        e["replicas"] += 1
        if rec.version > e["version"]:
            e.update(version=rec.version, policy_id=rec.policy_id)
    return {"origins": got, "unverified_replies": bad}


class StandInPeer:
    """Publishes new versions of one peer origin's record (``SoakConfig.peer_version_every_s``)."""

    def __init__(self, load_cfg, soak: SoakConfig, seed: int = 0) -> None:
        from agent.config import preset
        from agent.policy_file import load_policy

        self.soak = soak
        self.layout = preset("paper").layout_id  # the preset of the agents bench.load starts
        self.base = load_policy(load_cfg.policy, expected_layout=self.layout)
        self.rng = np.random.default_rng(seed)
        self.parent: str | None = None
        self.versions = 0
        self.next_wall = time.time() + soak.peer_version_every_s

    def maybe_publish(self, session, wall: float) -> None:
        from protocol.policy_record import encode_record

        from .record_memory import peer_record

        if self.soak.peer_version_every_s <= 0 or wall < self.next_wall:
            return
        self.next_wall += self.soak.peer_version_every_s
        self.versions += 1
        rec = peer_record(self.base.q, self.layout, self.soak.peer_origin, self.versions, self.parent, self.rng)
        self.parent = rec.policy_id
        session.put(keys.policy(self.soak.peer_origin), encode_record(rec),
                    congestion_control=zenoh.CongestionControl.BLOCK)


def run(load_cfg, soak: SoakConfig, workdir: Path) -> dict:
    progress = {"next": time.time() + soak.progress_s}
    t_start = time.time()
    peer = StandInPeer(load_cfg, soak)

    def on_sample(lr: LoadRun, s: dict) -> None:
        peer.maybe_publish(lr.site.session, s["wall"])
        if s["wall"] < progress["next"]:
            return
        progress["next"] += soak.progress_s
        rss = sum(p["rss_mb"] or 0 for p in s["procs"].values())
        reached = sum(sum(1 for x in g.results if x["state"] == "reached") for g in lr.goals.values())
        print(f"soak: {(s['wall'] - t_start) / 60:.1f} min, total RSS {rss:.0f} MB, goals reached {reached}, "
              f"stuck leases {len(lr.stuck)}", file=sys.stderr, flush=True)

    with LoadRun(load_cfg, workdir) as lr:
        start = query_records(lr.site.session, soak.query_timeout_s)
        lr.measure(soak.minutes * 60.0, on_sample=on_sample)
        end = query_records(lr.site.session, soak.query_timeout_s)
    res = lr.result()
    lost = records_compare(start["origins"], end["origins"]) + status_compare(lr.status_first, lr.status_last)
    memory = memory_figures(lr.samples, soak.growth_threshold_mb_h, soak.min_fit_samples, soak.min_fit_span_s)
    private = memory_figures(lr.samples, soak.growth_threshold_mb_h, soak.min_fit_samples, soak.min_fit_span_s,
                             key="anon_mb")
    # The operator (this process) keeps every accepted command for the double-controller count, so
    # it grows by design: reported, not judged. An agent under tracemalloc (bench.memtrace) pays for
    # the tracing in memory: reported, not judged.
    traced = {f"agent-{a}" for a in load_cfg.memtrace_agents}
    judged = {n: v for n, v in memory.items() if n != "operator" and n not in traced}
    from .memtrace import read, summary
    memtrace = {a: summary(read(workdir / "logs" / f"memtrace-{a}.jsonl")) for a in load_cfg.memtrace_agents
                if (workdir / "logs" / f"memtrace-{a}.jsonl").is_file()}
    stuck = res["totals"]["stuck_leases"]
    res["soak"] = {
        "config": asdict(soak), "samples": len(lr.samples), "peer_versions_published": peer.versions,
        "memory": memory, "memory_private": private, "memory_groups": group_figures(memory, private, res["agents"], res["processes"]),
        "memtrace": memtrace, "not_judged": sorted(["operator", *traced]),
        "memory_verdict": "grows" if any(v["verdict"] == "grows" for v in judged.values()) else
                          ("too short" if any(v["verdict"] == "too short" for v in judged.values()) else "ok"),
        "records_start": start, "records_end": end, "lost_records": lost,
        "stuck_leases": stuck,
        "verdict": "ok" if not lost and stuck == 0 and res["totals"]["double_controller_moments"] == 0
                   and all(v["verdict"] != "grows" for v in judged.values()) else "failed",
        "rss_samples": [{"wall": round(s["wall"], 1), **{n: p["rss_mb"] and round(p["rss_mb"], 2)
                                                         for n, p in s["procs"].items()}} for s in lr.samples],
        "mem_samples": [{"wall": round(s["wall"], 1),
                         **{n: {k: p.get(k) and round(p[k], 2) for k in ("anon_mb", "shmem_mb", "locked_mb")}
                            for n, p in s["procs"].items()}} for s in lr.samples],
    }
    return res


def format_soak(res: dict) -> str:
    s = res["soak"]
    lines = [format_report(res), "", f"soak: {s['config']['minutes']:g} min, {s['samples']} samples; growth over the "
             f"second half (threshold {s['config']['growth_threshold_mb_h']:g} MB/h):"]
    last = s["mem_samples"][-1] if s.get("mem_samples") else {}
    for n, v in s["memory"].items():
        pv = s.get("memory_private", {}).get(n, {})
        shm = last.get(n, {}).get("shmem_mb")
        lines.append(f"  {n:14} rss {v['rss_first_mb']} -> {v['rss_last_mb']} MB (max {v['rss_max_mb']}), "
                     f"{v['growth_mb_per_h']} MB/h over {v['fit_samples']} samples: {v['verdict']}; "
                     f"private {pv.get('rss_first_mb')} -> {pv.get('rss_last_mb')} MB ({pv.get('growth_mb_per_h')} MB/h), "
                     f"shared memory mapped {shm} MB")
    for label, g in s.get("memory_groups", {}).items():
        lines.append(f"  group {label}: {len(g['agents'])} agents, growth median {g['growth_mb_per_h_median']} MB/h "
                     f"(max {g['growth_mb_per_h_max']}), private median {g['private_growth_mb_per_h_median']} MB/h, "
                     f"RSS at the end median {g['rss_last_mb_median']} MB, CPU median {g.get('cpu_pct_median')} % of a core")
    for a, t in s.get("memtrace", {}).items():
        lines.append(f"  memtrace {a}: {t}")
    lines.append(f"  not judged: {', '.join(s.get('not_judged', ['operator']))}")
    lines += [f"policy records: {len(s['records_start']['origins'])} origins at the start, "
              f"{len(s['records_end']['origins'])} at the end; lost: {s['lost_records'] or 'none'}; unverified replies "
              f"{s['records_start']['unverified_replies']} / {s['records_end']['unverified_replies']}",
              f"stuck leases: {s['stuck_leases']}; memory: {s['memory_verdict']}; verdict: {s['verdict']}"]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_args(p)
    p.set_defaults(sample_s=SoakConfig.sample_s)
    p.add_argument("--minutes", type=float, default=SoakConfig.minutes, help="wall minutes measured (default 30)")
    p.add_argument("--threshold", type=float, default=SoakConfig.growth_threshold_mb_h, help="MB/h growth verdict")
    p.add_argument("--peer-version-every-s", type=float, default=SoakConfig.peer_version_every_s,
                   help="a stand-in peer publishes a new record version this often (0: never)")
    p.add_argument("--out", default=None, help="write the JSON result here")
    a = p.parse_args(argv)
    try:
        soak = SoakConfig(minutes=a.minutes, sample_s=a.sample_s, growth_threshold_mb_h=a.threshold,
                          peer_version_every_s=a.peer_version_every_s)
        a.duration = soak.minutes * 60.0
        cfg = config_from_args(a)
    except ValueError as exc:
        p.error(str(exc))
    install_sigterm()
    try:
        res = run(cfg, soak, Path(a.workdir or ROOT / "out" / "soak"))
    except KeyboardInterrupt:
        print("bench.soak: interrupted; every process was stopped", file=sys.stderr)
        return 130
    emit(res, a.out, a.json, format_soak)
    return 0 if res["soak"]["verdict"] == "ok" and res["all_stopped"] else 1


if __name__ == "__main__":
    sys.exit(main())
