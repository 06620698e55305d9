"""The paper's state, reward and termination measured in the live agent's own image (SPEC sections
2-3), from pixel positions only: no simulator, no threads, no I/O.

- ``observe_image``: the state (D, Z_R, Z_T, Theta, Phi) from the robot's pixel position and image
  heading and the target pixel, exactly as the offline kernel's ``observe`` + ``state_index``.
- ``step_outcome``: reward and termination of one control step, exactly as the kernel's
  ``env_step``, from the next observation (or from where the robot was last seen, when it is gone).
- ``classify_lost``: where a robot that is no longer seen went (rim, tripod, or merely occluded).

Everything is in image pixels of the agent's own camera; the ring centre (cx, cy) defaults to the
paper's (320, 240). ``tests/test_online.py`` checks both functions against the kernel.
"""
from __future__ import annotations

import math
from typing import NamedTuple

from .config import LearningConfig
from .state import StateConfig

__all__ = ["ImageObs", "observe_image", "step_outcome", "classify_lost", "wrap", "RUNNING", "SUCCESS", "LEFT_VIEW",
           "HIT_TRIPOD", "OCCLUDED", "TIMEOUT", "ABANDONED", "TRUNCATED", "FAILURE", "LOST_KINDS"]

# Step statuses (the kernel's names, plus "occluded": not seen, not terminal).
RUNNING, SUCCESS, LEFT_VIEW, HIT_TRIPOD = "running", "success", "left_view", "hit_tripod"
OCCLUDED = "occluded"
# Episode outcomes beyond the terminal statuses.
TIMEOUT, ABANDONED, TRUNCATED, FAILURE = "timeout", "abandoned", "truncated", "failure"

LOST_KINDS = ("rim", "tripod", "occluded")


def wrap(a: float) -> float:
    """Wrap to [-pi, pi) (the kernel's loop form, so results agree to the bit)."""
    if not math.isfinite(a):
        raise ValueError(f"angle: not finite ({a!r})")
    if abs(a) > 16.0 * math.pi:  # far out: reduce first (the loop would take long)
        a = math.fmod(a, 2.0 * math.pi)
    while a >= math.pi:
        a -= 2.0 * math.pi
    while a < -math.pi:
        a += 2.0 * math.pi
    return a


class ImageObs(NamedTuple):
    """The paper's state variables measured in the image, and the state row they fall in."""

    d: float  # robot-target distance, px
    r: float  # robot-centre distance (image radius of the robot), px
    r_target: float  # target-centre distance, px
    theta: float  # heading minus bearing to the target, rad in [-pi, pi)
    phi: float  # heading minus the outward radial direction, rad in [-pi, pi)
    state: int  # row of the Q-table; StateConfig.lost_index when the robot is outside the ring


def observe_image(st: StateConfig, u: float, v: float, heading: float, tu: float, tv: float,
                  cx: float = 320.0, cy: float = 240.0) -> ImageObs:
    """State of a robot seen at pixel (u, v) with image heading ``heading`` (atan2(dv, du)), for the
    target pixel (tu, tv). Same formulas as ``kernel.observe``/``state_index``; they hold for a
    left-right mirrored image too, since they only use image quantities.

    A robot on or outside the ring (r <= r_blind or r >= r_rim) gets ``state = st.lost_index``. A
    target outside the target zones (r_t <= the inner edge of Z_T's first zone, 40 px with SPEC's
    edges) is refused with ValueError, as ``StateConfig.encode`` does: no such state exists."""
    if not all(math.isfinite(x) for x in (u, v, heading, tu, tv)):
        raise ValueError(f"observe_image: non-finite input {(u, v, heading, tu, tv)!r}")
    hd = wrap(heading)
    du, dv = u - cx, v - cy
    r = math.hypot(du, dv)
    d = math.hypot(tu - u, tv - v)
    r_t = math.hypot(tu - cx, tv - cy)
    theta = wrap(hd - math.atan2(tv - v, tu - u))
    phi = wrap(hd - math.atan2(dv, du))
    if st.zone(r_t) < st.first_target_zone:
        raise ValueError(f"target ({tu:.1f}, {tv:.1f}) at radius {r_t:.1f} px lies inside zone "
                         f"Z{st.zone(r_t) + 1}, where no target may be (targets start in "
                         f"Z{st.first_target_zone + 1}, r > {st.zone_edges_px[st.first_target_zone]:g} px)")
    if r <= st.r_blind_px or r >= st.r_rim_px:
        s = st.lost_index
    else:
        s = st.encode(d, r, r_t, theta, phi)
    return ImageObs(d, r, r_t, theta, phi, s)


def classify_lost(st: StateConfig, r_last: float, margin_px: float) -> str:
    """Where a robot that is no longer seen went, from its last seen image radius: "rim" (left the
    view), "tripod" (hit the tripod) or "occluded" (anywhere else: not terminal)."""
    if r_last >= st.r_rim_px - margin_px:
        return "rim"
    if r_last <= st.r_blind_px + margin_px:
        return "tripod"
    return "occluded"


def step_outcome(cfg: LearningConfig, a: int, obs_next: ImageObs | None,
                 lost_near: str | None = None) -> tuple[str, float]:
    """(status, reward) of having driven action ``a`` for one control step, as ``kernel.env_step``.

    obs_next: the observation after the step, or None when the robot was not seen; then
    ``lost_near`` ("rim", "tripod", "occluded", see ``classify_lost``) says where it was lost.
    Statuses: "success" (+10, terminal), "left_view" / "hit_tripod" (-60, terminal), "running"
    (shaping reward 0.25 (rho_v + rho_th)), "occluded" (reward 0.0, not terminal: no transition)."""
    rew, st = cfg.reward, cfg.state
    if obs_next is None:
        if lost_near == "rim":
            return LEFT_VIEW, float(rew.failure)
        if lost_near == "tripod":
            return HIT_TRIPOD, float(rew.failure)
        if lost_near == "occluded":
            return OCCLUDED, 0.0
        raise ValueError(f"lost_near: one of {', '.join(LOST_KINDS)} when the robot is not seen, got {lost_near!r}")
    if obs_next.r <= st.r_blind_px:
        return HIT_TRIPOD, float(rew.failure)
    if obs_next.r >= st.r_rim_px:
        return LEFT_VIEW, float(rew.failure)
    if obs_next.d <= st.d_edges_px[0]:
        return SUCCESS, float(rew.success)
    dc = st.d_class(obs_next.d)
    level = cfg.actions.speed_level(a)
    rho_v = 1.0 - abs(level - rew.wanted_level[dc - 1]) / rew.level_span
    rho_th = 1.0 - 2.0 * abs(obs_next.theta) / math.pi
    return RUNNING, rew.shaping_scale * (rho_v + rho_th)
