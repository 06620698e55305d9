"""Cost of the message codec: the msgspec codec (protocol.messages) against the one it replaced
(bench/legacy_codec.py, a frozen copy), side by side in one run, per message type.

Run:  python -m bench.codec [--repeat R] [--block-ms MS] [--quick] [--json]

For each message type one typical message (the demo's sizes: a 640x480 bgr8 frame, two gates,
three camera truths) is built by both codecs from the same arguments, and the two encodings are
checked to be the same bytes. Then, per type and operation:

* decode: ``decode(cls, data)`` of those bytes (every check of a message from a peer);
* encode: ``encode(msg)`` of a message already built;
* build: the constructor with every check (what the sender pays before encoding).

Each operation is timed in blocks of about ``--block-ms`` of calls (perf_counter_ns), old and new
blocks alternating, ``--repeat`` blocks each; the figure is the fastest block's time per call (the
one least disturbed by other processes) and the ratio is old / new. A second table times three
refusals of a detection (NaN, a key twice, another type): the new codec explains a refusal with a
second parse, so a hostile flood costs about what it did. Python's garbage collector is off
while timing. Timings on a shared machine are noisy: the load average is printed with the table,
and the ratio is the figure to compare.
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import sys
import time
from typing import Any, Callable

import msgpack
import msgspec

from bench import legacy_codec as old
from protocol import messages as new

PID = "sha256:" + "0123456789abcdef" * 4
IMAGE = bytes((i * 7) % 256 for i in range(640 * 480 * 3))


def _gate(i: int) -> dict:
    return dict(peer=f"va{i + 2}", u=600.25 - i, v=240.5, peer_u=12.0 + i, peer_v=250.125, zone=4, peer_zone=3,
                samples=17 + i)


def _camera(i: int) -> dict:
    return dict(camera=f"va{i + 1}", visible=i != 2, u=320.1 + i, v=240.5, heading=-2.0 + i)


# One typical message per type: (type name, constructor arguments; nested items as argument maps).
SAMPLES: list[tuple[str, dict, dict]] = [
    ("frame", dict(camera="va1", seq=1234, t=61.25, width=640, height=480, encoding="bgr8", data=IMAGE), {}),
    ("detection", dict(agent="va1", robot="r1", seq=1233, frame_seq=1234, t=61.25, seen=True, u=320.5, v=100.25,
                       heading=-2.5, confidence=0.875, radius_px=12.0, zone=3), {}),
    ("gates", dict(agent="va1", t=61.25), {"gates": ("Gate", [_gate(0), _gate(1)])}),
    ("lease_request", dict(robot="r1", agent="va1", op="handoff", epoch=3, successor="va2", reason="gate va2"), {}),
    ("lease_reply", dict(robot="r1", ok=True, epoch=4, holder="va1", reason="granted", lease_s=1.5), {}),
    ("lease_state", dict(robot="r1", epoch=4, holder="va1", cause="heartbeat", estop=False, t_wall=1.766e9,
                         accepted=1200, fenced=2, stale=1, moving=True), {}),
    ("command", dict(robot="r1", agent="va1", epoch=4, seq=99, v=0.3, w=-1.1, t_wall=1.766e9, rx_wall=1.766e9), {}),
    ("forwarded", dict(robot="r1", agent="va1", epoch=4, seq=99, v_req=0.3, w_req=-1.1, t_wall=1.766e9,
                       latency_s=0.004), {}),
    ("estop", dict(robot="r1", engage=True, by="operator", reason="button"), {}),
    ("wheel_command", dict(robot="r1", seq=5, v=0.1, w=0.2, t_wall=1.766e9), {}),
    ("truth", dict(robot="r1", t=61.25, x=1.25, y=-3.5, yaw=0.7, v=0.2, w=0.0, collided=False, rescues=2),
     {"cameras": ("CameraTruth", [_camera(0), _camera(1), _camera(2)])}),
    ("sim_control", dict(robot="r1", op="place", x=1.0, y=2.0, yaw=-0.5), {}),
    ("goal", dict(robot="r1", goal_id="g-1", agent="va3", u=400.0, v=300.0, t_wall=1.766e9), {}),
    ("goal_status", dict(robot="r1", goal_id="g-1", agent="va1", state="handover", next_agent="va2",
                         t_wall=1.766e9, detail="towards gate va2"), {}),
    ("agent_status", dict(agent="va1", robot="r1", t_wall=1.766e9, mode="route", sees_robot=True, holder=True,
                          epoch=4, policy_id=PID, policy_version=3, policy_origin="va2", episodes=1200,
                          success_window=0.95, mission=17, frames=5000, frames_dropped=3, detect_ms=2.5, peers=2,
                          gates=1, rejected=0, adopted_after_s=0.4, goal_id="g-1"), {}),
]


def _build(codec: Any, type_name: str, kwargs: dict, nested: dict) -> Callable[[], Any]:
    """A function building the message with ``codec``'s classes (nested items built first, as a
    sender builds them)."""
    cls = codec.MESSAGE_TYPES[type_name]
    lists = {field: (getattr(codec, item), items) for field, (item, items) in nested.items()}

    def build() -> Any:
        return cls(**kwargs, **{field: tuple(item(**a) for a in items) for field, (item, items) in lists.items()})

    return build


def _per_call_ns(fn: Callable[[], Any], block_ns: int) -> tuple[int, float]:
    """(calls per block, ns per call of one trial block), sizing the block to ``block_ns``."""
    n = 1
    while True:
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        dt = time.perf_counter_ns() - t0
        if dt >= block_ns or n >= 1 << 20:
            return n, dt / n
        n = max(n * 2, int(n * block_ns / max(dt, 1)))


def _race(fns: dict[str, Callable[[], Any]], repeat: int, block_ns: int) -> dict[str, float]:
    """The fastest block's ns per call of each function, blocks of the functions alternating."""
    sizes = {k: _per_call_ns(f, block_ns)[0] for k, f in fns.items()}
    best = {k: math.inf for k in fns}
    for _ in range(repeat):
        for k, f in fns.items():
            n = sizes[k]
            t0 = time.perf_counter_ns()
            for _ in range(n):
                f()
            best[k] = min(best[k], (time.perf_counter_ns() - t0) / n)
    return best


def _refusals() -> list[tuple[str, bytes]]:
    wire = msgspec.msgpack.decode(new.encode(new.Detection(**SAMPLES[1][1])))
    packer = msgpack.Packer(use_bin_type=True)
    twice = packer.pack_map_header(len(wire) + 1) + packer.pack("seq") + packer.pack(-1) + b"".join(
        packer.pack(k) + packer.pack(v) for k, v in wire.items())
    return [("NaN in u", msgpack.packb({**wire, "u": math.nan})), ("key seq twice", twice),
            ("a command on this key", new.encode(new.Command(**SAMPLES[6][1])))]


def _refuse(codec: Any, data: bytes) -> Callable[[], Any]:
    cls = codec.Detection

    def refuse() -> None:
        try:
            codec.decode(cls, data)
        except codec.MessageError:
            return
        raise AssertionError("accepted")

    return refuse


def run(repeat: int = 7, block_ms: float = 20.0) -> dict:
    """Time every message type's decode, encode and build with both codecs (see the module docstring)."""
    block_ns = int(block_ms * 1e6)
    load_before = os.getloadavg()
    rows = []
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for type_name, kwargs, nested in SAMPLES:
            build_old, build_new = _build(old, type_name, kwargs, nested), _build(new, type_name, kwargs, nested)
            msg_old, msg_new = build_old(), build_new()
            data = new.encode(msg_new)
            if old.encode(msg_old) != data:
                raise AssertionError(f"{type_name}: the two codecs write different bytes")
            cls_old, cls_new = old.MESSAGE_TYPES[type_name], new.MESSAGE_TYPES[type_name]
            if new.decode(cls_new, data) != msg_new or old.decode(cls_old, data) != msg_old:
                raise AssertionError(f"{type_name}: a round trip changed the message")
            row: dict[str, Any] = {"type": type_name, "bytes": len(data)}
            for op, fns in (("decode", {"old": lambda c=cls_old, d=data: old.decode(c, d),
                                        "new": lambda c=cls_new, d=data: new.decode(c, d)}),
                            ("encode", {"old": lambda m=msg_old: old.encode(m),
                                        "new": lambda m=msg_new: new.encode(m)}),
                            ("build", {"old": build_old, "new": build_new})):
                t = _race(fns, repeat, block_ns)
                row[op] = {"old_us": t["old"] / 1e3, "new_us": t["new"] / 1e3, "ratio": t["old"] / t["new"]}
            rows.append(row)
        refused = []
        for label, data in _refusals():
            t = _race({"old": _refuse(old, data), "new": _refuse(new, data)}, repeat, block_ns)
            refused.append({"case": label, "old_us": t["old"] / 1e3, "new_us": t["new"] / 1e3,
                            "ratio": t["old"] / t["new"]})
    finally:
        if gc_was:
            gc.enable()
    return {"rows": rows, "refused": refused, "repeat": repeat, "block_ms": block_ms,
            "load_before": load_before, "load_after": os.getloadavg(), "cpus": os.cpu_count(),
            "python": platform.python_version(), "msgspec": msgspec.__version__, "msgpack": msgpack.version}


def _fmt(us: float) -> str:
    return f"{us:,.1f}" if us >= 10 else f"{us:.2f}"


def format_report(res: dict) -> str:
    lines = [
        "odvs message codec: msgspec Structs (protocol.messages) vs the legacy codec (bench/legacy_codec.py)",
        f"python {res['python']}, msgspec {res['msgspec']}, msgpack {'.'.join(map(str, res['msgpack']))}; "
        f"{res['cpus']} cpus, load average {res['load_before'][0]:.2f} before, {res['load_after'][0]:.2f} after; "
        f"fastest of {res['repeat']} blocks of ~{res['block_ms']:g} ms per figure, us per call; ratio = old / new",
        "",
        "| message | bytes | decode old | decode new | ratio | encode old | encode new | ratio "
        "| build old | build new | ratio |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["rows"]:
        cells = [f"`{r['type']}`", f"{r['bytes']:,}"]
        for op in ("decode", "encode", "build"):
            cells += [_fmt(r[op]["old_us"]), _fmt(r[op]["new_us"]), f"{r[op]['ratio']:.1f}x"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "refused detections (decode until the MessageError):", "",
              "| refusal | old | new | ratio |", "|---|---:|---:|---:|"]
    for r in res["refused"]:
        lines.append(f"| {r['case']} | {_fmt(r['old_us'])} | {_fmt(r['new_us'])} | {r['ratio']:.1f}x |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.codec", description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=7, help="timed blocks per codec and figure (default 7)")
    ap.add_argument("--block-ms", type=float, default=20.0, help="length of one timed block (default 20 ms)")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 1 block of 1 ms (figures meaningless)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)
    if args.repeat < 1 or args.block_ms <= 0:
        ap.error("--repeat must be >= 1 and --block-ms > 0")
    res = run(1, 1.0) if args.quick else run(args.repeat, args.block_ms)
    res["quick"] = args.quick
    print(json.dumps(res) if args.json else format_report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
