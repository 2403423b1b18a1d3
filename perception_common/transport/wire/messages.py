"""The wire package's message types (type ids 10-999): TaskNet proposals and the fleet's
messages. Import them through the package: ``from perception_common.transport import wire``;
adding a message type: see the package docstring (perception_common/transport/wire/__init__.py)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from perception_common.transport.wire.framing import (
    Refusal,
    WireError,
    _check_ranges,
    _check_sha256,
    _check_texts,
    decode_fields,
    message,
)

__all__ = ["ProposalsRequest", "MAX_IMAGE_SIDE", "proposal_rows_problem", "ProposalsReply",
           "UPLOAD_ERROR_CODES", "OnboardBegin", "OnboardChunk", "OnboardCommit", "OnboardAbort",
           "UploadAck", "UploadError", "OnboardAccepted", "JOB_STATES", "JobStatusQuery", "JobStatus",
           "JobList", "ChampionAnnouncement", "AdapterFetchRequest", "AdapterChunk",
           "AdapterVersionsQuery", "AdapterVersionList", "ALIAS_ACTIONS", "AliasMoved", "Detections", "Health"]


# --------------------------------------------------------------------------------------------
# TaskNet proposals (type ids 10-19): robot/fleet -> cloud_tasknet responder
# --------------------------------------------------------------------------------------------
@message(10)
@dataclass
class ProposalsRequest:
    """Ask a TaskNet responder for the ``k`` most confident proposals on one image.

    body ``image``: encoded JPEG or PNG bytes of a BGR image."""

    BODY: ClassVar[str] = "image"
    image: bytes
    k: int
    request_id: str
    client_id: str | None = None

    def validate(self) -> None:
        # The range of k is the responder's policy (its max_k, answered with bad_k); here only
        # the type and sign are checked.
        _check_texts(self, request_id=128, client_id=128)


MAX_IMAGE_SIDE = 1 << 16  # pixels: no image side on the wire is larger


def proposal_rows_problem(p: np.ndarray) -> str | None:
    """What is wrong with proposal rows float [n, 7] ``[cx, cy, w, h, conf, p_closed, p_open]``,
    or None. Boxes are normalised by the image size (a TaskNet clips them to the image, so
    [0, 1]; a little slack is allowed); conf and the class probabilities are in [0, 1]."""
    if not isinstance(p, np.ndarray) or p.ndim != 2 or p.shape[1] != 7 or p.dtype.kind != "f":
        return f"expected float [n, 7] rows, got {getattr(p, 'dtype', type(p).__name__)} {getattr(p, 'shape', '')}"
    if not np.isfinite(p).all():
        return "NaN or inf values"
    if len(p) == 0:
        return None
    if (p[:, 0:2] < -1).any() or (p[:, 0:2] > 2).any():
        return "box centres outside [-1, 2] (normalised)"
    if (p[:, 2:4] < 0).any() or (p[:, 2:4] > 2).any():
        return "box sizes outside [0, 2] (normalised)"
    if (p[:, 4:7] < 0).any() or (p[:, 4:7] > 1 + 1e-3).any():
        return "confidence or class probabilities outside [0, 1]"
    return None


@message(11)
@dataclass
class ProposalsReply:
    """The responder's answer: ``proposals`` float32 [n, 7] rows ``[cx, cy, w, h, conf,
    p_closed, p_open]`` (boxes normalised by image width/height, sorted by conf descending),
    n = min(k, proposals the model produced)."""

    BODY: ClassVar[str] = "proposals"
    proposals: np.ndarray
    request_id: str
    model_id: str
    model_version: str
    image_width: int
    image_height: int
    inference_ms: float
    responder_id: str
    batch_size: int = 1  # how many requests shared the model call that answered this one
    server_ms: float = 0.0  # intake to reply in the responder: queue wait + decode + model + encode

    def validate(self) -> None:
        p = self.proposals
        if not isinstance(p, np.ndarray) or p.dtype != np.float32 or p.ndim != 2 or p.shape[1] != 7:
            raise WireError(f"ProposalsReply.proposals must be float32 [n, 7], got {getattr(p, 'dtype', type(p))} {getattr(p, 'shape', '')}")
        if self.image_width <= 0 or self.image_height <= 0:
            raise WireError(f"ProposalsReply image size must be positive, got {self.image_width}x{self.image_height}")
        _check_ranges(self, image_width=(1, MAX_IMAGE_SIDE), image_height=(1, MAX_IMAGE_SIDE), inference_ms=0,
                      server_ms=0, batch_size=(1, 1 << 16))
        problem = proposal_rows_problem(p)
        if problem:
            raise WireError(f"ProposalsReply.proposals: {problem}")


# --------------------------------------------------------------------------------------------
# FLEET MESSAGES (type ids 100-999): onboarding uploads, job status, adapter announcements and
# chunks, detections, health. Add them below with @message(<id>) + @dataclass, following the
# pattern in the module docstring; never reuse or renumber an id.
# --------------------------------------------------------------------------------------------

# ---- onboarding uploads (100-119): robot -> orchestrator on keys.onboard(robot) ----------
UPLOAD_ERROR_CODES = frozenset(
    {
        "bad_request",  # a malformed frame or field
        "bad_robot",  # the robot id is not a valid id
        "bad_manifest",  # file list, names, sizes or sha256 entries are malformed
        "bad_format",  # sample format not coco / voc / yolo
        "too_large",  # the upload exceeds the orchestrator's size limit
        "busy",  # too many uploads in progress (all robots', or this robot's own)
        "over_quota",  # this robot's uploads in progress would exceed its disk quota
        "expired",  # the upload ran past its idle timeout or maximum duration and was dropped
        "bad_text",  # a robot-chosen string (environment, manifest meta) is too long or not printable
        "unknown_upload",  # no such upload in progress (expired, committed or never begun)
        "bad_chunk",  # chunk index or length does not fit the manifest
        "incomplete",  # commit before every chunk arrived
        "checksum",  # a sha256 does not match the manifest
        "bad_samples",  # an image does not decode, a box lies outside, a class is unknown...
        "too_few_samples",  # fewer samples than the orchestrator requires
        "no_doors",  # no sample has any door box
        "internal",  # the orchestrator failed; nothing was registered
    }
)


@message(100)
@dataclass
class OnboardBegin:
    """Open an upload. ``manifest``: ``perception_common.transport.bundle.Manifest.to_json()`` as an object
    (files with name/size/sha256, chunk_size, format, sha256 of the stream, meta)."""

    robot_id: str
    manifest: dict
    environment: str | None = None

    def validate(self) -> None:
        _check_texts(self, robot_id=64, environment=128)


@message(101)
@dataclass
class OnboardChunk:
    """Chunk ``index`` of upload ``upload_id``: bytes [index * chunk_size, ...) of the stream."""

    BODY: ClassVar[str] = "data"
    robot_id: str
    upload_id: str
    index: int
    data: bytes = b""

    def validate(self) -> None:
        if self.index < 0:
            raise WireError(f"OnboardChunk.index must be >= 0, got {self.index}")
        _check_texts(self, upload_id=64)


@message(102)
@dataclass
class OnboardCommit:
    """Every chunk sent: check, store, register and enqueue (answered by OnboardAccepted)."""

    robot_id: str
    upload_id: str


@message(103)
@dataclass
class OnboardAbort:
    robot_id: str
    upload_id: str


@message(104)
@dataclass
class UploadAck:
    """Answer to OnboardBegin (received = 0) and to each OnboardChunk."""

    upload_id: str
    received: int
    n_chunks: int

    def validate(self) -> None:
        _check_ranges(self, n_chunks=0, received=(0, self.n_chunks))


@message(105)
@dataclass
class UploadError(Refusal):
    """An upload refused. ``code`` is one of UPLOAD_ERROR_CODES; ``message`` says what to fix.
    ``retry_after_s``: with ``busy``, when to try again (the client waits that long, then retries)."""

    CODES: ClassVar[frozenset] = UPLOAD_ERROR_CODES
    upload_id: str | None = None
    retry_after_s: float | None = None


@message(106)
@dataclass
class OnboardAccepted:
    """The upload is stored and an adaptation job is queued."""

    robot_id: str
    upload_id: str
    job_id: int
    n_samples: int

    def validate(self) -> None:
        _check_ranges(self, job_id=1, n_samples=0)


# ---- jobs (120-129): status and progress on keys.job_status(robot), queries on keys.jobs ----
JOB_STATES = frozenset({"queued", "running", "succeeded", "failed", "cancelled"})


@message(120)
@dataclass
class JobStatusQuery:
    """Ask for a robot's jobs (``job_id`` None: all of them, newest first)."""

    robot_id: str
    job_id: int | None = None

    def validate(self) -> None:
        _check_ranges(self, job_id=1)


@message(121)
@dataclass
class JobStatus:
    """A job's state and progress (0..1). ``outcome`` after the gate: 'champion' (the alias
    moved) or 'kept' (registered, alias unchanged); ``metrics`` {'tasknet': {...}, 'adapted':
    {...}} on the held-out share."""

    robot_id: str
    job_id: int
    state: str
    progress: float = 0.0
    message: str = ""
    worker_id: str | None = None
    version: int | None = None
    outcome: str | None = None
    metrics: dict | None = None
    error: str | None = None
    stamp: float = 0.0

    def validate(self) -> None:
        if self.state not in JOB_STATES:
            raise WireError(f"JobStatus.state {self.state!r} not in {sorted(JOB_STATES)}")
        _check_ranges(self, job_id=1, progress=(0.0, 1.0), version=1, stamp=0.0)
        _check_texts(self, message=4096, error=8192)


@message(122)
@dataclass
class JobList:
    """Answer to JobStatusQuery: ``jobs`` a list of JobStatus objects (each checked as a
    JobStatus frame's header would be, and of the list's robot), newest first."""

    robot_id: str
    jobs: list

    def validate(self) -> None:
        for i, job in enumerate(self.jobs):
            status = decode_fields(JobStatus, job, f"JobList.jobs[{i}]")
            if status.robot_id != self.robot_id:
                raise WireError(f"JobList.jobs[{i}] is robot {status.robot_id!r}'s job, not {self.robot_id!r}'s")


# ---- adapters (130-139): champion announcements and chunked fetch --------------------------
@message(130)
@dataclass
class ChampionAnnouncement:
    """Published on keys.adapter_champion(robot) when the gate moves the champion alias.
    ``signature``: the fleet's Ed25519 signature of (robot, version, sha256), base64
    (perception_common/transport/adapter_signature.py); None on a fleet without a signing key."""

    robot_id: str
    version: int
    sha256: str
    size: int
    metrics: dict | None = None
    stamp: float = 0.0
    signature: str | None = None

    def validate(self) -> None:
        _check_ranges(self, version=1, size=0, stamp=0.0)
        _check_sha256("ChampionAnnouncement", "sha256", self.sha256)


@message(131)
@dataclass
class AdapterFetchRequest:
    """Ask for chunk ``index`` of an adapter. ``ref``: 'champion' (alias) or a version number
    as text; ``version`` pins the version resolved by chunk 0, so later chunks cannot come
    from a newer adapter that appeared mid-fetch."""

    robot_id: str
    ref: str = "champion"
    index: int = 0
    chunk_size: int = 1 << 20
    version: int | None = None

    def validate(self) -> None:
        if self.index < 0 or not 1 <= self.chunk_size <= 4 << 20:
            raise WireError(f"AdapterFetchRequest: index {self.index} / chunk_size {self.chunk_size} out of range")
        _check_ranges(self, version=1)


@message(132)
@dataclass
class AdapterChunk:
    """Chunk ``index`` of ``n_chunks`` of adapter ``version`` (safetensors bytes, sha256 of the
    whole file given so the robot can verify after the last chunk). ``signature`` (chunk 0):
    the fleet's signature of (robot, version, sha256), as in ChampionAnnouncement."""

    BODY: ClassVar[str] = "data"
    robot_id: str
    version: int
    sha256: str
    total_size: int
    index: int
    n_chunks: int
    chunk_size: int
    metrics: dict | None = None
    data: bytes = b""
    signature: str | None = None

    def validate(self) -> None:
        _check_sha256("AdapterChunk", "sha256", self.sha256)
        _check_ranges(self, version=1, chunk_size=(1, 4 << 20), total_size=0, n_chunks=1, index=(0, self.n_chunks - 1))
        if len(self.data) > self.chunk_size:
            raise WireError(f"AdapterChunk: {len(self.data)} data bytes exceed chunk_size {self.chunk_size}")


@message(133)
@dataclass
class AdapterVersionsQuery:
    """Ask the registry (through the orchestrator, keys.adapter_versions(robot)) which adapter
    versions it lists for the robot."""

    robot_id: str


@message(134)
@dataclass
class AdapterVersionList:
    """Answer to AdapterVersionsQuery: ``versions`` [{"version": int, "sha256": str}], newest
    first (at most the registry's newest page)."""

    robot_id: str
    versions: list

    def validate(self) -> None:
        for i, v in enumerate(self.versions):
            if not (isinstance(v, dict) and set(v) == {"version", "sha256"} and isinstance(v["version"], int)
                    and not isinstance(v["version"], bool) and isinstance(v["sha256"], str)):
                raise WireError(f"AdapterVersionList.versions[{i}] must be a {{version: int, sha256: str}} object")
            if v["version"] < 1:
                raise WireError(f"AdapterVersionList.versions[{i}].version = {v['version']} outside [1, inf]")
            _check_sha256("AdapterVersionList", f"versions[{i}].sha256", v["sha256"])


ALIAS_ACTIONS = frozenset({"set", "rollback", "delete"})


@message(135)
@dataclass
class AliasMoved:
    """Published on keys.adapter_champion(robot) when one of the robot's registry aliases moved:
    ``alias`` names which (the robot acts on ``champion``), ``action`` how (``set`` by a
    promotion, ``rollback`` by `fleet registry rollback`, ``delete``), ``version`` where it
    points now (None after a delete) and ``previous`` where it pointed before. The orchestrator
    announces every move it reads in the registry's alias history (``event_id``), whoever made
    it (fleet/services/alias_announcer.py). The robot does not install what this says: it
    fetches the alias, and checks what it gets (robot_agent/adapter_updater.py); ``sha256`` and
    ``signature`` (of the version, as in ChampionAnnouncement) let an observer check the move."""

    robot_id: str
    alias: str
    action: str
    event_id: int
    version: int | None = None
    previous: int | None = None
    sha256: str | None = None
    signature: str | None = None
    reason: str = ""
    stamp: float = 0.0

    def validate(self) -> None:
        if self.action not in ALIAS_ACTIONS:
            raise WireError(f"AliasMoved.action {self.action!r} not in {sorted(ALIAS_ACTIONS)}")
        _check_ranges(self, event_id=1, version=1, previous=1, stamp=0.0)
        _check_texts(self, robot_id=64, alias=64, reason=4096, signature=256)
        if self.sha256 is not None:
            _check_sha256("AliasMoved", "sha256", self.sha256)


# ---- robot outputs (140-149) --------------------------------------------------------------
@message(140)
@dataclass
class Detections:
    """One frame's detections on keys.detections(robot): ``boxes`` float32 [n, 6] rows
    ``[x0, y0, x1, y1, score, label]`` in pixels; ``mode`` 'adapted' (R2SNet + NMS) or
    'tasknet' (TaskNet + NMS baseline) or 'none' (no TaskNet answer for this frame).
    ``tasknet_error``: with mode 'none', why there was no TaskNet answer ('no_responder' during
    a responder outage, 'timeout', 'busy'...); None when TaskNet answered."""

    BODY: ClassVar[str] = "boxes"
    robot_id: str
    frame_index: int
    source_id: str
    mode: str
    width: int
    height: int
    latency_ms: float
    adapter_version: int | None = None
    stamp: float = 0.0
    boxes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 6), np.float32))
    tasknet_error: str | None = None

    def validate(self) -> None:
        b = self.boxes
        if not isinstance(b, np.ndarray) or b.dtype != np.float32 or b.ndim != 2 or b.shape[1] != 6:
            raise WireError(f"Detections.boxes must be float32 [n, 6], got {getattr(b, 'dtype', type(b))} {getattr(b, 'shape', '')}")
        if self.mode not in ("adapted", "tasknet", "none"):
            raise WireError(f"Detections.mode {self.mode!r} not adapted/tasknet/none")
        _check_ranges(self, frame_index=0, width=(0, MAX_IMAGE_SIDE), height=(0, MAX_IMAGE_SIDE), latency_ms=0.0,
                      adapter_version=1, stamp=0.0)
        _check_texts(self, tasknet_error=64, source_id=256)


@message(141)
@dataclass
class Health:
    """Agent health on keys.health(robot), about once a second."""

    robot_id: str
    state: str  # starting | running | stopped
    frames: int
    fps: float
    adapter_version: int | None = None
    tasknet_failures: int = 0
    rss_mb: float = 0.0
    detail: dict | None = None
    stamp: float = 0.0

    def validate(self) -> None:
        _check_ranges(self, frames=0, fps=0, tasknet_failures=0, rss_mb=0, stamp=0, adapter_version=1)
