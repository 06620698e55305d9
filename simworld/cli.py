"""``odvs-sim``: the simulated world's command line.

    odvs-sim camera [--height M] [--xi XI] [--g PX] [--json]   the pixel <-> floor map of a camera
    odvs-sim run --world FILE [--time-scale S] --listen E --connect E   the world process
    odvs-sim demo [--goals N] [--time-scale S] [--listen-port P] [--json]   the whole system
    odvs-sim record-video --world FILE --camera va1 --seconds S --out PATH [--fps 10] [--centre-offset=DX,DY]
                                                   one camera's frames as a video file, ground truth beside it
    odvs-sim tags --ids 400,401 --size-mm 65 --out tags.png [--family F] [--dpi 300]
                                                   a printable sheet of robot tags (docs/tags.md)
"""
from __future__ import annotations

import argparse
import json
import sys

from worldmodel.camera import CameraConfig

RADII = (10, 40, 100, 160, 210, 240)


def cmd_camera(args) -> int:
    cam = CameraConfig(height_m=args.height, xi=args.xi, g_px=args.g)
    rows = [{"r_px": r, "rho_m": round(float(cam.floor_radius(r)), 4)} for r in RADII]
    if args.json:
        print(json.dumps({"height_m": cam.height_m, "xi": cam.xi, "g_px": cam.g_px, "map": rows,
                          "blind_floor_radius_m": cam.blind_floor_radius_m, "rim_floor_radius_m": cam.rim_floor_radius_m}))
        return 0
    print(f"camera at {cam.height_m:g} m, xi = {cam.xi:g}, g = {cam.g_px:g} px "
          f"(r(rho) = g rho / (xi sqrt(rho^2 + h^2) + h))")
    print("image radius (px) -> floor radius (m)")
    for row in rows:
        print(f"  {row['r_px']:>4} px -> {row['rho_m']:.3f} m")
    return 0


# The named flags of ``run`` (and ``config``): dest -> (section.key, flag). Every other key is set
# with --config or --set.
RUN_FLAGS = {"world": ("sim.world", "--world"), "time_scale": ("sim.time_scale", "--time-scale"),
             "encoding": ("sim.encoding", "--encoding"), "duration": ("sim.duration_s", "--duration"),
             "rescue_after_s": ("sim.rescue_after_s", "--rescue-after-s"), "rerun": ("sim.rerun", "--rerun"),
             "rerun_id": ("sim.rerun_id", "--rerun-id")}


def sim_config_from_args(args):
    """The world process's configuration from ``--config``, the environment, ``--set`` and the
    flags, and where each value came from."""
    from runtime.config import load
    from runtime.options import layers
    from runtime.session import check_security_files

    from .node import SCHEMA

    named = {dotted: getattr(args, dest, None) for dest, (dotted, _) in RUN_FLAGS.items()}
    if getattr(args, "no_rerun_blueprint", False):
        named["sim.rerun_blueprint"] = False
    flags = {dotted: flag for dotted, flag in RUN_FLAGS.values()} | {"sim.rerun_blueprint": "--no-rerun-blueprint"}
    cfg, prov = load(SCHEMA, layers(args, named, flags, sections=SCHEMA.keys()))
    check_security_files(cfg.zenoh)
    return cfg, prov


def _add_run_options(r) -> None:
    from runtime.options import add_config_options, add_session_options

    add_config_options(r, "the world process's configuration file (TOML: [sim], [zenoh])")
    r.add_argument("--world", metavar="FILE", help="world file (TOML: [world], [[camera]], [[robot]]; "
                   "sim.world; default the demo world)")
    r.add_argument("--time-scale", type=float, help="simulated seconds per wall second (sim.time_scale; default 1)")
    r.add_argument("--encoding", choices=("bgr8", "jpeg"), help="frame encoding (sim.encoding; default bgr8)")
    r.add_argument("--duration", type=float, help="stop after this many simulated seconds (sim.duration_s)")
    r.add_argument("--rescue-after-s", type=float, metavar="S",
                   help="simulated s a robot no camera sees whole waits before the operator puts it back "
                        "(sim.rescue_after_s; default 2)")
    r.add_argument("--rerun", metavar="MODE",
                   help="live viewing: off (default), save:PATH, connect[:URL] or serve[:PORT] (comma-joined)")
    r.add_argument("--rerun-id", metavar="ID", help="recording id shared by the processes of one run")
    r.add_argument("--no-rerun-blueprint", action="store_true", help="do not send the default viewer layout")
    add_session_options(r)


def cmd_config(args) -> int:
    """``odvs-sim config``: the configuration ``run`` would use with the same options."""
    from runtime.options import print_config

    from .node import SCHEMA

    cfg, prov = sim_config_from_args(args)
    print_config(cfg, SCHEMA, prov, args.json, title="odvs-sim run")
    return 0


def cmd_run(args) -> int:
    import logging
    import signal
    import threading

    from .node import run_world
    from .world import DEMO_WORLD, load_world

    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    run, _ = sim_config_from_args(args)
    world = load_world(run.world or DEMO_WORLD)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    return run_world(world, run, run.zenoh, stop, duration_s=run.duration_s or None)


def cmd_demo(args) -> int:
    from .demo import Demo, format_summary, written_line
    if args.goals < 1 or args.time_scale <= 0:
        print("odvs-sim demo: --goals must be >= 1 and --time-scale > 0", file=sys.stderr)
        return 2
    import signal

    def interrupt(signum, frame):  # noqa: ARG001 - SIGTERM cleans up like Ctrl-C: every process is stopped
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, interrupt)
    try:
        summary = Demo(args).run()
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the clean-up short
        print("odvs-sim demo: interrupted; every process it started has been stopped", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print("\n" + format_summary(summary))
        print(written_line(args.out))
    ok = summary["clean_exit"] and summary["two_controller_moments"] == 0 and summary["goals"]["reached"] > 0
    return 0 if ok else 1


def _offset(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DX,DY (two numbers, pixels), got {text!r}") from None


def cmd_record_video(args) -> int:
    from .video import record_video, truth_path
    from .world import load_world

    world = load_world(args.world)
    truth = record_video(world, args.camera, args.seconds, args.out, fps=args.fps, centre_offset=args.centre_offset,
                         fourcc=args.fourcc, speed_mps=args.speed, seed=args.seed)
    summary = {"video": str(args.out), "truth": str(truth_path(args.out)), "frames": truth["frames"],
               "fps": truth["fps"], "fourcc": truth["fourcc"], "ring": truth["ring"]}
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        ring = truth["ring"]
        print(f"wrote {args.out}: {truth['frames']} frames of camera {truth['camera']} at {truth['fps']:g} fps "
              f"({truth['fourcc']}), ring centre ({ring['cx']:g}, {ring['cy']:g}); ground truth in {summary['truth']}")
    return 0


def _ids(text: str) -> list[int]:
    out: list[int] = []
    try:
        for part in text.split(","):
            lo, dash, hi = part.strip().partition("-")
            first, last = int(lo), int(hi) if dash else int(lo)
            if last < first or last - first > 10_000:
                raise ValueError
            out.extend(range(first, last + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ids like 400,401 or 400-403, got {text!r}") from None
    return out


def cmd_tags(args) -> int:
    from pathlib import Path

    from .tags import page_paths, tag_sheet, write_png

    if Path(args.out).suffix.lower() != ".png":
        raise ValueError(f"tags: --out must name a .png file (the sheet is a PNG), got {args.out!r}")
    pages, info = tag_sheet(args.ids, args.size_mm, args.family, dpi=args.dpi)
    paths = page_paths(args.out, len(pages))
    for path, page in zip(paths, pages):
        write_png(path, page, info["dpi"])
    if args.json:
        print(json.dumps({"out": [str(p) for p in paths], **info}, sort_keys=True))
        return 0
    ids = ", ".join(str(t["id"]) for t in info["tags"])
    print(f"wrote {', '.join(str(p) for p in paths)}: {len(info['tags'])} tags of {info['family']} (ids {ids}), "
          f"black square {info['tag_mm']:.1f} mm ({info['tags'][0]['side_px']} px) on a side")
    print(f"{info['pages']} {info['paper']} page{'s' if info['pages'] > 1 else ''}, {info['width_px']} x "
          f"{info['height_px']} px at {info['dpi']} dpi = {info['width_mm']:.1f} x {info['height_mm']:.1f} mm: "
          f"print at 100% (actual size, no fit to page), then measure the black square")
    print("cut along the grey frame, keeping the white margin; mount flat on top, centred, the label's "
          "reading direction (the tag's x axis) forward (docs/deployment.md)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="odvs-sim", description="odvs-sim: the simulated world. run: the world process "
                                "(cameras and robot platforms over Zenoh; config: what it would use); demo: the "
                                "whole site on this machine; camera, record-video, tags: tools.")
    from runtime.options import add_version
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("camera", help="print a camera's pixel <-> floor map")
    c.add_argument("--height", type=float, default=1.8, help="the mirror's height above the floor, m (default 1.8)")
    c.add_argument("--xi", type=float, default=0.9, help="the unified model's mirror parameter xi (default 0.9)")
    c.add_argument("--g", type=float, default=328.64, help="the camera's focal scale g, px (default 328.64)")
    c.add_argument("--json", action="store_true", help="one JSON object on stdout")
    c.set_defaults(func=cmd_camera)
    from .demo import DEFAULT_WORLD
    r = sub.add_parser("run", help="the world process: cameras and robot platform over Zenoh")
    _add_run_options(r)
    r.set_defaults(func=cmd_run)
    cf = sub.add_parser("config", help="print the configuration `run` would use with these options, and where "
                        "each value comes from (default, file, environment, flag)")
    _add_run_options(cf)
    cf.add_argument("--json", action="store_true", help="one JSON object: config and sources")
    cf.set_defaults(func=cmd_config)
    d = sub.add_parser("demo", help="world, bridge and three agents as processes; goals across all views")
    d.add_argument("--goals", type=int, default=6, help="goals to reach (default 6)")
    # 2: the world keeps its clock on 2 cores (measured late frames per scale: docs/commands.md, odvs-sim demo)
    d.add_argument("--time-scale", type=float, default=2.0, help="simulated seconds per wall second (default 2)")
    d.add_argument("--listen-port", type=int, default=7447, help="the operator's Zenoh port on 127.0.0.1, the seed (default 7447)")
    d.add_argument("--world", default=str(DEFAULT_WORLD), help="world file (TOML; default the demo world, "
                   "simworld/worlds/demo.toml)")
    d.add_argument("--policy", help="the first agent's policy file (default docs/first_agent_best.npz)")
    d.add_argument("--out", default="out/demo", help="logs, state and summary.json go here (default out/demo)")
    d.add_argument("--discover-timeout", type=float, default=1500.0, help="simulated s for the agents to find gates (default 1500)")
    d.add_argument("--goal-timeout", type=float, default=300.0, help="simulated s per goal (default 300)")
    d.add_argument("--seed", type=int, default=0, help="random seed of the world and the agents (default 0)")
    d.add_argument("--json", action="store_true", help="one JSON summary on stdout")
    d.add_argument("--view", choices=("hub", "files", "off"), default="hub",
                   help="Rerun: a live hub plus one file per process (default), only the files, or nothing")
    d.add_argument("--rerun-port", type=int, default=9876, help="the hub's gRPC port (default 9876; the web viewer is on 9090, or on port + 1 for another port)")
    d.add_argument("--rerun-bind", default="127.0.0.1",
                   help="the hub's address (default 127.0.0.1); 0.0.0.0 to open the viewer from another machine")
    d.set_defaults(func=cmd_demo)
    v = sub.add_parser("record-video", help="render one camera's frames (the robot driving a circle) into a video file")
    v.add_argument("--world", default=str(DEFAULT_WORLD), help="world file (TOML; default the demo world)")
    v.add_argument("--camera", default="va1", help="the camera to record (default va1)")
    v.add_argument("--seconds", type=float, required=True, help="length of the video (simulated seconds)")
    v.add_argument("--out", required=True, metavar="PATH", help="the video file (.avi for the default MJPG); "
                   "the ground truth goes to PATH with the suffix .json")
    v.add_argument("--fps", type=float, default=10.0, help="frame rate (default 10)")
    v.add_argument("--centre-offset", type=_offset, default=(0.0, 0.0), metavar="DX,DY",
                   help="shift the image so the ring's centre moves by DX,DY px (default 0,0; negative: --centre-offset=-3,4)")
    v.add_argument("--fourcc", default="MJPG", help="codec (default MJPG; this OpenCV build has no H.264)")
    v.add_argument("--speed", type=float, default=0.4, help="the robot's speed on its circle, m/s (default 0.4)")
    v.add_argument("--seed", type=int, help="image noise seed (default the world's)")
    v.add_argument("--json", action="store_true", help="print a JSON summary")
    v.set_defaults(func=cmd_record_video)
    from .tags import DEFAULT_TAG_FAMILY, TAG_FAMILIES
    t = sub.add_parser("tags", help="write a printable sheet of robot tags (PNG at a stated dpi)")
    t.add_argument("--ids", type=_ids, required=True, help="tag ids, e.g. 400,401 or 400-403 (one per robot)")
    t.add_argument("--size-mm", type=float, required=True, help="side of each tag's black square, mm")
    t.add_argument("--out", required=True, metavar="PATH", help="the sheet, a .png file")
    t.add_argument("--family", default=DEFAULT_TAG_FAMILY, choices=list(TAG_FAMILIES), metavar="FAMILY",
                   help=f"tag family (default {DEFAULT_TAG_FAMILY}; known: {', '.join(TAG_FAMILIES)})")
    t.add_argument("--dpi", type=int, default=300, choices=(150, 300, 600), help="printer resolution (default 300)")
    t.add_argument("--json", action="store_true", help="one JSON object on stdout")
    t.set_defaults(func=cmd_tags)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as e:
        print(f"odvs-sim: error: {e}", file=sys.stderr)
        return 3
    except RuntimeError as e:
        text = str(e)
        if "already in use" in text and args.func is cmd_demo:  # the demo's processes take ports from --listen-port
            text = text.replace(" (--listen)", "") + " (the demo's seed port: --listen-port P)"
        print(f"odvs-sim: {text}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
