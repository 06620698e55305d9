"""The Vision Agent's state, measured in the image only (SPEC section 2, paper Table I).

s = (D, Z_R, Z_T, Theta, Phi):
  D      robot-target image distance class (Table I); D0 (d <= 4 px) is the goal, terminal
  Z_R    robot-camera zone (image radius of the robot), Z1 innermost .. Z5 outermost
  Z_T    target-camera zone, Z2..Z5 (no target next to the tripod)
  Theta  signed angle robot heading vs robot->target direction, sectors centred on 0, +-45, ...
  Phi    signed angle robot heading vs the outward radial direction, sectors centred on 0, +-60, ...

Index layout (row of the Q-table): ((((D * nZR + ZR) * nZT + ZT) * nTheta + Theta) * nPhi + Phi),
D = 0 being the terminal goal layer (never updated), so the paper's 6720 non-terminal states are the
rows 960..7679 with SPEC's edges. The observation ``lost_index`` (= number of rows) stands for a robot
that left the view or hit the tripod; it has no row.
"""
from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from msgspec import Meta

from runtime.config import Count, NonNegative, Positive, int_between, section


@section("state")
class StateConfig:
    """Class edges of the state variables. Changing any of them changes the layout id."""

    d_edges_px: Annotated[tuple[Positive, ...], Meta(min_length=2)] = (4.0, 8.0, 12.0, 30.0, 60.0, 120.0, 240.0)  # [paper] Table I
    zone_edges_px: Annotated[tuple[NonNegative, ...], Meta(min_length=3)] = (10.0, 40.0, 100.0, 160.0, 210.0, 240.0)  # [ours] Z1..Z5
    first_target_zone: Count = 1  # [ours] targets only in Z2..Z5 (0-based index of Z2)
    theta_sectors: int_between(2, 360) = 8  # [ours] 45 degree sectors centred on 0
    phi_sectors: int_between(2, 360) = 6  # [ours] 60 degree sectors centred on 0

    def __post_init__(self) -> None:
        def increasing(t):
            return all(b > a for a, b in zip(t, t[1:]))

        if not increasing(self.d_edges_px):
            raise ValueError(f"state.d_edges_px: need increasing edges, got {self.d_edges_px!r}")
        if not increasing(self.zone_edges_px):
            raise ValueError(f"state.zone_edges_px: need increasing edges, got {self.zone_edges_px!r}")
        if not self.first_target_zone < self.n_zones:
            raise ValueError(f"state.first_target_zone: must be < the number of zones ({self.n_zones}), "
                             f"got {self.first_target_zone!r}")
        for key in ("theta_sectors", "phi_sectors"):
            if getattr(self, key) % 2:
                raise ValueError(f"state.{key}: need an even number (sectors symmetric about 0), got {getattr(self, key)!r}")

    # --- sizes -------------------------------------------------------------------------------
    @property
    def n_d(self) -> int:  # including the terminal D0 class
        return len(self.d_edges_px) + 1

    @property
    def n_zones(self) -> int:
        return len(self.zone_edges_px) - 1

    @property
    def n_target_zones(self) -> int:
        return self.n_zones - self.first_target_zone

    @property
    def per_d(self) -> int:
        """States per distance class (960 with SPEC's edges)."""
        return self.n_zones * self.n_target_zones * self.theta_sectors * self.phi_sectors

    @property
    def n_states(self) -> int:
        """Rows of the Q-table: the terminal D0 layer plus every non-terminal state."""
        return self.n_d * self.per_d

    @property
    def n_nonterminal(self) -> int:
        return (self.n_d - 1) * self.per_d

    @property
    def lost_index(self) -> int:
        return self.n_states

    @property
    def r_blind_px(self) -> float:
        return self.zone_edges_px[0]

    @property
    def r_rim_px(self) -> float:
        return self.zone_edges_px[-1]

    @property
    def layout_id(self) -> str:
        """A string that names this layout exactly; policy files carry it and are refused on mismatch."""
        d = ",".join(f"{e:g}" for e in self.d_edges_px)
        z = ",".join(f"{e:g}" for e in self.zone_edges_px)
        return (f"odvs-state/1 d={d} z={z} zt>={self.first_target_zone} "
                f"theta={self.theta_sectors} phi={self.phi_sectors}")

    # --- encode / decode ----------------------------------------------------------------------
    def d_class(self, d: float) -> int:
        return count_above(d, self.d_edges_px)

    def zone(self, r: float) -> int:
        """0-based zone of an image radius inside the ring (Z1 -> 0)."""
        return min(max(count_above(r, self.zone_edges_px) - 1, 0), self.n_zones - 1)

    def encode(self, d: float, r_robot: float, r_target: float, theta: float, phi: float) -> int:
        """State index of continuous image measurements (distances in px, angles in rad)."""
        zt = self.zone(r_target) - self.first_target_zone
        if zt < 0:
            raise ValueError(f"target radius {r_target:.1f} px lies inside zone Z{self.zone(r_target) + 1}, "
                             f"where no target may be (first target zone is Z{self.first_target_zone + 1})")
        return compose(self.d_class(d), self.zone(r_robot), zt, sector(theta, self.theta_sectors),
                       sector(phi, self.phi_sectors), self.n_zones, self.n_target_zones,
                       self.theta_sectors, self.phi_sectors)

    def decode(self, index: int) -> tuple[int, int, int, int, int]:
        """(D, Z_R, Z_T, Theta, Phi) class indices of a state index (all 0-based; Z_T counts from Z2)."""
        if not 0 <= index < self.n_states:
            raise ValueError(f"state index {index} outside [0, {self.n_states})")
        index, ph = divmod(index, self.phi_sectors)
        index, th = divmod(index, self.theta_sectors)
        index, zt = divmod(index, self.n_target_zones)
        d, zr = divmod(index, self.n_zones)
        return d, zr, zt, th, ph

    def mirror_states(self) -> np.ndarray:
        """M[s]: the state of the left-right mirror image of a configuration in state s. Distances
        and zones stay, both image angles change sign (sectors are symmetric about 0)."""
        idx = np.arange(self.n_states).reshape(self.n_d, self.n_zones, self.n_target_zones,
                                               self.theta_sectors, self.phi_sectors)
        th = (-np.arange(self.theta_sectors)) % self.theta_sectors
        ph = (-np.arange(self.phi_sectors)) % self.phi_sectors
        return np.ascontiguousarray(idx[:, :, :, th][:, :, :, :, ph].reshape(-1))

    def describe(self, index: int) -> str:
        d, zr, zt, th, ph = self.decode(index)
        names = ["D0"] + [f"D{e:g}" for e in self.d_edges_px]
        return (f"{names[d]} Z_R=Z{zr + 1} Z_T=Z{zt + self.first_target_zone + 1} "
                f"Theta={sector_centre_deg(th, self.theta_sectors):+g} Phi={sector_centre_deg(ph, self.phi_sectors):+g}")


def count_above(x: float, edges) -> int:
    """Number of edges e with x > e: the class of x when classes are (e_i, e_{i+1}]."""
    n = 0
    for e in edges:
        if x > e:
            n += 1
    return n


def sector(angle: float, n: int) -> int:
    """Sector index of an angle (rad) for n sectors centred on 0, 2pi/n, ...; index k is centred on
    k * 2pi/n, so for 8 sectors 0 -> 0, 1 -> +45, 4 -> 180, 7 -> -45 degrees."""
    width = 2.0 * math.pi / n
    return int(math.floor(angle / width + 0.5)) % n


def sector_centre_deg(k: int, n: int) -> float:
    c = k * 360.0 / n
    return c - 360.0 if c > 180.0 else c


def compose(d, zr, zt, th, ph, n_zr, n_zt, n_th, n_ph):
    return (((d * n_zr + zr) * n_zt + zt) * n_th + th) * n_ph + ph
