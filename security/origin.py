"""Origin signatures on policy records: an agent signs its own records with its node key, and every
receiver checks, against the site CA, that the record was made by the agent it names.

The format is ``protocol.record_signatures`` (``origin_signature``: the signer's certificate and an
ECDSA P-256 signature over ``origin_message(policy_id)``). The rules a receiver applies
(``OriginVerifier.check``), whoever delivered the record (its origin, a relay, a query reply):

* the certificate was issued by the site CA (its signature verifies with the CA's key) and is
  valid now (``clock_skew_s`` of slack on either side);
* its role (OU) is ``agent`` and its name (CN) is the record's ``agent`` field, which the digest
  covers, and the origin the record is stored under;
* the signature over the record's policy_id verifies with the certificate's key.

So a certified agent cannot make, alter or re-version a record in another agent's name, and a
relayed record carries its own proof. Verified certificates are cached by their DER bytes (an
ECDSA verification costs ~0.1 ms; a site has a handful of agents).
"""
from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Final

from protocol.policy_record import (
    ORIGIN_ALG,
    BadSignatureError,
    OriginSignature,
    PolicyRecord,
    UnsignedRecordError,
    origin_message,
)

from .authority import NODE_CA, NODE_CERT, NODE_KEY, SecurityError

AGENT_ROLE: Final = "agent"
_CACHE_MAX: Final = 256  # verified certificates kept (a site has a handful of agents)


def _crypto():
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID
    return x509, InvalidSignature, hashes, serialization, ec, NameOID


class OriginSigner:
    """Signs this agent's records with its node key (``key.pem``), attaching its certificate."""

    def __init__(self, key_pem: bytes, cert_pem: bytes, what: str = "node key") -> None:
        x509, _, _, serialization, ec, _ = _crypto()
        try:
            self._key = serialization.load_pem_private_key(key_pem, password=None)
            cert = x509.load_pem_x509_certificate(cert_pem)
        except (ValueError, TypeError) as exc:
            raise SecurityError(f"{what}: not a PEM key and certificate ({exc})") from None
        if not isinstance(self._key, ec.EllipticCurvePrivateKey) or self._key.curve.name != "secp256r1":
            raise SecurityError(f"{what}: expected an ECDSA P-256 node key (odvs-site issue writes one)")
        self.cert_der = cert.public_bytes(serialization.Encoding.DER)

    @classmethod
    def from_dir(cls, node_dir: str | Path) -> "OriginSigner":
        d = Path(node_dir)
        try:
            return cls((d / NODE_KEY).read_bytes(), (d / NODE_CERT).read_bytes(), str(d / NODE_KEY))
        except OSError as exc:
            raise SecurityError(f"{d}: cannot read the node key and certificate: {exc.strerror or exc}") from None

    def sign(self, rec: PolicyRecord) -> OriginSignature:
        _, _, hashes, _, ec, _ = _crypto()
        return OriginSignature(ORIGIN_ALG, self.cert_der, self._key.sign(origin_message(rec.policy_id),
                                                                          ec.ECDSA(hashes.SHA256())))


class OriginVerifier:
    """Checks origin signatures against the site CA (see the module docstring). ``required``: an
    agent's record without one is refused (a secured site); else only the ones present are checked."""

    def __init__(self, ca_pem: bytes, required: bool = True, clock_skew_s: float = 300.0, what: str = "site CA") -> None:
        x509, *_ = _crypto()
        try:
            self.ca = x509.load_pem_x509_certificate(ca_pem)
        except ValueError as exc:
            raise SecurityError(f"{what}: not a PEM certificate ({exc})") from None
        self.required = required
        self.skew = _dt.timedelta(seconds=clock_skew_s)
        self._certs: dict[bytes, tuple] = {}  # certificate DER -> (agent name, valid from, to, key), verified

    @classmethod
    def from_dir(cls, node_dir: str | Path, required: bool = True) -> "OriginVerifier":
        path = Path(node_dir) / NODE_CA
        try:
            return cls(path.read_bytes(), required, what=str(path))
        except OSError as exc:
            raise SecurityError(f"{path}: cannot read the site CA: {exc.strerror or exc}") from None

    def _certified(self, cert_der: bytes) -> tuple:
        """(agent name, valid from, valid to, public key) of a certificate the site CA issued to an
        agent; raises BadSignatureError."""
        x509, InvalidSignature, _, _, _, NameOID = _crypto()
        try:
            cert = x509.load_der_x509_certificate(cert_der)
        except ValueError as exc:
            raise BadSignatureError(f"origin signature: the certificate does not parse ({str(exc)[:80]})") from None
        try:
            cert.verify_directly_issued_by(self.ca)
        except (ValueError, TypeError, InvalidSignature):
            raise BadSignatureError("origin signature: the certificate was not issued by this site's CA") from None

        def attr(oid):
            got = cert.subject.get_attributes_for_oid(oid)
            return got[0].value if got else None
        role, name = attr(NameOID.ORGANIZATIONAL_UNIT_NAME), attr(NameOID.COMMON_NAME)
        if role != AGENT_ROLE or not isinstance(name, str):
            raise BadSignatureError(f"origin signature: the certificate is a {role!s:.20} node's ({name!s:.40}), "
                                    f"not an agent's")
        return name, cert.not_valid_before_utc, cert.not_valid_after_utc, cert.public_key()

    def check(self, origin: str, rec: PolicyRecord, osig: OriginSignature | None,
              now: _dt.datetime | None = None) -> None:
        """Raise ``UnsignedRecordError`` or ``BadSignatureError`` unless ``rec``, stored under
        ``origin``, carries a valid origin signature by that agent (pushed records are the push
        verifier's)."""
        if origin.startswith("pushed-"):
            return
        if osig is None:
            if self.required:
                raise UnsignedRecordError(f"record {rec.policy_id[:19]} of {origin} carries no origin signature; "
                                          f"this site requires every agent to sign its records")
            return
        now = now or _dt.datetime.now(_dt.timezone.utc)
        known = self._certs.get(osig.cert)
        name, valid_from, valid_to, key = known if known is not None else self._certified(osig.cert)
        if not valid_from - self.skew <= now <= valid_to + self.skew:
            raise BadSignatureError(f"origin signature: {name}'s certificate is not valid now (valid "
                                    f"{valid_from:%Y-%m-%d} to {valid_to:%Y-%m-%d})")
        if name != origin or rec.agent != origin:
            raise BadSignatureError(f"record {rec.policy_id[:19]} under origin {origin} (made by {rec.agent!s:.40}) "
                                    f"is signed by agent {name}")
        _, InvalidSignature, hashes, _, ec, _ = _crypto()
        try:
            key.verify(osig.sig, origin_message(rec.policy_id), ec.ECDSA(hashes.SHA256()))
        except (InvalidSignature, ValueError, TypeError):
            raise BadSignatureError(f"record {rec.policy_id[:19]} of {origin}: the origin signature does not verify "
                                    f"(altered record or forged signature)") from None
        if known is None:
            if len(self._certs) >= _CACHE_MAX:
                self._certs.clear()
            self._certs[osig.cert] = (name, valid_from, valid_to, key)
