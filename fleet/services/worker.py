"""Adaptation worker (`fleet worker`): claims jobs from the registry, adapts, gates, announces.

Any number of workers, on any machines sharing the registry URL (and the upload folder the
job's payload names), may run at once:

1. ``claim_job(worker_id, lease)`` takes one queued job atomically (or a running one whose
   worker stopped heart-beating: its lease expired, so it is retried).
2. A heartbeat thread renews the lease and writes progress; if the registry says the lease is
   lost (another worker took over, or the job was cancelled) the adaptation is cancelled.
3. TaskNet proposals for the robot's samples come over Zenoh (``TaskNetClient``, which picks a
   responder and retries another), then ``r2snet.adaptation.adapt`` trains the adapter.
4. The gate: the version is always registered (with its held-out metrics); the robot's
   ``champion`` alias moves to it only if its held-out mAP beats the TaskNet baseline and the
   current champion (if any), the champion being re-evaluated on this job's held-out share
   with the same proposals (its recorded figures are used only if it cannot be loaded). A new
   champion is announced on ``keys.adapter_champion(robot)``.
5. The job is completed with ``{version, outcome, metrics, seconds}``, or failed with the error.

Progress and state changes are also published at once on ``keys.job_status(robot)``.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from perception_common.runtime.malloc import tune_malloc
from perception_common.transport import keys, wire
from perception_common.transport.zenoh_config import DEFAULT_ROUTER_ENDPOINT

log = logging.getLogger("fleet.services.worker")


@dataclass
class WorkerConfig:
    router: str = DEFAULT_ROUTER_ENDPOINT
    registry_url: str = "sqlite:///fleet-data/registry.db"
    artifact_root: str = "fleet-data/artifacts"
    worker_id: str = ""  # "" = <hostname>-<pid>
    lease_seconds: float = 60.0
    heartbeat_s: float = 5.0
    poll_s: float = 1.0  # wait between claims when the queue is empty
    max_jobs: int | None = None  # exit after this many jobs (None: run until stopped)
    idle_exit_s: float | None = None  # exit after this long with no job (None: never)
    gate_metric: str = "map"  # held-out metric the gate compares (adapted vs tasknet vs champion)
    gate_min_gain: float = 0.0  # the new version must beat the others by more than this
    tasknet_timeout_s: float = 10.0
    tasknet_wait_s: float = 30.0  # how long to wait for a TaskNet responder to appear
    torch_threads: int | None = 1  # set once at start (main); 1 for the reason in AdaptationConfig.threads
    adaptation: dict = field(default_factory=dict)  # AdaptationConfig overrides (jobs may add their own)
    connect_timeout_ms: int = 10_000


def default_worker_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}".replace(".", "-")[:64]


def _metric(metrics: dict | None, side: str, name: str) -> float | None:
    try:
        v = (metrics or {})[side][name]
        return None if v is None else float(v)
    except (KeyError, TypeError, ValueError):
        return None


def gate(metrics: dict, champion_metrics: dict | None, metric: str = "map", min_gain: float = 0.0) -> tuple[bool, str]:
    """Whether a new adapter becomes champion, and why.

    It must beat the TaskNet baseline on its own held-out share, and the current champion's
    held-out figure (when there is one) by more than ``min_gain``."""
    adapted = _metric(metrics, "adapted", metric)
    base = _metric(metrics, "tasknet", metric)
    if adapted is None or base is None:
        return False, f"metrics lack adapted/tasknet {metric!r}"
    if not adapted > base + min_gain:
        return False, f"adapted {metric} {adapted:.2f} does not beat the TaskNet's {base:.2f}"
    champ = _metric(champion_metrics, "adapted", metric) if champion_metrics is not None else None
    if champ is not None and not adapted > champ + min_gain:
        return False, f"adapted {metric} {adapted:.2f} does not beat the champion's {champ:.2f}"
    why = f"adapted {metric} {adapted:.2f} > TaskNet {base:.2f}"
    return True, why + (f" and > champion {champ:.2f}" if champ is not None else "")


def state_dict_bytes(state_dict: dict, metadata: dict | None = None) -> bytes:
    """Tensors -> safetensors bytes (never pickle)."""
    from safetensors.torch import save

    state = {k: v.detach().contiguous().cpu() for k, v in state_dict.items()}
    return save(state, metadata={k: str(v) for k, v in (metadata or {}).items()})


class _Heartbeat(threading.Thread):
    def __init__(self, worker: "Worker", job: Any):
        super().__init__(name=f"heartbeat-{job.id}", daemon=True)
        self.worker, self.job = worker, job
        self.progress, self.message = 0.0, "starting"
        self.stop_event = threading.Event()
        self.cancel = threading.Event()
        self.lost: str | None = None

    def update(self, progress: float, message: str) -> None:
        self.progress, self.message = float(progress), str(message)

    def run(self) -> None:
        from adapter_registry.errors import LeaseLost

        cfg = self.worker.config
        while not self.stop_event.wait(cfg.heartbeat_s):
            try:
                self.worker.store.heartbeat(self.job.id, self.worker.worker_id, self.progress, self.message,
                                            lease_seconds=cfg.lease_seconds)
            except LeaseLost as e:
                self.lost = str(e)
                self.cancel.set()
                return
            except Exception as e:  # a transient registry error: the lease has slack
                log.warning("heartbeat failed: %s", e)


class Worker:
    def __init__(self, config: WorkerConfig, session: Any, store: Any | None = None, tasknet: Any | None = None,
                 adapt_fn: Callable | None = None):
        self.config = config
        self.session = session
        self.worker_id = config.worker_id or default_worker_id()
        keys.check_id(self.worker_id, "worker id")
        if store is None:
            from fleet.services.orchestrator import open_registry

            store = open_registry(config.registry_url, config.artifact_root)
        self.store = store
        if tasknet is None:
            from cloud_tasknet.client import TaskNetClient

            tasknet = TaskNetClient(session, timeout_s=config.tasknet_timeout_s, client_id=self.worker_id)
        self.tasknet = tasknet
        self._adapt_fn = adapt_fn
        self._publishers: dict[str, Any] = {}
        self.jobs_done = 0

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
        for p in self._publishers.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self._publishers.clear()

    # ------------------------------------------------------------------ main loop
    def run(self, stop: threading.Event) -> int:
        idle_since = time.monotonic()
        while not stop.is_set():
            if self.config.max_jobs is not None and self.jobs_done >= self.config.max_jobs:
                return 0
            try:
                job = self.store.claim_job(self.worker_id, self.config.lease_seconds)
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
        print(f"worker {self.worker_id}: job {job.id} for {job.robot_id} (attempt {job.attempts})", flush=True)
        self._status(job, "running", 0.0, "claimed")
        try:
            result = self._adapt_and_gate(job, hb)
        except Exception as e:
            hb.stop_event.set()
            if hb.lost:
                log.warning("job %s: lease lost (%s); dropping it", job.id, hb.lost)
                print(f"worker {self.worker_id}: job {job.id} lease lost: {hb.lost}", flush=True)
                return None
            err = f"{type(e).__name__}: {e}"
            detail = traceback.format_exc(limit=6)
            retry = stop is not None and stop.is_set()  # this worker is stopping: give the job back
            if retry:
                err = f"worker {self.worker_id} stopped during the job ({err}); queued again"
            print(f"worker {self.worker_id}: job {job.id} failed: {err}", flush=True)
            try:
                self.store.fail_job(job.id, self.worker_id, f"{err}\n{detail}"[:8000], retry=retry)
            except Exception as e2:
                log.warning("could not record the failure of job %s: %s", job.id, e2)
            self._status(job, "queued" if retry else "failed", hb.progress, "requeued" if retry else "failed",
                         error=err[:8000])
            return None
        finally:
            hb.stop_event.set()
        result["seconds_total"] = round(time.monotonic() - t0, 3)
        from adapter_registry.errors import LeaseLost

        try:
            self.store.complete_job(job.id, self.worker_id, result)
        except LeaseLost as e:
            print(f"worker {self.worker_id}: job {job.id} finished after its lease was lost: {e}", flush=True)
            return None
        self._status(job, "succeeded", 1.0, result["reason"], version=result["version"], outcome=result["outcome"],
                     metrics=result["metrics"])
        print(f"worker {self.worker_id}: job {job.id} for {job.robot_id} -> version {result['version']} "
              f"({result['outcome']}: {result['reason']}) in {result['seconds_total']:.1f}s", flush=True)
        return result

    # ------------------------------------------------------------------ one job
    def _proposals_fn(self, k_max: int, progress: Callable[[float, str], None]):
        """Proposals for images over Zenoh: images [H, W, 3] -> float32 [n, 7] each."""
        def fn(images: list[np.ndarray], k: int | None = None) -> list[np.ndarray]:
            out = []
            for img in images:
                props, _meta = self.tasknet.propose(img, int(k or k_max))
                out.append(props)
            self._proposals.extend(out)  # kept to evaluate the current champion on the same split
            return out

        return fn

    def _adapt_and_gate(self, job: Any, hb: _Heartbeat) -> dict:
        from adapter_registry.errors import NotFound

        from r2snet import adaptation
        from perception_common.config import load_config
        from perception_common.samples import read_coco

        payload = job.payload or {}
        folder = payload.get("upload")
        if not folder:
            raise ValueError("job payload has no 'upload' folder")
        samples = read_coco(folder)
        overrides = {**self.config.adaptation, **(payload.get("adaptation") or {})}
        cfg = load_config(adaptation.AdaptationConfig, None, overrides)

        def progress(fraction: float, message: str) -> None:
            hb.update(fraction, message)
            self._status(job, "running", fraction, message)

        if hasattr(self.tasknet, "wait_for_responders"):
            self.tasknet.wait_for_responders(1, timeout_s=self.config.tasknet_wait_s)
        self._proposals: list[np.ndarray] = []
        proposals_fn = self._proposals_fn(int(getattr(cfg, "k", 30)), progress)
        adapt = self._adapt_fn or adaptation.adapt
        res = adapt(samples, proposals_fn, cfg, progress, hb.cancel)
        if hb.cancel.is_set():
            raise RuntimeError(hb.lost or "cancelled")

        try:
            champion = self.store.get_alias(job.robot_id, "champion")
        except NotFound:
            champion = None
        meta = {"robot_id": job.robot_id, "job_id": job.id, "format": "r2snet-adapter-v1"}
        artifact = state_dict_bytes(res.state_dict, meta)
        cfg_dict = _jsonable(getattr(res, "config", None) or overrides)
        # undefined figures (the AP of a class with no door in a small held-out share is NaN)
        # are stored as null: the registry only takes plain JSON
        metrics = finite_or_none(res.metrics)
        ver = self.store.register_version(
            job.robot_id, artifact, metrics=metrics, config=cfg_dict,
            dataset_fingerprint=payload.get("upload_id"),
            parent_version=None if champion is None else champion.version)
        champion_metrics = None
        if champion is not None:
            champion_metrics = self._champion_on_heldout(champion, samples, cfg)
            if champion_metrics is None:  # could not re-evaluate: use its own recorded figures
                champion_metrics = champion.metrics
            champion_metrics = finite_or_none(champion_metrics)
        ok, reason = gate(metrics, champion_metrics, self.config.gate_metric, self.config.gate_min_gain)
        outcome = "kept"
        announced = None
        if ok:
            self.store.set_alias(job.robot_id, "champion", ver.version, reason=f"gate: {reason}")
            outcome = "champion"
            announced = self._announce(job.robot_id, ver, metrics)
        return {"version": ver.version, "outcome": outcome, "reason": reason, "metrics": metrics, "announced": announced,
                "champion_before": None if champion is None else champion.version,
                "champion_metrics": champion_metrics,
                "seconds": float(getattr(res, "seconds", 0.0)), "n_samples": len(samples), "worker_id": self.worker_id}

    def _announce(self, robot_id: str, ver: Any, metrics: dict) -> bool:
        """Publish the new champion. The alias has already moved and the registry is the source
        of truth (a robot that misses this asks for its champion when it (re)joins), so a failed
        publish is logged and reported in the job result, not turned into a failed job."""
        ann = wire.ChampionAnnouncement(robot_id, ver.version, ver.artifact_sha256, ver.artifact_size, metrics, time.time())
        try:
            self._pub(keys.adapter_champion(robot_id)).put(wire.encode(ann))
            return True
        except Exception as e:  # a closing session, an unencodable figure
            log.warning("champion v%s of %s registered but not announced: %s", ver.version, robot_id, e)
            return False

    def _champion_on_heldout(self, champion: Any, samples: list, cfg: Any) -> dict | None:
        """The current champion's metrics on THIS job's held-out share (same split as the
        adaptation, same TaskNet proposals), so the gate compares like with like.
        -> {"adapted": {...}} or None if it cannot be evaluated."""
        try:
            from r2snet.adaptation import split_indices
            from perception_common.metrics import detection_metrics
            from r2snet.refine import Refiner

            if len(self._proposals) != len(samples):
                return None
            _, test_idx = split_indices(len(samples), cfg.holdout, cfg.split_seed)
            if not test_idx:
                return None
            refiner = Refiner.from_bytes(self.store.read_artifact(champion), nms_iou=cfg.nms_iou)
            preds = [refiner.detect(samples[i].image, self._proposals[i]) for i in test_idx]
            m = detection_metrics(preds, [samples[i] for i in test_idx], cfg.conf_threshold, nms_iou=None)
            keep = ("map", "map_full", "tp", "fp", "bfd")
            return {"adapted": {k: m[k] for k in keep}, "version": champion.version, "evaluated_on": "this job's held-out share"}
        except Exception as e:  # an old adapter that no longer loads, a corrupt artifact...
            log.warning("could not evaluate champion v%s: %s", getattr(champion, "version", "?"), e)
            return None


def finite_or_none(value: Any) -> Any:
    """``value`` with every NaN / infinite float (nested in dicts, lists, tuples) replaced by None."""
    import math

    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _jsonable(value: Any) -> Any:
    import dataclasses
    import json

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    return json.loads(json.dumps(value, default=str))


def run(config: WorkerConfig, stop: threading.Event | None = None) -> int:
    from perception_common.runtime.signals import stop_on_signals

    import zenoh

    from perception_common.transport.zenoh_config import client_config

    stop = stop or threading.Event()
    tune_malloc()
    if config.torch_threads:
        import torch

        torch.set_num_threads(int(config.torch_threads))
    # Loopback rule: the config comes from perception_common.transport.zenoh_config (multicast scouting and gossip off, explicit tcp/127.0.0.1 endpoints).
    with stop_on_signals(stop), zenoh.open(client_config(config.router, config.connect_timeout_ms)) as session:
        worker = Worker(config, session)
        print(f"worker {worker.worker_id} ready: registry {config.registry_url}", flush=True)
        try:
            return worker.run(stop)
        finally:
            worker.close()
            worker.tasknet.close()
            worker.store.close()
