"""The wire contract: record formats shared by agents, simulator and bridge.

Depends only on numpy, msgpack, msgspec and the standard library, so any component (or
another implementation) can use it without pulling in the agent or the simulator.
"""
from .policy_record import (
    DEFAULT_MAX_BYTES,
    DEFAULT_MAX_CELLS,
    DTYPE,
    HEADER_FIELDS,
    SCHEMA,
    DigestMismatchError,
    LayoutMismatchError,
    MalformedRecordError,
    NoteValue,
    PolicyRecord,
    PolicyRecordError,
    SchemaVersionError,
    check_layout,
    compute_policy_id,
    decode_record,
    encode_record,
    header_of,
    make_record,
    record_from_header,
    verify_digest,
)

__all__ = [
    "DEFAULT_MAX_BYTES",
    "DEFAULT_MAX_CELLS",
    "DTYPE",
    "HEADER_FIELDS",
    "SCHEMA",
    "DigestMismatchError",
    "LayoutMismatchError",
    "MalformedRecordError",
    "NoteValue",
    "PolicyRecord",
    "PolicyRecordError",
    "SchemaVersionError",
    "check_layout",
    "compute_policy_id",
    "decode_record",
    "encode_record",
    "header_of",
    "make_record",
    "record_from_header",
    "verify_digest",
]
