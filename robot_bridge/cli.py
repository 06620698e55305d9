"""``odvs-bridge``: run the robot bridge of one robot, or operate its e-stop.

    odvs-bridge run --robot r1 --listen tcp/127.0.0.1:7447 [--connect E ...] [--config bridge.toml]
                    [--time-scale 1.0] [--state-dir DIR] [--driver sim|udp|ros2] [--robot-addr HOST:PORT]
                    [--ros2-connect E] [--ros2-tls-dir DIR] [--ros2-mode rmw_zenoh|plain] [--ros2-namespace NS] [--ros2-domain-id N]
                    [--ros2-message auto|twist|twist_stamped]
                    [--udp-ttl-ms MS] [--rerun MODE --rerun-id ID] [--json]
    odvs-bridge estop --robot r1 --connect E [--reset] [--reason TEXT] [--by NAME] [--timeout S] [--json]
    odvs-bridge status --robot r1 --connect E [--timeout S] [--json]
    odvs-bridge emulate-robot [--listen 127.0.0.1:9000] [--telemetry-hz 20] [--json-status-every S] [--json]

Exit codes: 0 success; 1 runtime failure (no bridge answered, session refused, another bridge of
this robot alive, epoch store unusable); 2 usage error; 3 bad configuration (the message names the key).
"""
from __future__ import annotations

import argparse
import json
import logging
import queue
import signal
import sys
import threading
import time

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE, EXIT_BAD_CONFIG = 0, 1, 2, 3
PROG = "odvs-bridge"


def _emit(args, text: str, obj: dict) -> None:
    print(json.dumps(obj) if args.json else text, flush=True)


def _session_config(args):
    """A short-lived tool's session (estop, status): the session flags over the environment's
    ODVS_ZENOH__* and the defaults."""
    from runtime.config import Schema, load
    from runtime.options import layers
    from runtime.session import SessionConfig, check_security_files

    sc, _ = load(Schema(SessionConfig, root="zenoh"), layers(args, sections=("zenoh",)))
    check_security_files(sc)
    return sc


_ConfigError = ValueError  # what _session_config raises (runtime.config.ConfigError, security.SecurityError)

# The named flags of ``run`` (and ``config``): dest -> (section.key, flag). Every other key is set
# with --config or --set.
RUN_FLAGS = {
    "robot": ("bridge.robot", "--robot"), "driver": ("bridge.driver", "--driver"),
    "time_scale": ("bridge.time_scale", "--time-scale"), "state_dir": ("bridge.state_dir", "--state-dir"),
    "udp_ttl_ms": ("bridge.udp_ttl_ms", "--udp-ttl-ms"), "rerun": ("bridge.rerun", "--rerun"),
    "rerun_id": ("bridge.rerun_id", "--rerun-id"),
    "ros2_connect": ("ros2.connect", "--ros2-connect"), "ros2_tls_dir": ("ros2.tls_dir", "--ros2-tls-dir"),
    "ros2_mode": ("ros2.mode", "--ros2-mode"), "ros2_namespace": ("ros2.namespace", "--ros2-namespace"),
    "ros2_domain_id": ("ros2.domain_id", "--ros2-domain-id"), "ros2_message": ("ros2.message", "--ros2-message"),
}


def bridge_settings_from_args(args):
    """The bridge's configuration (``BridgeSettings``) from ``--config``, the environment, ``--set``
    and the flags, and where each value came from."""
    from runtime.options import layers
    from runtime.session import check_security_files

    from .config import SCHEMA, load_bridge

    named = {dotted: getattr(args, dest, None) for dest, (dotted, _) in RUN_FLAGS.items()}
    flags = {dotted: flag for dotted, flag in RUN_FLAGS.values()}
    if getattr(args, "robot_addr", None) is not None:
        named["bridge.udp_host"], named["bridge.udp_port"] = args.robot_addr
        flags["bridge.udp_host"] = flags["bridge.udp_port"] = "--robot-addr"
    settings, prov = load_bridge(layers(args, named, flags, sections=SCHEMA.keys()))
    check_security_files(settings.zenoh)
    return settings, prov


def _valid_id(robot: str) -> bool:
    from protocol import keys

    try:
        keys.check_id("robot", robot)
        return True
    except keys.BadIdError as exc:
        print(f"{PROG}: error: --robot: {exc}", file=sys.stderr)
        return False


# --- run ---------------------------------------------------------------------------------------------
def _loaded(args):
    """``bridge_settings_from_args`` for run and config; a refused configuration is said (None)."""
    try:
        return bridge_settings_from_args(args)
    except ValueError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return None


def cmd_config(args) -> int:
    """``odvs-bridge config``: the configuration ``run`` would use with the same options."""
    from runtime.options import print_config

    from .config import SCHEMA

    loaded = _loaded(args)
    if loaded is None:
        return EXIT_BAD_CONFIG
    settings, prov = loaded
    print_config(settings, SCHEMA, prov, args.json, title=f"odvs-bridge run: robot {settings.bridge.robot}")
    return EXIT_OK


def cmd_run(args) -> int:
    from .drivers import make_driver
    from .epochs import EpochStoreError
    from .node import BridgeConflictError, run_bridge

    loaded = _loaded(args)
    if loaded is None:
        return EXIT_BAD_CONFIG
    settings, _ = loaded
    cfg, sc, ros2 = settings.bridge, settings.zenoh, settings.ros2 if settings.bridge.driver == "ros2" else None
    if not sc.listen and not sc.connect:
        print(f"{PROG}: error: give --listen (a peer must be reachable) and/or --connect", file=sys.stderr)
        return EXIT_USAGE
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format=f"{PROG} {cfg.robot}: %(message)s")
    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    def on_ready(info) -> None:
        where = ", ".join(info.listen) or "nothing"
        text = f"{PROG} {info.robot}: ready (epoch > {info.highest_epoch}, listening {where})"
        _emit(args, text, {"event": "ready", "robot": info.robot, "highest_epoch": info.highest_epoch,
                           "listen": list(info.listen), "connect": list(info.connect),
                           "time_scale": info.time_scale, "state_file": info.state_file})

    try:
        summary = run_bridge(cfg, sc, time_scale=cfg.time_scale, state_dir=cfg.state_dir or None,
                             stop_event=stop, on_ready=on_ready,
                             rerun=cfg.rerun, rerun_id=cfg.rerun_id,
                             driver_factory=(lambda s, r: make_driver("ros2", s, r, cfg, ros2)) if ros2 else None)
    except (EpochStoreError, BridgeConflictError, RuntimeError) as exc:
        print(f"{PROG} {cfg.robot}: error: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    counts = ", ".join(f"{k} {summary[k]}" for k in ("accepted", "fenced", "stale", "out_of_order",
                                                     "estop_dropped", "bad_request", "watchdog_trips"))
    _emit(args, f"{PROG} {cfg.robot}: stopped (epoch {summary['epoch']}; {counts})", {"event": "stopped", **summary})
    return EXIT_OK


# --- estop and status: short-lived operator sessions ---------------------------------------------------
def _wait_bridge(session, robot: str, deadline: float) -> bool:
    from protocol import keys

    while time.monotonic() < deadline:
        replies = session.liveliness().get(keys.alive_bridge(robot), timeout=0.5)
        if any(r.ok is not None for r in replies):
            return True
        time.sleep(0.05)
    return False


def _lease_states(session, robot: str):
    """A queue of decoded LeaseState messages of ``robot`` (with their arrival monotonic time)."""
    from protocol import keys
    from protocol.messages import LeaseState, try_decode

    q: queue.Queue = queue.Queue(maxsize=1000)

    def cb(sample) -> None:
        msg, _ = try_decode(LeaseState, sample.payload.to_bytes())
        if msg is not None:
            try:
                q.put_nowait((time.monotonic(), msg))
            except queue.Full:
                pass

    return q, session.declare_subscriber(keys.lease(robot), cb)


def _state_dict(m) -> dict:
    return {"robot": m.robot, "epoch": m.epoch, "holder": m.holder, "cause": m.cause, "estop": m.estop,
            "t_wall": m.t_wall, "accepted": m.accepted, "fenced": m.fenced, "stale": m.stale, "moving": m.moving,
            "odom_received": m.odom_received, "odom_age_s": m.odom_age_s, "odom_x": m.odom_x, "odom_y": m.odom_y,
            "odom_yaw": m.odom_yaw}


def odometry_text(m) -> str:
    """The status line's odometry part ("" when the bridge's driver reads no odometry)."""
    if m.odom_received is None:
        return ""
    if not m.odom_received or m.odom_age_s is None:
        return "; odometry: none received yet"
    pose = ("no pose" if m.odom_x is None or m.odom_y is None or m.odom_yaw is None
            else f"x {m.odom_x:.3f} y {m.odom_y:.3f} yaw {m.odom_yaw:.3f}")
    return f"; odometry: {m.odom_received} received, last {pose}, {m.odom_age_s:.2f} s ago"


def cmd_estop(args) -> int:
    import zenoh

    from protocol import keys
    from protocol.messages import EStop, encode
    from runtime.session import open_session

    try:
        sc = _session_config(args)
        keys.check_id("robot", args.robot)
    except (_ConfigError, keys.BadIdError) as exc:  # a bad value: bad input, named
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    engage = not args.reset
    deadline = time.monotonic() + args.timeout
    try:
        session = open_session(sc)
    except RuntimeError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    try:
        q, sub = _lease_states(session, args.robot)
        if not _wait_bridge(session, args.robot, deadline):
            print(f"{PROG} {args.robot}: error: no bridge answered within {args.timeout:g} s "
                  f"(no token {keys.alive_bridge(args.robot)})", file=sys.stderr)
            return EXIT_RUNTIME
        pub = session.declare_publisher(keys.estop(args.robot), encoding=zenoh.Encoding("application/msgpack"),
                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                        priority=zenoh.Priority.REAL_TIME, express=True)
        payload = encode(EStop(robot=args.robot, engage=engage, by=args.by[:64], reason=args.reason[:256]))
        confirmed = None
        first_put = time.monotonic()
        while confirmed is None and time.monotonic() < deadline:
            pub.put(payload)  # idempotent: repeated until the bridge confirms
            resend_at = time.monotonic() + 0.2
            while confirmed is None and time.monotonic() < min(resend_at, deadline):
                try:
                    t, m = q.get(timeout=0.02)
                except queue.Empty:
                    continue
                if t >= first_put and m.estop == engage and m.cause in ("estop", "reset"):
                    confirmed = m
        pub.undeclare()
        sub.undeclare()
    finally:
        session.close()
    if confirmed is None:
        print(f"{PROG} {args.robot}: error: the bridge did not confirm the e-stop "
              f"{'engage' if engage else 'reset'} within {args.timeout:g} s", file=sys.stderr)
        return EXIT_RUNTIME
    word = "ENGAGED" if engage else "reset"
    _emit(args, f"{PROG} {args.robot}: e-stop {word} (epoch {confirmed.epoch}, holder {confirmed.holder or 'none'})",
          {"event": "estop", "engaged": engage, **_state_dict(confirmed)})
    return EXIT_OK


def cmd_status(args) -> int:
    from protocol import keys
    from runtime.session import open_session

    try:
        sc = _session_config(args)
        keys.check_id("robot", args.robot)
    except (_ConfigError, keys.BadIdError) as exc:  # a bad value: bad input, named
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    deadline = time.monotonic() + args.timeout
    try:
        session = open_session(sc)
    except RuntimeError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    m = None
    try:
        q, sub = _lease_states(session, args.robot)
        try:
            _, m = q.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            pass
        sub.undeclare()
    finally:
        session.close()
    if m is None:
        print(f"{PROG} {args.robot}: error: no lease state heard within {args.timeout:g} s", file=sys.stderr)
        return EXIT_RUNTIME
    _emit(args, f"{PROG} {m.robot}: epoch {m.epoch}, holder {m.holder or 'none'}, "
                f"e-stop {'ENGAGED' if m.estop else 'off'}, {'moving' if m.moving else 'at rest'}; "
                f"accepted {m.accepted}, fenced {m.fenced}, stale {m.stale}{odometry_text(m)}",
          {"event": "status", **_state_dict(m)})
    return EXIT_OK


# --- emulate-robot: the reference RBP/1 robot -----------------------------------------------------------
EMULATOR = f"{PROG} emulate-robot"


def _emulator_status(emu, st) -> dict:
    return {"event": "status", "t_wall": emu.wall(st.t), "x": st.x, "y": st.y, "yaw": st.yaw, "v": st.v,
            "w": st.w, "estopped": st.estopped, "watchdog_stopped": st.watchdog_stopped, "fault": st.fault,
            "ack_seq": st.last_seq or 0, "moving": st.moving,
            "rest_since_wall": None if st.rest_since is None else emu.wall(st.rest_since),
            "peer": None if st.peer is None else f"{st.peer[0]}:{st.peer[1]}", **st.counters}


def cmd_emulate_robot(args) -> int:
    from .emulator import RobotEmulator

    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    emu = RobotEmulator(args.listen, telemetry_hz=args.telemetry_hz)
    try:
        emu.start()
    except OSError as exc:
        print(f"{EMULATOR}: error: cannot listen on udp {args.listen[0]}:{args.listen[1]}: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    host, port = emu.address
    try:
        _emit(args, f"{EMULATOR}: ready (RBP/1 on udp/{host}:{port}, telemetry {args.telemetry_hz:g} Hz)",
              {"event": "ready", "host": host, "port": port, "telemetry_hz": args.telemetry_hz})
        every = args.json_status_every
        next_status = time.monotonic() + every if every else None
        while not stop.is_set():
            if next_status is None:
                stop.wait(1.0)
                continue
            stop.wait(max(0.0, next_status - time.monotonic()))
            if stop.is_set():
                break
            print(json.dumps(_emulator_status(emu, emu.state())), flush=True)
            next_status += every
            if next_status < time.monotonic():
                next_status = time.monotonic() + every
    finally:
        emu.stop()
    st = emu.state()
    c = st.counters
    text = (f"{EMULATOR}: stopped (accepted {c['accepted']}, restarts {c['restarts']}, stale {c['stale']}; dropped "
            + ", ".join(f"{r} {c[r]}" for r in ("length", "magic", "version", "crc", "value"))
            + f"; ttl_stops {c['ttl_stops']}, estops {c['estops']}, clears {c['clears']}; telemetry "
              f"{c['telemetry_sent']}; pose x {st.x:.3f} y {st.y:.3f} yaw {st.yaw:.3f})")
    _emit(args, text, {**_emulator_status(emu, st), "event": "stopped"})
    return EXIT_OK


# --- argument parsing -------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # usage errors exit 2 (argparse's own convention, kept explicit)
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(EXIT_USAGE)


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def _udp_addr(allow_port_0: bool):
    def parse(text: str) -> tuple[str, int]:
        from .rbp import parse_addr

        try:
            host, port = parse_addr(text, "address")
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        if port == 0 and not allow_port_0:
            raise argparse.ArgumentTypeError(f"port 0 in {text!r}: give the robot's port")
        return host, port
    return parse


def _int_arg(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _add_run_options(r: argparse.ArgumentParser) -> None:
    from runtime.options import add_config_options, add_session_options

    from .drivers import DRIVER_KINDS

    add_config_options(r, "the bridge's configuration file (TOML: [bridge], [zenoh], [ros2])")
    r.add_argument("--robot", default=None, help="robot id (bridge.robot; default r1)")
    add_session_options(r)
    r.add_argument("--time-scale", type=_positive, default=None,
                   help="simulated seconds per wall second (bridge.time_scale; default 1)")
    r.add_argument("--state-dir", metavar="DIR", help="where the epoch store lives (bridge.state_dir; default: "
                   "in memory only)")
    r.add_argument("--driver", choices=DRIVER_KINDS, default=None,
                   help="platform driver: sim (default, or the config's), udp (an RBP/1 robot) or ros2 "
                        "(a ROS 2 robot over rmw_zenoh or a plain cmd_vel key; the [ros2] table)")
    r.add_argument("--ros2-connect", action="append", default=None, metavar="ENDPOINT",
                   help="the ROS 2 robot's Zenoh router, e.g. tcp/192.168.1.20:7447 (repeatable; ros2.connect)")
    r.add_argument("--ros2-tls-dir", default=None, metavar="DIR",
                   help="mutual TLS to the robot's router with this node directory of odvs-site (ros2.tls_dir)")
    r.add_argument("--ros2-mode", choices=("rmw_zenoh", "plain"), default=None,
                   help="rmw_zenoh (ROS 2 with rmw_zenoh) or plain (zenoh-bridge-ros2dds, zenoh-pico); ros2.mode")
    r.add_argument("--ros2-namespace", default=None, metavar="NS", help="the robot's ROS namespace (ros2.namespace)")
    r.add_argument("--ros2-domain-id", type=_int_arg, default=None, metavar="N", help="ROS_DOMAIN_ID (ros2.domain_id)")
    r.add_argument("--ros2-message", choices=("auto", "twist", "twist_stamped"), default=None,
                   help="cmd_vel type: auto (read it from the robot's subscription) or fixed (ros2.message)")
    r.add_argument("--robot-addr", type=_udp_addr(False), default=None, metavar="HOST:PORT",
                   help="the RBP/1 robot's UDP address (driver udp; bridge.udp_host and udp_port)")
    r.add_argument("--udp-ttl-ms", type=_int_arg, default=None, metavar="MS",
                   help="TTL of each RBP/1 datagram on the robot (default 300; bridge.udp_ttl_ms)")
    r.add_argument("--rerun", metavar="MODE", default=None,
                   help="live viewing: off (default), save:PATH, connect[:URL] or serve[:PORT] (bridge.rerun)")
    r.add_argument("--rerun-id", metavar="ID", default=None, help="recording id shared by the processes of one run")
    r.add_argument("--json", action="store_true", help="print JSON objects instead of text lines")
    r.add_argument("-v", "--verbose", action="store_true", help="log every lease decision (debug)")


def build_parser() -> argparse.ArgumentParser:
    from runtime.options import add_session_options

    p = _Parser(prog=PROG, description="odvs-bridge: the robot bridge process (lease arbiter, watchdog, limits, "
                "e-stop, drivers) and its operator tools.")
    from runtime.options import add_version
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def tool_opts(s) -> None:
        s.add_argument("--robot", required=True, help="robot id")
        add_session_options(s, connect_required=True)
        s.add_argument("--json", action="store_true", help="print JSON objects instead of text lines")

    r = sub.add_parser("run", help="run the bridge of one robot")
    _add_run_options(r)
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("config", help="print the configuration `run` would use with these options, and where "
                       "each value comes from (default, file, environment, flag)")
    _add_run_options(c)
    c.set_defaults(func=cmd_config)

    e = sub.add_parser("estop", help="engage (or --reset) the latched e-stop of a robot and wait for confirmation")
    tool_opts(e)
    e.add_argument("--reset", action="store_true", help="clear the e-stop (the only way)")
    e.add_argument("--reason", default="", help="why (shown in the bridge's log; default none)")
    e.add_argument("--by", default="operator", help="who (default operator)")
    e.add_argument("--timeout", type=_positive, default=5.0, help="wall seconds to wait for the bridge (default 5)")
    e.set_defaults(func=cmd_estop)

    s = sub.add_parser("status", help="print the next lease state a robot's bridge publishes")
    tool_opts(s)
    s.add_argument("--timeout", type=_positive, default=3.0, help="wall seconds to wait (default 3)")
    s.set_defaults(func=cmd_status)

    m = sub.add_parser("emulate-robot", help="run a reference RBP/1 robot on UDP (tests, firmware authors)")
    m.add_argument("--listen", type=_udp_addr(True), default=("127.0.0.1", 9000), metavar="HOST:PORT",
                   help="UDP address to bind (default 127.0.0.1:9000; port 0 picks a free one, shown in the ready line)")
    m.add_argument("--telemetry-hz", type=_positive, default=20.0, help="telemetry rate (default 20)")
    m.add_argument("--json-status-every", type=_non_negative, default=0.0, metavar="S",
                   help="print the robot's state as a JSON line every S wall seconds (default 0: never)")
    m.add_argument("--json", action="store_true", help="print the ready and stopped lines as JSON")
    m.set_defaults(func=cmd_emulate_robot)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
