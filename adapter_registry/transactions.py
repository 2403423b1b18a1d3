"""Short transactions on the registry's database, shared by the adapter store
(``sqlalchemy_store``) and the job queue (``job_queue``).

- ``Transactions.write``: on SQLite BEGIN IMMEDIATE (the write lock first, waiting up to the busy
  timeout), on PostgreSQL row locks; transient lock errors are retried with jittered backoff, so
  callers never see 'database is locked'. Raise ``Retry`` inside one to run it again.
- ``Transactions.read`` / ``read_core``: an ORM session / a Core connection; PostgreSQL reads run
  in autocommit (each lookup is one statement, consistent on its own).
"""
from __future__ import annotations

import json
import random
import time
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any, TypeVar

from sqlalchemy import Connection, Engine, select
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlalchemy.orm import Session

from adapter_registry import db
from adapter_registry.errors import InvalidInput, RegistryBusy, UnknownRobot
from adapter_registry.models import RobotRow

__all__ = ["Transactions", "Retry", "check_json", "require_robot", "is_transient", "utcnow", "WRITE_ATTEMPTS"]

T = TypeVar("T")
WRITE_ATTEMPTS = 10


def utcnow() -> datetime:
    return datetime.now(UTC)


def check_json(name: str, value: Any) -> Any:
    """Plain JSON only (PostgreSQL's JSONB refuses NaN, and a registry must round-trip)."""
    if not isinstance(value, dict):
        raise InvalidInput(f"{name} must be a JSON object (dict), got {type(value).__name__}")
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"{name} is not plain JSON (finite numbers, strings, lists, dicts): {exc}") from None


def is_transient(exc: DBAPIError) -> bool:
    msg = str(exc.orig).lower() if exc.orig is not None else str(exc).lower()
    sqlstate = getattr(exc.orig, "sqlstate", None)
    return ("database is locked" in msg or "database is busy" in msg or "deadlock" in msg
            or sqlstate in ("40001", "40P01", "55P03"))


class Retry(Exception):
    """Raised inside a write transaction to roll it back and run it again."""


def require_robot(s: Session, robot_id: str) -> None:
    if s.execute(select(RobotRow.id).where(RobotRow.id == robot_id)).first() is None:
        raise UnknownRobot(robot_id)


class Transactions:
    def __init__(self, engine: Engine):
        self.engine = engine
        self.postgres = engine.dialect.name == "postgresql"
        self._write_engine = db.write_engine(engine)
        self._read_engine = engine.execution_options(isolation_level="AUTOCOMMIT") if self.postgres else engine

    def read(self, fn: Callable[[Session], T]) -> T:
        for attempt in (0, 1):
            try:
                with Session(self._read_engine, expire_on_commit=False) as s, s.begin():
                    return fn(s)
            except DBAPIError as exc:
                # A pooled connection died (server restart): the pool drops it; read once more.
                if not exc.connection_invalidated or attempt:
                    raise
        raise AssertionError("unreachable")

    def read_core(self, fn: Callable[[Connection], T]) -> T:
        for attempt in (0, 1):
            try:
                with self._read_engine.connect() as conn:
                    return fn(conn)
            except DBAPIError as exc:
                if not exc.connection_invalidated or attempt:
                    raise
        raise AssertionError("unreachable")

    def read_entity(self, row_class: type, key: Any, not_found: Exception) -> Any:
        """The row ``row_class`` with primary key ``key`` as its entity (``to_entity()``), or
        raise ``not_found``."""
        def q(s: Session) -> Any:
            row = s.get(row_class, key)
            if row is None:
                raise not_found
            return row.to_entity()

        return self.read(q)

    def write(self, fn: Callable[[Session], T], *, retry_integrity: bool = False) -> T:
        delay, start = 0.005, time.monotonic()
        for attempt in range(WRITE_ATTEMPTS):
            try:
                with Session(self._write_engine, expire_on_commit=False) as s, s.begin():
                    return fn(s)
            except Retry:
                pass
            except IntegrityError:
                # A concurrent insert of the same key (e.g. two processes creating one robot).
                if not retry_integrity or attempt == WRITE_ATTEMPTS - 1:
                    raise
            except (OperationalError, DBAPIError) as exc:
                if not is_transient(exc):
                    raise
                # The busy timeout already waited; keep retrying only within that same budget.
                if attempt == WRITE_ATTEMPTS - 1 or time.monotonic() - start > db.SQLITE_BUSY_TIMEOUT_S:
                    raise RegistryBusy(f"registry database stayed locked for {time.monotonic() - start:.0f} s "
                                       "(another process holds a long write transaction)") from exc
            time.sleep(delay * random.uniform(0.5, 1.5))
            delay = min(delay * 2, 0.5)
        raise RuntimeError("write transaction kept conflicting")  # pragma: no cover - Retry storm
