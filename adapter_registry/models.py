"""SQLAlchemy 2.x ORM schema of the registry (the state at the newest Alembic migration; the
migrations in ``migrations/versions`` build exactly this, a test checks they agree).

Tables: robots, base_models, adapter_versions, aliases, alias_history, jobs, artifact_blobs,
artifact_signatures, datasets, version_datasets. Each row class converts itself to the plain entity the store returns
(``to_entity``, as MLflow's ``to_mlflow_entity``), so a column is mapped to an entity field in
one place. Timestamps are
stored as naive UTC (the same on SQLite and PostgreSQL, so lease comparisons are plain
comparisons) and come back timezone-aware.
"""
from __future__ import annotations

from collections.abc import Iterable
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    Float,
    ForeignKey,
    ForeignKeyConstraint,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

from adapter_registry.entities import AdapterVersion, AliasEvent, BaseModel, Dataset, Job, Robot

__all__ = ["Base", "RobotRow", "BaseModelRow", "AdapterVersionRow", "AliasRow", "AliasHistoryRow", "JobRow",
           "ArtifactBlobRow", "ArtifactSignatureRow", "DatasetRow", "VersionDatasetRow", "UTCDateTime", "JSONType", "NAMING"]

# Stable constraint names, so migrations can refer to them on every backend.
NAMING = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "fk": "fk_%(table_name)s_%(column_0_N_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class UTCDateTime(TypeDecorator):
    """Aware datetimes in, aware UTC datetimes out; stored as naive UTC."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to the registry; use timezone-aware UTC")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


# JSONB on PostgreSQL (binary, indexable), JSON text elsewhere.
JSONType = JSON().with_variant(JSONB(), "postgresql")


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


class RobotRow(Base):
    __tablename__ = "robots"

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    environment: Mapped[str | None] = mapped_column(String(128), index=True)
    tags: Mapped[dict] = mapped_column(JSONType, nullable=False)
    created: Mapped[datetime] = mapped_column(UTCDateTime(), nullable=False)
    # Version counter (migration 0002): incremented under the row's write lock, so concurrent
    # registrations get distinct, increasing numbers, never reused even after gc.
    last_version: Mapped[int] = mapped_column(Integer, nullable=False, server_default="0")

    def to_entity(self) -> Robot:
        return Robot(id=self.id, environment=self.environment, tags=dict(self.tags or {}), created=self.created,
                     last_version=self.last_version)


class BaseModelRow(Base):
    __tablename__ = "base_models"
    __table_args__ = (UniqueConstraint("kind", "name", "version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    kind: Mapped[str] = mapped_column(String(32), nullable=False)
    name: Mapped[str] = mapped_column(String(256), nullable=False)
    version: Mapped[str] = mapped_column(String(128), nullable=False)
    sha256: Mapped[str | None] = mapped_column(String(64))
    created: Mapped[datetime] = mapped_column(UTCDateTime(), nullable=False)

    def to_entity(self) -> BaseModel:
        return BaseModel(id=self.id, kind=self.kind, name=self.name, version=self.version, sha256=self.sha256,
                         created=self.created)

    @staticmethod
    def entity_from_mapping(m: Any, prefix: str) -> BaseModel | None:
        """A base model from the ``{prefix}_<column>`` fields of a joined Core row (None: no base)."""
        if m[f"{prefix}_id"] is None:
            return None
        return BaseModel(id=m[f"{prefix}_id"], kind=m[f"{prefix}_kind"], name=m[f"{prefix}_name"],
                         version=m[f"{prefix}_version"], sha256=m[f"{prefix}_sha256"], created=m[f"{prefix}_created"])


class AdapterVersionRow(Base):
    __tablename__ = "adapter_versions"
    __table_args__ = (UniqueConstraint("robot_id", "version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    robot_id: Mapped[str] = mapped_column(String(128), ForeignKey("robots.id"), nullable=False)
    version: Mapped[int] = mapped_column(Integer, nullable=False)
    parent_version: Mapped[int | None] = mapped_column(Integer)
    tasknet_id: Mapped[int | None] = mapped_column(Integer, ForeignKey("base_models.id"))
    r2snet_id: Mapped[int | None] = mapped_column(Integer, ForeignKey("base_models.id"))
    dataset_fingerprint: Mapped[str | None] = mapped_column(String(128))
    config: Mapped[dict] = mapped_column(JSONType, nullable=False)
    metrics: Mapped[dict] = mapped_column(JSONType, nullable=False)
    artifact_sha256: Mapped[str] = mapped_column(String(64), nullable=False, index=True)
    artifact_size: Mapped[int] = mapped_column(BigInteger, nullable=False)
    artifact_uri: Mapped[str] = mapped_column(Text, nullable=False)
    created: Mapped[datetime] = mapped_column(UTCDateTime(), nullable=False)
    # Migration 0003: the adaptation job that registered it (unique: one version per job).
    job_id: Mapped[int | None] = mapped_column(Integer, index=True, unique=True)

    def to_entity(self, tasknet: BaseModelRow | None, r2snet: BaseModelRow | None,
                  aliases: Iterable[str] = ()) -> AdapterVersion:
        return AdapterVersion(
            robot_id=self.robot_id, version=self.version, parent_version=self.parent_version,
            tasknet=None if tasknet is None else tasknet.to_entity(),
            r2snet=None if r2snet is None else r2snet.to_entity(),
            dataset_fingerprint=self.dataset_fingerprint, config=self.config, metrics=self.metrics,
            artifact_sha256=self.artifact_sha256, artifact_size=self.artifact_size, artifact_uri=self.artifact_uri,
            created=self.created, aliases=tuple(sorted(aliases)), job_id=self.job_id)

    @staticmethod
    def entity_from_mapping(m: Any) -> AdapterVersion:
        """A version from one row of the store's joined Core lookup: this table's columns, the
        TaskNet's and R2SNet's as ``tn_*`` / ``r2_*``, and ``alias_names`` (comma-separated)."""
        return AdapterVersion(
            robot_id=m["robot_id"], version=m["version"], parent_version=m["parent_version"],
            tasknet=BaseModelRow.entity_from_mapping(m, "tn"), r2snet=BaseModelRow.entity_from_mapping(m, "r2"),
            dataset_fingerprint=m["dataset_fingerprint"], config=m["config"], metrics=m["metrics"],
            artifact_sha256=m["artifact_sha256"], artifact_size=m["artifact_size"], artifact_uri=m["artifact_uri"],
            created=m["created"], aliases=tuple(sorted(m["alias_names"].split(","))) if m["alias_names"] else (),
            job_id=m["job_id"])


class AliasRow(Base):
    """Current alias -> version. The composite foreign key makes the database itself refuse to
    delete a version an alias points at (gc relies on it as a second safety net)."""

    __tablename__ = "aliases"
    __table_args__ = (
        ForeignKeyConstraint(["robot_id", "version"], ["adapter_versions.robot_id", "adapter_versions.version"],
                             name="fk_aliases_robot_id_version_adapter_versions"),
    )

    robot_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, nullable=False)
    updated: Mapped[datetime] = mapped_column(UTCDateTime(), nullable=False)


class AliasHistoryRow(Base):
    """Append-only: rows are only ever inserted."""

    __tablename__ = "alias_history"
    __table_args__ = (Index("ix_alias_history_robot_alias", "robot_id", "alias", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    robot_id: Mapped[str] = mapped_column(String(128), ForeignKey("robots.id"), nullable=False)
    alias: Mapped[str] = mapped_column(String(64), nullable=False)
    from_version: Mapped[int | None] = mapped_column(Integer)
    to_version: Mapped[int | None] = mapped_column(Integer)
    action: Mapped[str] = mapped_column(String(16), nullable=False)
    reason: Mapped[str] = mapped_column(Text, nullable=False)
    created: Mapped[datetime] = mapped_column(UTCDateTime(), nullable=False)

    def to_entity(self) -> AliasEvent:
        return AliasEvent(id=self.id, robot_id=self.robot_id, alias=self.alias, from_version=self.from_version,
                          to_version=self.to_version, action=self.action, reason=self.reason, created=self.created)


class JobRow(Base):
    __tablename__ = "jobs"
    # Migration 0002: the claim query filters on state and lease expiry.
    __table_args__ = (Index("ix_jobs_state_lease_expiry", "state", "lease_expiry"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    robot_id: Mapped[str] = mapped_column(String(128), ForeignKey("robots.id"), nullable=False, index=True)
    state: Mapped[str] = mapped_column(String(16), nullable=False)
    payload: Mapped[dict] = mapped_column(JSONType, nullable=False)
    result: Mapped[dict | None] = mapped_column(JSONType)
    attempts: Mapped[int] = mapped_column(Integer, nullable=False)
    max_attempts: Mapped[int] = mapped_column(Integer, nullable=False)
    worker_id: Mapped[str | None] = mapped_column(String(128))
    lease_expiry: Mapped[datetime | None] = mapped_column(UTCDateTime())
    progress: Mapped[float] = mapped_column(Float, nullable=False)
    message: Mapped[str | None] = mapped_column(Text)
    error: Mapped[str | None] = mapped_column(Text)
    created: Mapped[datetime] = mapped_column(UTCDateTime(), nullable=False)
    updated: Mapped[datetime] = mapped_column(UTCDateTime(), nullable=False)
    finished: Mapped[datetime | None] = mapped_column(UTCDateTime())

    def to_entity(self) -> Job:
        return Job(id=self.id, robot_id=self.robot_id, state=self.state, payload=self.payload, result=self.result,
                   attempts=self.attempts, max_attempts=self.max_attempts, worker_id=self.worker_id,
                   lease_expiry=self.lease_expiry, progress=self.progress, message=self.message, error=self.error,
                   created=self.created, updated=self.updated, finished=self.finished)

class ArtifactBlobRow(Base):
    """Migration 0004: one content-addressed blob (adapter weights, an accepted upload's files)
    when the artifact store is the database (adapter_registry/db_artifacts.py). ``touched``:
    last put, so gc's grace period covers a registration in flight."""

    __tablename__ = "artifact_blobs"

    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    size: Mapped[int] = mapped_column(BigInteger, nullable=False)
    data: Mapped[bytes] = mapped_column(LargeBinary, nullable=False)
    created: Mapped[datetime] = mapped_column(UTCDateTime(), nullable=False)
    touched: Mapped[datetime] = mapped_column(UTCDateTime(), nullable=False)


class ArtifactSignatureRow(Base):
    """Migration 0004: the fleet signature of one adapter version, beside database blobs."""

    __tablename__ = "artifact_signatures"

    robot_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    signature: Mapped[str] = mapped_column(Text, nullable=False)


class DatasetRow(Base):
    """Migration 0005: one labelled upload of a robot (``Dataset``); one row per content hash."""

    __tablename__ = "datasets"
    __table_args__ = (UniqueConstraint("robot_id", "fingerprint"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    robot_id: Mapped[str] = mapped_column(String(128), ForeignKey("robots.id"), nullable=False, index=True)
    fingerprint: Mapped[str] = mapped_column(String(64), nullable=False)
    parent_id: Mapped[int | None] = mapped_column(Integer, ForeignKey("datasets.id"))
    n_images: Mapped[int] = mapped_column(Integer, nullable=False)
    boxes_per_class: Mapped[dict] = mapped_column(JSONType, nullable=False)
    heldout: Mapped[list] = mapped_column(JSONType, nullable=False)
    blobs: Mapped[list] = mapped_column(JSONType, nullable=False)
    job_id: Mapped[int | None] = mapped_column(Integer)
    trusted_version: Mapped[int | None] = mapped_column(Integer)
    created: Mapped[datetime] = mapped_column(UTCDateTime(), nullable=False)

    def to_entity(self) -> Dataset:
        return Dataset(id=self.id, robot_id=self.robot_id, fingerprint=self.fingerprint, parent_id=self.parent_id,
                       n_images=self.n_images, boxes_per_class=dict(self.boxes_per_class or {}),
                       heldout=list(self.heldout or []), blobs=list(self.blobs or []), job_id=self.job_id,
                       trusted_version=self.trusted_version, created=self.created)


class VersionDatasetRow(Base):
    """Migration 0005: the datasets a version was trained on. No foreign key to the version:
    gc may delete a version, and its lineage rows are then harmless leftovers."""

    __tablename__ = "version_datasets"

    robot_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    dataset_id: Mapped[int] = mapped_column(Integer, ForeignKey("datasets.id"), primary_key=True)
