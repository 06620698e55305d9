"""How the live Vision Agent learns while it drives: its configuration (``OnlineConfig``, the
``[online]`` section of an agent's TOML). Every value is [ours]: the paper learns offline.

The pieces it configures: the image-space state and reward (``agent.image_state``), SARSA(lambda)
one decision at a time (``agent.learner``), the episode step and the rim turn (``agent.episode``),
LEM by target choice (``agent.practice``), all driven by the controller (``agent.controller``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

__all__ = ["OnlineConfig", "CURRICULA"]

CURRICULA = ("distance", "first", "none")


# --- configuration ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class OnlineConfig:
    """How the live agent learns while it drives. Every value is [ours] (the paper learns offline)."""

    # Learning on/off. Off: the table never changes (actions are still chosen, counters still count).
    learn: bool = True
    # Step size online. The live agent starts from a copied, already good table; the paper's 0.5
    # would let a few unlucky episodes spoil it, so updates are gentler.
    alpha: float = 0.1
    # Exploration while practising (targets chosen by PracticeChooser) ...
    epsilon_practice: float = 0.05
    # ... and while driving a real task (a goal or a route gate): greedy by default.
    epsilon_route: float = 0.0
    # LEM online: "distance" (SPEC's re-learning missions S_k = {D}, D4 first), "first" (the 1120
    # first-learning missions {D, Z_R, Z_T, Theta}) or "none" (targets from the test distribution).
    curriculum: str = "distance"
    # LEM shift rule online (lem.shift_due), in episodes per mission: test from delta_t episodes on ...
    delta_t: int = 3
    # ... and leave a mission after at most cap_factor * delta_t episodes (the safeguard).
    cap_factor: int = 10
    # A robot that disappears within this many px of the rim has left the view (failure, terminal);
    # within this many px of the blind disc it has hit the tripod (failure, terminal); anywhere else
    # it is occluded (not terminal: the episode waits). 30 px is the outermost zone Z5: there the
    # heading marker is only a few pixels wide and the last confident sighting comes early.
    lost_margin_px: float = 30.0
    # Before an episode starts with the robot this close to the rim (px inside it) and heading out
    # (|Phi| below rim_turn_until_deg: the heading has an outward component), the agent first turns
    # it inwards with the slowest, sharpest-turning action, for at most rim_turn_max_steps control
    # steps, and starts the episode after that. The learnt policy alone loses 15.8 % of the robots
    # that start in the outer 15 px with any heading, and 40.8 % of those in the outer 10 px heading
    # out (bench.rim_turn); a new holder that took over at its rim (its predecessor died mid-route)
    # starts there. 0 switches it off.
    rim_turn_band_px: float = 30.0
    rim_turn_until_deg: float = 90.0
    rim_turn_max_steps: int = 6
    # Which way the image heading turns for a commanded w > 0 is not known to an uncalibrated agent
    # (a mirrored image turns the other way): it sums the heading changes it sees between two of its
    # decisions, signed by the w it commanded, and trusts the sum once it is past this many rad
    # (until then, the camera config's ``mirrored`` says). Used by the rim turn.
    turn_sense_evidence_rad: float = 1.0
    # An occluded robot (unseen, last seen away from the rim and the tripod) is held still; on the
    # occlusion_frames-th decision in a row without it the episode is abandoned without a terminal
    # update (its traces are dropped), since nothing is known about what happened. Between episodes,
    # the holder lets go of a robot unseen for that many decisions (agent.episode, agent.controller).
    occlusion_frames: int = 5
    # Rejection-sampling tries for one practice target (per candidate mission).
    practice_tries: int = 200
    # Episodes in the moving success rate reported by the learner.
    success_window: int = 50
    # Free practice targets (after the curriculum, or with curriculum "none"): this fraction of
    # them lies in the outermost target zone (Z5), the rest anywhere in Z2..Z5. Neighbouring views
    # overlap at the periphery, so outer targets are what finds the gates (0: the test distribution).
    outer_fraction: float = 0.0
    # ... and while some live peer has no gate yet, outer targets keep this far (rad) from the
    # azimuths of the gates already found (explore the other sides of the view).
    avoid_half_width_rad: float = math.radians(60.0)
    # Fraction of the outer targets that obey ``avoid`` (the others may go anywhere, so a robot
    # still wanders back towards the known neighbours and control keeps moving between views).
    explore_fraction: float = 0.5

    def __post_init__(self) -> None:
        def bad(key: str, why: str) -> ValueError:
            return ValueError(f"online.{key}: {why}, got {getattr(self, key)!r}")

        if not isinstance(self.learn, bool):
            raise bad("learn", "must be true or false")
        for key in ("alpha", "epsilon_practice", "epsilon_route", "lost_margin_px", "rim_turn_band_px",
                    "rim_turn_until_deg", "turn_sense_evidence_rad"):
            if isinstance(getattr(self, key), bool):
                raise bad(key, "must be a number")
        if not (isinstance(self.alpha, (int, float)) and 0 < self.alpha <= 1):
            raise bad("alpha", "must be in (0, 1]")
        for key in ("epsilon_practice", "epsilon_route"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and 0 <= value <= 1):
                raise bad(key, "must be in [0, 1]")
        if self.curriculum not in CURRICULA:
            raise bad("curriculum", f"must be one of {', '.join(CURRICULA)}")
        for key in ("delta_t", "cap_factor", "occlusion_frames", "practice_tries", "success_window",
                    "rim_turn_max_steps"):
            value = getattr(self, key)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise bad(key, "must be an integer >= 1")
        for key in ("outer_fraction", "explore_fraction"):
            value = getattr(self, key)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0 <= value <= 1):
                raise bad(key, "must be in [0, 1]")
        if isinstance(self.avoid_half_width_rad, bool) or not (
                isinstance(self.avoid_half_width_rad, (int, float)) and 0 <= self.avoid_half_width_rad <= math.pi):
            raise bad("avoid_half_width_rad", "must be in [0, pi]")
        if not (isinstance(self.lost_margin_px, (int, float)) and math.isfinite(self.lost_margin_px)
                and self.lost_margin_px >= 0):
            raise bad("lost_margin_px", "must be a finite number >= 0")
        if not (isinstance(self.rim_turn_band_px, (int, float)) and math.isfinite(self.rim_turn_band_px)
                and self.rim_turn_band_px >= 0):
            raise bad("rim_turn_band_px", "must be a finite number >= 0")
        if not (isinstance(self.rim_turn_until_deg, (int, float)) and 0 <= self.rim_turn_until_deg <= 180):
            raise bad("rim_turn_until_deg", "must be in [0, 180]")
        if not (isinstance(self.turn_sense_evidence_rad, (int, float)) and math.isfinite(self.turn_sense_evidence_rad)
                and self.turn_sense_evidence_rad > 0):
            raise bad("turn_sense_evidence_rad", "must be a finite number > 0")

    @property
    def cap(self) -> int:
        """At most this many episodes per mission."""
        return self.cap_factor * self.delta_t

    @classmethod
    def from_dict(cls, data: dict) -> "OnlineConfig":
        """From a TOML table; unknown keys are errors naming the key."""
        known = {f.name for f in fields(cls)}
        for key in data:
            if key not in known:
                raise ValueError(f"online.{key}: unknown key; known: {', '.join(sorted(known))}")
        kw = {k: (float(v) if isinstance(getattr(cls, k, None), float) and isinstance(v, int)
                  and not isinstance(v, bool) else v) for k, v in data.items()}
        return cls(**kw)
