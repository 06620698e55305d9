"""The two signatures a wire policy record may carry, as data: what each covers and how it travels.

Both live in the wire map beside the record's fields, **outside the digest** (the ``policy_id``
they sign covers every header field and every table bit), so signing never changes a record's id
and the ``.npz`` file form carries neither. The cryptography and the keys are the ``security``
package's; this module only fixes the bytes.

``signature``: the site's push signature (``odvs-site`` holds the Ed25519 key)
    A map of exactly ``alg`` (``"ed25519"``), ``key_id`` (16 lowercase hex digits naming the
    signing key, ``signing_key_id``), ``signed_at_ms`` (int, the signer's clock in milliseconds
    since the Unix epoch: the push's epoch) and ``sig`` (bin, 64 bytes): Ed25519 over
    ``signed_message(policy_id, signed_at_ms)`` = ``b"odvs-policy-signature/2\\n" + policy_id +
    b"\\n" + decimal signed_at_ms``. The time is signed, so a push cannot be passed off as newer
    than it is: a receiver keeps the newest push it has seen and refuses older ones.

``origin_signature``: the origin agent's signature (its node key, certified by the site CA)
    A map of exactly ``alg`` (``"ecdsa-p256-sha256"``), ``cert`` (bin: the signer's X.509 node
    certificate, DER, at most ``MAX_CERT_BYTES``) and ``sig`` (bin: a DER ECDSA signature, at most
    ``MAX_ECDSA_SIG_BYTES``) over ``origin_message(policy_id)`` = ``b"odvs-origin-signature/1\\n" +
    policy_id``. The certificate travels with the record, so a relayed or replied record carries
    its proof: a receiver checks that the site CA issued the certificate, that it is valid now,
    that its role (OU) is ``agent`` and that its name (CN) is the record's ``agent`` field, which
    the digest covers. So nobody but the origin can make a record in the origin's name, nor raise
    the version of one.

Decoding checks only the shapes (``parse_signature``, ``parse_origin_signature``); verifying is the
receiver's (``security.authority.PushVerifier``, ``security.origin.OriginVerifier``).
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from typing import Any, Final

from .record_checks import MalformedRecordError, _check_keys, _show, _type_name

__all__ = [
    "SIGNATURE_ALG",
    "SIGNED_DOMAIN",
    "ORIGIN_ALG",
    "ORIGIN_DOMAIN",
    "MAX_CERT_BYTES",
    "MAX_ECDSA_SIG_BYTES",
    "RecordSignature",
    "OriginSignature",
    "signed_message",
    "origin_message",
    "signing_key_id",
    "parse_signature",
    "parse_origin_signature",
]

SIGNATURE_ALG: Final = "ed25519"
SIGNED_DOMAIN: Final = b"odvs-policy-signature/2\n"  # domain separation: the site key signs nothing else
ORIGIN_ALG: Final = "ecdsa-p256-sha256"
ORIGIN_DOMAIN: Final = b"odvs-origin-signature/1\n"  # never a TLS handshake's or another message's bytes
MAX_CERT_BYTES: Final = 4096  # an odvs-site node certificate is ~700 bytes of DER
MAX_ECDSA_SIG_BYTES: Final = 72  # DER of two 256-bit integers: at most 72 bytes
_MAX_SIGNED_AT_MS: Final = 2**53  # exact in every JSON reader
_SIGNATURE_KEYS: Final = frozenset(("alg", "key_id", "signed_at_ms", "sig"))
_ORIGIN_KEYS: Final = frozenset(("alg", "cert", "sig"))
_KEY_ID_RE: Final = re.compile(r"[0-9a-f]{16}\Z")


@dataclass(frozen=True)
class RecordSignature:
    """The ``signature`` field: the site key's Ed25519 signature over the policy_id and the signing
    time (see the module docstring)."""

    alg: str
    key_id: str
    sig: bytes
    signed_at_ms: int

    def __post_init__(self) -> None:
        if self.alg != SIGNATURE_ALG:
            raise MalformedRecordError(f"field 'signature.alg': expected {SIGNATURE_ALG!r}, got {_show(self.alg)}")
        if not isinstance(self.key_id, str) or not _KEY_ID_RE.match(self.key_id):
            raise MalformedRecordError(f"field 'signature.key_id': expected 16 lowercase hex digits, got "
                                       f"{_show(self.key_id)}")
        if not isinstance(self.sig, bytes) or len(self.sig) != 64:
            shown = f"{len(self.sig)} bytes" if isinstance(self.sig, bytes) else _type_name(self.sig)
            raise MalformedRecordError(f"field 'signature.sig': expected bin of 64 bytes, got {shown}")
        if type(self.signed_at_ms) is not int or not 0 <= self.signed_at_ms <= _MAX_SIGNED_AT_MS:
            raise MalformedRecordError(f"field 'signature.signed_at_ms': expected an int in [0, 2^53], got "
                                       f"{_show(self.signed_at_ms)}")

    def to_wire(self) -> dict[str, Any]:
        return {"alg": self.alg, "key_id": self.key_id, "signed_at_ms": self.signed_at_ms, "sig": self.sig}


@dataclass(frozen=True)
class OriginSignature:
    """The ``origin_signature`` field: the origin agent's ECDSA signature and its certificate."""

    alg: str
    cert: bytes
    sig: bytes

    def __post_init__(self) -> None:
        if self.alg != ORIGIN_ALG:
            raise MalformedRecordError(f"field 'origin_signature.alg': expected {ORIGIN_ALG!r}, got {_show(self.alg)}")
        for name, value, limit in (("cert", self.cert, MAX_CERT_BYTES), ("sig", self.sig, MAX_ECDSA_SIG_BYTES)):
            if not isinstance(value, bytes) or not 8 <= len(value) <= limit:
                shown = f"{len(value)} bytes" if isinstance(value, bytes) else _type_name(value)
                raise MalformedRecordError(f"field 'origin_signature.{name}': expected bin of 8 to {limit} bytes, "
                                           f"got {shown}")

    def to_wire(self) -> dict[str, Any]:
        return {"alg": self.alg, "cert": self.cert, "sig": self.sig}


def signed_message(policy_id: str, signed_at_ms: int) -> bytes:
    """The bytes a push signature covers: the domain tag, the record's policy_id (which covers every
    header field and every table bit) and the signing time."""
    return SIGNED_DOMAIN + policy_id.encode("ascii") + b"\n" + str(int(signed_at_ms)).encode("ascii")


def origin_message(policy_id: str) -> bytes:
    """The bytes an origin signature covers: the domain tag and the record's policy_id (which covers
    the ``agent`` field naming the origin, the ``version`` and the table)."""
    return ORIGIN_DOMAIN + policy_id.encode("ascii")


def signing_key_id(raw_public_key: bytes) -> str:
    """The ``key_id`` naming an Ed25519 signing key: the first 16 hex digits of sha256 of its 32 raw
    public-key bytes."""
    return hashlib.sha256(bytes(raw_public_key)).hexdigest()[:16]


def parse_signature(value: object) -> RecordSignature:
    if not isinstance(value, dict):
        raise MalformedRecordError(f"field 'signature': expected a map, got {_type_name(value)}")
    _check_keys(value, _SIGNATURE_KEYS)
    return RecordSignature(value["alg"], value["key_id"], value["sig"], value["signed_at_ms"])


def parse_origin_signature(value: object) -> OriginSignature:
    if not isinstance(value, dict):
        raise MalformedRecordError(f"field 'origin_signature': expected a map, got {_type_name(value)}")
    _check_keys(value, _ORIGIN_KEYS)
    return OriginSignature(value["alg"], value["cert"], value["sig"])
