"""The Vision Agent's controller (agent.controller), alone: pure, decision traces of whole
scenarios compared with committed golden files, properties over random inputs, and the decisions
that used to need a whole agent process.

Golden traces: each scenario runs agents in ``tests/controller_sim.FloorSim`` (cameras on a floor,
the robot bridge's own ``Arbiter`` as the lease authority, the trained table), seeded, and writes
one line per step that did something: time, agent, what it saw, phase before -> after, what it
decided. The result must equal ``tests/data/controller_traces/<scenario>.txt``; a change of
behaviour shows as a diff of that file. To accept a deliberate change, regenerate with

    ODVS_WRITE_TRACES=1 .venv/bin/python -m pytest -q tests/test_controller.py -k golden

and review the diff before committing it.
"""
from __future__ import annotations

import ast
import math
import os
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from controller_sim import Camera, FloorSim, floor_point, phase_name  # noqa: E402

from agent.config import preset  # noqa: E402
from agent.controller import Controller, Phase  # noqa: E402
from agent.handover import OverlapGraph  # noqa: E402
from agent.online import OnlineConfig, live_learning  # noqa: E402
from agent.policy_file import load_policy  # noqa: E402
from agent.control import ControlConfig  # noqa: E402
from agent.situation import HOLDING_PHASES, REQUEST_PHASES, Decision, Lease, PolicyRef, Situation  # noqa: E402
from protocol import messages as m  # noqa: E402

TRACES = HERE / "data" / "controller_traces"
WRITE = os.environ.get("ODVS_WRITE_TRACES") == "1"
LINE3 = [Camera("va1", 0.0, 0.0), Camera("va2", 5.0, 0.0), Camera("va3", 10.0, 0.0)]


def line_of_three(**kw) -> FloorSim:
    sim = FloorSim([replace(c) for c in LINE3], kw.pop("robot", (-1.0, 0.3, 0.0)), **kw)
    sim.add_gate("va1", "va2", 2.5, 0.3)
    sim.add_gate("va2", "va3", 7.5, -0.3)
    return sim


def phase_of(sim: FloorSim, agent: str) -> str:
    return phase_name(sim.agents[agent].controller)


# --- the scenarios ----------------------------------------------------------------------------------
def goal_in_own_view() -> FloorSim:
    """One camera; the goal lies in its own image: claim, drive there, reached."""
    sim = FloorSim([Camera("va1", 0.0, 0.0)], (1.0, 0.6, 2.5))
    sim.send_goal("g1", "va1", -0.4, -0.3)
    sim.run(120, until=lambda s: s.goal is None)
    return sim


def goal_two_views_away() -> FloorSim:
    """Three cameras in a line; the goal lies in va3's image, the robot in va1's only: va1 drives to
    its gate towards va2 and hands over, va2 to its gate towards va3, va3 to the goal."""
    sim = line_of_three()
    sim.send_goal("g1", "va3", 10.5, 0.5)
    sim.run(300, until=lambda s: s.goal is None)
    return sim


def successor_blind_at_gate() -> FloorSim:
    """va2's lens is covered when the robot reaches va1's gate: va1 holds it there for
    handoff_wait_decisions decisions, takes it on a detour, comes back; va2 sees again: hand-over."""
    sim = line_of_three()
    sim.agents["va2"].camera.blind = True
    sim.send_goal("g1", "va2", 5.5, 0.5)
    sim.run(200, until=lambda s: s.agents["va1"].controller.episode is not None
            and s.agents["va1"].controller.episode.kind == "detour")
    sim.agents["va2"].camera.blind = False
    sim.run(300, until=lambda s: s.goal is None)
    return sim


def lease_lost_during_rim_turn() -> FloorSim:
    """The robot at va1's rim heading out: va1 turns it inwards first. Mid-turn the bridge goes
    silent (no lease state): the lease is no longer confirmed, the turn is over, va1 stops driving;
    the lease lapses at the bridge; when the bridge speaks again va1 claims anew and turns again."""
    sim = FloorSim([Camera("va1", 0.0, 0.0)], (0.0, 0.0, 0.0))
    x, y = floor_point(sim.cfg, sim.agents["va1"].camera, 320.0 + 233.0, 240.0)
    sim.pose = [x, y, 0.25]  # heading out, a little left of the outward radial
    sim.send_goal("g1", "va1", -0.5, 0.0)
    sim.run(3, until=lambda s: s.agents["va1"].controller.driving.rim.steps >= 2)
    sim.lease_heartbeat = False
    sim.run(2.5)
    sim.lease_heartbeat = True
    sim.run(10, until=lambda s: s.agents["va1"].controller.episode is not None)
    return sim


def camera_stops_mid_episode() -> FloorSim:
    """va1's camera stops sending frames in the middle of a goal episode: after frame_timeout_s it
    lets go of the robot; frames come back and it claims and drives again."""
    sim = FloorSim([Camera("va1", 0.0, 0.0)], (1.0, 0.6, 2.5))
    sim.send_goal("g1", "va1", -0.4, -0.3)
    sim.run(4)
    sim.agents["va1"].camera.silent = True
    sim.run(1.5)
    sim.agents["va1"].camera.silent = False
    sim.run(6)
    return sim


def better_route_appears() -> FloorSim:
    """Three cameras in a triangle, only the gates va1-va2 and va2-va3 known; the goal in va3's
    image. va1 drives towards its gate to va2; a gate between va1 and va3 is found meanwhile: the
    route shortens, the episode towards va2 gives way to one towards va3's gate."""
    cams = [Camera("va1", 0.0, 0.0), Camera("va2", 5.0, 0.0), Camera("va3", 2.5, 4.5)]
    sim = FloorSim(cams, (-1.0, -0.5, 0.0))
    sim.add_gate("va1", "va2", 2.5, -0.4)
    sim.add_gate("va2", "va3", 4.2, 2.5)
    sim.send_goal("g1", "va3", 2.5, 5.0)
    sim.run(5)
    sim.add_gate("va1", "va3", 1.0, 2.2)
    sim.run(60, until=lambda s: s.agents["va1"].controller.handovers > 0)
    return sim


def pushed_policy_mid_episode() -> FloorSim:
    """A pushed policy arrives in the middle of a goal episode: the episode ends (abandoned: it
    learnt on the old table), the next decision begins a new one on the new table."""
    sim = FloorSim([Camera("va1", 0.0, 0.0)], (1.0, 0.6, 2.5))
    sim.send_goal("g1", "va1", -0.4, -0.3)
    sim.run(4)
    sim.push_policy(sim.policy.q * 0.5)  # the same greedy choices, another table
    sim.run(2)
    return sim


def robot_lost_at_rim() -> FloorSim:
    """The robot is carried out of va1's view from near its rim in the middle of an episode: the
    episode ends as "left the view" (a terminal failure the table learns from) and va1 lets go."""
    sim = FloorSim([Camera("va1", 0.0, 0.0)], (0.0, 0.0, 0.0))
    x, y = floor_point(sim.cfg, sim.agents["va1"].camera, 320.0, 240.0 - 234.0)
    sim.pose = [x, y, math.pi]  # along the rim
    sim.send_goal("g1", "va1", 0.3, 0.3)
    sim.run(1.0)
    sim.pose = [sim.pose[0] * 3.0, sim.pose[1] * 3.0, sim.pose[2]]  # carried out of the view
    sim.run(2)
    return sim


def occluded_then_abandoned() -> FloorSim:
    """An occluder hides the robot twice: for 3 decisions (the episode waits, holding the robot,
    then goes on) and for occlusion_frames decisions (the episode is abandoned; unseen that long
    between episodes, va1 lets go)."""
    sim = FloorSim([Camera("va1", 0.0, 0.0)], (1.0, 0.6, 2.5))
    sim.send_goal("g1", "va1", -0.4, -0.3)
    sim.run(3)
    sim.agents["va1"].camera.blind = True
    sim.run(1.5)
    sim.agents["va1"].camera.blind = False
    sim.run(2)
    sim.agents["va1"].camera.blind = True
    sim.run(6)
    return sim


def practice_hands_to_inner_peer() -> FloorSim:
    """No goal: va1 practises (its LEM curriculum's first mission, D4 targets); va2, whose lens was
    covered when va1 claimed, sees the robot a zone more inner: va1's episode ends at its own gate
    towards va2, where va2's sighting is corroborated, and va2 gets the robot."""
    cams = [Camera("va1", 0.0, 0.0), Camera("va2", 2.0, 0.0, blind=True)]
    sim = FloorSim(cams, (1.6, 0.2, 1.0))
    sim.add_gate("va1", "va2", 1.5, 0.21)  # where the episode ends (its target, pixel 446,258)
    sim.run(1)
    sim.agents["va2"].camera.blind = False
    sim.run(120, until=lambda s: s.agents["va1"].controller.handovers > 0)
    sim.run(1)
    return sim


def practice_keeps_the_robot_from_an_uncorroborated_peer() -> FloorSim:
    """As practice_hands_to_inner_peer, but va1's gate towards va2 lies 0.5 m off where its episode
    ends: va2's more inner sighting cannot be corroborated there, so va1 keeps the robot, goes on
    practising and warns of a contradicted sighting (once per peer per contradicted_warn_s)."""
    cams = [Camera("va1", 0.0, 0.0), Camera("va2", 2.0, 0.0, blind=True)]
    sim = FloorSim(cams, (1.6, 0.2, 1.0))
    sim.add_gate("va1", "va2", 1.0, 0.0)
    sim.run(1)
    sim.agents["va2"].camera.blind = False
    def ended_three(s: FloorSim) -> bool:
        return sum(1 for ln in s.trace if ln.agent == "va1" and any("episode ended" in d for d in ln.did)) >= 3
    sim.run(60, until=ended_three)
    return sim


SCENARIOS = {f.__name__: f for f in (goal_in_own_view, goal_two_views_away, successor_blind_at_gate,
                                     lease_lost_during_rim_turn, camera_stops_mid_episode, better_route_appears,
                                     pushed_policy_mid_episode, robot_lost_at_rim, occluded_then_abandoned,
                                     practice_hands_to_inner_peer,
                                     practice_keeps_the_robot_from_an_uncorroborated_peer)}


@pytest.fixture(scope="module")
def runs() -> dict[str, FloorSim]:
    return {name: make() for name, make in SCENARIOS.items()}


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_golden_trace(name, runs):
    sim = runs[name]
    doc = " ".join(SCENARIOS[name].__doc__.split())
    head = "".join(f"# {ln}\n" for ln in textwrap.wrap(f"{name}: {doc}", 100))
    got = head + "#   time agent saw (u,v px; heading deg; zone) lease  phase before -> after  what it decided\n" + sim.text()
    path = TRACES / f"{name}.txt"
    if WRITE:
        TRACES.mkdir(parents=True, exist_ok=True)
        path.write_text(got)
    assert path.exists(), f"{path} is missing: run with ODVS_WRITE_TRACES=1 to write it"
    assert got == path.read_text(), f"the decisions of {name} changed: diff {path} against a fresh run"


def test_the_scenarios_show_what_they_are_named_for(runs):
    """The traces are golden only if they hold what they claim; checked here from the run itself."""
    def said(sim, agent, words):
        return [ln for ln in sim.trace if ln.agent == agent and any(words in d for d in ln.did)]

    s = runs["goal_in_own_view"]
    assert s.goal is None and said(s, "va1", "goal g1 reached")
    s = runs["goal_two_views_away"]
    assert s.goal is None and said(s, "va1", "handed r1 to va2") and said(s, "va2", "handed r1 to va3")
    assert said(s, "va3", "goal g1 reached")
    s = runs["successor_blind_at_gate"]
    waits = [ln for ln in s.trace if ln.agent == "va1" and ln.after == "gate_wait"]
    assert waits and said(s, "va1", "handed r1 to va2") and s.goal is None
    assert [ln.after for ln in s.trace if ln.agent == "va1"].count("episode:detour") >= 1
    s = runs["lease_lost_during_rim_turn"]
    after = [ln.after for ln in s.trace if ln.agent == "va1"]
    assert "rim_turn" in after and after.index("watching") > after.index("rim_turn")
    assert len(said(s, "va1", "claim: ok")) == 2
    s = runs["camera_stops_mid_episode"]
    assert said(s, "va1", "no frame for") and said(s, "va1", "release: ok") and len(said(s, "va1", "claim: ok")) == 2
    s = runs["better_route_appears"]
    assert said(s, "va1", "routing ->va2") and said(s, "va1", "routing ->va3") and said(s, "va1", "route changed")
    assert said(s, "va1", "handed r1 to va3")
    s = runs["pushed_policy_mid_episode"]
    assert said(s, "va1", "abandoned: a new policy") and s.agents["va1"].controller.driving.generation == 1
    s = runs["robot_lost_at_rim"]
    assert said(s, "va1", "ended: left_view") and said(s, "va1", "release: ok")
    s = runs["occluded_then_abandoned"]
    assert said(s, "va1", "abandoned: robot occluded") and said(s, "va1", "not seen any more")
    s = runs["practice_hands_to_inner_peer"]
    assert said(s, "va1", "practice episode ended") and said(s, "va1", "handed r1 to va2")
    assert not said(s, "va1", "contradicted") and s.agents["va1"].controller.contradicted == {}
    s = runs["practice_keeps_the_robot_from_an_uncorroborated_peer"]
    ended = said(s, "va1", "practice episode ended")
    assert len(ended) == 3 and not said(s, "va1", "handoff") and s.arbiter.holder == "va1"
    assert s.agents["va1"].controller.contradicted["va2"] >= 2  # counted at the episodes' ends
    assert 1 <= len(said(s, "va1", "contradicted sighting: va2")) <= 1 + s.t // CONTROL.contradicted_warn_s


def test_one_controller_at_a_time_and_every_command_under_its_grant(runs):
    """In every scenario: the bridge accepted commands from one agent per epoch, epochs only grow,
    and no agent sent a command unless its view said it holds the lease."""
    for name, sim in runs.items():
        for agent, s, d in sim.decisions:
            if d.command is not None:
                assert s.lease.holding and s.lease.epoch >= 1, f"{name}: {agent} commanded without the lease"
        assert sim.arbiter.counters["fenced"] == 0, f"{name}: a command of a past epoch reached the bridge"


# --- properties over random inputs ------------------------------------------------------------------
CFG = live_learning(preset("paper"))  # what a live agent with the paper preset learns with
Q = load_policy("tests/data/controller_policy.npz", expected_layout=CFG.layout_id).q  # fixed, as the traces
CONTROL = ControlConfig()
ONLINE = OnlineConfig()
PEERS = ("va2", "va3")


def _graph() -> OverlapGraph:
    g = OverlapGraph()
    g.update(m.GateReport(agent="va1", t=0.0, gates=(m.Gate(peer="va2", u=470.0, v=250.0, peer_u=170.0, peer_v=250.0,
                                                             zone=4, peer_zone=4, samples=5),)))
    g.update(m.GateReport(agent="va2", t=0.0, gates=(m.Gate(peer="va3", u=480.0, v=230.0, peer_u=160.0, peer_v=230.0,
                                                             zone=4, peer_zone=4, samples=5),)))
    return g


frame = hs.fixed_dictionaries({
    "frame": hs.sampled_from(["seen"] * 6 + ["unseen", "unseen", "none"]),
    "r": hs.floats(5.0, 245.0), "az": hs.floats(-math.pi, math.pi), "hd": hs.floats(-math.pi, math.pi),
    "conf": hs.sampled_from([0.9, 0.9, 0.9, 0.3]),
    "lease": hs.sampled_from(["held"] * 6 + ["free", "other", "estop", "held_new_epoch"]),
    "goal": hs.sampled_from([None, None, "own", "va2", "va3", "va3"]),
    "peer": hs.sampled_from([None, None, "va2", "va3"]), "peer_zone": hs.integers(0, 4),
    "reply": hs.booleans(), "dt": hs.sampled_from([0.1, 0.25, 0.5, 0.5, 1.0]),
    "push": hs.sampled_from([False] * 15 + [True]),
})


def _run_random(frames: list[dict]):
    """Feed one controller (va1) a random sequence of situations; yield (controller, situation,
    decision, phase before) for each step, and for each lease reply (with the step's situation:
    the reply itself may have changed the lease; ``Decision.request`` None tells them apart)."""
    c = Controller("va1", "r1", CFG, CONTROL, ONLINE, seed=3, now=0.0)
    graph, t, epoch, generation = _graph(), 0.0, 1, 0
    for f in frames:
        t += f["dt"]
        if f["lease"] == "held_new_epoch":
            epoch += 1
        lease = {"held": Lease(True, epoch, False), "held_new_epoch": Lease(True, epoch, False),
                 "free": Lease(False, epoch, True), "other": Lease(False, epoch, False),
                 "estop": Lease(False, epoch, False)}[f["lease"]]
        det = None
        if f["frame"] != "none":
            seen = f["frame"] == "seen"
            u, v = 320 + f["r"] * math.cos(f["az"]), 240 + f["r"] * math.sin(f["az"])
            det = m.Detection(agent="va1", robot="r1", seq=1, frame_seq=1, t=t, seen=seen, u=u if seen else 0.0,
                              v=v if seen else 0.0, heading=f["hd"] if seen else 0.0,
                              confidence=f["conf"] if seen else 0.0, radius_px=f["r"] if seen else 0.0,
                              zone=int(CFG.state.zone(f["r"])) if seen else -1)
        goal = None
        if f["goal"] == "own":
            goal = m.Goal(robot="r1", goal_id="g-own", agent="va1", u=400.0, v=200.0, t_wall=0.0)
        elif f["goal"] is not None:
            goal = m.Goal(robot="r1", goal_id=f"g-{f['goal']}", agent=f["goal"], u=300.0, v=300.0, t_wall=0.0)
        peers = {}
        if f["peer"] is not None:
            peers[f["peer"]] = m.Detection(agent=f["peer"], robot="r1", seq=1, frame_seq=1, t=t, seen=True, u=200.0,
                                           v=240.0, heading=0.0, confidence=0.9, radius_px=120.0, zone=f["peer_zone"])
        if f["push"]:
            generation += 1
        s = Situation(now=t, detection=det, lease=lease, goal=goal, peers=peers, teammates=frozenset(PEERS),
                      graph=graph, policy=PolicyRef(generation, Q))
        before = c.phase
        d = c.step(s)
        yield c, s, d, before
        if d.request is not None:
            before = c.phase
            d2 = c.on_lease_reply(d.request, f["reply"], epoch + 1 if f["reply"] and d.request.op == "claim" else epoch)
            if f["reply"] and d.request.op == "claim":
                epoch += 1
            yield c, s, d2, before


PROPS = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@PROPS
@given(hs.lists(frame, min_size=1, max_size=120))
def test_never_a_command_without_a_granted_lease_of_the_current_epoch(frames):
    replied = False
    for c, s, d, _ in _run_random(frames):
        if d.command is not None:
            assert s.lease.holding and s.lease.epoch >= 1
        if not s.lease.holding and not replied:
            assert c.phase not in HOLDING_PHASES, f"{c.phase} without the lease"
        replied = d.request is not None


@PROPS
@given(hs.lists(frame, min_size=1, max_size=120))
def test_never_two_tasks_at_once(frames):
    for c, s, d, _ in _run_random(frames):
        drv = c.driving
        assert not (drv.episode is not None and drv.task is not None), "an episode and a held task at once"
        assert (c.phase == Phase.EPISODE) == (drv.episode is not None), f"phase {c.phase}, episode {drv.episode}"
        assert (c.phase == Phase.RIM_TURN) == (drv.task is not None and drv.rim.steps > 0)
        assert d.request is None or d.command is None or d.request.op == "release"
        assert sum(1 for n in d.episodes if n.outcome != "abandoned") <= 1


@PROPS
@given(hs.lists(frame, min_size=1, max_size=160))
def test_no_phase_lasts_longer_than_its_inputs_allow(frames):
    """Counted in decisions (a decision is a step at which the holder decides; frames between are
    keep-alives): a rim turn ends within rim_turn_max_steps, a gate wait within
    handoff_wait_decisions, an episode within max_steps actions (occluded decisions add at most
    occlusion_frames - 1 each); a request's phase never outlives its reply; without the lease no
    holding phase survives the step; a silent camera ends every holding phase."""
    runs = {p: 0 for p in Phase}
    last = None
    silent_since = None
    for c, s, d, before in _run_random(frames):
        assert c.phase not in REQUEST_PHASES or d.request is not None, f"{c.phase} left over after its reply"
        decided = d.command is not None and s.detection is not None and c.phase in HOLDING_PHASES
        if c.phase != last:
            runs = {p: 0 for p in Phase}
            last = c.phase
        if decided:
            runs[c.phase] += 1
        assert runs[Phase.RIM_TURN] <= ONLINE.rim_turn_max_steps + 1
        assert runs[Phase.GATE_WAIT] <= CONTROL.handoff_wait_decisions + 1
        assert runs[Phase.EPISODE] <= 2 * CFG.reward.max_steps * ONLINE.occlusion_frames
        if s.detection is None:
            silent_since = s.now if silent_since is None else silent_since
            if s.now - silent_since > CONTROL.frame_timeout_s + 1.0 and d.request is None:
                assert c.phase not in HOLDING_PHASES or not s.lease.holding
        else:
            silent_since = None


# --- decisions in detail -------------------------------------------------------------------------------
def _own_gate_graph(u: float, v: float, peer: str = "va2") -> OverlapGraph:
    """va1's own learned gate towards ``peer`` at (u, v) in va1's image."""
    g = OverlapGraph()
    g.update(m.GateReport(agent="va1", t=0.0, gates=(m.Gate(peer=peer, u=u, v=v, peer_u=170.0, peer_v=250.0,
                                                             zone=3, peer_zone=3, samples=5),)))
    return g


def _holder(**kw) -> Controller:
    c = Controller("va1", "r1", CFG, CONTROL, kw.pop("online", ONLINE), seed=1, now=0.0, **kw)
    c.driving.use_policy(PolicyRef(0, Q), None)
    return c


def _decide(c: Controller, t: float, r: float, az: float, phi: float, goal=None, lease=Lease(True, 1, False),
            confidence=0.9):
    cx, cy = CFG.camera.cx, CFG.camera.cy
    det = m.Detection(agent="va1", robot="r1", seq=1, frame_seq=1, t=t, seen=True, u=cx + r * math.cos(az),
                      v=cy + r * math.sin(az), heading=math.remainder(az + phi, 2 * math.pi), confidence=confidence,
                      radius_px=r, zone=4)
    return c.step(Situation(now=t, detection=det, lease=lease, goal=goal, teammates=frozenset(),
                            policy=PolicyRef(0, Q)))


def test_a_robot_at_the_rim_heading_out_is_turned_before_the_goal_episode_and_teaches_the_turn_sense():
    """At the rim heading out, the holder sends the rim turn and starts no episode; once the heading
    points inwards the goal episode starts. The heading changes it saw under the jog it commanded
    teach TurnSense (here the image is mirrored, so the first direction was the wrong one)."""
    c = _holder()
    goal = m.Goal(robot="r1", goal_id="g", agent="va1", u=420.0, v=240.0, t_wall=0.0)
    first = _decide(c, 0.0, 236.0, 0.0, 0.2, goal).command  # heading out, left of the radial: slow left turn
    assert first == pytest.approx((0.08, math.radians(60.0)))
    assert c.episode is None and c.rim_turns == 1 and c.phase == Phase.RIM_TURN and c.mode == "goal"
    phi, t, cmd = 0.2, 0.0, first
    for _ in range(ONLINE.rim_turn_max_steps):
        phi -= 0.6 * math.copysign(1.0, cmd[1])  # mirrored: each jog turns the image heading the other way
        t += 0.5
        cmd = _decide(c, t, 236.0, 0.0, phi, goal).command
        if c.episode is not None:
            break
        assert cmd[1] == pytest.approx(first[1])  # one direction for the whole turn
    assert c.turn_sense.sign == -1 and c.turn_sense.observations >= 2
    assert abs(phi) >= math.pi / 2, f"still heading out (phi {phi:.2f}) when the episode started"
    assert c.phase == Phase.EPISODE and c.episode.kind == "goal" and c.driving.rim.steps == 0 and c.rim_turns == 1
    # Within the budget only: a robot that keeps heading out starts its episode after max_steps turns.
    c.driving.abandon("test", Decision())
    c.phase = Phase.READY
    c.driving._sense = None  # (the robot is put back by hand: no evidence from the jump)
    for i in range(ONLINE.rim_turn_max_steps):
        cmd = _decide(c, 10.0 + 0.5 * i, 236.0, 0.0, 0.1, goal).command
        assert c.episode is None and cmd[1] < 0  # learnt: in this image, phi > 0 grows with w < 0
    _decide(c, 10.0 + 0.5 * ONLINE.rim_turn_max_steps, 236.0, 0.0, 0.1, goal)
    assert c.episode is not None and c.rim_turns == 2


def test_a_rim_turn_keeps_the_detour_it_comes_before_and_ends_when_control_is_lost():
    """The detour decided at a gate (the next agent never saw the robot there) is still the episode
    that starts after the rim turn: its target is chosen once. Losing the lease in the middle of a
    turn ends it: no budget or heading evidence carries over to a new grant."""
    c = _holder()
    chosen = []
    c.driving.chooser.choose = lambda *a, **k: chosen.append(a) or (400.0, 240.0, 0)  # an inner target
    cx, cy = CFG.camera.cx, CFG.camera.cy
    g = OverlapGraph()
    g.update(m.GateReport(agent="va1", t=0.0, gates=(m.Gate(peer="va2", u=cx + 230.0, v=cy, peer_u=170.0, peer_v=250.0,
                                                             zone=4, peer_zone=4, samples=5),)))
    goal = m.Goal(robot="r1", goal_id="g", agent="va2", u=300.0, v=300.0, t_wall=0.0)

    def at(t, az, phi, lease=Lease(True, 1, False)):
        det = m.Detection(agent="va1", robot="r1", seq=1, frame_seq=1, t=t, seen=True, u=cx + 230.0 * math.cos(az),
                          v=cy + 230.0 * math.sin(az), heading=math.remainder(az + phi, 2 * math.pi), confidence=0.9,
                          radius_px=230.0, zone=4)
        return c.step(Situation(now=t, detection=det, lease=lease, goal=goal, graph=g, teammates=frozenset(PEERS),
                                policy=PolicyRef(0, Q)))

    for k in range(CONTROL.handoff_wait_decisions):  # at the gate, va2 blind: held still
        assert at(0.5 * k, 0.0, 0.1).command == (0.0, 0.0) and c.phase == Phase.GATE_WAIT
    at(3.0, 0.0, 0.1)  # waited long enough: a detour, but the robot heads out at the rim: turn first
    assert c.phase == Phase.RIM_TURN and c.driving.task.kind == "detour" and len(chosen) == 1
    for i, phi in enumerate((0.6, 1.1)):  # turning left, 0.5 rad a step, 0.1 rad along the rim from the gate
        at(3.5 + 0.5 * i, 0.1, phi)
        assert c.phase == Phase.RIM_TURN and c.driving.task.kind == "detour"
    at(4.5, 0.1, 1.7)  # heading inwards now: the detour's episode begins, towards the target chosen once
    assert c.phase == Phase.EPISODE and c.episode.kind == "detour" and c.rim_turns == 1
    assert c.episode.target == (400.0, 240.0) and len(chosen) == 1 and c.driving.task is None

    # A new turn, then the lease goes (another agent holds the robot now): the turn is over.
    c2 = _holder()
    _decide(c2, 0.0, 236.0, 0.0, 0.1, m.Goal(robot="r1", goal_id="g", agent="va1", u=420.0, v=240.0, t_wall=0.0))
    assert c2.phase == Phase.RIM_TURN and c2.driving.rim.steps == 1 and c2.driving._sense is not None
    d = _decide(c2, 0.5, 236.0, 0.0, 0.1, lease=Lease(False, 1, False), confidence=0.0)
    assert d.command is None and c2.phase == Phase.WATCHING
    assert c2.driving.rim.steps == 0 and c2.driving.task is None and c2.driving._sense is None


def test_the_controller_imports_nothing_of_zenoh_threads_or_clocks():
    """Pure: agent.controller and the modules it decides with import no Zenoh, threading, time,
    sockets or subprocesses (checked on their source, so a lazy import inside a function counts)."""
    banned = {"zenoh", "threading", "time", "socket", "subprocess", "asyncio", "queue", "os", "logging"}
    for name in ("controller", "driving", "situation", "tasks", "episode", "learner", "image_state", "practice",
                 "handover", "sarsa", "online", "state", "lem", "config"):
        tree = ast.parse((HERE.parent / "agent" / f"{name}.py").read_text())
        for node in ast.walk(tree):
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                mods = [node.module or ""]
            for mod in mods:
                assert mod.split(".")[0] not in banned, f"agent/{name}.py imports {mod}"


def test_the_controller_runs_with_zenoh_and_threading_unavailable():
    """In a fresh interpreter where no module of the project may import zenoh, threading, sockets
    or subprocesses, and no module of the agent may import time (third-party libraries such as
    numba still may), the controller loads, decides, and zenoh never gets imported."""
    import subprocess

    code = (
        "import builtins, sys\n"
        "OURS = ('agent', 'protocol', 'worldmodel', 'runtime', 'viewer', 'security', 'robot_bridge', 'simworld')\n"
        "BANNED = ('zenoh', 'threading', 'socket', 'subprocess', 'queue')\n"
        "real = builtins.__import__\n"
        "def guarded(name, globals=None, locals=None, fromlist=(), level=0):\n"
        "    importer = (globals or {}).get('__name__', '')\n"
        "    top = importer.split('.')[0]\n"
        "    banned = BANNED + (('time',) if top == 'agent' else ())\n"
        "    if top in OURS and level == 0 and name.split('.')[0] in banned:\n"
        "        raise ImportError(importer + ' imports ' + name)\n"
        "    return real(name, globals, locals, fromlist, level)\n"
        "builtins.__import__ = guarded\n"
        "from agent.config import preset\n"
        "from agent.controller import Controller\n"
        "from agent.control import ControlConfig\n"
        "from agent.online import OnlineConfig, live_learning\n"
        "from agent.situation import Situation, Lease\n"
        "from protocol.messages import Detection\n"
        "c = Controller('va1', 'r1', live_learning(preset('paper')), ControlConfig(), OnlineConfig())\n"
        "det = Detection(agent='va1', robot='r1', seq=1, frame_seq=1, t=0.0, seen=True, u=400.0, v=240.0,\n"
        "                heading=0.0, confidence=0.9, radius_px=80.0, zone=2)\n"
        "d = c.step(Situation(now=0.0, detection=det, lease=Lease(False, 0, True)))\n"
        "d = c.step(Situation(now=0.5, detection=det._replace(t=0.5) if hasattr(det, '_replace') else det,\n"
        "                     lease=Lease(True, 1, False)))\n"
        "print(c.phase.value, d.command is not None, 'zenoh' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=str(HERE.parent), capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    phase, commanded, zenoh_loaded = out.stdout.split()
    assert phase in ("episode", "rim_turn", "ready") and commanded == "True" and zenoh_loaded == "False"


def test_a_refused_hand_off_goes_on_with_the_next_task_in_the_same_decision():
    """The bridge refuses the hand-off (the successor's token is gone, say): the robot is not left
    on its last command; the decision goes on as if no hand-off were due and a practice episode
    begins at once. (The robot stands at va1's own gate towards va2, so va2's sighting counts.)"""
    cx, cy = CFG.camera.cx, CFG.camera.cy
    graph = _own_gate_graph(cx + 150.0, cy)

    def situation(t, peers):
        det = m.Detection(agent="va1", robot="r1", seq=1, frame_seq=1, t=t, seen=True, u=cx + 150.0, v=cy,
                          heading=0.0, confidence=0.9, radius_px=150.0, zone=3)
        return Situation(now=t, detection=det, lease=Lease(True, 1, False), peers=peers,
                         teammates=frozenset({"va2"}), graph=graph, policy=PolicyRef(0, Q))

    inner = {"va2": m.Detection(agent="va2", robot="r1", seq=1, frame_seq=1, t=0.5, seen=True, u=300.0, v=250.0,
                                heading=0.0, confidence=0.9, radius_px=30.0, zone=0)}
    for ok in (False, True):
        c = _holder()
        c.step(situation(0.0, {}))  # granted: a practice episode begins
        c.driving.abandon("test", Decision())
        c.phase = Phase.READY
        c.driving.router.practised = 1  # an episode of its own already
        d = c.step(situation(0.5, inner))
        assert d.request is not None and d.request.op == "handoff" and d.request.successor == "va2"
        assert d.command is None and c.phase == Phase.HANDING_OVER
        follow = c.on_lease_reply(d.request, ok, 1 if not ok else 2)
        if not ok:
            assert c.phase == Phase.EPISODE and c.episode.kind == "practice" and follow.command is not None
            assert follow.started is not None and c.handovers == 0
        else:  # granted: nothing more is driven by this agent
            assert c.phase == Phase.WATCHING and follow.command is None and c.handovers == 1 and c.episode is None


def test_a_goal_without_a_route_is_said_once_and_the_robot_is_driven_as_without_one():
    """A goal in va3's image while va1 knows no gate: va1 says so once per grant (its client prints
    it), and practises (how gates are found) instead of holding the robot still for ever; once a
    route exists the goal is pursued."""
    c = _holder()
    goal = m.Goal(robot="r1", goal_id="g9", agent="va3", u=330.0, v=300.0, t_wall=0.0)
    d = c.step(Situation(now=0.0, detection=_det(0.0), lease=Lease(True, 1, False), goal=goal,
                         teammates=frozenset({"va3"}), policy=PolicyRef(0, Q)))
    said = [u for u in d.goal_updates if u.goal_id == "g9"]
    assert len(said) == 1 and said[0].state == "routing" and said[0].next_agent is None
    assert said[0].detail.startswith("no route from va1 to va3 yet (0 gates known)")
    assert c.episode is not None and c.episode.kind == "practice"
    for t in (0.5, 1.0, 1.5):  # the same grant: not said again
        d = c.step(Situation(now=t, detection=_det(t), lease=Lease(True, 1, False), goal=goal,
                             teammates=frozenset({"va3"}), policy=PolicyRef(0, Q)))
        assert not [u for u in d.goal_updates if u.detail.startswith("no route")]
    # gates found: the practice episode gives way to the goal's route (towards va2's gate)
    d = c.step(Situation(now=2.0, detection=_det(2.0), lease=Lease(True, 1, False), goal=goal, graph=_graph(),
                         teammates=frozenset({"va2", "va3"}), policy=PolicyRef(0, Q)))
    assert c.episode is not None and c.episode.kind == "gate" and c.episode.key == "va2"
    assert [(u.state, u.next_agent) for u in d.goal_updates] == [("routing", "va2")]


def test_a_replaced_goal_is_reported_cancelled_to_its_client():
    c = _holder()
    d = c.step(Situation(now=0.0, detection=_det(0.0), lease=Lease(True, 1, False), replaced=(("g1", "g2"),),
                         policy=PolicyRef(0, Q)))
    assert [(u.goal_id, u.state, u.detail) for u in d.goal_updates][:1] == [("g1", "cancelled", "replaced by g2")]


def _det(t: float) -> m.Detection:
    cx, cy = CFG.camera.cx, CFG.camera.cy
    return m.Detection(agent="va1", robot="r1", seq=1, frame_seq=1, t=t, seen=True, u=cx + 120.0, v=cy,
                       heading=math.pi, confidence=0.9, radius_px=120.0, zone=4)


# --- claims and hand-overs that need corroboration ----------------------------------------------------------
def _seen_at(agent: str, t: float, u: float, v: float, zone: int) -> m.Detection:
    r = math.hypot(u - CFG.camera.cx, v - CFG.camera.cy)
    return m.Detection(agent=agent, robot="r1", seq=1, frame_seq=1, t=t, seen=True, u=u, v=v, heading=0.0,
                       confidence=0.9, radius_px=r, zone=zone)


def _watching(t: float, peers: dict, graph: OverlapGraph, goal=None) -> Situation:
    cx, cy = CFG.camera.cx, CFG.camera.cy
    return Situation(now=t, detection=_seen_at("va1", t, cx + 150.0, cy, 3), lease=Lease(False, 0, True), goal=goal,
                     peers=peers, teammates=frozenset({"va2"}), graph=graph, policy=PolicyRef(0, Q))


def _rogue(t: float) -> dict:
    return {"va2": _seen_at("va2", t, 330.0, 245.0, 0)}  # "a zone more inner": it would be preferred


def test_an_uncorroborated_peer_sighting_does_not_make_a_non_holder_hold_back():
    """va1 sees the robot, the lease is free, va2 says it sees the robot in its innermost zone. The
    robot is not at va1's own gate towards va2 (none learned; or va2's report claims one, which is
    va2's word; or va1's gate lies elsewhere): va1 claims as if va2 did not see it. Only the last
    contradicts what va1 knows (where the views overlap): counted and said; without a gate of its
    own towards va2 (every agent at start-up) it is not. At its own gate towards va2 the sighting is
    corroborated: va1 holds back."""
    cx, cy = CFG.camera.cx, CFG.camera.cy
    told = OverlapGraph()  # va2's own report puts a gate exactly where va1 sees the robot
    told.update(m.GateReport(agent="va2", t=0.0, gates=(m.Gate(peer="va1", u=330.0, v=245.0, peer_u=cx + 150.0,
                                                               peer_v=cy, zone=0, peer_zone=3, samples=50),)))
    for graph, counted in ((OverlapGraph(), False), (told, False), (_own_gate_graph(cx + 100.0, cy), True)):
        c = _holder()
        d = c.step(_watching(0.0, _rogue(0.0), graph))
        assert d.request is not None and d.request.op == "claim" and c.phase == Phase.CLAIMING
        warn = [e for e in d.events if "contradicted sighting" in e.text]
        if not counted:
            assert c.contradicted == {} and not warn
            continue
        assert c.contradicted == {"va2": 1}
        assert len(warn) == 1 and warn[0].level == "WARN" and "va2" in warn[0].text and "holding back" in warn[0].text
    c = _holder()  # corroborated: within the at-gate distance of va1's own gate towards va2
    d = c.step(_watching(0.0, _rogue(0.0), _own_gate_graph(cx + 150.0 + 0.9 * CFG.state.d_edges_px[1], cy)))
    assert d.request is None and c.phase == Phase.WATCHING and c.contradicted == {}
    c = _holder()  # a peer that would not be preferred anyway is no contradiction
    d = c.step(_watching(0.0, {"va2": _seen_at("va2", 0.0, 100.0, 240.0, 4)}, OverlapGraph()))
    assert d.request is not None and d.request.op == "claim" and c.contradicted == {}


def test_an_uncorroborated_peer_sighting_does_not_make_a_holder_hand_over():
    """va1 holds the robot between practice episodes; va2 says it sees it a zone more inner. Away
    from va1's own gate towards va2 va1 keeps the robot and practises on; at the gate it hands over."""
    cx, cy = CFG.camera.cx, CFG.camera.cy
    for graph, handed in ((OverlapGraph(), None), (_own_gate_graph(cx + 100.0, cy), False),
                          (_own_gate_graph(cx + 150.0, cy), True)):
        c = _holder()
        held = lambda t: Situation(now=t, detection=_seen_at("va1", t, cx + 150.0, cy, 3), lease=Lease(True, 1, False),
                                   peers=_rogue(t), teammates=frozenset({"va2"}), graph=graph, policy=PolicyRef(0, Q))
        c.step(held(0.0))
        c.driving.abandon("test", Decision())
        c.phase = Phase.READY
        c.driving.router.practised = 1  # an episode of its own already
        d = c.step(held(0.5))
        if handed:
            assert d.request is not None and d.request.successor == "va2" and c.contradicted == {}
        else:  # kept; counted only against a gate of its own (None: no gate towards va2 yet)
            assert d.request is None and c.phase == Phase.EPISODE and c.episode.kind == "practice"
            counted = handed is False
            assert (c.contradicted == {"va2": 1}) == counted
            assert bool([e for e in d.events if "contradicted sighting" in e.text]) == counted


def test_on_a_route_the_next_agent_gets_the_robot_at_the_gate_not_earlier_on_its_word():
    """A goal in va2's image: va1 drives to its gate towards va2. va2 says it already sees the robot
    a zone more inner while the robot is still far from that gate: va1 does not hand over (the two
    sightings cannot both be true there) and drives on; at the gate it hands over."""
    cx, cy = CFG.camera.cx, CFG.camera.cy
    gate_u = cx + 200.0
    graph = _own_gate_graph(gate_u, cy)
    goal = m.Goal(robot="r1", goal_id="g", agent="va2", u=300.0, v=300.0, t_wall=0.0)
    inner = {"va2": _seen_at("va2", 0.0, 250.0, 240.0, 1)}
    c = _holder()
    d = c.step(Situation(now=0.0, detection=_seen_at("va1", 0.0, cx + 120.0, cy, 3), lease=Lease(True, 1, False),
                         goal=goal, peers=inner, teammates=frozenset({"va2"}), graph=graph, policy=PolicyRef(0, Q)))
    assert d.request is None and c.phase in (Phase.EPISODE, Phase.RIM_TURN) and c.contradicted == {"va2": 1}
    c = _holder()
    d = c.step(Situation(now=0.0, detection=_seen_at("va1", 0.0, gate_u, cy, 4), lease=Lease(True, 1, False),
                         goal=goal, peers=inner, teammates=frozenset({"va2"}), graph=graph, policy=PolicyRef(0, Q)))
    assert d.request is not None and d.request.op == "handoff" and d.request.successor == "va2"


def test_contradicted_sightings_are_all_counted_and_said_once_per_peer_per_interval():
    """Every contradicted sighting counts; the WARN line comes once per peer per
    control.contradicted_warn_s (sim s), saying how many since the last line."""
    control = replace(CONTROL, claim_retry_s=0.05, contradicted_warn_s=2.0)
    c = Controller("va1", "r1", CFG, control, ONLINE, seed=1, now=0.0)
    lines = []
    cx, cy = CFG.camera.cx, CFG.camera.cy
    graph = OverlapGraph()  # va1's own gates towards both lie elsewhere than where it sees the robot
    graph.update(m.GateReport(agent="va1", t=0.0, gates=tuple(
        m.Gate(peer=p, u=cx + 100.0, v=cy, peer_u=170.0, peer_v=250.0, zone=3, peer_zone=3, samples=5)
        for p in ("va2", "va3"))))
    for k in range(50):  # 5 s, a claim attempt every 0.1 s (each refused: the lease stays free)
        t = 0.1 * k
        peers = {**_rogue(t), "va3": _seen_at("va3", t, 320.0, 250.0, 0)}
        d = c.step(_watching(t, peers, graph))
        lines += [(t, e.text) for e in d.events if "contradicted sighting" in e.text]
        if d.request is not None:
            c.on_lease_reply(d.request, False)
    assert c.contradicted == {"va2": 50, "va3": 50}
    for peer in ("va2", "va3"):
        said = [(t, x) for t, x in lines if f"contradicted sighting: {peer} " in x]
        assert [round(t, 1) for t, _ in said] == [0.0, 2.0, 4.0]
        assert said[1][1].endswith("(20 since the last line, 21 in all)")
