"""Knowledge distribution: a new Vision Agent starts from a copied Q-table and re-learns (SPEC section 6).

Scenarios T1-T6 (``agent.config.SCENARIOS``) say how the new agent differs from the first one. ``adopt`` decides, from greedy probe
episodes on the new agent's own camera, whether the copy fits: the copy itself, its left-right mirror
image (a flipped camera image reverses every turn as the agent sees it: ``mirror_table``), or zero knowledge.
``relearn`` then runs the re-learning curriculum from the chosen start.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .config import LearningConfig, preset
from .train import TrainResult, evaluate, train

PROBE_SEED = 0x0D5_7777  # the agent's own probe episodes: neither the validation nor the test stream

def mirror_table(q: np.ndarray, cfg: LearningConfig) -> np.ndarray:
    """The table for a camera whose image is flipped left-right relative to the source camera.

    The flip leaves every distance and zone as it was and negates both image angles, while a motor
    command still does on the floor what it did before. So the state this agent observes as
    (D, Z_R, Z_T, Theta, Phi) is the one the source agent observed as (D, Z_R, Z_T, -Theta, -Phi),
    and Q'(s, a) = Q(mirror(s), a) exactly (sectors are symmetric about 0)."""
    return np.ascontiguousarray(q[cfg.state.mirror_states()])


@dataclass
class Adoption:
    choice: str  # "copy", "mirrored" or "zero"
    q: np.ndarray | None  # the start table (None: zero knowledge)
    probe_success: dict[str, float]  # probe success of each candidate tried
    probe_episodes: int  # greedy episodes spent deciding (counted as experience)


def adopt(q_copy: np.ndarray, cfg: LearningConfig) -> Adoption:
    """Choose the start of re-learning from probe episodes on this agent's own camera: the copy if it
    reaches ``min_success``; else its mirror image if that does better and reaches it; else zero."""
    ad = cfg.adopt
    if not ad.enabled:
        return Adoption("copy", q_copy, {}, 0)
    probes = {"copy": evaluate(q_copy, cfg, ad.probe_tests, PROBE_SEED).success_rate}
    if probes["copy"] >= ad.min_success:
        return Adoption("copy", q_copy, probes, ad.probe_tests)
    if ad.try_mirror:
        q_mirror = mirror_table(q_copy, cfg)
        probes["mirrored"] = evaluate(q_mirror, cfg, ad.probe_tests, PROBE_SEED).success_rate
        if probes["mirrored"] >= ad.min_success and probes["mirrored"] > probes["copy"]:
            return Adoption("mirrored", q_mirror, probes, 2 * ad.probe_tests)
    return Adoption("zero", None, probes, len(probes) * ad.probe_tests)


@dataclass
class TransferResult:
    adoption: Adoption
    train: TrainResult
    jumpstart: float  # test success of the copied table as it arrived, before anything
    episodes_total: int  # learning episodes plus probe episodes


def relearn(q_copy: np.ndarray, relearn_cfg: LearningConfig, seed: int,
            zero_cfg: LearningConfig | None = None, jumpstart_tests: int | None = None,
            on_mission=None) -> TransferResult:
    """Copy, probe, and re-learn on the new agent described by ``relearn_cfg``'s camera and robot.
    When the copy does not fit, learning starts from zero with ``zero_cfg`` (default: the paper's
    first-learning preset on the same camera and robot)."""
    jump = evaluate(q_copy, relearn_cfg, jumpstart_tests).success_rate
    ad = adopt(q_copy, relearn_cfg)
    if ad.choice == "zero":
        zc = zero_cfg or replace(preset("paper"), camera=relearn_cfg.camera, robot=relearn_cfg.robot)
        tr = train(zc, seed, on_mission=on_mission)
    else:
        tr = train(relearn_cfg, seed, q0=ad.q, on_mission=on_mission)
    # Learning-curve episodes start after the probes: shift them so curves count every episode.
    for c in tr.curve:
        c.episode += ad.probe_episodes
    if tr.best_episode is not None:
        tr.best_episode += ad.probe_episodes
    return TransferResult(ad, tr, jump, tr.episodes + ad.probe_episodes)
