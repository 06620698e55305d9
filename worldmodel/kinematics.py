"""The sensorless robot: a unicycle driven by (linear, jog) velocity pairs (SPEC section 1).

Integration is exact over one control step (a circular arc, or a segment when the jog is zero).
Both are compiled with numba (the trainer calls them in its hot loop; Python callers too).
``arc_min_radius`` gives the closest approach of that arc to the camera's foot, so that a step
whose arc crosses the tripod can be detected even when both of its end points are clear.
"""
from __future__ import annotations

import math

from numba import njit

from runtime.config import NonNegative, between, section


@section("robot")
class RobotConfig:
    """How the real platform answers a commanded (v, w)."""

    linear_gain: between(0.01, 100) = 1.0  # [ours, scenario T4: 0.7] real v = gain * commanded v
    angular_gain: between(0.01, 100) = 1.0  # [ours, scenario T4: 1.3] real w = gain * commanded w
    noise: bool = False  # [ours] actuation noise on/off
    noise_v_rel: NonNegative = 0.05  # [ours] v * (1 + N(0, 0.05^2))
    noise_w_rel: NonNegative = 0.05  # [ours] w + N(0, (0.05 |w| + 2 deg/s)^2)
    noise_w_abs_deg_s: NonNegative = 2.0


@njit(cache=True, nogil=True, error_model="numpy")
def unicycle_step(x: float, y: float, psi: float, v: float, w: float, dt: float):
    """Exact pose after driving (v, w) for dt seconds from (x, y, psi)."""
    if abs(w) < 1e-12:
        return x + v * dt * math.cos(psi), y + v * dt * math.sin(psi), psi
    psi1 = psi + w * dt
    k = v / w
    return x + k * (math.sin(psi1) - math.sin(psi)), y - k * (math.cos(psi1) - math.cos(psi)), psi1


@njit(cache=True, nogil=True, error_model="numpy")
def arc_min_radius(x: float, y: float, psi: float, v: float, w: float, dt: float) -> float:
    """Smallest distance from the origin (the camera's foot) along the step's path."""
    x1, y1, _ = unicycle_step(x, y, psi, v, w, dt)
    r0 = math.hypot(x, y)
    r1 = math.hypot(x1, y1)
    if abs(w) < 1e-12:
        dx = x1 - x
        dy = y1 - y
        dd = dx * dx + dy * dy
        if dd <= 0.0:
            return r0
        t = -(x * dx + y * dy) / dd
        if t <= 0.0:
            return r0
        if t >= 1.0:
            return r1
        return math.hypot(x + t * dx, y + t * dy)
    k = v / w
    ccx = x - k * math.sin(psi)  # centre of the turning circle
    ccy = y + k * math.cos(psi)
    radius = abs(k)
    # Angular position of the robot around the centre moves by w * dt during the step.
    a0 = math.atan2(y - ccy, x - ccx)
    sweep = w * dt
    a_near = math.atan2(-ccy, -ccx)  # the circle's point nearest the origin
    rel = (a_near - a0) if sweep > 0 else (a0 - a_near)
    rel = rel % (2.0 * math.pi)
    if rel <= abs(sweep):
        return abs(math.hypot(ccx, ccy) - radius)
    return min(r0, r1)
