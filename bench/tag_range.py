"""How far out the robots' fiducial tags read on our cameras (simworld.tags, simworld.render).

Run:  python -m bench.tag_range [--camera va1] [--sizes 0.10,0.13,0.165] [--frames 40] [--band-px 20]
                                [--family apriltag_36h11] [--params tuned|default] [--seed 0] [--json]

For one camera of the demo world (simworld/worlds/demo.toml; va1 hangs at 1.8 m) and each tag size:

* the demo robot (radius 0.15 m) carries tag 0 of the family; its centre is put at a random image
  radius inside each band of ``--band-px`` px, from the tripod (blind floor radius + robot radius)
  to the rim (rim floor radius - robot radius: the whole robot in view), at a random azimuth, its
  heading cycling through 8 directions 45 degrees apart; ``--frames`` frames per band;
* each frame is rendered with the camera's own image noise (sigma 6 in the demo world), then
  ``cv2.aruco.ArucoDetector`` (the family's dictionary) searches the whole 640x480 frame, converted
  to grey, with the detector parameters ``--params`` (``tuned``: see ``detector_parameters``;
  ``default``: OpenCV's defaults);
* read: the right id is among the detections; wrong: another id is (a false read);
* errors against the ground truth projection (simworld.render.tag_corners_px, simworld.world.
  camera_view): corner error (px, mean of the 4 corners), centre error (px, the mean of the 4
  detected corners vs the projected robot centre), heading error (deg, the tag's x axis in the
  image, from corner 0 to 1 and 3 to 2, vs the projected robot heading);
* time: the detector's call on the full frame (grey conversion included), and the render call
  with the tag against the same pose without it;
* the colour detector the agent runs today (agent.perception, which looks for the red body and
  the green marker) on the same frames: the share of frames where it finds no robot, and its
  position error when it does (the tag covers the middle of the body and half the marker).

OpenCV runs on one thread (cv2.setNumThreads(1)): per-core figures. Timings on a shared machine
are noisy; read rates and errors are deterministic given the seed.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import time

import cv2
import numpy as np

from agent.perception import Detector
from simworld.render import Renderer, tag_corners_px
from simworld.tags import DEFAULT_TAG_FAMILY, TAG_FAMILIES, dictionary
from simworld.world import DEMO_WORLD, camera_view, load_world, to_world

SIZES = (0.10, 0.13, 0.165)
HEADINGS = 8
NOISE_NOTE = ("Timings are noisy (shared machine, CPU frequency scaling, other processes): "
              "repeat the run and compare medians. Read rates and errors are deterministic given the seed.")


def detector_parameters(kind: str = "tuned") -> "cv2.aruco.DetectorParameters":
    """The detector's parameters. ``tuned`` differs from OpenCV's defaults only where it measured
    better here (docs/tags.md shows both): the tag's cells are 1-2 px wide in our images, so each
    cell is resampled at 8 px rather than 4 when the tag is unwarped for decoding (more reads from
    mid-ring out), and the corners are refined on the tag's contour (centre and heading errors
    about half of the default's; sub-pixel refinement gave better corners but worse headings)."""
    p = cv2.aruco.DetectorParameters()
    if kind == "default":
        return p
    if kind != "tuned":
        raise ValueError(f"--params must be tuned or default, got {kind!r}")
    p.perspectiveRemovePixelPerCell = 8
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    return p


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _stats(xs, *qs):
    if not xs:
        return {}
    a = np.asarray(xs, float)
    out = {"n": int(a.size), "median": float(np.median(a)), "mean": float(a.mean()), "max": float(a.max())}
    for q in qs:
        out[f"p{q}"] = float(np.percentile(a, q))
    return out


def bands(pose, spec, band_px: float) -> list[tuple[float, float]]:
    """Bands of image radius (px) for the robot's centre, from the tripod to the rim."""
    cam = pose.camera
    r_lo = float(cam.image_radius(cam.blind_floor_radius_m + spec.radius_m))
    r_hi = float(cam.image_radius(cam.rim_floor_radius_m - spec.radius_m))
    edges = [r_lo]
    k = math.floor(r_lo / band_px) + 1
    while k * band_px < r_hi:
        edges.append(k * band_px)
        k += 1
    edges.append(r_hi)
    return list(zip(edges[:-1], edges[1:]))


def read_tags(detector, img):
    """(ids, corners) of every tag the detector reads in a BGR frame; corners (n, 4, 2) in the
    pixel convention of protocol.messages (OpenCV's pixel centres are integers: + 0.5)."""
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    corners, ids, _ = detector.detectMarkers(grey)
    if ids is None:
        return [], np.zeros((0, 4, 2))
    return [int(i) for i in ids.ravel()], np.asarray(corners, float).reshape(-1, 4, 2) + 0.5


def run(camera: str = "va1", sizes=SIZES, frames: int = 40, band_px: float = 20.0, family: str = DEFAULT_TAG_FAMILY,
        params: str = "tuned", seed: int = 0, tag_id: int = 0) -> dict:
    world = load_world(DEMO_WORLD)
    pose = world.camera(camera)
    base = dataclasses.replace(world.robots[0], tag_id=None)
    rend = Renderer(pose, world)
    detector = cv2.aruco.ArucoDetector(dictionary(family), detector_parameters(params))
    blob = Detector()
    cam = pose.camera
    rows = []
    render_plain_ms, render_tag_ms = [], []
    for size in sizes:
        spec = dataclasses.replace(base, tag_id=tag_id, tag_family=family, tag_size_m=float(size))
        rng = np.random.default_rng(seed)  # the same poses and noise for every size
        for lo, hi in bands(pose, spec, band_px):
            reads = wrong = 0
            corner_px, centre_px, heading_deg, detect_ms = [], [], [], []
            blob_lost, blob_px = 0, []
            for k in range(frames):
                r = rng.uniform(lo, hi)
                az = rng.uniform(-math.pi, math.pi)
                rho = float(cam.floor_radius(r))
                yaw_c = az + 2.0 * math.pi * (k % HEADINGS) / HEADINGS  # heading relative to the radius
                x, y, yaw = (float(t) for t in to_world(pose, rho * math.cos(az), rho * math.sin(az), yaw_c))
                state = rng.bit_generator.state
                t0 = time.perf_counter()
                img = rend.render([(spec, x, y, yaw)], rng)
                render_tag_ms.append((time.perf_counter() - t0) * 1e3)
                after = rng.bit_generator.state
                rng.bit_generator.state = state  # the same noise, the robot without its tag
                t0 = time.perf_counter()
                rend.render([(base, x, y, yaw)], rng)
                render_plain_ms.append((time.perf_counter() - t0) * 1e3)
                rng.bit_generator.state = after
                t0 = time.perf_counter()
                ids, corners = read_tags(detector, img)
                detect_ms.append((time.perf_counter() - t0) * 1e3)
                wrong += int(any(i != tag_id for i in ids))
                _, u, v, heading = camera_view(pose, x, y, yaw)
                blob.reset()  # no track: the whole ring is searched
                seen = blob.detect(img)
                if seen.seen:
                    blob_px.append(math.hypot(seen.u - u, seen.v - v))
                else:
                    blob_lost += 1
                if tag_id not in ids:
                    continue
                reads += 1
                got = corners[ids.index(tag_id)]
                truth = tag_corners_px(pose, spec, x, y, yaw)
                corner_px.append(float(np.mean(np.hypot(*(got - truth).T))))
                cu, cv_ = got.mean(axis=0)
                centre_px.append(math.hypot(cu - u, cv_ - v))
                ax = (got[1] - got[0]) + (got[2] - got[3])
                heading_deg.append(math.degrees(abs(_wrap(math.atan2(ax[1], ax[0]) - heading))))
            rows.append({"size_m": float(size), "r_lo_px": lo, "r_hi_px": hi,
                         "rho_lo_m": float(cam.floor_radius(lo)), "rho_hi_m": float(cam.floor_radius(hi)),
                         "frames": frames, "read_rate": reads / frames, "wrong_reads": wrong,
                         "corner_px": _stats(corner_px, 95), "centre_px": _stats(centre_px, 95),
                         "heading_deg": _stats(heading_deg, 95), "detect_ms": _stats(detect_ms, 95),
                         "colour_lost_rate": blob_lost / frames, "colour_px": _stats(blob_px, 95)})
    return {"camera": camera, "height_m": cam.height_m, "noise_sigma": pose.noise_sigma, "family": family,
            "tag_id": tag_id, "params": params, "sizes": [float(s) for s in sizes], "frames_per_band": frames,
            "band_px": band_px, "seed": seed, "robot_radius_m": base.radius_m, "world": DEMO_WORLD.name,
            "machine": {"python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__,
                        "cv2_threads": cv2.getNumThreads()},
            "rows": rows, "reach": reach(rows), "render_ms": {"with_tag": _stats(render_tag_ms, 95),
                                                              "without_tag": _stats(render_plain_ms, 95)},
            "note": NOISE_NOTE}


def reach(rows, rate: float = 0.9) -> dict:
    """Per size: the outer edge (px and m) of the bands, counted from the centre out without a gap,
    whose read rate is at least ``rate``; None when the innermost band reads less."""
    out = {}
    for size in sorted({r["size_m"] for r in rows}):
        edge = None
        for r in (r for r in rows if r["size_m"] == size):
            if r["read_rate"] < rate:
                break
            edge = r
        out[str(size)] = None if edge is None else {"r_px": edge["r_hi_px"], "rho_m": edge["rho_hi_m"], "rate": rate}
    return out


def _f(d, key, fmt="{:.2f}"):
    return fmt.format(d[key]) if d else "-"


def format_report(res: dict) -> str:
    m = res["machine"]
    out = [f"odvs tag range bench: {res['family']} tag {res['tag_id']} on the robot (radius {res['robot_radius_m']:g} m) "
           f"in {res['world']}, camera {res['camera']} at {res['height_m']:g} m, noise sigma {res['noise_sigma']:g}; "
           f"{res['frames_per_band']} frames per {res['band_px']:g} px band, detector parameters {res['params']}, "
           f"seed {res['seed']}",
           f"Python {m['python']}, numpy {m['numpy']}, OpenCV {m['opencv']} ({m['cv2_threads']} thread)",
           res["note"], ""]
    hdr = (f"{'size m':>6} | {'r px':>9} {'rho m':>11} | {'read %':>6} {'wrong':>5} | {'corner px med':>13} {'p95':>5} | "
           f"{'centre px med':>13} {'p95':>5} | {'head deg med':>12} {'p95':>5} | {'detect ms med':>13} {'p95':>5} | "
           f"{'colour lost %':>13} {'px med':>6}")
    out.append(hdr)
    out.append("-" * len(hdr))
    last = None
    for r in res["rows"]:
        if last is not None and r["size_m"] != last:
            out.append("")
        last = r["size_m"]
        c, e, h, t = r["corner_px"], r["centre_px"], r["heading_deg"], r["detect_ms"]
        out.append(f"{r['size_m']:>6.3f} | {r['r_lo_px']:>4.0f}-{r['r_hi_px']:<4.0f} {r['rho_lo_m']:>5.2f}-{r['rho_hi_m']:<5.2f} | "
                   f"{100 * r['read_rate']:>6.0f} {r['wrong_reads']:>5} | {_f(c, 'median'):>13} {_f(c, 'p95'):>5} | "
                   f"{_f(e, 'median'):>13} {_f(e, 'p95'):>5} | {_f(h, 'median', '{:.1f}'):>12} {_f(h, 'p95', '{:.1f}'):>5} | "
                   f"{_f(t, 'median'):>13} {_f(t, 'p95'):>5} | {100 * r['colour_lost_rate']:>13.0f} "
                   f"{_f(r['colour_px'], 'median', '{:.1f}'):>6}")
    out.append("")
    for size, edge in res["reach"].items():
        if edge is None:
            out.append(f"size {float(size):.3f} m: the innermost band reads less than 90%")
        else:
            out.append(f"size {float(size):.3f} m: reads in >= 90% of frames from the tripod out to r = {edge['r_px']:.0f} px "
                       f"(rho = {edge['rho_m']:.2f} m)")
    out.append("colour: the agent's colour detector (agent.perception) on the same frames: frames without a sighting, "
               "and its position error vs the robot's centre")
    rw, rp = res["render_ms"]["with_tag"], res["render_ms"]["without_tag"]
    out.append(f"render (noise included): with the tag {rw['median']:.3f} ms median ({rw['p95']:.3f} p95), the same "
               f"pose without it {rp['median']:.3f} ms ({rp['p95']:.3f} p95): +{rw['median'] - rp['median']:.3f} ms per "
               f"tagged robot in view")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.tag_range", description=__doc__.split("\n\n")[0])
    ap.add_argument("--camera", default="va1", help="camera of the demo world (default va1, 1.8 m)")
    ap.add_argument("--sizes", default=",".join(f"{s:g}" for s in SIZES),
                    help=f"tag sizes (black square, m), comma-separated (default {','.join(f'{s:g}' for s in SIZES)})")
    ap.add_argument("--frames", type=int, default=40, help="frames per band and size (default 40)")
    ap.add_argument("--band-px", type=float, default=20.0, help="width of an image-radius band, px (default 20)")
    ap.add_argument("--family", default=DEFAULT_TAG_FAMILY, choices=list(TAG_FAMILIES), metavar="FAMILY",
                    help=f"tag family (default {DEFAULT_TAG_FAMILY})")
    ap.add_argument("--params", choices=("tuned", "default"), default="tuned",
                    help="detector parameters: tuned (default) or OpenCV's defaults")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    a = ap.parse_args(argv)
    try:
        sizes = [float(s) for s in a.sizes.split(",")]
    except ValueError:
        ap.error(f"--sizes: expected numbers, got {a.sizes!r}")
    if a.frames < 1 or a.band_px <= 0:
        ap.error("--frames must be >= 1 and --band-px > 0")
    cv2.setNumThreads(1)  # per-core figures, and a fair neighbour on a shared machine
    t0 = time.perf_counter()
    try:
        res = run(camera=a.camera, sizes=sizes, frames=a.frames, band_px=a.band_px, family=a.family,
                  params=a.params, seed=a.seed)
    except (KeyError, ValueError) as exc:
        print(f"bench.tag_range: {exc}", file=sys.stderr)
        return 3
    res["wall_s"] = time.perf_counter() - t0
    if a.json:
        print(json.dumps(res))
    else:
        print(format_report(res))
        print(f"\n(bench wall time {res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
