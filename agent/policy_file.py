"""Policy records on disk: one ``.npz`` file per policy, written atomically, read strictly.

Container: a zip written by ``numpy.savez_compressed`` with exactly two members,

* ``q``    the Q-table, float64 little-endian ``(n_states, n_actions)``;
* ``meta`` a 1-D uint8 array holding UTF-8 JSON of the record header (``protocol.header_of``:
  ``schema``, ``policy_id`` and every header field),

so anyone can inspect a policy with ``numpy.load(path, allow_pickle=False)`` and
``json.loads(bytes(f["meta"]))``. Pickle is never used, in either direction.

The record rules (schema, field types, finite table, digest) live in ``protocol.policy_record``;
this module only adds what is specific to files: the zip/npy container, atomic replacement and
error messages that name the path. Every refusal is a ``PolicyFileError``; the ones that mirror a
record check are also the matching protocol error (e.g. ``PolicyFileDigestError`` is a
``DigestMismatchError``), so callers can catch either family.
"""
from __future__ import annotations

import io
import json
import os
import secrets
import zipfile
import zlib
from pathlib import Path
from typing import IO, Any, Final

import numpy as np
import numpy.lib.format as npy_format

from protocol.policy_record import (
    DTYPE,
    DigestMismatchError,
    LayoutMismatchError,
    MalformedRecordError,
    PolicyRecord,
    PolicyRecordError,
    SchemaVersionError,
    check_layout,
    header_of,
    record_from_header,
    verify_digest,
)

__all__ = [
    "DEFAULT_MAX_FILE_BYTES",
    "PolicyFileError",
    "PolicyFileMissingError",
    "PolicyFileCorruptError",
    "PolicyFileSchemaError",
    "PolicyFileLayoutError",
    "PolicyFileDigestError",
    "save_policy",
    "load_policy",
    "policy_summary",
]

# Bound on the file and on its members' declared uncompressed sizes: a policy is ~1 MB; this
# refuses a zip bomb or a stray huge file before anything is allocated for it.
DEFAULT_MAX_FILE_BYTES: Final = 256 * 2**20
_MEMBERS: Final = frozenset(("q.npy", "meta.npy"))
_NPY_MAX_HEADER: Final = 10_000


class PolicyFileError(ValueError):
    """A policy file could not be used; the message names the path and the failed check."""

    def __init__(self, path: os.PathLike[str] | str, problem: str) -> None:
        super().__init__(f"{os.fspath(path)}: {problem}")
        self.path = Path(path)
        self.problem = problem

    def __reduce__(self) -> tuple[type[PolicyFileError], tuple[Path, str]]:
        # Keeps the error picklable (e.g. across a process pool) despite the two-argument init.
        return (type(self), (self.path, self.problem))


class PolicyFileMissingError(PolicyFileError):
    """No file at the path (or it cannot be opened for reading)."""


class PolicyFileCorruptError(PolicyFileError, MalformedRecordError):
    """Truncated or corrupt container, missing member, bad JSON, wrong shape/dtype, bad field."""


class PolicyFileSchemaError(PolicyFileError, SchemaVersionError):
    """The file's record schema version is not the one this code implements."""


class PolicyFileLayoutError(PolicyFileError, LayoutMismatchError):
    """The file is valid but was learnt under another state/action layout."""


class PolicyFileDigestError(PolicyFileError, DigestMismatchError):
    """The content does not hash to the stored policy_id: file altered or damaged."""


def _file_error(path: Path, exc: PolicyRecordError) -> PolicyFileError:
    """The file-flavoured twin of a protocol error, keeping the protocol class in the MRO."""
    if isinstance(exc, SchemaVersionError):
        return PolicyFileSchemaError(path, f"wrong schema version: {exc}")
    if isinstance(exc, LayoutMismatchError):
        return PolicyFileLayoutError(path, str(exc))
    if isinstance(exc, DigestMismatchError):
        return PolicyFileDigestError(path, f"content digest does not match: file altered or damaged ({exc})")
    return PolicyFileCorruptError(path, f"invalid record: {exc}")


# ------------------------------------------------------------------------------------------ write


def _meta_bytes(rec: PolicyRecord) -> bytes:
    # allow_nan=False: records are finite by construction; this keeps the JSON standard anyway.
    return json.dumps(header_of(rec), sort_keys=True, allow_nan=False, ensure_ascii=False, indent=1).encode("utf-8")


def _write_npz(f: IO[bytes], rec: PolicyRecord) -> None:
    """Write the container into an open binary file (separate so tests can make it fail)."""
    np.savez_compressed(
        f,
        q=np.ascontiguousarray(rec.q, dtype=DTYPE),
        meta=np.frombuffer(_meta_bytes(rec), dtype=np.uint8),
    )


def _fsync_dir(directory: Path) -> None:
    """Make the rename itself durable; platforms without directory fds (Windows) skip it."""
    if not hasattr(os, "O_DIRECTORY"):
        return
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_policy(path: os.PathLike[str] | str, rec: PolicyRecord) -> None:
    """Write ``rec`` to ``path`` atomically: readers see the old file or the new one, never half.

    The data goes to a temporary file in the same directory (same filesystem, so the rename is
    atomic), is flushed and fsynced, then ``os.replace``d onto ``path``, and the directory is
    fsynced so the rename survives a power cut. On any failure the temporary file is removed and
    the previous file at ``path`` is untouched. A record whose digest does not verify is refused:
    it would be refused on load anyway, and writing it would destroy a good file.
    """
    target = Path(path)
    try:
        verify_digest(rec)
    except DigestMismatchError as exc:
        raise PolicyFileDigestError(target, f"refusing to write a record whose digest does not verify ({exc})") from None
    directory = target.parent
    tmp = directory / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    # os.open with 0o666 lets the umask decide the final mode, as for any normally created file.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            _write_npz(f, rec)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(directory)


# ------------------------------------------------------------------------------------------- read


def _read_members(path: Path, data: bytes, max_bytes: int) -> dict[str, bytes]:
    """The two members' raw .npy bytes; zip CRCs are checked by zipfile on read."""

    def corrupt(problem: str) -> PolicyFileCorruptError:
        return PolicyFileCorruptError(path, f"truncated or corrupt policy file: {problem}")

    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
            names = [info.filename for info in infos]
            if len(set(names)) != len(names):
                raise corrupt(f"duplicate zip members {sorted(names)}")
            missing = sorted(_MEMBERS - set(names))
            if missing:
                raise corrupt(f"missing member(s) {', '.join(m.removesuffix('.npy') for m in missing)}")
            extra = sorted(set(names) - _MEMBERS)
            if extra:
                raise corrupt(f"unexpected member(s) {', '.join(_short(n) for n in extra)}")
            declared = sum(info.file_size for info in infos)
            if declared > max_bytes:
                raise corrupt(f"members declare {declared} bytes uncompressed, limit is {max_bytes}")
            return {info.filename: zf.read(info) for info in infos}
    except PolicyFileCorruptError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, EOFError, OSError,
            ValueError, NotImplementedError, RuntimeError, KeyError, OverflowError) as exc:
        # Anything the zip reader raises means the bytes are not the container we wrote:
        # BadZipFile (no/short central directory, bad CRC), zlib.error, EOF inside a member,
        # RuntimeError (encrypted), NotImplementedError (unknown compression), ...
        raise corrupt(f"{type(exc).__name__}: {_short(str(exc))}") from None


def _short(text: str, limit: int = 120) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _parse_npy(path: Path, member: str, blob: bytes) -> tuple[tuple[int, ...], bool, np.dtype[Any], bytes]:
    """(shape, fortran_order, dtype, data bytes) of one .npy member, without allocating for a
    shape the header merely claims (numpy's own reader would)."""
    name = member.removesuffix(".npy")
    fp = io.BytesIO(blob)
    try:
        version = npy_format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = npy_format.read_array_header_1_0(fp, max_header_size=_NPY_MAX_HEADER)
        elif version == (2, 0):
            shape, fortran, dtype = npy_format.read_array_header_2_0(fp, max_header_size=_NPY_MAX_HEADER)
        else:
            raise ValueError(f"unsupported .npy format version {version}")
    except (ValueError, EOFError, OSError, SyntaxError, TypeError) as exc:
        raise PolicyFileCorruptError(path, f"member {name}: bad .npy header ({_short(str(exc))})") from None
    return tuple(shape), bool(fortran), dtype, blob[fp.tell():]


def _parse_table(path: Path, blob: bytes) -> np.ndarray:
    shape, fortran, dtype, body = _parse_npy(path, "q.npy", blob)
    if dtype != np.dtype(DTYPE):
        raise PolicyFileCorruptError(path, f"member q: expected dtype {DTYPE} (float64), got {dtype.str}")
    if len(shape) != 2 or min(shape) < 1:
        raise PolicyFileCorruptError(
            path, f"member q: expected shape (n_states, n_actions) with both >= 1, got {shape}"
        )
    expected = shape[0] * shape[1] * 8
    if len(body) != expected:
        raise PolicyFileCorruptError(
            path, f"member q: truncated or corrupt data, {len(body)} bytes for shape {shape} (expected {expected})"
        )
    return np.frombuffer(body, dtype=DTYPE).reshape(shape, order="F" if fortran else "C")


def _parse_meta(path: Path, blob: bytes) -> dict[str, Any]:
    shape, _, dtype, body = _parse_npy(path, "meta.npy", blob)
    if dtype != np.dtype(np.uint8) or len(shape) != 1 or shape[0] != len(body):
        raise PolicyFileCorruptError(
            path,
            f"member meta: expected a 1-D uint8 array of {len(body)} bytes, got dtype {dtype.str} shape {shape}",
        )

    def no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        keys = [k for k, _ in pairs]
        if len(set(keys)) != len(keys):
            raise ValueError(f"duplicate key(s) {sorted({k for k in keys if keys.count(k) > 1})}")
        return dict(pairs)

    def no_constants(name: str) -> Any:
        raise ValueError(f"non-standard JSON constant {name}")

    try:
        meta = json.loads(body.decode("utf-8"), object_pairs_hook=no_duplicates, parse_constant=no_constants)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise PolicyFileCorruptError(path, f"member meta: bad JSON ({_short(str(exc))})") from None
    if not isinstance(meta, dict):
        raise PolicyFileCorruptError(path, f"member meta: expected a JSON object, got {type(meta).__name__}")
    return meta


def load_policy(
    path: os.PathLike[str] | str,
    expected_layout: str | None = None,
    *,
    max_bytes: int = DEFAULT_MAX_FILE_BYTES,
) -> PolicyRecord:
    """Read, validate and return the record at ``path``; refuse anything not fully trustworthy.

    Checks: the file exists and fits ``max_bytes``; the zip is intact (CRC) with exactly the
    members ``q`` and ``meta``; ``q`` is a 2-D ``<f8`` table; ``meta`` is JSON; then the shared
    record checks (schema version, fields, finite table, digest), and finally the layout when
    ``expected_layout`` is given. Every refusal is a PolicyFileError naming path and check.
    """
    source = Path(path)
    try:
        size = source.stat().st_size
        if size > max_bytes:
            raise PolicyFileCorruptError(source, f"file is {size} bytes, limit is {max_bytes}")
        with open(source, "rb") as f:
            data = f.read(max_bytes + 1)  # read once: every check below sees the same bytes
    except FileNotFoundError:
        raise PolicyFileMissingError(source, "no such policy file") from None
    except OSError as exc:
        raise PolicyFileMissingError(source, f"cannot read policy file ({exc.strerror or exc})") from None
    if len(data) > max_bytes:
        raise PolicyFileCorruptError(source, f"file grew beyond the limit of {max_bytes} bytes while reading")

    members = _read_members(source, data, max_bytes)
    q = _parse_table(source, members["q.npy"])
    meta = _parse_meta(source, members["meta.npy"])
    try:
        rec = record_from_header(meta, q)
    except PolicyRecordError as exc:
        raise _file_error(source, exc) from None
    if expected_layout is not None:
        try:
            check_layout(rec, expected_layout)
        except PolicyRecordError as exc:
            # say what fixes it: the file names the preset it was trained with
            from .config import PRESETS
            hint = (f"; this file was trained with preset {rec.preset!r}: give --preset {rec.preset}"
                    if rec.preset in PRESETS else "")
            raise _file_error(source, type(exc)(f"{exc}{hint}")) from None
    return rec


def policy_summary(rec: PolicyRecord) -> dict[str, Any]:
    """JSON-friendly header of ``rec`` plus the table's shape and dtype (no table), for printing."""
    summary = header_of(rec)
    summary["shape"] = list(rec.shape)
    summary["dtype"] = DTYPE
    return summary
