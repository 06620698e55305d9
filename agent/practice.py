"""LEM online, by target choice (SPEC section 4): the live agent cannot place the robot where a
mission wants it, so it picks the *target* so that the robot's current state lies in the current
mission (``PracticeChooser``). Pure: a seeded numpy generator, no I/O.
"""
from __future__ import annotations

import math

import numpy as np

from .config import LearningConfig
from .image_state import observe_image, wrap
from .lem import Mission, distance_missions, first_missions, shift_due
from .online import OnlineConfig
from .state import sector_centre_deg

__all__ = ["PracticeChooser"]


class PracticeChooser:
    """Chooses practice targets so that the robot's current state lies in the current LEM mission.

    Missions (``online.curriculum``): "distance" (lem.distance_missions: D4, D8, ..., D240 in turn),
    "first" (lem.first_missions in curriculum order; the current one for a robot is the first
    unfinished mission whose Z_R is the robot's zone), "none" (no curriculum). Unreachable missions
    are skipped. A mission ends by lem.shift_due on its value history V_k (sum over its rows of
    max_a Q), tested from ``lem.delta_t`` episodes on with ``sarsa.alpha``, or after
    ``lem.cap_factor * lem.delta_t`` episodes (the agent's learning configuration). When all are done, targets come from the test distribution (uniform
    over the image area of Z2..Z5 with d > 4 px); ``choose`` then returns mission index -1."""

    def __init__(self, cfg: LearningConfig, online: OnlineConfig | None = None, seed: int = 0,
                 cx: float = 320.0, cy: float = 240.0):
        self.cfg = cfg
        self.online = online or OnlineConfig()
        self.cx, self.cy = float(cx), float(cy)
        self._rng = np.random.default_rng(seed)
        st = cfg.state
        if self.online.curriculum == "distance":
            all_missions = distance_missions(st)
        elif self.online.curriculum == "first":
            all_missions = first_missions(st, cfg.lem.zone_order, cfg.lem.positive_theta_first)
        else:
            all_missions = []
        self.missions: list[Mission] = [m for m in all_missions if m.reachable]
        self.skipped = len(all_missions) - len(self.missions)
        n = len(self.missions)
        self.episodes_in = [0] * n
        self.history: list[list[float]] = [[] for _ in range(n)]
        self.finished: list[str | None] = [None] * n  # None, "shift" or "cap"
        self.free_episodes = 0
        self.last_mission = -1
        self._r_t_lo = st.zone_edges_px[st.first_target_zone]
        self._r_t_hi = st.r_rim_px

    # --- bookkeeping -------------------------------------------------------------------------------
    @property
    def missions_done(self) -> int:
        return sum(1 for f in self.finished if f is not None)

    @property
    def done(self) -> bool:
        return self.missions_done == len(self.missions)

    def mission_value(self, k: int, q: np.ndarray) -> float:
        m = self.missions[k]
        return float(np.asarray(q)[m.lo:m.hi].max(axis=1).sum())

    def mission_name(self, k: int) -> str:
        if k < 0:
            return "free"
        m = self.missions[k]
        st = self.cfg.state
        name = f"D{st.d_edges_px[m.d - 1]:g}"
        if m.zr >= 0:
            name += (f" Z_R=Z{m.zr + 1} Z_T=Z{m.zt + st.first_target_zone + 1}"
                     f" Theta={sector_centre_deg(m.theta, st.theta_sectors):+g}")
        return name

    def candidates(self, zone: int) -> list[int]:
        """Unfinished missions, in curriculum order, a robot in ``zone`` can practise (all "distance"
        missions fit every zone, so only the first unfinished one is the current one)."""
        if self.online.curriculum == "distance":
            for k, f in enumerate(self.finished):
                if f is None:
                    return [k]
            return []
        return [k for k, m in enumerate(self.missions) if self.finished[k] is None and m.zr == zone]

    def current(self, zone: int) -> int:
        """The current mission for a robot in ``zone`` (-1: none left for it)."""
        c = self.candidates(zone)
        return c[0] if c else -1

    # --- target choice -----------------------------------------------------------------------------
    def _distance_range(self, m: Mission, r: float) -> tuple[float, float] | None:
        st = self.cfg.state
        d_lo = st.d_edges_px[m.d - 1]
        d_hi = st.d_edges_px[m.d] if m.d < len(st.d_edges_px) else 2.0 * st.r_rim_px
        if m.zt >= 0:
            a2, b2 = st.zone_edges_px[m.zt + st.first_target_zone], st.zone_edges_px[m.zt + st.first_target_zone + 1]
        else:
            a2, b2 = self._r_t_lo, self._r_t_hi
        d_hi = min(d_hi, r + b2)  # farther than that no target of the ring can be
        if max(0.0, a2 - r, r - b2) >= d_hi or d_hi <= d_lo:
            return None  # triangle inequality: no target of this mission from radius r
        return d_lo, d_hi

    def _sample(self, m: Mission | None, u: float, v: float, heading: float, avoid: tuple[float, ...] = ()):
        st = self.cfg.state
        rng = self._rng
        r = math.hypot(u - self.cx, v - self.cy)
        if m is None:
            lo = self._r_t_lo
            outer = self.online.outer_fraction > 0 and rng.random() < self.online.outer_fraction
            if not (outer and rng.random() < self.online.explore_fraction):
                avoid = ()
            if outer:
                lo = st.zone_edges_px[-2]
            lo2, hi2 = lo ** 2, self._r_t_hi ** 2
            for _ in range(self.online.practice_tries):
                rt = math.sqrt(lo2 + rng.random() * (hi2 - lo2))
                at = 2.0 * math.pi * rng.random()
                if outer and any(abs(wrap(at - az)) < self.online.avoid_half_width_rad for az in avoid):
                    continue  # a side whose neighbour is known already: explore elsewhere
                tu, tv = self.cx + rt * math.cos(at), self.cy + rt * math.sin(at)
                if not max(self._r_t_lo, lo) <= rt < self._r_t_hi or rt <= self._r_t_lo:
                    continue
                obs = observe_image(st, u, v, heading, tu, tv, self.cx, self.cy)
                if obs.d > st.d_edges_px[0]:
                    return tu, tv
            return None
        rng_d = self._distance_range(m, r)
        if rng_d is None:
            return None
        d_lo, d_hi = rng_d
        width = 2.0 * math.pi / st.theta_sectors
        for _ in range(self.online.practice_tries):
            d = math.sqrt(d_lo * d_lo + rng.random() * (d_hi * d_hi - d_lo * d_lo))
            if m.theta >= 0:  # theta = heading - bearing inside the mission's sector
                bearing = heading - (m.theta + rng.random() - 0.5) * width
            else:
                bearing = 2.0 * math.pi * rng.random() - math.pi
            tu, tv = u + d * math.cos(bearing), v + d * math.sin(bearing)
            rt = math.hypot(tu - self.cx, tv - self.cy)
            if not self._r_t_lo < rt < self._r_t_hi:
                continue
            obs = observe_image(st, u, v, heading, tu, tv, self.cx, self.cy)
            if obs.d > st.d_edges_px[0] and m.lo <= obs.state < m.hi:
                return tu, tv
        return None

    def choose(self, u: float, v: float, heading: float, q: np.ndarray,
               avoid: tuple[float, ...] = ()) -> tuple[float, float, int] | None:
        """A practice target for the robot seen at (u, v, heading): (tu, tv, mission index), the
        index -1 for a free target (from the test distribution). None when the robot is outside
        the ring or no target fits within the tries. ``avoid``: image azimuths (rad) of the gates
        already known; outer free targets keep ``avoid_half_width_rad`` away from them, so practice
        explores the sides of the view whose neighbours are not yet known.

        "first": when every unfinished mission of the robot's zone is infeasible from where the
        robot stands, later ones of the same zone are tried in order; when the robot's zone has
        no unfinished mission left but others do, a free target is returned (driving there moves
        the robot, and practice goes on)."""
        st = self.cfg.state
        r = math.hypot(u - self.cx, v - self.cy)
        if not st.r_blind_px < r < st.r_rim_px:
            return None
        if not self.done:
            cands = self.candidates(st.zone(r))
            for k in cands:
                target = self._sample(self.missions[k], u, v, heading)
                if target is not None:
                    if not self.history[k]:
                        self.history[k].append(self.mission_value(k, q))  # V_k(0)
                    self.last_mission = k
                    return target[0], target[1], k
            if cands:
                return None
        target = self._sample(None, u, v, heading, avoid)
        if target is None:
            return None
        self.last_mission = -1
        return target[0], target[1], -1

    def episode_done(self, mission_index: int, q: np.ndarray) -> str | None:
        """Count one finished practice episode of a mission (not abandoned ones) and apply the shift
        rule. Returns "shift" or "cap" when the mission ends now, else None."""
        if mission_index < 0:
            self.free_episodes += 1
            return None
        k = int(mission_index)
        if self.finished[k] is not None:
            return None
        if not self.history[k]:
            self.history[k].append(self.mission_value(k, q))
        self.episodes_in[k] += 1
        t = self.episodes_in[k]
        values = self.history[k]
        values.append(self.mission_value(k, q))
        sarsa = self.cfg.sarsa
        lem = self.cfg.lem
        if t >= lem.delta_t and shift_due(values[t], values[t - lem.delta_t], sarsa.alpha, sarsa.gamma):
            self.finished[k] = "shift"
        elif t >= lem.cap_factor * lem.delta_t:
            self.finished[k] = "cap"
        return self.finished[k]

    def state(self) -> dict:
        k = self.last_mission
        return {"curriculum": self.online.curriculum, "mission": k, "name": self.mission_name(k),
                "episodes_in_mission": self.episodes_in[k] if k >= 0 else self.free_episodes,
                "missions_done": self.missions_done, "missions_total": len(self.missions),
                "skipped": self.skipped, "free_episodes": self.free_episodes, "done": self.done}
