#!/usr/bin/env python3
"""The entrypoint of the odvs image: one image, every process kind, chosen by a role.

    odvs-entrypoint ROLE [EXTRA ARGS...]    ROLE: agent | bridge | world | hub
    odvs-entrypoint [--OPTION ...]          the role from $ODVS_ROLE, these options appended
    odvs-entrypoint print [ROLE]            print the command line it would run, as JSON, and exit
    odvs-entrypoint health                  the HEALTHCHECK: exit 0 when the process is alive and serving
    odvs-entrypoint COMMAND [ARGS...]       anything else runs as it is (odvs-agent status ..., bash)

The command line is built from ``ODVS_*`` environment variables (the table ``VARS`` below, also in
docs/deployment.md); arguments after the role and ``$ODVS_ARGS`` are appended, so they win over a
variable where the process takes the last value. A mounted TOML file (``ODVS_CONFIG``) carries
everything else; flags override the file, as they do on the command line. An ``ODVS_*`` variable
that this table does not know is refused (a typo must not be silently ignored); a known one that
the role does not use is named in a warning.

Before it replaces itself (``exec``, same PID) by the process, the entrypoint writes what the health
check needs to ``$ODVS_RUN_DIR/entrypoint.json``: the PID, the role and the TCP addresses to probe.
``health`` then checks that the PID is alive and, for a process that listens, that its Zenoh port
(the hub: its gRPC and web ports) accepts a TCP connection; for a Zenoh client that does not
listen, that it holds an established TCP link to one of its routers. Only the standard library is
imported, so the check costs a few tens of milliseconds.

Exit codes: the process's own; 2 for a bad role or variable (the message names it); for
``health`` 0 healthy, 1 not.
"""
from __future__ import annotations

import json
import os
import shlex
import socket
import sys
import time
import tomllib
from pathlib import Path

ROLES = ("agent", "bridge", "world", "hub")
RUN_DIR_DEFAULT = "/tmp/odvs"
STATE_FILE = "entrypoint.json"

# name -> (roles that use it, meaning). Values are strings; lists are comma- or space-separated;
# booleans are 1/0, true/false, yes/no, on/off (empty = unset).
VARS: dict[str, tuple[tuple[str, ...], str]] = {
    "ODVS_ROLE": (ROLES, "agent | bridge | world | hub, when no role is given as the first argument"),
    "ODVS_ARGS": (ROLES, "further arguments, split like a shell (shlex), appended last"),
    "ODVS_RUN_DIR": (ROLES, f"where entrypoint.json is written for the health check (default {RUN_DIR_DEFAULT})"),
    "ODVS_DRY_RUN": (ROLES, "1: print the command line as JSON instead of running it (same as `print`)"),
    "ODVS_CONFIG": (("agent", "bridge", "world"),
                    "agent --config / bridge --config / world --world: a mounted TOML file"),
    "ODVS_LISTEN": (("agent", "bridge", "world"), "Zenoh endpoints to listen on, e.g. tcp/0.0.0.0:7447 (--listen)"),
    "ODVS_CONNECT": (("agent", "bridge", "world"), "Zenoh endpoints to join: peers or routers (--connect)"),
    "ODVS_MODE": (("agent", "bridge"), "peer (default) | client (--mode; client: to a router)"),
    "ODVS_TLS_DIR": (("agent", "bridge", "world"),
                     "mutual TLS + ACL: the node's directory from `odvs-site init` (--tls-dir; endpoints then tls/...)"),
    "ODVS_LEASE_MS": (("agent", "bridge", "world"), "Zenoh link lease: a hung or cut-off peer is noticed after this long (--lease-ms)"),
    "ODVS_MULTICAST": (("agent",), "1: multicast scouting (--multicast); the bridge: [zenoh] multicast in its file"),
    "ODVS_TIME_SCALE": (("agent", "bridge", "world"), "simulated seconds per wall second (--time-scale; 1 on a real site)"),
    "ODVS_STATE_DIR": (("agent", "bridge"), "agent's table <dir>/<id>/policy.npz, bridge's <dir>/<robot>.epoch.json (--state-dir)"),
    "ODVS_RERUN": (("agent", "bridge", "world"), "off | save:PATH | connect[:URL] | serve[:PORT], comma-joined (--rerun)"),
    "ODVS_RERUN_ID": (ROLES, "the recording id shared by one site's processes (--rerun-id)"),
    "ODVS_ID": (("agent",), "the agent's id, also its camera's unless ODVS_CAMERA (--id)"),
    "ODVS_ROBOT": (("agent", "bridge"), "the robot it drives / the bridge's robot (--robot)"),
    "ODVS_CAMERA": (("agent",), "camera id when it differs from the agent id (--camera)"),
    "ODVS_PRESET": (("agent",), "learning preset (--preset)"),
    "ODVS_POLICY": (("agent",), "policy file to start from when the state dir holds none (--policy)"),
    "ODVS_ADOPT": (("agent",), "best | rank | none | origin:<id> (--adopt)"),
    "ODVS_SEED": (("agent",), "random seed (--seed)"),
    "ODVS_NO_LEARN": (("agent",), "1: drive with the policy, never change it (--no-learn)"),
    "ODVS_NO_PRACTICE": (("agent",), "1: hold still when there is no goal (--no-practice)"),
    "ODVS_LOG_LEVEL": (("agent", "bridge"), "debug | info | warning | error (agent --log-level; bridge: debug = -v)"),
    "ODVS_DRIVER": (("bridge",), "platform driver (--driver; sim today, ROS 2 and UDP drivers to come)"),
    "ODVS_ENCODING": (("world",), "bgr8 | jpeg: how the simulated cameras send frames (--encoding)"),
    "ODVS_DURATION": (("world",), "stop after this many simulated seconds (--duration)"),
    "ODVS_HUB_PORT": (("hub",), "gRPC port the processes send to (--port, default 9876)"),
    "ODVS_HUB_WEB_PORT": (("hub",), "the web viewer's port (--web-port, default 9090)"),
    "ODVS_HUB_BIND": (("hub",), "address to listen on (--bind, default 0.0.0.0)"),
    "ODVS_HUB_HOST": (("hub",), "this machine's name as viewers reach it, for the printed URLs and CORS (--host)"),
    "ODVS_HUB_CORS": (("hub",), "further web-page origins (--cors, one per item)"),
    "ODVS_HUB_MEMORY_LIMIT": (("hub",), "what the hub buffers for late viewers (--memory-limit, default 1GiB)"),
    "ODVS_HUB_AGENTS": (("hub",), "send the default layout for these agents (--agents va1,va2,...)"),
    "ODVS_HUB_ROBOTS": (("hub",), "... and these robots (--robots, default r1)"),
    "ODVS_HUB_WORLD": (("hub",), "1: ... with the simulated world's map (--world)"),
}

COMMANDS = {"agent": ["odvs-agent", "run"], "bridge": ["odvs-bridge", "run"], "world": ["odvs-sim", "run"],
            "hub": ["odvs-agent", "hub"]}

# env var -> flag, per role, for plain "one value" options (order = order on the command line)
_VALUE_FLAGS = {
    "agent": [("ODVS_ID", "--id"), ("ODVS_CONFIG", "--config"), ("ODVS_ROBOT", "--robot"),
              ("ODVS_CAMERA", "--camera"), ("ODVS_PRESET", "--preset"), ("ODVS_POLICY", "--policy"),
              ("ODVS_STATE_DIR", "--state-dir"), ("ODVS_ADOPT", "--adopt"), ("ODVS_TIME_SCALE", "--time-scale"),
              ("ODVS_SEED", "--seed"), ("ODVS_RERUN", "--rerun"), ("ODVS_RERUN_ID", "--rerun-id"),
              ("ODVS_LOG_LEVEL", "--log-level"), ("ODVS_MODE", "--mode"), ("ODVS_TLS_DIR", "--tls-dir"),
              ("ODVS_LEASE_MS", "--lease-ms")],
    "bridge": [("ODVS_ROBOT", "--robot"), ("ODVS_CONFIG", "--config"), ("ODVS_TIME_SCALE", "--time-scale"),
               ("ODVS_STATE_DIR", "--state-dir"), ("ODVS_DRIVER", "--driver"), ("ODVS_RERUN", "--rerun"),
               ("ODVS_RERUN_ID", "--rerun-id"), ("ODVS_MODE", "--mode"), ("ODVS_TLS_DIR", "--tls-dir"),
               ("ODVS_LEASE_MS", "--lease-ms")],
    "world": [("ODVS_CONFIG", "--world"), ("ODVS_TIME_SCALE", "--time-scale"), ("ODVS_ENCODING", "--encoding"),
              ("ODVS_DURATION", "--duration"), ("ODVS_RERUN", "--rerun"), ("ODVS_RERUN_ID", "--rerun-id"),
              ("ODVS_TLS_DIR", "--tls-dir"), ("ODVS_LEASE_MS", "--lease-ms")],
    "hub": [("ODVS_HUB_PORT", "--port"), ("ODVS_HUB_WEB_PORT", "--web-port"), ("ODVS_HUB_BIND", "--bind"),
            ("ODVS_HUB_HOST", "--host"), ("ODVS_HUB_MEMORY_LIMIT", "--memory-limit"),
            ("ODVS_HUB_AGENTS", "--agents"), ("ODVS_HUB_ROBOTS", "--robots"), ("ODVS_RERUN_ID", "--rerun-id")],
}
_LIST_FLAGS = {"agent": [("ODVS_LISTEN", "--listen"), ("ODVS_CONNECT", "--connect")],
               "bridge": [("ODVS_LISTEN", "--listen"), ("ODVS_CONNECT", "--connect")],
               "world": [("ODVS_LISTEN", "--listen"), ("ODVS_CONNECT", "--connect")],
               "hub": [("ODVS_HUB_CORS", "--cors")]}
_BOOL_FLAGS = {"agent": [("ODVS_MULTICAST", "--multicast"), ("ODVS_NO_LEARN", "--no-learn"),
                         ("ODVS_NO_PRACTICE", "--no-practice")],
               "bridge": [], "world": [], "hub": [("ODVS_HUB_WORLD", "--world")]}

# set by the image for every role (Dockerfile ENV): never worth a warning
_IMAGE_WIDE = {"ODVS_STATE_DIR", "ODVS_RUN_DIR"}

# what a role cannot do from a variable, and what to do instead
_REFUSED = {
    ("bridge", "ODVS_MULTICAST"): "odvs-bridge run has no --multicast flag: set multicast = true (and "
                                  "multicast_interface) in the [zenoh] table of its ODVS_CONFIG file",
    ("world", "ODVS_MULTICAST"): "odvs-sim run has no multicast scouting: give it ODVS_LISTEN and let the "
                                 "others connect to it",
    ("world", "ODVS_MODE"): "odvs-sim run is always a Zenoh peer: unset ODVS_MODE (give ODVS_CONNECT a router "
                            "endpoint to reach one)",
}


class EntrypointError(ValueError):
    """A bad role or variable; the message names it."""


def _list(value: str) -> list[str]:
    return [v for v in value.replace(",", " ").split() if v]


def _bool(name: str, value: str) -> bool:
    v = value.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("", "0", "false", "no", "off"):
        return False
    raise EntrypointError(f"{name}={value!r}: expected 1/0, true/false, yes/no or on/off")


def check_env(role: str, env: dict[str, str]) -> list[str]:
    """Refuse unknown ODVS_* variables; return warnings for known ones this role ignores."""
    warnings = []
    for name in sorted(env):
        if not name.startswith("ODVS_") or env[name] == "":
            continue
        if name not in VARS:
            known = ", ".join(sorted(VARS))
            raise EntrypointError(f"unknown variable {name} (known: {known})")
        if (role, name) in _REFUSED:
            raise EntrypointError(f"{name}: {_REFUSED[(role, name)]}")
        if role not in VARS[name][0] and name not in _IMAGE_WIDE:
            warnings.append(f"{name} is not used by the {role} role")
    return warnings


def build_command(role: str, env: dict[str, str], extra: list[str] | tuple[str, ...] = ()) -> list[str]:
    """The command line of ``role`` from the ``ODVS_*`` variables in ``env`` (pure; no I/O)."""
    if role not in ROLES:
        raise EntrypointError(f"unknown role {role!r}: expected one of {', '.join(ROLES)}")
    check_env(role, env)
    cmd = list(COMMANDS[role])
    for name, flag in _VALUE_FLAGS[role]:
        value = env.get(name, "").strip()
        if value:
            if name == "ODVS_LOG_LEVEL" and role == "bridge":
                continue
            cmd += [flag, value]
    for name, flag in _LIST_FLAGS[role]:
        for item in _list(env.get(name, "")):
            cmd += [flag, item]
    for name, flag in _BOOL_FLAGS[role]:
        if _bool(name, env.get(name, "")):
            cmd.append(flag)
    if role == "bridge" and env.get("ODVS_LOG_LEVEL", "").strip().lower() == "debug":
        cmd.append("--verbose")
    try:
        cmd += shlex.split(env.get("ODVS_ARGS", ""))
    except ValueError as exc:
        raise EntrypointError(f"ODVS_ARGS: {exc}") from None
    return cmd + list(extra)


# --- what the health check probes -----------------------------------------------------------------
def _flag_values(argv: list[str], flag: str) -> list[str]:
    out = []
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            out.append(argv[i + 1])
        elif a.startswith(flag + "="):
            out.append(a.split("=", 1)[1])
    return out


def _zenoh_section(argv: list[str], role: str) -> dict:
    """The [zenoh] table of the agent's or bridge's --config file ({} when none or unreadable)."""
    if role not in ("agent", "bridge"):
        return {}
    paths = _flag_values(argv, "--config")
    if not paths:
        return {}
    try:
        data = tomllib.loads(Path(paths[-1]).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return {}  # the process itself refuses a bad file, naming it
    z = data.get("zenoh", {})
    return z if isinstance(z, dict) else {}


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """``tcp/HOST:PORT`` (also tls/, ws/; ``?...`` and ``#...`` ignored) -> (host to probe, port).
    A wildcard host is probed on loopback. None for udp, quic, unixsock and malformed endpoints."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls", "ws"):
        return None
    rest = rest.split("?", 1)[0].split("#", 1)[0]
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        return None
    host = host.strip("[]")
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    elif host == "::":
        host = "::1"
    return host, int(port)


def health_plan(role: str, argv: list[str]) -> dict:
    """What ``health`` checks for the command line ``argv`` of ``role``: ``probe`` (addresses that
    must accept a TCP connection) and ``links`` (routers one of which must hold an established
    link, for a client that does not listen)."""
    if role == "hub":
        ports = _flag_values(argv, "--port") or ["9876"]
        bind = (_flag_values(argv, "--bind") or ["0.0.0.0"])[-1]
        host = "127.0.0.1" if bind in ("0.0.0.0", "") else ("::1" if bind == "::" else bind)
        web = _flag_values(argv, "--web-port")
        port = int(ports[-1])
        web_port = int(web[-1]) if web else (9090 if port == 9876 else port + 1)
        return {"probe": [[host, port], [host, web_port]], "links": []}
    zsec = _zenoh_section(argv, role)
    listen = _flag_values(argv, "--listen") or [e for e in zsec.get("listen", []) if isinstance(e, str)]
    connect = _flag_values(argv, "--connect") or [e for e in zsec.get("connect", []) if isinstance(e, str)]
    probe = [list(a) for a in map(tcp_address, listen) if a is not None]
    links = [list(a) for a in map(tcp_address, connect) if a is not None] if not probe else []
    return {"probe": probe, "links": links}


def _tcp_open(host: str, port: int, timeout_s: float = 1.0) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _established_to(links: list[list]) -> bool:
    """Does this network namespace hold an ESTABLISHED TCP connection to one of ``links``?"""
    wanted: set[tuple[str, int]] = set()
    for host, port in links:
        try:
            for info in socket.getaddrinfo(host, port, proto=socket.IPPROTO_TCP):
                wanted.add((info[4][0], port))
        except OSError:
            continue
    for table, family in (("/proc/net/tcp", socket.AF_INET), ("/proc/net/tcp6", socket.AF_INET6)):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) < 4 or parts[3] != "01":  # 01 = ESTABLISHED
                continue
            addr_hex, port_hex = parts[2].split(":")
            raw = bytes.fromhex(addr_hex)
            if family == socket.AF_INET:
                addr = socket.inet_ntop(family, raw[::-1])
            else:  # four little-endian 32-bit words
                addr = socket.inet_ntop(family, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
                if addr.startswith("::ffff:"):
                    addr = addr[7:]
            if (addr, int(port_hex, 16)) in wanted:
                return True
    return False


def health(run_dir: str) -> tuple[bool, str]:
    path = Path(run_dir) / STATE_FILE
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):
        return False, f"{path}: missing or unreadable (was the process started by odvs-entrypoint?)"
    pid, role = int(state.get("pid", 0)), state.get("role", "?")
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False, f"{role}: process {pid} is gone"
    except PermissionError:
        pass  # alive, another user's
    try:
        if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
            return False, f"{role}: process {pid} has exited (zombie)"
    except (OSError, IndexError):
        pass
    if role not in ROLES:
        return True, f"{role}: process {pid} alive"
    for host, port in state.get("probe", []):
        if not _tcp_open(host, port):
            return False, f"{role}: process {pid} alive but {host}:{port} does not accept TCP connections"
    if state.get("links"):
        if not _established_to(state["links"]):
            where = ", ".join(f"{h}:{p}" for h, p in state["links"])
            return False, f"{role}: process {pid} alive but holds no TCP link to {where}"
        return True, f"{role}: process {pid} alive, linked to its router"
    probes = ", ".join(f"{h}:{p}" for h, p in state.get("probe", []))
    return True, f"{role}: process {pid} alive" + (f", {probes} accepting" if probes else "")


# --- main ---------------------------------------------------------------------------------------------
def _usage() -> str:
    rows = "\n".join(f"  {name:<22} {meaning}" for name, (_, meaning) in VARS.items())
    return (__doc__.split("\n\n")[1] + "\n\nvariables:\n" + rows + "\n")


def _write_state(run_dir: str, role: str, argv: list[str]) -> None:
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    state = {"pid": os.getpid(), "role": role, "argv": argv, "started": time.time(), **health_plan(role, argv)}
    tmp = d / (STATE_FILE + ".tmp")
    tmp.write_text(json.dumps(state))
    tmp.replace(d / STATE_FILE)


def main(argv: list[str] | None = None, env: dict[str, str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    env = dict(os.environ if env is None else env)
    run_dir = env.get("ODVS_RUN_DIR") or RUN_DIR_DEFAULT
    if args and args[0] in ("-h", "--help", "help"):
        print(_usage(), end="")
        return 0
    if args and args[0] == "health":
        ok, text = health(run_dir)
        print(("healthy: " if ok else "unhealthy: ") + text, flush=True)
        return 0 if ok else 1
    dry = False
    if args and args[0] == "print":
        dry, args = True, args[1:]
    try:
        dry = dry or _bool("ODVS_DRY_RUN", env.get("ODVS_DRY_RUN", ""))
        if args and args[0] in ROLES:
            role, extra = args[0], args[1:]
        elif args and not args[0].startswith("-"):  # a command of its own: run it as it is (tools, a shell)
            if dry:
                print(json.dumps({"role": "command", "argv": args}))
                return 0
            _write_state(run_dir, "command", args)
            return _exec(args)
        else:  # the role from ODVS_ROLE; options given (docker run IMAGE --no-learn) are appended
            role, extra = env.get("ODVS_ROLE", "").strip(), args
            if not role:
                print("odvs-entrypoint: give a role (agent, bridge, world, hub) as the first argument or in "
                      "ODVS_ROLE\n\n" + _usage(), file=sys.stderr, end="")
                return 2
        for w in check_env(role, env) if role in ROLES else ():
            print(f"odvs-entrypoint: warning: {w}", file=sys.stderr)
        cmd = build_command(role, env, extra)
    except EntrypointError as exc:
        print(f"odvs-entrypoint: error: {exc}", file=sys.stderr)
        return 2
    if dry:
        print(json.dumps({"role": role, "argv": cmd, **health_plan(role, cmd)}))
        return 0
    print("odvs-entrypoint: " + shlex.join(cmd), file=sys.stderr, flush=True)
    _write_state(run_dir, role, cmd)
    return _exec(cmd)


def _exec(cmd: list[str]) -> int:
    try:
        os.execvp(cmd[0], cmd)  # same PID: signals (docker stop = SIGTERM) reach the process itself
    except OSError as exc:
        print(f"odvs-entrypoint: error: cannot run {cmd[0]}: {exc.strerror or exc}", file=sys.stderr)
        return 127
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
