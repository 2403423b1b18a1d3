"""An artifact store in the registry's database: every host that reaches the registry reaches
the artifacts, so no folder has to be shared between machines.

Blobs live in ``artifact_blobs`` (migration 0004: BLOB on SQLite, bytea on PostgreSQL), keyed
by their sha256, with the same contract as ``LocalArtifactStore`` (adapter_registry/artifacts.py):
content-addressed and immutable; a put is one transaction, so a crash leaves the whole blob or
nothing; every read re-hashes the bytes (``ArtifactCorruptError`` on a mismatch, and a put of
the right bytes repairs a damaged row). ``uri`` is ``db:sha256:<digest>``.

bytea and SQLite blobs are read whole into memory; the registry caps an adapter at
``MAX_ARTIFACT_BYTES`` and the orchestrator stores an upload file by file, so each blob stays
small (docs/deployment.md has the sizes).
"""
from __future__ import annotations

import hashlib
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import cast

from sqlalchemy import Table, delete, select, update
from sqlalchemy.exc import IntegrityError

from adapter_registry import db, engines
from adapter_registry.artifacts import ArtifactInfo, ArtifactStore, check_digest
from adapter_registry.errors import ArtifactCorruptError, ArtifactMissingError
from adapter_registry.models import ArtifactBlobRow

__all__ = ["DatabaseArtifactStore", "URI_PREFIX"]

URI_PREFIX = "db:sha256:"


def _now() -> datetime:
    return datetime.now(UTC)


class DatabaseArtifactStore(ArtifactStore):
    """Blobs in the database at ``url`` (the registry's own URL, typically), whose schema is
    migrated to head on open like the registry's; on the process's engine for that URL
    (adapter_registry/engines.py), which the registry's store shares."""

    def __init__(self, url: str, *, migrate: bool = True, sqlite_synchronous: str | None = None):
        self.url = db.normalize_url(url)
        self._engine_lease = engines.lease(self.url, migrate=migrate, sqlite_synchronous=sqlite_synchronous)
        self.engine = self._engine_lease.engine
        self._write_engine = db.write_engine(self.engine)

    def close(self) -> None:
        self._engine_lease.release()

    def put(self, data: bytes) -> ArtifactInfo:
        data = bytes(data)
        digest = hashlib.sha256(data).hexdigest()
        info = ArtifactInfo(digest, len(data), URI_PREFIX + digest)
        for attempt in (0, 1):
            try:
                with self._write_engine.begin() as conn:
                    stored = conn.execute(select(ArtifactBlobRow.data).where(ArtifactBlobRow.sha256 == digest)).scalar()
                    now = _now()
                    if stored is None:
                        conn.execute(cast(Table, ArtifactBlobRow.__table__).insert().values(
                            sha256=digest, size=len(data), data=data, created=now, touched=now))
                    elif hashlib.sha256(bytes(stored)).hexdigest() != digest:  # a damaged row: repair it
                        conn.execute(update(ArtifactBlobRow).where(ArtifactBlobRow.sha256 == digest)
                                     .values(data=data, size=len(data), touched=now))
                    else:  # "recently used": gc's grace period covers an in-flight registration
                        conn.execute(update(ArtifactBlobRow).where(ArtifactBlobRow.sha256 == digest).values(touched=now))
                return info
            except IntegrityError:  # another process inserted the same bytes first (PostgreSQL)
                if attempt:
                    raise
        raise AssertionError("unreachable")

    def get(self, sha256: str) -> bytes:
        check_digest(sha256)
        with self.engine.connect() as conn:
            stored = conn.execute(select(ArtifactBlobRow.data).where(ArtifactBlobRow.sha256 == sha256)).scalar()
        if stored is None:
            raise ArtifactMissingError(sha256, "missing from the database artifact store")
        data = bytes(stored)
        actual = hashlib.sha256(data).hexdigest()
        if actual != sha256:
            raise ArtifactCorruptError(sha256, f"corrupt: the stored blob hashes to {actual} ({len(data)} bytes)")
        return data

    def exists(self, sha256: str) -> bool:
        check_digest(sha256)
        with self.engine.connect() as conn:
            return conn.execute(select(ArtifactBlobRow.sha256).where(ArtifactBlobRow.sha256 == sha256)).first() is not None

    def delete(self, sha256: str) -> int:
        check_digest(sha256)
        with self._write_engine.begin() as conn:
            size = conn.execute(select(ArtifactBlobRow.size).where(ArtifactBlobRow.sha256 == sha256)).scalar()
            if size is None:
                return 0
            conn.execute(delete(ArtifactBlobRow).where(ArtifactBlobRow.sha256 == sha256))
        return int(size)

    def iter_blobs(self) -> Iterator[tuple[str, int, float]]:
        with self.engine.connect() as conn:
            rows = conn.execute(select(ArtifactBlobRow.sha256, ArtifactBlobRow.size, ArtifactBlobRow.touched)
                                .order_by(ArtifactBlobRow.sha256)).all()
        now = _now()
        for digest, size, touched in rows:
            touched = touched if touched.tzinfo else touched.replace(tzinfo=UTC)
            yield digest, int(size), (now - touched).total_seconds()
