"""Adaptation worker (`fleet worker`): claims jobs from the registry, adapts, gates, announces.

Any number of workers, on any machines sharing the registry URL and the artifact store (with
``artifact_root = "registry"`` the registry database itself holds the accepted uploads and the
adapters: no shared folder, fleet/services/upload_blobs.py), may run at once:

1. ``store.jobs.claim(worker_id, lease)`` takes one queued job atomically (or a running one whose
   worker stopped heart-beating: its lease expired, so it is retried).
2. A heartbeat thread renews the lease and writes progress; if the registry says the lease is
   lost (another worker took over, or the job was cancelled) the adaptation is cancelled.
3. TaskNet proposals for the robot's samples come over Zenoh (``TaskNetClient``, which picks a
   responder and retries another), then ``r2snet.adaptation.adapt`` trains the adapter.
4. The gate (fleet/services/gate.py): the adapter, the fallback (the best nothing-learnt
   detector chosen on the pool: the recalibrated TaskNet, with the dual decoding when that
   wins there; fleet/services/fallback.py) and the current champion are scored on this job's
   held-out share with the same proposals and bootstrap resamples. The adapter becomes
   champion only if it beats the fallback and the champion on the operating curve (TP@BFD) by
   more than the bootstrap noise, its full-curve mAP not worse beyond the noise; otherwise the
   robot runs the fallback (registered as this job's version) unless its champion still
   clears that bar. The decision, every rule's outcome and the curve figures are stored in
   the version's metrics (``gate``) and the alias history. A new champion is announced on
   ``keys.adapter_champion(robot)``. Every registered version is signed first with the fleet
   key (``fleet.security.signatures``; robots install only signed adapters), the signature
   going out with the announcement. Before registering, the worker exports the version's ONNX
   (r2snet/export.py) and stores it in the artifact store (its digest in the version's config,
   ``onnx``); the signature covers it too, so robots run a signed ONNX and never export.
5. The job is completed with ``{version, outcome, metrics, seconds}``, or failed with the error.

Exactly one version per job: the version is registered under the job's id (idempotent in the
registry), and a job claimed again after its worker died between registering and completing
(``version_for_job`` finds that version) is finished from the registered version, gate and
announcement included, without adapting a second time.

Progress and state changes are also published at once on ``keys.job_status(robot)``.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import socket
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from adapter_registry.errors import LeaseLost, NotFound
from cloud_tasknet.client import RETRYABLE, TaskNetClient, TaskNetError
from fleet.security.signatures import signer_from_settings
from fleet.services import fault_points
from fleet.services.fallback import Fallback, choose_fallback
from fleet.services.former_champions import former_champions
from fleet.services.gate import ADAPTER, Contender, Trusted, decide
from fleet.services.job_errors import job_error, registry_error
from fleet.services.lineage import TRAIN_ON_HELP, JobFrames, check_train_on, gather, record_lineage
from fleet.services.onnx_artifact import export_onnx
from fleet.services.registry_access import RegistryServiceConfig, open_registry, open_signatures
from fleet.services.upload_blobs import WorkingUpload
from perception_common.config import check_types, load_config, require, require_valid, setting
from perception_common.runtime import metrics
from perception_common.runtime.malloc import tune_malloc
from perception_common.runtime.signals import stop_on_signals
from perception_common.transport import keys, wire
from perception_common.transport.entities import undeclare_all
from perception_common.transport.zenoh_config import open_client
from perception_common.yardstick import Scored, bootstrap_weights
from r2snet import adaptation
from r2snet.adapter_kinds import adapter_kind
from r2snet.adapters import load_refiner
from r2snet.evaluation import detections
from r2snet.export import ExportTemplates
from r2snet.refine import check_proposals

__all__ = ["GATES", "PROPOSAL_ATTEMPTS", "PROPOSALS_IN_FLIGHT", "WorkerConfig", "default_worker_id",
           "state_dict_bytes", "Worker", "judge", "scored_on", "on_trusted_frames", "finite_or_none", "run"]

log = logging.getLogger("fleet.services.worker")
GATES = ("yardstick", "always")
PROPOSAL_ATTEMPTS = 3  # tries per image before a job fails for want of TaskNet proposals
# A job's TaskNet queries in flight at once: the responder batches concurrent queries into one
# model call (cloud_tasknet/responder.py) and the worker encodes the next frames meanwhile; one
# at a time left the job waiting on each round trip (the demo's first phase of every job).
PROPOSALS_IN_FLIGHT = 4


@dataclass
class WorkerConfig(RegistryServiceConfig):
    worker_id: str = setting("", "this worker's id in the registry's leases (empty: <hostname>-<pid>)")
    lease_seconds: float = setting(60.0, "a claimed job whose heartbeat stops this long is another worker's to retry")
    heartbeat_s: float = setting(5.0, "renew the lease and write progress this often")
    poll_s: float = setting(1.0, "wait between claims when the queue is empty")
    max_jobs: int | None = setting(None, "exit after this many jobs (None: run until stopped)")
    idle_exit_s: float | None = setting(None, "exit after this long with no job (None: never)")
    gate: str = setting("yardstick", "yardstick: fleet/services/gate.py decides; always: every adapter is registered and promoted, "
                        "its figures still recorded (fleet tests whose subject is not the gate, never robots in service)")
    tasknet_timeout_s: float = setting(10.0, "per request: wait this long for a TaskNet responder's proposals")
    tasknet_wait_s: float = setting(30.0, "how long to wait for a TaskNet responder to appear")
    tasknet_busy_wait_s: float = setting(60.0, "per request: wait out busy responders' retry-after this long at most")
    torch_threads: int | None = setting(1, "set once at start (main); 1 for the reason in AdaptationConfig.threads")
    adaptation: dict = setting(factory=dict, help_text="AdaptationConfig overrides (jobs may add their own)")
    connect_timeout_ms: int = setting(10_000, "how long to wait for the router at start")
    credentials: str = setting(
        "",
        'identity folder (fleet credentials issue worker ID): mutual TLS + the fleet signing key; "" = plain TCP (tests only)')
    signing_key: str = setting("", 'fleet adapter-signing key (PEM); "" = the one in `credentials`, if any')
    train_on: str = setting("all", TRAIN_ON_HELP)
    former_champions: int = setting(4, "the gate re-judges this many of the robot's newest former champions (and the "
                                       "best-ever its champion recorded) on the trusted frames (fleet/services/gate.py)")
    onnx_templates: str = setting("", "folder of ONNX templates shared with the other workers of this machine (r2snet/export.py, "
                                      "ExportTemplates: a graph one traced, the others reuse); \"\" = this worker's memory only")
    export_onnx: bool = setting(True, "export each version's ONNX (r2snet/export.py) and store it beside the version, signed "
                                      "with it: robots run it on onnxruntime without exporting (False: robots use torch)")

    def __post_init__(self) -> None:
        check_types(self)
        require(self, "gate", self.gate in GATES, f"must be one of {', '.join(GATES)}")
        require_valid(self, "train_on", check_train_on)
        if self.worker_id:  # "" = default_worker_id()
            require_valid(self, "worker_id", lambda v: keys.check_id(v, "worker id"))
        for name in ("lease_seconds", "heartbeat_s", "poll_s", "tasknet_timeout_s"):
            require(self, name, getattr(self, name) > 0, "must be > 0")
        for name in ("tasknet_wait_s", "tasknet_busy_wait_s", "connect_timeout_ms"):
            require(self, name, getattr(self, name) >= 0, "must be >= 0")
        require(self, "former_champions", self.former_champions >= 0, "must be >= 0")
        require(self, "max_jobs", self.max_jobs is None or self.max_jobs >= 1, "must be >= 1 or none")
        require(self, "idle_exit_s", self.idle_exit_s is None or self.idle_exit_s >= 0, "must be >= 0 or none")
        require(self, "torch_threads", self.torch_threads is None or self.torch_threads >= 1, "must be >= 1 or none")
        for name in ("registry_url", "artifact_root"):
            require(self, name, bool(getattr(self, name)), "must not be empty")


def default_worker_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}".replace(".", "-")[:64]


def state_dict_bytes(state_dict: dict, metadata: dict | None = None) -> bytes:
    """Tensors -> safetensors bytes (never pickle)."""
    from safetensors.torch import save

    state = {k: v.detach().contiguous().cpu() for k, v in state_dict.items()}
    return save(state, metadata={k: str(v) for k, v in (metadata or {}).items()})


class _Heartbeat(threading.Thread):
    def __init__(self, worker: Worker, job: Any):
        super().__init__(name=f"heartbeat-{job.id}", daemon=True)
        self.worker, self.job = worker, job
        self.progress, self.message = 0.0, "starting"
        self.stop_event = threading.Event()
        self.cancel = threading.Event()
        self.lost: str | None = None

    def update(self, progress: float, message: str) -> None:
        self.progress, self.message = float(progress), str(message)

    def run(self) -> None:
        cfg = self.worker.config
        while not self.stop_event.wait(cfg.heartbeat_s):
            try:
                self.worker.store.jobs.heartbeat(self.job.id, self.worker.worker_id, self.progress, self.message,
                                                 lease_seconds=cfg.lease_seconds)
            except LeaseLost as e:
                self.lost = str(e)
                self.cancel.set()
                return
            except Exception as e:  # a transient registry error: the lease has slack
                log.warning("heartbeat failed: %s", e)


class Worker:
    def __init__(self, config: WorkerConfig, session: Any, store: Any | None = None, tasknet: Any | None = None,
                 adapt_fn: Callable | None = None, refiner_loader: Callable | None = None):
        self.config = config
        self.session = session
        self.worker_id = config.worker_id or default_worker_id()
        keys.check_id(self.worker_id, "worker id")
        self._owns_store = store is None  # then close() closes it
        if store is None:
            store = open_registry(config.registry_url, config.artifact_root)
        self.store = store
        if tasknet is None:
            tasknet = TaskNetClient(session, timeout_s=config.tasknet_timeout_s, client_id=self.worker_id,
                                    busy_wait_s=config.tasknet_busy_wait_s)
        self.tasknet = tasknet
        self._adapt_fn = adapt_fn
        self._refiner_loader = refiner_loader  # None: r2snet.adapters.load_refiner
        self.signatures = open_signatures(config.artifact_root, config.registry_url)
        self.signer = signer_from_settings(config.signing_key, config.credentials, self.signatures)
        self._publishers: dict[str, Any] = {}
        self._upload: WorkingUpload | None = None  # the running job's upload
        self._onnx_templates = ExportTemplates(folder=config.onnx_templates)  # exported graphs: later jobs reuse them
        self.jobs_done = 0
        # Presence as the other services have it (docs/wire-format.md, section 2): observers see
        # which workers are up; withdrawn by close(), or by Zenoh when the process dies.
        self._presence = session.liveliness().declare_token(keys.worker_presence(self.worker_id))

    # ------------------------------------------------------------------ publishing
    def _pub(self, key: str) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            import zenoh

            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = pub
        return pub

    def _status(self, job: Any, state: str, progress: float, message: str, **extra: Any) -> None:
        msg = wire.JobStatus(robot_id=job.robot_id, job_id=int(job.id), state=state, progress=float(progress),
                             message=message[:4000], worker_id=self.worker_id, stamp=time.time(), **extra)
        try:
            self._pub(keys.job_status(job.robot_id)).put(wire.encode(msg))
        except Exception as e:
            log.warning("status publish failed: %s", e)

    def close(self) -> None:
        undeclare_all([self._presence, *self._publishers.values()])
        self._publishers.clear()
        self.signatures.close()
        if self._owns_store:
            self.store.close()

    # ------------------------------------------------------------------ main loop
    def run(self, stop: threading.Event) -> int:
        idle_since = time.monotonic()
        while not stop.is_set():
            if self.config.max_jobs is not None and self.jobs_done >= self.config.max_jobs:
                return 0
            try:
                job = self.store.jobs.claim(self.worker_id, self.config.lease_seconds)
            except Exception as e:
                log.warning("claim failed: %s", e)
                job = None
            if job is None:
                if self.config.idle_exit_s is not None and time.monotonic() - idle_since > self.config.idle_exit_s:
                    return 0
                stop.wait(self.config.poll_s)
                continue
            self.run_job(job, stop)
            self.jobs_done += 1
            idle_since = time.monotonic()
        return 0

    def run_job(self, job: Any, stop: threading.Event | None = None) -> dict | None:
        """Adapt, gate, register, announce one claimed job. Returns the job result or None."""
        hb = _Heartbeat(self, job)
        hb.start()
        stopper = None
        if stop is not None:  # a worker asked to stop cancels its job (the lease then expires)
            def watch() -> None:
                while not hb.stop_event.wait(0.5):
                    if stop.is_set():
                        hb.cancel.set()
                        return

            stopper = threading.Thread(target=watch, daemon=True)
            stopper.start()
        t0 = time.monotonic()
        log.info("worker %s: job %s for %s (attempt %s)", self.worker_id, job.id, job.robot_id, job.attempts,
                 extra={"event": "job_claimed", "job_id": job.id, "robot_id": job.robot_id})
        self._status(job, "running", 0.0, "claimed")
        fault_points.reached("worker.claimed")
        try:
            registered = self.store.version_for_job(int(job.id))
            if registered is not None:
                log.info("worker %s: job %s already registered version %s (an earlier attempt died before "
                         "completing): finishing it", self.worker_id, job.id, registered.version,
                         extra={"event": "job_resumed", "job_id": job.id, "version": registered.version})
                result = self._gate_registered(job, registered)
            else:
                result = self._adapt_and_gate(job, hb)
        except Exception as e:
            hb.stop_event.set()
            if hb.lost:
                log.warning("worker %s: job %s lease lost (%s); dropping it", self.worker_id, job.id, hb.lost,
                            extra={"event": "job_lease_lost", "job_id": job.id})
                metrics.JOBS.labels("lease_lost").inc()
                return None
            err = f"{type(e).__name__}: {e}"
            detail = traceback.format_exc(limit=6)
            retry = stop is not None and stop.is_set()  # this worker is stopping: give the job back
            code, reason = job_error(e)  # what the robot is told: a code and one line (fleet/services/job_errors.py)
            if retry:
                err = f"worker {self.worker_id} stopped during the job ({err}); queued again"
                code, reason = "worker_stopped", "the worker stopped during the job; queued again"
            log.warning("worker %s: job %s failed: %s", self.worker_id, job.id, err,
                        extra={"event": "job_failed", "job_id": job.id, "requeued": retry})
            metrics.JOBS.labels("requeued" if retry else "failed").inc()
            try:
                self.store.jobs.fail(job.id, self.worker_id, registry_error(code, reason, f"{err}\n{detail}"), retry=retry)
            except Exception as e2:
                log.warning("could not record the failure of job %s: %s", job.id, e2)
            self._status(job, "queued" if retry else "failed", hb.progress, "requeued" if retry else "failed",
                         error=f"{code}: {reason}")
            return None
        finally:
            hb.stop_event.set()
            if self._upload is not None:
                self._upload.close()  # its files removed; a closed upload passes images through
        result["seconds_total"] = round(time.monotonic() - t0, 3)

        try:
            self.store.jobs.complete(job.id, self.worker_id, result)
        except LeaseLost as e:
            log.warning("worker %s: job %s finished after its lease was lost: %s", self.worker_id, job.id, e,
                        extra={"event": "job_lease_lost", "job_id": job.id})
            metrics.JOBS.labels("lease_lost").inc()
            return None
        self._status(job, "succeeded", 1.0, result["reason"], version=result["version"], outcome=result["outcome"],
                     metrics=result["metrics"])
        log.info("worker %s: job %s for %s -> version %s (%s: %s) in %.1fs", self.worker_id, job.id, job.robot_id,
                 result["version"], result["outcome"], result["reason"], result["seconds_total"],
                 extra={"event": "job_done", "job_id": job.id, "version": result["version"], "outcome": result["outcome"]})
        metrics.JOBS.labels("succeeded").inc()
        metrics.GATE_OUTCOMES.labels(result["outcome"]).inc()
        metrics.JOB_SECONDS.observe(result["seconds_total"])
        return result

    # ------------------------------------------------------------------ one job
    def _proposals_fn(self, k_max: int):
        """Proposals for images over Zenoh: images [H, W, 3] -> float32 [n, 7] each."""
        def fn(images: list[np.ndarray], k: int | None = None) -> list[np.ndarray]:
            with ThreadPoolExecutor(PROPOSALS_IN_FLIGHT, thread_name_prefix="proposals") as pool:
                # each upload image sent as its stored file, read when its turn comes (upload_blobs.py)
                out = list(pool.map(lambda img: self._propose(self._upload.encoded(img) if self._upload else img,
                                                              int(k or k_max)), images))  # in order
            self._proposals.extend(out)  # kept to evaluate the current champion on the same split
            return out

        return fn

    def _propose(self, image: np.ndarray | bytes, k: int) -> np.ndarray:
        """One image's proposals float32 [n, 7]. A failed or malformed reply is retried (the
        client tries another responder first), so one rogue reply does not fail the job."""
        for attempt in range(1, PROPOSAL_ATTEMPTS + 1):
            try:
                props, _meta = self.tasknet.propose(image, k)
                return check_proposals(props, "TaskNet reply")
            except (TaskNetError, ValueError) as e:
                retryable = not isinstance(e, TaskNetError) or e.code in RETRYABLE
                if attempt == PROPOSAL_ATTEMPTS or not retryable:
                    raise
                log.warning("TaskNet reply %d/%d unusable, asking again: %s", attempt, PROPOSAL_ATTEMPTS, e)
        raise AssertionError("unreachable")

    def _adapt_and_gate(self, job: Any, hb: _Heartbeat) -> dict:
        payload = job.payload or {}
        # from the artifact store: working copies, the files kept for the TaskNet until the job ends
        self._upload = WorkingUpload(self.store.artifacts, payload)
        upload = self._upload.samples
        overrides = {**self.config.adaptation, **(payload.get("adaptation") or {})}
        cfg = load_config(adaptation.AdaptationConfig, None, overrides)
        # the upload as a dataset version, and the union of the robot's datasets this job uses
        frames = gather(self.store, job.robot_id, payload, upload, cfg.holdout, cfg.split_seed, self.config.train_on,
                        int(job.id))

        def progress(fraction: float, message: str) -> None:
            hb.update(fraction, message)
            self._status(job, "running", fraction, message)

        self.tasknet.wait_for_responders(1, timeout_s=self.config.tasknet_wait_s)
        self._proposals: list[np.ndarray] = []
        proposals_fn = self._proposals_fn(cfg.k)
        adapt = self._adapt_fn or adaptation.adapt
        res = adapt(frames.samples, proposals_fn, cfg, progress, hb.cancel, split=(frames.train, frames.test))
        if hb.cancel.is_set():
            raise RuntimeError(hb.lost or "cancelled")

        try:
            champion = self.store.get_alias(job.robot_id, "champion")
        except NotFound:
            champion = None
        decision, fallback = self._decide(frames, cfg, res, champion)
        if self.config.gate == "always":
            decision = dataclasses.replace(decision, register=ADAPTER, promote=True,
                                           reason=f"gate disabled (gate=always); the yardstick said: {decision.reason}")
        state = res.state_dict if decision.register == ADAPTER else fallback.state(res.recalibrated_state)
        kind = adapter_kind(state)
        meta = {"robot_id": job.robot_id, "job_id": job.id, "format": "r2snet-adapter-v1", "kind": kind}
        artifact = state_dict_bytes(state, meta)
        cfg_dict = {**_jsonable(res.config), "kind": kind}
        onnx = export_onnx(artifact, kind, self.store.artifacts, self._onnx_templates) if self.config.export_onnx else None
        if onnx is not None:
            cfg_dict["onnx"] = onnx  # the signer signs its digest with the version (fleet/security/signatures.py)
        # undefined figures (the AP of a class with no door in a small held-out share is NaN)
        # are stored as null: the registry only takes plain JSON
        metrics = finite_or_none({**res.metrics, "kind": kind, "gate": decision.to_dict(), "datasets": frames.describe()})
        ver = self.store.register_version(
            job.robot_id, artifact, metrics=metrics, config=cfg_dict,
            dataset_fingerprint=payload.get("upload_id"),
            parent_version=None if champion is None else champion.version, job_id=int(job.id))
        signature = None if self.signer is None else self.signer.sign_version(ver)  # before any robot can see it
        fault_points.reached("worker.registered")
        announced = None
        record_lineage(self.store, job.robot_id, ver.version, metrics["datasets"], promoted=decision.promote)
        if decision.promote:
            self.store.set_alias(job.robot_id, "champion", ver.version, reason=f"gate: {decision.reason}")
            announced = self._announce(job.robot_id, ver, metrics, signature)
        return {"version": ver.version, "kind": kind, "outcome": "champion" if decision.promote else "kept",
                "reason": decision.reason, "metrics": metrics, "announced": announced,
                "champion_before": None if champion is None else champion.version,
                "seconds": float(res.seconds), "n_samples": len(upload), "worker_id": self.worker_id, "datasets": metrics["datasets"]}

    def _load(self, data: Any, cfg: Any) -> Any:
        if self._refiner_loader is not None:
            return self._refiner_loader(data)

        return load_refiner(data, nms_iou=cfg.nms_iou)

    def _decide(self, frames: JobFrames, cfg: Any, res: Any, champion: Any) -> tuple[Any, Fallback]:
        former = former_champions(self.store, frames.new.robot_id, champion, self.config.former_champions)
        return judge(frames, self._proposals, cfg, res, champion, lambda data: self._load(data, cfg),
                     self.store.read_artifact, former)

    def _gate_registered(self, job: Any, ver: Any) -> dict:
        """Finish a job whose earlier attempt registered ``ver`` and died: the gate again on the
        version's recorded metrics (against the current champion's recorded ones), the alias
        move and the announcement; nothing is trained or registered again."""
        try:
            champion = self.store.get_alias(job.robot_id, "champion")
        except NotFound:
            champion = None
        metrics = finite_or_none(ver.metrics)
        decided = (metrics or {}).get("gate") or {}
        if champion is not None and champion.version == ver.version:  # the dead attempt had promoted it
            ok, reason = True, "promoted by an earlier attempt of this job"
        else:
            ok, reason = bool(decided.get("promote")), decided.get("reason") or "no gate decision recorded"
            if ok:
                self.store.set_alias(job.robot_id, "champion", ver.version, reason=f"gate: {reason}")
        record_lineage(self.store, job.robot_id, ver.version, (metrics or {}).get("datasets"), promoted=ok)
        signature = None if self.signer is None else self.signer.sign_version(ver)  # deterministic: signing again is harmless
        announced = self._announce(job.robot_id, ver, metrics, signature) if ok else None
        return {"version": ver.version, "outcome": "champion" if ok else "kept", "reason": reason, "metrics": metrics,
                "announced": announced, "champion_before": ver.parent_version, "kind": (ver.config or {}).get("kind"),
                "seconds": 0.0, "n_samples": (job.payload or {}).get("n_samples"), "worker_id": self.worker_id,
                "resumed": True}

    def _announce(self, robot_id: str, ver: Any, metrics: dict, signature: str | None = None) -> bool:
        """Publish the new champion. The alias has already moved and the registry is the source
        of truth (a robot that misses this asks for its champion when it (re)joins), so a failed
        publish is logged and reported in the job result, not turned into a failed job."""
        ann = wire.ChampionAnnouncement(robot_id, ver.version, ver.artifact_sha256, ver.artifact_size, metrics, time.time(),
                                        signature)
        try:
            self._pub(keys.adapter_champion(robot_id)).put(wire.encode(ann))
            return True
        except Exception as e:  # a closing session, an unencodable figure
            log.warning("champion v%s of %s registered but not announced: %s", ver.version, robot_id, e)
            return False


def judge(frames: JobFrames, proposals: list, cfg: Any, res: Any, champion: Any, load: Any,
          read_artifact: Any, former: list = ()) -> tuple[Any, Fallback]:
    """Score the adapter, the fallback (chosen on the pool, fleet/services/fallback.py) and
    the champion on this job's held-out share (same split as the adaptation, same TaskNet
    ``proposals``), and on the robot's trusted frames with the ``former`` champions (versions,
    fleet/services/former_champions.py) -> (GateDecision, the fallback).
    ``load(data)`` makes a refiner of an adapter file, ``read_artifact(version)`` reads one."""
    samples = frames.samples
    if len(proposals) != len(samples):
        raise RuntimeError(f"{len(proposals)} proposal sets for {len(samples)} samples")
    test, props = [samples[i] for i in frames.test], [proposals[i] for i in frames.test]
    weights = bootstrap_weights(sum(1 for s in test if len(s.boxes)), cfg.n_boot, cfg.split_seed)

    def scored(name: str, state: dict) -> Contender:
        # adapt() scored both on this same share (same split, same proposals): reuse them
        done = res.heldout.get(name)
        return Contender(*done) if done is not None else scored_on(load(state), (test, props), cfg)

    adapter = scored("adapted", res.state_dict)
    fallback = choose_fallback(load(res.recalibrated_state), [samples[i] for i in frames.train],
                               [proposals[i] for i in frames.train], test, props,
                               scored("recalibrated", res.recalibrated_state))
    champ = champ_refiner = None
    if champion is not None:
        try:
            champ_refiner = load(read_artifact(champion))
            champ = scored_on(champ_refiner, (test, props), cfg, champion.version)
        except Exception as e:
            log.warning("could not evaluate champion v%s on this share (%s): judged without it", champion.version, e)
    trusted = None if champ is None else on_trusted_frames(
        frames, proposals, cfg, load(res.state_dict), fallback, champ_refiner, champion.version,
        _refiners(former, load, read_artifact))
    decision = decide(adapter, fallback.contender, champ, weights, trusted)
    decision.figures["fallback_choice"] = fallback.describe()
    return decision, fallback


def scored_on(refiner: Any, frames: tuple[list, list], cfg: Any, version: int | None = None) -> Contender:
    """``refiner`` on (samples, their proposals), at its operating threshold."""
    thr = refiner.operating_threshold if refiner.operating_threshold is not None else cfg.conf_threshold
    return Contender(Scored.of(detections(refiner, *frames), frames[0]), float(thr), refiner.kind, version)


def on_trusted_frames(frames: JobFrames, proposals: list, cfg: Any, adapter: Any, fallback: Fallback, champion: Any,
                      champion_version: int, former: list = ()) -> Trusted | None:
    """The job's adapter and fallback, the champion and the ``former`` champions ((version,
    refiner) pairs) on the robot's trusted frames (None: it has none with a door yet)."""
    on = ([frames.samples[i] for i in frames.trusted], [proposals[i] for i in frames.trusted])
    n = sum(1 for s in on[0] if len(s.boxes))
    if not n:
        return None
    return Trusted(scored_on(adapter, on, cfg), fallback.contender_on(*on), scored_on(champion, on, cfg, champion_version),
                   bootstrap_weights(n, cfg.n_boot, cfg.split_seed), [scored_on(r, on, cfg, v) for v, r in former])


def _refiners(versions: list, load: Any, read_artifact: Any) -> list[tuple[int, Any]]:
    """(version, refiner) of each former champion that still loads; one that does not is left out."""
    out = []
    for v in versions:
        try:
            out.append((v.version, load(read_artifact(v))))
        except Exception as e:  # a damaged or unreadable artifact: judged without it, said in the log
            log.warning("could not load former champion v%s (%s): judged without it", v.version, e)
    return out


def finite_or_none(value: Any) -> Any:
    """``value`` with every NaN / infinite float (nested in dicts, lists, tuples) replaced by None."""
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    return json.loads(json.dumps(value, default=str))


def run(config: WorkerConfig, stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    tune_malloc()
    if config.torch_threads:
        import torch

        torch.set_num_threads(int(config.torch_threads))
    with stop_on_signals(stop), open_client(config.router, config.connect_timeout_ms, config.credentials or None) as session:
        worker = Worker(config, session)
        log.info("worker %s ready: registry %s", worker.worker_id, config.registry_url, extra={"event": "ready"})
        try:
            return worker.run(stop)
        finally:
            worker.close()
            worker.tasknet.close()
