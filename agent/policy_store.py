"""The policies an agent holds: its own table on disk, and the latest record of every origin it has
heard of (peers and pushed files), kept so that it can re-serve them to late joiners.

Pure data and files, no Zenoh: the agent process feeds it bytes from the network and asks it what
to adopt. Rules:

* a record is stored only after it decodes and verifies completely (schema, fields, digest) and
  has this agent's layout; a refused record never touches what is stored;
* per origin, a record replaces the stored one only when its ``version`` is higher (a replayed or
  older record is refused as stale; the same id again is a harmless duplicate);
* with a ``verifier`` (``security.PushVerifier``: an agent configured with the site's
  public key), a pushed record must carry a valid site signature, and any signature must verify,
  before it is stored, hence before it can be adopted or re-served; refusals are counted
  (``refused``, and ``refused_signature`` for these) and reported like every other refusal;
* with an ``origin_verifier`` (``security.origin.OriginVerifier``: a secured site), an agent's
  record must carry its origin's signature, certified by the site CA, whoever delivered it;
* signed pushes are dated by their signature: the newest one held supersedes every older one,
  which is dropped (no longer re-served), and an older push that arrives later is refused as
  superseded (``superseded``), so a replayed push cannot come back;
* the agent's own table goes to disk with ``agent.policy_file.save_policy`` (temporary file,
  fsync, rename), so a crash mid-write leaves the previous file or the new one, never half.
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from protocol import keys
from protocol.policy_record import (
    DEFAULT_MAX_BYTES,
    PolicyRecord,
    OriginSignature,
    PolicyRecordError,
    RecordSignature,
    SignatureError,
    SupersededPushError,
    check_layout,
    decode_sealed_record,
    encode_record,
)

from .policy_file import PolicyFileMissingError, load_policy, save_policy

log = logging.getLogger("odvs.policy")

# "best": the newest pushed record if there is one (an operator's explicit choice), else the best
# ranked; "rank": the best ranked, pushed or not; "none": never adopt (learn from zero). Ranked by
# what the records claim (``rank_key``): ``agent.policy_keeper`` then probes the best-ranked ones on
# the agent's own camera and adopts by the probes.
STRATEGIES = ("best", "rank", "none")


@dataclass(frozen=True)
class Held:
    origin: str
    record: PolicyRecord
    wire: bytes  # the verified wire form, re-served as received
    # from a put on the origin's own key (which the site ACL lets only that agent write), not from
    # another agent's reply: an authoritative record replaces a relayed one whatever its version
    authoritative: bool = False
    pushed_at_ms: int | None = None  # a signed push: its signing time (the push's epoch)

    @property
    def push_order(self) -> tuple:
        """How pushes are ordered, newest last: signed ones by their signing time, before any
        unsigned one (plain sites), which go by creation time."""
        if self.pushed_at_ms is not None:
            return (1, self.pushed_at_ms, self.record.policy_id)
        return (0, self.record.created_unix, self.record.policy_id)


def rank_key(rec: PolicyRecord) -> tuple:
    """Higher is better: evaluated success (unknown counts as -1), then more evidence, then more
    learning, then newer; the id breaks the last tie so every agent picks the same record."""
    success = -1.0 if rec.success is None else rec.success
    return (round(success, 6), rec.success_tests or 0, rec.episodes_total, rec.created_unix, rec.policy_id)


class RecordVerifier(Protocol):
    """What ``PolicyStore`` asks before storing a record from the network: raise a
    ``PolicyRecordError`` (``SignatureError``) to refuse it (``security.PushVerifier``)."""

    def check(self, origin: str, rec: PolicyRecord, sig: RecordSignature | None) -> None: ...


class OriginChecker(Protocol):
    """What ``PolicyStore`` asks of an agent's record (``security.origin.OriginVerifier``)."""

    def check(self, origin: str, rec: PolicyRecord, osig: OriginSignature | None) -> None: ...


class PolicyStore:
    def __init__(self, layout: str, max_bytes: int = DEFAULT_MAX_BYTES,
                 verifier: RecordVerifier | None = None, origin_verifier: OriginChecker | None = None) -> None:
        self.layout = layout
        self.max_bytes = max_bytes
        self.verifier = verifier
        self.origin_verifier = origin_verifier
        self._held: dict[str, Held] = {}
        self.refused = 0
        self.refused_signature = 0  # of ``refused``: unsigned, badly or wrongly signed, superseded pushes
        self.superseded = 0  # of ``refused_signature``: signed pushes older than the newest held
        self.stale = 0

    # --- records from the network ------------------------------------------------------------
    def offer(self, origin: str, data: bytes, authoritative: bool = False) -> tuple[bool, str]:
        """Validate (and, with a verifier, check the signature of) a wire record from ``origin``;
        store it when it passes and is newer. ``authoritative``: it came as a put on the origin's
        own key, not as another agent's query reply (``Held.authoritative``). Returns (stored, why)."""
        try:
            rec, sig, osig = decode_sealed_record(data, self.max_bytes)
            check_layout(rec, self.layout)
            if self.verifier is not None:
                self.verifier.check(origin, rec, sig)
            if self.origin_verifier is not None:
                self.origin_verifier.check(origin, rec, osig)
            pushed_at = sig.signed_at_ms if sig is not None and origin.startswith("pushed-") else None
            if pushed_at is not None:
                self._check_newest_push(rec, pushed_at)
        except PolicyRecordError as exc:
            self.refused += 1
            if isinstance(exc, SignatureError):
                self.refused_signature += 1
            if isinstance(exc, SupersededPushError):
                self.superseded += 1
            return False, f"refused record from {origin}: {exc}"
        return self._keep(origin, rec, bytes(data), authoritative, pushed_at)

    def _check_newest_push(self, rec: PolicyRecord, pushed_at_ms: int) -> None:
        """Raise SupersededPushError when a newer signed push is held than this one."""
        newest = self.newest_push()
        if newest is not None and newest.pushed_at_ms is not None and newest.record.policy_id != rec.policy_id \
                and newest.pushed_at_ms > pushed_at_ms:
            raise SupersededPushError(
                f"pushed record {rec.policy_id[:19]} signed at {pushed_at_ms} ms is older than the push held "
                f"({newest.record.policy_id[:19]}, signed at {newest.pushed_at_ms} ms): a replay, or superseded")

    def newest_push(self) -> Held | None:
        pushed = [h for o, h in self._held.items() if o.startswith("pushed-")]
        return max(pushed, key=lambda h: h.push_order) if pushed else None

    def offer_record(self, origin: str, rec: PolicyRecord, wire: bytes | None = None) -> tuple[bool, str]:
        """Store a record built in this process (already a valid PolicyRecord). ``wire``: its
        encoding when the caller has it (encoding costs tens of ms: do it outside any lock)."""
        try:
            check_layout(rec, self.layout)
        except PolicyRecordError as exc:
            self.refused += 1
            return False, f"refused record from {origin}: {exc}"
        return self._keep(origin, rec, encode_record(rec) if wire is None else wire)

    def _keep(self, origin: str, rec: PolicyRecord, wire: bytes, authoritative: bool = False,
              pushed_at_ms: int | None = None) -> tuple[bool, str]:
        old = self._held.get(origin)
        pushed_again = old is not None and old.record.policy_id == rec.policy_id and pushed_at_ms is not None \
            and (old.pushed_at_ms is None or pushed_at_ms > old.pushed_at_ms)
        if old is not None and not pushed_again:
            if old.record.policy_id == rec.policy_id:
                if authoritative and not old.authoritative:
                    self._held[origin] = Held(origin, old.record, old.wire, True, old.pushed_at_ms)
                return False, "duplicate"
            # A relayed record (another agent's reply) never outranks the origin's own put, and the
            # origin's put always replaces a relayed one: a certified agent could otherwise serve a
            # forged "va2" record of a huge version and make every later put of va2 look stale.
            if old.authoritative and not authoritative:
                self.stale += 1
                return False, (f"relayed record from {origin} v{rec.version}: the origin's own v{old.record.version} "
                               f"is held")
            if rec.version <= old.record.version and not (authoritative and not old.authoritative):
                self.stale += 1
                return False, (f"stale record from {origin}: version {rec.version} <= held version "
                               f"{old.record.version}")
        self._held[origin] = Held(origin, rec, wire, authoritative or (pushed_again and old.authoritative), pushed_at_ms)
        if pushed_at_ms is not None:  # the newest signed push supersedes the older ones: not re-served
            for o in [o for o, h in self._held.items() if o != origin and h.pushed_at_ms is not None]:
                del self._held[o]
        return True, f"stored {origin} v{rec.version} {rec.policy_id[:19]}"

    def forget(self, origin: str) -> None:
        self._held.pop(origin, None)

    def held(self) -> dict[str, Held]:
        return dict(self._held)

    def get(self, origin: str) -> Held | None:
        return self._held.get(origin)

    def choose(self, strategy: str = "best", exclude: str | None = None) -> Held | None:
        """The record a joining agent without a policy adopts (None: nothing suitable)."""
        if strategy not in STRATEGIES and not strategy.startswith("origin:"):
            raise ValueError(f"adopt strategy {strategy!r}: use one of {', '.join(STRATEGIES)} or origin:<id>")
        pool = [h for o, h in self._held.items() if o != exclude]
        if strategy == "none" or not pool:
            return None
        if strategy.startswith("origin:"):
            return self._held.get(strategy.split(":", 1)[1])
        if strategy == "best":
            pushed = [h for h in pool if h.origin.startswith("pushed-")]
            if pushed:
                return max(pushed, key=lambda h: h.push_order)
        return max(pool, key=lambda h: rank_key(h.record))


def peek_header(data: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> dict | None:
    """The header fields of a wire record without inflating or verifying its table (None when the
    bytes are not even a map): only for ordering candidates. Nothing peeked is trusted or kept;
    a record is used only after ``PolicyStore.offer`` has verified it completely."""
    if not isinstance(data, (bytes, bytearray)) or len(data) > max_bytes:
        return None
    try:
        import msgpack
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception:  # noqa: BLE001 - any garbage: no header
        return None
    return obj if isinstance(obj, dict) else None


def origin_mismatch(origin: str, data: bytes) -> str | None:
    """Why a wire record cannot belong to ``origin`` (None: it may). An agent's record names that
    agent (``agent``); a pushed record's origin is derived from its ``policy_id``. Both fields are
    covered by the digest, so checking the peeked (unverified) header here and verifying the whole
    record in ``PolicyStore.offer`` afterwards is sound."""
    header = peek_header(data)
    if header is None:
        return None  # not even a map: offer() names the problem
    if origin.startswith("pushed-"):
        try:
            if keys.pushed_origin(header.get("policy_id")) == origin:
                return None
        except keys.BadIdError:
            return None  # a bad policy_id: offer() names the problem
        return f"refused record on odvs/policy/{origin}: its policy_id does not give that origin"
    if header.get("agent") != origin:
        shown = repr(header.get("agent"))[:70]
        return f"refused record on odvs/policy/{origin}: it was made by agent {shown}"
    return None


def candidate_order(cands: list[tuple[str, bytes]], strategy: str) -> list[tuple[str, bytes]]:
    """Wire records ordered as ``PolicyStore.choose`` would rank them, from their peeked headers,
    so a joining agent verifies the best one first and adopts it without decoding every replica."""
    def num(h, k, default):
        v = h.get(k)
        return v if isinstance(v, (int, float)) and not isinstance(v, bool) else default

    def key(item):
        origin, data = item
        h = peek_header(data) or {}
        pushed = strategy == "best" and origin.startswith("pushed-")
        if pushed:  # the newest signed push first (its signing time), then unsigned ones by creation
            sig = h.get("signature")
            at = num(sig, "signed_at_ms", None) if isinstance(sig, dict) else None
            return (1, 1 if at is not None else 0, at or 0, num(h, "created_unix", 0.0), 0.0)
        return (0, 0, round(num(h, "success", -1.0), 6), num(h, "success_tests", 0), num(h, "episodes_total", 0),
                num(h, "created_unix", 0.0))
    if strategy.startswith("origin:"):
        want = strategy.split(":", 1)[1]
        return [c for c in cands if c[0] == want] + [c for c in cands if c[0] != want]
    return sorted(cands, key=key, reverse=True)


# --- the agent's own table on disk ------------------------------------------------------------------
def load_own(path: Path, layout: str) -> PolicyRecord | None:
    """The agent's stored table, or None when there is none yet. A file that exists but does not
    verify raises ``PolicyFileError``: the agent must not silently start from zero over it."""
    try:
        return load_policy(path, expected_layout=layout)
    except PolicyFileMissingError:
        return None


def save_own(path: Path, rec: PolicyRecord) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_temp_files(path)
    save_policy(path, rec)


def remove_dead_temp_files(path: Path) -> int:
    """Delete the temp files (``.<name>.<pid>.<hex>.tmp``, ``policy_file.save_policy``) that a
    process killed mid-save left beside ``path``: only those whose writer is no longer alive, so a
    save running in another live process is never touched. They are never read (loading takes
    only ``path``), but an agent that keeps crashing would otherwise fill its state folder."""
    removed = 0
    prefix = f".{path.name}."
    for tmp in path.parent.glob(f"{prefix}*.tmp"):
        pid_text = tmp.name[len(prefix):].split(".", 1)[0]
        if not pid_text.isdigit():
            continue
        pid = int(pid_text)
        if pid == os.getpid() or _alive(pid):
            continue
        try:
            tmp.unlink()
            removed += 1
        except OSError:
            pass
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def finite_or(value: float | None, default: float) -> float:
    return default if value is None or not math.isfinite(value) else float(value)
