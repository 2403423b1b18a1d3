"""Plain dataclasses the store API returns (never live ORM objects, so callers can keep them
after the session closes and send them across processes). ``to_dict()`` gives the JSON form
the CLI prints: datetimes as ISO 8601 UTC strings."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Generic, TypeVar

__all__ = ["Robot", "BaseModel", "AdapterVersion", "AliasEvent", "Job", "Dataset", "Page", "MetricDelta", "VersionDiff",
           "GcReport", "QUEUED", "RUNNING", "SUCCEEDED", "FAILED", "CANCELLED", "JOB_STATES",
           "TERMINAL_JOB_STATES", "TASKNET", "R2SNET", "BASE_MODEL_KINDS", "CHAMPION"]

T = TypeVar("T")

# Job states. Terminal states never change again.
QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED = "queued", "running", "succeeded", "failed", "cancelled"
JOB_STATES = (QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED)
TERMINAL_JOB_STATES = (SUCCEEDED, FAILED, CANCELLED)

# Base model kinds: the cloud TaskNet an adapter refines and the pre-trained R2SNet it starts from.
TASKNET, R2SNET = "tasknet", "r2snet"
BASE_MODEL_KINDS = (TASKNET, R2SNET)

CHAMPION = "champion"


def _jsonable(value: Any) -> Any:
    if isinstance(value, datetime):
        return value.isoformat()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


class _ToDict:
    def to_dict(self) -> dict[str, Any]:
        return _jsonable(self)


@dataclass(frozen=True)
class Robot(_ToDict):
    id: str
    environment: str | None
    tags: dict[str, str]
    created: datetime
    last_version: int  # highest version number ever given to this robot (0: none yet)


@dataclass(frozen=True)
class BaseModel(_ToDict):
    id: int
    kind: str  # TASKNET or R2SNET
    name: str
    version: str
    sha256: str | None
    created: datetime


@dataclass(frozen=True)
class AdapterVersion(_ToDict):
    robot_id: str
    version: int
    parent_version: int | None
    tasknet: BaseModel | None
    r2snet: BaseModel | None
    dataset_fingerprint: str | None
    config: dict[str, Any]
    # {"tasknet": {...}, "adapted": {...}}: held-out metrics of the TaskNet alone and of the adapter.
    metrics: dict[str, Any]
    artifact_sha256: str
    artifact_size: int
    artifact_uri: str
    created: datetime
    aliases: tuple[str, ...] = ()
    job_id: int | None = None  # the adaptation job that registered it (None: registered by hand)

    @property
    def ref(self) -> str:
        return f"{self.robot_id}/{self.version}"


@dataclass(frozen=True)
class AliasEvent(_ToDict):
    """One row of the append-only alias history. ``action`` is "set", "rollback" or "delete"."""

    id: int
    robot_id: str
    alias: str
    from_version: int | None
    to_version: int | None
    action: str
    reason: str
    created: datetime


@dataclass(frozen=True)
class Job(_ToDict):
    id: int
    robot_id: str
    state: str
    payload: dict[str, Any]
    result: dict[str, Any] | None
    attempts: int
    max_attempts: int
    worker_id: str | None
    lease_expiry: datetime | None
    progress: float
    message: str | None
    error: str | None
    created: datetime
    updated: datetime
    finished: datetime | None


@dataclass(frozen=True)
class Dataset(_ToDict):
    """One labelled upload of a robot, as a dataset version (migration 0005): the lineage of
    the adapters trained on it (adapter_registry/datasets.py)."""

    id: int
    robot_id: str
    fingerprint: str  # content hash: the accepted upload's manifest sha256 (fleet/services/upload_blobs.py)
    parent_id: int | None  # the robot's previous dataset (None: its first)
    n_images: int
    boxes_per_class: dict[str, int]
    heldout: list[int]  # indices of the frames held out for the gate, fixed when first recorded
    blobs: list[str]  # the manifest and files (gc keeps them while the dataset exists)
    job_id: int | None  # the job that recorded it
    trusted_version: int | None  # the champion whose promotion made its held-out share trusted
    created: datetime

    @property
    def n_heldout(self) -> int:
        return len(self.heldout)


@dataclass(frozen=True)
class Page(_ToDict, Generic[T]):
    items: list[T]
    page: int  # 1-based
    page_size: int
    total: int

    @property
    def pages(self) -> int:
        return max(1, -(-self.total // self.page_size))

    def to_dict(self) -> dict[str, Any]:
        return {"items": _jsonable(self.items), "page": self.page, "page_size": self.page_size,
                "total": self.total, "pages": self.pages}


@dataclass(frozen=True)
class MetricDelta(_ToDict):
    name: str  # dotted path, e.g. "adapted.map"
    a: Any
    b: Any
    delta: float | None  # b - a when both are numbers


@dataclass(frozen=True)
class VersionDiff(_ToDict):
    a: str  # "ROBOT/N"
    b: str
    metrics: list[MetricDelta]
    config_changes: dict[str, tuple[Any, Any]]  # dotted key -> (a value, b value), only keys that differ
    same_artifact: bool
    same_base_models: bool

    @classmethod
    def between(cls, va: AdapterVersion, vb: AdapterVersion) -> VersionDiff:
        """What changed from version ``va`` to ``vb``: every metric (with b - a where both are
        numbers), the config keys that differ, and whether artifact and base models are the same."""
        fa, fb = _flatten(va.metrics), _flatten(vb.metrics)
        metrics = []
        for name in sorted(set(fa) | set(fb)):
            x, y = fa.get(name), fb.get(name)
            numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (x, y))
            metrics.append(MetricDelta(name, x, y, (y - x) if numeric else None))  # type: ignore[operator]
        ca, cb = _flatten(va.config), _flatten(vb.config)
        changes = {k: (ca.get(k), cb.get(k)) for k in sorted(set(ca) | set(cb)) if ca.get(k) != cb.get(k)}
        same_base = (va.tasknet, va.r2snet) == (vb.tasknet, vb.r2snet)
        return cls(va.ref, vb.ref, metrics, changes, va.artifact_sha256 == vb.artifact_sha256, same_base)


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


@dataclass(frozen=True)
class GcReport(_ToDict):
    keep_last: int
    dry_run: bool
    deleted_versions: list[str] = field(default_factory=list)  # "ROBOT/N"
    kept_aliased: int = 0  # versions beyond keep_last kept because an alias (or a rollback) needs them
    deleted_artifacts: int = 0
    freed_bytes: int = 0
