"""Hand-over without calibration (agent.handover): gate samples, the overlap graph, preference."""
import itertools
import math

import pytest
from hypothesis import given
from hypothesis import strategies as hs

from agent.handover import (GateTracker, OverlapGraph, preference_key, preferred, route_hand_off_due,
                            route_ranks, should_hand_off)
from protocol.messages import Detection, Gate, GateReport, decode, encode

_seq = itertools.count(1)


def det(agent, t, u=400.0, v=240.0, seen=True, conf=0.9, robot="r1", zone=-1):
    return Detection(agent=agent, robot=robot, seq=next(_seq), frame_seq=0, t=t, seen=seen,
                     u=u if seen else 0.0, v=v if seen else 0.0, heading=0.0,
                     confidence=conf if seen else 0.0, radius_px=6.0, zone=zone if seen else -1)


def polar(r, a):
    return 320 + r * math.cos(a), 240 + r * math.sin(a)


# --- GateTracker -------------------------------------------------------------------------------------
def test_pairs_only_simultaneous_sightings():
    g = GateTracker("a", window_s=0.06)
    assert not g.on_own(det("a", 10.00, 500, 240))
    assert not g.on_peer(det("b", 10.10, 150, 240))  # 0.10 s apart: not the same moment
    assert g.gate_to("b") is None
    assert g.on_own(det("a", 10.15, 505, 240))  # my next frame, 0.05 s after the peer's: a sample
    assert not g.on_own(det("a", 10.30, 510, 240))  # the peer's latest is 0.20 s old now
    assert g.on_peer(det("b", 10.33, 160, 240))  # the peer's next one, 0.03 s after mine
    assert not g.on_peer(det("b", 10.31, 170, 240))  # late and out of order: ignored
    gate = g.gate_to("b")
    assert gate.peer == "b" and gate.samples == 2
    assert g.peers() == ["b"]


def test_ignores_low_confidence_unseen_other_robots_and_self():
    g = GateTracker("a", min_confidence=0.5)
    g.on_own(det("a", 1.0, 500, 240))
    assert not g.on_peer(det("b", 1.0, 150, 240, conf=0.3))
    assert not g.on_peer(det("b", 1.01, 150, 240, seen=False))
    assert not g.on_peer(det("c", 1.0, 150, 240, robot="r2"))  # another robot is no gate
    assert not g.on_peer(det("a", 1.0, 150, 240))  # my own detection echoed back
    g.on_own(det("a", 2.0, 500, 240, conf=0.2))
    assert not g.on_peer(det("b", 2.0, 150, 240))  # my sighting is the weak one
    assert g.gate_to("b") is None and g.gate_to("c") is None
    with pytest.raises(ValueError, match="tracker is"):
        g.on_own(det("b", 3.0))


def test_same_pair_recorded_once_and_near_duplicates_skipped():
    g = GateTracker("a", min_separation_px=3.0)
    mine = det("a", 5.0, 500, 240)
    g.on_own(mine)
    assert g.on_peer(det("b", 5.0, 150, 240))
    assert not g.on_own(mine)  # the same pair again
    assert not g.on_peer(det("b", 5.01, 151, 241))  # within 3 px in both images
    assert g.on_peer(det("b", 5.02, 160, 240))  # 10 px away in the peer's image: new
    assert len(g.samples("b")) == 2 and g.gate_to("b").samples == 2 and g.duplicates == 1


def test_bounded_memory_keeps_a_spread_and_the_deepest():
    g = GateTracker("a", max_samples=32, min_separation_px=0.5)
    t = 0.0
    # the robot sweeps the overlap: 400 sightings along a line from my rim inwards and back out
    for k in range(400):
        x = 200 + 40 * math.sin(k * 0.05)
        t += 0.5
        g.on_own(det("a", t, 320 + x, 240 + (k % 7)))
        g.on_peer(det("b", t, 320 - 40 - (240 - x), 240 + (k % 7)))
    samples = g.samples("b")
    assert len(samples) == 32
    us = sorted(s.u for s in samples)
    assert us[0] < 320 + 165 and us[-1] > 320 + 235  # both ends of the sweep are still there
    assert max(b - a for a, b in zip(us, us[1:])) < 20  # and no big hole
    best = g.gate_to("b")
    assert best.samples > 32  # counts every distinct sighting, not only the kept ones
    # nothing stored is deeper than the representative
    rep = next(s for s in samples if (s.u, s.v) == (best.u, best.v))
    assert all(g.depth(s) <= g.depth(rep) for s in samples)


def test_representative_is_deeper_inside_both_views():
    g = GateTracker("a", min_separation_px=1.0)
    pairs = [(230, 235), (200, 100), (150, 150), (120, 230), (35, 130), (180, 60)]  # (r_me, r_peer)
    for k, (rm, rp) in enumerate(pairs):
        g.on_own(det("a", k, *polar(rm, 0.3 * k)))
        g.on_peer(det("b", k, *polar(rp, 1.0 + 0.3 * k)))
    gate = g.gate_to("b")
    r_me = math.hypot(gate.u - 320, gate.v - 240)
    r_peer = math.hypot(gate.peer_u - 320, gate.peer_v - 240)
    assert (round(r_me), round(r_peer)) == (150, 150)  # 90 px from every ring edge in both views
    for s in g.samples("b"):
        assert g.depth(s) <= min(240 - r_me, 240 - r_peer, r_me - 40, r_peer - 40) + 1e-9
    assert gate.zone == 2 and gate.peer_zone == 2  # zones from the radius when a detection has none


def test_report_round_trips_and_forget():
    g = GateTracker("a")
    for k, peer in enumerate(["c", "b"]):
        g.on_own(det("a", k, 500, 240 + 10 * k))
        g.on_peer(det(peer, k, 150, 240, zone=3))
    rep = g.report(12.5)
    assert isinstance(rep, GateReport) and rep.agent == "a" and rep.t == 12.5
    assert [x.peer for x in rep.gates] == ["b", "c"] and rep.gates[0].peer_zone == 3
    assert decode(GateReport, encode(rep)) == rep
    g.forget("b")
    assert [x.peer for x in g.report(13.0).gates] == ["c"]


# --- OverlapGraph ------------------------------------------------------------------------------------
def gate(peer, samples=5, u=400.0, v=240.0, pu=200.0, pv=240.0, zone=3, peer_zone=3):
    return Gate(peer=peer, u=u, v=v, peer_u=pu, peer_v=pv, zone=zone, peer_zone=peer_zone, samples=samples)


def report(agent, *gates, t=1.0):
    return GateReport(agent=agent, t=t, gates=tuple(gates))


def test_chain_routes_and_missing_edges():
    g = OverlapGraph(min_samples=3)
    g.update(report("a", gate("b")))
    g.update(report("c", gate("b", u=111.0, v=222.0, pu=333.0, pv=444.0, zone=4, peer_zone=2)))
    g.update(report("d"))
    assert g.edges() == [("a", "b"), ("b", "c")]
    assert g.neighbours("b") == ["a", "c"]
    assert g.route("a", "c") == ["a", "b", "c"] and g.route("c", "a") == ["c", "b", "a"]
    assert g.route("a", "a") == ["a"] and g.route("zz", "zz") == ["zz"]
    assert g.route("a", "d") is None and g.route("a", "nobody") is None
    # a's gate towards b from its own report; b's towards c from c's report, turned round
    assert g.gate("a", "b") == (400.0, 240.0)
    assert g.gate("b", "a") == (200.0, 240.0)
    assert g.gate("b", "c") == (333.0, 444.0) and g.gate("c", "b") == (111.0, 222.0)
    rec = g.gate_record("b", "c")
    assert (rec.zone, rec.peer_zone, rec.peer) == (2, 4, "c")
    assert g.gate("a", "c") is None


def test_min_samples_and_replacement():
    g = OverlapGraph(min_samples=3)
    g.update(report("a", gate("b", samples=2)))
    assert g.edges() == [] and g.route("a", "b") is None
    g.update(report("a", gate("b", samples=3), gate("c")))
    assert g.edges() == [("a", "b"), ("a", "c")]
    g.update(report("a", gate("c")))  # a no longer reports b: the edge is gone
    assert g.edges() == [("a", "c")]


def test_ties_are_deterministic_whatever_the_update_order():
    reports = [report("a", gate("c"), gate("b")), report("d", gate("c"), gate("b")),
               report("b", gate("e")), report("e", gate("d"))]
    routes = set()
    for perm in itertools.permutations(reports):
        g = OverlapGraph()
        for r in perm:
            g.update(r)
        routes.add((tuple(g.route("a", "d")), tuple(g.route("d", "a")), tuple(g.route("c", "e"))))
    # a-d: a-b-d and a-c-d tie, b < c; c-e: c-d-e is the only 2-hop path
    assert routes == {(("a", "b", "d"), ("d", "b", "a"), ("c", "d", "e"))}


def test_route_is_shortest_and_lexicographically_smallest():
    # a ring a-b-c-d-e-a, each sender reporting all its gates at once
    g = OverlapGraph()
    g.update(report("a", gate("b"), gate("e")))
    g.update(report("c", gate("b"), gate("d")))
    g.update(report("e", gate("d")))
    assert g.route("a", "c") == ["a", "b", "c"]
    assert g.route("a", "d") == ["a", "e", "d"]
    assert g.route("b", "d") == ["b", "c", "d"]  # b-a-e-d is longer
    g.update(report("b", gate("d")))  # b-d: now b reaches d directly
    assert g.route("a", "d") == ["a", "b", "d"]  # a-b-d and a-e-d tie: b < e


def test_forget_drops_an_agent_until_it_reports_again():
    g = OverlapGraph()
    g.update(report("a", gate("b")))
    g.update(report("b", gate("c")))
    assert g.route("a", "c") == ["a", "b", "c"]
    g.forget("b")
    assert g.edges() == [] and g.route("a", "c") is None and g.gate("a", "b") is None
    g.update(report("a", gate("b")))  # a still remembers b: no edge while b is gone
    assert g.edges() == []
    g.update(report("b", gate("c")))
    assert g.route("a", "c") == ["a", "b", "c"]


# --- preference ----------------------------------------------------------------------------------------
def test_preference_order():
    ranks = route_ranks(["a", "b", "c"])
    assert ranks == {"a": 2, "b": 1, "c": 0}
    # on the route beats off the route, whatever the zone
    assert preferred([("x", 0, None), ("a", 4, ranks["a"])]) == "a"
    # closer to the goal end first
    assert preferred([("a", 0, 2), ("b", 4, 1)]) == "b"
    # then the more inner zone
    assert preferred([("x", 3, None), ("y", 1, None)]) == "y"
    # then the id
    assert preferred([("y", 2, None), ("x", 2, None)]) == "x"
    # an unknown zone comes last
    assert preferred([("a", None, None), ("b", 4, None)]) == "b"
    assert preferred([]) is None
    assert preference_key("a", 1, None) != preference_key("b", 1, None)


candidate = hs.tuples(hs.sampled_from(["va1", "va2", "va3", "cam-x", "B", "b"]),
                      hs.one_of(hs.none(), hs.integers(-1, 6)),
                      hs.one_of(hs.none(), hs.integers(0, 4)))


@given(hs.lists(candidate, min_size=1, max_size=8), hs.randoms(use_true_random=False))
def test_preferred_is_invariant_to_candidate_order(cands, rnd):
    shuffled = list(cands)
    rnd.shuffle(shuffled)
    assert preferred(cands) == preferred(shuffled) == preferred(reversed(cands))
    assert preferred(cands) in {c[0] for c in cands}


@given(hs.lists(candidate, min_size=2, max_size=8, unique_by=lambda c: c[0]))
def test_preference_order_is_total(cands):
    keys = [preference_key(*c) for c in cands]
    assert len(set(keys)) == len(keys)  # distinct agents never tie
    best = min(keys)
    assert all(best <= k for k in keys)


def test_hand_off_rules():
    assert should_hand_off(4, 3) and should_hand_off(4, 2, margin=2)
    assert not should_hand_off(3, 3) and not should_hand_off(2, 3) and not should_hand_off(4, 3, margin=2)
    assert not should_hand_off(4, -1)  # the other does not know its zone
    with pytest.raises(ValueError):
        should_hand_off(4, 3, margin=-1)
    assert route_hand_off_due(3.9, 4.0, None, 2)  # at the gate
    assert not route_hand_off_due(30.0, 4.0, None, 2)  # far, and the next does not see it
    assert route_hand_off_due(30.0, 4.0, 2, 2) and route_hand_off_due(30.0, 4.0, 1, 2)
    assert not route_hand_off_due(30.0, 4.0, 3, 2)  # the next sees it, but farther out than its gate


def test_a_peer_that_reports_one_fixed_position_grows_no_gate_while_an_honest_one_does():
    """A rogue that answers every sighting of mine with the same fake position (timed to the real
    robot's passage) adds one gate sample and no more: with ``peer_separation_px`` a co-sighting
    counts only where the robot moved in the peer's image too. An honest peer's co-sightings of
    the moving robot still make a gate."""
    rogue, honest = GateTracker("a", peer_separation_px=3.0), GateTracker("a", peer_separation_px=3.0)
    for k in range(40):  # the robot drives 40 x 4 px across my image
        t, u = 1.0 + 0.1 * k, 400.0 + 4.0 * k
        rogue.on_own(det("a", t, u, 240))
        rogue.on_peer(det("b", t, 300.0, 240.0, zone=0))
        honest.on_own(det("a", t, u, 240))
        honest.on_peer(det("b", t, 200.0 - 3.5 * k, 240.0))
    assert len(rogue.samples("b")) == 1 and rogue.gate_to("b").samples == 1
    assert OverlapGraph().min_samples > 1  # so the rogue's one sample makes no edge
    assert len(honest.samples("b")) == 40
    old = GateTracker("a")  # without the condition (peer_separation_px 0): the rogue's gate grows
    for k in range(40):
        old.on_own(det("a", 1.0 + 0.1 * k, 400.0 + 4.0 * k, 240))
        old.on_peer(det("b", 1.0 + 0.1 * k, 300.0, 240.0))
    assert len(old.samples("b")) == 40
    with pytest.raises(ValueError, match="peer_separation_px"):
        GateTracker("a", peer_separation_px=-1.0)


def test_own_gate_is_only_what_the_agent_itself_reported():
    g = OverlapGraph()
    g.update(GateReport(agent="b", t=0.0, gates=(Gate(peer="a", u=100.0, v=240.0, peer_u=500.0, peer_v=240.0,
                                                      zone=3, peer_zone=3, samples=9),)))
    assert g.gate("a", "b") == (500.0, 240.0)  # b's report turned round: a route may use it
    assert g.own_gate("a", "b") is None  # but it is b's word, not a's evidence
    g.update(GateReport(agent="a", t=0.0, gates=(Gate(peer="b", u=480.0, v=250.0, peer_u=120.0, peer_v=240.0,
                                                      zone=3, peer_zone=3, samples=2),)))
    assert g.own_gate("a", "b") is None  # fewer than min_samples sightings
    g.update(GateReport(agent="a", t=0.0, gates=(Gate(peer="b", u=480.0, v=250.0, peer_u=120.0, peer_v=240.0,
                                                      zone=3, peer_zone=3, samples=3),)))
    assert (g.own_gate("a", "b").u, g.own_gate("a", "b").v) == (480.0, 250.0)
