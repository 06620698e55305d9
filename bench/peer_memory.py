"""What one more local sending process costs a receiving agent, with Zenoh shared memory on and off.

The soaks (``bench.soak``) saw all 16 agents' RSS step up by about 19 MB at the same moments: each
time one more agent sent its policy record for the second time. Zenoh's shared memory explains it:
between processes of one host, every message over 3 KB goes through a 16 MiB pool of the sender's,
and each receiver maps (and locks) that pool on first use and keeps it for its whole life, also
after the sender has exited (upstream eclipse-zenoh/zenoh#2787, #1700). This script measures it,
both ways in one run, against the same real agent process (with a world and a bridge, so its frame
loop runs):

    .venv/bin/python -m bench.peer_memory [--generations 4] [--versions 3] [--out FILE.json]

For each mode (shared memory ``off``, then ``on``, in every process of that mode's site) it starts
``--generations`` sender processes one after another. Each one is a new process generation of a
local peer (as after a restart): it joins, publishes ``--versions`` records of its own origin one
second apart, and exits. After each, the agent's VmRSS, RssAnon (private), RssShmem (shared
memory mapped from other processes) and VmLck (locked) are read from ``/proc``. It prints each
mode's samples and the growth per generation over the second half of the generations (after the
allocator's first climb), and the ratio on/off of the resident growth.

Run as root to see the "on" cost: an unprivileged process has an 8 MiB locked-memory limit here,
which a 16 MiB pool exceeds, so Zenoh falls back to the network path and nothing is mapped.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .procmem import MEM_FIELDS, proc_mem_mb
from .record_memory import POLICY, ROOT, start_one_agent


@dataclass(frozen=True)
class PeerMemoryConfig:
    generations: int = 4  # sender processes, one after another, per mode (>= 2)
    versions: int = 3  # records each sender publishes (the first goes before the pool exists: >= 2 to map it)
    gap_s: float = 1.0  # wall seconds between two records of a sender
    join_timeout_s: float = 30.0  # bound for a sender to know the agent's subscriber before its first record
    settle_s: float = 3.0  # after the agent's first status, and after each sender exits, before a sample
    sender_timeout_s: float = 60.0  # a sender that has not exited by then is killed and the run fails
    same_origin: bool = False  # True: every generation publishes the same origin (a restarted peer), else gen0, gen1, ...

    def __post_init__(self) -> None:
        if not (isinstance(self.generations, int) and self.generations >= 2):
            raise ValueError(f"peer_memory.generations: must be an integer >= 2 (the growth is measured over the "
                             f"second half), got {self.generations!r}")
        if not (isinstance(self.versions, int) and self.versions >= 1):
            raise ValueError(f"peer_memory.versions: must be an integer >= 1, got {self.versions!r}")
        for key in ("gap_s", "join_timeout_s", "settle_s", "sender_timeout_s"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"peer_memory.{key}: must be a number > 0, got {v!r}")


def per_generation(samples: list[dict]) -> dict[str, float]:
    """Mean growth per generation of each memory figure over the second half of ``samples`` (the
    first half holds the allocator's first climb): (last - middle) / generations in between."""
    mid = len(samples) // 2
    n = max(len(samples) - 1 - mid, 1)
    return {k: round((samples[-1][k] - samples[mid][k]) / n, 2) for k in MEM_FIELDS.values()}


def sender(port: int, origin: str, versions: int, gap_s: float, join_timeout_s: float, shared_memory: bool,
           first_version: int = 1) -> int:
    """One sender process generation: join the site, publish ``versions`` records of ``origin``
    (versions ``first_version``, ...: a restarted peer goes on from its last version), exit."""
    import zenoh

    from agent.config import preset
    from agent.policy_file import load_policy
    from runtime.wait import wait_until
    from protocol import keys
    from protocol.policy_record import encode_record
    from runtime.session import SessionConfig, open_session

    from .record_memory import peer_record

    layout = preset("paper").layout_id
    base = load_policy(POLICY, expected_layout=layout)
    rng = np.random.default_rng(sum(origin.encode()))
    with open_session(SessionConfig(connect=(f"tcp/127.0.0.1:{port}",), shared_memory=shared_memory)) as s:
        pub = s.declare_publisher(keys.policy(origin), congestion_control=zenoh.CongestionControl.BLOCK)
        # linked to the agent (gossip, through the seed) once the agent's record subscriber is known
        wait_until(lambda: pub.matching_status.matching, join_timeout_s, "the agent's policy subscriber", 0.01)
        parent = None
        for v in range(first_version, first_version + versions):
            rec = peer_record(base.q, layout, origin, v, parent, rng)
            parent = rec.policy_id
            pub.put(encode_record(rec))
            time.sleep(gap_s)  # pacing: one record a gap, as a learning peer publishes them
        pub.undeclare()
    return 0


def run_mode(cfg: PeerMemoryConfig, shared_memory: bool, workdir: Path) -> dict:
    from harness.site import ProcessSite

    mode = "on" if shared_memory else "off"
    samples: list[dict] = []
    with ProcessSite(workdir / mode, time_scale=1.0, shared_memory=shared_memory) as site:
        pid = start_one_agent(site, cfg.settle_s)
        samples.append(proc_mem_mb(pid))
        for g in range(cfg.generations):
            origin = "gen0" if cfg.same_origin else f"gen{g}"
            argv = [sys.executable, "-m", "bench.peer_memory", "--sender", str(site.port), origin,
                    "--versions", str(cfg.versions), "--shared-memory", mode, "--first-version", str(1 + g * cfg.versions)]
            p = subprocess.Popen(argv, cwd=str(ROOT))
            try:
                rc = p.wait(cfg.sender_timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
                raise RuntimeError(f"sender {g} did not exit within {cfg.sender_timeout_s} s") from None
            if rc != 0:
                raise RuntimeError(f"sender {g} exited with {rc}")
            time.sleep(cfg.settle_s)  # part of the measurement: the agent's memory after it has settled
            samples.append(proc_mem_mb(pid))
        with site.obs.lock:
            status = site.obs.status.get("va1")
    return {"samples": [{k: round(v, 1) for k, v in s.items()} for s in samples],
            "per_generation_mb": per_generation(samples),
            "agent_peers_in_status": None if status is None else status.peers}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.peer_memory", description=__doc__.splitlines()[0])
    d = PeerMemoryConfig()
    p.add_argument("--generations", type=int, default=d.generations)
    p.add_argument("--versions", type=int, default=d.versions)
    p.add_argument("--same-origin", action="store_true",
                   help="every generation publishes the same origin, as a restarted peer does (default: a new origin each)")
    p.add_argument("--out", metavar="FILE.json")
    p.add_argument("--first-version", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--sender", nargs=2, metavar=("PORT", "ORIGIN"), help=argparse.SUPPRESS)  # one sender process
    p.add_argument("--shared-memory", choices=("on", "off"), default="off", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    try:
        cfg = PeerMemoryConfig(generations=a.generations, versions=a.versions, same_origin=a.same_origin)
    except ValueError as exc:
        p.error(str(exc))
    if a.sender:
        return sender(int(a.sender[0]), a.sender[1], cfg.versions, cfg.gap_s, cfg.join_timeout_s,
                      a.shared_memory == "on", a.first_version)
    res: dict = {"config": asdict(cfg)}
    with tempfile.TemporaryDirectory(prefix="odvs-peermem-") as tmp:
        for shm in (False, True):
            res["on" if shm else "off"] = run_mode(cfg, shm, Path(tmp))
    print(f"one agent receiving {cfg.versions} records from each of {cfg.generations} sender process generations, "
          f"{'one origin' if cfg.same_origin else 'one new origin each'} (MB per generation):")
    for mode in ("off", "on"):
        for k in ("rss_mb", "anon_mb", "shmem_mb"):
            print(f"  {mode:3} {k:8} at start and after each generation:",
                  " ".join(f"{x[k]:.0f}" for x in res[mode]["samples"]))
    print("growth per generation over the second half (MB):")
    print(f"  {'shared memory':14} {'resident':>9} {'private':>8} {'shared':>7} {'locked':>7}")
    for mode in ("off", "on"):
        g = res[mode]["per_generation_mb"]
        print(f"  {mode:14} {g['rss_mb']:>+9.2f} {g['anon_mb']:>+8.2f} {g['shmem_mb']:>+7.2f} {g['locked_mb']:>+7.2f}")
    off, on = res["off"]["per_generation_mb"]["rss_mb"], res["on"]["per_generation_mb"]["rss_mb"]
    res["ratio_rss_on_over_off"] = round(on / off, 1) if off > 0 else None
    print(f"resident growth per generation, on / off: {res['ratio_rss_on_over_off']}")
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
