"""When a Vision Agent claims, keeps and hands over control of the robot: ``ControlConfig``, the
``[control]`` section of an agent's TOML (``agent.settings.AgentConfig.control``), read by the
controller (``agent.controller``) and the process around it (``agent.node``). Plain data.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ControlConfig:
    """When an agent claims, keeps and hands over control [ours]. Times in simulated seconds
    (the world's clock; equal to real seconds with a real camera)."""

    min_confidence: float = 0.5  # a sighting below this does not count as seeing the robot
    fresh_s: float = 0.3  # a peer's detection older than this is ignored for preference and hand-over
    claim_retry_s: float = 0.5  # at most one claim per this interval
    handoff_margin_zones: int = 1  # practice hand-off only to a peer that sees the robot this many zones more inner
    handoff_wait_decisions: int = 6  # at a gate, wait this many control steps for the next agent to see the robot
    frame_timeout_s: float = 0.8  # no frame for this long (8 frames at 10 fps; under the 1 s lease): the camera is gone, let go of control
    lease_margin: float = 0.8  # the holder trusts its lease only for this fraction of lease_s after the last confirmation
    practice: bool = True  # drive practice targets (LEM by target choice) when no goal is given
    explore_budget: int = 3  # practice episodes before taking the robot on to a neighbour while some live agent is unreachable
    gates_period_s: float = 1.0  # republish the gate report at least this often
    status_period_wall_s: float = 1.0  # agent status reports (wall seconds)
    publish_every_episodes: int = 20  # new own policy record (disk + network) after this many episodes
    request_timeout_wall_s: float = 0.2  # lease request round trip bound

    def __post_init__(self) -> None:
        positive = ("fresh_s", "claim_retry_s", "frame_timeout_s", "gates_period_s", "status_period_wall_s",
                    "request_timeout_wall_s")
        for key in positive:
            if not getattr(self, key) > 0:
                raise ValueError(f"control.{key}: must be > 0, got {getattr(self, key)!r}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError(f"control.min_confidence: must be in [0, 1], got {self.min_confidence!r}")
        if not 0.0 < self.lease_margin <= 1.0:
            raise ValueError(f"control.lease_margin: must be in (0, 1], got {self.lease_margin!r}")
        for key in ("handoff_margin_zones", "handoff_wait_decisions", "publish_every_episodes", "explore_budget"):
            if not (isinstance(getattr(self, key), int) and getattr(self, key) >= 1):
                raise ValueError(f"control.{key}: must be an int >= 1, got {getattr(self, key)!r}")
