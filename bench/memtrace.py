"""Run a module under ``tracemalloc`` and record, every few seconds, what Python holds next to the RSS.

    python -m bench.memtrace --out FILE.jsonl [--every-s 30] [--snapshot-every 20] [--top 15] -- agent.cli run --id va1 ...

The soak (``bench.soak --memtrace-agent ID``) starts one agent this way. A growing RSS is either
memory that Python objects hold (numpy arrays included: numpy reports its buffers to tracemalloc),
which the traced total shows and the top lines name by source line, or memory the C allocator keeps
(freed but not returned, arenas of other threads, Zenoh's own buffers), which the traced total
does not show. Each line of FILE is one JSON object:

    {"wall": ..., "rss_mb": ..., "anon_mb": ..., "traced_mb": ..., "traced_peak_mb": ...,
     "top": [[ "file:line", size_mb, size_diff_mb_since_first, count ], ...]}

``top`` compares with the first sample, taken ``--every-s`` after the start, by source line
(``tracemalloc`` frames: ``--frames``, default 1); it is only in every ``--snapshot-every``-th
record, because a snapshot copies every live block's trace into Python objects (a passing cost
of tens of MB in an agent). Tracing costs CPU and memory in the traced
process (about 2x slower Python allocation and ~30-60 bytes per live block): its RSS is not the
RSS of an untraced agent, so the soak reports it apart and does not judge it. A snapshot also
holds the interpreter for a while (``snapshot_s`` in its record: seconds in a loaded agent), during
which the traced agent's frame loop waits: it may miss frames or let go of its robot then.
"""
from __future__ import annotations

import argparse
import json
import runpy
import sys
import threading
import time
import tracemalloc
from pathlib import Path

from .procmem import proc_mem_mb

MB = 1024.0 * 1024.0


def totals() -> dict:
    """The process's memory and the traced total, without a snapshot."""
    cur, peak = tracemalloc.get_traced_memory()
    mem = proc_mem_mb("self")
    return {"wall": round(time.time(), 1), "rss_mb": mem["rss_mb"], "anon_mb": mem["anon_mb"],
            "traced_mb": round(cur / MB, 3), "traced_peak_mb": round(peak / MB, 3)}


def sample(first: tracemalloc.Snapshot | None, top: int) -> tuple[dict, tracemalloc.Snapshot]:
    """One record: ``totals()`` and the ``top`` source lines by size, with their growth since
    ``first`` (or since nothing, for the first record)."""
    t0 = time.perf_counter()
    snap = tracemalloc.take_snapshot().filter_traces((
        tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen importlib._bootstrap>"),
        tracemalloc.Filter(False, "<unknown>")))
    rec = totals()
    stats = snap.compare_to(first, "lineno") if first is not None else snap.statistics("lineno")
    rec["top"] = [[f"{st.traceback[0].filename}:{st.traceback[0].lineno}", round(st.size / MB, 3),
                   round(getattr(st, "size_diff", st.size) / MB, 3), st.count] for st in stats[:top]]
    rec["snapshot_s"] = round(time.perf_counter() - t0, 2)
    return rec, snap


def _recorder(out: Path, every_s: float, snapshot_every: int, top: int, stop: threading.Event) -> None:
    first, n = None, 0
    with out.open("a") as f:
        while not stop.wait(every_s):
            snap = first
            try:
                if n % snapshot_every == 0:
                    rec, snap = sample(first, top)
                else:
                    rec = totals()
            except Exception as exc:  # a diagnostic must not end the process it watches
                rec = {"wall": round(time.time(), 1), "error": repr(exc)}
            n += 1
            if first is None:
                first = snap
            f.write(json.dumps(rec) + "\n")
            f.flush()


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        print("bench.memtrace: usage: python -m bench.memtrace --out FILE [--every-s S] [--snapshot-every N] "
              "[--top N] -- MODULE ARGS...",
              file=sys.stderr)
        return 2
    cut = argv.index("--")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="JSON lines written here (appended)")
    p.add_argument("--every-s", type=float, default=30.0, help="wall seconds between two records")
    p.add_argument("--snapshot-every", type=int, default=20, help="a snapshot (the top lines) every N-th record")
    p.add_argument("--top", type=int, default=15, help="source lines per snapshot record")
    p.add_argument("--frames", type=int, default=1, help="traceback depth tracemalloc keeps")
    a = p.parse_args(argv[:cut])
    target = argv[cut + 1:]
    if not target:
        p.error("no module to run after --")
    if not a.every_s > 0:
        p.error(f"--every-s: must be > 0, got {a.every_s:g}")
    for name in ("top", "frames", "snapshot_every"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(a, name)}")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tracemalloc.start(a.frames)
    stop = threading.Event()
    threading.Thread(target=_recorder, args=(out, a.every_s, a.snapshot_every, a.top, stop), name="memtrace", daemon=True).start()
    sys.argv = [target[0], *target[1:]]
    try:
        runpy.run_module(target[0], run_name="__main__", alter_sys=True)
    except SystemExit as exc:
        if exc.code is None or isinstance(exc.code, int):
            return exc.code or 0
        print(exc.code, file=sys.stderr)  # sys.exit("message"), as the interpreter would print it
        return 1
    finally:
        stop.set()
    return 0


def summary(lines: list[dict]) -> dict:
    """First and last traced total and RSS of a memtrace file's records, and the source lines that
    grew most between the first and the last record."""
    ok = [r for r in lines if "traced_mb" in r]
    if len(ok) < 2:
        return {"records": len(ok)}
    a, b = ok[0], ok[-1]
    snaps = [r for r in ok if "top" in r]
    return {"records": len(ok), "minutes": round((b["wall"] - a["wall"]) / 60.0, 1),
            "traced_mb": [a["traced_mb"], b["traced_mb"]], "rss_mb": [a["rss_mb"], b["rss_mb"]],
            "anon_mb": [a["anon_mb"], b["anon_mb"]],
            "grew_most": sorted(snaps[-1]["top"], key=lambda r: -r[2])[:5] if len(snaps) >= 2 else []}


def read(path: str | Path) -> list[dict]:
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue  # a line cut by a kill
    return out


if __name__ == "__main__":
    sys.exit(main())
