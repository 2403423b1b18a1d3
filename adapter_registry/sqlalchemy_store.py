"""The registry store on SQLAlchemy: SQLite (default, one file) or PostgreSQL.

Every public method runs in its own short transaction and returns plain dataclasses.

Concurrency design
- Write transactions go through ``_write`` (``adapter_registry/transactions.py``): on SQLite
  BEGIN IMMEDIATE, on PostgreSQL row locks; transient lock errors are retried, so callers never
  see 'database is locked'.
- Version numbers: ``UPDATE robots SET last_version = last_version + 1 ... RETURNING`` inside
  the registering transaction. The robot row is the lock (PostgreSQL row lock, SQLite's write
  lock), so concurrent registrations for one robot get distinct increasing numbers; the
  (robot_id, version) unique constraint backs this up.
- Alias moves lock the robot row too (``adapter_registry/aliases.py``, ``self.aliases``).
- Adaptation jobs live beside the store in the same database and engine
  (``adapter_registry/job_queue.py``, ``self.jobs``), and so do the robots' dataset versions
  (``adapter_registry/datasets.py``, ``self.datasets``).
"""
from __future__ import annotations

import os
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any, TypeVar, cast

from sqlalchemy import Connection, Table, and_, bindparam, func, select, update
from sqlalchemy.orm import Session

from adapter_registry import db, engines
from adapter_registry.aliases import SqlAliases
from adapter_registry.artifacts import ArtifactStore, check_safetensors
from adapter_registry.datasets import SqlDatasets
from adapter_registry.entities import (
    BASE_MODEL_KINDS,
    CHAMPION,
    R2SNET,
    TASKNET,
    AdapterVersion,
    AliasEvent,
    BaseModel,
    GcReport,
    Page,
    Robot,
    VersionDiff,
)
from adapter_registry.errors import (
    ChecksumMismatch,
    InvalidInput,
    UnknownAlias,
    UnknownBaseModel,
    UnknownRobot,
    UnknownVersion,
)
from adapter_registry.job_queue import SqlJobQueue
from adapter_registry.models import AdapterVersionRow, AliasRow, BaseModelRow, RobotRow
from adapter_registry.retention import (
    ARTIFACT_GRACE_S,
    prune_versions,
    referenced_blobs,
    sweep_blobs,
)
from adapter_registry.store import AdapterStore, check_alias, check_page, check_robot_id, parse_ref
from adapter_registry.transactions import Transactions, check_json, utcnow

__all__ = ["SqlAlchemyAdapterStore", "MAX_ARTIFACT_BYTES"]

T = TypeVar("T")

# Hot read paths (champion lookup, get version, version pages) use Core statements built once:
# building ORM queries per call costs more than SQLite takes to answer them.
_AV, _AL, _BM = AdapterVersionRow.__table__, AliasRow.__table__, BaseModelRow.__table__
_TN, _R2, _AL2 = _BM.alias("tn"), _BM.alias("r2"), _AL.alias("al2")
# The version's alias names ride along in the same statement (group_concat / string_agg), so a
# lookup is one round trip.
_ALIAS_NAMES = (select(func.aggregate_strings(_AL2.c.name, ","))
                .where(_AL2.c.robot_id == _AV.c.robot_id, _AL2.c.version == _AV.c.version)
                .scalar_subquery().label("alias_names"))
_VERSION_COLS = ([*_AV.c] + [c.label(f"tn_{c.name}") for c in _TN.c] + [c.label(f"r2_{c.name}") for c in _R2.c]
                 + [_ALIAS_NAMES])
_VERSION_FROM = (_AV.outerjoin(_TN, _TN.c.id == _AV.c.tasknet_id).outerjoin(_R2, _R2.c.id == _AV.c.r2snet_id))
_BY_VERSION = select(*_VERSION_COLS).select_from(_VERSION_FROM).where(
    _AV.c.robot_id == bindparam("robot"), _AV.c.version == bindparam("version"))
_BY_ALIAS = select(*_VERSION_COLS).select_from(
    _AL.join(_AV, and_(_AV.c.robot_id == _AL.c.robot_id, _AV.c.version == _AL.c.version))
    .outerjoin(_TN, _TN.c.id == _AV.c.tasknet_id).outerjoin(_R2, _R2.c.id == _AV.c.r2snet_id)).where(
    _AL.c.robot_id == bindparam("robot"), _AL.c.name == bindparam("alias"))
_ROBOT_EXISTS = select(RobotRow.__table__.c.id).where(RobotRow.__table__.c.id == bindparam("robot"))
MAX_ARTIFACT_BYTES = 2 * 1024**3


class SqlAlchemyAdapterStore(AdapterStore):
    def __init__(self, url: str, artifact_store: ArtifactStore, *, clock: Callable[[], datetime] | None = None,
                 sqlite_synchronous: str | None = None, migrate: bool = True):
        self.url = db.normalize_url(url)
        # the process's one engine for this URL, shared with a database artifact / signature store
        self._engine_lease = engines.lease(self.url, migrate=migrate, sqlite_synchronous=sqlite_synchronous)
        self.engine = self._engine_lease.engine
        self.transactions = Transactions(self.engine)
        self._read, self._read_core, self._write = (self.transactions.read, self.transactions.read_core,
                                                    self.transactions.write)
        self._pg = self.transactions.postgres
        self.artifacts = artifact_store
        self._now = clock or utcnow
        self.jobs = SqlJobQueue(self.transactions, self._now)
        self.aliases = SqlAliases(self.transactions, self._now)
        self.datasets = SqlDatasets(self.transactions, self._now)

    def close(self) -> None:
        self._engine_lease.release()
        self.artifacts.close()

    def _lock_robot(self, s: Session, robot_id: str) -> RobotRow:
        q = select(RobotRow).where(RobotRow.id == robot_id)
        row = s.execute(q.with_for_update() if self._pg else q).scalar_one_or_none()
        if row is None:
            raise UnknownRobot(robot_id)
        return row

    # -- robots and base models ----------------------------------------------------------------
    def ensure_robot(self, robot_id: str, environment: str | None = None,
                     tags: dict[str, str] | None = None) -> Robot:
        check_robot_id(robot_id)
        if tags is not None:
            if not isinstance(tags, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in tags.items()):
                raise InvalidInput("robot tags must be a dict of strings to strings")
        if environment is not None and (not isinstance(environment, str) or len(environment) > 128):
            raise InvalidInput("robot environment must be a string of at most 128 characters")

        # Read first: an orchestrator calls this for every onboarding message, and a robot that
        # exists unchanged should not take the write lock.
        def peek(s: Session) -> Robot | None:
            row = s.get(RobotRow, robot_id)
            return None if row is None else row.to_entity()

        known = self._read(peek)
        if known is not None and environment in (None, known.environment) and tags in (None, known.tags):
            return known

        def txn(s: Session) -> Robot:
            q = select(RobotRow).where(RobotRow.id == robot_id)
            row = s.execute(q.with_for_update() if self._pg else q).scalar_one_or_none()
            if row is None:
                row = RobotRow(id=robot_id, environment=environment, tags=dict(tags or {}), created=self._now(),
                               last_version=0)
                s.add(row)
                s.flush()
            else:
                if environment is not None:
                    row.environment = environment
                if tags is not None:
                    row.tags = dict(tags)
            return row.to_entity()

        return self._write(txn, retry_integrity=True)

    def get_robot(self, robot_id: str) -> Robot:
        check_robot_id(robot_id)

        def q(s: Session) -> Robot:
            row = s.get(RobotRow, robot_id)
            if row is None:
                raise UnknownRobot(robot_id)
            return row.to_entity()

        return self._read(q)

    def list_robots(self, page: int = 1, page_size: int = 50, environment: str | None = None) -> Page[Robot]:
        check_page(page, page_size)

        def q(s: Session) -> Page[Robot]:
            where = [] if environment is None else [RobotRow.environment == environment]
            total = s.execute(select(func.count()).select_from(RobotRow).where(*where)).scalar_one()
            rows = s.execute(select(RobotRow).where(*where).order_by(RobotRow.id)
                             .offset((page - 1) * page_size).limit(page_size)).scalars()
            return Page([r.to_entity() for r in rows], page, page_size, total)

        return self._read(q)

    def ensure_base_model(self, kind: str, name: str, version: str, sha256: str | None = None) -> BaseModel:
        if kind not in BASE_MODEL_KINDS:
            raise InvalidInput(f"base model kind must be one of {', '.join(BASE_MODEL_KINDS)}, got {kind!r}")
        if not name or not version:
            raise InvalidInput("base model name and version must be non-empty")
        if sha256 is not None and (len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256)):
            raise InvalidInput(f"base model checksum must be a lower-case sha256 hex digest, got {sha256!r}")

        def txn(s: Session) -> BaseModel:
            row = s.execute(select(BaseModelRow).where(BaseModelRow.kind == kind, BaseModelRow.name == name,
                                                       BaseModelRow.version == str(version))).scalar_one_or_none()
            if row is None:
                row = BaseModelRow(kind=kind, name=name, version=str(version), sha256=sha256, created=self._now())
                s.add(row)
                s.flush()
            elif sha256 is not None and row.sha256 is not None and row.sha256 != sha256:
                raise ChecksumMismatch(f"{kind} {name} {version} was registered with sha256 {row.sha256}, not {sha256}")
            elif sha256 is not None and row.sha256 is None:
                row.sha256 = sha256
            return row.to_entity()

        return self._write(txn, retry_integrity=True)

    def get_base_model(self, base_model_id: int) -> BaseModel:
        return self.transactions.read_entity(BaseModelRow, base_model_id, UnknownBaseModel(base_model_id))

    # -- versions ------------------------------------------------------------------------------
    def register_version(self, robot_id: str, artifact: bytes | str | os.PathLike[str], *,
                         metrics: dict[str, Any], config: dict[str, Any] | None = None,
                         dataset_fingerprint: str | None = None, tasknet_id: int | None = None,
                         r2snet_id: int | None = None, parent_version: int | None = None,
                         job_id: int | None = None) -> AdapterVersion:
        check_robot_id(robot_id)
        if job_id is not None and (isinstance(job_id, bool) or not isinstance(job_id, int) or job_id < 1):
            raise InvalidInput(f"job id must be a positive integer, got {job_id!r}")
        metrics = check_json("metrics", metrics)
        config = check_json("config", config if config is not None else {})
        if dataset_fingerprint is not None and (not isinstance(dataset_fingerprint, str) or len(dataset_fingerprint) > 128):
            raise InvalidInput("dataset fingerprint must be a string of at most 128 characters")
        if parent_version is not None and (not isinstance(parent_version, int) or parent_version < 1):
            raise InvalidInput(f"parent version must be a positive integer, got {parent_version!r}")
        data = self._artifact_bytes(artifact)
        check_safetensors(data)
        # Blob first: if the transaction below fails, an unreferenced blob is left for gc,
        # never a version row without its weights.
        info = self.artifacts.put(data)

        def txn(s: Session) -> AdapterVersion:
            if job_id is not None:  # idempotent on the job: a rerun gets the version already registered
                existing = self._version_of_job(s, job_id)
                if existing is not None:
                    if existing.robot_id != robot_id:
                        raise InvalidInput(f"job {job_id} registered a version of robot {existing.robot_id!r}, "
                                           f"not of {robot_id!r}")
                    return existing
            table = cast(Table, RobotRow.__table__)
            n = s.execute(update(table).where(table.c.id == robot_id)
                          .values(last_version=table.c.last_version + 1)
                          .returning(table.c.last_version)).scalar_one_or_none()
            if n is None:
                raise UnknownRobot(robot_id)
            if parent_version is not None and s.execute(
                    select(AdapterVersionRow.id).where(AdapterVersionRow.robot_id == robot_id,
                                                       AdapterVersionRow.version == parent_version)).first() is None:
                raise UnknownVersion(robot_id, parent_version)
            tn = self._base_of_kind(s, tasknet_id, TASKNET)
            r2 = self._base_of_kind(s, r2snet_id, R2SNET)
            row = AdapterVersionRow(robot_id=robot_id, version=n, parent_version=parent_version, tasknet_id=tasknet_id,
                                    r2snet_id=r2snet_id, dataset_fingerprint=dataset_fingerprint, config=config,
                                    metrics=metrics, artifact_sha256=info.sha256, artifact_size=info.size,
                                    artifact_uri=info.uri, created=self._now(), job_id=job_id)
            s.add(row)
            s.flush()
            return row.to_entity(tn, r2)

        # Two registrations of one job racing on PostgreSQL: the unique job_id index refuses the
        # second insert, and its retry finds the first one's version.
        return self._write(txn, retry_integrity=job_id is not None)

    def _version_of_job(self, s: Session, job_id: int) -> AdapterVersion | None:
        row = s.execute(select(AdapterVersionRow).where(AdapterVersionRow.job_id == job_id)).scalar_one_or_none()
        if row is None:
            return None
        names = s.execute(select(AliasRow.name).where(AliasRow.robot_id == row.robot_id,
                                                      AliasRow.version == row.version)).scalars()
        return row.to_entity(self._base_of_kind(s, row.tasknet_id, TASKNET),
                             self._base_of_kind(s, row.r2snet_id, R2SNET), names)

    def version_for_job(self, job_id: int) -> AdapterVersion | None:
        return self._read(lambda s: self._version_of_job(s, job_id))

    @staticmethod
    def _artifact_bytes(artifact: bytes | str | os.PathLike[str]) -> bytes:
        if isinstance(artifact, (bytes, bytearray, memoryview)):
            data = bytes(artifact)
        elif isinstance(artifact, (str, os.PathLike)):
            path = Path(artifact)
            if not path.is_file():
                raise InvalidInput(f"artifact file {path} does not exist")
            if path.stat().st_size > MAX_ARTIFACT_BYTES:
                raise InvalidInput(f"artifact file {path} is larger than {MAX_ARTIFACT_BYTES} bytes")
            data = path.read_bytes()
        else:
            raise InvalidInput(f"artifact must be bytes or a file path, got {type(artifact).__name__}")
        if len(data) > MAX_ARTIFACT_BYTES:
            raise InvalidInput(f"artifact is larger than {MAX_ARTIFACT_BYTES} bytes")
        return data

    @staticmethod
    def _base_of_kind(s: Session, base_id: int | None, kind: str) -> BaseModelRow | None:
        if base_id is None:
            return None
        row = s.get(BaseModelRow, base_id)
        if row is None:
            raise UnknownBaseModel(base_id)
        if row.kind != kind:
            raise InvalidInput(f"base model {base_id} is a {row.kind}, not a {kind}")
        return row

    def _one_version(self, statement: Any, params: dict[str, Any], not_found: Exception) -> AdapterVersion:
        """The version one hot lookup finds; ``UnknownRobot`` or ``not_found`` when none."""
        def q(c: Connection) -> AdapterVersion:
            m = c.execute(statement, params).mappings().first()
            if m is None:
                if c.execute(_ROBOT_EXISTS, {"robot": params["robot"]}).first() is None:
                    raise UnknownRobot(params["robot"])
                raise not_found
            return AdapterVersionRow.entity_from_mapping(m)

        return self._read_core(q)

    def get_version(self, robot_id: str, version: int) -> AdapterVersion:
        check_robot_id(robot_id)
        return self._one_version(_BY_VERSION, {"robot": robot_id, "version": version},
                                 UnknownVersion(robot_id, version))

    def get_alias(self, robot_id: str, alias: str = CHAMPION) -> AdapterVersion:
        check_robot_id(robot_id)
        check_alias(alias)
        return self._one_version(_BY_ALIAS, {"robot": robot_id, "alias": alias}, UnknownAlias(robot_id, alias))

    def resolve(self, ref: str) -> AdapterVersion:
        r = parse_ref(ref)
        if r.version is not None:
            return self.get_version(r.robot_id, r.version)
        return self.get_alias(r.robot_id, r.alias or CHAMPION)

    def list_versions(self, robot_id: str, page: int = 1, page_size: int = 50) -> Page[AdapterVersion]:
        check_robot_id(robot_id)
        check_page(page, page_size)

        def q(c: Connection) -> Page[AdapterVersion]:
            if c.execute(_ROBOT_EXISTS, {"robot": robot_id}).first() is None:
                raise UnknownRobot(robot_id)
            total = c.execute(select(func.count()).select_from(_AV).where(_AV.c.robot_id == robot_id)).scalar_one()
            rows = c.execute(select(*_VERSION_COLS).select_from(_VERSION_FROM).where(_AV.c.robot_id == robot_id)
                             .order_by(_AV.c.version.desc()).offset((page - 1) * page_size).limit(page_size)).mappings()
            return Page([AdapterVersionRow.entity_from_mapping(m) for m in rows], page, page_size, total)

        return self._read_core(q)

    def read_artifact(self, version: AdapterVersion | str) -> bytes:
        v = self.resolve(version) if isinstance(version, str) else version
        return self.artifacts.get(v.artifact_sha256)

    def diff(self, a: str, b: str) -> VersionDiff:
        return VersionDiff.between(self.resolve(a), self.resolve(b))

    # -- aliases (adapter_registry/aliases.py) ------------------------------------------------
    def set_alias(self, robot_id: str, alias: str, version: int, reason: str = "") -> AliasEvent:
        return self.aliases.set_alias(robot_id, alias, version, reason)

    def delete_alias(self, robot_id: str, alias: str, reason: str = "") -> AliasEvent:
        return self.aliases.delete_alias(robot_id, alias, reason)

    def list_aliases(self, robot_id: str) -> dict[str, int]:
        return self.aliases.list_aliases(robot_id)

    def alias_history(self, robot_id: str, alias: str | None = None) -> list[AliasEvent]:
        return self.aliases.alias_history(robot_id, alias)

    def alias_events_after(self, event_id: int, limit: int = 200) -> list[AliasEvent]:
        return self.aliases.alias_events_after(event_id, limit)

    def rollback(self, robot_id: str, alias: str = CHAMPION, reason: str = "") -> AliasEvent:
        return self.aliases.rollback(robot_id, alias, reason)

    # -- retention -----------------------------------------------------------------------------
    def gc(self, keep_last: int = 5, dry_run: bool = False, artifact_grace_s: float = ARTIFACT_GRACE_S) -> GcReport:
        if not isinstance(keep_last, int) or keep_last < 1:
            raise InvalidInput(f"keep_last must be an integer >= 1, got {keep_last!r}")

        doomed, kept = (self._read if dry_run else self._write)(lambda s: prune_versions(s, keep_last, dry_run))
        report = GcReport(keep_last, dry_run, [f"{r}/{v}" for r, v in doomed], kept)
        if dry_run:
            return report
        n, freed = sweep_blobs(self.artifacts, self._read(referenced_blobs), artifact_grace_s)
        return GcReport(keep_last, dry_run, report.deleted_versions, kept, n, freed)

    # -- maintenance ---------------------------------------------------------------------------
    def database_size_bytes(self) -> int:
        return db.database_size_bytes(self.engine)
