"""The operator's tools on a running site (``odvs-agent status | policy | goal | hub``): they open a
short Zenoh session, ask or tell the agents something, and print what came back. The command line
is ``agent.live_cli``'s.
"""
from __future__ import annotations

import json
import signal
import sys
import threading
import time

from protocol import keys
from protocol import messages as m
from runtime.session import SessionConfig, open_session, settle_peers

from .live_cli import client_session


# --- status ------------------------------------------------------------------------------------------
def collect_status(sc: SessionConfig, listen_s: float) -> dict:
    statuses: dict[str, m.AgentStatus] = {}
    leases: dict[str, m.LeaseState] = {}
    alive: set[str] = set()
    lock = threading.Lock()

    def on_status(sample):
        st, err = m.try_decode(m.AgentStatus, sample.payload.to_bytes())
        if st is not None and keys.agent_of_key(str(sample.key_expr)) == st.agent:
            with lock:
                statuses[st.agent] = st

    def on_lease(sample):
        st, err = m.try_decode(m.LeaseState, sample.payload.to_bytes())
        if st is not None:
            with lock:
                leases[st.robot] = st

    with open_session(sc) as session:
        settle_peers(session)
        subs = [session.declare_subscriber(keys.ALL_STATUS, on_status),
                session.declare_subscriber(f"{keys.ROOT}/robot/*/lease/state", on_lease)]
        for reply in session.liveliness().get(keys.ALL_ALIVE, timeout=1.0):
            if reply.ok is not None:
                alive.add(str(reply.ok.key_expr))
        time.sleep(listen_s)
        for s in subs:
            s.undeclare()
    with lock:
        return {"alive": sorted(alive), "agents": {a: _status_dict(s) for a, s in sorted(statuses.items())},
                "leases": {r: {"holder": s.holder, "epoch": s.epoch, "estop": s.estop, "fenced": s.fenced,
                               "accepted": s.accepted, "stale": s.stale} for r, s in sorted(leases.items())}}


def _status_dict(s: m.AgentStatus) -> dict:
    out = {k: getattr(s, k) for k in m.AgentStatus.FIELDS}
    if out.get("adopted_after_s", 0) < 0:  # the wire's "not adopted" (-1) is no measurement: null
        out["adopted_after_s"] = None
    return out


def format_status(data: dict, now: float | None = None) -> str:
    lines = []
    for robot, ls in data["leases"].items():
        lines.append(f"robot {robot}: driven by {ls['holder'] or 'nobody'} (epoch {ls['epoch']}"
                     f"{', E-STOP latched' if ls['estop'] else ''}); commands accepted {ls['accepted']}, "
                     f"fenced {ls['fenced']}, stale {ls['stale']}")
    head = f"{'agent':<8} {'mode':<9} {'sees':<5} {'drives':<6} {'policy':<22} {'ver':>4} {'episodes':>8} " \
           f"{'live%':>7} {'peers':>5} {'gates':>5} {'detect':>7} {'frames':>7} {'dropped':>7} {'rejected':>8}"
    lines.append(head)
    hints = []
    now = time.time() if now is None else now
    for a, s in data["agents"].items():
        pid = (s["policy_id"] or "-")[:19]
        succ = f"{100 * s['success_window']:.1f}%" if s["episodes"] else "-"
        lines.append(f"{a:<8} {s['mode']:<9} {'yes' if s['sees_robot'] else 'no':<5} "
                     f"{'yes' if s['holder'] else 'no':<6} {pid:<22} {s['policy_version']:>4} {s['episodes']:>8} "
                     f"{succ:>7} "
                     f"{s['peers']:>5} {s['gates']:>5} "
                     f"{s['detect_ms']:>5.2f}ms {s['frames']:>7} {s['frames_dropped']:>7} {s['rejected']:>8}")
        if s["rejected"]:
            hints.append(f"{a} refused {s['rejected']} messages or records: its log names each kind "
                         f"(rate-limited), and so does /agents/{a}/events in a Rerun recording")
        if now - s["t_wall"] > 5.0:
            hints.append(f"{a}'s last report is {now - s['t_wall']:.0f} s old: is its process running, "
                         f"or are the clocks of the two machines apart?")
        if s["mode"] == "starting":
            hints.append(f"{a} is still starting (adopting a policy or waiting for its first frame)")
    if not data["agents"]:
        lines.append("(no agent reported; is anything running at the --connect endpoint? Try "
                     "`odvs-bridge status` against the same endpoint, or check the port in its log)")
    if data["agents"]:
        lines.append("live%: success of the agent's recent episodes (a moving window while it drives; it "
                     "starts again when its table is replaced); a policy's tested success: odvs-agent policy list")
    lines += hints
    others = [k for k in data["alive"] if "/va/" not in k]
    lines.append("also alive: " + (", ".join(others) if others else "-"))
    return "\n".join(lines)


def cmd_status(args) -> int:
    data = collect_status(client_session(args), args.listen_s)
    print(json.dumps(data, sort_keys=True) if args.json else format_status(data))
    return 0 if data["agents"] else 1


# --- policies ----------------------------------------------------------------------------------------
def fetch_records(sc: SessionConfig, timeout_s: float = 1.0) -> tuple[dict, list[str]]:
    """Every record the agents serve: {origin: (record, holders)}, plus refusals."""
    import zenoh

    from protocol.policy_record import PolicyRecordError, decode_record

    found: dict[str, tuple] = {}
    refused: list[str] = []
    with open_session(sc) as session:
        settle_peers(session)
        replies = session.get(keys.ALL_POLICIES, target=zenoh.QueryTarget.ALL,
                              consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)
        for reply in replies:
            if reply.ok is None:
                continue
            origin = keys.origin_of_policy_key(str(reply.ok.key_expr))
            if origin is None:
                continue
            try:
                rec = decode_record(reply.ok.payload.to_bytes())
            except PolicyRecordError as exc:
                refused.append(f"{origin}: {exc}")
                continue
            old = found.get(origin)
            if old is None or rec.version > old[0].version:
                found[origin] = (rec, 1)
            elif rec.policy_id == old[0].policy_id:
                found[origin] = (old[0], old[1] + 1)
    return found, refused


def cmd_policy_list(args) -> int:
    found, refused = fetch_records(client_session(args))
    rows = [{"origin": o, "version": r.version, "policy_id": r.policy_id, "success": r.success,
             "success_tests": r.success_tests, "episodes_total": r.episodes_total, "agent": r.agent,
             "parent": r.parent, "replicas": n} for o, (r, n) in sorted(found.items())]
    if args.json:
        print(json.dumps({"records": rows, "refused": refused}, sort_keys=True))
    else:
        print(f"{'origin':<20} {'ver':>4} {'policy':<22} {'success':>8} {'episodes':>9} {'replicas':>8}")
        for r in rows:
            succ = "-" if r["success"] is None else f"{100 * r['success']:.1f}%"
            print(f"{r['origin']:<20} {r['version']:>4} {r['policy_id'][:19]:<22} {succ:>8} "
                  f"{r['episodes_total']:>9} {r['replicas']:>8}")
        if not rows:
            print("(no records: no agent answered)")
        for line in refused:
            print(f"refused: {line}")
    return 0 if rows else 1


def cmd_policy_pull(args) -> int:
    from .policy_file import save_policy
    found, _ = fetch_records(client_session(args))
    if args.origin not in found:
        known = ", ".join(sorted(found)) or "none"
        raise ValueError(f"no record from origin {args.origin!r} (known: {known})")
    rec, n = found[args.origin]
    save_policy(args.out, rec)
    print(json.dumps({"origin": args.origin, "out": args.out, "policy_id": rec.policy_id, "version": rec.version})
          if args.json else f"wrote {args.out}: {args.origin} v{rec.version} {rec.policy_id[:19]} "
                            f"(held by {n} agent(s))")
    return 0


def cmd_policy_push(args) -> int:
    import zenoh

    from protocol.policy_record import encode_record

    from .config import preset
    from .policy_file import load_policy
    layout = preset(args.preset).layout_id
    rec = load_policy(args.file, expected_layout=layout)
    origin = keys.pushed_origin(rec.policy_id)
    signature = push_signature(args, rec)
    sc = client_session(args)
    held_by: set[str] = set()
    with open_session(sc) as session:
        if not settle_peers(session):
            raise ValueError(f"no peer reachable at {', '.join(sc.connect) or 'multicast'}")
        agents = {keys.agent_of_alive_key(str(r.ok.key_expr)) for r in
                  session.liveliness().get(keys.ALL_ALIVE_AGENTS, timeout=1.0) if r.ok is not None}
        agents.discard(None)
        time.sleep(0.05)  # let declarations propagate before the first put (ZENOH_NOTES)
        session.put(keys.policy(origin), encode_record(rec, signature), congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.DATA_LOW)
        deadline = time.monotonic() + args.wait_s
        while time.monotonic() < deadline and not (agents and agents <= held_by):
            origins = collect_agent_policies(session, 0.5)
            held_by |= {a for a, o in origins.items() if o == origin}  # reports arrive ~1/s per agent
    ok = bool(agents) and agents <= held_by  # no agent: nobody stores the record, it would be lost
    data = {"origin": origin, "policy_id": rec.policy_id, "agents": sorted(agents), "adopted_by": sorted(held_by),
            "signed_by": signature.key_id if signature else None}
    print(json.dumps(data, sort_keys=True) if args.json else
          f"pushed {args.file} as {origin} ({rec.policy_id[:19]}"
          f"{', signed by key ' + signature.key_id if signature else ', unsigned'}); agents present: {len(agents)}, "
          f"adopted by: {', '.join(sorted(held_by)) or 'none yet'}"
          + ("" if agents else " -- no agent is running: nothing stores the record; push again when one is"))
    return 0 if ok else 1


def push_signature(args, rec):
    """The signature a push carries: made now with ``--sign-key``, or read from ``--signature``
    (``odvs-site sign-policy``); None for an unsigned push (agents that require signed pushes refuse it)."""
    from security import authority as security
    if args.sign_key and args.signature:
        raise ValueError("give --sign-key or --signature, not both")
    if args.sign_key:
        return security.sign_policy(security.load_signing_key_file(args.sign_key), rec, what=args.sign_key)
    if args.signature:
        return security.read_signature_file(args.signature, rec.policy_id)
    return None


def collect_agent_policies(session, listen_s: float) -> dict[str, str | None]:
    """agent -> the origin of the policy it drives with, from the agents' status reports."""
    out: dict[str, str | None] = {}
    lock = threading.Lock()

    def on_status(sample):
        st, _ = m.try_decode(m.AgentStatus, sample.payload.to_bytes())
        if st is not None:
            with lock:
                out[st.agent] = st.policy_origin
    sub = session.declare_subscriber(keys.ALL_STATUS, on_status)
    time.sleep(listen_s)
    sub.undeclare()
    with lock:
        return dict(out)


# --- goal --------------------------------------------------------------------------------------------
IMAGE_W, IMAGE_H = 640, 480  # the agents' image (SPEC section 1)


def check_goal_pixel(u: float, v: float, agent: str) -> None:
    """A goal's pixel must lie in the agent's 640x480 image (the agent itself checks its ring)."""
    if not (0 <= u < IMAGE_W and 0 <= v < IMAGE_H):
        raise ValueError(f"goal: ({u:g}, {v:g}) is outside {agent}'s image ({IMAGE_W}x{IMAGE_H}: "
                         f"0 <= u < {IMAGE_W}, 0 <= v < {IMAGE_H})")


def cmd_goal(args) -> int:
    import zenoh
    check_goal_pixel(args.u, args.v, args.agent)
    goal = m.Goal(robot=args.robot, goal_id=args.goal_id or f"g{int(time.time() * 1000) % 10**9}",
                  agent=args.agent, u=args.u, v=args.v, t_wall=time.time())
    result: dict = {}
    done = threading.Event()

    def say(text: str) -> None:
        if not args.json:
            print(f"goal {goal.goal_id}: {text}", flush=True)

    def on_status(sample):
        gs, _ = m.try_decode(m.GoalStatus, sample.payload.to_bytes())
        if gs is not None and gs.goal_id == goal.goal_id:
            result.update(state=gs.state, agent=gs.agent, detail=gs.detail, next_agent=gs.next_agent)
            via = f" -> {gs.next_agent}" if gs.next_agent else ""
            say(f"{gs.agent}: {gs.state}{via}" + (f" ({gs.detail})" if gs.detail else ""))
            if gs.state in ("reached", "failed", "unreachable"):
                done.set()

    with open_session(client_session(args)) as session:
        settle_peers(session)
        alive = sorted(str(r.ok.key_expr).rsplit("/", 1)[-1] for r in session.liveliness().get(keys.ALL_ALIVE, timeout=1.0)
                       if r.ok is not None and "/alive/va/" in str(r.ok.key_expr))
        if args.agent not in alive:
            msg = f"goal: no agent {args.agent} is alive (alive agents: {', '.join(alive) or 'none'})"
            print(json.dumps({"goal_id": goal.goal_id, "state": None, "error": msg}) if args.json else msg,
                  file=sys.stdout if args.json else sys.stderr, flush=True)
            return 1
        sub = session.declare_subscriber(keys.goal_statuses(args.robot), on_status)
        time.sleep(0.05)
        session.put(keys.goal(args.robot), m.encode(goal), congestion_control=zenoh.CongestionControl.BLOCK)
        say(f"sent to {args.agent} for robot {args.robot}: pixel ({args.u:g}, {args.v:g}); waiting up to "
            f"{args.timeout_s:g} s (--timeout-s)")
        reached_in_time = done.wait(args.timeout_s)
        sub.undeclare()
    if not reached_in_time:
        last = f"; last heard: {result['agent']} {result['state']}" if result else "; no agent answered"
        result["timed_out"] = True
        say(f"gave up after {args.timeout_s:g} s{last} (the agents may still pursue it)")
    elif result.get("state") != "reached":
        say(f"not reached: {result.get('state')}")
    if args.json:
        print(json.dumps({"goal_id": goal.goal_id, **result}, sort_keys=True))
    return 0 if result.get("state") == "reached" else 1


# --- hub -----------------------------------------------------------------------------------------
def cmd_hub(args) -> int:
    """A Rerun hub for a site: every process sends to it (``--rerun connect:URL``), viewers open it."""
    from viewer.hub import Hub, HubError

    hub = Hub(port=args.port, web_port=args.web_port, bind=args.bind, host=args.host, cors=tuple(args.cors or ()),
              memory_limit=args.memory_limit)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        hub.start()
    except HubError as exc:
        print(f"odvs-agent hub: {exc}", file=sys.stderr)
        return 1
    urls = hub.urls()
    layout = None
    if args.agents:  # the site's layout, sent into the recording once (no world sends it on a real site)
        from viewer import recording as rv
        layout = rv.Viewer(f"connect:{hub.grpc_url}", args.rerun_id, "hub")
        layout.blueprint([a for a in args.agents.split(",") if a], [r for r in args.robots.split(",") if r],
                         world=args.world)
        layout.flush()
    if args.json:
        print(json.dumps(urls, sort_keys=True), flush=True)
    else:
        print(f"rerun hub on {args.bind}:{hub.port} (gRPC) and :{hub.web_port} (web viewer); Ctrl-C stops it\n"
              f"  processes send with: --rerun connect:{urls['grpc']}\n"
              f"  native viewer:       {urls['native']}\n"
              f"  browser:             {urls['web']}", flush=True)
    try:
        while not stop.wait(0.5):
            if hub.proc is None or hub.proc.poll() is not None:
                print("odvs-agent hub: the rerun hub exited", file=sys.stderr)
                return 1
    finally:
        if layout is not None:
            layout.close()
        hub.stop()
    return 0
