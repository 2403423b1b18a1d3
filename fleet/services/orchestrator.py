"""The orchestrator (`fleet orchestrator`): onboarding uploads in, adaptation jobs queued,
job status out, adapters served to robots.

Zenoh entities (keys in ``perception_common.transport.keys``):

| key | entity | what |
|---|---|---|
| fleet/robot/*/onboard | queryable | OnboardBegin / OnboardChunk / OnboardCommit / OnboardAbort (``fleet.services.uploads``) |
| fleet/robot/*/jobs | queryable | JobStatusQuery -> JobList read from the registry |
| fleet/robot/*/adapter/fetch | queryable | AdapterFetchRequest -> AdapterChunk (registry artifact, sha256-verified; chunk 0 carries the fleet signature) |
| fleet/robot/*/adapter/onnx | queryable | AdapterFetchRequest -> AdapterChunk of the version's ONNX (stored beside it by the worker; chunk 0 carries the version's signature, which covers the ONNX digest) |
| fleet/robot/*/adapter/versions | queryable | AdapterVersionsQuery -> AdapterVersionList (``fleet.services.adapter_listing``) |
| fleet/robot/<robot>/job/status | publisher | JobStatus when a job is queued, and on every change seen in the registry |
| fleet/robot/<robot>/adapter/champion | publisher | AliasMoved for every alias move in the registry's history (``fleet.services.alias_announcer``: rollbacks reach the robots) |
| fleet/presence/orchestrator | liveliness | declared once everything above is ready |

Each queryable's callback runs on its own thread (one at a time per queryable,
docs/zenoh.md#one-callback-at-a-time); uploads, job queries and adapter fetches therefore never wait on each other.

On a commit, the upload is checked and stored first (``UploadStore.commit``), then copied into
the artifact store (``fleet.services.upload_blobs``: where workers on any host read it); only
then is the robot registered and the job enqueued, and the local copy removed. If that fails,
the local copy is removed too and the blobs, listed by no job, go at the registry's next gc, so
a bad upload leaves nothing behind, neither on disk nor in the registry.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from adapter_registry.errors import InvalidInput, NotFound
from fleet.security.signatures import onnx_digest
from fleet.services.adapter_listing import answer_versions
from fleet.services.alias_announcer import AliasAnnouncer
from fleet.services.counters import Counters
from fleet.services.job_errors import for_robot
from fleet.services.registry_access import RegistryServiceConfig, open_registry, open_signatures
from fleet.services.robot_storage import StoredUploads
from fleet.services.staging import clean_staging
from fleet.services.upload_blobs import store_upload
from fleet.services.upload_slots import SlotPolicy, UploadSlots
from fleet.services.uploads import UploadRefused, UploadStore
from perception_common.config import check_types, require, setting
from perception_common.images import ImageLimits
from perception_common.lifecycle import Service
from perception_common.private_files import private_dir
from perception_common.runtime import metrics
from perception_common.runtime.signals import stop_on_signals
from perception_common.safe_text import TextError, check_text
from perception_common.transport import keys, wire
from perception_common.transport.bundle import BundleError, Manifest
from perception_common.transport.entities import undeclare_all
from perception_common.transport.request import answer, query_payload
from perception_common.transport.zenoh_config import open_client
from perception_common.upload_caps import (
    DEFAULT_MAX_IMAGE_BYTES,
    DEFAULT_MAX_IMAGE_PIXELS,
    DEFAULT_MAX_UPLOAD_BYTES,
    DEFAULT_MAX_UPLOAD_PIXELS,
    DEFAULT_MAX_UPLOAD_SAMPLES,
)

__all__ = ["INTERNAL_MESSAGE", "ARTIFACT_CACHE_BYTES", "JOB_POLL_PAGE", "OrchestratorConfig", "job_status_message",
           "Orchestrator", "run"]

log = logging.getLogger("fleet.services.orchestrator")
# What a client is told when the orchestrator itself failed: details only in the log (they may
# hold server paths).
INTERNAL_MESSAGE = "the orchestrator failed on this request; nothing was registered (details in its log)"
ARTIFACT_CACHE_BYTES = 128 << 20  # adapters and ONNX files kept in memory for the fetches in progress
# The registry's refusals a query may meet, and their codes; any other exception is a fault.
REGISTRY_REFUSALS = {NotFound: "not_found", InvalidInput: "bad_request"}
JOB_POLL_PAGE = 200  # jobs per registry read of the status poll (it reads every page)


@dataclass
class OrchestratorConfig(RegistryServiceConfig):
    upload_root: str = setting("fleet-data/uploads", "folder of the uploads in progress (staging)")
    # caps' defaults: perception_common/upload_caps.py (the TaskNet responder's per-image caps are the same)
    max_upload_mb: float = setting(DEFAULT_MAX_UPLOAD_BYTES / 2**20, "MiB of one upload in all")
    max_image_mb: float = setting(DEFAULT_MAX_IMAGE_BYTES / 2**20, "MiB of one image file (refused at begin, from the manifest)")
    max_image_pixels: int = setting(DEFAULT_MAX_IMAGE_PIXELS, "pixels of one image (from its header, before decoding)")
    max_upload_pixels: int = setting(DEFAULT_MAX_UPLOAD_PIXELS, "decoded pixels of one upload in all, each reference to a file counted")
    max_upload_samples: int = setting(DEFAULT_MAX_UPLOAD_SAMPLES, "labelled samples (image references) of one upload")
    min_samples: int = setting(10, "fewer labelled samples are refused")
    max_open_uploads: int = setting(16, "uploads in progress at once; more are refused busy")
    max_open_uploads_per_robot: int = setting(2, "uploads one robot may have in progress (at most max_open_uploads - 1, "
                                                 "so that no robot can hold every slot)")
    max_upload_s: float = setting(1800.0, "an upload not committed this long after it began is dropped, chunks or not")
    robot_quota_mb: float = setting(1024.0, "MiB of uploads one robot may hold, stored (its committed uploads) and in "
                                            "progress together (over_quota beyond)")
    busy_retry_after_s: float = setting(1.0, 'told to a robot refused "busy" (every upload slot taken): retry after this')
    upload_idle_timeout_s: float = setting(300.0, "an upload with no chunk for this long is dropped")
    job_max_attempts: int = setting(3, "a job whose worker dies is retried until this many attempts")
    status_poll_s: float = setting(1.0, "how often the registry is read for job changes to publish")
    alias_poll_s: float = setting(0.5, "how often the registry's alias history is read for moves to announce (rollbacks)")
    adaptation: dict = setting(factory=dict, help_text="AdaptationConfig overrides put in each job")
    connect_timeout_ms: int = setting(10_000, "how long to wait for the router at start")
    credentials: str = setting("", 'identity folder (fleet credentials issue orchestrator main): mutual TLS; "" = plain TCP (tests only)')

    def __post_init__(self) -> None:
        check_types(self)
        for name in ("max_upload_mb", "max_image_mb", "upload_idle_timeout_s", "status_poll_s", "alias_poll_s", "max_upload_s",
                     "robot_quota_mb"):
            require(self, name, getattr(self, name) > 0, "must be > 0")
        for name in ("max_image_pixels", "max_upload_pixels", "max_upload_samples", "min_samples", "max_open_uploads",
                     "max_open_uploads_per_robot", "job_max_attempts"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")
        for name in ("busy_retry_after_s", "connect_timeout_ms"):
            require(self, name, getattr(self, name) >= 0, "must be >= 0")
        for name in ("registry_url", "artifact_root", "upload_root"):
            require(self, name, bool(getattr(self, name)), "must not be empty")


def job_status_message(job: Any) -> wire.JobStatus:
    """A registry Job -> the JobStatus published for it (its error as a code and one line, never
    the traceback the registry keeps: fleet/services/job_errors.py)."""
    result = job.result or {}
    return wire.JobStatus(
        robot_id=job.robot_id, job_id=int(job.id), state=job.state, progress=float(job.progress or 0.0),
        message=job.message or "", worker_id=job.worker_id, version=result.get("version"),
        outcome=result.get("outcome"), metrics=result.get("metrics"), error=for_robot(job.error), stamp=time.time())


def _reply(query: Any, msg: Any) -> None:
    query.reply(query.key_expr, wire.encode(msg))


def _reply_err(query: Any, msg: Any) -> None:
    metrics.ERROR_REPLIES.labels(_operation(query), msg.code).inc()
    query.reply_err(wire.encode(msg))


def _operation(query: Any) -> str:
    """fleet/robot/<robot>/adapter/fetch -> "adapter_fetch" (the metrics' operation label)."""
    return str(query.key_expr).split("/", 3)[-1].replace("/", "_")
class Orchestrator(Service):
    def __init__(self, config: OrchestratorConfig, session: Any, store: Any | None = None):
        self.config = config
        self.session = session
        self._owns_store = store is None  # then stop() closes it
        self.store = store or open_registry(config.registry_url, config.artifact_root)
        cleaned = clean_staging(config.upload_root)  # a previous orchestrator's abandoned uploads
        if cleaned.entries:
            log.info("removed stale staging data of %d upload(s): %d files, %.1f MiB", cleaned.entries, cleaned.files,
                     cleaned.bytes / 2**20, extra={"event": "staging_cleaned", "uploads": cleaned.entries})
        per_robot = max(1, min(config.max_open_uploads_per_robot, config.max_open_uploads - 1))
        slots = UploadSlots(SlotPolicy(config.max_open_uploads, per_robot, config.upload_idle_timeout_s, config.max_upload_s,
                                       int(config.robot_quota_mb * 2**20)))
        self.uploads = UploadStore(config.upload_root, int(config.max_upload_mb * 2**20), config.min_samples,
                                   image_limits=ImageLimits(int(config.max_image_mb * 2**20), config.max_image_pixels),
                                   max_pixels=config.max_upload_pixels, max_samples=config.max_upload_samples, slots=slots)
        self.stored = StoredUploads(self.store)  # what each robot stores, against its quota
        self._entities: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._pub_lock = threading.Lock()
        self._artifacts: OrderedDict[tuple[str, int, str], tuple[bytes, Any]] = OrderedDict()
        self.signatures = open_signatures(config.artifact_root, config.registry_url)
        self.aliases = AliasAnnouncer(self.store, self.signatures, self.publish, config.alias_poll_s)
        self._art_lock = threading.Lock()
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="commit")
        self._seen: dict[int, tuple] = {}
        self._poller: threading.Thread | None = None
        # bumped by the onboarding and fetch callbacks and the commit pool: threads of their own
        self.stats = Counters("uploads_accepted", "uploads_refused", "chunks", "adapter_chunks")

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Orchestrator:
        s = self.session
        self._entities.append(s.declare_queryable(keys.ALL_ONBOARD, self._on_onboard))
        self._entities.append(s.declare_queryable(keys.ALL_JOBS, self._on_jobs))
        self._entities.append(s.declare_queryable(keys.ALL_ADAPTER_FETCH, self._on_fetch))
        self._entities.append(s.declare_queryable(keys.ALL_ADAPTER_VERSIONS, self._on_versions))
        self._entities.append(s.declare_queryable(keys.ALL_ADAPTER_ONNX, self._on_onnx))
        metrics.watch_queue("open_uploads", lambda: self.uploads.open_count)
        self._poller = threading.Thread(target=self._poll_jobs, name="job-status", daemon=True)
        self._poller.start()
        self.aliases.start()
        self._entities.append(s.liveliness().declare_token(keys.ORCHESTRATOR_PRESENCE))
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=5)
        self.aliases.stop()
        undeclare_all(reversed(self._entities))
        self._entities.clear()
        self._pool.shutdown(wait=True)
        undeclare_all(self._publishers.values())
        self._publishers.clear()
        self.uploads.close()
        # the registry's connections: one engine per database URL per process
        # (adapter_registry/engines.py), disposed when its last store closes
        self.signatures.close()
        if self._owns_store:
            self.store.close()

    # ------------------------------------------------------------------ publishing
    def publish_status(self, msg: wire.JobStatus) -> None:
        self.publish(keys.job_status(msg.robot_id), wire.encode(msg))

    def publish(self, key: str, frame: bytes) -> None:
        with self._pub_lock:
            pub = self._publishers.get(key)
            if pub is None:
                import zenoh

                pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                self._publishers[key] = pub
        pub.put(frame)

    def _poll_jobs(self) -> None:
        """Publish every job change the registry shows (workers write progress there)."""
        while not self._stop.wait(self.config.status_poll_s):
            try:
                self.poll_jobs_once()
            except Exception as e:  # registry briefly locked or down: try again next tick
                log.warning("job poll failed: %s", e)

    def _active_jobs(self) -> tuple[list[Any], int]:
        """Every queued and running job, page by page (however many there are) -> (jobs, queued)."""
        jobs, queued = [], 0
        for state in ("queued", "running"):
            page_no = 1
            while True:
                page = self.store.jobs.list(state=state, page=page_no, page_size=JOB_POLL_PAGE)
                jobs += page.items
                queued += page.total if state == "queued" and page_no == 1 else 0
                if page_no >= page.pages:
                    break
                page_no += 1
        return jobs, queued

    def poll_jobs_once(self) -> None:
        """One poll: publish each queued or running job that changed, and the final state of each
        job that left them since; ``_seen`` keeps only the jobs still queued or running."""
        jobs, queued = self._active_jobs()
        metrics.QUEUE_DEPTH.labels("queued_jobs").set(queued)
        active = {job.id: job for job in jobs}
        changed = []
        for job_id in [j for j in self._seen if j not in active]:  # finished (or cancelled) since the last poll
            try:
                changed.append(self.store.jobs.get(job_id))
            except Exception as e:
                log.warning("job %s vanished from the registry: %s", job_id, e)
            del self._seen[job_id]
        for job in active.values():
            sig = (job.state, round(float(job.progress or 0), 3), job.message, job.error, job.attempts)
            if self._seen.get(job.id) != sig:
                self._seen[job.id] = sig
                changed.append(job)
        for job in changed:
            try:
                self.publish_status(job_status_message(job))
            except Exception as e:
                log.warning("status publish failed: %s", e)

    # ------------------------------------------------------------------ onboarding
    def _on_onboard(self, query: Any) -> None:
        # A commit checks every image (seconds for a large upload): it runs on the pool, so the
        # chunks of other uploads are not held up behind it (callbacks of one queryable run one
        # at a time, docs/zenoh.md#one-callback-at-a-time).
        try:
            msg = wire.decode(query_payload(query), (wire.OnboardBegin, wire.OnboardChunk, wire.OnboardCommit, wire.OnboardAbort))
        except wire.WireError as e:
            with query:
                _reply_err(query, wire.UploadError("bad_request", str(e)))
            return
        if isinstance(msg, wire.OnboardCommit):
            self._pool.submit(self._answer_onboard, query, msg)
        else:
            self._answer_onboard(query, msg)

    def _answer_onboard(self, query: Any, msg: Any) -> None:
        # End the query as soon as it is answered: a reference kept elsewhere (e.g. by a
        # logged exception's traceback) would otherwise hold the client until its timeout.
        with query, metrics.REQUEST_SECONDS.labels("onboard").time():
            self._handle_onboard(query, msg)

    def _handle_onboard(self, query: Any, msg: Any) -> None:
        upload_id = getattr(msg, "upload_id", None)
        try:
            robot = keys.robot_from_key(str(query.key_expr))
        except ValueError as e:  # the robot id in the key
            _reply_err(query, wire.UploadError("bad_robot", str(e), upload_id))
            return
        try:
            if msg.robot_id != robot:
                raise UploadRefused("bad_request", f"message for robot {msg.robot_id!r} sent on {robot!r}'s key")
            if isinstance(msg, wire.OnboardBegin):
                try:
                    manifest = Manifest.from_json(json.dumps(msg.manifest))
                except BundleError as e:
                    raise UploadRefused("bad_manifest", str(e)) from None
                if msg.environment:
                    try:  # robot-chosen: printed by `fleet registry show` (perception_common/safe_text.py)
                        check_text(msg.environment, "environment")
                    except TextError as e:
                        raise UploadRefused(e.code, str(e)) from None
                    manifest.meta.setdefault("environment", msg.environment)
                upload_id = self.uploads.begin(robot, manifest, stored=self.stored.bytes_of(robot))
                log.info("upload %s from %s: %d files, %.1f MiB", upload_id, robot, len(manifest.files), manifest.total_size / 2**20)
                _reply(query, wire.UploadAck(upload_id, 0, manifest.n_chunks))
            elif isinstance(msg, wire.OnboardChunk):
                received, n_chunks = self.uploads.chunk(robot, msg.upload_id, msg.index, msg.data)
                self.stats.add("chunks")
                _reply(query, wire.UploadAck(msg.upload_id, received, n_chunks))
            elif isinstance(msg, wire.OnboardCommit):
                _reply(query, self._commit(robot, msg.upload_id))
            else:
                self.uploads.abort(robot, msg.upload_id)
                _reply(query, wire.UploadAck(msg.upload_id, 0, 0))
        except UploadRefused as e:
            self.stats.add("uploads_refused", e.code not in ("busy",))
            log.warning("upload refused (%s): %s", e.code, str(e))
            retry_after = self.config.busy_retry_after_s if e.code == "busy" else None
            _reply_err(query, wire.UploadError(e.code, str(e), upload_id, retry_after))
        except Exception:  # the details (paths, exception) go to the log only
            log.exception("onboarding failed")
            _reply_err(query, wire.UploadError("internal", INTERNAL_MESSAGE, upload_id))

    def _commit(self, robot: str, upload_id: str) -> wire.OnboardAccepted:
        acc = self.uploads.commit(robot, upload_id)  # raises UploadRefused; nothing kept then
        try:
            env = acc.meta.get("environment")
            self.store.ensure_robot(robot, environment=env)
            stored = store_upload(self.store.artifacts, acc.folder)  # where every worker reads it
            payload = {**stored.payload(), "upload_id": upload_id, "n_samples": acc.n_samples,
                       "environment": env, "adaptation": dict(self.config.adaptation)}
            job = self.store.jobs.enqueue(robot, payload, max_attempts=self.config.job_max_attempts)
        except Exception:
            log.exception("registering upload %s failed", upload_id)
            self.uploads.remove_accepted(acc)
            raise UploadRefused("internal", INTERNAL_MESSAGE) from None
        self.uploads.remove_accepted(acc)  # the job reads the artifact store's copy: no local folder is kept
        self.stats.add("uploads_accepted")
        metrics.JOBS.labels("queued").inc()
        log.info("upload %s from %s accepted: %d samples, job %s", upload_id, robot, acc.n_samples, job.id)
        try:
            self.publish_status(job_status_message(job))
        except Exception as e:
            log.warning("status publish failed: %s", e)
        return wire.OnboardAccepted(robot, upload_id, int(job.id), acc.n_samples)

    # ------------------------------------------------------------------ job queries
    def _on_jobs(self, query: Any) -> None:
        with metrics.REQUEST_SECONDS.labels("jobs").time():
            answer(query, lambda payload: self._jobs(keys.robot_from_key(str(query.key_expr)), payload), log,
                   "job query", send_err=_reply_err, internal_message=INTERNAL_MESSAGE, known=REGISTRY_REFUSALS)

    def _jobs(self, robot: str, payload: bytes) -> wire.JobList:
        msg = wire.decode(payload, wire.JobStatusQuery)
        jobs = self.store.jobs.list(robot_id=robot, page_size=200).items
        if msg.job_id is not None:
            jobs = [j for j in jobs if j.id == msg.job_id]
            if not jobs:
                raise wire.CodedError("not_found", f"robot {robot!r} has no job {msg.job_id}")
        return wire.JobList(robot, [_status_dict(job_status_message(j)) for j in jobs])

    # ------------------------------------------------------------------ adapter fetch
    def _artifact(self, robot: str, version: int, what: str = "adapter") -> tuple[bytes, Any]:
        """(bytes, registry version) of the version's adapter, or of its ONNX (``what`` "onnx")."""
        key = (robot, version, what)
        with self._art_lock:
            if key in self._artifacts:
                self._artifacts.move_to_end(key)
                return self._artifacts[key]
        ver = self.store.get_version(robot, version)
        if what == "onnx":
            sha = onnx_digest(ver)
            if sha is None:
                raise wire.CodedError("not_found", f"adapter v{version} of robot {robot!r} has no ONNX")
            data = self.store.artifacts.get(sha)  # verified against its sha256 by the artifact store
        else:
            data = self.store.read_artifact(ver)  # verified against its sha256 by the registry
        with self._art_lock:
            self._artifacts[key] = (data, ver)
            # a few adapters and ONNX files (~16 MiB each) in memory while robots fetch them
            while len(self._artifacts) > 8 or (len(self._artifacts) > 1 and
                                               sum(len(d) for d, _ in self._artifacts.values()) > ARTIFACT_CACHE_BYTES):
                self._artifacts.popitem(last=False)
        return data, ver

    def _on_fetch(self, query: Any) -> None:
        with metrics.REQUEST_SECONDS.labels("adapter_fetch").time():
            answer(query, lambda payload: self._fetch(keys.robot_from_key(str(query.key_expr)), payload), log,
                   "adapter fetch", send_err=_reply_err, internal_message=INTERNAL_MESSAGE, known=REGISTRY_REFUSALS)

    def _on_onnx(self, query: Any) -> None:
        with metrics.REQUEST_SECONDS.labels("adapter_onnx").time():
            answer(query, lambda payload: self._fetch(keys.robot_from_key(str(query.key_expr)), payload, "onnx"), log,
                   "ONNX fetch", send_err=_reply_err, internal_message=INTERNAL_MESSAGE)

    def _on_versions(self, query: Any) -> None:
        with metrics.REQUEST_SECONDS.labels("adapter_versions").time():
            answer_versions(self.store, query)

    def _fetch(self, robot: str, payload: bytes, what: str = "adapter") -> wire.AdapterChunk:
        msg = wire.decode(payload, wire.AdapterFetchRequest)
        if msg.robot_id != robot:
            raise wire.WireError(f"request for robot {msg.robot_id!r} sent on {robot!r}'s key")
        version = msg.version
        if version is None:
            version = self._resolve(robot, msg.ref)
            if version is None:
                raise wire.CodedError("not_found", f"robot {robot!r} has no adapter {msg.ref!r} yet")
        data, ver = self._artifact(robot, int(version), what)
        n = max(1, -(-len(data) // msg.chunk_size))
        if msg.index >= n:
            raise wire.WireError(f"chunk {msg.index} outside 0..{n - 1}")
        part = data[msg.index * msg.chunk_size:(msg.index + 1) * msg.chunk_size]
        self.stats.add("adapter_chunks")
        signature = self.signatures.get(robot, int(version), ver.artifact_sha256) if msg.index == 0 else None
        sha = ver.artifact_sha256 if what == "adapter" else onnx_digest(ver)
        return wire.AdapterChunk(robot, int(version), sha, len(data), msg.index, n, msg.chunk_size,
                                 ver.metrics if msg.index == 0 and what == "adapter" else None, part, signature)

    def _resolve(self, robot: str, ref: str) -> int | None:
        if ref.isdigit():
            return int(ref)
        try:
            return int(self.store.resolve(f"{robot}@{ref}").version)
        except LookupError:
            return None


def _status_dict(msg: wire.JobStatus) -> dict:
    return dataclasses.asdict(msg)


def run(config: OrchestratorConfig, stop: threading.Event | None = None) -> int:
    """Run until ``stop`` is set or SIGINT/SIGTERM (main thread). Exit code."""
    stop = stop or threading.Event()
    private_dir(config.upload_root)  # robots' images: 0700 (perception_common/private_files.py)
    store = open_registry(config.registry_url, config.artifact_root)
    try:
        with stop_on_signals(stop), open_client(config.router, config.connect_timeout_ms, config.credentials or None) as session:
            with Orchestrator(config, session, store) as orch:
                log.info("orchestrator ready: registry %s, uploads in %s", config.registry_url, config.upload_root,
                         extra={"event": "ready"})
                while not stop.wait(0.5):
                    pass
                stats = orch.stats.snapshot()
                log.info("orchestrator stopping: %s", stats, extra={"event": "stopping", "stats": stats})
    finally:
        store.close()
    return 0
