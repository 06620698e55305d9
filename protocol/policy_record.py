"""The policy record: a Q-table plus the facts needed to trust and reuse it.

One design serves every container: the on-disk ``.npz`` file (``agent.policy_file``) and the
msgpack wire form defined here (published over Zenoh later). Containers differ only in how they
carry the *header* (a flat map of metadata) and the *table*; both are validated by the same code
(``record_from_header``) so a record that passes in one container passes in the other.

Header fields (``HEADER_FIELDS``; see ``PolicyRecord`` for meaning and constraints)::

    layout, parent, lineage, episodes, episodes_total, success, success_tests,
    camera_height_m, preset, seed, agent, created_unix, version, notes

A container's header map holds exactly those fields plus ``schema`` (``SCHEMA``) and
``policy_id``. The schema is checked before anything else, so a future ``odvs-policy/2`` with
different fields is reported as a version problem, not as a pile of missing fields.

Digest (``policy_id``)
----------------------
``policy_id = "sha256:" + lowercase hex sha256(P)`` where ``P`` is the concatenation of three
msgpack values followed by the table bytes::

    P = msgpack(H) || msgpack([n_states, n_actions]) || msgpack("<f8") || q_bytes

* ``H`` is a map of ``schema`` and every header field (everything except ``policy_id``, ``q``),
  keys in ascending order of their UTF-8 bytes; ``notes`` is a nested map, keys sorted the same
  way; ``lineage`` is an array of strings; absent values (``None``) are nil.
* Encoding rules for ``msgpack(...)``: strings as msgpack *str* (UTF-8), integers in their
  shortest msgpack form, every float as float64 (0xcb, never float32), booleans as true/false.
  This is what msgpack-python's ``packb(x, use_bin_type=True)`` produces for Python values.
  Integer-valued float fields (``success``, ``camera_height_m``, ``created_unix``) are floats,
  i.e. ``2.0`` is packed as float64, not as the integer 2.
* ``q_bytes`` is the table in row-major (C) order as little-endian IEEE-754 float64, exactly
  ``n_states * n_actions * 8`` bytes (``-0.0`` and ``0.0`` therefore differ).

msgpack values are self-delimiting, so the concatenation is unambiguous. Every header field and
every table bit is covered: changing any of them changes the id.

Wire form (``encode_record`` / ``decode_record``)
-------------------------------------------------
One msgpack map: ``schema``, ``policy_id``, the header fields, ``shape`` ([n_states, n_actions]),
``dtype`` (``"<f8"``) and ``body`` (msgpack *bin*: zlib stream of ``q_bytes``). Decoding is strict:
no missing or extra keys, no key twice in one map (at any depth), exact types, bounded sizes
(including the decompressed size, so a zlib bomb cannot exhaust memory), finite table values, and a
verified digest.

Signatures (optional: ``signature``, ``origin_signature``)
----------------------------------------------------------
A wire record may carry the site's push signature (``signature``) and its origin agent's
signature (``origin_signature``): both outside the digest, defined in ``protocol.record_signatures``.
``decode_record`` checks their shapes only; ``decode_sealed_record`` also returns them for the
receiver to verify (``security``). The schema stays ``odvs-policy/1``: a record without signatures
is byte-for-byte what it was before signatures existed.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import numbers
import re
import time
import types
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final, TypeAlias

import msgpack
import numpy as np

from .record_checks import (
    BadSignatureError,
    DigestMismatchError,
    LayoutMismatchError,
    MalformedRecordError,
    PolicyRecordError,
    SchemaVersionError,
    SignatureError,
    SupersededPushError,
    UnsignedRecordError,
    _check_keys,
    _show,
    _type_name,
)
from .record_signatures import (
    ORIGIN_ALG,
    SIGNATURE_ALG,
    SIGNED_DOMAIN,
    OriginSignature,
    RecordSignature,
    origin_message,
    parse_origin_signature,
    parse_signature,
    signed_message,
    signing_key_id,
)
from .wire import unique_map_hook

__all__ = [
    "SCHEMA",
    "DTYPE",
    "HEADER_FIELDS",
    "DEFAULT_MAX_BYTES",
    "DEFAULT_MAX_CELLS",
    "NoteValue",
    "PolicyRecord",
    "PolicyRecordError",
    "SchemaVersionError",
    "MalformedRecordError",
    "DigestMismatchError",
    "LayoutMismatchError",
    "SignatureError",
    "UnsignedRecordError",
    "BadSignatureError",
    "SupersededPushError",
    "RecordSignature",
    "OriginSignature",
    "SIGNATURE_ALG",
    "SIGNED_DOMAIN",
    "ORIGIN_ALG",
    "signed_message",
    "origin_message",
    "signing_key_id",
    "make_record",
    "compute_policy_id",
    "verify_digest",
    "check_layout",
    "header_of",
    "record_from_header",
    "encode_record",
    "decode_record",
    "decode_signed_record",
    "decode_sealed_record",
]

SCHEMA: Final = "odvs-policy/1"
DTYPE: Final = "<f8"
DEFAULT_MAX_BYTES: Final = 16 * 2**20
# 4 Mi cells = 32 MiB decompressed: ~36x the paper's 7680 x 15 table, far below what would hurt.
DEFAULT_MAX_CELLS: Final = 4 * 2**20

HEADER_FIELDS: Final[tuple[str, ...]] = (
    "layout",
    "parent",
    "lineage",
    "episodes",
    "episodes_total",
    "success",
    "success_tests",
    "camera_height_m",
    "preset",
    "seed",
    "agent",
    "created_unix",
    "version",
    "notes",
)
_RECORD_KEYS: Final = frozenset(("schema", "policy_id", *HEADER_FIELDS))
_WIRE_KEYS: Final = _RECORD_KEYS | {"shape", "dtype", "body"}
_SEALS: Final = ("signature", "origin_signature")  # optional wire keys, outside the digest

NoteValue: TypeAlias = str | int | float | bool | None

_ID_RE: Final = re.compile(r"sha256:[0-9a-f]{64}\Z")
_PLACEHOLDER_ID: Final = "sha256:" + "0" * 64
_INT64_MIN: Final = -(2**63)
_INT64_MAX: Final = 2**63 - 1
_UINT64_MAX: Final = 2**64 - 1


# ------------------------------------------------------------------------------- field validation
# Each validator returns the normalised value (exact builtin type) or raises MalformedRecordError.
# Normalising to exact builtin types matters: the digest encodes types (int 2 vs float 2.0), so a
# numpy scalar or a bool-as-int must not slip through and hash differently elsewhere.


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _int(name: str, value: object, lo: int, hi: int) -> int:
    if not _is_int(value):
        raise MalformedRecordError(f"field {name!r}: expected int, got {_type_name(value)} {_show(value)}")
    out = int(value)  # type: ignore[call-overload]
    if not lo <= out <= hi:
        raise MalformedRecordError(f"field {name!r}: expected int in [{lo}, {hi}], got {out}")
    return out


def _float(name: str, value: object) -> float:
    if not _is_real(value):
        raise MalformedRecordError(f"field {name!r}: expected float, got {_type_name(value)} {_show(value)}")
    out = float(value)  # type: ignore[arg-type]
    if not math.isfinite(out):
        raise MalformedRecordError(f"field {name!r}: expected a finite float, got {out!r}")
    return out


def _str(name: str, value: object, *, nonempty: bool = False) -> str:
    if not isinstance(value, str):
        raise MalformedRecordError(f"field {name!r}: expected str, got {_type_name(value)} {_show(value)}")
    try:
        value.encode("utf-8")  # lone surrogates cannot be encoded, hence neither packed nor hashed
    except UnicodeEncodeError as exc:
        raise MalformedRecordError(f"field {name!r}: string is not valid Unicode ({exc.reason})") from None
    if nonempty and not value:
        raise MalformedRecordError(f"field {name!r}: expected a non-empty string, got ''")
    return str(value)


def _policy_id(name: str, value: object) -> str:
    text = _str(name, value)
    if not _ID_RE.match(text):
        raise MalformedRecordError(
            f"field {name!r}: expected 'sha256:' followed by 64 lowercase hex digits, got {_show(text)}"
        )
    return text


def _note_value(key: str, value: object) -> NoteValue:
    name = f"notes[{key!r}]"
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if _is_int(value):
        return _int(name, value, _INT64_MIN, _UINT64_MAX)
    if _is_real(value):
        return _float(name, value)
    if isinstance(value, str):
        return _str(name, value)
    raise MalformedRecordError(
        f"field {name}: expected str, int, float, bool or None, got {_type_name(value)} {_show(value)}"
    )


def _notes(value: object) -> Mapping[str, NoteValue]:
    if not isinstance(value, Mapping):
        raise MalformedRecordError(f"field 'notes': expected a map of str to scalars, got {_type_name(value)}")
    items: dict[str, NoteValue] = {}
    for key, item in value.items():
        if not isinstance(key, str):
            raise MalformedRecordError(f"field 'notes': keys must be str, got {_type_name(key)} {_show(key)}")
        items[_str("notes key", key)] = _note_value(key, item)
    # Sorted and read-only: the notes are covered by the digest, so they must not change in place.
    return types.MappingProxyType(dict(sorted(items.items(), key=lambda kv: kv[0].encode("utf-8"))))


def _lineage(value: object) -> tuple[str, ...]:
    if not isinstance(value, (list, tuple)):
        raise MalformedRecordError(
            f"field 'lineage': expected a list of policy ids, got {_type_name(value)} {_show(value)}"
        )
    out = tuple(_policy_id(f"lineage[{i}]", item) for i, item in enumerate(value))
    if len(set(out)) != len(out):
        raise MalformedRecordError("field 'lineage': an ancestor appears twice")
    return out


def _table(value: object) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise MalformedRecordError(f"field 'q': expected a numpy array, got {_type_name(value)}")
    if value.dtype.kind != "f" or value.dtype.itemsize != 8:
        raise MalformedRecordError(f"field 'q': expected dtype float64, got {value.dtype}")
    if value.ndim != 2 or min(value.shape) < 1:
        raise MalformedRecordError(
            f"field 'q': expected a 2-D table (n_states, n_actions) with both sizes >= 1, got shape {value.shape}"
        )
    q = np.array(value, dtype=np.float64, order="C", copy=True)
    finite = np.isfinite(q)
    if not finite.all():
        bad = np.argwhere(~finite)
        row, col = (int(i) for i in bad[0])
        raise MalformedRecordError(
            f"field 'q': {len(bad)} non-finite value(s), first at [{row}, {col}] = {q[row, col]!r}"
        )
    q.setflags(write=False)
    return q


# ----------------------------------------------------------------------------------------- record


@dataclass(frozen=True, eq=False, repr=False)
class PolicyRecord:
    """A Q-table and its metadata, immutable and self-checking.

    Construction validates and normalises every field (types, ranges, finite table) but does not
    check that ``policy_id`` matches the content: use ``make_record`` to build a record with a
    correct id, and ``verify_digest`` (done by every decoder and by ``save_policy``) to check one.
    That split lets a mistaken ``dataclasses.replace(rec, episodes=...)`` exist in memory and be
    refused at the boundary, with a message, rather than being silently re-signed.

    Equality is content equality (header fields, policy_id, table bits); the hash is the id's.
    """

    q: np.ndarray
    """float64 (n_states, n_actions), stored as a read-only C-contiguous copy of what was given."""
    layout: str
    """Layout id naming the state and action discretisation; a table is only usable with its own."""
    policy_id: str
    """``"sha256:" + hex digest`` of everything else, see the module docstring."""
    parent: str | None
    """policy_id of the table this one started from; None for a table trained from scratch."""
    lineage: tuple[str, ...]
    """Ancestor policy_ids, oldest first; empty iff parent is None, else ends with parent."""
    episodes: int
    """Learning episodes of this policy's own training (not counting ancestors)."""
    episodes_total: int
    """Learning episodes including all ancestors; >= episodes."""
    success: float | None
    """Fraction 0..1 of greedy evaluation episodes that reached the goal; None if not evaluated."""
    success_tests: int | None
    """Number of evaluation episodes behind ``success`` (>= 1); None if unknown or not evaluated."""
    camera_height_m: float | None
    """Height of the camera the table was learnt under (> 0), when known."""
    preset: str
    """Name of the LearningConfig preset used for training."""
    seed: int | None
    """Seed of the training run, when it was seeded (any signed or unsigned 64-bit value)."""
    agent: str | None
    """Id of the Vision Agent that produced the table; None for offline training."""
    created_unix: float
    """Creation time, seconds since the Unix epoch."""
    version: int = 1
    """Per-agent monotonically increasing version number, >= 1."""
    notes: Mapping[str, NoteValue] = field(default_factory=dict)
    """Small free-form facts (scenario name, ...): str keys, scalar values; read-only."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen dataclass: normalise fields in place, once
        set_(self, "q", _table(self.q))
        set_(self, "layout", _str("layout", self.layout, nonempty=True))
        set_(self, "policy_id", _policy_id("policy_id", self.policy_id))
        set_(self, "parent", None if self.parent is None else _policy_id("parent", self.parent))
        set_(self, "lineage", _lineage(self.lineage))
        set_(self, "episodes", _int("episodes", self.episodes, 0, _INT64_MAX))
        set_(self, "episodes_total", _int("episodes_total", self.episodes_total, 0, _INT64_MAX))
        set_(self, "success", None if self.success is None else _float("success", self.success))
        set_(
            self,
            "success_tests",
            None if self.success_tests is None else _int("success_tests", self.success_tests, 1, _INT64_MAX),
        )
        set_(
            self,
            "camera_height_m",
            None if self.camera_height_m is None else _float("camera_height_m", self.camera_height_m),
        )
        set_(self, "preset", _str("preset", self.preset))
        set_(self, "seed", None if self.seed is None else _int("seed", self.seed, _INT64_MIN, _UINT64_MAX))
        set_(self, "agent", None if self.agent is None else _str("agent", self.agent, nonempty=True))
        set_(self, "created_unix", _float("created_unix", self.created_unix))
        set_(self, "version", _int("version", self.version, 1, _INT64_MAX))
        set_(self, "notes", _notes(self.notes))
        self._check_consistency()

    def _check_consistency(self) -> None:
        """Cross-field rules, so readers can rely on them without re-deriving."""
        if self.episodes_total < self.episodes:
            raise MalformedRecordError(
                f"field 'episodes_total': must be >= episodes ({self.episodes}), got {self.episodes_total}"
            )
        if self.parent is None and self.lineage:
            raise MalformedRecordError(
                f"field 'lineage': must be empty when parent is None, got {len(self.lineage)} ancestor(s)"
            )
        if self.parent is not None and (not self.lineage or self.lineage[-1] != self.parent):
            last = self.lineage[-1] if self.lineage else None
            raise MalformedRecordError(
                f"field 'lineage': must end with parent {self.parent}, got last entry {last}"
            )
        if self.policy_id in self.lineage:
            raise MalformedRecordError("field 'lineage': a policy cannot be its own ancestor")
        if self.success is not None and not 0.0 <= self.success <= 1.0:
            raise MalformedRecordError(f"field 'success': expected a fraction in [0, 1], got {self.success!r}")
        if self.success is None and self.success_tests is not None:
            raise MalformedRecordError(
                f"field 'success_tests': must be None when success is None, got {self.success_tests}"
            )
        if self.camera_height_m is not None and not self.camera_height_m > 0:
            raise MalformedRecordError(
                f"field 'camera_height_m': expected > 0 metres, got {self.camera_height_m!r}"
            )

    @property
    def shape(self) -> tuple[int, int]:
        """(n_states, n_actions)."""
        return (int(self.q.shape[0]), int(self.q.shape[1]))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PolicyRecord):
            return NotImplemented
        return (
            header_of(self) == header_of(other)
            and self.q.shape == other.q.shape
            and self.q.tobytes() == other.q.tobytes()
        )

    def __hash__(self) -> int:
        return hash(self.policy_id)

    def __repr__(self) -> str:
        return (
            f"PolicyRecord(policy_id={self.policy_id!r}, shape={self.shape}, layout={self.layout!r}, "
            f"episodes={self.episodes}, episodes_total={self.episodes_total}, version={self.version})"
        )


def header_of(rec: PolicyRecord) -> dict[str, Any]:
    """The header map of ``rec``: schema, policy_id and every header field, plain builtin types.

    This is what a container stores next to the table (JSON in the npz, msgpack on the wire);
    ``record_from_header(header_of(rec), rec.q)`` rebuilds ``rec``.
    """
    header: dict[str, Any] = {"schema": SCHEMA, "policy_id": rec.policy_id}
    for name in HEADER_FIELDS:
        value = getattr(rec, name)
        if name == "lineage":
            value = list(value)
        elif name == "notes":
            value = dict(value)
        header[name] = value
    return header


def _digest_payload_header(rec: PolicyRecord) -> dict[str, Any]:
    header = header_of(rec)
    del header["policy_id"]
    return dict(sorted(header.items(), key=lambda kv: kv[0].encode("utf-8")))


def compute_policy_id(rec: PolicyRecord) -> str:
    """The policy_id that ``rec``'s content hashes to (ignores ``rec.policy_id`` itself)."""
    packer = msgpack.Packer(use_bin_type=True, use_single_float=False, strict_types=True)
    h = hashlib.sha256()
    h.update(packer.pack(_digest_payload_header(rec)))
    h.update(packer.pack(list(rec.shape)))
    h.update(packer.pack(DTYPE))
    h.update(rec.q.astype(DTYPE, copy=False).tobytes(order="C"))
    return "sha256:" + h.hexdigest()


def verify_digest(rec: PolicyRecord) -> None:
    """Raise DigestMismatchError unless ``rec.policy_id`` is the digest of its content.

    The one check every reader and writer shares, so "valid" means the same everywhere.
    """
    actual = compute_policy_id(rec)
    if actual != rec.policy_id:
        raise DigestMismatchError(
            f"content digest does not match: policy_id says {rec.policy_id}, content hashes to {actual}"
        )


def check_layout(rec: PolicyRecord, expected_layout: str) -> None:
    """Raise LayoutMismatchError unless ``rec`` uses ``expected_layout`` (exact string equality).

    A Q-table is meaningless under another discretisation: same shape does not mean same states.
    """
    if rec.layout != expected_layout:
        raise LayoutMismatchError(
            f"layout mismatch: expected {expected_layout!r}, record {rec.policy_id} has {rec.layout!r}"
        )


def make_record(
    q: np.ndarray,
    layout: str,
    *,
    parent: str | None = None,
    lineage: Iterable[str] = (),
    episodes: int = 0,
    episodes_total: int | None = None,
    success: float | None = None,
    success_tests: int | None = None,
    camera_height_m: float | None = None,
    preset: str = "",
    seed: int | None = None,
    agent: str | None = None,
    created_unix: float | None = None,
    version: int = 1,
    notes: Mapping[str, NoteValue] | None = None,
) -> PolicyRecord:
    """Build a validated record and compute its policy_id.

    Defaults: ``created_unix`` is now; ``episodes_total`` is ``episodes`` for a record without a
    parent, and must be given when there is one (only the caller knows the ancestors' count).
    """
    if episodes_total is None:
        if parent is not None:
            raise MalformedRecordError("field 'episodes_total': required when parent is given")
        episodes_total = episodes
    draft = PolicyRecord(
        q=q,
        layout=layout,
        policy_id=_PLACEHOLDER_ID,
        parent=parent,
        lineage=tuple(lineage),
        episodes=episodes,
        episodes_total=episodes_total,
        success=success,
        success_tests=success_tests,
        camera_height_m=camera_height_m,
        preset=preset,
        seed=seed,
        agent=agent,
        created_unix=time.time() if created_unix is None else created_unix,
        version=version,
        notes={} if notes is None else notes,
    )
    return dataclasses.replace(draft, policy_id=compute_policy_id(draft))


def _check_schema(header: Mapping[Any, Any]) -> None:
    if "schema" not in header:
        raise MalformedRecordError(f"field 'schema': missing (expected {SCHEMA!r})")
    schema = header["schema"]
    if schema != SCHEMA:
        raise SchemaVersionError(f"schema version {_show(schema)} is not supported; this code supports {SCHEMA!r}")


def record_from_header(header: Mapping[Any, Any], q: np.ndarray) -> PolicyRecord:
    """Build and fully verify a record from a container's header map and table.

    Checks, in order: schema version, exact key set, field types and ranges, table, digest. Any
    container (npz file, msgpack message) should call this rather than re-implement the checks.
    """
    if not isinstance(header, Mapping):
        raise MalformedRecordError(f"header: expected a map, got {_type_name(header)}")
    _check_schema(header)
    _check_keys(header, _RECORD_KEYS)
    rec = PolicyRecord(q=q, policy_id=header["policy_id"], **{name: header[name] for name in HEADER_FIELDS})
    verify_digest(rec)
    return rec


# -------------------------------------------------------------------------------------- wire form


def encode_record(rec: PolicyRecord, signature: RecordSignature | None = None,
                  origin_signature: OriginSignature | None = None) -> bytes:
    """The msgpack wire form of ``rec`` (see the module docstring), with ``signature`` and
    ``origin_signature`` when given. Does not re-verify the digest, nor the signatures."""
    message = header_of(rec)
    message["shape"] = list(rec.shape)
    message["dtype"] = DTYPE
    message["body"] = zlib.compress(rec.q.astype(DTYPE, copy=False).tobytes(order="C"))
    if signature is not None:
        message["signature"] = signature.to_wire()
    if origin_signature is not None:
        message["origin_signature"] = origin_signature.to_wire()
    return msgpack.packb(message, use_bin_type=True, use_single_float=False)


# a map holding one key twice is refused: last-one-wins would let a record carry a first value no
# reader sees (the digest covers only the one that is kept)
_unique_map = unique_map_hook(MalformedRecordError, 40)


def _unpack(data: bytes) -> object:
    try:
        # strict_map_key: only str/bytes keys; msgpack bounds container lengths by len(data).
        return msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True, object_pairs_hook=_unique_map)
    except PolicyRecordError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        # ValueError covers ExtraData, FormatError, StackError, incomplete input, bad UTF-8.
        raise MalformedRecordError(f"not a msgpack record: {type(exc).__name__}: {_show(str(exc))}") from None


def _shape(value: object, max_cells: int) -> tuple[int, int]:
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(_is_int(n) and n >= 1 for n in value)
    ):
        raise MalformedRecordError(f"field 'shape': expected [n_states, n_actions] of ints >= 1, got {_show(value)}")
    rows, cols = int(value[0]), int(value[1])
    if rows * cols > max_cells:
        raise MalformedRecordError(f"field 'shape': {rows} x {cols} = {rows * cols} cells exceeds the limit {max_cells}")
    return rows, cols


def _inflate(body: object, expected_len: int) -> bytes:
    """Decompress at most ``expected_len + 1`` bytes: a stream that would inflate further is
    refused without ever being expanded, which is what defuses a zlib bomb."""
    if not isinstance(body, bytes):
        raise MalformedRecordError(f"field 'body': expected bin (bytes), got {_type_name(body)}")
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(body, expected_len + 1)
    except zlib.error as exc:
        raise MalformedRecordError(f"field 'body': not a valid zlib stream ({exc})") from None
    if len(raw) > expected_len:
        raise MalformedRecordError(
            f"field 'body': decompresses to more than the {expected_len} bytes the shape implies"
        )
    # Output stopped short of the limit, so zlib consumed all input: eof tells if the stream ended.
    if not inflater.eof:
        raise MalformedRecordError(f"field 'body': zlib stream is truncated ({len(raw)} of {expected_len} bytes)")
    if inflater.unused_data:
        raise MalformedRecordError(f"field 'body': {len(inflater.unused_data)} stray byte(s) after the zlib stream")
    if len(raw) != expected_len:
        raise MalformedRecordError(f"field 'body': decompresses to {len(raw)} bytes, the shape implies {expected_len}")
    return raw


def decode_record(
    data: bytes, max_bytes: int = DEFAULT_MAX_BYTES, *, max_cells: int = DEFAULT_MAX_CELLS
) -> PolicyRecord:
    """Parse and fully verify a wire-form record; raise a PolicyRecordError subclass otherwise.

    Meant for untrusted input (network peers): every size is bounded before allocation, and no
    exception other than PolicyRecordError escapes for any byte string. Signatures are checked for
    shape only (``decode_sealed_record`` returns them for verification).
    """
    return decode_sealed_record(data, max_bytes, max_cells=max_cells)[0]


def decode_signed_record(
    data: bytes, max_bytes: int = DEFAULT_MAX_BYTES, *, max_cells: int = DEFAULT_MAX_CELLS
) -> tuple[PolicyRecord, RecordSignature | None]:
    """``decode_record``, and the record's push signature (None when it has none), not yet verified."""
    return decode_sealed_record(data, max_bytes, max_cells=max_cells)[:2]


def decode_sealed_record(
    data: bytes, max_bytes: int = DEFAULT_MAX_BYTES, *, max_cells: int = DEFAULT_MAX_CELLS
) -> tuple[PolicyRecord, RecordSignature | None, OriginSignature | None]:
    """``decode_record``, and both signatures (None where absent), not yet verified."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedRecordError(f"record: expected bytes, got {_type_name(data)}")
    data = bytes(data)
    if len(data) > max_bytes:
        raise MalformedRecordError(f"record: {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    message = _unpack(data)
    if not isinstance(message, dict):
        raise MalformedRecordError(f"record: expected a msgpack map, got {_type_name(message)}")
    _check_schema(message)
    _check_keys(message, _WIRE_KEYS | {k for k in _SEALS if k in message})
    sig = parse_signature(message["signature"]) if "signature" in message else None
    origin_sig = parse_origin_signature(message["origin_signature"]) if "origin_signature" in message else None
    if message["dtype"] != DTYPE:
        raise MalformedRecordError(f"field 'dtype': expected {DTYPE!r}, got {_show(message['dtype'])}")
    rows, cols = _shape(message["shape"], max_cells)
    raw = _inflate(message["body"], rows * cols * 8)
    q = np.frombuffer(raw, dtype=DTYPE).reshape(rows, cols)
    header = {key: message[key] for key in _RECORD_KEYS}
    return record_from_header(header, q), sig, origin_sig
