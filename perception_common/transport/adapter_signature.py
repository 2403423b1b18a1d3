"""The fleet's Ed25519 signature over an adapter: (robot id, version, sha256 of its bytes, sha256
of the ONNX the robot executes).

A worker signs each version it registers with the fleet's signing key (written by
`fleet credentials init`); robots hold only the public key and refuse an adapter whose
signature does not verify for *their* id, *that* version and *those* bytes. A router or any
session in the middle can replay a signed triple but not make one: a replayed adapter is either
another robot's (wrong id), an older one (version not newer) or a version the registry does not
list (robot_agent/adapter_trust.py checks all three).

Signed bytes (UTF-8), statement v2 (what workers sign since the worker exports the ONNX)::

    b"door-fleet adapter signature v2\\n" + json.dumps({"onnx_sha256": o, "robot": r, "sha256": h,
                                                       "version": v}, sort_keys=True, separators=(",", ":"))

``onnx_sha256`` is the digest of the version's ONNX file (r2snet/export.py, exported by the
worker and stored beside the version), or null for a version with no ONNX (the recalibrated
TaskNet kind has no network; an export that failed). So one signature covers both what the
robot installs and what onnxruntime executes: an edited ONNX file fails the digest the robot
checks before every load (robot_agent/adapter_updater.py). A v1 statement (the same document
without ``onnx_sha256``, domain ``... signature v1``) still verifies for a version with no ONNX:
versions signed before the ONNX moved to the worker keep working on the torch path.

A signing key is named by its fingerprint (``key_fingerprint``: sha256 of the raw 32-byte
public key, hex); a revocation list names revoked keys that way (docs/security.md).

The signature travels base64-encoded (standard alphabet) in ChampionAnnouncement and in chunk 0
of AdapterChunk (perception_common/transport/wire/messages.py).
"""
from __future__ import annotations

import base64
import binascii
import hashlib
import json
from pathlib import Path
from typing import Any

__all__ = ["DOMAIN", "DOMAIN_V1", "SignatureError", "signed_bytes", "load_private_key", "load_public_key",
           "key_fingerprint", "sign_adapter", "verify_adapter"]

DOMAIN = b"door-fleet adapter signature v2\n"
DOMAIN_V1 = b"door-fleet adapter signature v1\n"  # verified only for versions without an ONNX


class SignatureError(ValueError):
    """A signature that is missing, malformed or does not verify."""


def signed_bytes(robot_id: str, version: int, sha256: str, onnx_sha256: str | None = None) -> bytes:
    """The v2 statement."""
    doc = {"onnx_sha256": None if onnx_sha256 is None else str(onnx_sha256).lower(), "robot": str(robot_id),
           "sha256": str(sha256).lower(), "version": int(version)}
    return DOMAIN + json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()


def _signed_bytes_v1(robot_id: str, version: int, sha256: str) -> bytes:
    doc = {"robot": str(robot_id), "sha256": str(sha256).lower(), "version": int(version)}
    return DOMAIN_V1 + json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()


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


def key_fingerprint(public_key: Any) -> str:
    """sha256 (hex) of an Ed25519 public key's raw 32 bytes: the name revocation lists use."""
    from cryptography.hazmat.primitives import serialization

    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()


def sign_adapter(private_key: Any, robot_id: str, version: int, sha256: str, onnx_sha256: str | None = None) -> str:
    """-> base64 text of the 64-byte Ed25519 signature of the v2 statement."""
    return base64.b64encode(private_key.sign(signed_bytes(robot_id, version, sha256, onnx_sha256))).decode("ascii")


def verify_adapter(public_key: Any, robot_id: str, version: int, sha256: str, signature: str | None,
                   onnx_sha256: str | None = None) -> None:
    """Raise SignatureError unless ``signature`` is the fleet's signature of this version with
    these bytes and this ONNX (None: the version has none; then a v1 signature also verifies)."""
    from cryptography.exceptions import InvalidSignature

    if not signature:
        raise SignatureError(f"adapter v{version} of {robot_id!r} carries no fleet signature")
    try:
        raw = base64.b64decode(signature.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError, ValueError):
        raise SignatureError(f"adapter v{version} of {robot_id!r}: signature is not base64") from None
    statements = [signed_bytes(robot_id, version, sha256, onnx_sha256)]
    if onnx_sha256 is None:
        statements.append(_signed_bytes_v1(robot_id, version, sha256))
    for statement in statements:
        try:
            public_key.verify(raw, statement)
            return
        except InvalidSignature:
            continue
    raise SignatureError(f"adapter v{version} of {robot_id!r}: the fleet signature does not verify "
                         "(not signed by this fleet, or for another robot, version, content or ONNX)")
