"""The live commands of ``odvs-agent`` (everything that talks to other processes over Zenoh):

    odvs-agent run --id VA ...        one Vision Agent process (one per camera machine)
    odvs-agent status                 who is alive, who drives, goals and policy versions
    odvs-agent policy push FILE       give a trained policy to every present and future agent
    odvs-agent policy list            the policy records the agents hold
    odvs-agent policy pull ORIGIN     fetch one record into a policy file
    odvs-agent goal --agent VA U V    send the robot to pixel (U, V) of VA's image
    odvs-agent hub                    a Rerun hub for live viewing (processes send to it, viewers open it)
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from dataclasses import replace

from protocol import keys
from protocol import messages as m
from runtime.session import (SessionConfig, add_tls_options, check_security_files, open_session, settle_peers,
                              tls_overrides)


def add_zenoh_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument("--mode", choices=("peer", "client"), help="session mode (default peer)")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT", help="a peer or router to join (repeatable)")
    g.add_argument("--multicast", action="store_true", help="multicast scouting on (a camera LAN)")
    g.add_argument("--lease-ms", type=int, metavar="MS",
                   help="Zenoh link lease: a hung or cut-off peer is noticed after this long (see docs/reliability.md)")
    add_tls_options(g)


def session_from_args(args, base: SessionConfig | None = None) -> SessionConfig:
    sc = base or SessionConfig()
    kw = {}
    if args.mode:
        kw["mode"] = args.mode
    if args.listen:
        kw["listen"] = tuple(args.listen)
    if args.connect:
        kw["connect"] = tuple(args.connect)
    if args.multicast:
        kw["multicast"] = True
    if getattr(args, "lease_ms", None) is not None:
        kw["lease_ms"] = args.lease_ms
    kw.update(tls_overrides(args))
    sc = replace(sc, **kw) if kw else sc
    check_security_files(sc)
    return sc


def _client_session(args) -> SessionConfig:
    """A short-lived tool session: peer mode without listening, joined to the given seed."""
    sc = session_from_args(args)
    if not sc.connect and not sc.multicast:
        raise ValueError("give --connect ENDPOINT (a running agent, bridge or router) or --multicast")
    return sc


# --- run ----------------------------------------------------------------------------------------------
def capture_from_args(args, base):
    """The [camera] section with the ``run`` flags applied (--source, --fps, --loop, --ring, --ring-frames);
    a bad combination is a ValueError naming the key (camera.fps, camera.loop, ...)."""
    kw = {k: v for k, v in (("source", args.source), ("fps", args.fps), ("ring", args.ring),
                            ("ring_frames", args.ring_frames)) if v is not None}
    if args.loop:
        kw["loop"] = True
    if not kw:
        return base
    try:
        return replace(base, **kw)
    except ValueError as exc:
        raise ValueError(f"odvs-agent run: {exc}") from None


def limit_malloc_arenas(n: int) -> str:
    """Cap glibc's malloc arenas at ``n`` (``mallopt(M_ARENA_MAX)``; ``AgentConfig.malloc_arena_max``)
    before the process starts its threads. Returns what was done, for the log: nothing for n = 0,
    when MALLOC_ARENA_MAX is set in the environment (the operator's choice wins), or off glibc."""
    import ctypes
    import os

    if n == 0:
        return "malloc arenas: the C library's default"
    if "MALLOC_ARENA_MAX" in os.environ:
        return f"malloc arenas: MALLOC_ARENA_MAX={os.environ['MALLOC_ARENA_MAX']} from the environment"
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # glibc only: M_ARENA_MAX (-8) means something else elsewhere
    except (OSError, AttributeError):
        return "malloc arenas: not glibc, left alone"
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    M_ARENA_MAX = -8
    return f"malloc arenas: at most {n}" if mallopt(M_ARENA_MAX, n) == 1 else "malloc arenas: mallopt refused"


def cmd_run(args) -> int:
    from .node import VisionAgent
    from .settings import AgentConfig, load_agent_config

    cfg = load_agent_config(args.config) if args.config else AgentConfig()
    over = {k: v for k, v in (("id", args.id), ("robot", args.robot), ("camera", args.camera),
                              ("preset", args.preset), ("policy", args.policy), ("state_dir", args.state_dir),
                              ("adopt", args.adopt), ("time_scale", args.time_scale), ("seed", args.seed),
                              ("rerun", args.rerun), ("rerun_id", args.rerun_id))
            if v is not None}
    cfg = replace(cfg, **over, zenoh=session_from_args(args, cfg.zenoh))
    if args.no_learn:
        cfg = replace(cfg, online=replace(cfg.online, learn=False))
    if args.no_practice:
        cfg = replace(cfg, control=replace(cfg.control, practice=False))
    cfg = replace(cfg, capture=capture_from_args(args, cfg.capture))
    if args.site_public_key is not None:
        cfg = replace(cfg, security=replace(cfg.security, site_public_key=args.site_public_key))
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("odvs.agent").info("%s: %s", cfg.id, limit_malloc_arenas(cfg.malloc_arena_max))
    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    agent = VisionAgent(cfg)
    code = agent.run(stop)
    L = agent.learner
    print(f"odvs-agent {cfg.id}: stopped; episodes {L.episodes if L else 0}, hand-overs {agent.handovers}, "
          f"policy v{agent.record.version if agent.record else 0}, rejected messages {agent.warn.total}", flush=True)
    return code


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
    return {k: getattr(s, k) for k in m.AgentStatus.FIELDS}


def format_status(data: dict, now: float | None = None) -> str:
    lines = []
    for robot, ls in data["leases"].items():
        lines.append(f"robot {robot}: driven by {ls['holder'] or 'nobody'} (epoch {ls['epoch']}"
                     f"{', E-STOP latched' if ls['estop'] else ''}); commands accepted {ls['accepted']}, "
                     f"fenced {ls['fenced']}, stale {ls['stale']}")
    head = f"{'agent':<8} {'mode':<9} {'sees':<5} {'drives':<6} {'policy':<22} {'ver':>4} {'episodes':>8} " \
           f"{'success':>7} {'peers':>5} {'gates':>5} {'detect':>7} {'frames':>7} {'dropped':>7} {'rejected':>8}"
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
    lines += hints
    others = [k for k in data["alive"] if "/va/" not in k]
    lines.append("also alive: " + (", ".join(others) if others else "-"))
    return "\n".join(lines)


def cmd_status(args) -> int:
    data = collect_status(_client_session(args), args.listen_s)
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
    found, refused = fetch_records(_client_session(args))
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
    found, _ = fetch_records(_client_session(args))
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
    sc = _client_session(args)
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
def cmd_goal(args) -> int:
    import zenoh
    goal = m.Goal(robot=args.robot, goal_id=args.goal_id or f"g{int(time.time() * 1000) % 10**9}",
                  agent=args.agent, u=args.u, v=args.v, t_wall=time.time())
    result: dict = {}
    done = threading.Event()

    def on_status(sample):
        gs, _ = m.try_decode(m.GoalStatus, sample.payload.to_bytes())
        if gs is not None and gs.goal_id == goal.goal_id:
            result.update(state=gs.state, agent=gs.agent, detail=gs.detail)
            if not args.json:
                print(f"{gs.state}: {gs.detail}", flush=True)
            if gs.state in ("reached", "failed", "unreachable"):
                done.set()

    with open_session(_client_session(args)) as session:
        settle_peers(session)
        sub = session.declare_subscriber(keys.goal_statuses(args.robot), on_status)
        time.sleep(0.05)
        session.put(keys.goal(args.robot), m.encode(goal), congestion_control=zenoh.CongestionControl.BLOCK)
        done.wait(args.timeout_s)
        sub.undeclare()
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


def add_live_commands(sub) -> None:
    r = sub.add_parser("run", help="run one Vision Agent process (one per camera machine)")
    r.add_argument("--id", help="this agent's id (default va1; also its camera's id)")
    r.add_argument("--config", metavar="TOML", help="agent configuration file")
    r.add_argument("--robot", help="the robot it drives (default r1)")
    r.add_argument("--camera", help="camera id when it differs from the agent id")
    r.add_argument("--preset", help="learning preset (state layout; default paper)")
    r.add_argument("--policy", metavar="FILE", help="start from this policy file when the state dir holds none")
    r.add_argument("--state-dir", metavar="DIR", help="where the agent keeps its table (default ./state)")
    r.add_argument("--adopt", help="best | rank | none | origin:<id> (default best)")
    r.add_argument("--time-scale", type=float, help="the world's clock speed (simulation)")
    r.add_argument("--seed", type=int)
    r.add_argument("--no-learn", action="store_true", help="drive with the policy, never change it")
    r.add_argument("--no-practice", action="store_true", help="hold still when there is no goal")
    r.add_argument("--rerun", metavar="MODE", help="live viewing: off (default), save:PATH, connect[:URL] or serve[:PORT] (comma-joined)")
    r.add_argument("--rerun-id", metavar="ID", help="recording id shared by the processes of one run")
    r.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    r.add_argument("--site-public-key", metavar="PEM", help="accept pushed policies only when signed by this site "
                   "key (security.site_public_key; default the --tls-dir's policy_signing.pub, 'off': none)")
    c = r.add_argument_group("camera source ([camera] section)")
    c.add_argument("--source", metavar="SRC", help="zenoh (default: the simulator or a camera bridge) | device:N | "
                   "file:PATH | url:rtsp://... or url:http://... (OpenCV VideoCapture)")
    c.add_argument("--fps", type=float, help="file: play at this rate (default the file's); device: ask for it")
    c.add_argument("--loop", action="store_true", help="file: start again at its end")
    c.add_argument("--ring", choices=("config", "auto"),
                   help="the ring's centre: config (the preset's cx, cy; default) or auto (measured in the first frames)")
    c.add_argument("--ring-frames", type=int, metavar="N", help="frames the ring is measured in (default 10)")
    add_zenoh_options(r)
    r.set_defaults(func=cmd_run)

    s = sub.add_parser("status", help="who is alive, who drives, policies (of a running system)")
    add_zenoh_options(s)
    s.add_argument("--listen-s", type=float, default=1.5, help="how long to listen for reports")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_status)

    p = sub.add_parser("policy", help="push, list or pull policy records of a running system")
    psub = p.add_subparsers(dest="policy_command", required=True)
    pp = psub.add_parser("push", help="give a trained policy to every present and future agent")
    pp.add_argument("file", metavar="FILE")
    pp.add_argument("--preset", default="paper", help="the agents' learning preset (layout check)")
    pp.add_argument("--wait-s", type=float, default=5.0, help="how long to wait for the agents to adopt it")
    pp.add_argument("--sign-key", metavar="KEY", help="sign the record with the site's policy-signing key "
                    "(policy_signing.key); agents with the site's public key accept only signed pushes")
    pp.add_argument("--signature", metavar="SIG", help="a signature file made by odvs-site sign-policy")
    add_zenoh_options(pp)
    pp.add_argument("--json", action="store_true")
    pp.set_defaults(func=cmd_policy_push)
    pl = psub.add_parser("list", help="the records the agents hold")
    add_zenoh_options(pl)
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(func=cmd_policy_list)
    pu = psub.add_parser("pull", help="fetch one origin's record into a file")
    pu.add_argument("origin")
    pu.add_argument("--out", required=True, metavar="FILE")
    add_zenoh_options(pu)
    pu.add_argument("--json", action="store_true")
    pu.set_defaults(func=cmd_policy_pull)

    g = sub.add_parser("goal", help="send the robot to a pixel of an agent's image")
    g.add_argument("u", type=float)
    g.add_argument("v", type=float)
    g.add_argument("--agent", required=True, help="whose image the pixel is in")
    g.add_argument("--robot", default="r1")
    g.add_argument("--goal-id")
    g.add_argument("--timeout-s", type=float, default=60.0)
    add_zenoh_options(g)
    g.add_argument("--json", action="store_true")
    g.set_defaults(func=cmd_goal)

    h = sub.add_parser("hub", help="a Rerun hub for live viewing: processes send to it, viewers open it")
    h.add_argument("--port", type=int, default=9876, help="gRPC port the processes send to (default 9876)")
    h.add_argument("--web-port", type=int, help="the web viewer's port (default 9090 beside 9876, else port + 1)")
    h.add_argument("--bind", default="0.0.0.0", help="address to listen on (default 0.0.0.0: other machines too)")
    h.add_argument("--host", help="this machine's name or address as the viewers reach it (for the printed URLs)")
    h.add_argument("--cors", action="append", metavar="ORIGIN",
                   help="another origin the web page may be served from (e.g. http://hub.lab:9090; repeatable)")
    h.add_argument("--memory-limit", default="1GiB", help="what the hub buffers for late viewers (default 1GiB)")
    h.add_argument("--agents", metavar="VA,VA,...", help="send the default layout for these agents")
    h.add_argument("--robots", default="r1", metavar="R,R,...", help="... and these robots (default r1)")
    h.add_argument("--world", action="store_true", help="... with the simulated world's map")
    h.add_argument("--rerun-id", default="odvs", metavar="ID", help="the recording id the processes use (default odvs)")
    h.add_argument("--json", action="store_true", help="print the URLs as one JSON object")
    h.set_defaults(func=cmd_hub)

