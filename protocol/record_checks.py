"""The errors every policy-record reader raises, and the small checks the record and its
signatures share (``protocol.policy_record``, ``protocol.record_signatures``)."""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = [
    "PolicyRecordError",
    "SchemaVersionError",
    "MalformedRecordError",
    "DigestMismatchError",
    "LayoutMismatchError",
    "SignatureError",
    "UnsignedRecordError",
    "BadSignatureError",
    "SupersededPushError",
]


# ----------------------------------------------------------------------------------------- errors


class PolicyRecordError(ValueError):
    """Base of every refusal of a policy record; callers can catch this one class."""


class SchemaVersionError(PolicyRecordError):
    """The record declares a schema version this code does not implement."""


class MalformedRecordError(PolicyRecordError):
    """The bytes or fields do not form a valid record (type, range, size, encoding)."""


class DigestMismatchError(PolicyRecordError):
    """The content does not hash to its policy_id: altered, damaged, or built incorrectly."""


class LayoutMismatchError(PolicyRecordError):
    """The record is valid but its state/action layout is not the one the caller uses."""


class SignatureError(PolicyRecordError):
    """The record is valid but its signature is missing where one is required, or does not verify."""


class UnsignedRecordError(SignatureError):
    """A record that must be signed (a pushed one, on an agent that requires signed pushes) is not."""


class BadSignatureError(SignatureError):
    """The signature is by an unknown key, does not verify, or the record is under a wrong origin."""


class SupersededPushError(SignatureError):
    """A signed push older than the newest push this receiver holds: a replay, or a push the
    operator has since replaced."""


def _show(value: object, limit: int = 80) -> str:
    """repr() cut to ``limit`` characters, so hostile input cannot flood an error message."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _type_name(value: object) -> str:
    return type(value).__name__


def _check_keys(header: Mapping[Any, Any], expected: frozenset[str]) -> None:
    missing = sorted(expected - header.keys())
    if missing:
        raise MalformedRecordError(f"missing field(s): {', '.join(missing)}")
    extra = sorted(_show(k, 40) for k in header.keys() - expected)
    if extra:
        raise MalformedRecordError(f"unexpected field(s): {', '.join(extra)}")
