"""Signing adapter versions with the fleet key, and the interface of the store the signatures
are kept in.

The worker signs each version right after registering it (``AdapterSigner.sign_version``) and
puts the signature in a ``SignatureStore``; the orchestrator reads it back to hand it out with
every fetch. The stores themselves belong to the registry (adapter_registry/signatures.py: a
folder beside the artifacts; adapter_registry/db_signatures.py: the registry's database), and
the services pass one in (fleet/services/registry_access.py opens it). Nobody trusts a stored
signature: robots verify it with the fleet's public key
(perception_common/transport/adapter_signature.py), so a forged or stale one only makes the
robot refuse that adapter.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from perception_common.transport.adapter_signature import load_private_key, sign_adapter
from perception_common.transport.security import SIGNING_PRIVATE_FILE

__all__ = ["SignatureStore", "AdapterSigner", "onnx_digest", "signer_from_settings"]


def onnx_digest(version: Any) -> str | None:
    """The sha256 of the ONNX stored beside a registry version (its config's ``onnx`` entry,
    fleet/services/worker.py writes it), or None when the version has none."""
    onnx = (getattr(version, "config", None) or {}).get("onnx")
    sha = onnx.get("sha256") if isinstance(onnx, dict) else None
    return sha if isinstance(sha, str) else None


class SignatureStore(Protocol):
    """Where adapter signatures are kept, one per (robot, version)."""

    def put(self, robot_id: str, version: int, sha256: str, signature: str) -> None:
        """Store (or replace) the signature of this version's bytes ``sha256``."""

    def get(self, robot_id: str, version: int, sha256: str) -> str | None:
        """The stored signature of this version if it is for these bytes, else None."""

    def close(self) -> None:
        """Release what the store holds (a database connection pool)."""


class AdapterSigner:
    """The worker side: sign (robot, version, sha256) with the fleet's key and store it."""

    def __init__(self, private_key_path: str | Path, store: SignatureStore):
        self.key = load_private_key(private_key_path)
        self.store = store

    def sign_version(self, version: Any) -> str:
        """``version``: a registry AdapterVersion -> its signature (stored for the orchestrator),
        over its bytes and its ONNX (``onnx_digest``: the one the worker stored beside it)."""
        sig = sign_adapter(self.key, version.robot_id, version.version, version.artifact_sha256, onnx_digest(version))
        self.store.put(version.robot_id, version.version, version.artifact_sha256, sig)
        return sig


def signer_from_settings(signing_key: str, credentials: str, store: SignatureStore) -> AdapterSigner | None:
    """The worker's signer: ``signing_key`` (a PEM file) or, when empty, the fleet signing key
    in the worker's identity folder ``credentials``, storing into ``store``; None when neither
    is set (an unsecured test fleet: adapters then go out unsigned and secured robots refuse
    them)."""
    path = signing_key or (str(Path(credentials) / SIGNING_PRIVATE_FILE) if credentials else "")
    if not path:
        return None
    if not Path(path).is_file():
        raise FileNotFoundError(f"fleet signing key {path} not found (workers get it from `fleet credentials issue worker ID`)")
    return AdapterSigner(path, store)
