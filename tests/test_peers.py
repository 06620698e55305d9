"""What a Vision Agent hears from the others (agent.peers): each message as it comes off the wire,
checked and stored or refused with a reason, never raising; the lease view; the snapshot the
controller reads."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from agent.peers import LeaseTracker, PeerView
from protocol import keys
from protocol import messages as m


def det(agent="va2", robot="r1", t=1.0, seq=1, u=200.0, zone=3):
    return m.Detection(agent=agent, robot=robot, seq=seq, frame_seq=seq, t=t, seen=True, u=u, v=240.0, heading=0.0,
                       confidence=0.9, radius_px=120.0, zone=zone)


def lease(epoch, holder, estop=False):
    return m.encode(m.LeaseState(robot="r1", epoch=epoch, holder=holder, cause="claim", estop=estop, t_wall=0.0))


def view() -> PeerView:
    pv = PeerView("va1", "r1", lease_margin=0.8)
    for a in ("va2", "va3"):
        pv.on_alive(keys.alive_agent(a), True)
    return pv


def test_detections_are_stored_per_sender_and_forgeries_refused():
    pv = view()
    assert pv.on_detection(keys.detection("va2"), m.encode(det())) is None
    assert pv.snapshot(0.0).peers["va2"].u == 200.0
    why = pv.on_detection(keys.detection("va3"), m.encode(det(agent="va2", u=99.0)))
    assert why and "names agent va2" in why and pv.snapshot(0.0).peers["va2"].u == 200.0
    assert pv.on_detection(keys.detection("va1"), m.encode(det(agent="va1"))) is None  # its own: ignored
    assert "va1" not in pv.snapshot(0.0).peers
    assert "refused a detection" in pv.on_detection(keys.detection("va2"), b"\x92garbage")
    # a peer of another robot: normal traffic, never a teammate
    assert pv.on_detection(keys.detection("va3"), m.encode(det(agent="va3", robot="r2"))) is None
    snap = pv.snapshot(0.0)
    assert snap.teammates == frozenset({"va2"}) and "va3" not in snap.peers


def test_a_peer_that_leaves_is_forgotten_everywhere():
    pv = view()
    pv.on_detection(keys.detection("va2"), m.encode(det()))
    gate = m.Gate(peer="va1", u=100.0, v=240.0, peer_u=500.0, peer_v=240.0, zone=4, peer_zone=4, samples=5)
    assert pv.on_gates(keys.gates("va2"), m.encode(m.GateReport(agent="va2", t=1.0, gates=(gate,)))) is None
    assert pv.snapshot(0.0).graph.gate("va1", "va2") == (500.0, 240.0)
    pv.on_alive(keys.alive_agent("va2"), False)
    snap = pv.snapshot(0.0)
    assert "va2" not in snap.peers and "va2" not in snap.teammates and snap.graph.gate("va1", "va2") is None
    assert "sender mismatch" in pv.on_gates(keys.gates("va3"), m.encode(m.GateReport(agent="va2", t=1.0, gates=())))


def test_the_snapshot_is_a_copy():
    pv = view()
    snap = pv.snapshot(0.0)
    pv.on_detection(keys.detection("va2"), m.encode(det()))
    pv.on_gates(keys.gates("va2"), m.encode(m.GateReport(agent="va2", t=1.0, gates=(
        m.Gate(peer="va1", u=1.0, v=2.0, peer_u=3.0, peer_v=4.0, zone=4, peer_zone=4, samples=5),))))
    assert snap.peers == {} and snap.graph.edges() == []


def test_lease_states_holder_tokens_stale_epochs_and_who_handed_over():
    pv = view()
    assert pv.on_lease(lease(3, "va2"), now=0.0) is None
    assert pv.on_lease(lease(4, "va1"), now=0.1) is None  # handed to va1 by va2
    snap = pv.snapshot(0.2)
    assert snap.lease.holding and snap.lease.epoch == 4 and snap.lease.came_from == "va2" and not snap.lease.free
    assert pv.on_lease(lease(3, "va2"), now=0.3) is None  # older, arriving late: ignored silently
    assert pv.snapshot(0.3).lease.holding
    assert "no liveliness token" in pv.on_lease(lease(9, "intruder"), now=0.4)
    assert pv.snapshot(0.4).lease.holding
    assert "other robot" in pv.on_lease(m.encode(m.LeaseState(robot="r2", epoch=1, holder=None, cause="claim",
                                                              estop=False, t_wall=0.0)), now=0.4)
    # unconfirmed for lease_margin * lease_s (0.8 s): no longer trusted
    assert not pv.snapshot(0.1 + 0.81).lease.holding
    # e-stop: nobody holds, and a claim cannot succeed
    pv.on_lease(lease(5, None, estop=True), now=1.0)
    snap = pv.snapshot(1.0)
    assert not snap.lease.holding and not snap.lease.free


def test_a_forged_future_epoch_is_the_floor_only_while_it_is_recent():
    t = LeaseTracker("va1", "r1", 0.8)
    assert t.on_state(m.LeaseState(robot="r1", epoch=10**9, holder=None, cause="claim", estop=False, t_wall=0.0),
                      0.0, set()) is None
    genuine = m.LeaseState(robot="r1", epoch=5, holder="va1", cause="claim", estop=False, t_wall=0.0)
    assert t.on_state(genuine, 0.5, set()) == "stale"
    assert t.on_state(genuine, 1.1, set()) is None and t.holding(1.1) and t.my_epoch == 5


def test_replies_tell_the_agent_at_once_that_it_no_longer_holds():
    t = LeaseTracker("va1", "r1", 0.8)
    t.on_reply("claim", m.LeaseReply(robot="r1", ok=True, epoch=2, holder="va1", reason="granted", lease_s=2.0), 0.0, 0.0)
    assert t.holding(1.5) and t.lease_s == 2.0  # 0.8 * 2 s
    t.on_reply("handoff", m.LeaseReply(robot="r1", ok=True, epoch=3, holder="va2", reason="", lease_s=2.0), 1.6, 0.0)
    assert not t.holding(1.6) and t.my_epoch == 2
    t.on_reply("claim", m.LeaseReply(robot="r1", ok=False, epoch=3, holder="va2", reason="held", lease_s=2.0), 1.7, 0.0)
    assert t.state.holder == "va2"


def test_goals_and_their_final_statuses():
    pv = view()
    goal = m.Goal(robot="r1", goal_id="g1", agent="va2", u=300.0, v=200.0, t_wall=0.0)
    assert pv.on_goal(m.encode(goal), 0.0) is None and pv.snapshot(0.0).goal == goal
    assert "other robot" in pv.on_goal(m.encode(m.Goal(robot="r2", goal_id="g2", agent="va2", u=1.0, v=1.0,
                                                       t_wall=0.0)), 0.0)
    gs = m.GoalStatus(robot="r1", goal_id="g1", agent="va3", state="reached", next_agent=None, t_wall=0.0, detail="")
    assert "came on" in pv.on_goal_status(keys.goal_status("r1", "va2"), m.encode(gs))  # not its sender's key
    assert pv.snapshot(0.0).goal == goal
    # va3 is a live agent, but the goal lies in va2's image: its word does not end it (a rogue's
    # "failed" would cancel an operator's goal for everyone)
    assert "but it is va2's" in pv.on_goal_status(keys.goal_status("r1", "va3"), m.encode(gs))
    assert pv.snapshot(0.0).goal == goal
    by_va2 = m.GoalStatus(robot="r1", goal_id="g1", agent="va2", state="reached", next_agent=None, t_wall=0.0)
    assert pv.on_goal_status(keys.goal_status("r1", "va2"), m.encode(by_va2)) is None
    assert pv.snapshot(0.0).goal is None
    assert pv.on_goal(m.encode(goal), 0.0) is None and pv.snapshot(0.0).goal is None  # a finished goal stays finished
    pv.on_goal(m.encode(m.Goal(robot="r1", goal_id="g3", agent="va1", u=1.0, v=1.0, t_wall=0.0)), 0.0)
    pv.finish_goal("g-other")
    assert pv.snapshot(0.0).goal.goal_id == "g3"


def test_a_new_goal_replaces_the_pending_one_and_the_replaced_goals_agent_tells_its_client():
    pv = view()  # va1
    mine = m.Goal(robot="r1", goal_id="g1", agent="va1", u=300.0, v=200.0, t_wall=0.0)
    theirs = m.Goal(robot="r1", goal_id="g2", agent="va3", u=300.0, v=200.0, t_wall=0.0)
    pv.on_goal(m.encode(mine), 10.0)
    assert pv.counts(12.5)[2:] == ("g1", 2.5)  # the pending goal and its age, for the status report
    pv.on_goal(m.encode(mine), 11.0)  # the same goal again: nothing replaced, its age unchanged
    assert pv.take_replaced() == () and pv.counts(12.5)[3] == 2.5
    pv.on_goal(m.encode(theirs), 20.0)
    assert pv.snapshot(0.0).goal == theirs and pv.counts(21.0)[2:] == ("g2", 1.0)
    assert pv.take_replaced() == (("g1", "g2"),) and pv.take_replaced() == ()  # said once
    pv.on_goal(m.encode(mine), 22.0)  # the replaced goal is over: it never comes back
    assert pv.snapshot(0.0).goal == theirs
    pv.on_goal(m.encode(m.Goal(robot="r1", goal_id="g3", agent="va2", u=1.0, v=1.0, t_wall=0.0)), 30.0)
    assert pv.take_replaced() == ()  # g2 named va3: va3 tells its client, not va1
    assert pv.counts(30.0)[2] == "g3"


def test_an_operators_cancel_ends_the_goal():
    pv = view()
    pv.on_goal(m.encode(m.Goal(robot="r1", goal_id="g1", agent="va2", u=300.0, v=200.0, t_wall=0.0)), 0.0)
    cancel = m.GoalStatus(robot="r1", goal_id="g1", agent="operator", state="cancelled", next_agent=None,
                          t_wall=0.0, detail="cancelled by the operator")
    assert pv.on_goal_status(keys.goal_status("r1", "operator"), m.encode(cancel)) is None
    assert pv.snapshot(0.0).goal is None and pv.counts(1.0)[2:] == (None, None)


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(hs.sampled_from(["detection", "gates", "lease", "goal", "goal_status"]), hs.binary(max_size=300),
       hs.sampled_from([keys.detection("va2"), keys.gates("va3"), keys.goal_status("r1", "va2"), "odvs/x"]))
def test_no_message_ever_raises(kind, payload, key):
    pv = view()
    handler = {"detection": lambda: pv.on_detection(key, payload), "gates": lambda: pv.on_gates(key, payload),
               "lease": lambda: pv.on_lease(payload, 0.0), "goal": lambda: pv.on_goal(payload, 0.0),
               "goal_status": lambda: pv.on_goal_status(key, payload)}[kind]
    why = handler()
    assert why is None or isinstance(why, str)
    pv.snapshot(0.0)


def test_gate_reports_come_from_own_and_peer_sightings():
    pv = view()
    for k in range(4):
        pv.on_detection(keys.detection("va2"), m.encode(det(t=float(k), seq=k + 1, u=150.0 + 3 * k)))
        pv.on_own_detection(det(agent="va1", t=float(k), seq=k + 1, u=480.0 + 3 * k))
    rep = pv.gate_report(4.0)
    assert rep.agent == "va1" and [g.peer for g in rep.gates] == ["va2"] and rep.gates[0].samples == 4
    assert pv.snapshot(0.0).graph.gate("va1", "va2") is not None
    assert math.isclose(pv.counts(0.0)[1], 1)


def test_holding_needs_the_epoch_of_its_own_grant():
    pv = view()
    pv.on_lease(lease(2, "va1"), now=0.0)
    assert pv.holding(0.1)
    with pv.lock:
        pv.lease.my_epoch = 1  # as if the state were about an older grant of its own
    assert not pv.holding(0.1)
    with pytest.raises(AttributeError):
        pv.snapshot(0.0).lease.holding = True  # frozen


def test_a_status_for_a_goal_not_pending_is_ignored_and_an_operators_cancel_is_remembered():
    pv = view()
    honest = m.GoalStatus(robot="r1", goal_id="g-old", agent="va2", state="cancelled", next_agent=None,
                          t_wall=0.0, detail="replaced by g-new")
    assert pv.on_goal_status(keys.goal_status("r1", "va2"), m.encode(honest)) is None  # not counted as a refusal
    early = m.GoalStatus(robot="r1", goal_id="g-late", agent="operator", state="cancelled", next_agent=None,
                         t_wall=0.0, detail="cancelled by operator")
    assert pv.on_goal_status(keys.goal_status("r1", "operator"), m.encode(early)) is None
    pv.on_goal(m.encode(m.Goal(robot="r1", goal_id="g-late", agent="va2", u=300.0, v=200.0, t_wall=0.0)), 0.0)
    assert pv.snapshot(0.0).goal is None  # cancelled before it arrived: never taken up


def test_per_peer_tables_stay_bounded_whatever_peers_send():
    pv = PeerView("va1", "r1", lease_margin=0.8, goal_memory=50)
    for i in range(2000):  # goal ids, each ended by an operator
        pv.on_goal(m.encode(m.Goal(robot="r1", goal_id=f"g{i}", agent="va2", u=300.0, v=200.0, t_wall=0.0)), 0.0)
        gs = m.GoalStatus(robot="r1", goal_id=f"g{i}", agent="operator", state="cancelled", next_agent=None, t_wall=0.0)
        pv.on_goal_status(keys.goal_status("r1", "operator"), m.encode(gs))
    assert len(pv.done_goals) == 50 and "g1999" in pv.done_goals and "g0" not in pv.done_goals
    for i in range(2000):  # detections from agents that are not alive: nothing kept
        det = m.Detection(agent=f"ghost{i}", robot="r9", seq=1, frame_seq=1, t=0.0, seen=True, u=1.0, v=1.0,
                          heading=0.0, confidence=1.0, radius_px=1.0, zone=1)
        assert pv.on_detection(keys.detection(f"ghost{i}"), m.encode(det)) is None
    assert pv.detections == {} and pv.other_robot == set()


def test_on_a_secured_site_only_its_operator_nodes_speak_for_the_operator():
    """With the site's ACL the agent knows its operator nodes: an agent that keeps its liveliness
    token back (so that it looks like no agent) still cannot end another agent's goal."""
    pv = PeerView("va1", "r1", lease_margin=0.8, operators=frozenset({"operator"}))
    pv.on_goal(m.encode(m.Goal(robot="r1", goal_id="g1", agent="va2", u=300.0, v=200.0, t_wall=0.0)), 0.0)
    rogue = m.GoalStatus(robot="r1", goal_id="g1", agent="va9", state="failed", next_agent=None, t_wall=0.0)
    assert "but it is va2's" in pv.on_goal_status(keys.goal_status("r1", "va9"), m.encode(rogue))
    assert pv.snapshot(0.0).goal.goal_id == "g1"
    op = m.GoalStatus(robot="r1", goal_id="g1", agent="operator", state="cancelled", next_agent=None, t_wall=0.0)
    assert pv.on_goal_status(keys.goal_status("r1", "operator"), m.encode(op)) is None
    assert pv.snapshot(0.0).goal is None


def test_the_site_acl_names_its_operators(tmp_path):
    from agent.node import site_operators
    from runtime.session import SessionConfig
    from security import authority as S
    from security import cli as site_cli
    d = tmp_path / "site"
    assert site_cli.main(["init", "--dir", str(d), "--agents", "va1,va2", "--robots", "r1",
                          "--operators", "operator,ops2"]) == 0
    sc = SessionConfig(listen=("tls/127.0.0.1:7447",), tls_dir=str(d / S.NODES_DIR / "va1"))
    assert site_operators(sc) == frozenset({"operator", "ops2"})
    assert site_operators(SessionConfig()) is None
