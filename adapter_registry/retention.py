"""What an alias's history implies for retention: its live versions, the version a rollback
returns to, and so which old versions gc must keep (``prune_versions``, run by
``SqlAlchemyAdapterStore.gc`` inside its transaction); then which artifact blobs nothing needs
any more (``referenced_blobs``, ``sweep_blobs``)."""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from adapter_registry.models import AdapterVersionRow, AliasHistoryRow, AliasRow, DatasetRow, JobRow

__all__ = ["live_versions", "rollback_target", "prune_versions", "referenced_blobs", "sweep_blobs",
           "ARTIFACT_GRACE_S"]

ARTIFACT_GRACE_S = 3600.0  # gc leaves unreferenced blobs younger than this (a registration may be mid-flight)


def live_versions(events: Iterable[AliasHistoryRow]) -> list[int]:
    """The alias's live versions, oldest first: a set pushes, a rollback pops back to its
    target, a delete clears. The last entry is the current version."""
    stack: list[int] = []
    for e in events:
        if e.action == "set":
            stack.append(e.to_version)  # type: ignore[arg-type]
        elif e.action == "rollback":
            if stack:
                stack.pop()
            while stack and stack[-1] != e.to_version:
                stack.pop()
            if not stack:
                stack.append(e.to_version)  # type: ignore[arg-type]
        elif e.action == "delete":
            stack.clear()
    return stack


def rollback_target(stack: list[int], existing: set[int]) -> int | None:
    """The version a rollback moves the alias to: the newest earlier live one that still exists."""
    current = stack[-1] if stack else None
    for v in reversed(stack[:-1]):
        if v != current and v in existing:
            return v
    return None


def prune_versions(s: Session, keep_last: int, dry_run: bool) -> tuple[list[tuple[str, int]], int]:
    """Inside one transaction: the versions gc removes, as sorted (robot, version), and how many
    old ones it keeps. Per robot, the ``keep_last`` newest stay, and so does every version an
    alias points at or a rollback would return to. Deleted unless ``dry_run``."""
    rank = func.row_number().over(partition_by=AdapterVersionRow.robot_id,
                                  order_by=AdapterVersionRow.version.desc()).label("rank")
    ranked = select(AdapterVersionRow.id, AdapterVersionRow.robot_id, AdapterVersionRow.version,
                    rank).subquery()
    old = s.execute(select(ranked.c.id, ranked.c.robot_id, ranked.c.version)
                    .where(ranked.c.rank > keep_last)).all()
    if not old:
        return [], 0
    robots = sorted({r for _, r, _ in old})
    protected: set[tuple[str, int]] = {(r, v) for r, v in s.execute(select(AliasRow.robot_id, AliasRow.version))}
    # A rollback must still find its target: keep each alias's previous live version.
    existing: dict[str, set[int]] = {}
    by_alias: dict[tuple[str, str], list[AliasHistoryRow]] = {}
    for k in range(0, len(robots), 500):
        chunk = robots[k:k + 500]
        for r, v in s.execute(select(AdapterVersionRow.robot_id, AdapterVersionRow.version)
                              .where(AdapterVersionRow.robot_id.in_(chunk))):
            existing.setdefault(r, set()).add(v)
        for e in s.execute(select(AliasHistoryRow).where(AliasHistoryRow.robot_id.in_(chunk))
                           .order_by(AliasHistoryRow.id)).scalars():
            by_alias.setdefault((e.robot_id, e.alias), []).append(e)
    for (r, _), events in by_alias.items():
        t = rollback_target(live_versions(events), existing.get(r, set()))
        if t is not None:
            protected.add((r, t))
    doomed = [(i, r, v) for i, r, v in old if (r, v) not in protected]
    kept = len(old) - len(doomed)
    if doomed and not dry_run:
        ids = [i for i, _, _ in doomed]
        for k in range(0, len(ids), 500):
            # The NOT EXISTS repeats the alias guard inside the statement itself.
            s.execute(delete(AdapterVersionRow).where(
                AdapterVersionRow.id.in_(ids[k:k + 500]),
                ~select(AliasRow.name).where(AliasRow.robot_id == AdapterVersionRow.robot_id,
                                             AliasRow.version == AdapterVersionRow.version).exists()),
                execution_options={"synchronize_session": False})
    return sorted((r, v) for _, r, v in doomed), kept


def referenced_blobs(s: Session) -> set[str]:
    """The blobs something still needs: every version's artifact and the ONNX its config names
    (``config["onnx"]["sha256"]``, stored beside it by fleet/services/worker.py), the blobs the
    jobs' payloads list under "blobs" (fleet/services/upload_blobs.py puts an accepted upload's
    files and manifest there, so they stay as long as its job), and every dataset's (a later job
    trains on the robot's earlier uploads, adapter_registry/datasets.py)."""
    out = set(s.execute(select(AdapterVersionRow.artifact_sha256).distinct()).scalars())
    for config in s.execute(select(AdapterVersionRow.config)).scalars():
        onnx = config.get("onnx") if isinstance(config, dict) else None
        if isinstance(onnx, dict) and isinstance(onnx.get("sha256"), str):
            out.add(onnx["sha256"])
    for blobs in s.execute(select(DatasetRow.blobs)).scalars():
        out.update(b for b in blobs or () if isinstance(b, str))
    for payload in s.execute(select(JobRow.payload)).scalars():
        blobs = payload.get("blobs") if isinstance(payload, dict) else None
        if isinstance(blobs, list):
            out.update(b for b in blobs if isinstance(b, str))
    return out


def sweep_blobs(artifacts: Any, referenced: set[str], grace_s: float) -> tuple[int, int]:
    """Delete the blobs of ``artifacts`` (an ArtifactStore) not in ``referenced`` and older than
    ``grace_s``; -> (blobs deleted, bytes freed)."""
    n, freed = 0, 0
    for digest, _size, age in artifacts.iter_blobs():
        if digest not in referenced and age >= grace_s:
            freed += artifacts.delete(digest)
            n += 1
    return n, freed
