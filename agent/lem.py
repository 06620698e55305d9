"""LEM, Learning from Easy Missions (Asada et al. 1996; SPEC section 4).

The non-terminal states are partitioned into missions S_k ordered from easy to hard; every episode
of mission k starts from a configuration whose state lies in S_k, and the learner moves on when the
mission's value V_k = sum_{s in S_k} max_a Q(s, a) stops growing (equation (3), ``shift_due``).

Two partitions:
- ``first``: S_k = {D, Z_R, Z_T, Theta fixed; Phi free} (1120 missions of 6 states), ordered by D,
  then |Theta|, then Z_R and Z_T in ``zone_order`` (Z3, Z2, Z4, Z1, Z5), then Theta's sign (+ first).
- ``distance``: S_k = {D fixed} (7 missions of 960 states), D4 first: the re-learning curriculum.

With the state layout of ``agent.state`` both kinds of mission are contiguous row ranges.
"""
from __future__ import annotations

from dataclasses import dataclass

from .state import StateConfig, compose

FREE = -1


@dataclass(frozen=True)
class Mission:
    d: int  # distance class (1..)
    zr: int = FREE
    zt: int = FREE
    theta: int = FREE
    lo: int = 0  # first state row
    hi: int = 0  # one past the last state row
    reachable: bool = True

    @property
    def size(self) -> int:
        return self.hi - self.lo

    @property
    def wanted(self) -> tuple[int, int, int, int]:
        return (self.d, self.zr, self.zt, self.theta)


def combination_reachable(st: StateConfig, d: int, zr: int, zt: int) -> bool:
    """Can a robot in zone zr and a target in (target) zone zt be at a distance of class d?

    Image radii r_R in zone zr and r_T in zone zt allow distances |r_R - r_T| <= d <= r_R + r_T
    (triangle inequality). The combination is reachable when that range meets the open-closed class
    interval of d in more than a boundary point."""
    z = st.zone_edges_px
    a1, b1 = z[zr], z[zr + 1]
    a2, b2 = z[zt + st.first_target_zone], z[zt + st.first_target_zone + 1]
    d_lo = st.d_edges_px[d - 1]
    d_hi = st.d_edges_px[d] if d < len(st.d_edges_px) else float("inf")
    gap = max(0.0, a2 - b1, a1 - b2)
    return gap < d_hi and b1 + b2 > d_lo


def _theta_key(k: int, n: int, positive_first: bool = True) -> tuple[int, int]:
    """(|Theta| rank, sign rank) of sector k: 0 first, then +45 before -45 (or after), ..."""
    mag = min(k, n - k)
    positive = 0 < k < n / 2
    return mag, 0 if positive == positive_first or k in (0, n // 2) else 1


def first_missions(st: StateConfig, zone_order: tuple[int, ...], positive_first: bool = True) -> list[Mission]:
    """The first agent's 1120 missions (with SPEC's edges), in curriculum order, empty ones flagged."""
    z_rank = {z: i for i, z in enumerate(zone_order)}
    missing = set(range(st.n_zones)) - set(z_rank)
    if missing:
        raise ValueError(f"lem.zone_order: zones {sorted(missing)} missing from {zone_order!r}")
    out = []
    for d in range(1, st.n_d):
        for zr in range(st.n_zones):
            for zt in range(st.n_target_zones):
                ok = combination_reachable(st, d, zr, zt)
                for th in range(st.theta_sectors):
                    lo = compose(d, zr, zt, th, 0, st.n_zones, st.n_target_zones, st.theta_sectors, st.phi_sectors)
                    out.append(Mission(d, zr, zt, th, lo, lo + st.phi_sectors, ok))
    out.sort(key=lambda m: (m.d, _theta_key(m.theta, st.theta_sectors)[0], z_rank[m.zr],
                            z_rank[m.zt + st.first_target_zone],
                            _theta_key(m.theta, st.theta_sectors, positive_first)[1]))
    return out


def distance_missions(st: StateConfig) -> list[Mission]:
    """Re-learning: one mission per distance class, nearest first."""
    return [Mission(d, lo=d * st.per_d, hi=(d + 1) * st.per_d) for d in range(1, st.n_d)]


def missions_for(cfg) -> list[Mission]:
    if cfg.lem.missions == "first":
        return first_missions(cfg.state, cfg.lem.zone_order, cfg.lem.positive_theta_first)
    return distance_missions(cfg.state)


def shift_due(v_now: float, v_before: float, alpha: float, gamma: float) -> bool:
    """Equation (3): shift when |V_k(t) - V_k(t - Delta_t)| < alpha (1 - gamma) / gamma |V_k(t)|."""
    return abs(v_now - v_before) < alpha * (1.0 - gamma) / gamma * abs(v_now)


def first_shift(values, delta_t: int, cap: int, alpha: float, gamma: float) -> tuple[int, str] | None:
    """The episode count t at which a mission ends, given its value history values[t] = V_k(t)
    (values[0] before its first episode): (t, "shift") by equation (3), (t, "cap") by the
    safeguard, or None if neither happens within the history. The trainer applies the same rule
    incrementally (``agent.kernel.lem_chunk``)."""
    for t in range(1, len(values)):
        if t >= delta_t and shift_due(values[t], values[t - delta_t], alpha, gamma):
            return t, "shift"
        if t >= cap:
            return t, "cap"
    return None
