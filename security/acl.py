"""The site's Zenoh access control: generated per role from the site description
(``acl_config``), checked so it cannot silently enforce nothing (``check_acl``), written and read
back as JSON5 (``acl_text``, ``load_acl``), carried inline in a router's zenohd configuration
(``router_config``), and read as a model (``acl_decision``, ``role_members``) for reviews, tests and
the agents (which take the site's operator nodes from it).

Default deny. Every node enforces it on its **ingress**: what a remote may put, declare, query or
reply, decided by the remote's certificate CN. Egress is allowed, except ground truth and wheel
commands, which an honest world and bridge send only to the roles that read them
(``PRIVATE_PUTS``). ``docs/security.md`` explains the roles and the threat model.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Final, Iterable

from protocol import keys

from .authority import ACL_MESSAGES, ROUTER_TLS_PATH, SecurityError, SiteDescription, TlsFiles, tls_config


def _rule(rid: str, messages: Iterable[str], key_exprs: Iterable[str], flows=("ingress",),
          permission: str = "allow") -> dict[str, Any]:
    return {"id": rid, "messages": list(messages), "flows": list(flows), "permission": permission,
            "key_exprs": sorted(set(key_exprs))}


R = keys.ROOT
_READ_ALL = (f"{R}/**",)
# Puts that go out only to some roles (egress): name -> (key expression, the roles that read it).
PRIVATE_PUTS: Final = {
    "truth": (f"{R}/sim/robot/*/truth", ("viewer", "operator", "router")),  # evaluation and viewing, never an agent
    "cmd_vel": (f"{R}/sim/robot/*/cmd_vel", ("world", "router")),  # the bridge's wheel commands, to the simulated platform
}
# (a router forwards them on, and sends them out only to those roles itself)
# Every other put goes out to everyone: these cover every key of protocol/keys.py but PRIVATE_PUTS
# (tests/test_security.py checks it key by key).
PUBLIC_PUTS: Final = (f"{R}/va/**", f"{R}/robot/**", f"{R}/cam/**", f"{R}/policy/**", f"{R}/sim/robot/*/control")


def acl_config(site: SiteDescription) -> dict[str, Any]:
    """The ``access_control`` table for every node of ``site`` (default deny).

    Every node enforces it on its ingress, against the remote's certificate CN:
    a role's rules list what a node of that role may **send** (put, declare a token, a queryable,
    query, reply) and what it may **read** (declare subscribers, liveliness subscribers and queries).
    Per-node rules bind an agent to its own keys (detections, gates, status, its policy origin, its commands,
    lease requests and goal statuses (their keys end with its id; only for its robot when its node
    names one), its token), an operator to goal statuses under its own name, and a bridge to its own
    robot's keys. Egress is allowed for everyone, except the puts of ``PRIVATE_PUTS`` (ground truth
    to viewers and operators, wheel commands to the world).
    """
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def subject(sid: str, names: list[str]) -> None:
        subjects.append({"id": sid, "cert_common_names": sorted(names)})

    # Egress: every node may send to everyone, and what a receiver accepts is its own ingress
    # decision, except the puts of PRIVATE_PUTS: ground truth and wheel commands go out only to the
    # roles that use them (an honest world and bridge are the enforcement points: without this, a
    # peer that reconnects in a loop caught a few of them while its links came up, before the
    # sender knew that none of its subscriptions was allowed).
    rules.append(_rule("egress-all", [x for x in ACL_MESSAGES if x != "put"], ("**",), flows=("egress",)))
    rules.append(_rule("egress-put", ("put",), PUBLIC_PUTS, flows=("egress",)))
    subjects.append({"id": "any-node"})  # no criteria: matches every (already CA-verified) link
    policies.append({"id": "egress", "rules": ["egress-all", "egress-put"], "subjects": ["any-node"]})

    read_tokens = ("declare_liveliness_subscriber", "liveliness_query")
    # ---- shared role rules
    rules += [
        # agents: their view of the others, and the shared control keys
        _rule("agent-read", ("declare_subscriber",),
              (keys.ALL_DETECTIONS, keys.ALL_GATES, keys.ALL_STATUS, f"{R}/robot/*/lease/state",
               f"{R}/robot/*/goal", f"{R}/robot/*/goal_status/*", keys.ALL_POLICIES, f"{R}/cam/*/frame")),
        _rule("agent-presence", read_tokens, (f"{R}/alive/**",)),
        # (lease requests, commands and goal statuses carry the agent's id in their keys: per-agent rules below)
        # agents serve every record they hold (re-serving pushed and peers' records to late joiners):
        # which is why pushed records are signed
        _rule("agent-policies", ("declare_queryable", "query", "reply"), (keys.ALL_POLICIES,)),
        # viewers and operators read everything and list policies
        _rule("viewer-read", ("declare_subscriber", *read_tokens), _READ_ALL),
        _rule("viewer-policies", ("query",), (keys.ALL_POLICIES,)),
        # operators: goals, e-stops, placing the simulated robot, pushed policies (cancelling goals:
        # per operator node below)
        _rule("operator-act", ("put",),
              (f"{R}/robot/*/goal", f"{R}/robot/*/estop", f"{R}/sim/robot/*/control", f"{R}/policy/pushed-$*")),
        # the world: frames and truth out; wheel commands and placements in
        _rule("world-publish", ("put",), (f"{R}/cam/*/frame", f"{R}/sim/robot/*/truth")),
        _rule("world-token", ("liveliness_token",), (keys.ALIVE_SIM,)),
        _rule("world-read", ("declare_subscriber",), (f"{R}/sim/robot/*/cmd_vel", f"{R}/sim/robot/*/control")),
    ]
    # routers: every node trusts a router to forward whatever it forwards (the router's certificate
    # hides the sender); the router holds the senders' links and applies the role rules to them
    rules.append(_rule("router-forward", [x for x in ACL_MESSAGES if x != "delete"], _READ_ALL))
    # the private puts, each to the roles that read it (PRIVATE_PUTS)
    rules += [_rule(f"egress-{name}", ("put",), (key,), flows=("egress",)) for name, (key, _) in PRIVATE_PUTS.items()]
    role_rules = {"agent": ["agent-read", "agent-presence", "agent-policies"],
                  "viewer": ["viewer-read", "viewer-policies"],
                  "operator": ["viewer-read", "viewer-policies", "operator-act"],
                  "world": ["world-publish", "world-token", "world-read"],
                  "router": ["router-forward"]}
    for name, (_, readers) in PRIVATE_PUTS.items():
        for role in readers:
            role_rules[role].append(f"egress-{name}")
    for role, rids in role_rules.items():
        names = [n.name for n in site.of_role(role)]
        if names:
            subject(f"role-{role}", names)
            policies.append({"id": f"role-{role}", "rules": rids, "subjects": [f"role-{role}"]})

    # ---- per-node rules: an agent's own keys, a bridge's own robot
    for n in site.of_role("agent"):
        a = n.name
        r = n.robot or "*"  # the robot it drives, or any
        rules.append(_rule(f"own-{a}", ("put",), (keys.detection(a), keys.gates(a), keys.status(a), keys.policy(a),
                                                   f"{R}/robot/{r}/cmd/{a}", f"{R}/robot/{r}/goal_status/{a}")))
        rules.append(_rule(f"control-{a}", ("query",), (f"{R}/robot/{r}/lease/request/{a}",)))
        rules.append(_rule(f"token-{a}", ("liveliness_token",), (keys.alive_agent(a),)))
        subject(f"node-{a}", [a])
        policies.append({"id": f"node-{a}", "rules": [f"own-{a}", f"control-{a}", f"token-{a}"],
                         "subjects": [f"node-{a}"]})
    for n in site.of_role("operator"):  # an operator reports (cancels) goals under its own name
        o = n.name
        rules.append(_rule(f"status-{o}", ("put",), (f"{R}/robot/*/goal_status/{o}",)))
        subject(f"node-{o}", [o])
        policies.append({"id": f"node-{o}", "rules": [f"status-{o}"], "subjects": [f"node-{o}"]})
    for n in site.of_role("bridge"):
        r = n.robot
        rules += [
            _rule(f"bridge-{r}-publish", ("put",), (keys.lease(r), keys.forwarded(r), keys.sim_cmd_vel(r))),
            _rule(f"bridge-{r}-grant", ("declare_queryable", "reply"), (keys.lease_requests(r),)),
            _rule(f"bridge-{r}-token", ("liveliness_token",), (keys.alive_bridge(r),)),
            _rule(f"bridge-{r}-read", ("declare_subscriber",), (keys.commands(r), keys.estop(r))),
            _rule(f"bridge-{r}-presence", read_tokens, (keys.ALL_ALIVE_AGENTS, keys.alive_bridge(r))),
        ]
        subject(f"node-{n.name}", [n.name])
        policies.append({"id": f"node-{n.name}", "rules": [f"bridge-{r}-{x}" for x in
                                                           ("publish", "grant", "token", "read", "presence")],
                         "subjects": [f"node-{n.name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_config(acl: dict[str, Any], tls_path: str | Path = ROUTER_TLS_PATH,
                  listen: Iterable[str] = ("tls/0.0.0.0:7447",), connect: Iterable[str] = ()) -> dict[str, Any]:
    """The zenohd configuration of a router node: mutual TLS only (its node directory's files under
    ``tls_path``), the site ACL inline (zenohd reads no other file), and the transport limits of
    every odvs session (``runtime.session.SessionConfig``'s defaults). Other sites' routers go in
    ``connect`` (or zenohd's ``-e ENDPOINT``)."""
    from runtime.session import SessionConfig, listen_endpoint
    sc = SessionConfig()
    for e in (*listen, *connect):
        if not str(e).startswith("tls/"):
            raise SecurityError(f"router endpoint {e!r:.80}: a router on the site's TLS uses tls/HOST:PORT")
    return {
        "mode": "router",
        "listen": {"endpoints": [listen_endpoint(str(e), sc) for e in listen]},
        "connect": {"endpoints": [str(e) for e in connect]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "shared_memory": {"enabled": False},  # docs/load.md, "Shared memory"
            "unicast": {"accept_timeout": sc.accept_timeout_ms, "accept_pending": sc.accept_pending,
                        "max_sessions": sc.max_sessions},
            "link": {"protocols": ["tls"], "tls": tls_config(TlsFiles.in_dir(tls_path)),
                     "tx": {"lease": sc.lease_ms, "keep_alive": sc.keep_alive},
                     "rx": {"max_message_size": sc.max_message_bytes}},
        },
        "access_control": check_acl(acl),
    }


def check_acl(acl: Any, source: str = "acl") -> dict[str, Any]:
    """Refuse an ``access_control`` table that would silently enforce nothing (ZENOH_NOTES: an
    enabled ACL with an empty subject list opens without enforcement), or is not a table at all."""
    if not isinstance(acl, dict):
        raise SecurityError(f"{source}: expected an access_control object, got {type(acl).__name__}")
    if acl.get("enabled") is not True:
        raise SecurityError(f"{source}: 'enabled' is not true: this ACL would enforce nothing")
    for part in ("rules", "subjects", "policies"):
        if not isinstance(acl.get(part), list) or not acl[part]:
            raise SecurityError(f"{source}: '{part}' is empty or missing: Zenoh would open without enforcing it")
    if acl.get("default_permission") not in ("allow", "deny"):
        raise SecurityError(f"{source}: default_permission must be allow or deny, got {acl.get('default_permission')!r}")
    return acl


def acl_text(acl: dict[str, Any]) -> str:
    """The ACL as JSON5 (plain JSON, which is JSON5) for ``acl.json5``."""
    return json.dumps(check_acl(acl), indent=2) + "\n"


def load_acl(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SecurityError(f"{path}: cannot read the ACL: {exc.strerror or exc}") from None
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise SecurityError(f"{path}: not JSON (odvs-site writes the ACL as plain JSON, a subset of JSON5): "
                            f"{exc}") from None
    if isinstance(data, dict) and "access_control" in data and len(data) == 1:
        data = data["access_control"]
    return check_acl(data, str(path))


def role_members(acl: dict[str, Any], role: str) -> frozenset[str]:
    """The certificate names the ACL gives ``role`` (its ``role-<role>`` subject; empty without one)."""
    for s in acl.get("subjects", ()):
        if s.get("id") == f"role-{role}":
            return frozenset(s.get("cert_common_names", ()))
    return frozenset()


def acl_decision(acl: dict[str, Any], cn: str, message: str, key: str, flow: str = "ingress") -> str:
    """What ``acl`` decides for a ``message`` on ``key`` from (ingress) or to (egress) a remote whose
    certificate CN is ``cn``: "allow" or "deny". Zenoh's documented precedence: an explicit deny
    beats an explicit allow, which beats ``default_permission``; a rule applies when the message's
    key is *included* in one of its key expressions. This is a model for reviewing and testing the
    generated ACL; ``tests/test_security.py`` checks that live Zenoh sessions agree with it."""
    import zenoh

    if message not in ACL_MESSAGES or flow not in ("ingress", "egress"):
        raise SecurityError(f"acl_decision: unknown message {message!r} or flow {flow!r}")
    subjects = {s["id"] for s in acl["subjects"]
                if "cert_common_names" not in s or cn in s["cert_common_names"]}
    rules = {r["id"]: r for r in acl["rules"]}
    ke = zenoh.KeyExpr(key)
    verdicts = set()
    for pol in acl["policies"]:
        if not subjects.intersection(pol["subjects"]):
            continue
        for rid in pol["rules"]:
            r = rules[rid]
            if message in r["messages"] and flow in r.get("flows", ("ingress", "egress")) and \
                    any(zenoh.KeyExpr(k).includes(ke) for k in r["key_exprs"]):
                verdicts.add(r["permission"])
    if "deny" in verdicts:
        return "deny"
    if "allow" in verdicts:
        return "allow"
    return acl["default_permission"]
