"""A test's own Zenoh session playing the peers of a robot bridge: the agents (liveliness tokens,
lease queries, commands) and the simulated world (the bridge's cmd_vel for the platform), and
recording what the bridge publishes (lease states, forwarded commands). Shared by the bridge's
process and recording tests."""
from __future__ import annotations

import contextlib
import threading
import time

from protocol import keys
from protocol.messages import (Command, Forwarded, LeaseReply, LeaseRequest, LeaseState, WheelCommand, decode,
                               encode)
from runtime.wait import WaitTimeout, wait_until
from runtime.session import SessionConfig, free_port, open_session, wait_for_peers

PERIOD_S = 0.05  # the agents' command period in ``drive``
HEARD_S = 10.0  # default bound for a lease state to be heard (they come at least every heartbeat)


class BridgePeers:
    def __init__(self, bridge_endpoint: str, robot: str = "r1") -> None:
        self.robot = robot
        self.session = open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{free_port()}",),
                                                  connect=(bridge_endpoint,)))
        self.states: list[tuple[float, LeaseState]] = []  # (monotonic time heard, state)
        self.wheels: list[tuple[float, WheelCommand]] = []
        self.forwarded: list[Forwarded] = []
        self.tokens: dict[str, object] = {}
        self.seq: dict[str, int] = {}
        s = self.session
        self._subs = [
            s.declare_subscriber(keys.lease(robot), lambda x: self.states.append(
                (time.monotonic(), decode(LeaseState, x.payload.to_bytes())))),
            s.declare_subscriber(keys.sim_cmd_vel(robot), lambda x: self.wheels.append(
                (time.monotonic(), decode(WheelCommand, x.payload.to_bytes())))),
            s.declare_subscriber(keys.forwarded(robot), lambda x: self.forwarded.append(
                decode(Forwarded, x.payload.to_bytes()))),
        ]
        assert wait_for_peers(s, 1, 20.0), "the bridge's session was not reached"
        self.wait_bridge_token(20.0)
        # declarations reach us before the token does; one heartbeat proves the data path too
        wait_until(lambda: self.states, HEARD_S, "a first LeaseState from the bridge")

    @property
    def lease_states(self) -> list[LeaseState]:
        return [m for _, m in list(self.states)]

    def wait_bridge_token(self, timeout_s: float) -> None:
        wait_until(lambda: any(r.ok is not None for r in self.session.liveliness().get(
            keys.alive_bridge(self.robot), timeout=0.5)), timeout_s, f"the liveliness token of {self.robot}'s bridge", 0.05)

    def close(self) -> None:
        self.tokens.clear()
        for sub in self._subs:
            sub.undeclare()
        self.session.close()

    # agents -----------------------------------------------------------------------------------------
    def join(self, agent: str) -> None:
        self.tokens[agent] = self.session.liveliness().declare_token(keys.alive_agent(agent))

    def leave(self, agent: str) -> None:
        self.tokens.pop(agent).undeclare()

    def request(self, agent: str, op: str, epoch: int = 0, successor: str | None = None,
                payload: bytes | None = None) -> LeaseReply:
        body = payload if payload is not None else encode(
            LeaseRequest(robot=self.robot, agent=agent, op=op, epoch=epoch, successor=successor))
        replies = list(self.session.get(keys.lease_request(self.robot, agent), payload=body, timeout=3.0))
        assert len(replies) == 1 and replies[0].ok is not None, f"{op}: replies {replies!r}"
        return decode(LeaseReply, replies[0].ok.payload.to_bytes())

    def claim(self, agent: str, timeout_s: float = 10.0) -> LeaseReply:
        """Claim, retrying only while the bridge has not yet seen this agent's token, or refuses for
        the claim budget those retries spent (bounded); the last reply."""
        last: list[LeaseReply] = []

        def answered() -> bool:
            last[:] = [self.request(agent, "claim")]
            return last[0].ok or not ("liveliness" in last[0].reason or last[0].reason.startswith("rate limited"))
        try:
            wait_until(answered, timeout_s, f"the bridge to see {agent}'s token", 0.02)
        except WaitTimeout:
            pass  # the caller asserts on the refusal
        return last[0]

    def command(self, agent: str, epoch: int, v: float, w: float) -> None:
        self.seq[agent] = self.seq.get(agent, 0) + 1
        now = time.time()
        self.session.put(keys.command(self.robot, agent), encode(Command(
            robot=self.robot, agent=agent, epoch=epoch, seq=self.seq[agent], v=v, w=w, t_wall=now,
            rx_wall=now - 0.01)))

    def drive(self, agent: str, epoch: int, v: float, w: float, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.command(agent, epoch, v, w)
            time.sleep(PERIOD_S)  # pacing: one command per control period

    def state_after(self, t: float, pred, timeout_s: float = HEARD_S, what: str = "a lease state") -> LeaseState:
        """The first state heard at or after monotonic time t that satisfies pred (``WaitTimeout``
        naming ``what`` and the last state heard otherwise)."""
        return wait_until(lambda: next((m for (ta, m) in list(self.states) if ta >= t and pred(m)), None), timeout_s,
                          what, detail=lambda: self.states[-1][1] if self.states else "none heard")

    def heard(self, pred, timeout_s: float = HEARD_S, what: str = "a lease state") -> LeaseState:
        """The first LeaseState heard from now on that satisfies pred."""
        return self.state_after(time.monotonic(), pred, timeout_s, what)


@contextlib.contextmanager
def bridge_in_thread(cfg, session_cfg, **run_kwargs):
    """``robot_bridge.node.run_bridge(cfg, session_cfg, **run_kwargs)`` in a thread: waits for its
    ready callback, yields a dict that gets the bridge's ``summary`` once it has stopped, then stops
    and joins it (bounded); an exception in the bridge fails the test."""
    from robot_bridge.node import run_bridge

    stop, ready, result = threading.Event(), threading.Event(), {}

    def main() -> None:
        try:
            result["summary"] = run_bridge(cfg, session_cfg, stop_event=stop, on_ready=lambda info: ready.set(),
                                           **run_kwargs)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            result["error"] = exc
            ready.set()

    thread = threading.Thread(target=main, name="bridge", daemon=True)
    thread.start()
    try:
        assert ready.wait(20.0) and "error" not in result, result
        yield result
    finally:
        stop.set()
        thread.join(20.0)
    assert not thread.is_alive(), "the bridge thread did not stop"
    assert "error" not in result, result
