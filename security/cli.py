"""``odvs-site``: the site authority (mutual TLS certificates, access control, policy signing).

    odvs-site init --dir site --agents va1,va2,va3[@R] --robots r1 --ip 127.0.0.1 [--dns HOST] [--node-dns] [--site NAME]
                   [--viewers viewer] [--operators operator] [--no-world] [--force] [--json]
    odvs-site issue NODE --role agent|bridge|world|viewer|operator|router [--robot R] --ip A [--dns H] --dir site [--force]
    odvs-site acl --dir site [--print]            regenerate acl.json5 from site.json (and every node's copy)
    odvs-site show --dir site [--json]            nodes, roles and what their certificates say
    odvs-site sign-policy FILE --key site/policy_signing.key [--out FILE.sig] [--preset paper]

``init`` creates the CA, one certificate per node (``nodes/<name>/``: key, certificate, CA
certificate, ACL, the signing public key: everything that node needs), the site ACL and the
policy-signing key pair, and prints every file it wrote. It never replaces an existing authority
without ``--force``. A node started with ``--tls-dir site/nodes/<name>`` then runs mutual TLS and
enforces the ACL (docs/security.md).

Exit codes: 0 success; 1 refused (the message names the file, node or field); 2 usage error.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import acl as A
from . import authority as S

PROG = "odvs-site"


def _names(text: str | None) -> list[str]:
    return [t for t in (text or "").split(",") if t]


def _print_written(args, written: S.Written, extra: dict | None = None) -> None:
    if args.json:
        print(json.dumps({"wrote": [{"path": p, "what": w} for p, w in written.files], **(extra or {})},
                         sort_keys=True))
        return
    for path, what in written.files:
        print(f"wrote {path}  ({what})")


def cmd_init(args) -> int:
    site = S.default_site(args.site, _names(args.agents), _names(args.robots), args.ip or ["127.0.0.1"],
                          args.dns or [], world=not args.no_world, viewers=_names(args.viewers),
                          operators=_names(args.operators), node_dns=args.node_dns)
    auth = S.create_authority(site.name)
    written = S.write_authority(args.dir, auth, site, force=args.force)
    for node in site.nodes:
        S.write_node(args.dir, auth, S.issue_node(auth, node), force=args.force, out=written)
    S.write_acl(args.dir, site, written)
    _print_written(args, written, {"site": site.name, "nodes": [n.to_dict() for n in site.nodes]})
    if not args.json:
        print(f"site {site.name}: {len(site.nodes)} nodes "
              f"({', '.join(f'{n.name}={n.role}' for n in site.nodes)}); give each machine its "
              f"{Path(args.dir) / S.NODES_DIR}/<name>/ directory and start it with --tls-dir on tls/ endpoints")
    return 0


def cmd_issue(args) -> int:
    site = S.read_site(args.dir)
    auth = S.read_authority(args.dir)
    robot = args.robot
    owned = sorted({n.robot for n in site.of_role("bridge")})
    if robot is None and args.role == "agent" and len(owned) == 1:
        robot = owned[0]  # as init binds a bare agent to the site's only robot
    node = S.SiteNode(args.node, args.role, robot, tuple(args.ip or ()), tuple(args.dns or ()))
    if any(n.name == node.name for n in site.nodes):
        if not args.force:
            raise S.SecurityError(f"node {node.name} is already in {Path(args.dir) / S.SITE_FILE}; "
                                  f"use --force to issue it a new certificate")
        site = S.SiteDescription(site.name, tuple(node if n.name == node.name else n for n in site.nodes))
    else:
        site = site.with_node(node)
    written = S.write_node(args.dir, auth, S.issue_node(auth, node), force=args.force)
    S.write_site(args.dir, site, written)
    S.write_acl(args.dir, site, written)
    _print_written(args, written, {"node": node.to_dict()})
    if not args.json:
        print(f"node {node.name} ({node.role}) added; the ACL changed: give every node its new "
              f"{S.NODE_ACL} and restart it (Zenoh reads the ACL only at start)")
    return 0


def cmd_acl(args) -> int:
    site = S.read_site(args.dir)
    if args.print:
        print(A.acl_text(A.acl_config(site)), end="")
        return 0
    _print_written(args, S.write_acl(args.dir, site))
    return 0


def cmd_show(args) -> int:
    site = S.read_site(args.dir)
    rows = []
    for n in site.nodes:
        cert = Path(args.dir) / S.NODES_DIR / n.name / S.NODE_CERT
        info = S.describe_certificate(cert.read_bytes()) if cert.is_file() else None
        rows.append({**n.to_dict(), "certificate": info})
    if args.json:
        print(json.dumps({"site": site.name, "nodes": rows}, sort_keys=True))
        return 0
    print(f"site {site.name}")
    for r in rows:
        c = r["certificate"]
        print(f"  {r['name']:<14} {r['role']:<9} {r['robot'] or '':<6} "
              + (f"CN {c['cn']} OU {c['ou']} SAN {', '.join(c['sans'])} until {c['not_after']}" if c
                 else "no certificate"))
    return 0


def cmd_sign_policy(args) -> int:
    """A detached signature file for a policy file: ``odvs-agent policy push FILE --signature SIG``
    pushes the record with it (the signing key can stay on another machine)."""
    from agent.config import preset
    from agent.policy_file import load_policy

    rec = load_policy(args.file, expected_layout=preset(args.preset).layout_id)
    sig = S.sign_policy(S.load_signing_key_file(args.key), rec, what=str(args.key))
    out = Path(args.out or f"{args.file}.sig")
    written = S.Written()
    S.write_signature_file(out, rec.policy_id, sig, written, force=args.force)
    _print_written(args, written, {"policy_id": rec.policy_id, "key_id": sig.key_id})
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="odvs-site: the site authority (an operator tool, no process): mTLS "
                                "certificates, the ACL, policy signing")
    from runtime.options import add_version
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True)

    i = sub.add_parser("init", help="create the site authority, every node's certificate and the ACL")
    i.add_argument("--dir", required=True, help="the site directory to create (kept secret: it holds the CA key)")
    i.add_argument("--site", default="odvs", help="site name (default odvs)")
    i.add_argument("--agents", default="", metavar="VA,VA@R,...",
                   help="agent ids (each a node with CN = its id); VA@R: the agent drives only robot R "
                        "(a bare VA: the only robot of the site, or any robot when there are several; default none)")
    i.add_argument("--robots", default="", metavar="R,R,...",
                   help="robots (each gets a bridge node bridge-<robot>; default none)")
    i.add_argument("--ip", action="append", metavar="ADDR", help="IP address in every certificate (repeatable; "
                   "default 127.0.0.1)")
    i.add_argument("--dns", action="append", metavar="NAME", help="DNS name in every certificate (repeatable)")
    i.add_argument("--node-dns", action="store_true", help="also each node's name as a DNS name in its certificate "
                   "(containers that reach each other by service name)")
    i.add_argument("--viewers", default="viewer", metavar="NAME,...", help="viewer nodes (default viewer)")
    i.add_argument("--operators", default="operator", metavar="NAME,...", help="operator nodes (default operator)")
    i.add_argument("--no-world", action="store_true", help="no simulated world node (a real site)")
    i.add_argument("--force", action="store_true", help="replace an existing authority (every node needs new files)")
    i.add_argument("--json", action="store_true", help="one JSON object on stdout")
    i.set_defaults(func=cmd_init)

    s = sub.add_parser("issue", help="add a node (or re-issue its certificate with --force)")
    s.add_argument("node", help="the node's name (its certificate CN; the agent id for an agent)")
    s.add_argument("--role", required=True, choices=S.ROLES, help="what the node may do (the ACL's role)")
    s.add_argument("--robot", help="the robot a bridge owns, or the only robot an agent drives (an agent's "
                                   "default: the site's robot when it has exactly one, else any)")
    s.add_argument("--ip", action="append", metavar="ADDR", help="IP address of the node (repeatable)")
    s.add_argument("--dns", action="append", metavar="NAME", help="DNS name of the node (repeatable)")
    s.add_argument("--dir", required=True, help="the site directory")
    s.add_argument("--force", action="store_true", help="replace the node's existing key and certificate")
    s.add_argument("--json", action="store_true", help="one JSON object on stdout")
    s.set_defaults(func=cmd_issue)

    a = sub.add_parser("acl", help="regenerate acl.json5 from site.json")
    a.add_argument("--dir", required=True, help="the site directory")
    a.add_argument("--print", action="store_true", help="print it instead of writing it")
    a.add_argument("--json", action="store_true", help="one JSON object on stdout")
    a.set_defaults(func=cmd_acl)

    w = sub.add_parser("show", help="the site's nodes and their certificates")
    w.add_argument("--dir", required=True, help="the site directory")
    w.add_argument("--json", action="store_true", help="one JSON object on stdout")
    w.set_defaults(func=cmd_show)

    g = sub.add_parser("sign-policy", help="a detached signature for a policy file (for policy push --signature)")
    g.add_argument("file", metavar="FILE", help="a policy file (.npz)")
    g.add_argument("--key", required=True, help=f"the site's signing key ({S.SIGN_KEY})")
    g.add_argument("--out", help="signature file (default FILE.sig)")
    g.add_argument("--preset", default="paper", help="the agents' learning preset (layout check; default paper)")
    g.add_argument("--force", action="store_true", help="replace an existing signature file")
    g.add_argument("--json", action="store_true", help="one JSON object on stdout")
    g.set_defaults(func=cmd_sign_policy)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (S.SecurityError, ValueError) as exc:  # PolicyFileError and BadIdError are ValueErrors too
        print(f"{PROG} {args.command}: {exc}", file=sys.stderr)
        return 3  # bad input (the README's exit codes): a name, a file, an existing authority


if __name__ == "__main__":
    sys.exit(main())
