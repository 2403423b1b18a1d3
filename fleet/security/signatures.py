"""Adapter signatures beside the registry's artifacts: one small JSON file per version,

    <artifact_root>/signatures/<robot>/v<version>.json   {"robot", "version", "sha256", "signature"}

or, when the artifacts live in a database (``artifact_root`` "registry" or a database URL,
adapter_registry/artifacts.py), one row of ``artifact_signatures`` in it, so a worker and the
orchestrator on different hosts share signatures the way they share artifacts
(``open_signature_store`` picks the one that goes with the artifact store).

A worker writes it right after registering the version (``sign_version``); the orchestrator
reads it to put the signature in chunk 0 of every fetch, so a robot that (re)joins and fetches
its champion gets the signature too, not only the robots that saw the announcement. The file
is written atomically (temporary file + rename). It is not trusted by anyone: robots verify the
signature with the fleet's public key (perception_common/transport/adapter_signature.py), so a
forged or stale file only makes the robot refuse that adapter.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from perception_common.transport import keys
from perception_common.transport.adapter_signature import load_private_key, sign_adapter
from perception_common.transport.security import SIGNING_PRIVATE_FILE


class SignatureStore:
    def __init__(self, artifact_root: str | Path):
        self.root = Path(artifact_root) / "signatures"

    def _path(self, robot_id: str, version: int) -> Path:
        return self.root / keys.check_id(robot_id, "robot id") / f"v{int(version)}.json"

    def put(self, robot_id: str, version: int, sha256: str, signature: str) -> None:
        path = self._path(robot_id, version)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"robot": robot_id, "version": int(version), "sha256": sha256, "signature": signature}))
        os.replace(tmp, path)

    def get(self, robot_id: str, version: int, sha256: str) -> str | None:
        """The stored signature of this version if it is for these bytes, else None."""
        try:
            doc = json.loads(self._path(robot_id, version).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(doc, dict) or doc.get("sha256") != sha256 or not isinstance(doc.get("signature"), str):
            return None
        return doc["signature"]


class DatabaseSignatureStore:
    """The same two methods on the ``artifact_signatures`` table (registry migration 0004)."""

    def __init__(self, url: str):
        # lazy: loads SQLAlchemy, which importing this module does not
        from adapter_registry import db

        self.engine = db.make_engine(db.normalize_url(url))
        self._write_engine = db.write_engine(self.engine)
        db.upgrade(self.engine)

    def put(self, robot_id: str, version: int, sha256: str, signature: str) -> None:
        # lazy: loads SQLAlchemy, which importing this module does not
        from sqlalchemy import delete

        from adapter_registry.models import ArtifactSignatureRow as Row

        keys.check_id(robot_id, "robot id")
        with self._write_engine.begin() as conn:  # replace: signing again is deterministic
            conn.execute(delete(Row).where(Row.robot_id == robot_id, Row.version == int(version)))
            conn.execute(Row.__table__.insert().values(robot_id=robot_id, version=int(version), sha256=sha256,
                                                       signature=signature))

    def get(self, robot_id: str, version: int, sha256: str) -> str | None:
        # lazy: loads SQLAlchemy, which importing this module does not
        from sqlalchemy import select

        from adapter_registry.models import ArtifactSignatureRow as Row

        with self.engine.connect() as conn:
            row = conn.execute(select(Row.sha256, Row.signature).where(Row.robot_id == robot_id,
                                                                       Row.version == int(version))).first()
        return None if row is None or row.sha256 != sha256 else row.signature

    def close(self) -> None:
        self.engine.dispose()


def open_signature_store(artifact_root: str | Path, registry_url: str = "") -> SignatureStore | DatabaseSignatureStore:
    """The signature store that goes with the artifact store ``artifact_root`` names."""
    # lazy: loads SQLAlchemy, which importing this module does not
    from adapter_registry.opening import database_url, is_database_spec

    if is_database_spec(artifact_root):
        return DatabaseSignatureStore(database_url(str(artifact_root), registry_url))
    return SignatureStore(artifact_root)


class AdapterSigner:
    """The worker side: sign (robot, version, sha256) with the fleet's key and store it."""

    def __init__(self, private_key_path: str | Path, artifact_root: str | Path, registry_url: str = ""):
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
