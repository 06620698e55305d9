"""What a live process holds in memory (Linux ``/proc``), for the benches; no imports beyond the
standard library, so a traced process (``bench.memtrace``) can use it without loading the rest."""
from __future__ import annotations

from pathlib import Path

MEM_FIELDS = {"VmRSS": "rss_mb", "RssAnon": "anon_mb", "RssShmem": "shmem_mb", "VmLck": "locked_mb"}


def proc_mem_mb(pid: int | str) -> dict[str, float | None]:
    """Memory of a live process in MB from ``/proc/PID/status``: resident (VmRSS), of which private
    (RssAnon) and shared memory mapped from other processes (RssShmem), and locked (VmLck); every
    value None when the process is gone. ``pid`` may be "self"."""
    out: dict[str, float | None] = dict.fromkeys(MEM_FIELDS.values())
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in MEM_FIELDS:
                out[MEM_FIELDS[key]] = int(value.split()[0]) / 1024.0
    except (OSError, IndexError, ValueError):
        return dict.fromkeys(MEM_FIELDS.values())
    return out
