"""Adapter signatures in the registry's database (table ``artifact_signatures``, migration
0004): the store ``adapter_registry/signatures.py`` describes, for artifacts kept in a database."""
from __future__ import annotations

from typing import cast

from sqlalchemy import Table, delete, select

from adapter_registry import db, engines
from adapter_registry.models import ArtifactSignatureRow as Row
from adapter_registry.store import check_robot_id

__all__ = ["DatabaseSignatureStore"]


class DatabaseSignatureStore:
    """The same two methods on the ``artifact_signatures`` table (registry migration 0004), on
    the process's engine for ``url`` (adapter_registry/engines.py), shared with the registry."""

    def __init__(self, url: str):
        self._engine_lease = engines.lease(url)
        self.engine = self._engine_lease.engine
        self._write_engine = db.write_engine(self.engine)

    def put(self, robot_id: str, version: int, sha256: str, signature: str) -> None:
        check_robot_id(robot_id)
        with self._write_engine.begin() as conn:  # replace: signing again is deterministic
            conn.execute(delete(Row).where(Row.robot_id == robot_id, Row.version == int(version)))
            conn.execute(cast(Table, Row.__table__).insert().values(robot_id=robot_id, version=int(version), sha256=sha256,
                                                       signature=signature))

    def get(self, robot_id: str, version: int, sha256: str) -> str | None:
        with self.engine.connect() as conn:
            row = conn.execute(select(Row.sha256, Row.signature).where(Row.robot_id == robot_id,
                                                                       Row.version == int(version))).first()
        return None if row is None or row.sha256 != sha256 else row.signature

    def close(self) -> None:
        self._engine_lease.release()
