"""Dataset versions on SQLAlchemy: every labelled upload of a robot, with its lineage, and the
datasets each adapter version was trained on (adapter_registry/sqlalchemy_store.py composes
it as ``store.datasets``).

A dataset is identified by its content hash (the accepted upload's manifest digest), so the
same frames uploaded twice are one dataset. Its held-out frames are fixed when it is first
recorded: later jobs score on the same frames whatever their settings, and never train on
them. ``trusted_version`` is set once, when a job trained on the dataset promotes a champion
(fleet/services/gate.py judges later candidates on those frames too).
"""
from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from adapter_registry.entities import Dataset
from adapter_registry.errors import InvalidInput, NotFound, UnknownRobot, UnknownVersion
from adapter_registry.models import AdapterVersionRow, DatasetRow, RobotRow, VersionDatasetRow
from adapter_registry.store import DatasetLog, check_robot_id
from adapter_registry.transactions import Transactions, check_json, require_robot

__all__ = ["SqlDatasets", "check_dataset_fields"]

_DIGEST = re.compile(r"^[0-9a-f]{64}$")


def check_dataset_fields(fingerprint: str, n_images: int, boxes_per_class: dict[str, int], heldout: list[int],
                         blobs: list[str]) -> None:
    """InvalidInput unless the fields describe a dataset: a sha256 fingerprint, counts >= 0,
    held-out indices among the images, blob digests."""
    if not isinstance(fingerprint, str) or not _DIGEST.match(fingerprint):
        raise InvalidInput(f"dataset fingerprint must be a lower-case sha256 hex digest, got {str(fingerprint)[:80]!r}")
    if isinstance(n_images, bool) or not isinstance(n_images, int) or n_images < 0:
        raise InvalidInput(f"dataset image count must be an integer >= 0, got {n_images!r}")
    check_json("boxes per class", boxes_per_class)
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in boxes_per_class.values()):
        raise InvalidInput("dataset boxes per class must be integers >= 0")
    if not isinstance(heldout, list) or not all(isinstance(i, int) and 0 <= i < n_images for i in heldout) \
            or len(set(heldout)) != len(heldout):
        raise InvalidInput("dataset held-out frames must be distinct image indices")
    if not isinstance(blobs, list) or not all(isinstance(b, str) and _DIGEST.match(b) for b in blobs):
        raise InvalidInput("dataset blobs must be sha256 hex digests")


class SqlDatasets(DatasetLog):
    def __init__(self, transactions: Transactions, clock: Callable[[], datetime]):
        self._tx = transactions
        self._read, self._write = transactions.read, transactions.write
        self._now = clock

    def _lock_robot(self, s: Session, robot_id: str) -> None:
        q = select(RobotRow.id).where(RobotRow.id == robot_id)
        if s.execute(q.with_for_update() if self._tx.postgres else q).first() is None:
            raise UnknownRobot(robot_id)

    def record(self, robot_id: str, fingerprint: str, *, n_images: int, boxes_per_class: dict[str, int],
               heldout: list[int], blobs: list[str], job_id: int | None = None) -> Dataset:
        check_robot_id(robot_id)
        check_dataset_fields(fingerprint, n_images, boxes_per_class, heldout, blobs)

        def txn(s: Session) -> Dataset:
            self._lock_robot(s, robot_id)  # one parent chain per robot: records of one robot take turns
            known = s.execute(select(DatasetRow).where(DatasetRow.robot_id == robot_id,
                                                       DatasetRow.fingerprint == fingerprint)).scalar_one_or_none()
            if known is not None:  # the same frames again (or a job's rerun): the dataset already recorded
                return known.to_entity()
            parent = s.execute(select(DatasetRow.id).where(DatasetRow.robot_id == robot_id)
                               .order_by(DatasetRow.id.desc()).limit(1)).scalar_one_or_none()
            row = DatasetRow(robot_id=robot_id, fingerprint=fingerprint, parent_id=parent, n_images=n_images,
                             boxes_per_class=dict(boxes_per_class), heldout=sorted(heldout), blobs=list(blobs),
                             job_id=job_id, trusted_version=None, created=self._now())
            s.add(row)
            s.flush()
            return row.to_entity()

        return self._write(txn, retry_integrity=True)

    def of_robot(self, robot_id: str) -> list[Dataset]:
        check_robot_id(robot_id)

        def q(s: Session) -> list[Dataset]:
            require_robot(s, robot_id)
            rows = s.execute(select(DatasetRow).where(DatasetRow.robot_id == robot_id).order_by(DatasetRow.id)).scalars()
            return [r.to_entity() for r in rows]

        return self._read(q)

    def mark_trusted(self, robot_id: str, dataset_id: int, version: int) -> Dataset:
        check_robot_id(robot_id)

        def txn(s: Session) -> Dataset:
            row = s.get(DatasetRow, dataset_id)
            if row is None or row.robot_id != robot_id:
                raise NotFound(f"robot {robot_id!r} has no dataset {dataset_id}")
            if row.trusted_version is None:  # the first champion it produced: kept
                row.trusted_version = version
            return row.to_entity()

        return self._write(txn)

    def link_version(self, robot_id: str, version: int, dataset_ids: Iterable[int]) -> None:
        check_robot_id(robot_id)
        ids = sorted(set(int(i) for i in dataset_ids))

        def txn(s: Session) -> None:
            if s.execute(select(AdapterVersionRow.id).where(AdapterVersionRow.robot_id == robot_id,
                                                            AdapterVersionRow.version == version)).first() is None:
                raise UnknownVersion(robot_id, version)
            have = set(s.execute(select(VersionDatasetRow.dataset_id).where(
                VersionDatasetRow.robot_id == robot_id, VersionDatasetRow.version == version)).scalars())
            known = {i for i, r in s.execute(select(DatasetRow.id, DatasetRow.robot_id).where(DatasetRow.id.in_(ids)))
                     if r == robot_id}
            if set(ids) - known:
                raise NotFound(f"robot {robot_id!r} has no dataset {sorted(set(ids) - known)[0]}")
            s.add_all(VersionDatasetRow(robot_id=robot_id, version=version, dataset_id=i) for i in ids if i not in have)

        self._write(txn)

    def of_version(self, robot_id: str, version: int) -> list[Dataset]:
        check_robot_id(robot_id)

        def q(s: Session) -> list[Dataset]:
            rows = s.execute(select(DatasetRow).join(VersionDatasetRow, VersionDatasetRow.dataset_id == DatasetRow.id)
                             .where(VersionDatasetRow.robot_id == robot_id, VersionDatasetRow.version == version)
                             .order_by(DatasetRow.id)).scalars()
            return [r.to_entity() for r in rows]

        return self._read(q)
