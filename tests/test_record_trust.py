"""What one certified agent cannot do to the fleet's shared knowledge, without Zenoh: records signed
by their origin (a record in another agent's name, re-versioned or relayed, is refused), joiners that
probe the candidates on their own camera instead of believing what a record claims, and signed
pushes that cannot be replayed once superseded."""
from __future__ import annotations

import datetime as dt

import msgpack
import numpy as np
import pytest

import security.authority as S
from agent.policy_file import load_policy
from agent.policy_keeper import PolicyKeeper
from agent.probe import probe
from agent.policy_store import PolicyStore, candidate_order
from agent.settings import AgentConfig
from protocol import keys
from protocol.policy_record import (
    BadSignatureError,
    UnsignedRecordError,
    decode_sealed_record,
    encode_record,
    make_record,
)
from security.origin import OriginSigner, OriginVerifier

POLICY = "docs/first_agent_best.npz"  # a trained table of the paper's layout (94% in its file)


@pytest.fixture(scope="module")
def site():
    auth = S.create_authority("trust")
    creds = {name: S.issue_node(auth, S.SiteNode(name, role, ips=("127.0.0.1",)))
             for name, role in (("va1", "agent"), ("va2", "agent"), ("viewer", "viewer"))}
    return auth, {n: OriginSigner(c.key_pem, c.cert_pem) for n, c in creds.items()}


def _rec(agent: str, version: int = 1, seed: int = 0, **kw):
    q = np.random.default_rng(seed).normal(size=(6, 3))
    return make_record(q, "test-layout", agent=agent, version=version, preset="paper", **kw)


def _signed(signers, by: str, rec) -> bytes:
    return encode_record(rec, origin_signature=signers[by].sign(rec))


# ----------------------------------------------------------------------------- origin signatures
def test_an_agents_record_is_stored_only_with_its_own_origins_signature_whoever_relays_it(site):
    auth, signers = site
    store = PolicyStore("test-layout", origin_verifier=OriginVerifier(auth.ca_cert_pem))
    genuine = _rec("va1", 3)
    ok, why = store.offer("va1", _signed(signers, "va1", genuine))  # as a reply relayed by anyone: still va1's
    assert ok, why
    assert decode_sealed_record(store.get("va1").wire)[2] is not None  # re-served with its proof
    # va2's certificate cannot make, re-version or relay-forge a record in va1's name
    inflated = _rec("va1", 10**9, seed=1, success=1.0, success_tests=10**6)
    for wire, err in ((_signed(signers, "va2", inflated), "is signed by agent va2"),
                      (encode_record(inflated), "carries no origin signature"),
                      (_signed(signers, "viewer", inflated), "not an agent's")):
        ok, why = store.offer("va1", wire)
        assert not ok and err in why, why
    assert store.get("va1").record.policy_id == genuine.policy_id and store.refused == store.refused_signature == 3
    # a signature moved onto another table does not verify; a certificate of another CA is refused
    msg = msgpack.unpackb(encode_record(inflated), raw=False)
    msg["origin_signature"] = msgpack.unpackb(_signed(signers, "va1", genuine), raw=False)["origin_signature"]
    ok, why = store.offer("va1", msgpack.packb(msg, use_bin_type=True))
    assert not ok and "does not verify" in why
    rogue_ca = S.create_authority("trust")  # the same site name, another key
    c = S.issue_node(rogue_ca, S.SiteNode("va1", "agent", ips=("127.0.0.1",)))
    ok, why = store.offer("va1", _signed({"x": OriginSigner(c.key_pem, c.cert_pem)}, "x", _rec("va1", 4)))
    assert not ok and "not issued by this site's CA" in why
    assert store.get("va1").record.version == 3


def test_an_expired_certificate_does_not_sign_and_a_plain_site_keeps_working(site):
    auth, signers = site
    old = S.issue_node(auth, S.SiteNode("va1", "agent", ips=("127.0.0.1",)), S.AuthorityConfig(node_days=1),
                       now=dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=3))
    rec = _rec("va1")
    v = OriginVerifier(auth.ca_cert_pem)
    with pytest.raises(BadSignatureError, match="not valid now"):
        v.check("va1", rec, OriginSigner(old.key_pem, old.cert_pem).sign(rec))
    with pytest.raises(UnsignedRecordError):
        v.check("va1", rec, None)
    OriginVerifier(auth.ca_cert_pem, required=False).check("va1", rec, None)  # verify-only: unsigned passes
    v.check(keys.pushed_origin(rec.policy_id), rec, None)  # a push is the push verifier's
    plain = PolicyStore("test-layout")  # a site without security: records need no signature
    assert plain.offer("va1", encode_record(rec))[0]


def test_an_agent_with_a_node_directory_signs_what_it_publishes(site, tmp_path):
    auth, _ = site
    nd = tmp_path / "nodes" / "va1"
    S.write_node(tmp_path, auth, S.issue_node(auth, S.SiteNode("va1", "agent", ips=("127.0.0.1",))))
    from runtime.session import SessionConfig
    cfg = AgentConfig(id="va1", state_dir=str(tmp_path / "state"), policy=POLICY, zenoh=SessionConfig(tls_dir=str(nd)))
    k = PolicyKeeper(cfg, lambda *a: None, lambda *a: None)
    k.start(None)
    sent = []

    class Pub:
        def put(self, data):
            sent.append(bytes(data))
    import threading
    stop = threading.Event()
    stop.set()
    k.saver_loop(Pub(), stop)
    rec, _, osig = decode_sealed_record(sent[-1])
    assert osig is not None and rec.agent == "va1"
    OriginVerifier(auth.ca_cert_pem).check("va1", rec, osig)
    assert k.store.origin_verifier is not None  # and it checks its peers' records the same way


# ----------------------------------------------------------------------------- joiners probe
class Peers:
    """A session whose record query returns these (origin, wire) replies."""

    def __init__(self, records):
        import zenoh

        class Payload:
            def __init__(self, b):
                self.b = b

            def __len__(self):
                return len(self.b)

            def to_bytes(self):
                return self.b
        self.replies = [type("R", (), {"ok": type("S", (), {"key_expr": zenoh.KeyExpr(keys.policy(o)),
                                                              "payload": Payload(w)})()})() for o, w in records]

    def get(self, *args, **kwargs):
        return list(self.replies)


def _joiner(tmp_path, **kw):
    events, warned = [], []
    cfg = AgentConfig(id="va3", state_dir=str(tmp_path / "state"), adopt_wait_wall_s=0.05, **kw)
    return PolicyKeeper(cfg, lambda kind, line: warned.append(line), events.append), events, warned


def test_a_joiner_adopts_what_probes_best_on_its_own_camera_not_what_claims_best(tmp_path):
    good = load_policy(POLICY)
    bad_q = -np.abs(np.random.default_rng(7).normal(size=good.q.shape))  # a table that drives nowhere useful
    honest = make_record(good.q, good.layout, agent="va1", success=0.5, success_tests=100, preset="paper")
    rogue = make_record(bad_q, good.layout, agent="va2", success=1.0, success_tests=10**6, episodes=10**6,
                        preset="paper")
    found = [("va2", encode_record(rogue)), ("va1", encode_record(honest))]
    assert candidate_order(found, "best")[0][0] == "va2"  # the claims put the rogue first ...
    k, events, _ = _joiner(tmp_path)
    try:
        k.prepare()  # as the agent process does before its session opens: the probe child starts
        assert k.prober is not None and k.prober.proc.poll() is None
        k.start(Peers(found))
    finally:
        k.close()
    assert k.origin == "va1" and k.record.parent == honest.policy_id  # ... the probes do not
    assert k.probes["va1"] > 0.5 > k.probes["va2"] and k.probes["va2"] <= k.probes["zero"] + 0.1
    assert any("adopted va1's policy" in e and "probes here: va2 0%, va1 " in e for e in events)
    assert k.prober is None  # joined: the child is gone
    # the old rule, ranking on the claims (probes off), takes the rogue's table
    k0, _, _ = _joiner(tmp_path / "claims", adopt_probe_tests=0)
    k0.start(Peers(found))
    assert k0.origin == "va2" and k0.prober is None


def test_a_joiner_whose_only_candidates_are_worse_than_zero_starts_from_zero(tmp_path):
    good = load_policy(POLICY)
    bad_q = -np.abs(np.random.default_rng(8).normal(size=good.q.shape))
    rogue = make_record(bad_q, good.layout, agent="va2", success=1.0, success_tests=10**6, preset="paper")
    k, _, warned = _joiner(tmp_path)
    try:
        k.start(Peers([("va2", encode_record(rogue))]))  # no prepare(): the join starts the child itself
    finally:
        k.close()
    assert probe(bad_q, k.lcfg, 50) <= probe(np.zeros_like(bad_q), k.lcfg, 50)
    assert k.origin == "zero" and any("no record beats zero knowledge" in w for w in warned)


def test_a_joiner_that_cannot_probe_adopts_nothing_and_says_why(tmp_path, monkeypatch):
    from agent import prober
    good = load_policy(POLICY)
    rec = make_record(good.q, good.layout, agent="va1", success=1.0, success_tests=100, preset="paper")
    monkeypatch.setattr(prober.sys, "executable", "/bin/false")  # a child that exits at once
    k, _, warned = _joiner(tmp_path, adopt_probe_timeout_wall_s=10.0)
    try:
        k.start(Peers([("va1", encode_record(rec))]))
    finally:
        k.close()
    assert k.origin == "zero" and any("could not probe the candidates (the probe process exited" in w
                                      for w in warned), warned


# ----------------------------------------------------------------------------- pushes
def test_a_newer_signed_push_supersedes_the_older_which_is_dropped_and_refused_when_replayed(site):
    auth, _ = site
    store = PolicyStore("test-layout", verifier=S.PushVerifier([auth.sign_pub_pem]))
    a, b = _rec(None, seed=2), _rec(None, seed=3)
    oa, ob = keys.pushed_origin(a.policy_id), keys.pushed_origin(b.policy_id)
    wa = encode_record(a, S.sign_policy(auth.sign_key_pem, a, signed_at_ms=1_000))
    wb = encode_record(b, S.sign_policy(auth.sign_key_pem, b, signed_at_ms=2_000))
    assert store.offer(oa, wa)[0] and store.offer(ob, wb)[0]
    assert set(store.held()) == {ob}  # the older push is no longer held, hence no longer re-served
    ok, why = store.offer(oa, wa)  # a rogue replays it
    assert not ok and "older than the push held" in why and store.superseded == 1
    assert store.choose("best").origin == ob
    # the operator pushes the first one again: a new signing time makes it the newest
    wa2 = encode_record(a, S.sign_policy(auth.sign_key_pem, a, signed_at_ms=3_000))
    assert store.offer(oa, wa2)[0] and set(store.held()) == {oa}
    # a joiner verifies the newest signed push first, whatever the records' creation times
    order = candidate_order([(oa, wa), (ob, wb)], "best")
    assert [o for o, _ in order] == [ob, oa]
    # the signing time is signed: changing it breaks the signature
    msg = msgpack.unpackb(wa, raw=False)
    msg["signature"]["signed_at_ms"] = 9_000
    fresh = PolicyStore("test-layout", verifier=S.PushVerifier([auth.sign_pub_pem]))
    ok, why = fresh.offer(oa, msgpack.packb(msg, use_bin_type=True))
    assert not ok and "does not verify" in why


# ----------------------------------------------------------------------------- a live secured site
STATUS_WAIT_S = 60.0  # bound for an agent process to report (start, numba cache load) or to adopt


def _paper_table(seed: int) -> np.ndarray:
    from agent.config import preset
    lc = preset("paper")
    return -np.abs(np.random.default_rng(seed).normal(size=(lc.state.n_states, lc.actions.n)))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_certified_rogue_cannot_poison_a_joiner_relay_a_forgery_or_replay_a_push(site_authority, tmp_path,
                                                                                    make_site):
    """Agent processes on mutual TLS with the site ACL (no world: joining needs none). A rogue holding
    va2's genuine certificate is the joiner's only seed and answers its record query with: its own
    record, signed by itself, claiming 100% over 10^6 tests on a useless table; a va1 record of
    version 10^9 signed with va2's key; the same unsigned; later, an old signed push that a newer
    one superseded. The joiner adopts none of them; the operator's `policy list` names the forgeries."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from runtime.session import SessionConfig, free_port, open_session, wait_for_peers

    root = Path(__file__).resolve().parent.parent
    good = load_policy(POLICY)
    site = make_site(tls_site=site_authority)
    conf = tmp_path / "agent.toml"
    conf.write_text("[agent]\nadopt_wait_wall_s = 8.0\n")  # a joiner asks until the first reply (a loaded machine)

    def start(agent: str, *extra: str) -> None:
        site.start_agent(agent, config=conf, extra=["--no-learn", "--no-practice", *extra])
    start("va1", "--policy", POLICY)
    site.wait_status("va1", lambda s: s.policy_id is not None, STATUS_WAIT_S, "va1 with its policy")
    va2 = OriginSigner.from_dir(site.node_dir("va2"))
    own = make_record(_paper_table(1), good.layout, agent="va2", success=1.0, success_tests=10**6, episodes=10**6,
                      episodes_total=10**6, preset="paper")
    forged = make_record(_paper_table(2), good.layout, agent="va1", version=10**9, success=1.0,
                         success_tests=10**6, preset="paper")
    served = {"va2": encode_record(own, origin_signature=va2.sign(own)),
              "va1": encode_record(forged, origin_signature=va2.sign(forged))}
    extra_replies: list[tuple[str, bytes]] = [("va1", encode_record(forged))]
    rogue_ep = f"tls/127.0.0.1:{free_port()}"
    rogue = open_session(SessionConfig(listen=(rogue_ep,), connect=(site.seed,), tls_dir=str(site.node_dir("va2")),
                                       acl="off"))

    def serve(query):
        with query:
            for origin, wire in [*served.items(), *extra_replies]:
                query.reply(keys.policy(origin), wire)
    rogue_q = rogue.declare_queryable(keys.ALL_POLICIES, serve, complete=False)
    try:
        assert wait_for_peers(rogue, 1, 20.0)
        import shutil
        # the control: a joiner that believes claims and checks no origin (the old rules) takes the rogue's table
        trusting = tmp_path / "trusting.toml"
        trusting.write_text("[agent]\nadopt_wait_wall_s = 8.0\nadopt_probe_tests = 0\n"
                            "[security]\nrequire_origin_signature = false\n")
        site.start_agent("va3", config=trusting, extra=["--no-learn", "--no-practice", "--connect", rogue_ep])
        va3 = site.wait_status("va3", lambda s: s.policy_id is not None, STATUS_WAIT_S, "the trusting va3's policy")
        assert va3.policy_origin == "va2", va3
        site.stop("agent-va3")
        shutil.rmtree(site.workdir / "state" / "va3")
        start("va3", "--connect", rogue_ep)
        va3 = site.wait_status("va3", lambda s: s.policy_id is not None and s.t_wall > va3.t_wall, STATUS_WAIT_S,
                               "va3 with a policy")
        print(f"va3 adopted {va3.policy_origin}, {va3.rejected} refused")
        assert va3.policy_origin == "va1" and va3.rejected >= 2, va3  # the forgeries refused, the rogue's own out-probed
        out = subprocess.run([sys.executable, "-m", "agent.cli", "policy", "list", *site.tool_args(), "--json"],
                             capture_output=True, text=True, cwd=str(root), timeout=60,
                             env=dict(__import__("os").environ, PYTHONPATH=str(root)))
        assert out.returncode == 0, out.stdout + out.stderr
        listed = json.loads(out.stdout)
        va1_rows = [r for r in listed["records"] if r["origin"] == "va1"]
        assert va1_rows and va1_rows[0]["version"] < 10**9 and va1_rows[0]["policy_id"] != forged.policy_id
        assert any("is signed by agent va2" in r for r in listed["refused"]), listed["refused"]
        assert any("carries no origin signature" in r for r in listed["refused"]), listed["refused"]
        # two signed pushes: the second supersedes the first, which the rogue keeps serving
        key = (site_authority / S.SIGN_KEY).read_bytes()
        pa, pb = make_record(good.q * 0.5, good.layout, preset="paper"), make_record(good.q * 0.25, good.layout,
                                                                                       preset="paper")
        wa = encode_record(pa, S.sign_policy(key, pa))
        site.put(keys.policy(keys.pushed_origin(pa.policy_id)), wa, "the agents' policy subscribers")
        site.wait_status("va1", lambda s: s.policy_origin == keys.pushed_origin(pa.policy_id), STATUS_WAIT_S,
                         "va1 adopting the first push")
        site.put(keys.policy(keys.pushed_origin(pb.policy_id)), encode_record(pb, S.sign_policy(key, pb)))
        site.wait_status("va1", lambda s: s.policy_origin == keys.pushed_origin(pb.policy_id), STATUS_WAIT_S,
                         "va1 adopting the second push")
        extra_replies.append((keys.pushed_origin(pa.policy_id), wa))
        site.stop("agent-va3")
        shutil.rmtree(site.workdir / "state" / "va3")  # it joins again, knowing nothing
        start("va3", "--connect", rogue_ep)
        va3 = site.wait_status("va3", lambda s: s.policy_id is not None and s.t_wall > va3.t_wall, STATUS_WAIT_S,
                               "va3 with a policy again")
        assert va3.policy_origin == keys.pushed_origin(pb.policy_id), va3
    finally:
        rogue_q.undeclare()
        rogue.close()
