"""Who may do what, shown on live Zenoh sessions on 127.0.0.1 (docs/security.md).

* ``odvs-site`` creates a site authority, node certificates and the ACL, with safe file modes,
  and never overwrites an authority by accident.
* A peer without a certificate (plain TCP, TLS without a client certificate, a certificate from
  another CA) gets **no link** to a mutual-TLS peer, while a certified peer does (the control).
* Per role, denials **happen**: a mesh of honest nodes (each loading the site ACL, as deployed)
  and rogue sessions that hold a valid certificate of some role but load **no** ACL (a hostile peer
  controls its own egress). Each case sends the forbidden action from the rogue and the same action
  from the right role, waits for the allowed one to arrive, and then checks that the forbidden one
  did not. An ACL with an empty subject list is shown to enforce nothing, which is why
  ``check_acl`` refuses it.
* The generated ACL covers every key builder of ``protocol/keys.py`` with the writers the protocol
  table names (a model, ``acl_decision``, that the live cases above agree with).
* The whole system (world, bridge, two agents as processes) runs with mTLS + ACL and the robot is
  driven; a viewer-certified rogue cannot inject commands, an agent-certified one can (the limit).
"""
from __future__ import annotations

import dataclasses
import inspect
import math
import json
import os
import stat
import threading
import time
from pathlib import Path

import pytest
import zenoh

from protocol import keys
from protocol import messages as m
from security import acl as A
from security import authority as S
from security import cli as site_cli
from runtime.wait import WaitTimeout, wait_until
from runtime.session import SessionConfig, free_port, open_session, wait_for_peers, zenoh_config

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parent.parent
AGENTS = ("va1", "va2", "va3")
HONEST = ("va1", "va2", "va3", "bridge-r1", "world", "viewer", "operator")
ROGUES = {"rogue-viewer": "viewer", "rogue-va1": "va1", "rogue-va2": "va2"}  # session -> the certificate it holds
LINK_WAIT_S = 20.0  # bound for a link (or a declaration) that should come up (they take ~10-100 ms here)
NO_LINK_WAIT_S = 1.5  # how long a refused peer is watched for a link that must not appear
ARRIVE_S = 10.0  # bound for an allowed sample to arrive
AFTER_S = 0.3  # after the allowed one arrived, how much longer a forbidden one is waited for
REFUSED_WATCH_S = 2.0  # with no allowed one to wait for: how long a put that may be refused is watched
DECLARE_WAIT_S = 5.0  # how long a subscriber's declaration is waited for where an ACL may withhold it


# ------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def site_dir(site_authority) -> Path:
    """The shared site authority (conftest: agents va1-va3, robot r1, site "test", 127.0.0.1)."""
    return site_authority


def node_dir(site_dir: Path, name: str) -> str:
    return str(site_dir / S.NODES_DIR / name)


def _tls_session(site_dir: Path, name: str, listen=(), connect=(), acl: bool = True):
    return open_session(SessionConfig(listen=tuple(listen), connect=tuple(connect), tls_dir=node_dir(site_dir, name),
                                      acl="" if acl else "off"))


def _peers(session) -> int:
    return len(list(session.info.peers_zid()))


def _matched(entities, what: str, timeout_s: float = LINK_WAIT_S) -> None:
    """Until every publisher or querier in ``entities`` knows a matching subscriber or queryable:
    the declaration has reached its session, so what is then not delivered was refused, not early."""
    wait_until(lambda: all(e.matching_status.matching for e in entities), timeout_s, what, 0.005,
               detail=lambda: [str(e.key_expr) for e in entities if not e.matching_status.matching])


@pytest.fixture(scope="module")
def mesh(site_dir):
    """Every honest node of the site (ACL loaded) and three rogues (a valid certificate, no ACL),
    all linked to each other over mutual TLS: {name: session}."""
    sessions: dict = {}
    try:
        seed_port = free_port()
        seed = f"tls/127.0.0.1:{seed_port}"
        sessions["bridge-r1"] = _tls_session(site_dir, "bridge-r1", listen=[seed])
        for name in HONEST[:3] + HONEST[4:]:
            sessions[name] = _tls_session(site_dir, name, listen=[f"tls/127.0.0.1:{free_port()}"], connect=[seed])
        for name, cert in ROGUES.items():
            sessions[name] = _tls_session(site_dir, cert, listen=[f"tls/127.0.0.1:{free_port()}"], connect=[seed],
                                          acl=False)
        n = len(sessions) - 1
        wait_until(lambda: all(_peers(s) >= n for s in sessions.values()), 60.0, "every session linked to all others",
                   detail=lambda: {k: _peers(s) for k, s in sessions.items()})
        yield sessions
    finally:
        for s in sessions.values():
            s.close()


def _deliveries(mesh, receiver: str, key: str, sends: list[tuple[str, str]], allowed: set[str]) -> set[str]:
    """Subscribe ``receiver`` to ``key``; once every sender knows that subscriber, each (sender, key)
    of ``sends`` puts its sender's name, again every 0.1 s until every ``allowed`` sender arrived
    (bounded), then ``AFTER_S`` more. Returns who arrived."""
    got: set[str] = set()
    lock = threading.Lock()

    def on(sample):
        with lock:
            got.add(sample.payload.to_bytes().decode())
    sub = mesh[receiver].declare_subscriber(key, on)
    pubs = [(sender, mesh[sender].declare_publisher(k)) for sender, k in sends]
    try:
        _matched([p for _, p in pubs], f"{receiver}'s subscriber on {key} known to every sender")

        def arrived():
            with lock:
                return allowed <= got

        def put_all():
            for sender, pub in pubs:
                pub.put(sender.encode())
        # Every sender puts again on each round until the allowed ones arrived: a sender's matching
        # status may still rest on a subscriber an earlier test just undeclared (its undeclaration
        # and this declaration travel apart), and a put sent in that gap is lost. Forbidden senders
        # get the same number of chances, so what stays out was refused.
        put_all()
        wait_until(arrived, ARRIVE_S, f"{sorted(allowed)} arriving at {receiver}", step_s=0.1,
                   detail=lambda: sorted(got), on_tick=put_all)
        time.sleep(AFTER_S)  # the window in which a forbidden put would show up (the thing under test)
    finally:
        for _, pub in pubs:
            pub.undeclare()
        sub.undeclare()
    with lock:
        return set(got)


# -------------------------------------------------------------------------- the site authority
def test_init_writes_a_ca_node_certificates_the_acl_and_the_signing_key_with_safe_modes(site_dir):
    for name in (S.CA_KEY, S.SIGN_KEY):
        assert stat.S_IMODE(os.stat(site_dir / name).st_mode) == 0o600, name
    for name in HONEST:
        nd = site_dir / S.NODES_DIR / name
        assert stat.S_IMODE(os.stat(nd / S.NODE_KEY).st_mode) == 0o600
        assert {p.name for p in nd.iterdir()} == {S.NODE_KEY, S.NODE_CERT, S.NODE_CA, S.NODE_ACL, S.NODE_SIGN_PUB}
        info = S.describe_certificate((nd / S.NODE_CERT).read_bytes())
        assert info["cn"] == name and info["sans"] == ["IP:127.0.0.1"] and info["issuer"] == "odvs-site-ca-test"
    roles = {n["name"]: n["role"] for n in json.loads((site_dir / S.SITE_FILE).read_text())["nodes"]}
    assert roles == {"va1": "agent", "va2": "agent", "va3": "agent", "bridge-r1": "bridge", "world": "world",
                     "viewer": "viewer", "operator": "operator"}
    # the node certificate is signed by the site CA (the chain TLS will check)
    from cryptography import x509
    ca = x509.load_pem_x509_certificate((site_dir / S.CA_CERT).read_bytes())
    x509.load_pem_x509_certificate((site_dir / S.NODES_DIR / "va1" / S.NODE_CERT).read_bytes()) \
        .verify_directly_issued_by(ca)
    # the ACL file loads and is the generated one
    assert A.load_acl(site_dir / S.ACL_FILE) == A.acl_config(S.read_site(site_dir))


def test_init_never_overwrites_an_authority_without_force(tmp_path, capsys):
    d = tmp_path / "s"
    assert site_cli.main(["init", "--dir", str(d), "--agents", "va1", "--robots", "r1"]) == 0
    out = capsys.readouterr().out
    assert f"wrote {d / S.CA_KEY}" in out and "policy_signing.key" in out
    ca_before = (d / S.CA_CERT).read_bytes()
    assert site_cli.main(["init", "--dir", str(d), "--agents", "va1", "--robots", "r1"]) == 3
    err = capsys.readouterr().err
    assert "a site authority exists already" in err and "--force" in err
    assert (d / S.CA_CERT).read_bytes() == ca_before
    assert site_cli.main(["init", "--dir", str(d), "--agents", "va1", "--robots", "r1", "--force"]) == 0
    assert (d / S.CA_CERT).read_bytes() != ca_before


def test_issue_adds_a_node_and_regenerates_every_acl_copy(tmp_path, capsys):
    d = tmp_path / "s"
    assert site_cli.main(["init", "--dir", str(d), "--agents", "va1", "--robots", "r1"]) == 0
    assert A.acl_decision(A.load_acl(d / S.NODES_DIR / "va1" / S.NODE_ACL), "va9", "put", keys.detection("va9")) == "deny"
    assert site_cli.main(["issue", "va9", "--role", "agent", "--ip", "127.0.0.2", "--dns", "cam9.lab",
                          "--dir", str(d)]) == 0
    info = S.describe_certificate((d / S.NODES_DIR / "va9" / S.NODE_CERT).read_bytes())
    assert info["cn"] == "va9" and info["ou"] == "agent" and info["sans"] == ["IP:127.0.0.2", "DNS:cam9.lab"]
    assert S.read_site(d).node("va9").robot == "r1"  # the site's only robot, as init binds its agents
    for node in ("va1", "va9"):  # the older node's copy changed too
        acl = A.load_acl(d / S.NODES_DIR / node / S.NODE_ACL)
        assert A.acl_decision(acl, "va9", "put", keys.detection("va9")) == "allow"
    capsys.readouterr()
    assert site_cli.main(["issue", "va9", "--role", "agent", "--ip", "127.0.0.2", "--dir", str(d)]) == 3
    assert "already" in capsys.readouterr().err
    assert site_cli.main(["issue", "b2", "--role", "bridge", "--ip", "127.0.0.1", "--dir", str(d)]) == 3
    assert "a bridge needs the robot it owns" in capsys.readouterr().err
    assert site_cli.main(["issue", "x", "--role", "agent", "--ip", "not-an-ip", "--dir", str(d)]) == 3
    assert "is not an IP address" in capsys.readouterr().err
    assert site_cli.main(["issue", "x", "--role", "agent", "--ip", "127.0.0.1", "--dir", str(tmp_path / "no")]) == 3
    assert "odvs-site init" in capsys.readouterr().err


def test_session_config_refuses_plain_endpoints_with_tls_and_an_acl_without_tls(site_dir):
    with pytest.raises(ValueError, match="with TLS every endpoint is tls/"):
        SessionConfig(listen=("tcp/127.0.0.1:7447",), tls_dir=node_dir(site_dir, "va1"))
    with pytest.raises(ValueError, match="needs TLS"):
        SessionConfig(listen=("tcp/127.0.0.1:7447",), acl=str(site_dir / S.ACL_FILE))
    with pytest.raises(ValueError, match="tls_cert, zenoh.tls_key"):
        SessionConfig(tls_ca=str(site_dir / S.CA_CERT))
    with pytest.raises(S.SecurityError, match="no such file"):
        zenoh_config(SessionConfig(listen=("tls/127.0.0.1:7447",), tls_dir=str(site_dir / "nope")))
    sc = SessionConfig(listen=("tls/127.0.0.1:7447",), tls_dir=node_dir(site_dir, "va1"))
    assert sc.acl_path() == str(site_dir / S.NODES_DIR / "va1" / S.NODE_ACL)
    assert SessionConfig(listen=("tls/127.0.0.1:7447",), tls_dir=node_dir(site_dir, "va1"), acl="off").acl_path() is None
    assert SessionConfig().tls_files() is None  # plain TCP stays the default


def test_an_acl_that_would_enforce_nothing_is_refused(tmp_path, site_dir):
    acl = A.acl_config(S.read_site(site_dir))
    for broken in ({**acl, "subjects": []}, {**acl, "policies": []}, {**acl, "enabled": False}):
        with pytest.raises(S.SecurityError, match="enforc"):
            A.check_acl(broken)
    with pytest.raises(S.SecurityError, match="expected an access_control object"):
        A.check_acl([])
    p = tmp_path / "acl.json5"
    p.write_text(json.dumps({**acl, "subjects": []}))
    with pytest.raises(S.SecurityError, match="empty"):
        zenoh_config(SessionConfig(listen=("tls/127.0.0.1:1",), tls_dir=node_dir(site_dir, "va1"), acl=str(p)))


def test_every_process_kind_takes_the_tls_files_and_the_acl_from_its_config(site_dir, tmp_path):
    """The agent's [zenoh]/[security] sections, the bridge's [zenoh] table and the CLI flags all reach
    SessionConfig; a missing file is a configuration error naming it."""
    from agent.live_cli import client_session
    from agent.settings import load_agent_config
    from robot_bridge.cli import build_parser, bridge_settings_from_args
    nd = node_dir(site_dir, "va1")
    agent_toml = tmp_path / "agent.toml"
    agent_toml.write_text(f'[zenoh]\nlisten = ["tls/127.0.0.1:7447"]\ntls_dir = "{nd}"\n'
                          f'[security]\nrequire_signed_push = true\n')
    cfg = load_agent_config(agent_toml)
    assert cfg.zenoh.tls_files() == S.TlsFiles.in_dir(nd) and cfg.push_verifier() is not None
    bridge_toml = tmp_path / "bridge.toml"
    bnd = node_dir(site_dir, "bridge-r1")
    bridge_toml.write_text(f'[zenoh]\nlisten = ["tls/127.0.0.1:7447"]\ntls_dir = "{bnd}"\nacl = "off"\n')

    def bridge(*argv):
        return bridge_settings_from_args(build_parser().parse_args(["run", "--config", str(bridge_toml), *argv]))[0]
    sc = bridge().zenoh
    assert sc.tls_files() == S.TlsFiles.in_dir(bnd) and sc.acl_path() is None
    with pytest.raises(ValueError, match="no such file"):
        bridge("--tls-dir", str(tmp_path))
    from agent.cli import build_parser as agent_parser
    flags = ["status", "--connect", "tls/127.0.0.1:7447", "--tls-dir", nd]
    assert client_session(agent_parser().parse_args(flags)).acl_path() == str(Path(nd) / S.NODE_ACL)
    with pytest.raises(S.SecurityError, match="no such file"):
        client_session(agent_parser().parse_args([*flags, "--tls-key", str(tmp_path / "nokey.pem")]))


# --------------------------------------------------------------------------- who may connect
def test_a_peer_without_a_site_certificate_gets_no_link_while_a_certified_one_does(site_dir, tmp_path):
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    rogue = S.create_authority("rogue")  # another CA, issuing a certificate with a site node's name
    S.write_node(tmp_path, rogue, S.issue_node(rogue, S.SiteNode("va1", "agent", None, ("127.0.0.1",))))
    imp = tmp_path / S.NODES_DIR / "va1"
    got: list[bytes] = []
    with _tls_session(site_dir, "bridge-r1", listen=[ep]) as target:
        sub = target.declare_subscriber(keys.commands("r1"), lambda s: got.append(s.payload.to_bytes()))
        attempts = {
            "plain tcp": SessionConfig(connect=(f"tcp/127.0.0.1:{port}",)),
            "tls, no client certificate": SessionConfig(connect=(ep,), extra=(
                ("transport/link/tls", {"root_ca_certificate": str(site_dir / S.CA_CERT)}),)),
            "tls, certificate of another CA": SessionConfig(connect=(ep,), tls_ca=str(site_dir / S.CA_CERT),
                                                            tls_cert=str(imp / S.NODE_CERT), tls_key=str(imp / S.NODE_KEY),
                                                            acl="off"),
        }
        for what, sc in attempts.items():
            with open_session(sc) as s:
                linked = wait_for_peers(s, 1, NO_LINK_WAIT_S)
                s.put(keys.command("r1", "va1"), what.encode())
                time.sleep(0.1)  # the put of a peer with no link goes nowhere; it is given the chance anyway
            assert not linked, f"{what}: got a link to the mTLS peer"
        assert _peers(target) == 0 and got == []
        # the control: a certified agent links and its command arrives
        with _tls_session(site_dir, "va1", connect=[ep]) as ok:
            assert wait_for_peers(ok, 1, LINK_WAIT_S)
            pub = ok.declare_publisher(keys.command("r1", "va1"))
            _matched([pub], "the mTLS peer's command subscriber known to the certified agent")
            pub.put(b"va1")
            wait_until(lambda: got == [b"va1"], ARRIVE_S, "the certified agent's command", detail=lambda: got)
        sub.undeclare()


def test_a_server_certificate_must_name_the_address_dialled(site_dir, tmp_path):
    """``verify_name_on_connect``: a node whose certificate covers 127.0.0.2 only is refused when
    dialled at 127.0.0.1, and accepted at 127.0.0.2 (the SANs are part of the identity)."""
    auth = S.read_authority(site_dir)
    S.write_node(tmp_path, auth, S.issue_node(auth, S.SiteNode("bridge-r1", "bridge", "r1", ("127.0.0.2",))))
    srv_dir = tmp_path / S.NODES_DIR / "bridge-r1"
    for host, expect in (("127.0.0.1", False), ("127.0.0.2", True)):
        ep = f"tls/{host}:{free_port(host)}"
        srv = SessionConfig(listen=(ep,), tls_dir=str(srv_dir), acl="off")
        with open_session(srv), _tls_session(site_dir, "va1", connect=[ep], acl=False) as cli:
            assert wait_for_peers(cli, 1, LINK_WAIT_S if expect else NO_LINK_WAIT_S) is expect, host


def test_a_node_directory_missing_its_acl_or_signing_key_does_not_run_without_them(site_dir, tmp_path):
    """Security never switches itself off: a node directory copied without acl.json5 (or without
    policy_signing.pub) is a configuration error naming the file, not a node without access control
    (or an agent that adopts unsigned pushes); only "off" says so on purpose."""
    import shutil

    from agent.settings import AgentConfig, SecurityConfig
    from runtime.session import check_security_files

    nd = tmp_path / "va1"
    shutil.copytree(node_dir(site_dir, "va1"), nd)
    (nd / S.NODE_ACL).unlink()
    (nd / S.NODE_SIGN_PUB).unlink()
    sc = SessionConfig(connect=("tls/127.0.0.1:7447",), tls_dir=str(nd))
    with pytest.raises(S.SecurityError, match="acl.json5"):
        check_security_files(sc)
    check_security_files(SessionConfig(connect=("tls/127.0.0.1:7447",), tls_dir=str(nd), acl="off"))
    explicit = SessionConfig(connect=("tls/127.0.0.1:7447",), tls_ca=str(nd / S.NODE_CA),
                             tls_cert=str(nd / S.NODE_CERT), tls_key=str(nd / S.NODE_KEY))
    with pytest.raises(ValueError, match="zenoh.acl"):
        check_security_files(explicit)
    agent = AgentConfig(zenoh=SessionConfig(connect=("tls/127.0.0.1:7447",), tls_dir=str(nd), acl="off"))
    with pytest.raises(S.SecurityError, match="policy_signing.pub"):
        agent.push_verifier()
    off = AgentConfig(zenoh=agent.zenoh, security=SecurityConfig(site_public_key="off"))
    assert off.push_verifier() is None


# ------------------------------------------------------------------- who may do what (denials)
def test_only_agents_command_the_robot_each_on_its_own_key(mesh):
    got = _deliveries(mesh, "bridge-r1", keys.commands("r1"),
                      [("rogue-viewer", keys.command("r1", "va1")), ("rogue-va2", keys.command("r1", "va1")),
                       ("rogue-viewer", keys.command("r1", "va2")), ("va1", keys.command("r1", "va1"))], {"va1"})
    assert got == {"va1"}  # a viewer cannot command at all, and va2 cannot command as va1


def test_an_agent_bound_to_its_robot_cannot_command_or_claim_another(mesh):
    """The site has one robot, so every agent node names it (default_site): va1's certificate may
    command and claim r1 only, even from a session that loads no ACL itself."""
    got = _deliveries(mesh, "viewer", "odvs/robot/*/cmd/va1",
                      [("rogue-va1", keys.command("r2", "va1")), ("va1", keys.command("r1", "va1"))], {"va1"})
    assert got == {"va1"}
    # an honest queryable on both robots' lease-request keys: only the query for r1 reaches it
    replies: list = []
    got_q: set[str] = set()
    lock = threading.Lock()

    def on_query(q):
        with lock:
            got_q.add(str(q.key_expr))
        q.reply(str(q.key_expr), b"ok")
    qbl = mesh["bridge-r1"].declare_queryable("odvs/robot/*/lease/request/va1", on_query)
    queriers = [mesh["rogue-va1"].declare_querier(keys.lease_request(r, "va1")) for r in ("r2", "r1")]
    try:
        _matched(queriers, "the bridge's lease-request queryable known to the rogue")
        for r in ("r2", "r1"):
            replies += [rep for rep in mesh["rogue-va1"].get(keys.lease_request(r, "va1"), timeout=ARRIVE_S)
                        if rep.ok is not None]
    finally:
        for q in queriers:
            q.undeclare()
        qbl.undeclare()
    assert got_q == {keys.lease_request("r1", "va1")}, got_q
    assert len(replies) == 1


def test_an_agent_reports_goals_only_under_its_own_id(mesh):
    got = _deliveries(mesh, "viewer", keys.goal_statuses("r1"),
                      [("rogue-va2", keys.goal_status("r1", "va1")), ("rogue-viewer", keys.goal_status("r1", "va1")),
                       ("rogue-va2", keys.goal_status("r1", "operator")), ("va1", keys.goal_status("r1", "va1")),
                       ("operator", keys.goal_status("r1", "operator"))], {"va1", "operator"})
    assert got == {"va1", "operator"}


def test_site_agents_are_bound_to_a_robot_when_the_site_says_which():
    one = S.default_site("s", ["va1"], ["r1"])
    assert one.node("va1").robot == "r1"
    two = S.default_site("s", ["va1@r2", "va2", "va3@r1"], ["r1", "r2"])
    assert (two.node("va1").robot, two.node("va2").robot, two.node("va3").robot) == ("r2", None, "r1")
    acl = A.acl_config(two)
    for cn, robot, verdict in (("va1", "r2", "allow"), ("va1", "r1", "deny"), ("va2", "r1", "allow"),
                               ("va2", "r2", "allow"), ("va3", "r2", "deny")):
        assert A.acl_decision(acl, cn, "put", keys.command(robot, cn)) == verdict, (cn, robot)
        assert A.acl_decision(acl, cn, "query", keys.lease_request(robot, cn)) == verdict, (cn, robot)
    with pytest.raises(S.SecurityError, match="robot 'r9' is not one of the site's robots"):
        S.default_site("s", ["va1@r9"], ["r1"])
    with pytest.raises(S.SecurityError, match="only a bridge or an agent names a robot"):
        S.SiteNode("viewer", "viewer", "r1", ("127.0.0.1",))
    with pytest.raises(S.SecurityError, match="node va1: robot id"):
        S.SiteNode("va1", "agent", "r/1", ("127.0.0.1",))
    # the site file keeps the binding
    assert S.site_from_dict(two.to_dict()).node("va1").robot == "r2"


def test_only_the_operator_e_stops_and_sends_goals(mesh):
    assert _deliveries(mesh, "bridge-r1", keys.estop("r1"),
                       [("rogue-va1", keys.estop("r1")), ("rogue-viewer", keys.estop("r1")),
                        ("operator", keys.estop("r1"))], {"operator"}) == {"operator"}
    assert _deliveries(mesh, "va3", keys.goal("r1"),
                       [("rogue-viewer", keys.goal("r1")), ("rogue-va2", keys.goal("r1")),
                        ("operator", keys.goal("r1"))], {"operator"}) == {"operator"}


def test_only_the_bridge_publishes_lease_states(mesh):
    got = _deliveries(mesh, "va3", keys.lease("r1"),
                      [("rogue-va1", keys.lease("r1")), ("rogue-viewer", keys.lease("r1")),
                       ("bridge-r1", keys.lease("r1"))], {"bridge-r1"})
    assert got == {"bridge-r1"}


def test_an_agent_publishes_only_its_own_policy_record_and_only_the_operator_pushes(mesh):
    pushed = "odvs/policy/pushed-0123456789ab"
    got = _deliveries(mesh, "va3", keys.ALL_POLICIES,
                      [("rogue-va2", keys.policy("va1")), ("rogue-viewer", keys.policy("va1")),
                       ("rogue-va2", pushed), ("va1", keys.policy("va1"))], {"va1"})
    assert got == {"va1"}
    assert _deliveries(mesh, "va3", pushed, [("rogue-va1", pushed), ("operator", pushed)],
                       {"operator"}) == {"operator"}


def test_an_agent_publishes_detections_only_under_its_own_id(mesh):
    got = _deliveries(mesh, "va3", keys.ALL_DETECTIONS,
                      [("rogue-va2", keys.detection("va1")), ("rogue-viewer", keys.detection("va2")),
                       ("va1", keys.detection("va1"))], {"va1"})
    assert got == {"va1"}


def test_a_viewer_cannot_claim_a_lease_and_only_the_bridge_grants(mesh):
    def grant(query):
        with query:
            query.reply(query.key_expr, b"bridge-r1")

    def forged(query):
        with query:
            query.reply(query.key_expr, b"rogue-va2")
    askers = ("rogue-viewer", "rogue-va2", "va1")
    queriers = [mesh[who].declare_querier(keys.lease_request("r1", "va1")) for who in askers]
    qs = [mesh["bridge-r1"].declare_queryable(keys.lease_requests("r1"), grant)]
    try:
        # the bridge's queryable first, alone: once every asker knows a queryable, it knows the bridge's
        _matched(queriers, "the bridge's lease queryable known to every asker")
        for q in queriers:
            q.undeclare()
        qs.append(mesh["rogue-va2"].declare_queryable(keys.lease_requests("r1"), forged))

        def ask(who, as_agent="va1"):
            return sorted(r.ok.payload.to_bytes().decode() for r in
                          mesh[who].get(keys.lease_request("r1", as_agent), target=zenoh.QueryTarget.ALL,
                                        consolidation=zenoh.ConsolidationMode.NONE, timeout=1.0) if r.ok is not None)
        # the bridge drops the viewer's query (the two rogues load no ACL: they do talk to each other)
        assert "bridge-r1" not in ask("rogue-viewer")
        assert "bridge-r1" not in ask("rogue-va2")  # va2's certificate cannot ask in va1's name
        assert ask("va1") == ["bridge-r1"]  # an agent's claim is answered, by the bridge only
    finally:
        for q in qs:
            q.undeclare()


def _counter(got: dict[str, int], lock: threading.Lock):
    """counter(name): a sample callback that counts into got[name]."""
    def counter(name):
        def on(_):
            with lock:
                got[name] += 1
        return on
    return counter


def test_no_agent_may_subscribe_to_ground_truth(mesh):
    got: dict[str, int] = {"viewer": 0, "rogue-va1": 0}
    lock = threading.Lock()
    counter = _counter(got, lock)
    subs = [mesh[name].declare_subscriber(keys.sim_truth("r1"), counter(name)) for name in got]
    pub = mesh["world"].declare_publisher(keys.sim_truth("r1"))
    try:
        _matched([pub], "the viewer's truth subscriber known to the world")
        for _ in range(5):
            pub.put(b"truth")

        def counted():
            with lock:
                return got["viewer"] == 5
        wait_until(counted, ARRIVE_S, "5 truth samples at the viewer", detail=lambda: dict(got))
        time.sleep(AFTER_S)  # the window in which the agent's would show up (the thing under test)
    finally:
        pub.undeclare()
        for s in subs:
            s.undeclare()
    assert got == {"viewer": 5, "rogue-va1": 0}


RECONNECTS = 20  # reconnections of the rogue (the old ACL let 22 truth samples through in 30)
RECONNECT_WINDOW_S = 0.2  # how long each reconnected rogue listens while world and bridge publish


def test_ground_truth_and_wheel_commands_go_out_only_to_their_readers_even_to_a_rogue_reconnecting(site_dir):
    """The ACL's egress rules: an honest world sends ground truth only to viewers and operators,
    an honest bridge wheel commands only to the world. A rogue with an agent certificate (no ACL of
    its own) that reconnects in a loop, each time subscribing to both, receives none, while a viewer
    receives truth and the world receives wheel commands all along."""
    seed = [f"tls/127.0.0.1:{free_port()}"]
    world = _tls_session(site_dir, "world", listen=seed)
    sessions = [world]
    got = {"rogue truth": 0, "rogue cmd_vel": 0, "viewer truth": 0, "world cmd_vel": 0}
    lock = threading.Lock()
    count = _counter(got, lock)
    stop = threading.Event()
    try:
        bridge = _tls_session(site_dir, "bridge-r1", listen=[f"tls/127.0.0.1:{free_port()}"], connect=seed)
        viewer = _tls_session(site_dir, "viewer", listen=[f"tls/127.0.0.1:{free_port()}"], connect=seed)
        sessions += [bridge, viewer]
        subs = [viewer.declare_subscriber(keys.sim_truth("r1"), count("viewer truth")),
                world.declare_subscriber(keys.sim_cmd_vel("r1"), count("world cmd_vel"))]
        truth = world.declare_publisher(keys.sim_truth("r1"))
        cmd_vel = bridge.declare_publisher(keys.sim_cmd_vel("r1"))
        _matched([truth, cmd_vel], "the viewer's and the world's subscribers known to the publishers")

        def publish():  # as the world and the bridge do, every millisecond here
            for _ in range(600_000):  # bounded: at most 10 minutes at 1 kHz
                if stop.wait(0.001):
                    return
                truth.put(b"truth")
                cmd_vel.put(b"cmd_vel")
        pump = threading.Thread(target=publish, daemon=True)
        pump.start()
        for _ in range(RECONNECTS):
            with _tls_session(site_dir, "va1", listen=[f"tls/127.0.0.1:{free_port()}"], connect=seed,
                              acl=False) as rogue:
                rs = [rogue.declare_subscriber(keys.sim_truth("r1"), count("rogue truth")),
                      rogue.declare_subscriber(keys.sim_cmd_vel("r1"), count("rogue cmd_vel"))]
                wait_until(lambda: _peers(rogue) >= 3, LINK_WAIT_S, "the rogue linked to world, bridge and viewer")
                time.sleep(RECONNECT_WINDOW_S)  # the window in which a leaked sample would arrive (under test)
                for sub in rs:
                    sub.undeclare()
        stop.set()
        pump.join(timeout=5)
        for sub in subs:
            sub.undeclare()
    finally:
        stop.set()
        for sess in sessions:
            sess.close()
    print(f"\n{RECONNECTS} reconnections of a rogue agent certificate: {got}")
    assert got["viewer truth"] > 0 and got["world cmd_vel"] > 0, got  # the readers were served all along
    assert got["rogue truth"] == 0 and got["rogue cmd_vel"] == 0, got


def test_a_router_on_mutual_tls_forwards_for_the_site_and_enforces_its_acl_on_its_own_links(tmp_path):
    """A site with a router node (``odvs-site issue router --role router``): the zenohd
    configuration written into its node directory runs (here in a Python session in router mode:
    the same configuration parser as zenohd) on mutual TLS only; the world is a peer behind it, a
    viewer and a rogue with an agent certificate (no ACL of its own) are its clients. The nodes
    behind the router trust it to forward; the router applies the role rules to its own links: the
    viewer gets ground truth and the agent's own detection, the rogue gets no truth and its e-stop
    goes nowhere; a client without a certificate gets no session."""
    d = tmp_path / "site"
    assert site_cli.main(["init", "--dir", str(d), "--site", "test", "--agents", "va1", "--robots", "r1",
                          "--ip", "127.0.0.1", "--json"]) == 0
    assert site_cli.main(["issue", "router", "--role", "router", "--ip", "127.0.0.1", "--dir", str(d), "--json"]) == 0
    written = json.loads((d / S.NODES_DIR / "router" / S.ROUTER_CONFIG).read_text())
    acl = A.acl_config(S.read_site(d))
    assert written == A.router_config(acl) and written["access_control"] == acl
    ep = f"tls/127.0.0.1:{free_port()}"
    conf = A.router_config(acl, tls_path=d / S.NODES_DIR / "router", listen=[ep])
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    sessions = [router]
    got: dict[str, set[str]] = {"viewer": set(), "world": set(), "rogue": set()}
    lock = threading.Lock()

    def into(who):
        def on(sample):
            with lock:
                got[who].add(f"{sample.key_expr}={sample.payload.to_bytes().decode()}")
        return on
    try:
        def open_(name, mode="client", acl_on=True):
            sc = SessionConfig(mode=mode, connect=(ep,), tls_dir=str(d / S.NODES_DIR / name), acl="" if acl_on else "off",
                               listen=(f"tls/127.0.0.1:{free_port()}",) if mode == "peer" else ())
            sessions.append(open_session(sc))
            assert wait_for_peers(sessions[-1], 1, LINK_WAIT_S), f"{name} did not link to the router"
            return sessions[-1]
        world, viewer, rogue = open_("world", mode="peer"), open_("viewer"), open_("va1", acl_on=False)
        subs = [viewer.declare_subscriber("odvs/**", into("viewer")), world.declare_subscriber(keys.estop("r1"), into("world")),
                rogue.declare_subscriber(keys.sim_truth("r1"), into("rogue"))]
        truth = world.declare_publisher(keys.sim_truth("r1"))
        det = rogue.declare_publisher(keys.detection("va1"))
        estop = rogue.declare_publisher(keys.estop("r1"))
        _matched([truth, det, estop], "the subscribers known to every publisher through the router")
        for _ in range(3):
            truth.put(b"t")
            det.put(b"d")
            estop.put(b"e")

        def arrived():
            with lock:
                return {f"{keys.sim_truth('r1')}=t", f"{keys.detection('va1')}=d"} <= got["viewer"]
        wait_until(arrived, ARRIVE_S, "truth and va1's detection at the viewer, through the router",
                   detail=lambda: dict(got))
        time.sleep(AFTER_S)  # the window in which a forbidden one would show up (the thing under test)
        for sub in subs:
            sub.undeclare()
        with lock:
            assert got["rogue"] == set() and got["world"] == set(), got  # no truth to an agent; its e-stop dropped
            assert f"{keys.estop('r1')}=e" not in got["viewer"]
        with pytest.raises(RuntimeError, match="Unable to connect"):  # TLS only: no session on plain TCP
            open_session(SessionConfig(mode="client", connect=(f"tcp/{ep.split('/', 1)[1]}",))).close()
    finally:
        for sess in reversed(sessions):
            sess.close()


def test_presence_tokens_are_bound_to_their_node_and_a_leave_still_arrives(mesh):
    seen: set[str] = set()
    left: set[str] = set()
    lock = threading.Lock()

    def on(sample):
        with lock:
            (seen if sample.kind == zenoh.SampleKind.PUT else left).add(str(sample.key_expr))
    tokens = [mesh["rogue-viewer"].liveliness().declare_token(keys.alive_agent("va2")),
              mesh["rogue-va2"].liveliness().declare_token(keys.alive_bridge("r1")),
              mesh["va1"].liveliness().declare_token(keys.alive_agent("va1"))]
    sub = mesh["va3"].liveliness().declare_subscriber(keys.ALL_ALIVE, on, history=True)
    try:
        wait_until(lambda: keys.alive_agent("va1") in seen, ARRIVE_S, "va1's token at va3")
        time.sleep(AFTER_S)  # the window in which a forged token would show up (the thing under test)
        with lock:
            assert seen == {keys.alive_agent("va1")}
        tokens.pop().undeclare()  # the leave the bridge revokes a lease on (holder_left) gets through
        wait_until(lambda: keys.alive_agent("va1") in left, ARRIVE_S, "va1's leave at va3")
    finally:
        sub.undeclare()
        for t in tokens:
            t.undeclare()


def _put_arrives(site_dir, acl: dict, sender: str) -> bool:
    """Does ``sender``'s put on the command key reach a session that loads ``acl`` as it is?"""
    ep = f"tls/127.0.0.1:{free_port()}"
    got: list[bytes] = []
    target_sc = SessionConfig(listen=(ep,), tls_dir=node_dir(site_dir, "bridge-r1"), acl="off",
                              extra=(("access_control", acl),))
    with open_session(target_sc) as target, _tls_session(site_dir, sender, connect=[ep], acl=False) as peer:
        sub = target.declare_subscriber(keys.commands("r1"), lambda s: got.append(s.payload.to_bytes()))
        assert wait_for_peers(peer, 1, LINK_WAIT_S)
        pub = peer.declare_publisher(keys.command("r1", sender if sender.startswith("va") else "va1"))
        try:  # an ACL that denies everything also withholds the subscriber's declaration: then no match
            _matched([pub], "the target's command subscriber known to the sender", DECLARE_WAIT_S)
        except WaitTimeout:
            pass
        pub.put(sender.encode())
        try:
            wait_until(lambda: got, REFUSED_WATCH_S, f"{sender}'s command at the target")
        except WaitTimeout:
            pass  # refused (the caller says whether it should have been)
        pub.undeclare()
        sub.undeclare()
    return bool(got)


def test_an_acl_with_an_empty_subject_list_applies_none_of_its_rules(site_dir):
    """Why ``check_acl`` refuses such an ACL: Zenoh opens with it, logs a warning and applies only
    ``default_permission``. Under "allow" a deny rule is then silently inert; under "deny" every
    allow rule is, and the site's own traffic is cut."""
    deny_viewer = {"id": "no-viewer-commands", "messages": ["put"], "flows": ["ingress"], "permission": "deny",
                   "key_exprs": [keys.commands("r1")]}
    with_subject = {"enabled": True, "default_permission": "allow", "rules": [deny_viewer],
                    "subjects": [{"id": "viewers", "cert_common_names": ["viewer"]}],
                    "policies": [{"id": "p", "rules": ["no-viewer-commands"], "subjects": ["viewers"]}]}
    assert not _put_arrives(site_dir, with_subject, "viewer")  # the rule works with a subject ...
    assert _put_arrives(site_dir, {**with_subject, "subjects": [], "policies": []}, "viewer")  # ... and not without
    site_acl = A.acl_config(S.read_site(site_dir))
    assert _put_arrives(site_dir, site_acl, "va1")  # the site ACL lets an agent command ...
    assert not _put_arrives(site_dir, {**site_acl, "subjects": [], "policies": []}, "va1")  # ... not without subjects


# ------------------------------------------------------------------- coverage of protocol/keys.py
# Who may write each key (put, token, queryable/reply or query), from the table in protocol/README.md.
def _expected_writers(site: S.SiteDescription) -> list[tuple[str, str, set[str]]]:
    agents = {n.name for n in site.of_role("agent")}
    op = {n.name for n in site.of_role("operator")}
    world = {n.name for n in site.of_role("world")}
    bridge = {n.name for n in site.of_role("bridge")}
    a, r = "va1", "r1"
    return [
        ("alive_agent", "liveliness_token", keys.alive_agent(a), {a}),
        ("alive_bridge", "liveliness_token", keys.alive_bridge(r), bridge),
        ("ALIVE_SIM", "liveliness_token", keys.ALIVE_SIM, world),
        ("frame", "put", keys.frame("va2"), world),
        ("detection", "put", keys.detection(a), {a}),
        ("gates", "put", keys.gates(a), {a}),
        ("status", "put", keys.status(a), {a}),
        ("lease_request", "query", keys.lease_request(r, a), {a}),
        ("lease_requests", "declare_queryable", keys.lease_requests(r), bridge),
        ("lease_request", "reply", keys.lease_request(r, a), bridge),
        ("lease", "put", keys.lease(r), bridge),
        ("command", "put", keys.command(r, a), {a}),
        ("commands", "declare_subscriber", keys.commands(r), bridge | {n.name for n in site.nodes
                                                                      if n.role in ("viewer", "operator")}),
        ("forwarded", "put", keys.forwarded(r), bridge),
        ("estop", "put", keys.estop(r), op),
        ("goal", "put", keys.goal(r), op),
        ("goal_status", "put", keys.goal_status(r, a), {a}),
        ("goal_status", "put", keys.goal_status(r, "operator"), op),
        ("goal_statuses", "declare_subscriber", keys.goal_statuses(r), agents | {n.name for n in site.nodes
                                                                                if n.role in ("viewer", "operator")}),
        ("sim_cmd_vel", "put", keys.sim_cmd_vel(r), bridge),
        ("sim_truth", "put", keys.sim_truth(r), world),
        ("sim_truth", "declare_subscriber", keys.sim_truth(r), {n.name for n in site.nodes if n.role != "agent"}
         - bridge - world),
        ("sim_control", "put", keys.sim_control(r), op),
        ("policy", "put", keys.policy(a), {a}),
        ("pushed_origin", "put", keys.policy(keys.pushed_origin("sha256:" + "ab" * 32)), op),
        ("ALL_POLICIES", "reply", keys.policy(a), agents),
    ]


def test_the_acl_names_the_writers_of_every_key_of_protocol_keys(site_dir):
    site = S.read_site(site_dir)
    acl = A.acl_config(site)
    table = _expected_writers(site)
    builders = {name for name, f in inspect.getmembers(keys, inspect.isfunction)
                if f.__module__ == keys.__name__ and name not in ("check_id", "agent_of_alive_key", "agent_of_key",
                                                                  "origin_of_policy_key", "of_command_key",
                                                                  "of_lease_request_key", "of_goal_status_key") and not name.startswith("_")}
    constants = {name for name in dir(keys) if name.isupper() and isinstance(getattr(keys, name), str)
                 and getattr(keys, name).startswith(keys.ROOT + "/") and "*" not in getattr(keys, name)}
    assert builders | constants <= {row[0] for row in table}, "a key of protocol/keys.py has no ACL expectation"
    names = [n.name for n in site.nodes] + ["stranger"]
    for what, message, key, writers in table:
        allowed = {cn for cn in names if A.acl_decision(acl, cn, message, key) == "allow"}
        assert allowed == writers, f"{what}: {message} on {key}: allowed {sorted(allowed)}, expected {sorted(writers)}"
    # and every message type from a CN the site does not know is denied everywhere (default deny)
    for message in S.ACL_MESSAGES:
        assert A.acl_decision(acl, "stranger", message, keys.command("r1", "va1")) == "deny"
        assert A.acl_decision(acl, "stranger", message, keys.command("r1", "va1"), flow="egress") == "allow"
    # egress: every put goes out to everyone, except ground truth (viewers and operators) and wheel
    # commands (the world)
    readers = {"sim_truth": {n.name for n in site.nodes if n.role in ("viewer", "operator")},
               "sim_cmd_vel": {n.name for n in site.nodes if n.role == "world"}}
    for what, message, key, _ in table:
        if message != "put":
            continue
        to = {cn for cn in names if A.acl_decision(acl, cn, "put", key, flow="egress") == "allow"}
        assert to == readers.get(what, set(names)), f"{what}: a put on {key} goes out to {sorted(to)}"
    for message in set(S.ACL_MESSAGES) - {"put"}:  # declarations, queries, replies, tokens: to everyone
        assert A.acl_decision(acl, "va1", message, keys.sim_truth("r1"), flow="egress") == "allow", message


def test_every_node_trusts_a_router_to_forward_and_sends_it_the_private_puts():
    site = S.default_site("s", ["va1"], ["r1"]).with_node(S.SiteNode("router", "router", None, ("127.0.0.1",)))
    acl = A.acl_config(site)
    for message in S.ACL_MESSAGES:
        for key in (keys.command("r1", "va1"), keys.estop("r1"), keys.sim_truth("r1"), keys.policy("va1")):
            want = "deny" if message == "delete" else "allow"
            assert A.acl_decision(acl, "router", message, key) == want, (message, key)
    assert A.acl_decision(acl, "router", "put", "elsewhere/x") == "deny"  # only the site's key space
    for key in (keys.sim_truth("r1"), keys.sim_cmd_vel("r1")):
        assert A.acl_decision(acl, "router", "put", key, flow="egress") == "allow"
    with pytest.raises(S.SecurityError, match="uses tls/HOST:PORT"):
        A.router_config(acl, listen=["tcp/0.0.0.0:7447"])


# ------------------------------------------------------------------------------ the whole system
SYSTEM_WORLD = ROOT / "tests" / "data" / "world_two.toml"
SYSTEM_POLICY = ROOT / "docs" / "first_agent_best.npz"
SYSTEM_SCALE = 4.0
SYSTEM_PLACE = (2.75, 0.0, 0.5)  # seen by both va1 and va2 (tests/test_system_control.py)
INJECT_SEQ = 10**12  # far above any real sequence number: an injected command is recognisable


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_system_runs_on_mtls_with_the_acl_and_only_the_holder_commands(site_dir, make_site):
    """World, bridge and two agents as processes, every link mutual TLS with the site ACL (the
    operator's session is the ``operator`` node)."""
    site = make_site(tls_site=site_dir, time_scale=SYSTEM_SCALE)
    site.start_world(SYSTEM_WORLD)
    site.start_bridge()
    site.wait_up(timeout_s=60)
    site.place_and_wait(*SYSTEM_PLACE)
    for i, va in enumerate(("va1", "va2")):
        site.start_agent(va, policy=SYSTEM_POLICY, seed=i + 1)
    site.wait(lambda o: sum(1 for f in o.forwarded if f.agent in ("va1", "va2")) > 20, 90,
              "an agent driving the robot over mTLS")
    with site.obs.lock:
        start = site.obs.truth[-1]
        holder = site.obs.leases[-1][1].holder
    assert holder in ("va1", "va2")
    site.wait(lambda o: math.hypot(o.truth[-1].x - start.x, o.truth[-1].y - start.y) > 0.02, 60, "the robot moving")

    def inject(cert: str, seq0: int, on_own_key: bool = False) -> tuple[int, int]:
        """Commands under the holder's id and epoch from a rogue with ``cert`` (no ACL of its own),
        on the holder's command key (or on ``cert``'s own): (sent, accepted by the bridge). The
        agents may hand the robot over meanwhile: while ``cert`` itself holds the lease its
        command would be legitimate, so none is sent then."""
        sent = 0
        with _tls_session(site_dir, cert, connect=[site.seed], acl=False) as rogue:
            assert wait_for_peers(rogue, 1, LINK_WAIT_S)
            # the bridge's command subscriber (the only one) known to the rogue: gossip linked it
            probe = rogue.declare_publisher(keys.command("r1", cert))
            _matched([probe], "the bridge's command subscriber known to the rogue")
            probe.undeclare()
            for k in range(10):
                with site.obs.lock:
                    ls = site.obs.leases[-1][1]
                if ls.holder == cert:
                    time.sleep(0.05)  # pacing: while cert itself holds, its command would be legitimate
                    continue
                cmd = m.Command(robot="r1", agent=ls.holder or holder, epoch=max(ls.epoch, 1), seq=seq0 + k,
                                v=0.0, w=0.0, t_wall=time.time(), rx_wall=time.time())
                rogue.put(keys.command("r1", cert if on_own_key else cmd.agent), m.encode(cmd))
                sent += 1
                time.sleep(0.05)  # pacing: one command per control tick, as an agent sends them
            time.sleep(0.5)  # the window in which an accepted injection would be forwarded (under test)
        with site.obs.lock:
            return sent, sum(1 for f in site.obs.forwarded if seq0 <= f.seq < seq0 + 10)

    def other_agent() -> str:  # the agent that does not hold the robot now
        with site.obs.lock:
            return "va2" if site.obs.leases[-1][1].holder == "va1" else "va1"
    results = {"viewer": inject("viewer", INJECT_SEQ),  # a viewer certificate: dropped by the bridge's ACL
               # another agent's certificate on the holder's key: dropped by the ACL (the key names the agent)
               "other on the holder's key": inject(other_agent(), 2 * INJECT_SEQ),
               # ... and on its own key, in the holder's name: dropped by the bridge (key and payload differ)
               "other on its own key": inject(other_agent(), 3 * INJECT_SEQ, on_own_key=True)}
    assert all(sent >= 5 and accepted == 0 for sent, accepted in results.values()), results
    print("injected commands (sent, accepted):", results)
    with site.obs.lock:
        assert site.obs.bad == 0


@pytest.mark.timeout(300)
def test_a_certified_rogues_failed_does_not_end_a_goal_only_an_operator_does(site_dir, make_site):
    """Two agents on mutual TLS with the ACL, a goal in va2's image. A rogue holding va3's
    certificate (which the ACL lets report goal statuses under va3) and no liveliness token, so
    that it looks like no agent, reports the goal failed: both agents refuse it (the site's operator
    nodes come from the ACL) and keep the goal; the operator's cancel then ends it."""
    site = make_site(tls_site=site_dir, time_scale=SYSTEM_SCALE)
    for i, va in enumerate(("va1", "va2")):
        site.start_agent(va, policy=SYSTEM_POLICY, extra=["--no-practice"], seed=i + 1)
    site.wait(lambda o: all(a in o.status and o.status[a].peers == 1 for a in ("va1", "va2")), 90, "two agents")
    site.send_goal("g-op", "va2", 300.0, 250.0)
    site.wait(lambda o: all(o.status[a].goal_id == "g-op" for a in ("va1", "va2")), 30, "the goal at both agents")
    base = {a: site.status(a).rejected for a in ("va1", "va2")}
    with _tls_session(site_dir, "va3", connect=[site.seed], acl=False) as rogue:
        # peers do not forward: the rogue needs its own links to both agents (gossip makes them)
        assert wait_for_peers(rogue, 3, LINK_WAIT_S), "the rogue linked to the operator and both agents"
        pub = rogue.declare_publisher(keys.goal_status("r1", "va3"))
        _matched([pub], "goal-status subscribers known to the rogue")
        pub.put(m.encode(m.GoalStatus(robot="r1", goal_id="g-op", agent="va3", state="failed", next_agent=None,
                                      t_wall=time.time(), detail="rogue")))
        site.wait(lambda o: all(o.status[a].rejected > base[a] for a in ("va1", "va2")), 30,
                  "both agents counting the rogue's status",
                  detail=lambda: {a: (base[a], site.status(a).rejected) for a in ("va1", "va2")})
    sent = time.time()
    site.wait(lambda o: all(o.status[a].t_wall > sent + 1.0 for a in ("va1", "va2")), 30, "reports after it")
    assert all(site.status(a).goal_id == "g-op" for a in ("va1", "va2")), "a rogue's 'failed' ended the goal"
    site.cancel_goal("g-op")  # the harness's session is the site's operator node
    site.wait(lambda o: all(o.status[a].goal_id is None for a in ("va1", "va2")), 30, "the operator's cancel")


# --------------------------------------------------------------------------- what it costs (bench)
@dataclasses.dataclass(frozen=True)
class BenchConfig:
    links: int = 10  # link set-ups timed per mode
    messages: int = 1000  # puts timed per mode
    gap_s: float = 0.0005  # between puts (no flood: latency, not throughput)
    payload: int = 64  # bytes per put (a command is ~120)


@pytest.mark.skipif(os.environ.get("ODVS_LONG") != "1", reason="benchmark: set ODVS_LONG=1 to run it")
def test_bench_link_setup_and_latency_of_tcp_mtls_and_mtls_with_acl(site_dir):
    """Prints link set-up time and one-way put latency (p50, p99) for plain TCP, mutual TLS, and
    mutual TLS with the site ACL on both ends. Asserts only that everything arrived."""
    import statistics
    cfg = BenchConfig()

    def pair(mode: str, port: int):
        if mode == "tcp":
            return (SessionConfig(listen=(f"tcp/127.0.0.1:{port}",)), SessionConfig(connect=(f"tcp/127.0.0.1:{port}",)))
        ep = f"tls/127.0.0.1:{port}"
        acl = "" if mode == "mtls+acl" else "off"
        return (SessionConfig(listen=(ep,), tls_dir=node_dir(site_dir, "bridge-r1"), acl=acl),
                SessionConfig(connect=(ep,), tls_dir=node_dir(site_dir, "va1"), acl=acl))
    rows = {}
    for mode in ("tcp", "mtls", "mtls+acl"):
        setups = []
        for _ in range(cfg.links):
            srv, cli = pair(mode, free_port())
            with open_session(srv):
                t0 = time.perf_counter()
                with open_session(cli) as c:
                    assert wait_for_peers(c, 1, LINK_WAIT_S)
                    setups.append(time.perf_counter() - t0)
        srv, cli = pair(mode, free_port())
        lat: list[float] = []
        with open_session(srv) as s, open_session(cli) as c:
            assert wait_for_peers(c, 1, LINK_WAIT_S)
            sub = s.declare_subscriber(keys.commands("r1"), lambda x: lat.append(
                time.perf_counter() - float(x.payload.to_bytes()[:24].decode())))
            pub = c.declare_publisher(keys.command("r1", "va1"))
            _matched([pub], f"{mode}: the subscriber known to the sender")
            for _ in range(cfg.messages):
                pub.put(f"{time.perf_counter():<24.9f}".encode().ljust(cfg.payload, b" "))
                time.sleep(cfg.gap_s)  # pacing (latency, not throughput)
            wait_until(lambda: len(lat) >= cfg.messages, ARRIVE_S, f"{mode}: every message")
            pub.undeclare()
            sub.undeclare()
        assert len(lat) == cfg.messages, f"{mode}: {len(lat)} of {cfg.messages} arrived"
        lat.sort()
        rows[mode] = (statistics.median(setups), lat[len(lat) // 2], lat[int(len(lat) * 0.99)])
    print(f"\n{'mode':<10} {'link set-up p50':>16} {'latency p50':>12} {'latency p99':>12}")
    for mode, (setup, p50, p99) in rows.items():
        print(f"{mode:<10} {setup * 1e3:>13.1f} ms {p50 * 1e3:>9.3f} ms {p99 * 1e3:>9.3f} ms")
