"""The adaptation job queue, in the registry's database beside the adapter store (table
``jobs``): enqueue, claim with a lease, heartbeat, complete / fail / cancel, list.

A claim picks the oldest claimable job (``FOR UPDATE SKIP LOCKED`` on PostgreSQL) and takes it
with a compare-and-set UPDATE whose WHERE repeats the claimability test, so only one worker's
UPDATE can match. A job whose lease ran out is claimable again until its attempts are used up;
then the next claim fails it. Times come from the store's clock (a fake one in tests).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from datetime import datetime, timedelta
from typing import Any, cast

from sqlalchemy import CursorResult, Table, and_, func, or_, select, update
from sqlalchemy.orm import Session

from adapter_registry.entities import CANCELLED, FAILED, JOB_STATES, QUEUED, RUNNING, SUCCEEDED, Job, Page
from adapter_registry.errors import InvalidInput, JobCancelled, JobStateError, LeaseLost, UnknownJob
from adapter_registry.models import JobRow
from adapter_registry.store import JobQueue, check_page, check_robot_id
from adapter_registry.transactions import Retry, Transactions, check_json, require_robot

__all__ = ["SqlJobQueue"]


class SqlJobQueue(JobQueue):
    """The job queue on ``transactions``' database; ``clock() -> aware UTC datetime``."""

    def __init__(self, transactions: Transactions, clock: Callable[[], datetime]):
        self._tx = transactions
        self._now = clock

    def enqueue(self, robot_id: str, payload: dict[str, Any], max_attempts: int = 3) -> Job:
        check_robot_id(robot_id)
        payload = check_json("payload", payload)
        if not isinstance(max_attempts, int) or max_attempts < 1:
            raise InvalidInput(f"max_attempts must be an integer >= 1, got {max_attempts!r}")

        def txn(s: Session) -> Job:
            require_robot(s, robot_id)
            now = self._now()
            j = JobRow(robot_id=robot_id, state=QUEUED, payload=payload, attempts=0, max_attempts=max_attempts,
                       progress=0.0, created=now, updated=now)
            s.add(j)
            s.flush()
            return j.to_entity()

        return self._tx.write(txn)

    def claim(self, worker_id: str, lease_seconds: float = 60.0) -> Job | None:
        if not worker_id or not isinstance(worker_id, str) or len(worker_id) > 128:
            raise InvalidInput("worker id must be a non-empty string of at most 128 characters")
        if not lease_seconds > 0:
            raise InvalidInput(f"lease must be positive, got {lease_seconds!r}")
        t = cast(Table, JobRow.__table__)

        def txn(s: Session) -> Job | None:
            now = self._now()
            expired = and_(t.c.state == RUNNING, t.c.lease_expiry < now)
            # Dead workers used up every attempt: fail the job instead of retrying forever.
            s.execute(update(t).where(expired, t.c.attempts >= t.c.max_attempts).values(
                state=FAILED, finished=now, updated=now, lease_expiry=None,
                error=func.coalesce(t.c.error, "") + "lease expired on the last attempt (worker " +
                func.coalesce(t.c.worker_id, "?") + " stopped sending heartbeats)"))
            claimable = or_(t.c.state == QUEUED, and_(expired, t.c.attempts < t.c.max_attempts))
            pick = select(t.c.id).where(claimable).order_by(t.c.id).limit(1)
            job_id = s.execute(pick.with_for_update(skip_locked=True) if self._tx.postgres else pick).scalar()
            if job_id is None:
                return None
            res = cast(CursorResult, s.execute(update(t).where(t.c.id == job_id, claimable).values(
                state=RUNNING, worker_id=worker_id, attempts=t.c.attempts + 1, updated=now,
                lease_expiry=now + timedelta(seconds=lease_seconds))))
            if res.rowcount != 1:
                raise Retry()  # another worker took it between our SELECT and UPDATE
            return s.get(JobRow, job_id, populate_existing=True).to_entity()  # type: ignore[union-attr]

        return self._tx.write(txn)

    def _owned(self, s: Session, job_id: int, worker_id: str) -> JobRow:
        j = s.get(JobRow, job_id, with_for_update=self._tx.postgres)
        if j is None:
            raise UnknownJob(job_id)
        if j.state == CANCELLED:
            raise JobCancelled(f"job {job_id} was cancelled")
        if j.state != RUNNING or j.worker_id != worker_id:
            raise LeaseLost(f"job {job_id} is {j.state} and held by {j.worker_id or 'nobody'}, not {worker_id}")
        return j

    def heartbeat(self, job_id: int, worker_id: str, progress: float | None = None,
                  message: str | None = None, lease_seconds: float = 60.0) -> Job:
        if progress is not None:
            if isinstance(progress, bool) or not isinstance(progress, (int, float)) or not math.isfinite(progress):
                raise InvalidInput(f"progress must be a finite number in [0, 1], got {progress!r}")
            # Clamp rather than refuse: a heartbeat that fails over 1.0000001 would let the lease lapse.
            progress = min(1.0, max(0.0, float(progress)))

        def txn(s: Session) -> Job:
            j = self._owned(s, job_id, worker_id)
            now = self._now()
            j.lease_expiry, j.updated = now + timedelta(seconds=lease_seconds), now
            if progress is not None:
                j.progress = float(progress)
            if message is not None:
                j.message = message
            return j.to_entity()

        return self._tx.write(txn)

    def complete(self, job_id: int, worker_id: str, result: dict[str, Any]) -> Job:
        result = check_json("result", result)

        def txn(s: Session) -> Job:
            j = self._owned(s, job_id, worker_id)
            now = self._now()
            j.state, j.result, j.progress, j.lease_expiry, j.updated, j.finished = SUCCEEDED, result, 1.0, None, now, now
            return j.to_entity()

        return self._tx.write(txn)

    def fail(self, job_id: int, worker_id: str, error: str, retry: bool = False) -> Job:
        """``retry=True`` re-queues the job while attempts remain (transient failures);
        the default is a final failure (a deterministic error would fail again)."""

        def txn(s: Session) -> Job:
            j = self._owned(s, job_id, worker_id)
            now = self._now()
            j.error, j.updated, j.lease_expiry = str(error), now, None
            if retry and j.attempts < j.max_attempts:
                j.state, j.worker_id = QUEUED, None
            else:
                j.state, j.finished = FAILED, now
            return j.to_entity()

        return self._tx.write(txn)

    def cancel(self, job_id: int, reason: str = "") -> Job:
        def txn(s: Session) -> Job:
            j = s.get(JobRow, job_id, with_for_update=self._tx.postgres)
            if j is None:
                raise UnknownJob(job_id)
            if j.state in (SUCCEEDED, FAILED):
                raise JobStateError(f"job {job_id} already {j.state}; it cannot be cancelled")
            if j.state != CANCELLED:
                now = self._now()
                j.state, j.lease_expiry, j.updated, j.finished = CANCELLED, None, now, now
                j.message = reason or "cancelled"
            return j.to_entity()

        return self._tx.write(txn)

    def get(self, job_id: int) -> Job:
        return self._tx.read_entity(JobRow, job_id, UnknownJob(job_id))

    def list(self, robot_id: str | None = None, state: str | None = None,
             page: int = 1, page_size: int = 50) -> Page[Job]:
        check_page(page, page_size)
        if state is not None and state not in JOB_STATES:
            raise InvalidInput(f"job state must be one of {', '.join(JOB_STATES)}, got {state!r}")

        def q(s: Session) -> Page[Job]:
            where = []
            if robot_id is not None:
                check_robot_id(robot_id)
                require_robot(s, robot_id)
                where.append(JobRow.robot_id == robot_id)
            if state is not None:
                where.append(JobRow.state == state)
            total = s.execute(select(func.count()).select_from(JobRow).where(*where)).scalar_one()
            rows = s.execute(select(JobRow).where(*where).order_by(JobRow.id.desc())
                             .offset((page - 1) * page_size).limit(page_size)).scalars()
            return Page([j.to_entity() for j in rows], page, page_size, total)

        return self._tx.read(q)
