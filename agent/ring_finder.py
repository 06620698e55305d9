"""Find the mirror ring of an omnidirectional image in the image itself: its centre and outer radius.

A catadioptric camera sees the floor through a ring: inside the mirror's outer rim the image is
bright (the floor), outside it dark (the camera's housing, the unlit background). A real camera's
ring is never exactly centred on the image, so an agent that computes its state by image radius
(SPEC section 2: zones by radius from the ring's centre) must measure where its ring is.

Method (``find_ring``), on one BGR or grey uint8 image:

1. coarse: the grey image, slightly blurred, thresholded with Otsu's method (the dark outside vs the
   bright floor); the largest bright connected region (opened to cut noise specks) is the mirror
   disc, its outer contour (holes - the self-reflection disc, dark objects - do not matter) the
   rim. Contour points on the image's border are not rim points (a ring larger than the image is
   cut there). An algebraic circle fit (Kasa) of the remaining points gives a first circle.
2. fine: ``rays`` rays from that centre; along each, the grey profile across the first circle
   (+-``search_px``, bilinear samples every 0.25 px); the rim point is the steepest bright-to-dark
   step, to a fraction of a pixel (parabola through the derivative's peak). Rays that leave the
   image or whose step is weak (less than ``min_contrast`` of the inside-outside contrast) are
   dropped.
3. fit: a geometric least-squares circle (Gauss-Newton on the radial residuals) of the rim points,
   with outlier rejection (points beyond 3 robust standard deviations, at least ``min_outlier_px``,
   are dropped and the circle refitted, a few rounds).

``find_ring_frames`` does it on several frames and takes the median of the estimates (noise and a
robot crossing the rim average out); its spread is part of the quality.

Quality (``Ring``): ``rms_px`` (RMS residual of the inlier rim points), ``coverage`` (the fraction
of 5-degree sectors of the rim that hold inliers), ``inliers`` / ``points``, ``contrast`` (grey
levels between inside and outside) and, over frames, ``spread_px`` (the largest distance of a
frame's centre from the median). A result below ``min_coverage`` or above ``max_rms_px`` is not a
ring: ``RingNotFound`` (a ValueError) says what was seen.

Measured (one frame each, 120 rendered 640x480 frames of the demo's three cameras, rings shifted by
uniform random offsets within +-12 px, the robot anywhere up to the rim): centre error median
0.03 px, max 0.08 px; radius 0.2 .. 0.5 px inside the drawn rim (r = 240 px), alike for image noise
sigma 6 and 30 and after JPEG at quality 60. About 5 ms per frame. tests/test_ring_finder.py holds
it to 1 px (centre) and 2 px (radius).

Pure functions on numpy arrays; depends on numpy and cv2 only (a deployed agent has no simulator).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Ring", "RingNotFound", "find_ring", "find_ring_frames", "fit_circle"]

# Defaults [ours]; each is a keyword argument of find_ring.
RAYS = 360  # rays of the fine search
SEARCH_PX = 12.0  # the fine search spans +- this around the coarse circle
MIN_CONTRAST = 0.25  # a ray's step must be at least this fraction of the global inside-outside contrast
MIN_RADIUS_PX = 40.0  # a smaller bright disc is not a mirror ring
MIN_COVERAGE = 0.5  # at least half of the rim must be seen
MAX_RMS_PX = 1.5  # the rim points of a circular rim lie this close to the fitted circle
MIN_OUTLIER_PX = 0.75  # a point closer than this to the circle is never an outlier
BLUR_SIGMA = 1.0  # Gaussian blur before measuring (noise)
SECTORS = 72  # coverage is counted in sectors of 5 degrees


class RingNotFound(ValueError):
    """No mirror ring in the image(s); the message says what was seen."""


@dataclass(frozen=True)
class Ring:
    """The mirror ring's outer rim in pixel coordinates (origin at the top-left corner of the image,
    protocol.messages' convention: pixel (row i, column j) has its centre at (j + 0.5, i + 0.5))."""

    cx: float
    cy: float
    r: float
    rms_px: float  # RMS radial residual of the inlier rim points
    coverage: float  # fraction of the rim's 5-degree sectors holding inlier points, in [0, 1]
    inliers: int
    points: int  # rim points measured (before outlier rejection)
    contrast: float  # grey levels between the floor inside the rim and the dark outside
    frames: int = 1  # frames the estimate is the median of
    spread_px: float = 0.0  # largest distance of one frame's centre from the median (0 for one frame)

    def describe(self) -> str:
        return (f"ring found at ({self.cx:.1f}, {self.cy:.1f}) r={self.r:.1f} px from {self.frames} frame"
                f"{'s' if self.frames != 1 else ''} (rms {self.rms_px:.2f} px, rim coverage {100 * self.coverage:.0f}%, "
                f"spread {self.spread_px:.2f} px, contrast {self.contrast:.0f})")


def _grey(img: np.ndarray) -> np.ndarray:
    if not isinstance(img, np.ndarray):
        raise ValueError(f"find_ring: expected a numpy array, got {type(img).__name__}")
    if img.dtype != np.uint8:
        raise ValueError(f"find_ring: expected dtype uint8, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
    if img.ndim == 2:
        return np.ascontiguousarray(img)
    raise ValueError(f"find_ring: expected an (H, W, 3) BGR or (H, W) grey image, got shape {img.shape}")


def fit_circle(x: np.ndarray, y: np.ndarray, iterations: int = 10) -> tuple[float, float, float]:
    """Least-squares circle (cx, cy, r) through points (x, y): an algebraic (Kasa) start refined by
    Gauss-Newton on the geometric residuals |p - c| - r. Needs at least 3 points not on a line."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if x.size < 3:
        raise RingNotFound(f"fit_circle: need at least 3 points, got {x.size}")
    mx, my = x.mean(), y.mean()
    u, v = x - mx, y - my  # centred: better conditioned
    sv = np.linalg.svd(np.column_stack([u, v]), compute_uv=False)
    if not sv[0] > 0 or sv[-1] < 1e-6 * sv[0]:
        raise RingNotFound(f"fit_circle: the {x.size} points lie on a line (or one point): no circle")
    a = np.column_stack([u, v, np.ones_like(u)])
    b = u * u + v * v
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    cx, cy = sol[0] / 2.0, sol[1] / 2.0
    r = math.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0))
    for _ in range(iterations):
        dx, dy = u - cx, v - cy
        d = np.hypot(dx, dy)
        d = np.where(d < 1e-9, 1e-9, d)
        res = d - r
        jac = np.column_stack([-dx / d, -dy / d, -np.ones_like(d)])
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        if float(np.abs(step).max()) < 1e-6:
            break
    if not all(math.isfinite(t) for t in (cx, cy, r)):
        raise RingNotFound("fit_circle: the points do not determine a circle")
    return float(cx + mx), float(cy + my), abs(float(r))


def _coarse(grey: np.ndarray, blurred: np.ndarray, min_radius_px: float):
    """(cx, cy, r, threshold, inside level, outside level) from the largest bright region's outline."""
    h, w = grey.shape
    thr, bright = cv2.threshold(blurred, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    n_bright = int(np.count_nonzero(bright))
    if n_bright == 0 or n_bright == bright.size:
        raise RingNotFound(f"no mirror ring: the image is uniform (grey level {float(blurred.mean()):.0f}); is the "
                           f"lens covered, the image black or overexposed, or the mirror out of view?")
    inside = float(np.median(blurred[bright > 0]))
    outside = float(np.median(blurred[bright == 0]))
    contrast = inside - outside
    if contrast < 20:
        raise RingNotFound(f"no mirror ring: the image has no bright disc on a dark background (inside/outside "
                           f"grey levels {inside:.0f}/{outside:.0f}); is the lens covered, the image black or "
                           f"overexposed, or the mirror out of view?")
    bright = cv2.morphologyEx(bright, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(bright, connectivity=8)
    if n <= 1:
        raise RingNotFound("no mirror ring: no bright region in the image")
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = int(stats[k, cv2.CC_STAT_AREA])
    if area < math.pi * min_radius_px ** 2 * 0.5:
        raise RingNotFound(f"no mirror ring: the largest bright region has {area} px, a ring of radius "
                           f">= {min_radius_px:.0f} px has more than {math.pi * min_radius_px ** 2:.0f}")
    mask = (labels == k).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    keep = (pts[:, 0] > 1) & (pts[:, 0] < w - 2) & (pts[:, 1] > 1) & (pts[:, 1] < h - 2)
    pts = pts[keep]
    if len(pts) < 20:
        raise RingNotFound(f"no mirror ring: the bright region's outline lies on the image border ({len(pts)} "
                           f"points inside it); is the mirror larger than the image, or the image all bright?")
    try:
        cx, cy, r = fit_circle(pts[:, 0] + 0.5, pts[:, 1] + 0.5)  # contour pixels: centres at +0.5
    except RingNotFound as exc:
        raise RingNotFound(f"no mirror ring: the bright region's outline is not a circle ({exc})") from None
    if r < min_radius_px:
        raise RingNotFound(f"no mirror ring: the bright region is a circle of only {r:.0f} px")
    return cx, cy, r, float(thr), inside, outside


def find_ring(img: np.ndarray, *, rays: int = RAYS, search_px: float = SEARCH_PX, min_contrast: float = MIN_CONTRAST,
              min_radius_px: float = MIN_RADIUS_PX, min_coverage: float = MIN_COVERAGE, max_rms_px: float = MAX_RMS_PX,
              min_outlier_px: float = MIN_OUTLIER_PX, blur_sigma: float = BLUR_SIGMA) -> Ring:
    """The mirror ring of one image (BGR or grey uint8). Raises RingNotFound (a ValueError) when the
    image shows none (no bright disc on a dark background, too little of a rim, not circular)."""
    grey = _grey(img)
    h, w = grey.shape
    blurred = cv2.GaussianBlur(grey, (0, 0), blur_sigma) if blur_sigma > 0 else grey
    cx0, cy0, r0, _, inside, outside = _coarse(grey, blurred, min_radius_px)
    contrast = inside - outside

    # Fine: a profile across the coarse rim along each ray.
    az = np.linspace(0.0, 2.0 * math.pi, rays, endpoint=False)
    step = 0.25
    offs = np.arange(-search_px, search_px + step / 2, step)
    rr = r0 + offs  # (m,)
    # pixel-centre convention: image coordinate (u, v) is array position (u - 0.5, v - 0.5)
    xs = (cx0 + np.cos(az)[:, None] * rr[None, :] - 0.5).astype(np.float32)
    ys = (cy0 + np.sin(az)[:, None] * rr[None, :] - 0.5).astype(np.float32)
    inimg = ((xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)).all(axis=1)
    prof = cv2.remap(blurred.astype(np.float32), xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    deriv = np.diff(prof, axis=1)  # between samples j and j+1: at offset offs[j] + step / 2
    neg = -deriv
    j = np.argmax(neg, axis=1)
    jj = np.clip(j, 1, neg.shape[1] - 2)
    rows = np.arange(rays)
    y0, y1, y2 = neg[rows, jj - 1], neg[rows, jj], neg[rows, jj + 1]
    den = y0 - 2.0 * y1 + y2
    frac = np.where(np.abs(den) > 1e-9, 0.5 * (y0 - y2) / np.where(np.abs(den) > 1e-9, den, 1.0), 0.0)
    frac = np.clip(frac, -0.5, 0.5)
    edge_r = rr[jj] + step / 2 + frac * step
    # the step across the edge: inside level (first quarter of the profile) minus outside (last quarter)
    q = max(1, prof.shape[1] // 4)
    drop = np.median(prof[:, :q], axis=1) - np.median(prof[:, -q:], axis=1)
    ok = inimg & (j > 0) & (j < neg.shape[1] - 1) & (drop >= min_contrast * contrast)
    ok &= neg[rows, j] > 0
    ex = cx0 + np.cos(az) * edge_r
    ey = cy0 + np.sin(az) * edge_r
    ex, ey, eaz = ex[ok], ey[ok], az[ok]
    points = int(ex.size)
    if points < max(10, int(0.1 * rays)):
        raise RingNotFound(f"no mirror ring: only {points} of {rays} rays cross a bright-to-dark rim near the "
                           f"circle ({cx0:.0f}, {cy0:.0f}) r={r0:.0f} px")

    # Fit with outlier rejection.
    keep = np.ones(points, bool)
    try:
        cx, cy, r = fit_circle(ex, ey)
        for _ in range(5):
            res = np.hypot(ex - cx, ey - cy) - r
            mad = float(np.median(np.abs(res[keep] - np.median(res[keep]))))
            lim = max(3.0 * 1.4826 * mad, min_outlier_px)
            new = np.abs(res) <= lim
            if new.sum() < 10 or np.array_equal(new, keep):
                break
            keep = new
            cx, cy, r = fit_circle(ex[keep], ey[keep])
    except RingNotFound as exc:
        raise RingNotFound(f"no mirror ring: the rim points are not on a circle ({exc})") from None
    res = np.hypot(ex[keep] - cx, ey[keep] - cy) - r
    rms = float(np.sqrt(np.mean(res ** 2)))
    sectors = np.unique(np.floor(np.mod(eaz[keep], 2 * math.pi) / (2 * math.pi) * SECTORS).astype(int))
    coverage = float(len(sectors)) / SECTORS
    ring = Ring(cx, cy, r, rms, coverage, int(keep.sum()), points, float(contrast))
    if coverage < min_coverage:
        raise RingNotFound(f"no mirror ring: a rim is seen on only {100 * coverage:.0f}% of the circle "
                           f"({cx:.0f}, {cy:.0f}) r={r:.0f} px (need {100 * min_coverage:.0f}%)")
    if rms > max_rms_px:
        raise RingNotFound(f"no mirror ring: the bright region's edge is not a circle (rms {rms:.1f} px from the "
                           f"best circle ({cx:.0f}, {cy:.0f}) r={r:.0f} px; need <= {max_rms_px:g})")
    if r < min_radius_px:
        raise RingNotFound(f"no mirror ring: the circle found has only {r:.0f} px")
    return ring


def find_ring_frames(images, **kw) -> Ring:
    """The ring of several frames of one camera: ``find_ring`` on each, the median of the centres and
    radii of the frames where it succeeded (a frame that shows no ring - a flash, a hand in front of
    the lens - is skipped). Raises RingNotFound when fewer than half of the frames show one."""
    images = list(images)
    if not images:
        raise RingNotFound("find_ring_frames: no frames")
    rings: list[Ring] = []
    errors: list[str] = []
    for img in images:
        try:
            rings.append(find_ring(img, **kw))
        except RingNotFound as exc:
            errors.append(str(exc))
    if len(rings) * 2 < len(images):
        why = errors[0] if errors else "?"
        raise RingNotFound(f"a ring was found in only {len(rings)} of {len(images)} frames; first failure: {why}")
    cx = float(np.median([g.cx for g in rings]))
    cy = float(np.median([g.cy for g in rings]))
    r = float(np.median([g.r for g in rings]))
    spread = float(max(math.hypot(g.cx - cx, g.cy - cy) for g in rings))
    return Ring(cx, cy, r, rms_px=float(np.median([g.rms_px for g in rings])),
                coverage=float(np.median([g.coverage for g in rings])),
                inliers=int(np.median([g.inliers for g in rings])), points=int(np.median([g.points for g in rings])),
                contrast=float(np.median([g.contrast for g in rings])), frames=len(rings), spread_px=spread)
