"""How the live Vision Agent learns while it drives: its configuration (``OnlineConfig``, the
``[online]`` section of an agent's TOML). Every value is [ours]: the paper learns offline.

The pieces it configures: the image-space state and reward (``agent.image_state``), SARSA(lambda)
one decision at a time (``agent.learner``), the episode step and the rim turn (``agent.episode``),
LEM by target choice (``agent.practice``), all driven by the controller (``agent.controller``).
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING, Literal

from runtime.config import Fraction, PositiveInt, between, positive_up_to, section

if TYPE_CHECKING:
    from .config import LearningConfig

__all__ = ["OnlineConfig", "CURRICULA", "LIVE_LEARNING", "live_learning"]

CURRICULA = ("distance", "first", "none")

# The live agent learns with the preset's [sarsa] and [lem] sections (one learning configuration),
# except for these defaults [ours], which an agent's [sarsa] and [lem] may set:
LIVE_LEARNING = {
    # the step size: the live agent starts from a copied, already good table; the paper's 0.5 would
    # let a few unlucky episodes spoil it, so updates are gentler
    "sarsa": {"alpha": 0.1},
    # LEM's shift rule online (lem.shift_due): test from delta_t episodes on, leave a mission after
    # at most cap_factor * delta_t episodes
    "lem": {"delta_t": 3, "cap_factor": 10},
}


def live_learning(cfg: "LearningConfig") -> "LearningConfig":
    """A learning configuration with the live agent's defaults (``LIVE_LEARNING``) applied."""
    return replace(cfg, sarsa=replace(cfg.sarsa, **LIVE_LEARNING["sarsa"]),
                   lem=replace(cfg.lem, **LIVE_LEARNING["lem"]))


# --- configuration ----------------------------------------------------------------------------------
@section("online")
class OnlineConfig:
    """How the live agent learns while it drives. Every value is [ours] (the paper learns offline)."""

    # Learning on/off. Off: the table never changes (actions are still chosen, counters still count).
    learn: bool = True
    # Exploration while practising (targets chosen by PracticeChooser) ...
    epsilon_practice: Fraction = 0.05
    # ... and while driving a real task (a goal or a route gate): greedy by default.
    epsilon_route: Fraction = 0.0
    # LEM online: "distance" (SPEC's re-learning missions S_k = {D}, D4 first), "first" (the 1120
    # first-learning missions {D, Z_R, Z_T, Theta}) or "none" (targets from the test distribution).
    curriculum: Literal["distance", "first", "none"] = "distance"
    # A robot that disappears within this many px of the rim has left the view (failure, terminal);
    # within this many px of the blind disc it has hit the tripod (failure, terminal); anywhere else
    # it is occluded (not terminal: the episode waits). 30 px is the outermost zone Z5: there the
    # heading marker is only a few pixels wide and the last confident sighting comes early.
    lost_margin_px: between(0, 1000) = 30.0
    # Before an episode starts with the robot this close to the rim (px inside it) and heading out
    # (|Phi| below rim_turn_until_deg: the heading has an outward component), the agent first turns
    # it inwards with the slowest, sharpest-turning action, for at most rim_turn_max_steps control
    # steps, and starts the episode after that: the learnt policy alone loses many robots that start
    # at the rim heading out (BENCHMARKS.md, "Robots lost from a start at the rim"). A new holder
    # that took over at its rim (its predecessor died mid-route) starts there. 0 switches it off.
    rim_turn_band_px: between(0, 1000) = 30.0
    rim_turn_until_deg: between(0, 180) = 90.0
    rim_turn_max_steps: PositiveInt = 6
    # Which way the image heading turns for a commanded w > 0 is not known to an uncalibrated agent
    # (a mirrored image turns the other way): it sums the heading changes it sees between two of its
    # decisions, signed by the w it commanded, and trusts the sum once it is past this many rad
    # (until then, the camera config's ``mirrored`` says). Used by the rim turn.
    turn_sense_evidence_rad: positive_up_to(1000) = 1.0
    # An occluded robot (unseen, last seen away from the rim and the tripod) is held still; on the
    # occlusion_frames-th decision in a row without it the episode is abandoned without a terminal
    # update (its traces are dropped), since nothing is known about what happened. Between episodes,
    # the holder lets go of a robot unseen for that many decisions (agent.episode, agent.controller).
    occlusion_frames: PositiveInt = 5
    # Rejection-sampling tries for one practice target (per candidate mission).
    practice_tries: PositiveInt = 200
    # Episodes in the moving success rate reported by the learner.
    success_window: PositiveInt = 50
    # Free practice targets (after the curriculum, or with curriculum "none"): this fraction of
    # them lies in the outermost target zone (Z5), the rest anywhere in Z2..Z5. Neighbouring views
    # overlap at the periphery, so outer targets are what finds the gates (0: the test distribution).
    outer_fraction: Fraction = 0.0
    # ... and while some live peer has no gate yet, outer targets keep this far (rad) from the
    # azimuths of the gates already found (explore the other sides of the view).
    avoid_half_width_rad: between(0, math.pi) = math.radians(60.0)
    # Fraction of the outer targets that obey ``avoid`` (the others may go anywhere, so a robot
    # still wanders back towards the known neighbours and control keeps moving between views).
    explore_fraction: Fraction = 0.5
