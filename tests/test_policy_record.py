"""Policy record: digest, wire form, npz file, and every refusal path."""
from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import pickle
import sys
import zlib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

# The project is not necessarily pip-installed; make the source tree importable either way.
_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

from agent import policy_file  # noqa: E402
from agent.policy_file import (  # noqa: E402
    PolicyFileCorruptError,
    PolicyFileDigestError,
    PolicyFileError,
    PolicyFileLayoutError,
    PolicyFileMissingError,
    PolicyFileSchemaError,
    load_policy,
    policy_summary,
    save_policy,
)
from protocol import (  # noqa: E402
    HEADER_FIELDS,
    SCHEMA,
    DigestMismatchError,
    LayoutMismatchError,
    MalformedRecordError,
    PolicyRecord,
    PolicyRecordError,
    SchemaVersionError,
    check_layout,
    compute_policy_id,
    decode_record,
    encode_record,
    header_of,
    make_record,
    verify_digest,
)

LAYOUT = (
    "odvs-state/1 d=4,8,12,30,60,120,240 z=10,40,100,160,210,240 zt>=1 theta=8 phi=6; "
    "odvs-actions/1 v=0.08,0.2,0.5 w=-60,-30,0,30,60 dt=0.5"
)
PARENT = "sha256:" + "ab" * 32
GRANDPARENT = "sha256:" + "cd" * 32


def _table(shape: tuple[int, int] = (7680, 15), seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=shape)
    q[: shape[0] // 8] = 0.0  # untouched rows, as in a real partially trained table
    return q


def _record(q: np.ndarray | None = None, **overrides: Any) -> PolicyRecord:
    meta: dict[str, Any] = dict(
        parent=PARENT,
        lineage=(GRANDPARENT, PARENT),
        episodes=1200,
        episodes_total=5200,
        success=0.93,
        success_tests=100,
        camera_height_m=2.4,
        preset="paper",
        seed=12345,
        agent="va-03",
        created_unix=1_700_000_000.25,
        version=7,
        notes={"scenario": "lab", "targets": 4, "domain_rand": True, "lr": 0.1, "none": None},
    )
    meta.update(overrides)
    return make_record(_table() if q is None else q, LAYOUT, **meta)


@pytest.fixture(scope="module")
def rec() -> PolicyRecord:
    return _record()


@pytest.fixture(scope="module")
def small() -> PolicyRecord:
    return _record(_table((6, 3), seed=1))


def _repack(data: bytes, **changes: Any) -> bytes:
    """Re-encode a wire record with some keys changed (the value ``_DROP`` removes the key)."""
    message = msgpack.unpackb(data, raw=False)
    for key, value in changes.items():
        if value is _DROP:
            del message[key]
        else:
            message[key] = value
    return msgpack.packb(message, use_bin_type=True)


_DROP = object()


def _write_npz(path: Path, **members: Any) -> None:
    with open(path, "wb") as f:
        np.savez(f, **members)


def _members(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    with np.load(path, allow_pickle=False) as f:
        return np.array(f["q"]), json.loads(bytes(f["meta"]).decode("utf-8"))


def _meta_array(meta: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)


# --------------------------------------------------------------------------------- round trips


def test_wire_round_trip(rec: PolicyRecord) -> None:
    out = decode_record(encode_record(rec))
    assert out.policy_id == rec.policy_id
    assert np.array_equal(out.q, rec.q) and out.q.dtype == np.float64
    assert header_of(out) == header_of(rec)
    assert out == rec
    assert out.lineage == (GRANDPARENT, PARENT) and dict(out.notes) == dict(rec.notes)


def test_file_round_trip(tmp_path: Path, rec: PolicyRecord) -> None:
    path = tmp_path / "policy.npz"
    save_policy(path, rec)
    out = load_policy(path, expected_layout=LAYOUT)
    assert out == rec and out.policy_id == rec.policy_id
    assert out.q.tobytes() == rec.q.tobytes()
    assert header_of(out) == header_of(rec)
    # Anyone can open it with plain numpy and no pickle.
    q, meta = _members(path)
    assert np.array_equal(q, rec.q) and meta["policy_id"] == rec.policy_id and meta["schema"] == SCHEMA


def test_round_trip_of_minimal_record(tmp_path: Path) -> None:
    rec = make_record(np.zeros((1, 1)), "L", created_unix=0.0)
    assert rec.parent is None and rec.lineage == () and rec.episodes_total == 0 and rec.version == 1
    assert decode_record(encode_record(rec)) == rec
    save_policy(tmp_path / "p.npz", rec)
    assert load_policy(tmp_path / "p.npz") == rec


def test_save_overwrites_existing_file(tmp_path: Path, small: PolicyRecord) -> None:
    path = tmp_path / "p.npz"
    save_policy(path, small)
    newer = _record(_table((6, 3), seed=2), version=8)
    save_policy(path, newer)
    assert load_policy(path) == newer
    assert sorted(os.listdir(tmp_path)) == ["p.npz"]


def test_policy_summary_is_json_without_table(rec: PolicyRecord) -> None:
    summary = policy_summary(rec)
    text = json.dumps(summary)
    assert summary["shape"] == [7680, 15] and summary["dtype"] == "<f8"
    assert summary["policy_id"] == rec.policy_id and summary["notes"]["scenario"] == "lab"
    assert "q" not in summary and "body" not in summary and len(text) < 4000


def test_record_is_immutable(rec: PolicyRecord) -> None:
    with pytest.raises(ValueError):
        rec.q[0, 0] = 1.0
    with pytest.raises(TypeError):
        rec.notes["scenario"] = "other"  # type: ignore[index]
    with pytest.raises(dataclasses.FrozenInstanceError):
        rec.episodes = 3  # type: ignore[misc]


def test_record_copies_the_given_table() -> None:
    q = _table((4, 2))
    rec = make_record(q, LAYOUT)
    q[0, 0] = 99.0
    assert rec.q[0, 0] != 99.0
    verify_digest(rec)


# --------------------------------------------------------------------------------------- digest


def test_digest_changes_with_one_table_cell(rec: PolicyRecord) -> None:
    q = rec.q.copy()
    q[4000, 7] = np.nextafter(q[4000, 7], np.inf)  # the smallest possible change
    other = dataclasses.replace(rec, q=q)
    assert compute_policy_id(other) != rec.policy_id
    zeroed = rec.q.copy()
    zeroed[0, 0] = -0.0  # same value under ==, different bits
    assert compute_policy_id(dataclasses.replace(rec, q=zeroed)) != rec.policy_id


CHANGES: list[tuple[str, Any]] = [
    ("layout", LAYOUT + " "),
    ("parent", None),
    ("lineage", (PARENT,)),
    ("episodes", 1201),
    ("episodes_total", 5201),
    ("success", 0.94),
    ("success", None),
    ("success_tests", 101),
    ("camera_height_m", 2.5),
    ("camera_height_m", None),
    ("preset", "fast"),
    ("seed", 12346),
    ("seed", None),
    ("agent", "va-04"),
    ("agent", None),
    ("created_unix", 1_700_000_000.5),
    ("version", 8),
    ("notes", {"scenario": "lab2", "targets": 4, "domain_rand": True, "lr": 0.1, "none": None}),
    ("notes", {"scenario": "lab", "targets": 4.0, "domain_rand": True, "lr": 0.1, "none": None}),
    ("notes", {}),
]


@pytest.mark.parametrize(("name", "value"), CHANGES, ids=[f"{n}={v!r}"[:40] for n, v in CHANGES])
def test_digest_changes_with_each_metadata_field(rec: PolicyRecord, name: str, value: Any) -> None:
    changes: dict[str, Any] = {name: value}
    if name == "parent":
        changes["lineage"] = ()
    if name == "success" and value is None:
        changes["success_tests"] = None
    other = dataclasses.replace(rec, **changes)
    assert compute_policy_id(other) != rec.policy_id
    # ... and such an edit without re-digesting is caught.
    with pytest.raises(DigestMismatchError, match="content digest does not match"):
        verify_digest(other)


def test_digest_covers_every_header_field() -> None:
    assert {n for n, _ in CHANGES} == set(HEADER_FIELDS)


def test_digest_is_deterministic_and_independent_of_notes_order(rec: PolicyRecord) -> None:
    reordered = dict(reversed(list(rec.notes.items())))
    again = _record(notes=reordered)
    assert again.policy_id == rec.policy_id
    assert rec.policy_id.startswith("sha256:") and len(rec.policy_id) == 7 + 64


def test_digest_matches_documented_definition(small: PolicyRecord) -> None:
    """Recompute from the module docstring's recipe with nothing but hashlib and msgpack."""
    import hashlib

    header = {k: v for k, v in header_of(small).items() if k != "policy_id"}
    header = dict(sorted(header.items()))
    h = hashlib.sha256()
    h.update(msgpack.packb(header, use_bin_type=True))
    h.update(msgpack.packb([6, 3]))
    h.update(msgpack.packb("<f8"))
    h.update(small.q.astype("<f8").tobytes())
    assert "sha256:" + h.hexdigest() == small.policy_id


def test_int_valued_floats_are_normalised() -> None:
    a = make_record(np.zeros((2, 2)), "L", camera_height_m=2, created_unix=5, success=1, success_tests=3)
    b = make_record(np.zeros((2, 2)), "L", camera_height_m=2.0, created_unix=5.0, success=1.0, success_tests=3)
    assert isinstance(a.camera_height_m, float) and a.policy_id == b.policy_id


# ----------------------------------------------------------------------------- field validation


@pytest.mark.parametrize(
    ("changes", "fragment"),
    [
        ({"q": np.zeros(5)}, "'q'"),
        ({"q": np.zeros((0, 15))}, "'q'"),
        ({"q": np.zeros((2, 2), dtype=np.float32)}, "float64"),
        ({"q": [[0.0]]}, "numpy array"),
        ({"layout": ""}, "'layout'"),
        ({"episodes": -1}, "'episodes'"),
        ({"episodes": True}, "'episodes': expected int, got bool"),
        ({"episodes_total": 10}, "episodes_total"),
        ({"success": 1.5}, "'success'"),
        ({"success": math.nan}, "'success'"),
        ({"success": None}, "success_tests"),
        ({"success_tests": 0}, "'success_tests'"),
        ({"camera_height_m": -1.0}, "camera_height_m"),
        ({"version": 0}, "'version'"),
        ({"seed": 2**64}, "'seed'"),
        ({"parent": "sha256:xyz"}, "'parent'"),
        ({"lineage": (PARENT,), "parent": GRANDPARENT}, "lineage"),
        ({"lineage": (PARENT, PARENT)}, "twice"),
        ({"parent": None}, "lineage"),
        ({"notes": {"k": [1, 2]}}, "notes['k']"),
        ({"notes": {1: "x"}}, "keys must be str"),
        ({"preset": "\udc80"}, "'preset'"),
        ({"created_unix": math.inf}, "'created_unix'"),
    ],
)
def test_invalid_fields_are_refused(small: PolicyRecord, changes: dict[str, Any], fragment: str) -> None:
    with pytest.raises(MalformedRecordError) as info:
        dataclasses.replace(small, **changes)
    assert fragment in str(info.value)


def test_non_finite_table_is_refused_everywhere(tmp_path: Path, small: PolicyRecord) -> None:
    bad = small.q.copy()
    bad[2, 1] = np.inf
    with pytest.raises(MalformedRecordError, match=r"non-finite value\(s\), first at \[2, 1\]"):
        make_record(bad, LAYOUT)
    with pytest.raises(MalformedRecordError, match="non-finite"):
        make_record(np.full((3, 3), np.nan), LAYOUT)
    # On the wire ...
    data = _repack(encode_record(small), body=zlib.compress(bad.astype("<f8").tobytes()))
    with pytest.raises(MalformedRecordError, match="non-finite"):
        decode_record(data)
    # ... and in a file.
    path = tmp_path / "p.npz"
    save_policy(path, small)
    _, meta = _members(path)
    _write_npz(path, q=bad, meta=_meta_array(meta))
    with pytest.raises(PolicyFileCorruptError, match="non-finite") as info:
        load_policy(path)
    assert str(path) in str(info.value)


# ------------------------------------------------------------------------------ wire refusals


def test_decode_wrong_schema_version(small: PolicyRecord) -> None:
    with pytest.raises(SchemaVersionError) as info:
        decode_record(_repack(encode_record(small), schema="odvs-policy/2"))
    assert "odvs-policy/2" in str(info.value) and SCHEMA in str(info.value)


def test_decode_schema_is_checked_before_fields(small: PolicyRecord) -> None:
    """A future version with other fields must read as a version problem."""
    data = msgpack.packb({"schema": "odvs-policy/9", "whatever": 1})
    with pytest.raises(SchemaVersionError, match="odvs-policy/9"):
        decode_record(data)


def test_decode_digest_mismatch(small: PolicyRecord) -> None:
    with pytest.raises(DigestMismatchError, match="content digest does not match"):
        decode_record(_repack(encode_record(small), episodes=small.episodes + 1))
    q = small.q.copy()
    q[0, 0] += 1.0
    with pytest.raises(DigestMismatchError):
        decode_record(_repack(encode_record(small), body=zlib.compress(q.tobytes())))


def test_decode_oversized_input(small: PolicyRecord) -> None:
    data = encode_record(small)
    assert decode_record(data, max_bytes=len(data)) == small
    with pytest.raises(MalformedRecordError, match=f"{len(data)} bytes exceeds the limit of {len(data) - 1}"):
        decode_record(data, max_bytes=len(data) - 1)
    with pytest.raises(MalformedRecordError, match="exceeds the limit"):
        decode_record(b"\x00" * (16 * 2**20 + 1))


def test_decode_zlib_bomb(small: PolicyRecord) -> None:
    bomb = zlib.compress(b"\x00" * (64 * 2**20), 9)  # 64 MiB of zeros in ~64 KiB
    assert len(bomb) < 100_000
    with pytest.raises(MalformedRecordError, match="decompresses to more than the 144 bytes"):
        decode_record(_repack(encode_record(small), body=bomb))


def test_decode_refuses_shape_beyond_cell_limit(small: PolicyRecord) -> None:
    data = _repack(encode_record(small), shape=[2**31, 2**31])
    with pytest.raises(MalformedRecordError, match="exceeds the limit"):
        decode_record(data)
    with pytest.raises(MalformedRecordError, match="exceeds the limit 17"):
        decode_record(encode_record(small), max_cells=17)


@pytest.mark.parametrize(
    ("changes", "fragment"),
    [
        ({"shape": [18]}, "'shape'"),
        ({"shape": [6, 0]}, "'shape'"),
        ({"shape": [-6, -3]}, "'shape'"),
        ({"shape": [True, 18]}, "'shape'"),
        ({"shape": "6x3"}, "'shape'"),
        ({"shape": [3, 6]}, "digest"),  # same bytes, other shape: the digest covers the shape
        ({"shape": [6, 4]}, "decompresses to 144 bytes, the shape implies 192"),
        ({"dtype": "<f4"}, "'dtype': expected '<f8', got '<f4'"),
        ({"dtype": ">f8"}, "'dtype'"),
        ({"body": "text"}, "'body': expected bin"),
        ({"body": b"not zlib"}, "not a valid zlib stream"),
        ({"body": zlib.compress(b"\0" * 144)[:-6]}, "truncated"),
        ({"body": zlib.compress(b"\0" * 144) + b"xx"}, "stray byte"),
        ({"body": zlib.compress(b"\0" * 100)}, "decompresses to 100 bytes"),
        ({"episodes": "12"}, "'episodes': expected int, got str"),
        ({"episodes": 1.5}, "'episodes'"),
        ({"lineage": "abc"}, "'lineage'"),
        ({"notes": [1]}, "'notes'"),
        ({"policy_id": "md5:00"}, "'policy_id'"),
        ({"layout": None}, "'layout'"),
        ({"created_unix": "now"}, "'created_unix'"),
        ({"schema": _DROP}, "'schema': missing"),
        ({"notes": _DROP}, "missing field(s): notes"),
        ({"body": _DROP, "shape": _DROP}, "missing field(s): body, shape"),
        ({"extra": 1}, "unexpected field(s): 'extra'"),
    ],
)
def test_decode_refuses_bad_fields(small: PolicyRecord, changes: dict[str, Any], fragment: str) -> None:
    with pytest.raises(PolicyRecordError) as info:
        decode_record(_repack(encode_record(small), **changes))
    assert fragment in str(info.value)


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        ("a string", "expected bytes, got str"),
        (None, "expected bytes, got NoneType"),
        (b"", "not a msgpack record"),
        (b"\xc1", "not a msgpack record"),
        (msgpack.packb([1, 2, 3]), "expected a msgpack map, got list"),
        (msgpack.packb({"schema": SCHEMA}) + b"\x00", "not a msgpack record"),
        (msgpack.packb({1: 2}), "not a msgpack record"),
        (msgpack.packb({"schema": SCHEMA}), "missing field(s)"),
    ],
)
def test_decode_refuses_non_records(data: Any, fragment: str) -> None:
    with pytest.raises(MalformedRecordError) as info:
        decode_record(data)
    assert fragment in str(info.value)


def _with_duplicate(data: bytes, key: str, first: Any, *, inside: str | None = None) -> bytes:
    """``data`` (a wire record) re-packed with ``key`` written twice, ``first`` and then its real
    value (with ``inside``: twice in the nested map of that field). A last-one-wins reader sees the
    real record, so only a refusal of the repeated key keeps the ``first`` value out."""
    packer = msgpack.Packer(use_bin_type=True)

    def pack_map(items: dict[str, Any], dup: str | None = None) -> bytes:
        body = b"".join(packer.pack(k) + (items[k] if k == inside else packer.pack(items[k])) for k in items)
        if dup is None:
            return packer.pack_map_header(len(items)) + body
        return packer.pack_map_header(len(items) + 1) + packer.pack(dup) + packer.pack(first) + body

    message = msgpack.unpackb(data, raw=False)
    if inside is None:
        return pack_map(message, key)
    message[inside] = pack_map(message[inside], key)  # already packed: written as it is
    return pack_map(message)


@pytest.mark.parametrize(("key", "first"), [("preset", "anything at all"), ("preset", 12), ("episodes", -1),
                                            ("schema", "odvs-policy/9"), ("policy_id", "sha256:" + "0" * 64),
                                            ("body", b"not zlib")])
def test_decode_refuses_a_duplicate_key(small: PolicyRecord, key: str, first: Any) -> None:
    data = _with_duplicate(encode_record(small), key, first)
    assert msgpack.unpackb(data, raw=False)[key] == msgpack.unpackb(encode_record(small), raw=False)[key]
    with pytest.raises(MalformedRecordError, match=f"duplicate map key '{key}'"):
        decode_record(data)


def test_decode_refuses_a_duplicate_key_in_a_nested_map(small: PolicyRecord) -> None:
    data = _with_duplicate(encode_record(small), "scenario", "elsewhere", inside="notes")
    assert msgpack.unpackb(data, raw=False)["notes"]["scenario"] == "lab"  # last one wins: the real notes
    with pytest.raises(MalformedRecordError, match="duplicate map key 'scenario'"):
        decode_record(data)


def test_decode_accepts_bytearray_and_memoryview(small: PolicyRecord) -> None:
    data = encode_record(small)
    assert decode_record(bytearray(data)) == small
    assert decode_record(memoryview(data)) == small


def test_check_layout(small: PolicyRecord) -> None:
    check_layout(small, LAYOUT)
    other = LAYOUT.replace("theta=8", "theta=12")
    with pytest.raises(LayoutMismatchError) as info:
        check_layout(small, other)
    assert LAYOUT in str(info.value) and other in str(info.value)


# ------------------------------------------------------------------------------ file refusals


@pytest.fixture()
def saved(tmp_path: Path, small: PolicyRecord) -> Path:
    path = tmp_path / "policy.npz"
    save_policy(path, small)
    return path


def test_load_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.npz"
    with pytest.raises(PolicyFileMissingError) as info:
        load_policy(path)
    assert str(path) in str(info.value) and "no such policy file" in str(info.value)


def test_load_wrong_schema_version(saved: Path) -> None:
    q, meta = _members(saved)
    meta["schema"] = "odvs-policy/2"
    _write_npz(saved, q=q, meta=_meta_array(meta))
    with pytest.raises(PolicyFileSchemaError) as info:
        load_policy(saved)
    assert isinstance(info.value, SchemaVersionError) and isinstance(info.value, PolicyFileError)
    assert str(saved) in str(info.value) and "odvs-policy/2" in str(info.value) and SCHEMA in str(info.value)


def test_load_layout_mismatch(saved: Path, small: PolicyRecord) -> None:
    other = LAYOUT.replace("dt=0.5", "dt=0.25")
    with pytest.raises(PolicyFileLayoutError) as info:
        load_policy(saved, expected_layout=other)
    assert isinstance(info.value, LayoutMismatchError)
    assert str(saved) in str(info.value) and LAYOUT in str(info.value) and other in str(info.value)
    assert load_policy(saved, expected_layout=LAYOUT) == small


def test_load_digest_mismatch_after_flipping_a_table_byte(saved: Path) -> None:
    q, meta = _members(saved)
    raw = bytearray(q.astype("<f8").tobytes())
    raw[37] ^= 0x01
    altered = np.frombuffer(bytes(raw), dtype="<f8").reshape(q.shape)
    _write_npz(saved, q=altered, meta=_meta_array(meta))  # a well-formed zip with a changed table
    with pytest.raises(PolicyFileDigestError) as info:
        load_policy(saved)
    assert isinstance(info.value, DigestMismatchError)
    assert "content digest does not match: file altered or damaged" in str(info.value)
    assert str(saved) in str(info.value)


def test_load_digest_mismatch_after_editing_metadata(saved: Path) -> None:
    q, meta = _members(saved)
    meta["success"] = 1.0
    _write_npz(saved, q=q, meta=_meta_array(meta))
    with pytest.raises(PolicyFileDigestError, match="file altered or damaged"):
        load_policy(saved)


def test_load_raw_byte_flips_are_refused_or_harmless(saved: Path, small: PolicyRecord) -> None:
    """Flipping a byte anywhere either is refused or hits a byte zip ignores (e.g. a timestamp)."""
    data = saved.read_bytes()
    refused = 0
    offsets = range(0, len(data), max(1, len(data) // 40))
    for offset in offsets:
        damaged = bytearray(data)
        damaged[offset] ^= 0xFF
        saved.write_bytes(bytes(damaged))
        try:
            out = load_policy(saved)
        except PolicyFileError as exc:
            assert str(saved) in str(exc)
            refused += 1
        else:
            assert out == small, offset
    assert refused >= 0.75 * len(offsets)  # zip headers do hold a few unchecked bytes, not many


def test_load_truncated_file(saved: Path) -> None:
    data = saved.read_bytes()
    lengths = sorted({0, 1, 4, 22, 30, 100, len(data) // 3, len(data) // 2, len(data) - 22, len(data) - 1})
    lengths += list(range(0, len(data), 53))
    for n in lengths:
        saved.write_bytes(data[:n])
        with pytest.raises(PolicyFileCorruptError) as info:
            load_policy(saved)
        message = str(info.value)
        assert "truncated or corrupt" in message and str(saved) in message, (n, message)


def test_load_garbage(saved: Path) -> None:
    saved.write_bytes(np.random.default_rng(3).bytes(5000))
    with pytest.raises(PolicyFileCorruptError, match="truncated or corrupt"):
        load_policy(saved)
    saved.write_text("this is not a policy\n")
    with pytest.raises(PolicyFileCorruptError, match="truncated or corrupt"):
        load_policy(saved)


@pytest.mark.parametrize("keep", ["q", "meta"])
def test_load_missing_member(saved: Path, keep: str) -> None:
    q, meta = _members(saved)
    members = {"q": q, "meta": _meta_array(meta)}
    _write_npz(saved, **{keep: members[keep]})
    gone = "meta" if keep == "q" else "q"
    with pytest.raises(PolicyFileCorruptError, match=f"missing member\\(s\\) {gone}"):
        load_policy(saved)


def test_load_extra_member(saved: Path) -> None:
    q, meta = _members(saved)
    _write_npz(saved, q=q, meta=_meta_array(meta), spare=np.zeros(3))
    with pytest.raises(PolicyFileCorruptError, match="unexpected member"):
        load_policy(saved)


@pytest.mark.parametrize(
    ("q", "fragment"),
    [
        (np.zeros(18), "member q: expected shape"),
        (np.zeros((6, 3), dtype=np.float32), "member q: expected dtype <f8 (float64), got <f4"),
        (np.zeros((6, 3), dtype=">f8"), "got >f8"),
        (np.zeros((6, 3), dtype=np.int64), "got <i8"),
        (np.array(["x"]), "member q: expected dtype"),
    ],
)
def test_load_wrong_shape_or_dtype(saved: Path, q: np.ndarray, fragment: str) -> None:
    _, meta = _members(saved)
    _write_npz(saved, q=q, meta=_meta_array(meta))
    with pytest.raises(PolicyFileCorruptError) as info:
        load_policy(saved)
    assert fragment in str(info.value)


def test_load_refuses_pickled_member(saved: Path) -> None:
    _, meta = _members(saved)
    with open(saved, "wb") as f:
        np.savez(f, q=np.array([{"evil": 1}], dtype=object), meta=_meta_array(meta))
    with pytest.raises(PolicyFileCorruptError, match="member q"):
        load_policy(saved)


def test_load_accepts_fortran_order_table(saved: Path, small: PolicyRecord) -> None:
    _, meta = _members(saved)
    _write_npz(saved, q=np.asfortranarray(small.q), meta=_meta_array(meta))
    assert load_policy(saved) == small


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("{not json", "bad JSON"),
        ('{"a": 1, "a": 2}', "duplicate key"),
        ('{"success": NaN}', "non-standard JSON constant NaN"),
        ("[1, 2]", "expected a JSON object, got list"),
        ("[" * 100_000, "bad JSON"),
    ],
)
def test_load_bad_json(saved: Path, text: str, fragment: str) -> None:
    q, _ = _members(saved)
    _write_npz(saved, q=q, meta=np.frombuffer(text.encode(), dtype=np.uint8))
    with pytest.raises(PolicyFileCorruptError) as info:
        load_policy(saved)
    assert fragment in str(info.value) and str(saved) in str(info.value)


def test_load_bad_utf8_and_bad_meta_dtype(saved: Path) -> None:
    q, _ = _members(saved)
    _write_npz(saved, q=q, meta=np.frombuffer(b"\xff\xfe{}", dtype=np.uint8))
    with pytest.raises(PolicyFileCorruptError, match="bad JSON"):
        load_policy(saved)
    _write_npz(saved, q=q, meta=np.zeros(4, dtype=np.int32))
    with pytest.raises(PolicyFileCorruptError, match="member meta: expected a 1-D uint8 array"):
        load_policy(saved)


def test_load_oversized_file(saved: Path) -> None:
    size = saved.stat().st_size
    with pytest.raises(PolicyFileCorruptError, match=f"file is {size} bytes, limit is 100"):
        load_policy(saved, max_bytes=100)


def test_load_zip_bomb_member(tmp_path: Path, small: PolicyRecord) -> None:
    path = tmp_path / "bomb.npz"
    _, meta = _members_of(tmp_path, small)
    with open(path, "wb") as f:
        np.savez_compressed(f, q=np.zeros((2048, 2048)), meta=_meta_array(meta))  # 32 MiB of zeros
    assert path.stat().st_size < 1_000_000
    with pytest.raises(PolicyFileCorruptError, match="uncompressed, limit is"):
        load_policy(path, max_bytes=16 * 2**20)


def _members_of(tmp_path: Path, rec: PolicyRecord) -> tuple[np.ndarray, dict[str, Any]]:
    path = tmp_path / "ref.npz"
    save_policy(path, rec)
    return _members(path)


def test_file_errors_are_picklable(tmp_path: Path) -> None:
    try:
        load_policy(tmp_path / "nope.npz")
    except PolicyFileError as exc:
        again = pickle.loads(pickle.dumps(exc))
        assert type(again) is type(exc) and str(again) == str(exc) and again.path == exc.path
    else:
        pytest.fail("missing file was accepted")


# --------------------------------------------------------------------------------- atomic save


def _only(directory: Path) -> list[str]:
    return sorted(os.listdir(directory))


def test_save_refuses_record_with_bad_digest(tmp_path: Path, small: PolicyRecord) -> None:
    forged = dataclasses.replace(small, episodes=small.episodes + 1)
    path = tmp_path / "p.npz"
    with pytest.raises(PolicyFileDigestError, match="refusing to write"):
        save_policy(path, forged)
    assert _only(tmp_path) == []


def test_save_keeps_old_file_when_replace_fails(
    tmp_path: Path, small: PolicyRecord, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "p.npz"
    save_policy(path, small)
    before = path.read_bytes()

    def broken_replace(src: Any, dst: Any) -> None:
        raise OSError("simulated crash before rename")

    monkeypatch.setattr(policy_file.os, "replace", broken_replace)
    with pytest.raises(OSError, match="simulated crash"):
        save_policy(path, _record(_table((6, 3), seed=9)))
    monkeypatch.undo()
    assert path.read_bytes() == before and load_policy(path) == small
    assert _only(tmp_path) == ["p.npz"]


def test_save_keeps_old_file_when_writer_dies_midway(
    tmp_path: Path, small: PolicyRecord, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "p.npz"
    save_policy(path, small)
    before = path.read_bytes()
    real_writer = policy_file._write_npz

    def dying_writer(f: Any, rec: PolicyRecord) -> None:
        buffer = io.BytesIO()
        real_writer(buffer, rec)
        f.write(buffer.getvalue()[: len(buffer.getvalue()) // 2])  # half a file, then the crash
        raise KeyboardInterrupt

    monkeypatch.setattr(policy_file, "_write_npz", dying_writer)
    with pytest.raises(KeyboardInterrupt):
        save_policy(path, _record(_table((6, 3), seed=9)))
    monkeypatch.undo()
    assert path.read_bytes() == before and load_policy(path) == small
    assert _only(tmp_path) == ["p.npz"]


def test_save_keeps_old_file_when_fsync_fails(
    tmp_path: Path, small: PolicyRecord, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "p.npz"
    save_policy(path, small)
    before = path.read_bytes()

    def failing_fsync(fd: int) -> None:
        raise OSError("simulated disk error")

    monkeypatch.setattr(policy_file.os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="simulated disk error"):
        save_policy(path, _record(_table((6, 3), seed=9)))
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert _only(tmp_path) == ["p.npz"]


def test_save_to_new_path_failing_leaves_nothing(
    tmp_path: Path, small: PolicyRecord, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken_replace(src: Any, dst: Any) -> None:
        raise OSError("simulated crash before rename")

    monkeypatch.setattr(policy_file.os, "replace", broken_replace)
    with pytest.raises(OSError):
        save_policy(tmp_path / "new.npz", small)
    assert _only(tmp_path) == []


# ------------------------------------------------------------------------------------ properties

_FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_SMALL = _record(_table((6, 3), seed=1))
_SMALL_WIRE = encode_record(_SMALL)


@_FUZZ
@given(st.binary(max_size=2048))
def test_decode_arbitrary_bytes_only_raises_record_errors(data: bytes) -> None:
    try:
        out = decode_record(data)
    except PolicyRecordError:
        return
    verify_digest(out)  # anything accepted must be genuinely valid


_scalars = st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=8) | st.binary(
    max_size=8
)
_values = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=6,
)


@_FUZZ
@given(st.dictionaries(st.sampled_from(sorted(msgpack.unpackb(_SMALL_WIRE))), _values, max_size=6))
def test_decode_structured_garbage_only_raises_record_errors(changes: dict[str, Any]) -> None:
    """Valid record with some fields replaced by arbitrary msgpack values: reaches deep checks."""
    try:
        data = _repack(_SMALL_WIRE, **changes)
    except (OverflowError, ValueError, TypeError):
        return  # not representable in msgpack at all
    try:
        out = decode_record(data)
    except PolicyRecordError:
        return
    assert out == _SMALL  # only a no-op change can pass


@_FUZZ
@given(
    st.lists(st.tuples(st.integers(0, len(_SMALL_WIRE) - 1), st.integers(0, 255)), min_size=1, max_size=6),
    st.integers(0, len(_SMALL_WIRE)),
)
def test_mutated_wire_record_is_refused_or_identical(edits: list[tuple[int, int]], cut: int) -> None:
    data = bytearray(_SMALL_WIRE)
    for offset, value in edits:
        data[offset] = value
    for candidate in (bytes(data), bytes(data[:cut])):
        try:
            out = decode_record(candidate)
        except PolicyRecordError:
            continue
        assert out == _SMALL and out.q.tobytes() == _SMALL.q.tobytes()


def _npz_bytes(rec: PolicyRecord) -> bytes:
    buffer = io.BytesIO()
    policy_file._write_npz(buffer, rec)
    return buffer.getvalue()


_FILE_BYTES = _npz_bytes(_SMALL)


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def test_file_bytes_reference_loads(fuzz_dir: Path) -> None:
    (fuzz_dir / "ref.npz").write_bytes(_FILE_BYTES)
    assert load_policy(fuzz_dir / "ref.npz") == _SMALL


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, len(_FILE_BYTES) - 1), st.integers(0, 255)), min_size=1, max_size=4),
    st.integers(0, len(_FILE_BYTES)),
)
def test_mutated_file_is_refused_or_identical(fuzz_dir: Path, edits: list[tuple[int, int]], cut: int) -> None:
    data = bytearray(_FILE_BYTES)
    for offset, value in edits:
        data[offset] = value
    path = fuzz_dir / "mutated.npz"
    for candidate in (bytes(data), bytes(data[:cut])):
        path.write_bytes(candidate)
        try:
            out = load_policy(path)
        except PolicyFileError as exc:
            assert str(path) in str(exc)
            continue
        assert out == _SMALL


def test_protocol_does_not_import_agent_or_simworld() -> None:
    """The wire contract must stay usable without the agent or simulator installed."""
    import subprocess

    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import protocol, protocol.policy_record; "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('agent', 'simworld')); "
        "sys.exit(', '.join(bad) if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code, str(_ROOT)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
