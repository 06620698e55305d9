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
from pathlib import Path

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
        agents = {a: _status_dict(s) for a, s in sorted(statuses.items())}
        return {"alive": sorted(alive), "agents": agents, "goals": pending_goals(agents),
                "leases": {r: {"holder": s.holder, "epoch": s.epoch, "estop": s.estop, "fenced": s.fenced,
                               "accepted": s.accepted, "stale": s.stale} for r, s in sorted(leases.items())}}


def _status_dict(s: m.AgentStatus) -> dict:
    return {k: getattr(s, k) for k in m.AgentStatus.FIELDS}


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
    for gid, g in pending_goals(data["agents"]).items():
        age = f"pending for {g['age_s']:.0f} s" if g["age_s"] is not None else "pending"
        lines.append(f"goal {gid}: {age} at {', '.join(g['agents'])} (cancel: odvs-agent goal --cancel {gid})")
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
def fetch_records(sc: SessionConfig, timeout_s: float = 1.0, status_s: float = 1.5) -> tuple[dict, list[str]]:
    """Every record the agents serve: {origin: (record, holders)}, plus refusals.

    Every replier is heard (all targets, no consolidation). Each agent origin's records are checked
    against what that agent itself reports running (its ``agent_status``, which only it may put on
    a secured site): a served record of a version it does not report, or another record under the
    version it reports, is refused, named, and the record it reports is kept if any replica holds
    it. Origins with no report within ``status_s`` (pushed records, a silent agent) are unchecked.
    With a node directory (a secured site) every record must also carry its origin agent's
    signature, certified by the site CA, and every push the site's signature, whoever served it
    (``agent.policy_store.PolicyStore.offer``'s checks, the ones agents apply)."""
    import zenoh

    from protocol.policy_record import PolicyRecordError, decode_sealed_record

    from .policy_store import origin_mismatch
    checks = record_checks(sc)

    served: dict[str, dict[str, list]] = {}  # origin -> policy_id -> [record, holders]
    refused: list[str] = []
    running: dict[str, tuple[str | None, int]] = {}  # agent -> (policy_id, version) it reports
    lock = threading.Lock()

    def on_report(sample):
        st, _ = m.try_decode(m.AgentStatus, sample.payload.to_bytes())
        if st is not None and keys.agent_of_key(str(sample.key_expr)) == st.agent:
            with lock:
                running[st.agent] = (st.policy_id, st.policy_version)

    with open_session(sc) as session:
        settle_peers(session)
        sub = session.declare_subscriber(keys.ALL_STATUS, on_report)
        t0 = time.monotonic()
        replies = session.get(keys.ALL_POLICIES, target=zenoh.QueryTarget.ALL,
                              consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)
        for reply in replies:
            if reply.ok is None:
                continue
            origin = keys.origin_of_policy_key(str(reply.ok.key_expr))
            if origin is None:
                continue
            data = reply.ok.payload.to_bytes()
            why = origin_mismatch(origin, data)
            if why is not None:
                refused.append(f"{origin}: {why}")
                continue
            try:
                rec, sig, osig = decode_sealed_record(data)
                for check, seal in zip(checks, (sig, osig)):
                    if check is not None:
                        check.check(origin, rec, seal)
            except PolicyRecordError as exc:
                refused.append(f"{origin}: {exc}")
                continue
            slot = served.setdefault(origin, {}).setdefault(rec.policy_id, [rec, 0])
            slot[1] += 1

        def heard():  # a report from every agent origin served (about one a second each)
            with lock:
                return all(o in running for o in served if not o.startswith("pushed-"))
        from runtime.wait import WaitTimeout, wait_until
        try:
            wait_until(heard, max(0.0, status_s - (time.monotonic() - t0)), "the agents' status reports", 0.05)
        except WaitTimeout:
            pass  # what is unheard stays unchecked
        sub.undeclare()
    found: dict[str, tuple] = {}
    with lock:
        reports = dict(running)
    for origin, by_id in served.items():
        copies = sorted(by_id.values(), key=lambda c: c[0].version, reverse=True)
        report = reports.get(origin)
        if report is not None and report[0] is not None:
            pid, ver = report
            for rec, n in copies:
                if rec.policy_id != pid and rec.version >= ver:
                    refused.append(f"{origin}: v{rec.version} {rec.policy_id[:19]} served by {n} replier(s) is not "
                                   f"what {origin} reports running (v{ver} {pid[:19]}): refused")
            copies = [c for c in copies if c[0].policy_id == pid or c[0].version < ver]
        top = [c for c in copies if copies and c[0].version == copies[0][0].version]
        if len(top) > 1:  # replicas disagree: neither is taken (only the origin, or anyone on a plain site, can do this)
            refused.append(f"{origin}: {len(top)} different records of version v{top[0][0].version} are served ("
                           + ", ".join(f"{r.policy_id[:19]} by {n}" for r, n in top) + "): replicas disagree, refused")
            copies = [c for c in copies if c[0].version < top[0][0].version]
        if copies:
            found[origin] = (copies[0][0], copies[0][1])
    return found, refused


def record_checks(sc: SessionConfig) -> tuple:
    """(push verifier, origin verifier) of a tool's node directory, (None, None) on a plain site."""
    if not sc.tls_dir:
        return None, None
    from security.authority import NODE_SIGN_PUB, PushVerifier
    from security.origin import OriginVerifier
    pub = Path(sc.tls_dir) / NODE_SIGN_PUB
    return (PushVerifier.from_files([pub]) if pub.exists() else None), OriginVerifier.from_dir(sc.tls_dir)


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


GOAL_OVER = ("reached", "failed", "unreachable", "cancelled")  # the states that end a goal (protocol, 9)


def operator_name(sc: SessionConfig) -> str:
    """The name this tool reports goal statuses under: its certificate's name on a secured site
    (the ACL lets an operator write only ``goal_status/<its name>``), else ``operator``."""
    files = sc.tls_files()
    if files is None:
        return "operator"
    from pathlib import Path

    from security.authority import describe_certificate
    return describe_certificate(Path(files.cert).read_bytes())["cn"]


def put_cancel(session, robot: str, goal_id: str, name: str, why: str) -> None:
    import zenoh
    session.put(keys.goal_status(robot, name), m.encode(m.GoalStatus(
        robot=robot, goal_id=goal_id, agent=name, state="cancelled", next_agent=None, t_wall=time.time(),
        detail=why[:200])), congestion_control=zenoh.CongestionControl.BLOCK)


def alive_agents(session) -> list[str]:
    return sorted(str(r.ok.key_expr).rsplit("/", 1)[-1] for r in session.liveliness().get(keys.ALL_ALIVE, timeout=1.0)
                  if r.ok is not None and "/alive/va/" in str(r.ok.key_expr))


def _stop_on_signals(event: threading.Event, why: list) -> None:
    """SIGINT and SIGTERM end the wait (the goal is then cancelled, unless --keep)."""
    def on_signal(signum, _frame):
        why.append(signal.Signals(signum).name)
        event.set()
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)


def cmd_goal(args) -> int:
    """Send a goal and follow it to its end: every status as it arrives, then one last line. A goal
    this command stops waiting for (time-out, Ctrl-C, SIGTERM) is cancelled unless ``--keep``."""
    import zenoh

    from runtime.options import UsageError
    if args.cancel is not None:
        return cmd_goal_cancel(args)
    if args.agent is None or args.u is None or args.v is None:
        raise UsageError("goal: give --agent VA U V (a pixel of VA's image), or --cancel GOAL_ID")
    check_goal_pixel(args.u, args.v, args.agent)
    sc = client_session(args)
    me = operator_name(sc)
    goal = m.Goal(robot=args.robot, goal_id=args.goal_id or f"g{int(time.time() * 1000) % 10**9}",
                  agent=args.agent, u=args.u, v=args.v, t_wall=time.time())
    gid = goal.goal_id
    result: dict = {}
    over = threading.Event()
    interrupted: list[str] = []

    def say(text: str) -> None:
        if not args.json:
            print(f"goal {gid}: {text}", flush=True)

    def on_status(sample):
        gs, _ = m.try_decode(m.GoalStatus, sample.payload.to_bytes())
        if gs is None or gs.agent == me:
            return
        if gs.goal_id == gid:
            result.update(state=gs.state, agent=gs.agent, detail=gs.detail, next_agent=gs.next_agent)
            via = f" -> {gs.next_agent}" if gs.next_agent else ""
            say(f"{gs.agent}: {gs.state}{via}" + (f" ({gs.detail})" if gs.detail else ""))
            if gs.state in GOAL_OVER:
                over.set()
        elif gs.state == "cancelled" and gs.detail == f"replaced by {gid}":
            result.setdefault("replaced", []).append(gs.goal_id)
            say(f"replaces goal {gs.goal_id}, which was pending (one goal per robot; {gs.agent} told its client)")

    with open_session(sc) as session:
        settle_peers(session)
        alive = alive_agents(session)
        if args.agent not in alive:
            msg = f"goal: no agent {args.agent} is alive (alive agents: {', '.join(alive) or 'none'})"
            print(json.dumps({"goal_id": gid, "state": None, "error": msg}) if args.json else msg,
                  file=sys.stdout if args.json else sys.stderr, flush=True)
            return 1
        sub = session.declare_subscriber(keys.goal_statuses(args.robot), on_status)
        time.sleep(0.05)
        _stop_on_signals(over, interrupted)
        session.put(keys.goal(args.robot), m.encode(goal), congestion_control=zenoh.CongestionControl.BLOCK)
        say(f"sent to {args.agent} for robot {args.robot}: pixel ({args.u:g}, {args.v:g}); waiting up to "
            f"{args.timeout_s:g} s (--timeout-s)")
        ended = over.wait(args.timeout_s) and not interrupted
        if not ended:
            why = f"interrupted ({interrupted[0]})" if interrupted else f"gave up after {args.timeout_s:g} s"
            last = f"last heard: {result['agent']} {result['state']}" if "state" in result else "no agent answered"
            result["timed_out" if not interrupted else "interrupted"] = True
            if args.keep:
                say(f"{why}; {last}; left to the agents (--keep): cancel it with odvs-agent goal --cancel {gid}")
            else:
                put_cancel(session, args.robot, gid, me, f"its client {why}")
                result["cancelled"] = True
                say(f"{why}; {last}; cancelled it (--keep would leave it to the agents)")
        sub.undeclare()
    if ended and result.get("state") != "reached":
        say(f"not reached: {result.get('state')}")
    if args.json:
        print(json.dumps({"goal_id": gid, **result}, sort_keys=True))
    if interrupted:
        return 130
    return 0 if result.get("state") == "reached" else 1


def pending_goals(statuses: dict[str, dict]) -> dict[str, dict]:
    """{goal id: {"agents": [...], "age_s": ...}} from the agents' status reports (as dicts)."""
    out: dict[str, dict] = {}
    for a, s in sorted(statuses.items()):
        if s.get("goal_id"):
            g = out.setdefault(s["goal_id"], {"agents": [], "age_s": None})
            g["agents"].append(a)
            if s.get("goal_age_s") is not None:
                g["age_s"] = max(g["age_s"] or 0.0, s["goal_age_s"])
    return out


def _wait(pred, timeout_s: float, what: str) -> bool:
    from runtime.wait import WaitTimeout, wait_until
    try:
        return bool(wait_until(pred, timeout_s, what, step_s=0.05))
    except WaitTimeout:
        return False


def cmd_goal_cancel(args) -> int:
    """Cancel a goal by id: the agents that work on it (by their reports) drop it; waits, bounded by
    --timeout-s, until their reports show it gone."""
    sc = client_session(args)
    me, gid = operator_name(sc), args.cancel
    reports: dict[str, m.AgentStatus] = {}
    lock = threading.Lock()

    def on_report(sample):
        st, _ = m.try_decode(m.AgentStatus, sample.payload.to_bytes())
        if st is not None and keys.agent_of_key(str(sample.key_expr)) == st.agent:
            with lock:
                reports[st.agent] = st  # every agent's (those of another robot too: heard_all waits for all)

    def say(text: str) -> None:
        if not args.json:
            print(f"goal {gid}: {text}", flush=True)

    with open_session(sc) as session:
        settle_peers(session)
        sub = session.declare_subscriber(keys.ALL_STATUS, on_report)
        alive = set(alive_agents(session))
        def heard_all():  # every live agent of this robot reported once (about a second apart)
            with lock:
                return bool(alive) and alive <= set(reports)
        _wait(heard_all, min(5.0, args.timeout_s), "a report from every live agent")
        with lock:
            mine = {a: st for a, st in reports.items() if st.robot == args.robot}
            working = sorted(a for a, st in mine.items() if st.goal_id == gid)
            others = pending_goals({a: {"goal_id": st.goal_id, "goal_age_s": st.goal_age_s} for a, st in mine.items()})
        sent = time.time()
        put_cancel(session, args.robot, gid, me, f"cancelled by {me}")

        def dropped():
            with lock:
                return all(reports[a].t_wall >= sent and reports[a].goal_id != gid for a in working if a in reports)
        gone = _wait(dropped, args.timeout_s, f"{', '.join(working)} dropping {gid}") if working else True
        sub.undeclare()
    out = {"goal_id": gid, "cancelled": True, "working_before": working, "dropped": bool(gone and working)}
    if not working:
        rest = ", ".join(f"{g} ({', '.join(v['agents'])})" for g, v in others.items()) or "none"
        say(f"no agent works on it (pending goals: {rest}); the cancel was sent anyway")
    elif gone:
        say(f"cancelled; {', '.join(working)} no longer work on it")
    else:
        with lock:
            still = [a for a in working if a in reports and reports[a].goal_id == gid]
        out["still_working"] = still
        say(f"cancel sent, but after {args.timeout_s:g} s {', '.join(still) or 'some agent'} still report it")
    if args.json:
        print(json.dumps(out, sort_keys=True))
    return 0 if working and gone else 1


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
