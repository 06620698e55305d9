#!/usr/bin/env python3
"""The entrypoint of the odvs image: one image, every process kind, chosen by a role.

    odvs-entrypoint ROLE [EXTRA ARGS...]    ROLE: agent | bridge | world | hub
    odvs-entrypoint [--OPTION ...]          the role from $ODVS_ROLE, these options appended
    odvs-entrypoint print [ROLE]            print the command line it would run, as JSON, and exit
    odvs-entrypoint health                  the HEALTHCHECK: exit 0 when the process is alive and serving
    odvs-entrypoint COMMAND [ARGS...]       anything else runs as it is (odvs-agent status ..., bash)

Configuration comes from the environment by one rule, with no table of variables: every
``ODVS_<SECTION>__<KEY>`` variable sets ``section.key`` of the process's configuration
(docs/configuration.md), e.g. ``ODVS_AGENT__ID=va2``, ``ODVS_ZENOH__LISTEN=tcp/0.0.0.0:7447``,
``ODVS_CONTROL__FRESH_S=0.5``. The process reads them itself (so ``odvs-agent config`` shows them
as "environment"); the entrypoint only checks that the role has that section. For the hub, which
has flags and no configuration file, ``ODVS_HUB__<NAME>`` is the flag ``--<name>`` (``ODVS_HUB__WEB_PORT=9090``
is ``--web-port 9090``). The entrypoint's own variables are ``OWN_VARS``; ``ODVS_CONFIG`` is the
mounted TOML file (``--config``). Arguments after the role and ``$ODVS_ARGS`` are appended; flags
and ``--set`` win over the environment, which wins over the file. An ``ODVS_*`` variable that is
neither is refused (a typo must not be silently ignored); a section the role does not have is
named in a warning.

Before it replaces itself (``exec``, same PID) by the process, the entrypoint writes what the health
check needs to ``$ODVS_RUN_DIR/entrypoint.json``: the PID, the role and the TCP addresses to probe.
``health`` then checks that the PID is alive and, for a process that listens, that its Zenoh port
(the hub: its gRPC and web ports) accepts a TCP connection; for a Zenoh client that does not
listen, that it holds an established TCP link to one of its routers. Only the standard library is
imported, so the check costs a few tens of milliseconds. What to probe is asked of the process
once, before it starts (``odvs-agent config --json`` and its kin: the one configuration loader).

Exit codes: the process's own; 2 for a bad role or variable (the message names it); for
``health`` 0 healthy, 1 not.
"""
from __future__ import annotations

import json
import os
import shlex
import shutil
import socket
import sys
import time
from pathlib import Path

ROLES = ("agent", "bridge", "world", "hub")
RUN_DIR_DEFAULT = "/tmp/odvs"
STATE_FILE = "entrypoint.json"

# the entrypoint's own variables: name -> meaning
OWN_VARS: dict[str, str] = {
    "ODVS_ROLE": "agent | bridge | world | hub, when no role is given as the first argument",
    "ODVS_ARGS": "further arguments, split like a shell (shlex), appended last",
    "ODVS_RUN_DIR": f"where entrypoint.json is written for the health check (default {RUN_DIR_DEFAULT})",
    "ODVS_DRY_RUN": "1: print the command line as JSON instead of running it (same as `print`)",
    "ODVS_CONFIG": "the process's configuration file, a mounted TOML (--config)",
}

COMMANDS = {"agent": ["odvs-agent", "run"], "bridge": ["odvs-bridge", "run"], "world": ["odvs-sim", "run"],
            "hub": ["odvs-agent", "hub"]}

# the sections of each role's configuration (tests/test_docker.py checks them against the schemas)
ROLE_SECTIONS: dict[str, frozenset[str]] = {
    "agent": frozenset({"agent", "control", "online", "detector", "zenoh", "security", "view", "camera", "sarsa",
                        "lem"}),
    "bridge": frozenset({"bridge", "zenoh", "ros2"}),
    "world": frozenset({"sim", "zenoh"}),
    "hub": frozenset({"hub"}),
}
SECTIONS = frozenset().union(*ROLE_SECTIONS.values())
# set by the image for every role (Dockerfile ENV): never worth a warning
_IMAGE_WIDE = {"ODVS_AGENT__STATE_DIR", "ODVS_BRIDGE__STATE_DIR"}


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


def _config_var(name: str) -> tuple[str, str] | None:
    """``ODVS_<SECTION>__<KEY>`` -> (section, key) in lower case, or None."""
    rest = name[len("ODVS_"):]
    section, sep, key = rest.partition("__")
    if not sep or not section or not key or "__" in key:
        return None
    return section.lower(), key.lower()


def check_env(role: str, env: dict[str, str]) -> list[str]:
    """Refuse unknown ODVS_* variables; return warnings for ones this role has no section for."""
    warnings = []
    for name in sorted(env):
        if not name.startswith("ODVS_") or env[name] == "" or name in OWN_VARS:
            continue
        parsed = _config_var(name)
        if parsed is None:
            raise EntrypointError(f"unknown variable {name}: the entrypoint's own are {', '.join(OWN_VARS)}; "
                                  f"configuration is ODVS_<SECTION>__<KEY> (docs/configuration.md)")
        if parsed[0] not in SECTIONS:
            raise EntrypointError(f"{name}: no role has a section [{parsed[0]}] (known: {', '.join(sorted(SECTIONS))})")
        if parsed[0] not in ROLE_SECTIONS[role] and name not in _IMAGE_WIDE:
            warnings.append(f"{name} is not used by the {role} role (it has no [{parsed[0]}] section)")
    return warnings


def build_command(role: str, env: dict[str, str], extra: list[str] | tuple[str, ...] = ()) -> list[str]:
    """The command line of ``role`` from ``env`` (pure; no I/O). The configuration variables stay in
    the environment, where the process reads them; only the hub's become flags."""
    if role not in ROLES:
        raise EntrypointError(f"unknown role {role!r}: expected one of {', '.join(ROLES)}")
    check_env(role, env)
    cmd = list(COMMANDS[role])
    if role != "hub" and env.get("ODVS_CONFIG", "").strip():
        cmd += ["--config", env["ODVS_CONFIG"].strip()]
    if role == "hub":
        for name in sorted(env):
            parsed = _config_var(name) if name.startswith("ODVS_") else None
            value = env[name].strip()
            if parsed is None or parsed[0] != "hub" or not value:
                continue
            flag = "--" + parsed[1].replace("_", "-")
            if value.lower() in ("1", "true", "yes", "on"):
                cmd.append(flag)  # a switch (--world)
            elif value.lower() in ("0", "false", "no", "off"):
                continue
            else:
                for item in (value.replace(",", " ").split() if parsed[1] == "cors" else [value]):
                    cmd += [flag, item]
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


MODULES = {"agent": "agent.cli", "bridge": "robot_bridge.cli", "world": "simworld.cli"}


def _zenoh_endpoints(argv: list[str], role: str, env: dict[str, str]) -> tuple[list[str], list[str]]:
    """The listen and connect endpoints the process will use, asked of the process itself
    (``<command> config --json`` with the same arguments and environment): flags, --set, the
    environment and the file are merged by the one loader, not read again here. ([], []) when it
    refuses its configuration (it will say why when it starts)."""
    import subprocess

    exe = argv[0] if shutil.which(argv[0], path=env.get("PATH")) else None
    head = [exe, "config"] if exe else [sys.executable, "-m", MODULES[role], "config"]
    try:
        out = subprocess.run([*head, "--json", *argv[2:]], env=env, capture_output=True, text=True, timeout=60)
        zenoh = json.loads(out.stdout)["config"]["zenoh"] if out.returncode == 0 else {}
    except (OSError, ValueError, KeyError, TypeError, subprocess.TimeoutExpired):
        zenoh = {}
    return list(zenoh.get("listen", [])), list(zenoh.get("connect", []))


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


def health_plan(role: str, argv: list[str], env: dict[str, str] | None = None) -> dict:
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
    base = {k: v for k, v in os.environ.items() if not k.startswith("ODVS_")}  # PATH, HOME, ...; ODVS_* from env
    listen, connect = _zenoh_endpoints(argv, role, {**base, **(os.environ if env is None else env)})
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
    rows = "\n".join(f"  {name:<22} {meaning}" for name, meaning in OWN_VARS.items())
    return (__doc__.split("\n\n")[1] + "\n\nthe entrypoint's variables:\n" + rows +
            "\n  ODVS_<SECTION>__<KEY>  a key of the process's configuration (docs/configuration.md)\n")


def _write_state(run_dir: str, role: str, argv: list[str], env: dict[str, str] | None = None) -> None:
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    state = {"pid": os.getpid(), "role": role, "argv": argv, "started": time.time(), **health_plan(role, argv, env)}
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
        print(json.dumps({"role": role, "argv": cmd, **health_plan(role, cmd, env)}))
        return 0
    print("odvs-entrypoint: " + shlex.join(cmd), file=sys.stderr, flush=True)
    _write_state(run_dir, role, cmd, env)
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
