"""The registry's abstract store API (in the style of MLflow's ``AbstractStore``) and the
reference syntax shared by the API and the CLI.

References: ``ROBOT`` (its champion), ``ROBOT/N`` (version N), ``ROBOT@ALIAS``.
Robot ids: letters, digits and ``._:-`` (no ``/`` or ``@``), at most 128 characters.
Alias names: lower-case letters, digits, ``_`` and ``-``, starting with a letter.
"""
from __future__ import annotations

import re
from abc import ABC, abstractmethod
from dataclasses import dataclass
from os import PathLike
from typing import Any

from adapter_registry.artifacts import ArtifactStore
from adapter_registry.entities import (
    CHAMPION,
    AdapterVersion,
    AliasEvent,
    BaseModel,
    Dataset,
    GcReport,
    Job,
    Page,
    Robot,
    VersionDiff,
)
from adapter_registry.errors import InvalidInput

__all__ = ["AdapterStore", "DatasetLog", "JobQueue", "Ref", "parse_ref", "check_robot_id", "check_alias", "check_page",
           "ROBOT_ID_RE", "ALIAS_RE", "MAX_PAGE_SIZE"]

ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._:-]{0,127}$")
ALIAS_RE = re.compile(r"^[a-z][a-z0-9_-]{0,63}$")
MAX_PAGE_SIZE = 1000


def check_robot_id(robot_id: str) -> str:
    if not isinstance(robot_id, str) or not ROBOT_ID_RE.match(robot_id):
        raise InvalidInput(f"invalid robot id {robot_id!r}: use letters, digits and ._:- (at most 128, no / or @)")
    return robot_id


def check_alias(alias: str) -> str:
    if not isinstance(alias, str) or not ALIAS_RE.match(alias):
        raise InvalidInput(f"invalid alias {alias!r}: lower-case letters, digits, _ and -, starting with a letter")
    return alias


def check_page(page: int, page_size: int) -> tuple[int, int]:
    if page < 1:
        raise InvalidInput(f"page must be >= 1, got {page}")
    if not 1 <= page_size <= MAX_PAGE_SIZE:
        raise InvalidInput(f"page size must be between 1 and {MAX_PAGE_SIZE}, got {page_size}")
    return page, page_size


@dataclass(frozen=True)
class Ref:
    """A parsed reference: exactly one of ``version`` / ``alias`` is set."""

    robot_id: str
    version: int | None = None
    alias: str | None = None

    def __str__(self) -> str:
        return f"{self.robot_id}/{self.version}" if self.version is not None else f"{self.robot_id}@{self.alias}"


def parse_ref(ref: str) -> Ref:
    """``"r1"`` -> r1@champion, ``"r1/3"`` -> version 3, ``"r1@staging"`` -> alias staging."""
    if not isinstance(ref, str) or not ref:
        raise InvalidInput("empty reference: use ROBOT, ROBOT/N or ROBOT@ALIAS")
    if "/" in ref:
        robot, _, n = ref.partition("/")
        if not n.isdigit() or int(n) < 1:
            raise InvalidInput(f"bad reference {ref!r}: the version after / must be a positive integer")
        return Ref(check_robot_id(robot), version=int(n))
    if "@" in ref:
        robot, _, alias = ref.partition("@")
        return Ref(check_robot_id(robot), alias=check_alias(alias))
    return Ref(check_robot_id(ref), alias=CHAMPION)


class JobQueue(ABC):
    """Adaptation jobs with leases: enqueue, claim, heartbeat, then complete, fail or cancel."""

    @abstractmethod
    def enqueue(self, robot_id: str, payload: dict[str, Any], max_attempts: int = 3) -> Job: ...

    @abstractmethod
    def claim(self, worker_id: str, lease_seconds: float = 60.0) -> Job | None:
        """Atomically take the oldest queued job (or a running job whose lease expired)."""

    @abstractmethod
    def heartbeat(self, job_id: int, worker_id: str, progress: float | None = None,
                  message: str | None = None, lease_seconds: float = 60.0) -> Job:
        """Extend the lease and record progress; LeaseLost / JobCancelled: the worker must stop."""

    @abstractmethod
    def complete(self, job_id: int, worker_id: str, result: dict[str, Any]) -> Job: ...

    @abstractmethod
    def fail(self, job_id: int, worker_id: str, error: str, retry: bool = False) -> Job:
        """``retry=True`` re-queues the job while attempts remain (transient failures)."""

    @abstractmethod
    def cancel(self, job_id: int, reason: str = "") -> Job: ...

    @abstractmethod
    def get(self, job_id: int) -> Job: ...

    @abstractmethod
    def list(self, robot_id: str | None = None, state: str | None = None,
             page: int = 1, page_size: int = 50) -> Page[Job]:
        """Newest first."""


class DatasetLog(ABC):
    """A robot's labelled uploads as dataset versions, and which ones each adapter version was
    trained on (adapter_registry/datasets.py)."""

    @abstractmethod
    def record(self, robot_id: str, fingerprint: str, *, n_images: int, boxes_per_class: dict[str, int],
               heldout: list[int], blobs: list[str], job_id: int | None = None) -> Dataset:
        """Record an upload (its parent: the robot's newest dataset so far); idempotent on
        (robot, fingerprint): the same frames again return the dataset already recorded."""

    @abstractmethod
    def of_robot(self, robot_id: str) -> list[Dataset]:
        """Oldest first."""

    @abstractmethod
    def mark_trusted(self, robot_id: str, dataset_id: int, version: int) -> Dataset:
        """Its held-out frames are trusted from now on: champion ``version`` was promoted on them
        (the first such version is kept)."""

    @abstractmethod
    def link_version(self, robot_id: str, version: int, dataset_ids: Any) -> None:
        """Version ``version`` was trained on these datasets (idempotent)."""

    @abstractmethod
    def of_version(self, robot_id: str, version: int) -> list[Dataset]:
        """The datasets version ``version`` was trained on, oldest first."""


class AdapterStore(ABC):
    """Robots, their adapter versions, and aliases with history; the versions' weights are in
    ``artifacts``, the adaptation jobs in ``jobs`` (the queue beside the store) and the robots'
    labelled uploads in ``datasets``."""

    artifacts: ArtifactStore
    jobs: JobQueue
    datasets: DatasetLog

    # -- robots and base models ---------------------------------------------------------------
    @abstractmethod
    def ensure_robot(self, robot_id: str, environment: str | None = None,
                     tags: dict[str, str] | None = None) -> Robot:
        """Create the robot if new; otherwise update the given (non-None) fields."""

    @abstractmethod
    def get_robot(self, robot_id: str) -> Robot: ...

    @abstractmethod
    def list_robots(self, page: int = 1, page_size: int = 50, environment: str | None = None) -> Page[Robot]: ...

    @abstractmethod
    def ensure_base_model(self, kind: str, name: str, version: str, sha256: str | None = None) -> BaseModel:
        """Get or create a TaskNet / pre-trained R2SNet record; a known (kind, name, version)
        given a different checksum raises ChecksumMismatch."""

    @abstractmethod
    def get_base_model(self, base_model_id: int) -> BaseModel: ...

    # -- versions ------------------------------------------------------------------------------
    @abstractmethod
    def register_version(self, robot_id: str, artifact: bytes | str | PathLike[str], *,
                         metrics: dict[str, Any], config: dict[str, Any] | None = None,
                         dataset_fingerprint: str | None = None, tasknet_id: int | None = None,
                         r2snet_id: int | None = None, parent_version: int | None = None,
                         job_id: int | None = None) -> AdapterVersion:
        """Store the artifact, then record the next version number of the robot.

        Idempotent on ``job_id``: if that job already registered a version, that version is
        returned and nothing new is recorded (a job's rerun after its worker died)."""

    @abstractmethod
    def version_for_job(self, job_id: int) -> AdapterVersion | None:
        """The version adaptation job ``job_id`` registered, or None."""

    @abstractmethod
    def get_version(self, robot_id: str, version: int) -> AdapterVersion: ...

    @abstractmethod
    def resolve(self, ref: str) -> AdapterVersion:
        """``ROBOT`` (champion), ``ROBOT/N`` or ``ROBOT@ALIAS``."""

    @abstractmethod
    def list_versions(self, robot_id: str, page: int = 1, page_size: int = 50) -> Page[AdapterVersion]:
        """Newest first."""

    @abstractmethod
    def read_artifact(self, version: AdapterVersion | str) -> bytes:
        """The verified artifact bytes; raises ArtifactCorruptError / ArtifactMissingError."""

    @abstractmethod
    def diff(self, a: str, b: str) -> VersionDiff: ...

    # -- aliases -------------------------------------------------------------------------------
    @abstractmethod
    def set_alias(self, robot_id: str, alias: str, version: int, reason: str = "") -> AliasEvent: ...

    @abstractmethod
    def delete_alias(self, robot_id: str, alias: str, reason: str = "") -> AliasEvent: ...

    @abstractmethod
    def get_alias(self, robot_id: str, alias: str = CHAMPION) -> AdapterVersion: ...

    @abstractmethod
    def list_aliases(self, robot_id: str) -> dict[str, int]: ...

    @abstractmethod
    def alias_history(self, robot_id: str, alias: str | None = None) -> list[AliasEvent]:
        """Oldest first; ``alias=None``: every alias of the robot."""

    @abstractmethod
    def alias_events_after(self, event_id: int, limit: int = 200) -> list[AliasEvent]:
        """Every robot's alias moves with an id above ``event_id``, oldest first (at most
        ``limit``): what a service that announces alias moves polls."""

    @abstractmethod
    def rollback(self, robot_id: str, alias: str = CHAMPION, reason: str = "") -> AliasEvent:
        """Point the alias back at the version it had before its current one (walking back
        past earlier rollbacks and deleted versions); recorded in the history."""

    @abstractmethod
    def gc(self, keep_last: int = 5, dry_run: bool = False) -> GcReport:
        """Delete versions beyond the newest ``keep_last`` of each robot, except any version an
        alias points at or a rollback would return to, then unreferenced artifacts."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections."""

    def __enter__(self) -> AdapterStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
