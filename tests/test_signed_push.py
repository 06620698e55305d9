"""Pushed policies are signed with the site key and verified before they are stored or adopted.

Pure part: the wire form's ``signature`` field (outside the digest), its strict decoder, and
``PolicyStore`` with a ``PushVerifier``: signed records are stored; unsigned, wrong-key, forged and
tampered ones are refused and counted, and never held (so never adopted nor re-served).

Live part (processes on 127.0.0.1 with mTLS + ACL): a rogue with a valid agent certificate serves a
poisoned, unsigned "pushed" record to joining agents (the ACL must let agents re-serve records, so
only the signature can stop this): an agent without the site key adopts it (the control), one with
the key refuses it. Then ``odvs-agent policy push --sign-key`` is adopted, while an unsigned push, a
push signed by another key and a tampered table under a valid signature are refused, counted in the
agent's status, and not adopted.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.config import preset
from agent.policy_file import load_policy, save_policy
from agent.policy_store import PolicyStore
from agent.settings import AgentConfig, SecurityConfig, agent_config_from_dict
from protocol import keys
from security import authority as S
from security import cli as site_cli
from protocol.policy_record import (
    BadSignatureError,
    DigestMismatchError,
    MalformedRecordError,
    PolicyRecordError,
    RecordSignature,
    UnsignedRecordError,
    decode_record,
    decode_signed_record,
    encode_record,
    make_record,
)
from runtime.wait import WaitTimeout
from runtime.session import SessionConfig, free_port, open_session, wait_for_peers

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parent.parent
LAYOUT = "test-layout"
STATUS_WAIT_S = 60.0  # bound for an agent process to report (start, numba cache load) or to adopt
ADOPT_WAIT_S = 8.0  # the joining agents' adopt_wait_wall_s: they ask until the first reply (a loaded machine)
REFUSE_WAIT_S = 20.0  # bound for a refused push to be counted in the agent's status


def _record(seed: int, layout: str = LAYOUT, shape=(6, 3), **kw):
    q = np.random.default_rng(seed).normal(size=shape)
    return make_record(q, layout=layout, preset="paper", created_unix=1_700_000_000.0 + seed, **kw)


@pytest.fixture(scope="module")
def auth():
    return S.create_authority("test")


@pytest.fixture(scope="module")
def other():
    return S.create_authority("other")


def _verifier(auth, require=True):
    return S.PushVerifier([auth.sign_pub_pem], require_signed=require)


def _signed_wire(auth, rec):
    return encode_record(rec, S.sign_policy(auth.sign_key_pem, rec))


def _retable(wire: bytes, q: np.ndarray) -> bytes:
    """Another table in a *consistent* record (its own, correct policy_id) carrying ``wire``'s signature."""
    rec = decode_record(wire)
    new = make_record(q, layout=rec.layout, preset=rec.preset, created_unix=rec.created_unix)
    msg = msgpack.unpackb(encode_record(new), raw=False)
    msg["signature"] = msgpack.unpackb(wire, raw=False)["signature"]
    return msgpack.packb(msg, use_bin_type=True)


# ------------------------------------------------------------------------------ the wire field
def test_a_signature_travels_outside_the_digest_and_an_unsigned_record_is_unchanged(auth):
    rec = _record(1)
    sig = S.sign_policy(auth.sign_key_pem, rec)
    wire = encode_record(rec, sig)
    back, got = decode_signed_record(wire)
    assert back == rec and back.policy_id == rec.policy_id and got == sig
    assert decode_record(wire) == rec  # a plain decoder accepts the signed form
    assert decode_signed_record(encode_record(rec)) == (rec, None)
    assert "signature" not in msgpack.unpackb(encode_record(rec), raw=False)
    assert sig.key_id == S.key_id(S._load_public(auth.sign_pub_pem, "pub")) and len(sig.sig) == 64


@pytest.mark.parametrize("change, fragment", [
    ({"alg": "rsa"}, "signature.alg"),
    ({"key_id": "XYZ"}, "signature.key_id"),
    ({"sig": b"\0" * 63}, "signature.sig"),
    ({"sig": "not bytes"}, "signature.sig"),
    ({"extra": 1}, "unexpected field(s): 'extra'"),
])
def test_a_malformed_signature_field_is_refused_naming_the_field(auth, change, fragment):
    msg = msgpack.unpackb(_signed_wire(auth, _record(2)), raw=False)
    msg["signature"] = {**msg["signature"], **change}
    with pytest.raises(MalformedRecordError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        decode_record(msgpack.packb(msg, use_bin_type=True))
    msg["signature"] = [1, 2]
    with pytest.raises(MalformedRecordError, match="field 'signature': expected a map"):
        decode_record(msgpack.packb(msg, use_bin_type=True))


@settings(max_examples=60)
@given(st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=4))
def test_a_mutated_signed_record_is_refused_or_identical_and_only_with_record_errors(auth, edits):
    rec = _record(3)
    wire = bytearray(_signed_wire(auth, rec))
    for pos, val in edits:
        wire[pos % len(wire)] = val
    store = PolicyStore(LAYOUT, verifier=_verifier(auth))
    try:
        got, sig = decode_signed_record(bytes(wire))
    except PolicyRecordError:
        assert store.offer(keys.pushed_origin(rec.policy_id), bytes(wire))[0] is False
        return
    assert got == rec  # a mutation that still decodes changed nothing that matters ...
    ok, why = store.offer(keys.pushed_origin(rec.policy_id), bytes(wire))
    assert ok or "sign" in why  # ... or broke the signature (its bytes or key id), which is then refused


# ------------------------------------------------------------------------ the store's verifier
def test_a_signed_push_is_stored_and_unsigned_wrong_key_forged_and_tampered_ones_are_refused(auth, other):
    rec = _record(4)
    origin = keys.pushed_origin(rec.policy_id)
    store = PolicyStore(LAYOUT, verifier=_verifier(auth))
    forged = RecordSignature("ed25519", S.sign_policy(auth.sign_key_pem, rec).key_id, bytes(64), 0)
    q2 = rec.q + 1.0
    tampered = _retable(_signed_wire(auth, rec), q2)
    t_origin = keys.pushed_origin(decode_record(tampered).policy_id)
    cases = [
        (origin, encode_record(rec), UnsignedRecordError, "is not signed"),
        (origin, _signed_wire(other, rec), BadSignatureError, "unknown key"),
        (origin, encode_record(rec, forged), BadSignatureError, "does not verify"),
        (t_origin, tampered, BadSignatureError, "does not verify"),
        (origin, tampered, BadSignatureError, "its policy_id names"),
    ]
    for i, (o, wire, err, fragment) in enumerate(cases, 1):
        ok, why = store.offer(o, wire)
        assert not ok and fragment in why, why
        assert store.refused == i and store.refused_signature == i and store.held() == {}
        with pytest.raises(err):
            _verifier(auth).check(o, *decode_signed_record(wire))
    # a table edited in place without a new id is a digest mismatch (refused, not a signature matter)
    msg = msgpack.unpackb(_signed_wire(auth, rec), raw=False)
    msg["notes"] = {"edited": True}
    assert not store.offer(origin, msgpack.packb(msg, use_bin_type=True))[0]
    with pytest.raises(DigestMismatchError):
        decode_record(msgpack.packb(msg, use_bin_type=True))
    assert store.refused == len(cases) + 1 and store.refused_signature == len(cases)
    # the genuine push
    ok, why = store.offer(origin, _signed_wire(auth, rec))
    assert ok, why
    assert store.choose("best").record == rec


def test_agent_records_need_no_signature_but_a_wrong_one_is_never_ignored(auth, other):
    rec = _record(5, agent="va1")
    store = PolicyStore(LAYOUT, verifier=_verifier(auth))
    assert not store.offer("va1", _signed_wire(other, rec))[0]
    assert store.offer("va1", encode_record(rec))[0]
    lax = PolicyStore(LAYOUT, verifier=_verifier(auth, require=False))
    pushed = _record(6)
    assert lax.offer(keys.pushed_origin(pushed.policy_id), encode_record(pushed))[0]  # require_signed_push = false
    assert not lax.offer(keys.pushed_origin(_record(7).policy_id), _signed_wire(other, _record(7)))[0]
    assert PolicyStore(LAYOUT).offer(keys.pushed_origin(pushed.policy_id), encode_record(pushed))[0]  # no verifier


def test_security_config_reads_the_key_and_names_bad_files(tmp_path, auth, other):
    pub = tmp_path / "site.pub"
    pub.write_bytes(auth.sign_pub_pem)
    cfg = agent_config_from_dict({"security": {"site_public_key": str(pub)}})
    assert cfg.push_verifier().keys and cfg.security.require_signed_push is True
    assert AgentConfig().push_verifier() is None  # the default: no verification
    with pytest.raises(ValueError, match="security.nope: unknown key"):
        agent_config_from_dict({"security": {"nope": 1}})
    with pytest.raises(ValueError, match="security.require_signed_push: expected true or false"):
        agent_config_from_dict({"security": {"require_signed_push": "yes"}})
    bad = tmp_path / "bad.pub"
    bad.write_bytes(other.ca_cert_pem)
    for path, fragment in ((tmp_path / "missing.pub", "cannot read"), (bad, "not a PEM public key")):
        with pytest.raises(S.SecurityError, match=fragment):
            AgentConfig(security=SecurityConfig(site_public_key=str(path))).push_verifier()
    # with a node directory the key comes from there; "off" switches it off
    nd = tmp_path / "node"
    nd.mkdir()
    (nd / S.NODE_SIGN_PUB).write_bytes(auth.sign_pub_pem)
    z = SessionConfig(listen=("tls/127.0.0.1:1",), tls_dir=str(nd))
    assert AgentConfig(zenoh=z).push_verifier() is not None
    assert AgentConfig(zenoh=z, security=SecurityConfig(site_public_key="off")).push_verifier() is None


def test_sign_policy_writes_a_detached_signature_that_push_reads_back(tmp_path, capsys):
    d = tmp_path / "site"
    assert site_cli.main(["init", "--dir", str(d), "--agents", "va1", "--robots", "r1"]) == 0
    src = load_policy(ROOT / "docs" / "first_agent_best.npz")
    f = tmp_path / "p.npz"
    save_policy(f, src)
    assert site_cli.main(["sign-policy", str(f), "--key", str(d / S.SIGN_KEY)]) == 0
    sig = S.read_signature_file(f"{f}.sig", src.policy_id)
    S.PushVerifier([(d / S.SIGN_PUB).read_bytes()]).check(keys.pushed_origin(src.policy_id), src, sig)
    with pytest.raises(S.SecurityError, match="not this policy"):
        S.read_signature_file(f"{f}.sig", "sha256:" + "0" * 64)
    capsys.readouterr()
    assert site_cli.main(["sign-policy", str(f), "--key", str(d / S.CA_KEY)]) == 3  # the CA key is not a signing key
    assert "expected an Ed25519 key" in capsys.readouterr().err
    assert site_cli.main(["sign-policy", str(f), "--key", str(d / S.SIGN_KEY)]) == 3  # exists: not overwritten
    assert "exists" in capsys.readouterr().err


# ----------------------------------------------------------------------------------- live agents
@pytest.fixture(scope="module")
def site_dir(site_authority) -> Path:
    """The shared site authority (conftest: agents va1-va3, robot r1, 127.0.0.1)."""
    return site_authority


def _paper_record(seed: int):
    lc = preset("paper")
    q = np.random.default_rng(seed).normal(size=(lc.state.n_states, lc.actions.n))
    return make_record(q, layout=lc.layout_id, preset="paper", created_unix=time.time())


def _push_cli(site, f: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agent.cli", "policy", "push", str(f), *site.tool_args(),
                           "--wait-s", "4", "--json", *extra],
                          capture_output=True, text=True, cwd=str(ROOT), timeout=60,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_only_site_signed_pushes_are_adopted_by_a_running_fleet(site_dir, tmp_path, other, make_site):
    """Agent processes (no world: a policy push needs none) on mutual TLS with the site ACL; the
    site's session (node ``operator``) watches their status reports."""
    poisoned = _paper_record(66)
    p_origin = keys.pushed_origin(poisoned.policy_id)
    site = make_site(tls_site=site_dir)
    conf = tmp_path / "agent.toml"
    conf.write_text(f"[agent]\nadopt_wait_wall_s = {ADOPT_WAIT_S}\n")

    def start(agent: str, *extra: str) -> None:
        site.start_agent(agent, config=conf, extra=["--no-learn", "--no-practice", *extra])
    # a rogue holding a valid *agent* certificate re-serves a poisoned, unsigned "pushed" record
    rogue_ep = f"tls/127.0.0.1:{free_port()}"
    rogue = open_session(SessionConfig(listen=(rogue_ep,), connect=(site.seed,), tls_dir=str(site.node_dir("va2")),
                                       acl="off"))

    def serve(query):
        with query:
            query.reply(keys.policy(p_origin), encode_record(poisoned))
    rogue_q = rogue.declare_queryable(keys.ALL_POLICIES, serve, complete=False)
    try:
        assert wait_for_peers(rogue, 1, 20.0)
        # the control: an agent told not to verify adopts the poisoned table at its join
        start("va3", "--site-public-key", "off", "--connect", rogue_ep)
        site.wait_status("va3", lambda s: s.policy_origin == p_origin, STATUS_WAIT_S, "va3 adopting the poisoned table")
        site.stop("agent-va3")
        # with the site key (from its --tls-dir) the same join refuses it and starts from zero
        start("va1", "--connect", rogue_ep)
        va1 = site.wait_status("va1", lambda s: s.policy_origin is not None, STATUS_WAIT_S, "va1 with a policy")
        assert va1.policy_origin == "zero" and va1.rejected >= 1, va1
        rogue_q.undeclare()

        def origin_after(label: str, rejected_before: int) -> tuple[str | None, int]:
            try:
                seen = site.wait_status("va1", lambda s: s.rejected > rejected_before, REFUSE_WAIT_S,
                                        f"va1 counting the {label} push")
            except WaitTimeout:
                seen = site.status("va1")  # not counted: the caller's assertion says so
            # one more status period after that report: an adoption would show by now
            st = site.wait_status("va1", lambda s: s.t_wall > seen.t_wall + 1.2, STATUS_WAIT_S,
                                  "va1's next status report")
            return st.policy_origin, st.rejected

        # a signed push through the command line is adopted
        good = _paper_record(1)
        f = tmp_path / "good.npz"
        save_policy(f, good)
        out = _push_cli(site, f, "--sign-key", str(site_dir / S.SIGN_KEY))
        assert out.returncode == 0, out.stdout + out.stderr
        g_origin = keys.pushed_origin(good.policy_id)
        rejected = site.wait_status("va1", lambda s: s.policy_origin == g_origin, STATUS_WAIT_S,
                                    "va1 adopting the signed push").rejected
        # an unsigned push through the command line is refused, and the command says nobody adopted it
        bad = tmp_path / "unsigned.npz"
        save_policy(bad, _paper_record(2))
        out = _push_cli(site, bad)
        assert out.returncode == 1 and '"adopted_by": []' in out.stdout, out.stdout + out.stderr
        origin, now_rejected = origin_after("unsigned", rejected)
        assert origin == g_origin and now_rejected > rejected
        # signed by another key, and a different table under the genuine signature, put by the
        # operator's session: refused
        third = _paper_record(3)
        genuine = encode_record(third, S.sign_policy(site_dir.joinpath(S.SIGN_KEY).read_bytes(), third))
        tampered = _retable(genuine, third.q * 0.0 + 5.0)
        for label, wire in (("wrong key", _signed_wire(other, third)), ("tampered table", tampered)):
            rec = decode_record(wire)
            site.put(keys.policy(keys.pushed_origin(rec.policy_id)), wire, "va1's policy subscriber")
            before = rejected = now_rejected
            origin, now_rejected = origin_after(label, before)
            assert origin == g_origin, f"{label}: adopted {origin}"
            assert now_rejected > before, f"{label}: not counted"
    finally:
        rogue.close()
