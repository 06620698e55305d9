"""Every Zenoh key expression of odvs, built in one place (see protocol/README.md for the table).

Ids (agents, cameras, robots) are short ASCII names: letters, digits, ``_`` and ``-``, 1 to 64
characters. That keeps them one key chunk each, never a wildcard (``*``, ``**``), never a verbatim
chunk (``$*``) and never a path separator, so a hostile id cannot widen a subscription.
"""
from __future__ import annotations

import re
from typing import Final

ROOT: Final = "odvs"
_ID_RE: Final = re.compile(r"[A-Za-z0-9_-]{1,64}\Z")


class BadIdError(ValueError):
    """An agent, camera or robot id that cannot be used in a key expression."""


def check_id(kind: str, value: object) -> str:
    if not isinstance(value, str) or not _ID_RE.match(value):
        shown = repr(value)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        raise BadIdError(f"{kind} id {shown}: use 1-64 characters from A-Z a-z 0-9 _ -")
    return value


# --- cameras and agents --------------------------------------------------------------------------
def frame(camera: str) -> str:
    """Frames of one camera (simulator or camera driver -> that camera's agent)."""
    return f"{ROOT}/cam/{check_id('camera', camera)}/frame"


def detection(agent: str) -> str:
    return f"{ROOT}/va/{check_id('agent', agent)}/detection"


def gates(agent: str) -> str:
    return f"{ROOT}/va/{check_id('agent', agent)}/gates"


def status(agent: str) -> str:
    return f"{ROOT}/va/{check_id('agent', agent)}/status"


ALL_DETECTIONS: Final = f"{ROOT}/va/*/detection"
ALL_GATES: Final = f"{ROOT}/va/*/gates"
ALL_STATUS: Final = f"{ROOT}/va/*/status"


# --- presence (liveliness tokens) ----------------------------------------------------------------
def alive_agent(agent: str) -> str:
    return f"{ROOT}/alive/va/{check_id('agent', agent)}"


def alive_bridge(robot: str) -> str:
    return f"{ROOT}/alive/bridge/{check_id('robot', robot)}"


ALIVE_SIM: Final = f"{ROOT}/alive/sim"
ALL_ALIVE_AGENTS: Final = f"{ROOT}/alive/va/*"
ALL_ALIVE: Final = f"{ROOT}/alive/**"


def agent_of_alive_key(key: str) -> str | None:
    """The agent id of an ``odvs/alive/va/<id>`` key, or None for any other key."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[:3] == [ROOT, "alive", "va"] and _ID_RE.match(parts[3]):
        return parts[3]
    return None


AGENT_LEAVES: Final = ("detection", "gates", "status")


def agent_of_key(key: str) -> str | None:
    """The agent id of an ``odvs/va/<id>/<leaf>`` key (leaf: detection, gates or status), or None
    for any other shape (``odvs/va/<id>``, a trailing ``/``, extra chunks, a wildcard)."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[:2] == [ROOT, "va"] and _ID_RE.match(parts[2]) and parts[3] in AGENT_LEAVES:
        return parts[2]
    return None


# --- one robot: the bridge's keys ----------------------------------------------------------------
def lease_request(robot: str, agent: str) -> str:
    """Where ``agent`` asks the robot's bridge for the lease (claim, renew, release, hand-off).
    The asking agent's id is in the key, so an access-control rule can bind it to that agent's
    certificate; the bridge refuses a request whose payload names another agent."""
    return f"{ROOT}/robot/{check_id('robot', robot)}/lease/request/{check_id('agent', agent)}"


def lease_requests(robot: str) -> str:
    """The bridge's queryable: every agent's lease requests for one robot."""
    return f"{ROOT}/robot/{check_id('robot', robot)}/lease/request/*"


def lease(robot: str) -> str:
    """Lease state, published by the bridge on every change and as a heartbeat."""
    return f"{ROOT}/robot/{check_id('robot', robot)}/lease/state"


def command(robot: str, agent: str) -> str:
    """Velocity commands of one agent to one robot (the agent's id in the key, as for lease requests)."""
    return f"{ROOT}/robot/{check_id('robot', robot)}/cmd/{check_id('agent', agent)}"


def commands(robot: str) -> str:
    """The bridge's subscription: every agent's commands to one robot."""
    return f"{ROOT}/robot/{check_id('robot', robot)}/cmd/*"


def _robot_leaf_agent(key: object, leaf: tuple[str, ...]) -> tuple[str, str] | None:
    parts = str(key).split("/")
    n = len(leaf)
    if len(parts) == 4 + n and parts[:2] == [ROOT, "robot"] and tuple(parts[3:3 + n]) == leaf and \
            _ID_RE.match(parts[2]) and _ID_RE.match(parts[-1]):
        return parts[2], parts[-1]
    return None


def of_command_key(key: object) -> tuple[str, str] | None:
    """(robot, agent) of an ``odvs/robot/<r>/cmd/<agent>`` key, or None for any other shape."""
    return _robot_leaf_agent(key, ("cmd",))


def of_lease_request_key(key: object) -> tuple[str, str] | None:
    """(robot, agent) of an ``odvs/robot/<r>/lease/request/<agent>`` key, or None (a wildcard, say)."""
    return _robot_leaf_agent(key, ("lease", "request"))


def forwarded(robot: str) -> str:
    return f"{ROOT}/robot/{check_id('robot', robot)}/forwarded"


def estop(robot: str) -> str:
    return f"{ROOT}/robot/{check_id('robot', robot)}/estop"


def goal(robot: str) -> str:
    return f"{ROOT}/robot/{check_id('robot', robot)}/goal"


def goal_status(robot: str, sender: str) -> str:
    """Where ``sender`` (an agent id, or an operator node's name) reports on goals of ``robot``: the
    id is in the key so that the site ACL lets only that node write it."""
    return f"{ROOT}/robot/{check_id('robot', robot)}/goal_status/{check_id('agent', sender)}"


def goal_statuses(robot: str) -> str:
    """Every sender's goal statuses for ``robot`` (subscribers)."""
    return f"{ROOT}/robot/{check_id('robot', robot)}/goal_status/*"


def of_goal_status_key(key: object) -> tuple[str, str] | None:
    """(robot, sender) of an ``odvs/robot/<r>/goal_status/<sender>`` key, or None for any other shape."""
    return _robot_leaf_agent(key, ("goal_status",))


# --- the simulated world -------------------------------------------------------------------------
def sim_cmd_vel(robot: str) -> str:
    """Wheel velocities from the bridge's simulated-platform driver to the world."""
    return f"{ROOT}/sim/robot/{check_id('robot', robot)}/cmd_vel"


def sim_truth(robot: str) -> str:
    """Ground truth, for evaluation and viewers only: no agent may subscribe to it."""
    return f"{ROOT}/sim/robot/{check_id('robot', robot)}/truth"


def sim_control(robot: str) -> str:
    """Operator requests to the world (place the robot), for tests and the demo's operator."""
    return f"{ROOT}/sim/robot/{check_id('robot', robot)}/control"


# --- policies ------------------------------------------------------------------------------------
def policy(origin: str) -> str:
    """Latest policy record of one origin (an agent id, or ``pushed-<id prefix>``)."""
    return f"{ROOT}/policy/{check_id('policy origin', origin)}"


ALL_POLICIES: Final = f"{ROOT}/policy/*"


def origin_of_policy_key(key: str) -> str | None:
    parts = str(key).split("/")
    if len(parts) == 3 and parts[:2] == [ROOT, "policy"] and _ID_RE.match(parts[2]):
        return parts[2]
    return None


_POLICY_ID_RE: Final = re.compile(r"sha256:([0-9a-f]{64})\Z")


def pushed_origin(policy_id: str) -> str:
    """Origin name of a pushed record: ``pushed-`` and the first 12 hex digits of its id
    (a policy_id is ``sha256:`` and 64 lowercase hex digits; anything else is refused)."""
    m = _POLICY_ID_RE.match(policy_id) if isinstance(policy_id, str) else None
    if m is None:
        raise BadIdError(f"policy id {policy_id!r:.80}: expected 'sha256:' and 64 lowercase hex digits")
    return f"pushed-{m.group(1)[:12]}"
