"""The command-line options every odvs process shares, built on the one loader (``runtime.config``).

- ``add_session_options(parser)``: the Zenoh session flags (mode, listen, connect, multicast,
  link lease, mutual TLS and ACL, shared memory), the same on every command that opens a session.
  Each sets a key of the ``[zenoh]`` section (``SESSION_FLAGS``).
- ``add_config_options(parser)``: ``--config FILE`` and ``--set section.key=value`` (repeatable).
- ``layers(args, named)``: the layers of one process's configuration, in the order they apply:
  the file, the environment (``ODVS_SECTION__KEY``), ``--set``, then the named flags the user gave.
- ``print_config(...)``: what a ``config`` subcommand prints: every key, its value and its source.
"""
from __future__ import annotations

import argparse
import json
from typing import Any, Iterable, Mapping

from .config import (
    ConfigError,
    Layer,
    Provenance,
    Schema,
    env_layer,
    explain,
    file_layer,
    flag_layer,
    set_layer,
    to_toml,
)

class UsageError(Exception):
    """A command given without what it needs (not a bad value): the commands exit 2 for it."""


# every section of every process's configuration (tests/test_config_schema.py checks it against the
# schemas): an ODVS_<SECTION>__<KEY> variable of another process is left alone, one of no process refused
ALL_SECTIONS = frozenset({"agent", "control", "online", "detector", "zenoh", "security", "view", "camera", "sarsa",
                          "lem", "bridge", "ros2", "sim"})

# flag dest -> (section.key, flag) for the session options
SESSION_FLAGS: dict[str, tuple[str, str]] = {
    "mode": ("zenoh.mode", "--mode"),
    "listen": ("zenoh.listen", "--listen"),
    "connect": ("zenoh.connect", "--connect"),
    "multicast": ("zenoh.multicast", "--multicast"),
    "lease_ms": ("zenoh.lease_ms", "--lease-ms"),
    "tls_dir": ("zenoh.tls_dir", "--tls-dir"),
    "tls_ca": ("zenoh.tls_ca", "--tls-ca"),
    "tls_cert": ("zenoh.tls_cert", "--tls-cert"),
    "tls_key": ("zenoh.tls_key", "--tls-key"),
    "acl": ("zenoh.acl", "--acl"),
    "shared_memory": ("zenoh.shared_memory", "--shared-memory"),
}


def add_session_options(p: argparse.ArgumentParser, *, connect_required: bool = False) -> None:
    """The Zenoh session flags; every one sets a ``zenoh.*`` key (docs/configuration.md)."""
    g = p.add_argument_group("zenoh session (the [zenoh] section)")
    g.add_argument("--mode", choices=("peer", "client"), help="session mode (default peer; client: to a router)")
    g.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="an endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT", required=connect_required,
                   help="a peer or router to join (repeatable)")
    g.add_argument("--multicast", action="store_const", const=True, default=None,
                   help="multicast scouting on (a camera LAN)")
    g.add_argument("--lease-ms", type=int, metavar="MS",
                   help="Zenoh link lease: a hung or cut-off peer is noticed after this long (docs/network-faults.md)")
    g.add_argument("--tls-dir", metavar="DIR",
                   help="this node's directory from odvs-site (ca.pem, cert.pem, key.pem, acl.json5): mutual TLS "
                        "on tls/ endpoints, the site ACL enforced")
    g.add_argument("--tls-ca", metavar="PEM", help="the site CA certificate (default <tls-dir>/ca.pem)")
    g.add_argument("--tls-cert", metavar="PEM", help="this node's certificate (default <tls-dir>/cert.pem)")
    g.add_argument("--tls-key", metavar="PEM", help="this node's private key (default <tls-dir>/key.pem)")
    g.add_argument("--acl", metavar="JSON5", help="the site ACL (default <tls-dir>/acl.json5; 'off': none)")
    g.add_argument("--shared-memory", choices=("on", "off"), type=str.lower,
                   help="Zenoh shared memory between processes of one host (default off: docs/load.md)")


def session_values(args: argparse.Namespace) -> dict[str, Any]:
    """The session flags given in ``args`` as {section.key: value}."""
    out: dict[str, Any] = {}
    for dest, (dotted, _) in SESSION_FLAGS.items():
        value = getattr(args, dest, None)
        if value is None:
            continue
        if dest == "shared_memory":
            value = value == "on"
        out[dotted] = list(value) if isinstance(value, (list, tuple)) else value
    return out


def add_config_options(p: argparse.ArgumentParser, what: str = "configuration file (TOML)") -> None:
    g = p.add_argument_group("configuration (docs/configuration.md)")
    g.add_argument("--config", metavar="FILE", help=what)
    g.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="set any key of the configuration, e.g. --set control.fresh_s=0.5 (repeatable; "
                        "a TOML value, or plain text for a string)")


def layers(args: argparse.Namespace, named: Mapping[str, Any] | None = None,
           flags: Mapping[str, str] | None = None, environ: Mapping[str, str] | None = None,
           sections: Iterable[str] | None = None) -> list[Layer]:
    """The file (``--config``), the environment, ``--set`` and the named flags (``named``:
    {section.key: value or None}; ``flags``: {section.key: the flag's name}), in that order. The
    session flags of ``args`` are added to the named ones. ``sections``: the environment's
    variables of only these sections are read (a process reads its own)."""
    out = []
    if getattr(args, "config", None):
        out.append(file_layer(args.config))
    env = env_layer(environ)
    if sections is not None:  # another process's sections are left to it; a section no process has is a typo
        keep = set(sections)
        for name in env.data:
            if name not in keep and name not in ALL_SECTIONS:
                var = next(v for k, v in env.keysources.items() if k.split(".")[0] == name)
                raise ConfigError(var, f"[{name}]", f"no odvs process has this section; known: {', '.join(sorted(ALL_SECTIONS))}")
        env = Layer(env.source, {s: t for s, t in env.data.items() if s in keep},
                    {k: v for k, v in env.keysources.items() if k.split(".")[0] in keep}, textual=True)
    out.append(env)
    if getattr(args, "set", None):
        out.append(set_layer(args.set))
    values = dict(session_values(args))
    values.update({k: v for k, v in (named or {}).items() if v is not None})
    names = {dotted: flag for dotted, flag in SESSION_FLAGS.values()}
    names.update(flags or {})
    out.append(flag_layer(values, names))
    return out


def add_version(p: argparse.ArgumentParser) -> None:
    """``--version``: the installed odvs distribution's version."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        v = version("odvs")
    except PackageNotFoundError:  # run from a source tree that was never installed
        v = "unknown (not installed)"
    p.add_argument("--version", action="version", version=f"%(prog)s (odvs) {v}")


def print_config(cfg: Any, schema: Schema, provenance: Provenance, as_json: bool = False,
                 title: str = "") -> None:
    """The effective configuration: one line per key, ``section.key = value  # source``; with
    ``as_json`` one object {"config": {...}, "sources": {...}}."""
    rows = explain(cfg, schema, provenance)
    if as_json:
        print(json.dumps({"config": to_toml(cfg, schema), "sources": {k: src for k, _, src in rows}}, default=str))
        return
    if title:
        print(f"# {title}")
    lines: list[tuple[str, str]] = []
    section = None
    for dotted, value, source in rows:
        head, _, key = dotted.rpartition(".")
        if head != section:
            section = head
            lines.append((f"\n[{head}]" if head else "", ""))
        lines.append((f"{key} = {_show(value)}", source))
    width = min(60, max((len(t) for t, src in lines if src), default=0))
    for text, source in lines:
        print(f"{text:<{width}}  # {source}" if source else text)


def _show(value: Any) -> str:
    if value is None:
        return "(none)"
    return json.dumps(value, default=str)
