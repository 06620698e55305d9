"""How soon a newly started agent holds an adopted policy (target: <= 100 ms after its session opens).

    python -m bench.adoption [--joins 10]

Starts one agent with the trained policy file (the record's author), then starts joiners one after
the other (each a fresh process with an empty state directory), and reads from each joiner's
status report the time from its session opening to the adopted policy being in use (queried from
the peers, decoded, verified, loaded). Also prints the time from process start to the first status
that shows the policy (interpreter start, imports and compiled-kernel loading included), as the
baseline a user waits for in practice. No world and no bridge are needed.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import numpy as np

from harness.site import ProcessSite
from protocol import keys

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--joins", type=int, default=10)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp, ProcessSite(Path(tmp)) as site:
        site.start_agent("va1", policy=ROOT / "docs" / "first_agent_best.npz")
        site.wait_status("va1", lambda s: s.policy_id, 60, "va1 with its policy")
        session_ms, process_s = [], []
        for i in range(args.joins):
            va = f"join{i}"
            site.start_agent(va, seed=i + 2)
            site.wait_status(va, lambda s: s.policy_id and s.adopted_after_s is not None, 60, f"{va} adopting a policy")
            with site.obs.lock:
                st = site.obs.status[va]
                session_ms.append(1000 * st.adopted_after_s)
                process_s.append(site.obs.first_policy_wall[va] - site.started_wall[f"agent-{va}"])
                origin = st.policy_origin
            print(f"{va}: adopted {origin}'s policy {session_ms[-1]:.1f} ms after its session opened; "
                  f"{process_s[-1]:.2f} s after its process started", flush=True)
            site.stop(f"agent-{va}")
            # gone for its peers too before the next one joins (one joiner at a time)
            site.wait(lambda o: keys.alive_agent(va) not in o.alive, 20, f"{va}'s token gone")
    p95 = float(np.percentile(session_ms, 95))
    print(f"\nadoption after session open: median {statistics.median(session_ms):.1f} ms, p95 {p95:.1f} ms, "
          f"max {max(session_ms):.1f} ms over {len(session_ms)} joins (target <= 100 ms: "
          f"{sum(x <= 100 for x in session_ms)}/{len(session_ms)} met)")
    print(f"process start -> first status with the policy: median {statistics.median(process_s):.2f} s "
          f"(the baseline: interpreter, imports, compiled kernel, session)")


if __name__ == "__main__":
    main()
