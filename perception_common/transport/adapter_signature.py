"""The fleet's Ed25519 signature over an adapter: (robot id, version, sha256 of its bytes).

A worker signs each version it registers with the fleet's signing key (written by
`fleet credentials init`); robots hold only the public key and refuse an adapter whose
signature does not verify for *their* id, *that* version and *those* bytes. A router or any
session in the middle can replay a signed triple but not make one: a replayed adapter is either
another robot's (wrong id), an older one (version not newer) or a version the registry does not
list (robot_agent/adapter_trust.py checks all three).

Signed bytes (UTF-8)::

    b"door-fleet adapter signature v1\\n" + json.dumps({"robot": r, "sha256": h, "version": v},
                                                      sort_keys=True, separators=(",", ":"))

The signature travels base64-encoded (standard alphabet) in ChampionAnnouncement and in chunk 0
of AdapterChunk (perception_common/transport/wire/messages.py).
"""
from __future__ import annotations

import base64
import binascii
import json
from pathlib import Path
from typing import Any

__all__ = ["DOMAIN", "SignatureError", "signed_bytes", "load_private_key", "load_public_key",
           "sign_adapter", "verify_adapter"]

DOMAIN = b"door-fleet adapter signature v1\n"


class SignatureError(ValueError):
    """A signature that is missing, malformed or does not verify."""


def signed_bytes(robot_id: str, version: int, sha256: str) -> bytes:
    doc = {"robot": str(robot_id), "sha256": str(sha256).lower(), "version": int(version)}
    return DOMAIN + json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()


def load_private_key(path: str | Path) -> Any:
    """An Ed25519 private key from a PKCS#8 PEM file."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from cryptography.hazmat.primitives.serialization import load_pem_private_key

    try:
        key = load_pem_private_key(Path(path).read_bytes(), password=None)
    except (ValueError, TypeError):
        raise SignatureError(f"{path}: not a PEM private key") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise SignatureError(f"{path}: not an Ed25519 private key")
    return key


def load_public_key(path: str | Path) -> Any:
    """An Ed25519 public key from a SubjectPublicKeyInfo PEM file."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
    from cryptography.hazmat.primitives.serialization import load_pem_public_key

    try:
        key = load_pem_public_key(Path(path).read_bytes())
    except (ValueError, TypeError):
        raise SignatureError(f"{path}: not a PEM public key") from None
    if not isinstance(key, Ed25519PublicKey):
        raise SignatureError(f"{path}: not an Ed25519 public key")
    return key


def sign_adapter(private_key: Any, robot_id: str, version: int, sha256: str) -> str:
    """-> base64 text of the 64-byte Ed25519 signature."""
    return base64.b64encode(private_key.sign(signed_bytes(robot_id, version, sha256))).decode("ascii")


def verify_adapter(public_key: Any, robot_id: str, version: int, sha256: str, signature: str | None) -> None:
    """Raise SignatureError unless ``signature`` is the fleet's signature of this triple."""
    from cryptography.exceptions import InvalidSignature

    if not signature:
        raise SignatureError(f"adapter v{version} of {robot_id!r} carries no fleet signature")
    try:
        raw = base64.b64decode(signature.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError, ValueError):
        raise SignatureError(f"adapter v{version} of {robot_id!r}: signature is not base64") from None
    try:
        public_key.verify(raw, signed_bytes(robot_id, version, sha256))
    except InvalidSignature:
        raise SignatureError(f"adapter v{version} of {robot_id!r}: the fleet signature does not verify "
                             "(not signed by this fleet, or for another robot, version or content)") from None
