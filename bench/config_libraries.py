"""Which schema library for the configuration: import time and validation cost, side by side.

    python -m bench.config_libraries [--other-python PATH] [--runs 9]

Import time: each library imported in a fresh interpreter ``--runs`` times (median, ms), in one
script, alternating the libraries so that a busy machine slows both alike. pydantic is not a
dependency of odvs: give ``--other-python`` an interpreter that has it (a scratch venv:
``python3 -m venv /tmp/pv && /tmp/pv/bin/pip install pydantic msgspec``); without one only
msgspec's row is printed. Validation: one agent configuration (every section, as a TOML file
gives it) through ``runtime.config.load`` (msgspec ``convert``), median of many calls.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

PROBE = "import time; t = time.perf_counter(); import {mod}; print((time.perf_counter() - t) * 1000)"


def import_ms(python: str, module: str) -> float | None:
    out = subprocess.run([python, "-c", PROBE.format(mod=module)], capture_output=True, text=True, timeout=120)
    return float(out.stdout.strip()) if out.returncode == 0 else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--other-python", help="an interpreter with pydantic installed (not odvs's)")
    p.add_argument("--runs", type=int, default=9)
    args = p.parse_args(argv)
    libs = [("msgspec", sys.executable, "msgspec")]
    if args.other_python:
        libs += [("pydantic", args.other_python, "pydantic"), ("pydantic.dataclasses", args.other_python,
                                                               "pydantic.dataclasses")]
    times: dict[str, list[float]] = {name: [] for name, _, _ in libs}
    for _ in range(args.runs):
        for name, python, module in libs:
            ms = import_ms(python, module)
            if ms is not None:
                times[name].append(ms)
    print(f"import time, fresh interpreter, median of {args.runs} (ms)")
    base = statistics.median(times["msgspec"])
    for name, _, _ in libs:
        if times[name]:
            med = statistics.median(times[name])
            print(f"  {name:<22} {med:8.1f}   x{med / base:5.1f} of msgspec")
        else:
            print(f"  {name:<22} not importable")

    from agent.settings import SCHEMA, load_agent
    from runtime.config import Layer, to_toml
    data = to_toml(load_agent([])[0], SCHEMA)
    n = 300
    load_agent([Layer("bench", data)])
    t0 = time.perf_counter()
    for _ in range(n):
        load_agent([Layer("bench", data)])
    per = (time.perf_counter() - t0) / n * 1e3
    keys = sum(len(v) for v in data.values() if isinstance(v, dict))
    print(f"validation: one agent configuration ({keys} keys, every section) through runtime.config.load: "
          f"{per:.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
