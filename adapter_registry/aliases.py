"""Aliases and their history on SQLAlchemy: the part of the registry store that moves names
(``champion``, ...) between a robot's versions (adapter_registry/sqlalchemy_store.py composes it).

Every move locks the robot row (PostgreSQL row lock, SQLite's write lock), so the history's
from -> to chain has no gaps.
"""
from __future__ import annotations

from collections.abc import Callable
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from adapter_registry.entities import CHAMPION, AliasEvent
from adapter_registry.errors import InvalidInput, NothingToRollback, UnknownAlias, UnknownRobot, UnknownVersion
from adapter_registry.models import AdapterVersionRow, AliasHistoryRow, AliasRow, RobotRow
from adapter_registry.retention import live_versions, rollback_target
from adapter_registry.store import check_alias, check_robot_id
from adapter_registry.transactions import Transactions, require_robot

__all__ = ["SqlAliases"]


class SqlAliases:
    def __init__(self, transactions: Transactions, clock: Callable[[], datetime]):
        self._tx = transactions
        self._read, self._write = transactions.read, transactions.write
        self._now = clock

    def _lock_robot(self, s: Session, robot_id: str) -> RobotRow:
        q = select(RobotRow).where(RobotRow.id == robot_id)
        row = s.execute(q.with_for_update() if self._tx.postgres else q).scalar_one_or_none()
        if row is None:
            raise UnknownRobot(robot_id)
        return row

    def _append_history(self, s: Session, robot_id: str, alias: str, from_v: int | None, to_v: int | None,
                        action: str, reason: str) -> AliasEvent:
        e = AliasHistoryRow(robot_id=robot_id, alias=alias, from_version=from_v, to_version=to_v, action=action,
                            reason=reason or "", created=self._now())
        s.add(e)
        s.flush()
        return e.to_entity()

    def _move_alias(self, s: Session, robot_id: str, alias: str, version: int, action: str,
                    reason: str) -> AliasEvent:
        if s.execute(select(AdapterVersionRow.id).where(AdapterVersionRow.robot_id == robot_id,
                                                        AdapterVersionRow.version == version)).first() is None:
            raise UnknownVersion(robot_id, version)
        cur = s.get(AliasRow, (robot_id, alias))
        from_v = cur.version if cur is not None else None
        if cur is None:
            s.add(AliasRow(robot_id=robot_id, name=alias, version=version, updated=self._now()))
        else:
            cur.version, cur.updated = version, self._now()
        return self._append_history(s, robot_id, alias, from_v, version, action, reason)

    def set_alias(self, robot_id: str, alias: str, version: int, reason: str = "") -> AliasEvent:
        check_robot_id(robot_id)
        check_alias(alias)
        if not isinstance(version, int) or version < 1:
            raise InvalidInput(f"version must be a positive integer, got {version!r}")

        def txn(s: Session) -> AliasEvent:
            self._lock_robot(s, robot_id)
            cur = s.get(AliasRow, (robot_id, alias))
            if cur is not None and cur.version == version:
                # Already there: promoting twice is a no-op, not a second history entry.
                last = s.execute(select(AliasHistoryRow).where(AliasHistoryRow.robot_id == robot_id,
                                                                AliasHistoryRow.alias == alias)
                                 .order_by(AliasHistoryRow.id.desc()).limit(1)).scalar_one()
                return last.to_entity()
            return self._move_alias(s, robot_id, alias, version, "set", reason)

        return self._write(txn)

    def delete_alias(self, robot_id: str, alias: str, reason: str = "") -> AliasEvent:
        check_robot_id(robot_id)
        check_alias(alias)

        def txn(s: Session) -> AliasEvent:
            self._lock_robot(s, robot_id)
            cur = s.get(AliasRow, (robot_id, alias))
            if cur is None:
                raise UnknownAlias(robot_id, alias)
            from_v = cur.version
            s.delete(cur)
            return self._append_history(s, robot_id, alias, from_v, None, "delete", reason)

        return self._write(txn)

    def list_aliases(self, robot_id: str) -> dict[str, int]:
        check_robot_id(robot_id)

        def q(s: Session) -> dict[str, int]:
            require_robot(s, robot_id)
            return dict(s.execute(select(AliasRow.name, AliasRow.version).where(AliasRow.robot_id == robot_id)
                                  .order_by(AliasRow.name)).all())

        return self._read(q)

    def alias_history(self, robot_id: str, alias: str | None = None) -> list[AliasEvent]:
        check_robot_id(robot_id)
        if alias is not None:
            check_alias(alias)

        def q(s: Session) -> list[AliasEvent]:
            require_robot(s, robot_id)
            where = [AliasHistoryRow.robot_id == robot_id] + ([] if alias is None else [AliasHistoryRow.alias == alias])
            rows = s.execute(select(AliasHistoryRow).where(*where).order_by(AliasHistoryRow.id)).scalars()
            return [e.to_entity() for e in rows]

        return self._read(q)

    def alias_events_after(self, event_id: int, limit: int = 200) -> list[AliasEvent]:
        """Every robot's alias moves with an id above ``event_id``, oldest first, at most
        ``limit`` (the history is append-only, so a reader that keeps the last id it saw
        misses none)."""
        if not isinstance(event_id, int) or event_id < 0 or not isinstance(limit, int) or not 1 <= limit <= 1000:
            raise InvalidInput(f"event id must be >= 0 and limit in [1, 1000], got {event_id!r}, {limit!r}")

        def q(s: Session) -> list[AliasEvent]:
            rows = s.execute(select(AliasHistoryRow).where(AliasHistoryRow.id > event_id)
                             .order_by(AliasHistoryRow.id).limit(limit)).scalars()
            return [e.to_entity() for e in rows]

        return self._read(q)

    def rollback(self, robot_id: str, alias: str = CHAMPION, reason: str = "") -> AliasEvent:
        check_robot_id(robot_id)
        check_alias(alias)

        def txn(s: Session) -> AliasEvent:
            self._lock_robot(s, robot_id)
            if s.get(AliasRow, (robot_id, alias)) is None:
                raise UnknownAlias(robot_id, alias)
            events = s.execute(select(AliasHistoryRow).where(AliasHistoryRow.robot_id == robot_id,
                                                             AliasHistoryRow.alias == alias)
                               .order_by(AliasHistoryRow.id)).scalars().all()
            existing = set(s.execute(select(AdapterVersionRow.version)
                                     .where(AdapterVersionRow.robot_id == robot_id)).scalars())
            target = rollback_target(live_versions(events), existing)
            if target is None:
                raise NothingToRollback(robot_id, alias)
            return self._move_alias(s, robot_id, alias, target, "rollback", reason or "rollback")

        return self._write(txn)
