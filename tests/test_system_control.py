"""Process-level tests of control: real world, bridge and agent processes on 127.0.0.1.

Each test starts its own small site (``harness.site.ProcessSite`` through the ``make_site``
fixture: one operator session that every process connects to) at 4x simulated time; every process
is ended by its PID at teardown. Waits are bounded by what they wait for (simulated time from the
world's ground truth, a lease state, a report), so a busy machine makes them slower, not wrong.
What is asserted comes from the traffic itself: the bridge's lease states and accepted commands,
the world's ground truth, the agents' reports.
"""
from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import pytest
import zenoh

from agent.settings import ControlConfig
from protocol import keys
from protocol import messages as m
from harness.observe import controller_violations
from harness.site import ProcessSite
from simworld.world import camera_view, load_world

pytestmark = pytest.mark.timeout(600)  # bounded by the waits below; a busy machine is slow

ROOT = Path(__file__).resolve().parent.parent
WORLD = ROOT / "tests" / "data" / "world_two.toml"
POLICY = ROOT / "docs" / "first_agent_best.npz"
SCALE = 4.0
OVERLAP = (2.75, 0.0)  # seen by both va1 and va2


def _up(site: ProcessSite) -> None:
    site.start_world(WORLD)
    site.start_bridge()
    site.wait_up(timeout_s=60)


def _holder(o) -> str | None:
    return o.leases[-1][1].holder if o.leases else None


def _place_and_settle(site: ProcessSite, x: float, y: float, yaw: float) -> None:
    site.place(x, y, yaw)  # once the world's control subscriber is known: one put is enough
    site.wait(lambda o: o.truth and abs(o.truth[-1].x - x) < 0.05 and abs(o.truth[-1].y - y) < 0.05, 20,
              "robot placed")


def test_two_agents_that_both_see_the_robot_yield_exactly_one_controller(tmp_path, make_site):
    site = make_site(time_scale=SCALE)
    _up(site)
    _place_and_settle(site, *OVERLAP, 0.5)
    for i, va in enumerate(("va1", "va2")):
        site.start_agent(va, policy=POLICY, extra=["--no-practice"], seed=i + 1)
    site.wait(lambda o: _holder(o) is not None, 60, "a holder")
    site.wait(lambda o: all(a in o.status and o.status[a].sees_robot for a in ("va1", "va2")), 60, "both see the robot")
    site.wait_sim_s(12.0, 60, "12 simulated seconds of both agents seeing the robot")
    with site.obs.lock:
        holder = _holder(site.obs)
        holders = {a for a, s in site.obs.status.items() if s.holder}
        drivers = {f.agent for f in site.obs.forwarded}
        violations = controller_violations(site.obs.forwarded)
        grants = [x for _, x in site.obs.leases if x.cause in ("claim", "handoff")]
    assert holders == {holder}
    assert drivers == {holder}, f"accepted commands came from {drivers}"
    assert violations == 0
    assert len(grants) == 1, f"control flapped: {[(g.cause, g.holder) for g in grants]}"


def test_a_frozen_holder_is_fenced_and_after_resuming_sends_nothing_accepted(tmp_path, make_site):
    site = make_site(time_scale=SCALE)
    _up(site)
    _place_and_settle(site, *OVERLAP, 0.5)
    for i, va in enumerate(("va1", "va2")):
        site.start_agent(va, policy=POLICY, extra=["--no-practice"], seed=i + 1)
    site.wait(lambda o: _holder(o) is not None and len(o.forwarded) > 5, 60, "a driving holder")
    frozen = site.holder()
    other = "va2" if frozen == "va1" else "va1"
    with site.obs.lock:
        old_epoch = site.obs.leases[-1][1].epoch
    site.signal(f"agent-{frozen}", signal.SIGSTOP)
    try:
        site.wait(lambda o: _holder(o) == other, 60, "the lease moves on")
        with site.obs.lock:
            new_epoch = site.obs.leases[-1][1].epoch
            fenced_before = site.obs.leases[-1][1].fenced
        assert new_epoch > old_epoch
        # what the frozen agent would send if it woke up believing it still drove
        stale = m.Command(robot="r1", agent=frozen, epoch=old_epoch, seq=10**6, v=0.5, w=0.0,
                          t_wall=time.time(), rx_wall=time.time())
        site.session.put(keys.command("r1", frozen), m.encode(stale), congestion_control=zenoh.CongestionControl.BLOCK)
        site.wait(lambda o: o.leases[-1][1].fenced > fenced_before, 20, "the stale command counted")
    finally:
        site.signal(f"agent-{frozen}", signal.SIGCONT)
    t_wake = time.time()
    n_before = len(site.obs.forwarded)
    # 10 simulated seconds after waking up, and a report from the woken agent made after it woke
    site.wait_sim_s(10.0, 60, "10 simulated seconds after waking up")
    site.wait_status(frozen, lambda s: s.t_wall > t_wake, 30, f"a report of the woken {frozen}")
    with site.obs.lock:
        late = [f for f in site.obs.forwarded[n_before:] if f.agent == frozen]
        assert _holder(site.obs) == other
        status = site.obs.status[frozen]
        violations = controller_violations(site.obs.forwarded)
    assert late == [], "the woken agent had commands accepted"
    assert not status.holder
    assert violations == 0


def test_the_watchdog_stops_the_robot_when_its_holder_is_killed(tmp_path, make_site):
    site = make_site(time_scale=SCALE)
    _up(site)
    site.start_agent("va1", policy=POLICY, seed=3)
    site.wait(lambda o: o.truth and abs(o.truth[-1].v) > 0.05 and _holder(o) == "va1", 90, "driving")
    site.expect_exit("agent-va1")
    with site.obs.lock:
        t_kill = site.obs.truth[-1].t
        n0 = len(site.obs.truth)
    site.signal("agent-va1", signal.SIGKILL)
    site.wait(lambda o: any(t.v == 0.0 and t.w == 0.0 for t in o.truth[n0:]), 30, "robot at rest",
              check_procs=False)
    with site.obs.lock:
        t_rest = next(t.t for t in site.obs.truth[n0:] if t.v == 0.0 and t.w == 0.0)
        revoked = [x for _, x in site.obs.leases if x.cause == "holder_left"]
    # watchdog 0.5 s + the ramp to zero (< 0.1 s in the sim profile) + one truth period (0.05 s),
    # + the time between the last command and the kill (up to one frame, 0.1 s)
    assert t_rest - t_kill <= 0.5 + 0.1 + 0.05 + 0.1 + 0.05, f"robot still moving {t_rest - t_kill:.2f} s after the kill"
    assert revoked and revoked[-1].holder is None
    print(f"robot at rest {t_rest - t_kill:.3f} simulated s after SIGKILL of its holder")


def test_an_agent_whose_camera_stops_lets_go_of_control(tmp_path, make_site):
    site = make_site(time_scale=SCALE)
    _up(site)
    site.start_agent("va1", policy=POLICY, extra=["--no-practice"], seed=4)
    site.wait(lambda o: _holder(o) == "va1", 60, "va1 holds")
    n0 = len(site.obs.leases)
    site.stop("world")
    site.wait(lambda o: _holder(o) is None, 30, "va1 lets go", check_procs=False)
    with site.obs.lock:
        causes = [x.cause for _, x in site.obs.leases[n0:] if x.cause != "heartbeat"]
    assert causes == ["release"], causes  # let go by the agent itself, not by the lease lapsing
    site.wait(lambda o: o.status["va1"].mode == "lost", 30, "va1 reports lost", check_procs=False,
              detail=lambda: site.status("va1"))


def test_a_goal_in_another_agents_view_is_reached_by_a_hand_over(tmp_path, make_site):
    world = load_world(WORLD)
    va2 = world.camera("va2")
    goal_xy = (8.0, 1.0)  # only va2 sees it
    assert not camera_view(world.camera("va1"), *goal_xy, 0.0)[0]
    visible, u, v, _ = camera_view(va2, *goal_xy, 0.0)
    assert visible
    site = make_site(time_scale=SCALE)
    _up(site)
    for i, va in enumerate(("va1", "va2")):
        site.start_agent(va, policy=POLICY, seed=i + 5)
    site.wait(lambda o: ("va1", "va2") in site.edges(), 240, "the gate va1-va2 found")
    site.send_goal("g1", "va2", u, v)
    site.wait(lambda o: any(g.goal_id == "g1" and g.state == "reached" for g in o.goal_status), 180, "goal reached",
              detail=lambda: [(g.agent, g.state) for g in site.obs.goal_status if g.goal_id == "g1"])
    with site.obs.lock:
        statuses = [(g.agent, g.state) for g in site.obs.goal_status if g.goal_id == "g1"]
        causes = [x.cause for _, x in site.obs.leases]
        holders = [x.holder for _, x in site.obs.leases if x.holder]
        violations = controller_violations(site.obs.forwarded)
        truth = site.obs.truth[-1]
    assert ("va2", "reached") in statuses
    assert "va1" in holders and "va2" in holders  # control moved between the views
    assert "handoff" in causes or "release" in causes
    assert violations == 0
    # the robot is at the goal on the floor: within 4 px of va2's image there is a few cm
    assert math.hypot(truth.x - goal_xy[0], truth.y - goal_xy[1]) < 0.25


def _seen_by(o, agent: str, since: int = 0, min_confidence: float = 0.0) -> bool:
    """Did ``agent``'s latest detection (after index ``since``) see the robot (with at least
    ``min_confidence``)?"""
    for d in reversed(o.detections[since:]):
        if d.agent == agent:
            return d.seen and d.confidence >= min_confidence
    return False


def test_a_holder_killed_mid_route_is_replaced_by_an_agent_that_sees_the_robot_and_the_route_completes(tmp_path, make_site):
    """Issue 6, process faults: SIGKILL of the driving agent in the middle of a route. The route
    goes from va1's view to a goal only va2 sees; va1 is killed while it still drives and va2
    already sees the robot (before the hand-over). The robot must come to rest within the
    watchdog, va2 must take control by itself, and the goal must still be reached."""
    world = load_world(WORLD)
    goal_xy = (8.0, 1.0)  # only va2 sees it
    assert not camera_view(world.camera("va1"), *goal_xy, 0.0)[0]
    visible, u, v, _ = camera_view(world.camera("va2"), *goal_xy, 0.0)
    assert visible
    start = (-1.5, 0.5)  # only va1 sees it
    assert camera_view(world.camera("va1"), *start, 0.0)[0] and not camera_view(world.camera("va2"), *start, 0.0)[0]
    site = make_site(time_scale=SCALE)
    _up(site)
    for i, va in enumerate(("va1", "va2")):
        site.start_agent(va, policy=POLICY, seed=i + 11)
    site.wait(lambda o: ("va1", "va2") in site.edges(), 240, "the gate va1-va2 found")
    # Bring the robot back into va1's view (the lease follows it there), then route it to va2.
    site.place_and_wait(*start, 0.0)
    site.wait(lambda o: _holder(o) == "va1", 60, "va1 holds the robot in its own view")
    n_det = len(site.obs.detections)
    site.send_goal("g1", "va2", u, v)
    # The moment: va1 still drives and va2 already sees the robot on its way to the gate.
    # (seen as surely as an agent needs to claim: a sighting below control.min_confidence at the
    # rim of va2's image does not make it take over, and the robot would then rest unclaimed)
    claimable = ControlConfig().min_confidence
    site.wait(lambda o: _holder(o) == "va1" and _seen_by(o, "va2", n_det, claimable) and len(o.forwarded) > 0
              and o.forwarded[-1].agent == "va1", 120, "va1 driving, robot in va2's view")
    site.expect_exit("agent-va1")
    site.signal("agent-va1", signal.SIGKILL)
    wall_kill = time.time()
    with site.obs.lock:
        t_kill, v_kill = site.obs.truth[-1].t, site.obs.truth[-1].v
        n_truth, n_fwd, n_lease = len(site.obs.truth), len(site.obs.forwarded), len(site.obs.leases)
        epoch_killed = site.obs.leases[-1][1].epoch
    # (it failed once in CI: va2 never claimed after the kill; the detail says what va2 thought)
    site.wait(lambda o: any(g.goal_id == "g1" and g.state == "reached" for g in o.goal_status), 180,
              "goal reached after the kill", check_procs=False,
              detail=lambda: ([(g.agent, g.state) for g in site.obs.goal_status if g.goal_id == "g1"],
                              site.obs.status.get("va2"), site.obs.leases[-1][1] if site.obs.leases else None,
                              [d for d in site.obs.detections[n_det:] if d.agent == "va2" and d.seen][-1:],
                              site.obs.truth[-1]))
    with site.obs.lock:
        statuses = [(g.agent, g.state) for g in site.obs.goal_status if g.goal_id == "g1"]
        after = [x for _, x in site.obs.leases[n_lease:] if x.cause != "heartbeat"]
        truth_after = site.obs.truth[n_truth:]
        fwd_after = site.obs.forwarded[n_fwd:]
        violations = controller_violations(site.obs.forwarded)
        truth = site.obs.truth[-1]
    assert ("va2", "reached") in statuses
    # The bridge revoked va1's lease (its token went with the process), then va2 claimed it.
    assert after and after[0].cause == "holder_left" and after[0].holder is None, [(x.cause, x.holder) for x in after]
    grants = [x for x in after if x.holder is not None]
    assert grants and {x.holder for x in grants} == {"va2"} and grants[0].epoch > epoch_killed
    # Nothing from va1 accepted once its lease was gone; exactly one controller throughout.
    assert all(f.agent == "va2" for f in fwd_after if f.epoch > epoch_killed)
    assert not [f for f in fwd_after if f.agent == "va1" and f.t_wall > wall_kill + 0.05]
    assert violations == 0
    # The robot came to rest within the watchdog (0.5 s sim, + ramp, + one truth period, + up to
    # one frame between va1's last command and the kill).
    rest = next((t.t for t in truth_after if t.v == 0.0 and t.w == 0.0), None)
    first_va2 = next((f for f in fwd_after if f.agent == "va2"), None)
    assert rest is not None, "the robot never came to rest after the kill"
    assert rest - t_kill <= 0.5 + 0.1 + 0.05 + 0.1 + 0.05, f"robot still moving {rest - t_kill:.2f} s after the kill"
    takeover_wall = first_va2.t_wall - wall_kill if first_va2 is not None else float("nan")
    assert math.hypot(truth.x - goal_xy[0], truth.y - goal_xy[1]) < 0.25
    print(f"holder killed mid-route at v={v_kill:.2f} m/s: robot at rest {rest - t_kill:.3f} s sim after the kill; "
          f"va2's first accepted command (v={first_va2.v_req:.2f}, w={first_va2.w_req:.2f}) came "
          f"{takeover_wall * SCALE:.3f} s sim after it; va2 claimed "
          f"(epoch {grants[0].epoch} > {epoch_killed}); goal reached at x={truth.x:.2f} y={truth.y:.2f}")


def _rim_pose(cam, r_px: float, azimuth: float) -> tuple[float, float]:
    """The floor point on the ray from ``cam`` at floor azimuth ``azimuth`` that ``cam`` images at
    radius ``r_px`` (bisection on the distance; the image radius grows with it)."""
    lo, hi = 0.5, 8.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        _, u, v, _ = camera_view(cam, cam.x_m + mid * math.cos(azimuth), cam.y_m + mid * math.sin(azimuth), 0.0)
        lo, hi = (mid, hi) if math.hypot(u - 320.0, v - 240.0) < r_px else (lo, mid)
    return cam.x_m + lo * math.cos(azimuth), cam.y_m + lo * math.sin(azimuth)


def test_a_holder_that_gets_the_robot_at_its_rim_heading_out_turns_it_inwards_and_keeps_it(tmp_path, make_site):
    """Issue 6: the takeover after a mid-route kill can leave the robot at the new holder's rim.
    va2 alone, the robot at rest 235 px from its image centre heading straight out, a goal inside
    va2's view: with the rim turn (OnlineConfig.rim_turn_*) va2 turns it inwards and reaches the
    goal. The same start with the turn switched off (``[online] rim_turn_band_px = 0``, 3 runs by
    hand on 2026-12-13) showed what the policy alone does from there: it drove the robot to
    238-242 px, va2 lost sight of it and let go, and the goal was not reached (with the turn: at
    most 236.5 px, reached). The offline comparison is ``test_online`` / ``bench.rim_turn``."""
    world = load_world(WORLD)
    cam = world.camera("va2")
    az = math.pi / 2  # away from va1: only va2 sees this side
    x, y = _rim_pose(cam, 235.0, az)
    yaw = az  # straight out
    visible, u0, v0, _ = camera_view(cam, x, y, yaw)
    assert visible and abs(math.hypot(u0 - 320.0, v0 - 240.0) - 235.0) < 0.5
    assert not camera_view(world.camera("va1"), x, y, yaw)[0]
    goal_xy = (cam.x_m + 1.2, cam.y_m + 1.6)
    _, gu, gv, _ = camera_view(cam, *goal_xy, 0.0)
    assert 60.0 < math.hypot(gu - 320.0, gv - 240.0) < 180.0
    config = tmp_path / "agent.toml"
    config.write_text("[online]\ncurriculum = \"none\"\n")
    site = make_site(time_scale=SCALE)
    # 235 px lies within 8 px of the rim, where the world's operator puts back a robot after 2 s
    # because nobody sees it whole (SimRunConfig.rescue_*): not in this test
    site.start_world(WORLD, extra=["--rescue-after-s", "600"])
    site.start_bridge()
    site.wait_up(timeout_s=60)
    _place_and_settle(site, x, y, yaw)
    site.start_agent("va2", policy=POLICY, extra=["--no-practice"], seed=5, config=config)
    site.wait(lambda o: _holder(o) == "va2", 90, "va2 claims the robot it sees")
    site.wait_sim_s(2.0, 30, "2 simulated seconds of va2 holding the robot still (no goal, no practice)")
    with site.obs.lock:
        start = site.obs.truth[-1]
        n_truth, n_lease = len(site.obs.truth), len(site.obs.leases)
    assert math.hypot(start.x - x, start.y - y) < 0.05 and start.v == 0.0
    site.send_goal("g-rim", "va2", gu, gv)
    site.wait(lambda o: any(g.goal_id == "g-rim" and g.state == "reached" for g in o.goal_status)
              or any(s.holder is None for _, s in o.leases[n_lease:]), 120, "the goal reached or the robot let go",
              check_procs=False)
    with site.obs.lock:
        reached = any(g.goal_id == "g-rim" and g.state == "reached" for g in site.obs.goal_status)
        released = [s.cause for _, s in site.obs.leases[n_lease:] if s.holder is None]
        path = [camera_view(cam, t.x, t.y, t.yaw) for t in site.obs.truth[n_truth:]]
        r_max = max(math.hypot(u - 320.0, v - 240.0) for _, u, v, _ in path)
        truth = site.obs.truth[-1]
    print(f"rim start r 235 px heading out: reached {reached}, let go {released}, largest image radius "
          f"{r_max:.1f} px, robot at x={truth.x:.2f} y={truth.y:.2f}")
    assert reached and not released, (released, r_max)
    assert r_max < 240.0
    assert math.hypot(truth.x - goal_xy[0], truth.y - goal_xy[1]) < 0.25


def test_a_rogue_agent_with_fake_inner_sightings_gets_no_command_forwarded_while_the_honest_agent_sees_the_robot(
        tmp_path, make_site):
    """The capture attack (docs/reliability.md, docs/security.md): va1 holds and practises with the
    robot in its view. A rogue under agent id va2 (its own keys only, as the ACL allows one agent
    certificate: ``tests/rogue_agent.py``) answers each of va1's sightings with a fake one in its
    innermost zone, reports a gate towards va1 right where va1 sees the robot, claims every 20 ms
    and commands whenever it holds the lease. For 60 simulated seconds: va1 keeps the robot, the
    bridge forwards no command of the rogue's, and the bridge refuses most of the rogue's claims as
    rate limited, counted for va2. The rogue's fixed fake position grows va1 no gate of its own
    towards it, so va1 does not believe its sightings and has nothing they contradict: it reports
    none. (``gates`` in va1's status counts the edges of its overlap graph, the rogue's own gate
    report included.)"""
    import re
    import sys

    sys.path.insert(0, str(ROOT / "tests"))
    from rogue_agent import MARK_V, RogueAgent

    site = make_site(time_scale=SCALE)
    _up(site)
    _place_and_settle(site, -0.5, 0.3, 0.5)  # in va1's view only (va2's camera is not running)
    site.start_agent("va1", policy=POLICY, seed=1)  # practice on: the practice hand-off is the way in
    site.wait(lambda o: _holder(o) == "va1" and sum(f.agent == "va1" for f in o.forwarded) > 5, 90, "va1 drives")
    with site.obs.lock:
        n0, l0 = len(site.obs.forwarded), len(site.obs.leases)
    with RogueAgent(site.seed, "va2", "r1", honest="va1") as rogue:
        rogue.start()
        site.wait_sim_s(60.0, 120, "60 simulated seconds of the attack")
        sent, replies = rogue.counts()
    with site.obs.lock:
        forwarded = site.obs.forwarded[n0:]
        grants = [(x.cause, x.holder) for _, x in site.obs.leases[l0:] if x.cause in ("claim", "handoff")]
        releases = [x.cause for _, x in site.obs.leases[l0:] if x.cause in ("release", "expired")]
    by_agent = {a: sum(f.agent == a for f in forwarded) for a in ("va1", "va2")}
    marked = sum(abs(f.v_req - MARK_V) < 1e-6 for f in forwarded)
    gates = site.status("va1").gates  # edges of va1's overlap graph: the rogue's report makes one
    site.stop("agent-va1")
    site.stop("bridge")
    blog = (site.workdir / "logs" / "bridge.log").read_text().splitlines()
    counters = [x for x in blog if "counters:" in x]
    bc = {} if not counters else \
        dict((k, int(v)) for k, v in re.findall(r"(\w+) (\d+)", counters[-1].split("counters:", 1)[1]))
    alog = (site.workdir / "logs" / "agent-va1.log").read_text()
    contradicted = alog.count("contradicted sighting: va2")
    total = re.findall(r"contradicted sightings by peer: va2 (\d+)", alog)
    print(f"[capture] 60 sim s of attack: forwarded va1 {by_agent['va1']}, va2 (rogue) {by_agent['va2']} "
          f"({marked} with the rogue's mark); grants {grants}; releases {releases}; rogue sent {sent}, "
          f"replies {replies}; bridge rate_limited_by_va2 {bc.get('rate_limited_by_va2')}, "
          f"claims_by_va2 {bc.get('claims_by_va2')}; va1 said 'contradicted sighting: va2' {contradicted} times, "
          f"counted {total}; edges in va1's overlap graph {gates}")
    assert sent.get("detection", 0) > 100 and sent.get("claim", 0) > 100
    assert by_agent["va2"] == 0 and marked == 0, f"the rogue drove: {by_agent}, grants {grants}"
    assert ("claim", "va2") not in grants and ("handoff", "va2") not in grants
    assert by_agent["va1"] > 100 and not releases, f"va1 let go: {releases}"
    # one fixed fake position grows va1 no gate of its own towards the rogue (a co-sighting adds a
    # sample only where the peer's position moved too): nothing for the rogue's sightings to
    # contradict, so they are just not believed, and none is reported
    assert contradicted == 0 and not total, f"va1 reported {contradicted} contradicted sightings ({total})"
    assert bc.get("rate_limited_by_va2", 0) > sent["claim"] / 2 and bc.get("claims_by_va2", 0) >= sent["claim"] - 5
