"""Who may do what on an odvs site: the site authority, node certificates, the Zenoh access
control per role, the TLS fragment of a node, and Ed25519 signatures on pushed policy records.

The pieces (``docs/security.md`` explains the threat model and how to deploy them):

* **Site authority** (``create_authority``): a CA (ECDSA P-256 key and self-signed certificate)
  that signs every node's certificate, and a separate Ed25519 key pair that signs pushed policy
  records. The CA key and the signing key are the site's secrets; nodes hold only the public parts.
* **Node certificates** (``issue_node``): the node's name is the certificate's CN (and the Zenoh ACL
  subject), its role is in the OU and in the site description (``site.json``), and its addresses are
  SANs (IP and DNS), so ``verify_name_on_connect`` holds on every link.
* **Access control** (``security.acl.acl_config``): one default-deny ACL for the whole site, generated from the
  site description. Every node loads it and enforces it on its own **ingress**: what a remote may
  put, declare, query or reply, decided by the remote's certificate CN. Egress is allowed (a rogue
  peer controls its own egress anyway; honest receivers are the enforcement points), except ground
  truth and wheel commands, which an honest world and bridge send only to the roles that read them.
* **TLS fragment** (``tls_config``): the ``transport/link/tls`` table of a node, mutual TLS on.
* **Signed pushes** (``sign_policy`` / ``PushVerifier``): the signature covers the record's
  ``policy_id`` (the sha256 of the whole record, ``protocol.policy_record``), so the table and every
  header field are covered; it travels in the wire form's ``signature`` field, outside the digest.

Pure functions build the plain data (certificates as PEM bytes, the ACL as a dict); writing files
(``write_*``) is separate, with key files 0600 and an existing authority never overwritten unless
asked. ``cryptography`` is imported here only, so the rest of ``protocol`` does not need it.
"""
from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Iterable

from protocol import keys
from runtime.config import int_between, section
from protocol.policy_record import (
    BadSignatureError,
    PolicyRecord,
    RecordSignature,
    SIGNATURE_ALG,
    UnsignedRecordError,
    signed_message,
    signing_key_id,
)

ROLES: Final = ("agent", "bridge", "world", "viewer", "operator", "router")
ROLE_HELP: Final = {
    "agent": "a Vision Agent: claims leases, commands the robot, publishes its own detections, gates, status "
             "and policy record",
    "bridge": "the robot bridge of one robot: grants leases, publishes lease states and forwarded commands, "
              "drives the (simulated) platform",
    "world": "the simulated world or a camera driver: publishes frames and ground truth",
    "viewer": "reads everything (subscribes, lists policies), writes nothing",
    "operator": "a viewer that may also push signed policies, send goals, e-stop and place the simulated robot",
    "router": "a Zenoh router (zenohd) joining network segments or sites: every node trusts it to forward, and "
              "it enforces the site ACL on the links it holds itself",
}

# File names inside a site directory (``odvs-site init``).
SITE_FILE: Final = "site.json"
CA_CERT: Final = "ca.pem"
CA_KEY: Final = "ca.key"
SIGN_KEY: Final = "policy_signing.key"
SIGN_PUB: Final = "policy_signing.pub"
ACL_FILE: Final = "acl.json5"
NODES_DIR: Final = "nodes"
# ... and inside one node's directory (everything that node needs, copied to its machine)
NODE_CERT: Final = "cert.pem"
NODE_KEY: Final = "key.pem"
NODE_CA: Final = "ca.pem"
NODE_ACL: Final = "acl.json5"
NODE_SIGN_PUB: Final = "policy_signing.pub"
ROUTER_CONFIG: Final = "router.json5"  # a router node's zenohd configuration (written with the ACL)
ROUTER_TLS_PATH: Final = "/etc/zenoh/tls"  # where the router's container mounts its node directory

ACL_MESSAGES: Final = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                       "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
_NAME_RE: Final = re.compile(r"[A-Za-z0-9_-]{1,64}\Z")


class SecurityError(ValueError):
    """A refusal of this module: bad site description, unusable key or certificate file, a file that
    would be overwritten. The message names the file, node or field."""


# ------------------------------------------------------------------------------ site description
@dataclass(frozen=True)
class SiteNode:
    """One node of the site. ``name`` is its certificate CN; for an agent it is the agent id, for a
    bridge ``robot`` names the robot it owns. An agent may name the robot it drives: the ACL then
    lets it command and claim only that robot (without: any robot of the site). ``ips``/``dns``:
    the addresses its certificate covers."""

    name: str
    role: str
    robot: str | None = None
    ips: tuple[str, ...] = ()
    dns: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME_RE.match(self.name):
            raise SecurityError(f"node name {self.name!r:.80}: use 1-64 characters from A-Z a-z 0-9 _ -")
        if self.role not in ROLES:
            raise SecurityError(f"node {self.name}: role {self.role!r:.40} is not one of {', '.join(ROLES)}")
        if self.role == "bridge" and self.robot is None:
            raise SecurityError(f"node {self.name}: a bridge needs the robot it owns")
        if self.robot is not None:
            if self.role not in ("bridge", "agent"):
                raise SecurityError(f"node {self.name}: only a bridge or an agent names a robot (role {self.role})")
            try:
                keys.check_id("robot", self.robot)
            except ValueError as exc:
                raise SecurityError(f"node {self.name}: {exc}") from None
        if self.role == "agent" and self.name.startswith("pushed-"):
            raise SecurityError(f"node {self.name}: the prefix pushed- is reserved for pushed policy origins")
        ips = []
        for ip in self.ips:
            try:
                ips.append(str(ipaddress.ip_address(ip)))
            except ValueError:
                raise SecurityError(f"node {self.name}: {ip!r:.60} is not an IP address") from None
        object.__setattr__(self, "ips", tuple(ips))
        for name in self.dns:
            if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9.-]{1,253}", name):
                raise SecurityError(f"node {self.name}: {name!r:.60} is not a DNS name")
        object.__setattr__(self, "dns", tuple(self.dns))
        if not self.ips and not self.dns:
            raise SecurityError(f"node {self.name}: give at least one IP address or DNS name for its certificate")

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "role": self.role, "robot": self.robot, "ips": list(self.ips),
                "dns": list(self.dns)}


@dataclass(frozen=True)
class SiteDescription:
    """The site description: its name and its nodes (``site.json``); the ACL is generated from it."""

    name: str
    nodes: tuple[SiteNode, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME_RE.match(self.name):
            raise SecurityError(f"site name {self.name!r:.80}: use 1-64 characters from A-Z a-z 0-9 _ -")
        seen: set[str] = set()
        owners: dict[str, str] = {}
        for n in self.nodes:
            if n.name in seen:
                raise SecurityError(f"site {self.name}: node {n.name} appears twice")
            seen.add(n.name)
            if n.role == "bridge":
                if n.robot in owners:
                    raise SecurityError(f"site {self.name}: robot {n.robot} has two bridges ({owners[n.robot]}, {n.name})")
                owners[n.robot] = n.name
        object.__setattr__(self, "nodes", tuple(self.nodes))

    def node(self, name: str) -> SiteNode:
        for n in self.nodes:
            if n.name == name:
                return n
        raise SecurityError(f"site {self.name}: no node {name!r:.80} (known: {', '.join(n.name for n in self.nodes)})")

    def with_node(self, node: SiteNode) -> "SiteDescription":
        return SiteDescription(self.name, (*self.nodes, node))

    def of_role(self, role: str) -> list[SiteNode]:
        return [n for n in self.nodes if n.role == role]

    def to_dict(self) -> dict[str, Any]:
        return {"site": self.name, "nodes": [n.to_dict() for n in self.nodes]}


def site_from_dict(data: Any, source: str = "site description") -> SiteDescription:
    if not isinstance(data, dict) or set(data) != {"site", "nodes"} or not isinstance(data["nodes"], list):
        raise SecurityError(f"{source}: expected an object with exactly 'site' and 'nodes' (a list)")
    nodes = []
    for i, item in enumerate(data["nodes"]):
        if not isinstance(item, dict) or not {"name", "role"} <= set(item) or \
                not set(item) <= {"name", "role", "robot", "ips", "dns"}:
            raise SecurityError(f"{source}: nodes[{i}]: expected name, role and optionally robot, ips, dns")
        if not all(isinstance(item.get(k, []), list) for k in ("ips", "dns")):
            raise SecurityError(f"{source}: nodes[{i}]: ips and dns must be lists")
        try:
            nodes.append(SiteNode(item["name"], item["role"], item.get("robot"), tuple(item.get("ips", [])),
                                  tuple(item.get("dns", []))))
        except (SecurityError, keys.BadIdError) as exc:
            raise SecurityError(f"{source}: nodes[{i}]: {exc}") from None
    return SiteDescription(data["site"], tuple(nodes))


def default_site(name: str, agents: Iterable[str], robots: Iterable[str], ips: Iterable[str] = ("127.0.0.1",),
                 dns: Iterable[str] = (), world: bool = True, viewers: Iterable[str] = ("viewer",),
                 operators: Iterable[str] = ("operator",), node_dns: bool = False) -> SiteDescription:
    """The usual site: the given agents, one bridge ``bridge-<robot>`` per robot, a world, a viewer
    and an operator, every certificate covering the same addresses (one machine, or a test).
    ``node_dns``: also each node's own name as a DNS SAN (containers reached by service name).

    An agent given as ``va1@r2`` drives only robot r2; a bare ``va1`` drives the site's robot when
    it has exactly one, and any of them otherwise."""
    ips, dns, robots = tuple(ips), tuple(dns), tuple(robots)

    def node(n: str, role: str, robot: str | None = None) -> SiteNode:
        return SiteNode(n, role, robot, ips, (*dns, n) if node_dns else dns)

    def agent(spec: str) -> SiteNode:
        name, sep, robot = spec.partition("@")
        if sep and robot not in robots:
            raise SecurityError(f"agent {spec}: robot {robot!r:.40} is not one of the site's robots "
                                f"({', '.join(robots) or 'none'})")
        return node(name, "agent", robot if sep else (robots[0] if len(robots) == 1 else None))
    nodes = [agent(a) for a in agents]
    nodes += [node(f"bridge-{r}", "bridge", r) for r in robots]
    if world:
        nodes.append(node("world", "world"))
    nodes += [node(v, "viewer") for v in viewers]
    nodes += [node(o, "operator") for o in operators]
    return SiteDescription(name, tuple(nodes))


# ---------------------------------------------------------------------------- keys and certificates
@section("authority")
class AuthorityConfig:
    """Lifetimes of what ``odvs-site`` creates."""

    ca_days: int_between(1, 36500) = 3650  # the site CA (rotate by creating a new site authority)
    node_days: int_between(1, 36500) = 730  # a node certificate (re-issue with ``odvs-site issue NODE --force``)
    backdate_s: int_between(0, 86400) = 300  # notBefore this far in the past: clocks of a LAN are never exactly equal


@dataclass(frozen=True)
class Authority:
    """The site's secrets and their public halves, as PEM bytes."""

    site: str
    ca_key_pem: bytes
    ca_cert_pem: bytes
    sign_key_pem: bytes
    sign_pub_pem: bytes


@dataclass(frozen=True)
class NodeCredentials:
    node: SiteNode
    key_pem: bytes
    cert_pem: bytes


def _x509():
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec, ed25519
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    return x509, hashes, serialization, ec, ed25519, ExtendedKeyUsageOID, NameOID


def _key_pem(key) -> bytes:
    _, _, serialization, *_ = _x509()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def create_authority(site: str, cfg: AuthorityConfig = AuthorityConfig(), now: _dt.datetime | None = None) -> Authority:
    """A new CA and a new policy-signing key pair for ``site``."""
    x509, hashes, serialization, ec, ed25519, _, NameOID = _x509()
    now = now or _dt.datetime.now(_dt.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"odvs site {site}"),
                      x509.NameAttribute(NameOID.COMMON_NAME, f"odvs-site-ca-{site}")])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _dt.timedelta(seconds=cfg.backdate_s))
            .not_valid_after(now + _dt.timedelta(days=cfg.ca_days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .sign(key, hashes.SHA256()))
    sign = ed25519.Ed25519PrivateKey.generate()
    pub = sign.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    return Authority(site, _key_pem(key), cert.public_bytes(serialization.Encoding.PEM), _key_pem(sign), pub)


def issue_node(auth: Authority, node: SiteNode, cfg: AuthorityConfig = AuthorityConfig(),
               now: _dt.datetime | None = None) -> NodeCredentials:
    """A key and a certificate for ``node``, signed by the site CA: CN = node name, OU = role,
    SANs = its IPs and DNS names, usable as TLS server and client (a peer is both)."""
    x509, hashes, serialization, ec, _, EKU, NameOID = _x509()
    now = now or _dt.datetime.now(_dt.timezone.utc)
    ca_key = serialization.load_pem_private_key(auth.ca_key_pem, password=None)
    ca_cert = x509.load_pem_x509_certificate(auth.ca_cert_pem)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"odvs site {auth.site}"),
                         x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, node.role),
                         x509.NameAttribute(NameOID.COMMON_NAME, node.name)])
    sans = [x509.IPAddress(ipaddress.ip_address(ip)) for ip in node.ips] + [x509.DNSName(d) for d in node.dns]
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - _dt.timedelta(seconds=cfg.backdate_s))
            .not_valid_after(min(now + _dt.timedelta(days=cfg.node_days), ca_cert.not_valid_after_utc))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=True, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return NodeCredentials(node, _key_pem(key), cert.public_bytes(serialization.Encoding.PEM))


def describe_certificate(pem: bytes) -> dict[str, Any]:
    """CN, OU, issuer CN, SANs and validity of a PEM certificate (for printing and tests)."""
    x509, _, _, _, _, _, NameOID = _x509()
    try:
        cert = x509.load_pem_x509_certificate(pem)
    except ValueError as exc:
        raise SecurityError(f"not a PEM certificate: {exc}") from None

    def attr(name, oid):
        got = name.get_attributes_for_oid(oid)
        return got[0].value if got else None
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        sans = [f"IP:{v}" for v in san.get_values_for_type(x509.IPAddress)] + \
               [f"DNS:{v}" for v in san.get_values_for_type(x509.DNSName)]
    except x509.ExtensionNotFound:
        sans = []
    return {"cn": attr(cert.subject, NameOID.COMMON_NAME), "ou": attr(cert.subject, NameOID.ORGANIZATIONAL_UNIT_NAME),
            "issuer": attr(cert.issuer, NameOID.COMMON_NAME), "sans": sans,
            "not_after": cert.not_valid_after_utc.isoformat(), "serial": format(cert.serial_number, "x")}


# ------------------------------------------------------------------------------- policy signatures
def _load_private(pem: bytes, what: str):
    _, _, serialization, _, ed25519, _, _ = _x509()
    try:
        key = serialization.load_pem_private_key(pem, password=None)
    except (ValueError, TypeError) as exc:
        raise SecurityError(f"{what}: not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise SecurityError(f"{what}: expected an Ed25519 key (odvs-site init writes {SIGN_KEY}), "
                            f"got {type(key).__name__}")
    return key


def _load_public(pem: bytes, what: str):
    _, _, serialization, _, ed25519, _, _ = _x509()
    try:
        key = serialization.load_pem_public_key(pem)
    except (ValueError, TypeError) as exc:
        raise SecurityError(f"{what}: not a PEM public key ({exc})") from None
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise SecurityError(f"{what}: expected an Ed25519 public key (odvs-site init writes {SIGN_PUB}), "
                            f"got {type(key).__name__}")
    return key


def key_id(public_key) -> str:
    """A signing key's ``key_id`` (``protocol.policy_record.signing_key_id``)."""
    _, _, serialization, *_ = _x509()
    return signing_key_id(public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw))


def sign_policy(sign_key_pem: bytes, rec: PolicyRecord, what: str = "signing key",
                signed_at_ms: int | None = None) -> RecordSignature:
    """The site's push signature of ``rec``, dated ``signed_at_ms`` (default: now), the push's epoch:
    receivers keep the newest push and refuse older ones (``protocol.record_signatures``)."""
    import time
    key = _load_private(sign_key_pem, what)
    at = int(time.time() * 1000) if signed_at_ms is None else int(signed_at_ms)
    return RecordSignature(SIGNATURE_ALG, key_id(key.public_key()), key.sign(signed_message(rec.policy_id, at)), at)


def load_signing_key_file(path: str | Path) -> bytes:
    path = Path(path)
    try:
        pem = path.read_bytes()
    except OSError as exc:
        raise SecurityError(f"{path}: cannot read the signing key: {exc.strerror or exc}") from None
    _load_private(pem, str(path))
    return pem


class PushVerifier:
    """The check an agent applies to a record before storing it (``PolicyStore(verifier=...)``).

    Pushed records (origin ``pushed-...``) must carry a valid signature by one of the site keys
    (``require_signed``), and their origin must be the one their policy_id names, so a signed record
    cannot be replayed under another origin. A record of any origin that carries a signature must
    verify: a wrong signature is never ignored. Raises ``UnsignedRecordError`` or ``BadSignatureError``
    (both ``PolicyRecordError``), so refusals go down the store's ordinary refusal path."""

    def __init__(self, public_keys_pem: Iterable[bytes], require_signed: bool = True) -> None:
        self.keys = {}
        for i, pem in enumerate(public_keys_pem):
            k = _load_public(pem, f"site public key #{i + 1}")
            self.keys[key_id(k)] = k
        if require_signed and not self.keys:
            raise SecurityError("signed pushes are required but no site public key is given")
        self.require_signed = require_signed

    @classmethod
    def from_files(cls, paths: Iterable[str | Path], require_signed: bool = True) -> "PushVerifier":
        pems = []
        for p in paths:
            try:
                pems.append(Path(p).read_bytes())
            except OSError as exc:
                raise SecurityError(f"{p}: cannot read the site public key: {exc.strerror or exc}") from None
        try:
            return cls(pems, require_signed)
        except SecurityError as exc:
            raise SecurityError(f"{', '.join(map(str, paths))}: {exc}") from None

    def check(self, origin: str, rec: PolicyRecord, sig: RecordSignature | None, osig: object = None) -> None:
        pushed = origin.startswith("pushed-")
        if pushed and origin != keys.pushed_origin(rec.policy_id):
            raise BadSignatureError(f"pushed record under origin {origin}, but its policy_id names "
                                    f"{keys.pushed_origin(rec.policy_id)}")
        if sig is None:
            if pushed and self.require_signed:
                raise UnsignedRecordError(f"pushed record {rec.policy_id[:19]} is not signed; this agent accepts "
                                          f"only pushes signed with the site key")
            return
        key = self.keys.get(sig.key_id)
        if key is None:
            raise BadSignatureError(f"record {rec.policy_id[:19]} is signed by an unknown key {sig.key_id} "
                                    f"(site keys: {', '.join(sorted(self.keys)) or 'none'})")
        from cryptography.exceptions import InvalidSignature
        try:
            key.verify(sig.sig, signed_message(rec.policy_id, sig.signed_at_ms))
        except InvalidSignature:
            raise BadSignatureError(f"record {rec.policy_id[:19]}: the signature by key {sig.key_id} does not "
                                    f"verify (altered record or forged signature)") from None


# ------------------------------------------------------------------------------------ TLS fragment
@dataclass(frozen=True)
class TlsFiles:
    """The three files of a node's TLS identity (``SessionConfig.tls_*``)."""

    ca: str
    cert: str
    key: str

    @classmethod
    def in_dir(cls, node_dir: str | Path) -> "TlsFiles":
        d = Path(node_dir)
        return cls(str(d / NODE_CA), str(d / NODE_CERT), str(d / NODE_KEY))

    def check(self) -> None:
        for what, p in (("CA certificate", self.ca), ("certificate", self.cert), ("private key", self.key)):
            if not Path(p).is_file():
                raise SecurityError(f"TLS {what} {p}: no such file (odvs-site init/issue writes it)")


def tls_config(files: TlsFiles) -> dict[str, Any]:
    """The ``transport/link/tls`` table: mutual TLS, the node's certificate on both ends of a link
    (a peer both listens and connects), the server name checked against the certificate's SANs,
    and a link closed when a certificate expires."""
    return {"root_ca_certificate": files.ca, "listen_private_key": files.key, "listen_certificate": files.cert,
            "connect_private_key": files.key, "connect_certificate": files.cert, "enable_mtls": True,
            "verify_name_on_connect": True, "close_link_on_expiration": True}


# ---------------------------------------------------------------------------------------- files
@dataclass
class Written:
    """What a write step wrote (for printing): (path, description)."""

    files: list[tuple[str, str]] = field(default_factory=list)

    def add(self, path: Path, what: str) -> None:
        self.files.append((str(path), what))


def _write(path: Path, data: bytes, mode: int, force: bool, out: Written, what: str) -> None:
    """Write ``data`` with ``mode`` from the start (a key is never world-readable, not even briefly)."""
    if path.exists() and not force:
        raise SecurityError(f"{path}: exists; not overwritten (use --force to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    out.add(path, what)


def write_authority(site_dir: str | Path, auth: Authority, site: SiteDescription, force: bool = False) -> Written:
    """The authority's files: CA key (0600) and certificate, signing key (0600) and public key, and
    the site description. An existing authority is never replaced unless ``force``."""
    d = Path(site_dir)
    out = Written()
    if not force:
        existing = [p for p in (CA_KEY, CA_CERT, SIGN_KEY, SITE_FILE) if (d / p).exists()]
        if existing:
            raise SecurityError(f"{d}: a site authority exists already ({', '.join(existing)}); "
                                f"not overwritten (use --force to create a new one: every node then needs new files)")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    _write(d / CA_KEY, auth.ca_key_pem, 0o600, force, out, "site CA private key (secret; keep off the nodes)")
    _write(d / CA_CERT, auth.ca_cert_pem, 0o644, force, out, "site CA certificate")
    _write(d / SIGN_KEY, auth.sign_key_pem, 0o600, force, out, "policy-signing private key (secret; operators only)")
    _write(d / SIGN_PUB, auth.sign_pub_pem, 0o644, force, out, "policy-signing public key (agents verify with it)")
    write_site(d, site, out, force=True)
    return out


def write_site(site_dir: str | Path, site: SiteDescription, out: Written | None = None, force: bool = True) -> Written:
    out = out or Written()
    _write(Path(site_dir) / SITE_FILE, (json.dumps(site.to_dict(), indent=2) + "\n").encode(), 0o644, force, out,
           "site description (nodes and roles)")
    return out


def write_acl(site_dir: str | Path, site: SiteDescription, out: Written | None = None) -> Written:
    """The site ACL at the top and in every node's directory (regenerated whenever a node is added)."""
    from .acl import acl_config, acl_text, router_config

    out = out or Written()
    acl = acl_config(site)
    text = acl_text(acl).encode()
    d = Path(site_dir)
    _write(d / ACL_FILE, text, 0o644, True, out, "Zenoh access control (default deny, per role)")
    for n in site.nodes:
        if (d / NODES_DIR / n.name).is_dir():
            _write(d / NODES_DIR / n.name / NODE_ACL, text, 0o644, True, out, f"ACL copy for {n.name}")
            if n.role == "router":  # its zenohd configuration carries the ACL inline: rewritten with it
                conf = json.dumps(router_config(acl), indent=2) + "\n"
                _write(d / NODES_DIR / n.name / ROUTER_CONFIG, conf.encode(), 0o644, True, out,
                       f"zenohd configuration of router {n.name} (mutual TLS, the site ACL; its files at "
                       f"{ROUTER_TLS_PATH})")
    return out


def write_node(site_dir: str | Path, auth: Authority, creds: NodeCredentials, force: bool = False,
               out: Written | None = None) -> Written:
    """``nodes/<name>/``: key (0600), certificate, the CA certificate and the signing public key."""
    out = out or Written()
    nd = Path(site_dir) / NODES_DIR / creds.node.name
    nd.mkdir(parents=True, exist_ok=True)
    os.chmod(nd, 0o700)
    _write(nd / NODE_KEY, creds.key_pem, 0o600, force, out, f"{creds.node.name} private key")
    _write(nd / NODE_CERT, creds.cert_pem, 0o644, force, out,
           f"{creds.node.name} certificate (CN {creds.node.name}, role {creds.node.role}, "
           f"SAN {', '.join([*creds.node.ips, *creds.node.dns])})")
    _write(nd / NODE_CA, auth.ca_cert_pem, 0o644, True, out, "site CA certificate (copy)")
    _write(nd / NODE_SIGN_PUB, auth.sign_pub_pem, 0o644, True, out, "policy-signing public key (copy)")
    return out


def read_site(site_dir: str | Path) -> SiteDescription:
    p = Path(site_dir) / SITE_FILE
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise SecurityError(f"{p}: cannot read the site description ({exc.strerror or exc}); "
                            f"create a site with odvs-site init") from None
    except ValueError as exc:
        raise SecurityError(f"{p}: not JSON: {exc}") from None
    return site_from_dict(data, str(p))


def read_authority(site_dir: str | Path) -> Authority:
    d = Path(site_dir)
    site = read_site(d)
    parts = []
    for name in (CA_KEY, CA_CERT, SIGN_KEY, SIGN_PUB):
        try:
            parts.append((d / name).read_bytes())
        except OSError as exc:
            raise SecurityError(f"{d / name}: cannot read ({exc.strerror or exc}); is {d} a site directory "
                                f"(odvs-site init)?") from None
    return Authority(site.name, *parts)


# ---------------------------------------------------------------------- detached signature files
SIGNATURE_FILE_SCHEMA: Final = "odvs-policy-signature/2"


def write_signature_file(path: str | Path, policy_id: str, sig: RecordSignature, out: Written | None = None,
                         force: bool = False) -> Written:
    """A detached signature (JSON): ``odvs-site sign-policy`` writes it, ``policy push --signature`` reads it."""
    out = out or Written()
    data = {"schema": SIGNATURE_FILE_SCHEMA, "policy_id": policy_id, "alg": sig.alg, "key_id": sig.key_id,
            "signed_at_ms": sig.signed_at_ms, "sig": sig.sig.hex()}
    _write(Path(path), (json.dumps(data, indent=2) + "\n").encode(), 0o644, force, out,
           f"signature of {policy_id[:19]} by key {sig.key_id}")
    return out


def read_signature_file(path: str | Path, policy_id: str) -> RecordSignature:
    """The signature in ``path``, which must be for ``policy_id``."""
    from protocol.policy_record import MalformedRecordError
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise SecurityError(f"{path}: cannot read the signature file: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise SecurityError(f"{path}: not JSON: {exc}") from None
    want = {"schema", "policy_id", "alg", "key_id", "signed_at_ms", "sig"}
    if not isinstance(data, dict) or set(data) != want or data["schema"] != SIGNATURE_FILE_SCHEMA:
        raise SecurityError(f"{path}: not an {SIGNATURE_FILE_SCHEMA} file (odvs-site sign-policy writes one)")
    if data["policy_id"] != policy_id:
        raise SecurityError(f"{path}: signs {str(data['policy_id'])[:19]}, not this policy ({policy_id[:19]})")
    try:
        return RecordSignature(data["alg"], data["key_id"], bytes.fromhex(str(data["sig"])), data["signed_at_ms"])
    except (ValueError, MalformedRecordError) as exc:
        raise SecurityError(f"{path}: {exc}") from None
