"""The live commands of ``odvs-agent`` (everything that talks to other processes over Zenoh); ``run``
is here, the operator's tools on a running site are in ``agent.site_tools``:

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
import logging
import signal
import sys
import threading

from runtime.config import Schema, load
from runtime.options import (
    UsageError,
    add_config_options,
    add_session_options,
    layers,
    print_config,
)
from runtime.session import SessionConfig, check_security_files

SESSION_SCHEMA = Schema(SessionConfig, root="zenoh")


def client_session(args) -> SessionConfig:
    """A short-lived tool's session (status, policy, goal): the session flags and the environment's
    ODVS_ZENOH__* over the defaults; peer mode without listening, joined to the given seed."""
    sc, _ = load(SESSION_SCHEMA, layers(args, sections=("zenoh",)))
    check_security_files(sc)
    if not sc.connect and not sc.multicast:
        raise UsageError("give --connect ENDPOINT (a running agent, bridge or router) or --multicast")
    return sc


# --- run ----------------------------------------------------------------------------------------------
# The named flags of ``run`` (and ``config``): dest -> (section.key, flag, value transform). Every
# other key is set with --config or --set.
RUN_FLAGS: dict[str, tuple[str, str, object]] = {
    "id": ("agent.id", "--id", None), "robot": ("agent.robot", "--robot", None),
    "camera": ("agent.camera", "--camera", None), "preset": ("agent.preset", "--preset", None),
    "policy": ("agent.policy", "--policy", None), "state_dir": ("agent.state_dir", "--state-dir", None),
    "adopt": ("agent.adopt", "--adopt", None), "time_scale": ("agent.time_scale", "--time-scale", None),
    "seed": ("agent.seed", "--seed", None), "rerun": ("agent.rerun", "--rerun", None),
    "rerun_id": ("agent.rerun_id", "--rerun-id", None),
    "no_learn": ("online.learn", "--no-learn", lambda v: False if v else None),
    "no_practice": ("control.practice", "--no-practice", lambda v: False if v else None),
    "site_public_key": ("security.site_public_key", "--site-public-key", None),
    "source": ("camera.source", "--source", None), "fps": ("camera.fps", "--fps", None),
    "loop": ("camera.loop", "--loop", lambda v: True if v else None), "ring": ("camera.ring", "--ring", None),
    "ring_frames": ("camera.ring_frames", "--ring-frames", None),
}


def agent_config_from_args(args):
    """The agent's configuration from ``--config``, the environment, ``--set`` and the flags, and
    where each value came from; a bad value is a ``ConfigError`` naming its source and key."""
    from .settings import SCHEMA, load_agent

    named, flags = {}, {}
    for dest, (dotted, flag, transform) in RUN_FLAGS.items():
        value = getattr(args, dest, None)
        named[dotted] = transform(value) if transform else value
        flags[dotted] = flag
    cfg, prov = load_agent(layers(args, named, flags, sections=SCHEMA.keys()))
    check_security_files(cfg.zenoh)
    return cfg, prov


def _add_run_options(r: argparse.ArgumentParser) -> None:
    add_config_options(r, "the agent's configuration file (TOML: [agent], [control], [online], [sarsa], [lem], ...)")
    r.add_argument("--id", help="this agent's id (default va1; also its camera's id)")
    r.add_argument("--robot", help="the robot it drives (default r1)")
    r.add_argument("--camera", help="camera id when it differs from the agent id")
    r.add_argument("--preset", help="learning preset (state layout; default paper)")
    r.add_argument("--policy", metavar="FILE", help="start from this policy file when the state dir holds none")
    r.add_argument("--state-dir", metavar="DIR", help="where the agent keeps its table (default ./state)")
    r.add_argument("--adopt", help="best | rank | none | origin:<id> (default best)")
    r.add_argument("--time-scale", type=float, help="the world's clock speed (simulation)")
    r.add_argument("--seed", type=int, help="random seed of exploration and practice (agent.seed; default 0)")
    r.add_argument("--no-learn", action="store_true", help="drive with the policy, never change it (online.learn)")
    r.add_argument("--no-practice", action="store_true", help="hold still when there is no goal (control.practice)")
    r.add_argument("--rerun", metavar="MODE", help="live viewing: off (default), save:PATH, connect[:URL] or serve[:PORT] (comma-joined)")
    r.add_argument("--rerun-id", metavar="ID", help="recording id shared by the processes of one run")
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
    add_session_options(r)
    r.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                   help="what the log shows (default info)")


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


def cmd_config(args) -> int:
    """``odvs-agent config``: the configuration ``run`` would use with the same options."""
    from .settings import SCHEMA

    cfg, prov = agent_config_from_args(args)
    print_config(cfg, SCHEMA, prov, args.json, title=f"odvs-agent run: agent {cfg.id}")
    return 0


def cmd_run(args) -> int:
    from .node import VisionAgent

    cfg, _ = agent_config_from_args(args)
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
    c, rec = agent.controller, agent.keeper.record
    print(f"odvs-agent {cfg.id}: stopped; episodes {c.learner.episodes}, hand-overs {c.handovers}, "
          f"policy v{rec.version if rec else 0}, rejected messages {agent.report.limiter.total}", flush=True)
    return code


def add_live_commands(sub) -> None:
    from .site_tools import (
        cmd_goal,
        cmd_hub,
        cmd_policy_list,
        cmd_policy_pull,
        cmd_policy_push,
        cmd_status,
    )

    r = sub.add_parser("run", help="run one Vision Agent process (one per camera machine)")
    _add_run_options(r)
    r.set_defaults(func=cmd_run)

    cf = sub.add_parser("config", help="print the configuration `run` would use with these options, and where "
                        "each value comes from (default, preset, file, environment, flag)")
    _add_run_options(cf)
    cf.add_argument("--json", action="store_true", help="one JSON object: config and sources")
    cf.set_defaults(func=cmd_config)

    s = sub.add_parser("status", help="who is alive, who drives, policies (of a running system)")
    add_session_options(s)
    s.add_argument("--listen-s", type=float, default=1.5, help="how long to listen for reports (default 1.5 s)")
    s.add_argument("--json", action="store_true", help="one JSON object on stdout")
    s.set_defaults(func=cmd_status)

    p = sub.add_parser("policy", help="push, list or pull policy records of a running system")
    psub = p.add_subparsers(dest="policy_command", required=True)
    pp = psub.add_parser("push", help="give a trained policy to every present and future agent")
    pp.add_argument("file", metavar="FILE", help="the policy file (.npz) to push")
    pp.add_argument("--preset", default="paper", help="the agents' learning preset (layout check; default paper)")
    pp.add_argument("--wait-s", type=float, default=5.0,
                    help="how long to wait for the agents to adopt it (default 5 s)")
    pp.add_argument("--sign-key", metavar="KEY", help="sign the record with the site's policy-signing key "
                    "(policy_signing.key); agents with the site's public key accept only signed pushes")
    pp.add_argument("--signature", metavar="SIG", help="a signature file made by odvs-site sign-policy")
    add_session_options(pp)
    pp.add_argument("--json", action="store_true", help="one JSON object on stdout")
    pp.set_defaults(func=cmd_policy_push)
    pl = psub.add_parser("list", help="the records the agents hold")
    add_session_options(pl)
    pl.add_argument("--json", action="store_true", help="one JSON object on stdout")
    pl.set_defaults(func=cmd_policy_list)
    pu = psub.add_parser("pull", help="fetch one origin's record into a file")
    pu.add_argument("origin", help="whose record: an origin as `policy list` shows it (an agent id, or the push origin)")
    pu.add_argument("--out", required=True, metavar="FILE", help="the policy file (.npz) to write")
    add_session_options(pu)
    pu.add_argument("--json", action="store_true", help="one JSON object on stdout")
    pu.set_defaults(func=cmd_policy_pull)

    g = sub.add_parser("goal", help="send the robot to a pixel of an agent's image (or cancel a goal)",
                       description="Send the robot to pixel (U, V) of agent VA's image and follow the goal to "
                       "its end; a goal this command stops waiting for (time-out, Ctrl-C) is cancelled unless "
                       "--keep. One goal per robot: a new goal replaces the pending one. Exit 0 reached, 1 not "
                       "(failed, cancelled, timed out), 2 usage, 3 bad input, 130 interrupted.")
    g.add_argument("u", type=float, nargs="?", help="the target's image column in that agent's image (px, 0-639)")
    g.add_argument("v", type=float, nargs="?", help="the target's image row (px, 0-479)")
    g.add_argument("--agent", help="whose image the pixel is in (required unless --cancel)")
    g.add_argument("--robot", default="r1", help="the robot to send there (default r1)")
    g.add_argument("--goal-id", help="the goal's id, to follow it in status and the agents' logs (default: a new one)")
    g.add_argument("--timeout-s", type=float, default=60.0,
                   help="wall seconds to wait for the goal to be reached before giving up (default 60); "
                   "with --cancel: for the agents to drop it")
    g.add_argument("--keep", action="store_true",
                   help="when this command gives up or is interrupted, leave the goal to the agents (default: cancel it)")
    g.add_argument("--cancel", metavar="GOAL_ID", help="cancel this goal (as status shows it) instead of sending one")
    add_session_options(g)
    g.add_argument("--json", action="store_true", help="one JSON object on stdout")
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

