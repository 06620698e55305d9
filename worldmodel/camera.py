"""The catadioptric camera model of one Vision Agent (SPEC section 1).

A single-viewpoint hyperbolic mirror maps a floor point at radius ``rho`` (metres from the foot of
the camera) to the image radius ``r(rho) = g * rho / (xi * sqrt(rho^2 + h^2) + h)``; the image
azimuth equals the floor azimuth. The agent never sees these numbers (its camera is uncalibrated):
only the simulator uses them to place the robot in the 640x480 image.

The scalar functions are written so that they work on Python floats, on numpy arrays, and inside
numba-compiled code; ``agent.kernel`` compiles them for the training hot loop.
"""
from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from msgspec import Meta

from runtime.config import NonNegative, Positive, between, int_between, section


@section("camera")
class CameraConfig:
    """One camera: its mirror, its height, and the image it produces."""

    height_m: between(0.1, 100) = 1.8  # [paper] first agent 1.8 m, new agents 2.0 m and 2.4 m
    xi: Annotated[float, Meta(ge=0, lt=1)] = 0.9  # [ours] mirror parameter of the unified model
    g_px: Positive = 328.64  # [ours] so that r = 240 px sees 4.5 m of floor at 1.8 m
    cx: NonNegative = 320.0  # [paper] ring centred on the image centre
    cy: NonNegative = 240.0
    width_px: int_between(16, 16384) = 640  # [paper]
    height_px: int_between(16, 16384) = 480
    r_blind_px: NonNegative = 10.0  # [paper] the self-reflection disc; the tripod stands under it
    r_rim_px: Positive = 240.0  # [paper] outer edge of the visible ring
    mirrored: bool = False  # [ours, scenario T6] image flipped left-right

    def __post_init__(self) -> None:
        # the image radius tends to g / xi far away: the mirror must be able to reach the rim
        if not self.g_px > self.xi * self.r_rim_px:
            raise ValueError(f"camera.g_px: must be > xi * r_rim_px = {self.xi * self.r_rim_px:g} (the mirror "
                             f"cannot reach the rim otherwise), got {self.g_px!r}")
        if not self.r_blind_px < self.r_rim_px:
            raise ValueError(f"camera.r_blind_px: must be < r_rim_px ({self.r_rim_px:g}), got {self.r_blind_px!r}")
        room = min(self.cx, self.cy, self.width_px - self.cx, self.height_px - self.cy)
        if not self.r_rim_px <= room:
            raise ValueError(f"camera.r_rim_px: the ring must fit in the image (at most {room:g} px from "
                             f"(cx, cy)), got {self.r_rim_px!r}")

    # --- the model, vectorised over numpy arrays -------------------------------------------
    def image_radius(self, rho):
        """Image radius (px) of floor radius ``rho`` (m)."""
        return image_radius(rho, self.height_m, self.xi, self.g_px)

    def floor_radius(self, r):
        """Floor radius (m) seen at image radius ``r`` (px); the exact inverse of ``image_radius``."""
        return floor_radius(r, self.height_m, self.xi, self.g_px)

    @property
    def blind_floor_radius_m(self) -> float:
        """Radius of the floor disc hidden under the camera (the tripod's footprint)."""
        return float(self.floor_radius(self.r_blind_px))

    @property
    def rim_floor_radius_m(self) -> float:
        return float(self.floor_radius(self.r_rim_px))

    def project(self, x, y, psi):
        """Floor pose (m, m, rad) -> image position and image heading (u px, v px, rad)."""
        return project(x, y, psi, self.cx, self.cy, self.height_m, self.xi, self.g_px, self.mirrored)

    def unproject(self, u, v, heading):
        """Image position and image heading -> floor pose; the inverse of ``project``."""
        return unproject(u, v, heading, self.cx, self.cy, self.height_m, self.xi, self.g_px, self.mirrored)


def image_radius(rho, h, xi, g):
    return g * rho / (xi * np.sqrt(rho * rho + h * h) + h)


def floor_radius(r, h, xi, g):
    # Solve r (xi sqrt(rho^2+h^2) + h) = g rho for rho >= 0: a quadratic in rho whose root with
    # g rho >= r h is rho = r h (g + sqrt(g^2 - (g^2 - r^2 xi^2)(1 - xi^2))) / (g^2 - r^2 xi^2).
    a = g * g - r * r * xi * xi
    return r * h * (g + np.sqrt(g * g - a * (1.0 - xi * xi))) / a


def radius_slope(rho, h, xi, g):
    """d r / d rho, always positive: the radial magnification of the mirror."""
    s = np.sqrt(rho * rho + h * h)
    den = xi * s + h
    return g * (xi * h * h / s + h) / (den * den)


def project(x, y, psi, cx, cy, h, xi, g, mirrored):
    rho = np.hypot(x, y)
    az = np.arctan2(y, x)
    r = image_radius(rho, h, xi, g)
    u = cx + r * np.cos(az)
    v = cy + r * np.sin(az)
    # The heading seen in the image is the image of the heading direction under the map's local
    # Jacobian: radial components scale by dr/drho, tangential ones by r/rho.
    safe_rho = np.maximum(rho, 1e-12)
    beta_f = psi - az
    beta_i = np.arctan2((r / safe_rho) * np.sin(beta_f), radius_slope(rho, h, xi, g) * np.cos(beta_f))
    heading = az + beta_i
    if mirrored:
        u = 2.0 * cx - u
        heading = math.pi - heading
    return u, v, wrap_angle(heading)


def unproject(u, v, heading, cx, cy, h, xi, g, mirrored):
    if mirrored:
        u = 2.0 * cx - u
        heading = math.pi - heading
    du = u - cx
    dv = v - cy
    r = np.hypot(du, dv)
    az = np.arctan2(dv, du)
    rho = floor_radius(r, h, xi, g)
    safe_rho = np.maximum(rho, 1e-12)
    beta_i = heading - az
    beta_f = np.arctan2(radius_slope(rho, h, xi, g) * np.sin(beta_i), (r / safe_rho) * np.cos(beta_i))
    return rho * np.cos(az), rho * np.sin(az), wrap_angle(az + beta_f)


def wrap_angle(a):
    """Wrap to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
