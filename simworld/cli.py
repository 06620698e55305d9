"""``odvs-sim``: the simulated world's command line.

    odvs-sim camera [--height M] [--xi XI] [--g PX] [--json]   the pixel <-> floor map of a camera

The world process (frames and robot over Zenoh) is not built yet: ``odvs-sim demo`` says so.
"""
from __future__ import annotations

import argparse
import json
import sys

from .camera import CameraConfig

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


def cmd_demo(args) -> int:
    print("odvs-sim demo: the live world process (cameras and robot over Zenoh) is not built yet; "
          "run `make demo` for the offline experiment.", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="odvs-sim", description="The simulated world.")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("camera", help="print a camera's pixel <-> floor map")
    c.add_argument("--height", type=float, default=1.8)
    c.add_argument("--xi", type=float, default=0.9)
    c.add_argument("--g", type=float, default=328.64)
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_camera)
    d = sub.add_parser("demo", help="the live demo (not built yet)")
    d.set_defaults(func=cmd_demo)
    args = p.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as e:
        print(f"odvs-sim: error: {e}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
