"""The robot's adapter updates: fetch, trust check, cache, hot swap.

On a ChampionAnnouncement (keys.adapter_champion(robot)), once at start and whenever the cloud
is back in view (robot_agent/cloud_rejoin.py), a background thread fetches the adapter in
chunks from the orchestrator (robot_agent/adapter_fetch.py), verifies its sha256 and, with
credentials, its fleet signature and registry listing (robot_agent/adapter_trust.py), loads it,
stores it as the last good adapter on disk (``AdapterCache``) and offers it to the
``AdapterSlot``; the frame loop (robot_agent/frame_loop.py) swaps it in between two frames, so
no frame waits and none is lost. At start the cached adapter is loaded first, so a robot
restarts working with its last good adapter even while the orchestrator is unreachable.

It also follows the robot's onboarding job (keys.job_status(robot)), so the frame loop can wait
for the job's new adapter or for the job to end without one.

Threads: ``load_cached`` runs on the caller's thread before ``start`` starts the fetch thread,
which from then on is the only one to fetch, load, cache and offer; the announcement, job and
rejoin callbacks run on Zenoh's threads and only queue work or record what they saw. What more
than one thread touches is the slot (its own lock), the queue, the timeline (its own lock), and
the fetch errors and the followed job (``_lock``).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from perception_common.transport import keys, wire
from perception_common.transport.entities import undeclare_all
from robot_agent.adapter_cache import AdapterCache, AdapterSlot, Installed
from robot_agent.adapter_fetch import AdapterFetchError, fetch_adapter
from robot_agent.adapter_trust import UntrustedAdapter, trust_from_credentials
from robot_agent.agent_config import AgentConfig
from robot_agent.cloud_rejoin import CloudRejoin
from robot_agent.detection import default_refiner_loader
from robot_agent.onnx_refiner import agent_onnx_refiner
from robot_agent.timeline import Timeline

__all__ = ["AdapterUpdater"]

log = logging.getLogger("robot_agent.agent")  # the agent's logger, as before the split (log filters keep working)


class AdapterUpdater:
    """The adapter slot the frame loop reads, kept up to date by one fetch thread."""

    def __init__(self, config: AgentConfig, robot_id: str, session: Any, timeline: Timeline, stop_event: threading.Event,
                 refiner_loader: Callable[[bytes], Any] | None = None):
        self.config = config
        self.robot_id = robot_id
        self.session = session
        self.timeline = timeline
        self.stop_event = stop_event
        self.load_refiner = refiner_loader or self._load_refiner
        self.cache = AdapterCache(Path(config.cache_dir) / robot_id)
        self.trust = trust_from_credentials(config.credentials, robot_id)
        self.slot = AdapterSlot()
        self.job_done = threading.Event()  # our onboarding job ended without moving the champion
        self._lock = threading.Lock()  # the fields below: the fetch thread, Zenoh's and the frame loop's
        self._job_id: int | None = None  # set after onboarding, to follow its status
        self._baseline_version: int | None = None  # the adapter version when the job was followed
        self._fetch_errors: list[str] = []
        self._fetch_q: queue.Queue = queue.Queue()
        self._entities: list[Any] = []
        self._thread: threading.Thread | None = None

    @property
    def fetch_errors(self) -> list[str]:
        """Why fetches failed or adapters were refused, oldest first (a copy)."""
        with self._lock:
            return list(self._fetch_errors)

    @property
    def job_id(self) -> int | None:
        with self._lock:
            return self._job_id

    def _fetch_failed(self, reason: str) -> None:
        with self._lock:
            self._fetch_errors.append(reason)

    def _load_refiner(self, data: bytes) -> Any:
        if self.config.refiner != "torch":  # onnxruntime: this process never imports torch
            refiner = agent_onnx_refiner(data, self.cache.folder / "onnx", self.config)
            if refiner is not None:  # None: "auto" without onnxruntime, or its load failed (logged)
                return refiner
        # torch is imported only once there is an adapter: a robot on the TaskNet baseline
        # stays small (see benchmarks/bench_fleet_throughput.py for its RSS). Its thread count
        # is the entry point's (fleet/cli/agent.py sets OMP_NUM_THREADS before that import).
        refiner = default_refiner_loader(data, self.config.nms_iou, self.config.precision)
        log.info("adapter loaded: BFNet in %s, %s convolutions prepacked", getattr(refiner, "precision", "?"),
                 getattr(refiner, "packed_layers", "?"))
        return refiner

    # ------------------------------------------------------------------ lifecycle
    def load_cached(self) -> None:
        cached = self.cache.load()
        if cached is not None:
            try:
                if self.trust is not None:  # re-verified at every start (adapter_trust.py)
                    self.trust.check_signature(cached.version, cached.sha256, cached.meta.get("signature"))
                self.slot.offer(Installed(cached.version, cached.sha256, self.load_refiner(cached.data)))
                self.timeline.record("cached_adapter", version=cached.version)
                log.info("agent %s: loaded cached adapter v%s", self.robot_id, cached.version,
                         extra={"event": "cached_adapter", "version": cached.version})
            except Exception as e:  # a cache that no longer loads is ignored, not fatal
                log.warning("cached adapter unusable: %s", e)

    def start(self) -> None:
        s = self.session
        self._entities.append(s.declare_subscriber(keys.adapter_champion(self.robot_id), self._on_champion))
        self._entities.append(s.declare_subscriber(keys.job_status(self.robot_id), self._on_job_status))
        self._thread = threading.Thread(target=self._fetch_loop, name="adapter-fetch", daemon=True)
        self._thread.start()
        self._fetch_q.put(("champion", None))  # catch up on a champion announced while we were away
        self._entities.append(CloudRejoin(s, self._catch_up))  # ... and again whenever the cloud is back in view

    def _catch_up(self) -> None:
        self.timeline.record("orchestrator_seen")
        self._fetch_q.put(("champion", None))

    def stop(self) -> None:
        self._fetch_q.put(None)  # the caller has set stop_event: a fetch under way is cancelled
        if self._thread is not None:
            self._thread.join(timeout=15)
        undeclare_all(reversed(self._entities))
        self._entities.clear()

    # ------------------------------------------------------------------ adapters
    def _on_champion(self, sample: Any) -> None:
        try:
            ann = wire.decode(sample.payload.to_bytes(), wire.ChampionAnnouncement)
        except wire.WireError as e:
            log.warning("bad champion announcement: %s", e)
            return
        self.timeline.record("champion_announced", version=ann.version)
        if ann.robot_id == self.robot_id:
            self._fetch_q.put((str(ann.version), ann.sha256))

    def follow_job(self, job_id: int) -> None:
        """Wait (in ``run``) for this onboarding job: for an adapter newer than the current one,
        or for the job to end without a new champion."""
        with self._lock:
            self._baseline_version = self.slot.version
            self._job_id = job_id

    def wait_over(self, current: Installed | None) -> bool:
        """Whether the frame loop, running ``current``, has waited enough: the followed job
        ended without a new champion, or ``current`` is newer than the adapter at its start."""
        if self.job_done.is_set():
            return True
        if current is None:
            return False
        with self._lock:
            base = self._baseline_version
        return base is None or current.version > base

    def _on_job_status(self, sample: Any) -> None:
        try:
            st = wire.decode(sample.payload.to_bytes(), wire.JobStatus)
        except wire.WireError:
            return
        job_id = self.job_id
        if job_id is not None and st.job_id == job_id and st.state in ("succeeded", "failed", "cancelled"):
            self.timeline.record("job_" + st.state, job=st.job_id, outcome=st.outcome, version=st.version, error=st.error)
            if st.state != "succeeded" or st.outcome != "champion":
                self.job_done.set()

    def _fetch_loop(self) -> None:
        while True:
            item = self._fetch_q.get()
            if item is None or self.stop_event.is_set():
                return
            ref, sha = item
            current = self.slot.version
            if ref.isdigit() and current is not None and int(ref) <= current:
                continue
            try:
                t = time.monotonic()
                adapter = fetch_adapter(self.session, self.robot_id, ref, cancel=self.stop_event)
                if sha is not None and adapter.sha256 != sha:
                    raise AdapterFetchError("checksum", "fetched adapter differs from the announced one")
                if current is not None and adapter.version <= current:
                    continue
                if self.trust is not None:
                    self.trust.check(self.session, adapter.version, adapter.sha256, adapter.meta.get("signature"))
                refiner = self.load_refiner(adapter.data)
                self.cache.store(adapter)  # the last good adapter survives a restart
                if self.slot.offer(Installed(adapter.version, adapter.sha256, refiner)):
                    self.timeline.record("adapter_ready", version=adapter.version, fetch_s=round(time.monotonic() - t, 3),
                                         bytes=len(adapter.data))
                    log.info("agent %s: adapter v%s fetched and verified (%.1f MiB, %.2fs)", self.robot_id, adapter.version,
                             len(adapter.data) / 2**20, time.monotonic() - t, extra={"event": "adapter_ready", "version": adapter.version})
            except UntrustedAdapter as e:  # not signed for us by the fleet, or not in the registry
                self._fetch_failed(f"refused: {e}")
                self.timeline.record("adapter_refused", ref=ref, reason=e.code)
                log.warning("adapter refused: %s", e)
            except AdapterFetchError as e:
                if e.code != "not_found":
                    self._fetch_failed(str(e))
                    log.warning("adapter fetch failed: %s", e)
            except Exception as e:
                self._fetch_failed(f"{type(e).__name__}: {e}")
                log.warning("adapter load failed: %s", e)
