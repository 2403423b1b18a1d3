"""Adapter signatures beside the registry's artifacts: one small JSON file per version,

    <artifact_root>/signatures/<robot>/v<version>.json   {"robot", "version", "sha256", "signature"}

or, when the artifacts live in a database (``artifact_root`` "registry" or a database URL,
adapter_registry/opening.py), one row of ``artifact_signatures`` in it
(adapter_registry/db_signatures.py), so a worker and the orchestrator on different hosts share
signatures the way they share artifacts (``open_signature_store`` picks the one that goes with
the artifact store).

A worker writes it right after registering the version; the orchestrator reads it to put the
signature in chunk 0 of every fetch, so a robot that (re)joins and fetches its champion gets
the signature too, not only the robots that saw the announcement. The file is written
atomically (temporary file + rename). It is not trusted by anyone: robots verify the signature
with the fleet's public key, so a forged or stale file only makes the robot refuse that adapter.
"""
from __future__ import annotations

import json
from pathlib import Path

from adapter_registry.store import check_robot_id
from perception_common.private_files import private_dir, write_private

__all__ = ["LocalSignatureStore"]


class LocalSignatureStore:
    """Signatures as files under ``<artifact_root>/signatures`` (the folder artifact store's
    counterpart, adapter_registry/artifacts.py)."""

    def __init__(self, artifact_root: str | Path):
        self.root = Path(artifact_root) / "signatures"

    def _path(self, robot_id: str, version: int) -> Path:
        return self.root / check_robot_id(robot_id) / f"v{int(version)}.json"

    def put(self, robot_id: str, version: int, sha256: str, signature: str) -> None:
        path = self._path(robot_id, version)
        private_dir(path.parent)
        write_private(path, json.dumps({"robot": robot_id, "version": int(version), "sha256": sha256, "signature": signature}))

    def get(self, robot_id: str, version: int, sha256: str) -> str | None:
        """The stored signature of this version if it is for these bytes, else None."""
        try:
            doc = json.loads(self._path(robot_id, version).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(doc, dict) or doc.get("sha256") != sha256 or not isinstance(doc.get("signature"), str):
            return None
        return doc["signature"]

    def close(self) -> None:
        """Nothing to release (the same hook as the database store's)."""
