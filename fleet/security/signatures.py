"""Signing adapter versions with the fleet key. The signatures are kept beside the registry's
artifacts (adapter_registry/signatures.py, adapter_registry/db_signatures.py): the worker
writes one right after registering a version (``sign_version``), the orchestrator hands it out
with every fetch. Robots verify it with the fleet's public key
(perception_common/transport/adapter_signature.py), so a forged or stale stored signature only
makes the robot refuse that adapter.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from perception_common.transport.adapter_signature import load_private_key, sign_adapter
from perception_common.transport.security import SIGNING_PRIVATE_FILE


class AdapterSigner:
    """The worker side: sign (robot, version, sha256) with the fleet's key and store it."""

    def __init__(self, private_key_path: str | Path, artifact_root: str | Path, registry_url: str = ""):
        # lazy: loads SQLAlchemy, which importing this module does not
        from adapter_registry.opening import open_signature_store

        self.key = load_private_key(private_key_path)
        self.store = open_signature_store(artifact_root, registry_url)

    def sign_version(self, version: Any) -> str:
        """``version``: a registry AdapterVersion -> its signature (stored for the orchestrator)."""
        sig = sign_adapter(self.key, version.robot_id, version.version, version.artifact_sha256)
        self.store.put(version.robot_id, version.version, version.artifact_sha256, sig)
        return sig


def signer_from_settings(signing_key: str, credentials: str, artifact_root: str | Path,
                         registry_url: str = "") -> AdapterSigner | None:
    """The worker's signer: ``signing_key`` (a PEM file) or, when empty, the fleet signing key
    in the worker's identity folder ``credentials``; None when neither is set (an unsecured
    test fleet: adapters then go out unsigned and secured robots refuse them)."""
    path = signing_key or (str(Path(credentials) / SIGNING_PRIVATE_FILE) if credentials else "")
    if not path:
        return None
    if not Path(path).is_file():
        raise FileNotFoundError(f"fleet signing key {path} not found (workers get it from `fleet credentials issue worker ID`)")
    return AdapterSigner(path, artifact_root, registry_url)
