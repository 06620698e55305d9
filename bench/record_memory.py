"""Does an agent's memory grow with every peer policy version it stores? (issue 6, the soak's finding)

The 30-minute soak (``bench.soak``) saw every agent's RSS rise in steps of about 20 MB, each when
a peer's new record version arrived, and only three versions arrived in that run: too few to tell
a leak from the allocator's high-water mark. This script sends many versions quickly to one real
agent process (with a world and a bridge, so its frame loop runs) and samples the agent's RSS
after each one. A leak grows linearly to the end; a high-water mark levels off.

    .venv/bin/python -m bench.record_memory [--versions 40] [--origins 4] [--gap-s 1.0] [--sparse] [--out FILE.json]

It prints the RSS after each version, the growth over the first and the second half of the
versions, and the verdict (second-half growth per version against ``--max-mb-per-version``).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
WORLD = ROOT / "tests" / "data" / "world_two.toml"
POLICY = ROOT / "docs" / "first_agent_best.npz"


@dataclass(frozen=True)
class RecordMemoryConfig:
    versions: int = 40  # records sent in all, round robin over the origins
    origins: int = 4  # peer origins (vx0, vx1, ...), each holding its latest version
    gap_s: float = 1.0  # wall seconds between two records (the agent stores each within ms)
    settle_s: float = 3.0  # after the agent's first status, before the first sample
    max_mb_per_version: float = 0.25  # second-half growth above this per version: a leak
    sparse: bool = False  # True: each version changes a few cells (compresses like a learnt table); False: noise on all
    seed: int = 0


def peer_record(base: np.ndarray, layout: str, origin: str, version: int, parent: str | None, rng,
                sparse: bool = False):
    """A valid record of peer ``origin``, version ``version`` (child of ``parent``): ``base`` with
    0.01 noise on every cell, or (``sparse``) on 200 cells, as a learnt table changes."""
    from protocol.policy_record import make_record

    if sparse:
        q = base.copy()
        q.flat[rng.integers(0, q.size, 200)] += 0.01
    else:
        q = base + rng.normal(0.0, 0.01, base.shape)
    kw = {} if parent is None else {"parent": parent, "lineage": (parent,), "episodes_total": 100 * version}
    return make_record(q, layout, agent=origin, version=version, episodes=100 * version, preset="paper", **kw)


def start_one_agent(site, settle_s: float) -> int:
    """A world, a bridge and agent va1 (from ``POLICY``, not practising) in ``site``; the agent's PID
    once it has reported and ``settle_s`` more wall seconds have passed."""
    site.start_world(WORLD)
    site.start_bridge()
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"])
    site.wait_status("va1", lambda s: s.policy_id, 120, "va1 reporting with its policy")
    time.sleep(settle_s)  # part of the measurement: the first sample is taken after start-up has settled
    return site.procs["agent-va1"].pid


def rss_mb(pid: int) -> float:
    from .procmem import proc_mem_mb

    rss = proc_mem_mb(pid)["rss_mb"]
    if rss is None:
        raise RuntimeError(f"no VmRSS for pid {pid}")
    return rss


def run(cfg: RecordMemoryConfig, workdir: Path) -> dict:
    from agent.config import preset
    from agent.policy_file import load_policy
    from protocol import keys
    from protocol.policy_record import encode_record
    from harness.site import ProcessSite

    layout = preset("paper").layout_id
    src = load_policy(POLICY, expected_layout=layout)
    rng = np.random.default_rng(cfg.seed)
    samples: list[float] = []
    with ProcessSite(workdir, time_scale=1.0) as site:
        pid = start_one_agent(site, cfg.settle_s)
        samples.append(rss_mb(pid))
        parents: dict[str, str] = {}
        for i in range(cfg.versions):
            origin = f"vx{i % cfg.origins}"
            rec = peer_record(src.q, layout, origin, i // cfg.origins + 1, parents.get(origin), rng, cfg.sparse)
            parents[origin] = rec.policy_id
            site.put(keys.policy(origin), encode_record(rec), "the agent's policy subscriber")
            time.sleep(cfg.gap_s)  # pacing: one version a gap (the agent stores each within ms), then a sample
            samples.append(rss_mb(pid))
        with site.obs.lock:
            status = site.obs.status.get("va1")
        held = None if status is None else status.peers
    half = len(samples) // 2
    first = samples[half] - samples[0]
    second = samples[-1] - samples[half]
    per_version = second / max(len(samples) - 1 - half, 1)
    return {"config": asdict(cfg), "rss_mb": [round(x, 1) for x in samples],
            "growth_first_half_mb": round(first, 1), "growth_second_half_mb": round(second, 1),
            "second_half_mb_per_version": round(per_version, 3), "status_peers": held,
            "verdict": "levels off" if per_version <= cfg.max_mb_per_version else "grows"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.record_memory", description=__doc__.splitlines()[0])
    d = RecordMemoryConfig()
    p.add_argument("--versions", type=int, default=d.versions)
    p.add_argument("--origins", type=int, default=d.origins)
    p.add_argument("--gap-s", type=float, default=d.gap_s)
    p.add_argument("--max-mb-per-version", type=float, default=d.max_mb_per_version)
    p.add_argument("--sparse", action="store_true",
                   help="each version changes 200 cells (compresses like a learnt table) instead of noise on all")
    p.add_argument("--out", metavar="FILE.json")
    a = p.parse_args(argv)
    if a.versions < 2 or a.origins < 1 or a.gap_s <= 0:
        p.error("--versions must be >= 2, --origins >= 1 and --gap-s > 0")
    cfg = RecordMemoryConfig(versions=a.versions, origins=a.origins, gap_s=a.gap_s,
                             max_mb_per_version=a.max_mb_per_version, sparse=a.sparse)
    with tempfile.TemporaryDirectory(prefix="odvs-recmem-") as tmp:
        res = run(cfg, Path(tmp))
    print("agent RSS (MB) at start and after each version:", " ".join(f"{x:.0f}" for x in res["rss_mb"]))
    print(f"growth: first half {res['growth_first_half_mb']:+.1f} MB, second half {res['growth_second_half_mb']:+.1f} MB "
          f"({res['second_half_mb_per_version']:+.3f} MB per version; limit {cfg.max_mb_per_version}): {res['verdict']}")
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return 0 if res["verdict"] == "levels off" else 1


if __name__ == "__main__":
    sys.exit(main())
