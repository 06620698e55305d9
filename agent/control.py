"""When a Vision Agent claims, keeps and hands over control of the robot: ``ControlConfig``, the
``[control]`` section of an agent's TOML (``agent.settings.AgentConfig.control``), read by the
controller (``agent.controller``) and the process around it (``agent.node``). Plain data.
"""
from __future__ import annotations

from typing import Annotated

from msgspec import Meta

from runtime.config import Fraction, PositiveInt, between, positive_up_to, section


@section("control")
class ControlConfig:
    """When an agent claims, keeps and hands over control [ours]. Times in simulated seconds
    (the world's clock; equal to real seconds with a real camera)."""

    min_confidence: Fraction = 0.5  # a sighting below this does not count as seeing the robot
    fresh_s: positive_up_to(3600) = 0.3  # a peer's detection older than this is ignored for preference and hand-over
    claim_retry_s: positive_up_to(3600) = 0.5  # at most one claim per this interval
    handoff_margin_zones: PositiveInt = 1  # practice hand-off only to a peer that sees the robot this many zones more inner
    handoff_wait_decisions: PositiveInt = 6  # at a gate, wait this many control steps for the next agent to see the robot
    frame_timeout_s: positive_up_to(3600) = 0.8  # no frame for this long (8 frames at 10 fps; under the 1 s lease): the camera is gone, let go of control
    lease_margin: Annotated[float, Meta(gt=0, le=1)] = 0.8  # the holder trusts its lease only for this fraction of lease_s after the last confirmation
    practice: bool = True  # drive practice targets (LEM by target choice) when no goal is given
    explore_budget: PositiveInt = 3  # practice episodes before taking the robot on to a neighbour while some live agent is unreachable
    gates_period_s: positive_up_to(3600) = 1.0  # republish the gate report at least this often
    status_period_wall_s: positive_up_to(3600) = 1.0  # agent status reports (wall seconds)
    publish_every_episodes: PositiveInt = 20  # new own policy record (disk + network) after this many episodes
    request_timeout_wall_s: positive_up_to(60) = 0.2  # lease request round trip bound
    goal_memory: PositiveInt = 1024  # goal ids remembered as over (a replay of one is ignored); older ones are forgotten
    # Claims and hand-overs that need corroboration (docs/security.md, "A certified rogue agent and
    # the robot"): a peer's sighting that this agent's own cannot corroborate is counted per peer and
    # said at most once per peer this often (sim s; runtime.ratelimit's 5 s, as for other warnings).
    contradicted_warn_s: positive_up_to(3600) = 5.0
    # A co-sighting adds a gate sample only if the peer's position lies this far from every stored
    # sample's in its image (the robot moved there too): one fake position sent at every sighting
    # grows no gate. 3 px: GateTracker's near-duplicate distance, above a detection's jitter. 0: off.
    gate_peer_separation_px: between(0, 1000) = 3.0
