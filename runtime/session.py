"""How every odvs process opens its Zenoh session.

Zenoh is imported inside the functions, so ``protocol`` stays importable (and its codecs usable)
without zenoh installed. Rules from ZENOH_NOTES.md applied here: never a bare ``zenoh.Config()``;
mode, listen and connect endpoints and multicast scouting are always set explicitly;
``scouting/delay`` is 0 so ``open()`` does not sit out 500 ms.

Limits against a hostile peer (``docs/security.md``, "Transport limits"), in every session: a
message larger than the protocol's largest is dropped by Zenoh while it is reassembled, before any
of it is handed to Python (``max_message_bytes``); connections that never finish their handshake
are dropped after ``accept_timeout_ms`` and at most ``accept_pending`` of them are held at once;
at most ``max_sessions`` peers are linked at once.

Security (``docs/security.md``): with ``tls_dir`` (a node directory written by ``odvs-site``) or the
three ``tls_*`` files, every link is mutual TLS (``transport/link/tls``, only the ``tls`` link
protocol, every endpoint ``tls/...``) and the site's access control (``acl``, by default the node
directory's ``acl.json5``) is loaded. Plain TCP without certificates stays the default.
"""
from __future__ import annotations

import json
import socket
import time
from dataclasses import field
from typing import Annotated, Any, Literal

from msgspec import Meta

from protocol.messages import Frame
from protocol.policy_record import DEFAULT_MAX_BYTES as RECORD_MAX_BYTES
from runtime.config import int_between, section
from runtime.wait import WaitTimeout, wait_until

# The largest message the protocol has (protocol/README.md, 2.7): a policy record (16 MiB), which an
# agent puts and serves as a query reply; a frame is at most 8 MiB. Zenoh counts the whole message
# it reassembles: the key, the encoding and its own headers come on top of the payload.
ZENOH_HEADROOM_BYTES: int = 64 * 1024
MAX_MESSAGE_BYTES: int = max(RECORD_MAX_BYTES, Frame.MAX_BYTES) + ZENOH_HEADROOM_BYTES

# a Zenoh endpoint: protocol/address, e.g. tcp/127.0.0.1:7447 or tls/host:7447
Endpoint = Annotated[str, Meta(pattern=r"^[a-z0-9]+/.+", max_length=300,
                               description="an endpoint like tcp/HOST:PORT (the protocol, then /)")]


@section("zenoh")
class SessionConfig:
    """One process's Zenoh settings (every value can come from TOML or the command line)."""

    mode: Literal["peer", "client", "router"] = "peer"  # peer on a LAN of camera machines; client towards a router
    listen: tuple[Endpoint, ...] = ()  # e.g. ("tcp/127.0.0.1:7447",); a peer must listen to be reachable
    connect: tuple[Endpoint, ...] = ()  # seeds; gossip links every peer once one link exists
    multicast: bool = False  # multicast scouting: off unless a LAN wants it
    multicast_interface: str = "auto"
    # transport/link/tx/lease: a hung or cut-off peer (no FIN: SIGSTOP, power cut, WLAN drop) is
    # noticed after this long (0: Zenoh's default, 10 s); the measurement behind 1000 ms is in
    # docs/network-faults.md. The robot never waits for it: the bridge's lease and watchdog stop it first.
    lease_ms: int_between(0, 3_600_000) = 1000
    keep_alive: int_between(1, 100) = 4  # transport/link/tx/keep_alive: keep-alives sent per lease period
    # transport/shared_memory/enabled. Zenoh's default is on; off here because each receiver keeps
    # every sender's pool locked for its whole life (docs/load.md, "Shared memory", has the figures).
    shared_memory: bool = False
    # transport/link/rx/max_message_size: a message larger than this is dropped while Zenoh
    # reassembles it (the link stays up), so a peer's 50 MB message never reaches Python; Zenoh's
    # default is 1 GiB. The default is the protocol's largest message (MAX_MESSAGE_BYTES); what it
    # saves is measured in docs/reliability.md, "Floods and oversized messages".
    max_message_bytes: int_between(ZENOH_HEADROOM_BYTES, 2**30) = MAX_MESSAGE_BYTES
    # transport/unicast/accept_timeout and accept_pending: an incoming link that has not finished
    # Zenoh's handshake this long after it connected is closed, and at most accept_pending such links
    # are held at once (more are closed at once). Zenoh's 10 s and 100 let 300 idle TCP connections
    # shut a plain-TCP peer to every new link for 11 s; with these it linked at once
    # (docs/reliability.md, "Floods and oversized messages"). A handshake takes 3-6 ms here.
    accept_timeout_ms: int_between(100, 600_000) = 2000
    accept_pending: int_between(1, 100_000) = 1000
    # transport/unicast/max_sessions: peers linked at once (Zenoh's default 1000). Each linked
    # session may hold a message in reassembly (up to max_message_bytes per priority), so a
    # certified insider opening sessions gets this many; a 16-agent site links about 20.
    max_sessions: int_between(1, 100_000) = 128
    # tls_handshake_timeout_ms of every tls/ listen endpoint: a connection that has not finished
    # the TLS handshake by then is dropped (Zenoh's default, 10 s, kept: what a flood of idle
    # connections does to a TLS listener does not depend on it; docs/security.md, "Transport limits")
    tls_handshake_timeout_ms: int_between(100, 600_000) = 10_000
    extra: tuple[tuple[str, Any], ...] = field(default=())  # further (key, value) json5 inserts
    # mutual TLS and access control (docs/security.md); all empty: plain TCP, no ACL
    tls_dir: str = ""  # a node directory of odvs-site: ca.pem, cert.pem, key.pem (and acl.json5)
    tls_ca: str = ""  # the site CA certificate (default <tls_dir>/ca.pem)
    tls_cert: str = ""  # this node's certificate (default <tls_dir>/cert.pem)
    tls_key: str = ""  # this node's private key (default <tls_dir>/key.pem)
    acl: str = ""  # the site ACL (json5); default <tls_dir>/acl.json5 when it exists; "off": none

    def __post_init__(self) -> None:
        for name in ("listen", "connect"):  # code may pass lists
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.mode == "client" and not self.connect:
            raise ValueError("zenoh.connect: a client needs at least one router endpoint")
        explicit = [n for n in ("tls_ca", "tls_cert", "tls_key") if getattr(self, n)]
        if explicit and not self.tls_dir and len(explicit) != 3:
            missing = sorted({"tls_ca", "tls_cert", "tls_key"} - set(explicit))
            raise ValueError(f"zenoh.{', zenoh.'.join(missing)}: mutual TLS needs the CA, the certificate and "
                             f"the key (or zenoh.tls_dir)")
        if self.tls:
            for name in ("listen", "connect"):
                plain = [e for e in getattr(self, name) if not e.startswith("tls/")]
                if plain:
                    raise ValueError(f"zenoh.{name}: with TLS every endpoint is tls/HOST:PORT, got {plain[0]!r}")
        elif self.acl and self.acl != "off":
            raise ValueError("zenoh.acl: the ACL's subjects are certificate names: it needs TLS "
                             "(zenoh.tls_dir or zenoh.tls_ca/tls_cert/tls_key)")

    @property
    def tls(self) -> bool:
        """True when this session runs mutual TLS."""
        return bool(self.tls_dir or self.tls_ca)

    def tls_files(self):
        """The CA, certificate and key files (``security.TlsFiles``), or None without TLS."""
        if not self.tls:
            return None
        from pathlib import Path

        from security.authority import NODE_CA, NODE_CERT, NODE_KEY, TlsFiles
        d = Path(self.tls_dir) if self.tls_dir else None
        return TlsFiles(self.tls_ca or str(d / NODE_CA), self.tls_cert or str(d / NODE_CERT),
                        self.tls_key or str(d / NODE_KEY))

    def acl_path(self) -> str | None:
        """The ACL file this session loads, or None. With ``tls_dir`` it is ``<tls_dir>/acl.json5``,
        which must then exist (a node directory copied without it must not run without access
        control unnoticed): only ``acl = "off"`` runs TLS without an ACL. With the three files
        given one by one, ``acl`` must be given too (a file or "off")."""
        if self.acl == "off":
            return None
        if self.acl:
            return self.acl
        if self.tls_dir:
            from pathlib import Path

            from security.authority import NODE_ACL
            return str(Path(self.tls_dir) / NODE_ACL)
        if self.tls:
            raise ValueError("zenoh.acl: with tls_ca, tls_cert and tls_key, name the site ACL file "
                             "(or \"off\" to run mutual TLS without access control)")
        return None


def check_security_files(sc: SessionConfig) -> None:
    """Raise ``security.SecurityError`` (a ValueError naming the file) when a TLS file is
    missing or the ACL does not load or would enforce nothing; nothing without TLS. The CLIs call it
    while reading their configuration, so such a mistake is a configuration error, not a crash."""
    files = sc.tls_files()
    if files is None:
        return
    from security.acl import load_acl
    files.check()
    acl = sc.acl_path()
    if acl is not None:
        load_acl(acl)


def zenoh_config(sc: SessionConfig):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(sc.mode))
    conf.insert_json5("listen/endpoints", json.dumps([listen_endpoint(e, sc) for e in sc.listen]))
    conf.insert_json5("connect/endpoints", json.dumps(list(sc.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(sc.multicast)))
    if sc.multicast:
        conf.insert_json5("scouting/multicast/interface", json.dumps(sc.multicast_interface))
    conf.insert_json5("scouting/delay", "0")
    if sc.lease_ms:
        conf.insert_json5("transport/link/tx/lease", str(sc.lease_ms))
        conf.insert_json5("transport/link/tx/keep_alive", str(sc.keep_alive))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(sc.shared_memory))
    conf.insert_json5("transport/link/rx/max_message_size", str(sc.max_message_bytes))
    conf.insert_json5("transport/unicast/accept_timeout", str(sc.accept_timeout_ms))
    conf.insert_json5("transport/unicast/accept_pending", str(sc.accept_pending))
    conf.insert_json5("transport/unicast/max_sessions", str(sc.max_sessions))
    files = sc.tls_files()
    if files is not None:
        from security.acl import load_acl
        from security.authority import tls_config
        files.check()
        conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
        conf.insert_json5("transport/link/tls", json.dumps(tls_config(files)))
        acl = sc.acl_path()
        if acl is not None:
            conf.insert_json5("access_control", json.dumps(load_acl(acl)))
    for key, value in sc.extra:
        conf.insert_json5(key, json.dumps(value))
    return conf


def listen_endpoint(endpoint: str, sc: SessionConfig) -> str:
    """``endpoint`` with this session's TLS handshake timeout in its configuration part (after
    ``#``, which stays local: the locator peers gossip is what comes before it). An endpoint that
    names its own timeout keeps it."""
    if not endpoint.startswith("tls/") or "tls_handshake_timeout_ms=" in endpoint.partition("#")[2]:
        return endpoint
    sep = ";" if "#" in endpoint else "#"
    return f"{endpoint}{sep}tls_handshake_timeout_ms={sc.tls_handshake_timeout_ms}"


def open_session(sc: SessionConfig):
    """Open a session; raise ``RuntimeError`` naming the endpoints when Zenoh refuses."""
    import zenoh

    conf = zenoh_config(sc)  # a bad TLS or ACL file raises its own error (security.SecurityError)
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh raises ZError with the Rust message
        raise RuntimeError(f"cannot open a Zenoh session (mode {sc.mode}, listen {list(sc.listen)}, "
                           f"connect {list(sc.connect)}): {_plain(str(exc))}") from None


def _plain(rust: str) -> str:
    """Zenoh's error without the Rust source paths, and what to do about a port in use."""
    import re
    text = re.sub(r"\s*at /\S+\.rs:\d+\.?", "", rust).strip()
    if "Address already in use" in text:
        text += " -- another process listens on that port: stop it or give this one another port (--listen)"
    return text


def sized_payload(payload, limit: int, what: str) -> tuple[bytes | None, str | None]:
    """``(bytes, None)`` of a sample's or query's ``payload`` (``zenoh.ZBytes``), or ``(None, why)``
    when it is larger than ``limit``: measured before Python copies it, so a callback refuses an
    oversized message for the cost of a ``len``. ``why`` reads like the decoders' own refusal."""
    n = len(payload)
    if n > limit:
        return None, f"{what}: {n} bytes exceeds the limit {limit}"
    return payload.to_bytes(), None


def _links(session) -> int:
    info = session.info
    return len(list(info.peers_zid())) + len(list(info.routers_zid()))


def wait_for_peers(session, n: int = 1, timeout_s: float = 2.0) -> bool:
    """Wait (bounded) until the session has at least n peer or router links."""
    try:
        wait_until(lambda: _links(session) >= n, timeout_s, f"{n} Zenoh link(s)", 0.002)
        return True
    except WaitTimeout:
        return False


def settle_peers(session, timeout_s: float = 2.0, quiet_s: float = 0.15) -> int:
    """Wait until the session has a link and its number of links has not grown for ``quiet_s``
    (bounded by ``timeout_s``); returns that number. A short-lived tool joins through one seed,
    and gossip then links it to every other peer within a few ms: querying before that reaches
    only the seed (peers do not relay for other peers)."""
    seen = {"n": -1, "since": time.monotonic()}

    def quiet() -> bool:
        n, now = _links(session), time.monotonic()
        if n != seen["n"]:
            seen["n"], seen["since"] = n, now
        return n > 0 and now - seen["since"] >= quiet_s
    try:
        wait_until(quiet, timeout_s, "the number of Zenoh links to settle", 0.01)
    except WaitTimeout:
        pass  # a tool goes on with the links it has (none: it reports that nothing answered)
    return max(seen["n"], 0)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now (Zenoh cannot report the port it bound for ``:0``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
