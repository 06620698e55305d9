"""Accuracy and cost of the robot detector (agent.perception) on synthetic frames (simworld.render).

Run:  python -m bench.detector [--frames N] [--seed S] [--json]

For each camera of the demo world (simworld/worlds/demo.toml: 1.8, 2.0 and 2.4 m) and each image
noise sigma in 0, 6, 20, 40 grey levels, N random robot poses (default 200):

* pose: uniform over the *image area* of the ring band where the whole robot is visible (centre
  between tripod + robot radius and rim - robot radius on the floor), random heading. Uniform in
  the image, because that is how the agent's states are spread (SPEC section 3, testing);
* frame A is rendered and searched by a detector without a track: the whole ring is searched, once
  as deployed (coarse to fine: half resolution, then a full-resolution window) and once at full
  resolution (``DetectorConfig(coarse_search=False)``), for the cost comparison;
* the robot then moves as in one 10 fps frame at top speed (up to 5 cm, up to +-6 deg) and frame B is
  searched by the same detector, now tracking (window first, full search only if the window fails);
* position error: detector (u, v) vs the ground-truth projection of the robot's centre
  (simworld.world.camera_view); heading error: vs the projected heading. A and B pooled;
* radial bias: the mean signed error along the image radius (+ = outwards);
* "lost": frames where the robot is in view but not found.

Also: the rim band (robot centre within one robot radius inside the rim: part of the body is cut
off by the ring's edge), frames with no robot (false sightings), JPEG (quality of the camera,
default 85) encode + decode cost, frame size and the detector's error on decoded JPEG frames.
Render and detect are timed per call (perf_counter). OpenCV runs on one thread here
(cv2.setNumThreads(1)): the figures are per core. Timings on a shared machine are noisy.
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

from agent.perception import Detector, DetectorConfig, image_of
from simworld.render import Renderer, frame_message
from simworld.world import DEMO_WORLD, camera_view, load_world, to_world

SIGMAS = (0.0, 6.0, 20.0, 40.0)
NOISE_NOTE = ("Timings are noisy (shared machine, CPU frequency scaling, other processes): "
              "repeat the run and compare medians.")


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _sample_pose(pose, spec, rng, band: str = "full"):
    """A world pose whose image position is uniform in area over the chosen ring band."""
    cam = pose.camera
    if band == "full":
        rho_lo = cam.blind_floor_radius_m + spec.radius_m
        rho_hi = cam.rim_floor_radius_m - spec.radius_m
    else:  # "rim": the body crosses the ring's edge
        rho_lo = cam.rim_floor_radius_m - spec.radius_m
        rho_hi = cam.rim_floor_radius_m - 0.02
    r_lo, r_hi = float(cam.image_radius(rho_lo)), float(cam.image_radius(rho_hi))
    r = math.sqrt(rng.uniform(r_lo ** 2, r_hi ** 2))
    az = rng.uniform(-math.pi, math.pi)
    rho = float(cam.floor_radius(r))
    x, y, yaw = to_world(pose, rho * math.cos(az), rho * math.sin(az), rng.uniform(-math.pi, math.pi))
    return float(x), float(y), float(yaw)


def _errors(pose, x, y, yaw, s):
    vis, u, v, heading = camera_view(pose, x, y, yaw)
    du, dv = s.u - u, s.v - v
    cx, cy = pose.camera.cx, pose.camera.cy
    rr = math.hypot(u - cx, v - cy)
    radial = (du * (u - cx) + dv * (v - cy)) / rr if rr > 0 else 0.0
    return math.hypot(du, dv), math.degrees(abs(_wrap(s.heading - heading))), radial


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - t0) * 1e3


def _stats(xs, *qs):
    if not xs:
        return {}
    a = np.asarray(xs, float)
    out = {"n": int(a.size), "median": float(np.median(a)), "mean": float(a.mean()), "max": float(a.max())}
    for q in qs:
        out[f"p{q}"] = float(np.percentile(a, q))
    return out


def run(frames: int = 200, seed: int = 0) -> dict:
    world = load_world(DEMO_WORLD)
    spec = world.robots[0]
    rng = np.random.default_rng(seed)
    rows = []
    render_ms, jpeg_enc_ms, jpeg_dec_ms, jpeg_bytes = [], {}, {}, {}
    for pose0 in world.cameras:
        for sigma in SIGMAS:
            pose = dataclasses.replace(pose0, noise_sigma=sigma)
            rend = Renderer(pose, world)
            det, det_fullres = Detector(), Detector(DetectorConfig(coarse_search=False))
            pos, head, radial, full_ms, fullres_ms, win_ms, conf = [], [], [], [], [], [], []
            lost = window_hits = 0
            jpos, jhead, jlost = [], [], 0
            enc_ms, dec_ms, sizes = [], [], []
            for _ in range(frames):
                x, y, yaw = _sample_pose(pose, spec, rng)
                img, ms = _timed(rend.render, [(spec, x, y, yaw)], rng)
                render_ms.append(ms)
                det.reset()  # no track: the whole ring is searched
                s, ms = _timed(det.detect, img)
                full_ms.append(ms)
                det_fullres.reset()
                _, ms = _timed(det_fullres.detect, img)
                fullres_ms.append(ms)
                if s.seen:
                    e, h, rad = _errors(pose, x, y, yaw, s)
                    pos.append(e), head.append(h), radial.append(rad), conf.append(s.confidence)
                else:
                    lost += 1
                # one frame later: at most 0.5 m/s and 60 deg/s at 10 fps
                step = rng.uniform(0.0, 0.05)
                x2, y2 = x + step * math.cos(yaw), y + step * math.sin(yaw)
                yaw2 = _wrap(yaw + rng.uniform(-0.105, 0.105))
                img2 = rend.render([(spec, x2, y2, yaw2)], rng)
                tracking = det.tracking
                s2, ms = _timed(det.detect, img2)
                if camera_view(pose, x2, y2, yaw2)[0]:
                    if s2.seen:
                        e, h, rad = _errors(pose, x2, y2, yaw2, s2)
                        pos.append(e), head.append(h), radial.append(rad), conf.append(s2.confidence)
                    else:
                        lost += 1
                    if tracking:
                        win_ms.append(ms)
                        window_hits += int(s2.seen and not s2.full_search)
                # JPEG round trip of frame A, and the detector on what comes out
                msg, ms_enc = _timed(frame_message, pose.id, 0, 0.0, img, "jpeg", pose.jpeg_quality)
                dec, ms_dec = _timed(image_of, msg)
                enc_ms.append(ms_enc), dec_ms.append(ms_dec), sizes.append(len(msg.data))
                det.reset()
                sj = det.detect(dec)
                if sj.seen:
                    e, h, _ = _errors(pose, x, y, yaw, sj)
                    jpos.append(e), jhead.append(h)
                else:
                    jlost += 1
            n_in_view = len(pos) + lost
            rows.append({
                "camera": pose.id, "height_m": pose.camera.height_m, "sigma": sigma, "frames": n_in_view,
                "pos_px": _stats(pos, 95), "heading_deg": _stats(head, 95), "radial_bias_px": float(np.mean(radial)),
                "lost_rate": lost / max(1, n_in_view), "confidence": _stats(conf, 5),
                "full_ms": _stats(full_ms, 95), "fullres_ms": _stats(fullres_ms, 95), "window_ms": _stats(win_ms, 95),
                "window_hit_rate": window_hits / max(1, len(win_ms)),
                "jpeg": {"pos_px": _stats(jpos, 95), "heading_deg": _stats(jhead, 95), "lost_rate": jlost / frames,
                         "encode_ms": _stats(enc_ms, 95), "decode_ms": _stats(dec_ms, 95),
                         "bytes": _stats(sizes, 95)},
            })
            jpeg_enc_ms[sigma] = jpeg_enc_ms.get(sigma, []) + enc_ms
            jpeg_dec_ms[sigma] = jpeg_dec_ms.get(sigma, []) + dec_ms
            jpeg_bytes[sigma] = jpeg_bytes.get(sigma, []) + sizes

    # The rim band (body partly outside the ring) and empty frames, at the demo's noise (6).
    rim, empty = [], []
    n_side = max(20, frames // 2)
    for pose0 in world.cameras:
        pose = dataclasses.replace(pose0, noise_sigma=6.0)
        rend = Renderer(pose, world)
        det = Detector()
        pos, head, radial, lost = [], [], [], 0
        for _ in range(n_side):
            x, y, yaw = _sample_pose(pose, spec, rng, band="rim")
            det.reset()
            s = det.detect(rend.render([(spec, x, y, yaw)], rng))
            if s.seen:
                e, h, rad = _errors(pose, x, y, yaw, s)
                pos.append(e), head.append(h), radial.append(rad)
            else:
                lost += 1
        rim.append({"camera": pose.id, "frames": n_side, "pos_px": _stats(pos, 95), "heading_deg": _stats(head, 95),
                    "radial_bias_px": float(np.mean(radial)) if radial else 0.0, "lost_rate": lost / n_side})
    for sigma in SIGMAS:
        pose = dataclasses.replace(world.cameras[0], noise_sigma=sigma)
        rend = Renderer(pose, world)
        false = 0
        false_conf = 0.0
        ms_list = []
        det = Detector()
        for _ in range(n_side):
            img = rend.render([], rng)
            det.reset()
            s, ms = _timed(det.detect, img)
            ms_list.append(ms)
            false += int(s.seen)
            false_conf = max(false_conf, s.confidence)
        empty.append({"sigma": sigma, "frames": n_side, "false_sightings": false, "max_confidence": false_conf,
                      "full_ms": _stats(ms_list, 95)})

    return {
        "frames_per_cell": frames, "seed": seed, "world": str(DEMO_WORLD.name),
        "machine": {"python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__,
                    "cv2_threads": cv2.getNumThreads()},
        "rows": rows, "rim": rim, "empty": empty,
        "render_ms": _stats(render_ms, 95),
        "jpeg_by_sigma": {str(s): {"encode_ms": _stats(jpeg_enc_ms[s], 95), "decode_ms": _stats(jpeg_dec_ms[s], 95),
                                   "bytes": _stats(jpeg_bytes[s], 95)} for s in SIGMAS},
        "bgr8_bytes": 640 * 480 * 3,
        "note": NOISE_NOTE,
    }


def _f(x, fmt="{:.2f}"):
    return fmt.format(x) if x is not None else "-"


def format_report(res: dict) -> str:
    m = res["machine"]
    out = [f"odvs detector bench: agent.perception on simworld.render frames of {res['world']}, "
           f"{res['frames_per_cell']} poses per camera and noise level (seed {res['seed']})",
           f"Python {m['python']}, numpy {m['numpy']}, OpenCV {m['opencv']} ({m['cv2_threads']} thread)",
           res["note"], ""]
    out.append("accuracy and cost per camera and noise sigma (whole robot in view; frames A (full search) and "
               "B (tracking) pooled)")
    hdr = (f"{'camera':<6} {'h m':>4} {'sigma':>5} {'n':>4} | {'pos px med':>10} {'p95':>5} {'max':>5} "
           f"{'rad.bias':>8} | {'head deg med':>12} {'p95':>5} {'max':>5} | {'lost %':>6} | "
           f"{'full ms med':>11} {'p95':>5} | {'full-res':>8} | {'window ms med':>13} {'p95':>5} {'hit %':>5} | "
           f"{'full/win':>8} {'full-res/win':>12}")
    out.append(hdr)
    out.append("-" * len(hdr))
    for r in res["rows"]:
        p, h, f, fr, w = r["pos_px"], r["heading_deg"], r["full_ms"], r["fullres_ms"], r["window_ms"]
        out.append(f"{r['camera']:<6} {r['height_m']:>4.1f} {r['sigma']:>5.0f} {r['frames']:>4} | "
                   f"{p['median']:>10.2f} {p['p95']:>5.2f} {p['max']:>5.2f} {r['radial_bias_px']:>+8.2f} | "
                   f"{h['median']:>12.1f} {h['p95']:>5.1f} {h['max']:>5.1f} | {100 * r['lost_rate']:>6.1f} | "
                   f"{f['median']:>11.2f} {f['p95']:>5.2f} | {fr['median']:>8.2f} | {w['median']:>13.3f} {w['p95']:>5.3f} "
                   f"{100 * r['window_hit_rate']:>5.1f} | {f['median'] / w['median']:>7.1f}x "
                   f"{fr['median'] / w['median']:>11.1f}x")
    out.append("  full: the default whole-ring search (half resolution, then a full-resolution window); "
               "full-res: the same at full resolution")
    out.append("  (DetectorConfig(coarse_search=False)); window: tracking, the frame after a sighting; hit %: "
               "found in the window without a full search")
    out.append("")
    out.append("summary over the three cameras, per noise sigma")
    hdr = (f"{'sigma':>5} | {'pos px med':>10} {'p95':>5} {'max':>5} | {'head deg med':>12} {'p95':>5} | "
           f"{'lost %':>6} | {'conf med':>8} {'p5':>4} | {'full ms med':>11} | {'full-res':>8} | {'window ms med':>13} | "
           f"{'full/win':>8} {'full-res/win':>12}")
    out.append(hdr)
    out.append("-" * len(hdr))
    for sigma in sorted({r["sigma"] for r in res["rows"]}):
        rs = [r for r in res["rows"] if r["sigma"] == sigma]
        pos_med = np.median([r["pos_px"]["median"] for r in rs])
        pos_p95 = max(r["pos_px"]["p95"] for r in rs)
        pos_max = max(r["pos_px"]["max"] for r in rs)
        h_med = np.median([r["heading_deg"]["median"] for r in rs])
        h_p95 = max(r["heading_deg"]["p95"] for r in rs)
        lost = np.mean([r["lost_rate"] for r in rs])
        c_med = np.median([r["confidence"]["median"] for r in rs])
        c_p5 = min(r["confidence"]["p5"] for r in rs)
        fm = np.median([r["full_ms"]["median"] for r in rs])
        frm = np.median([r["fullres_ms"]["median"] for r in rs])
        wm = np.median([r["window_ms"]["median"] for r in rs])
        out.append(f"{sigma:>5.0f} | {pos_med:>10.2f} {pos_p95:>5.2f} {pos_max:>5.2f} | {h_med:>12.1f} {h_p95:>5.1f} | "
                   f"{100 * lost:>6.1f} | {c_med:>8.2f} {c_p5:>4.2f} | {fm:>11.2f} | {frm:>8.2f} | {wm:>13.3f} | {fm / wm:>7.1f}x {frm / wm:>11.1f}x")
    out.append("  (medians: median of the per-camera medians; p95 and max: the worst camera)")
    out.append("")
    out.append("rim band (sigma 6; robot centre within one radius of the rim, part of the body cut off)")
    for r in res["rim"]:
        p, h = r["pos_px"], r["heading_deg"]
        out.append(f"  {r['camera']}: {r['frames']} frames, lost {100 * r['lost_rate']:.1f}%, position "
                   f"{_f(p.get('median'))} px median, {_f(p.get('p95'))} p95, {_f(p.get('max'))} max, radial bias "
                   f"{r['radial_bias_px']:+.2f} px; heading {_f(h.get('median'), '{:.1f}')} deg median, "
                   f"{_f(h.get('p95'), '{:.1f}')} p95")
    out.append("")
    out.append("frames without a robot (va1)")
    for e in res["empty"]:
        out.append(f"  sigma {e['sigma']:>2.0f}: {e['false_sightings']} false sightings in {e['frames']} frames "
                   f"(max confidence {e['max_confidence']:.2f}); "
                   f"full search {e['full_ms']['median']:.2f} ms median")
    out.append("")
    rm = res["render_ms"]
    out.append(f"render (simworld.render, one robot, noise included): {rm['median']:.2f} ms median, "
               f"{rm['p95']:.2f} ms p95 ({rm['n']} frames)")
    out.append(f"frame size: bgr8 {res['bgr8_bytes']:,} bytes; JPEG (quality 85) by noise sigma:")
    for s, j in res["jpeg_by_sigma"].items():
        out.append(f"  sigma {float(s):>2.0f}: {j['bytes']['median']:>9,.0f} bytes median "
                   f"({res['bgr8_bytes'] / j['bytes']['median']:.0f}x smaller), encode {j['encode_ms']['median']:.2f} ms, "
                   f"decode {j['decode_ms']['median']:.2f} ms median (p95 {j['encode_ms']['p95']:.2f} / "
                   f"{j['decode_ms']['p95']:.2f})")
    out.append("detector on decoded JPEG frames (full search):")
    out.append(f"  {'camera':<6} {'sigma':>5} | {'pos px med':>10} {'p95':>5} {'max':>5} | {'head deg med':>12} "
               f"{'p95':>5} | {'lost %':>6}")
    for r in res["rows"]:
        j = r["jpeg"]
        p, h = j["pos_px"], j["heading_deg"]
        out.append(f"  {r['camera']:<6} {r['sigma']:>5.0f} | {_f(p.get('median')):>10} {_f(p.get('p95')):>5} "
                   f"{_f(p.get('max')):>5} | {_f(h.get('median'), '{:.1f}'):>12} {_f(h.get('p95'), '{:.1f}'):>5} | "
                   f"{100 * j['lost_rate']:>6.1f}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.detector", description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=200, help="robot poses per camera and noise level (default 200)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    a = ap.parse_args(argv)
    if a.frames < 1:
        ap.error("--frames must be >= 1")
    cv2.setNumThreads(1)  # per-core figures, and a fair neighbour on a shared machine
    t0 = time.perf_counter()
    res = run(frames=a.frames, seed=a.seed)
    res["wall_s"] = time.perf_counter() - t0
    if a.json:
        print(json.dumps(res))
    else:
        print(format_report(res))
        print(f"\n(bench wall time {res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
