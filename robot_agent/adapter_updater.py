"""The robot's adapter updates: fetch, trust check, cache, hot swap.

The registry's ``champion`` alias is what runs, whichever way it moved (a promotion goes up, a
rollback down). On a ChampionAnnouncement or an AliasMoved of the champion
(keys.adapter_champion(robot)), once at start and whenever the cloud is back in view
(robot_agent/cloud_rejoin.py), a background thread resolves the alias (one byte of the
champion's chunk 0 names its version, digest and signature) and, when that is not the version
running, fetches the adapter and its ONNX at once, in chunks from the orchestrator
(robot_agent/adapter_fetch.py), verifies their sha256 and, with credentials, the fleet
signature over both and the registry listing (robot_agent/adapter_trust.py), loads it, offers
it to the ``AdapterSlot`` and stores it as the last good adapter on disk (``AdapterCache``); the frame loop
(robot_agent/frame_loop.py) swaps it in between two frames, so no frame waits and none is lost.
The adapter offered before stays loaded (and its files on disk): when the champion moves back
to it (a rollback, or a promotion back) the signature and the listing are checked again on what
the registry says now and it is offered at once, without fetching or loading it again
(benchmarks/bench_champion_latency.py: a fetch of ~48 MiB was most of the time to the swap).

At start (``load_cached``) the alias is resolved first (``champion_resolve_s``): the cached
adapter is loaded only if it is exactly the champion, or when the champion cannot be had (no
orchestrator answers, or the registry names no champion): a robot restarts working with its
last good adapter while the cloud is unreachable. A cache holding another version is not
loaded; the fetch thread installs the champion. Before every load, from the cache
too, the ONNX bytes are checked against the signed digest: an edited ONNX file is refused,
removed and fetched again.

It also follows the robot's onboarding job (keys.job_status(robot)), so the frame loop can wait
for the job's new adapter or for the job to end without one.

Threads: ``load_cached`` runs on the caller's thread before ``start`` starts the fetch thread,
which from then on is the only one to fetch, load, cache and offer; the announcement, job and
rejoin callbacks run on Zenoh's threads and only queue work or record what they saw. What more
than one thread touches is the slot (its own lock), the queue, the timeline (its own lock), and
the fetch errors (the last ``MAX_FETCH_ERRORS``, with their total) and the followed job (``_lock``).
"""
from __future__ import annotations

import hashlib
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from perception_common.transport import keys, wire
from perception_common.transport.entities import undeclare_all
from robot_agent.adapter_cache import AdapterCache, AdapterSlot, CachedAdapter, Installed
from robot_agent.adapter_fetch import AdapterFetchError, fetch_adapter, fetch_head, fetch_onnx, resolve
from robot_agent.adapter_trust import UntrustedAdapter, trust_from_credentials
from robot_agent.agent_config import AgentConfig
from robot_agent.cloud_rejoin import CloudRejoin
from robot_agent.detection import default_refiner_loader
from robot_agent.onnx_refiner import agent_onnx_refiner
from robot_agent.timeline import Timeline

__all__ = ["MAX_FETCH_ERRORS", "FETCH_CHUNK", "AdapterUpdater"]

log = logging.getLogger("robot_agent.agent")  # the agent's logger, as before the split (log filters keep working)
MAX_FETCH_ERRORS = 100  # the last ones kept (an agent that runs for months with the cloud away stays bounded)
FETCH_CHUNK = 4 << 20  # the largest chunk the wire allows: an R2SNet adapter is ~16 MiB, its ONNX ~32 MiB


class AdapterUpdater:
    """The adapter slot the frame loop reads, kept on the registry's champion by one fetch thread."""

    def __init__(self, config: AgentConfig, robot_id: str, session: Any, timeline: Timeline, stop_event: threading.Event,
                 refiner_loader: Callable[[bytes], Any] | None = None):
        self.config = config
        self.robot_id = robot_id
        self.session = session
        self.timeline = timeline
        self.stop_event = stop_event
        self._custom_loader = refiner_loader  # a test's stand-in: gets the adapter bytes only
        self.cache = AdapterCache(Path(config.cache_dir) / robot_id)
        self.trust = trust_from_credentials(config.credentials, robot_id)
        self.slot = AdapterSlot()
        self.job_done = threading.Event()  # our onboarding job ended without moving the champion
        self._lock = threading.Lock()  # the fields below: the fetch thread, Zenoh's and the frame loop's
        self._job_id: int | None = None  # set after onboarding, to follow its status
        self._baseline_version: int | None = None  # the adapter version when the job was followed
        self._fetch_errors: deque[str] = deque(maxlen=MAX_FETCH_ERRORS)
        self._fetch_error_count = 0
        self._fetch_q: queue.Queue = queue.Queue()
        # The fetch thread's own: the adapter it offered last and the one before it, kept loaded
        # so that a rollback to it swaps back at the next frame without loading it again.
        self._offered_last: Installed | None = None
        self._previous: Installed | None = None
        self._entities: list[Any] = []
        self._thread: threading.Thread | None = None

    @property
    def fetch_errors(self) -> list[str]:
        """Why the last fetches failed or adapters were refused, oldest first (a copy)."""
        with self._lock:
            return list(self._fetch_errors)

    @property
    def fetch_error_count(self) -> int:
        """Every fetch failure and refusal since the start (``fetch_errors`` keeps the last ones)."""
        with self._lock:
            return self._fetch_error_count

    @property
    def job_id(self) -> int | None:
        with self._lock:
            return self._job_id

    def _fetch_failed(self, reason: str) -> None:
        with self._lock:
            self._fetch_errors.append(reason)
            self._fetch_error_count += 1

    def load_refiner(self, data: bytes, onnx: bytes | None = None) -> Any:
        """The refiner of adapter ``data`` with its ONNX ``onnx`` (already checked against its
        signed digest, ``_check``)."""
        if self._custom_loader is not None:
            return self._custom_loader(data)
        if self.config.refiner != "torch":  # onnxruntime: this process never imports torch
            refiner = agent_onnx_refiner(data, onnx, self.config)
            if refiner is not None:  # None: "auto" without onnxruntime or an ONNX, or its load failed (logged)
                return refiner
        # torch is imported only once there is an adapter: a robot on the TaskNet baseline
        # stays small (see benchmarks/bench_fleet_throughput.py for its RSS). Its thread count
        # is the entry point's (fleet/cli/agent.py sets OMP_NUM_THREADS before that import).
        refiner = default_refiner_loader(data, self.config.nms_iou, self.config.precision)
        log.info("adapter loaded: BFNet in %s, %s convolutions prepacked", getattr(refiner, "precision", "?"),
                 getattr(refiner, "packed_layers", "?"))
        return refiner

    def _check(self, adapter: CachedAdapter, listed: bool, digest: bool = True) -> None:
        """Everything checked before ``adapter`` is loaded: its ONNX bytes against the digest
        the signature covers (a missing or edited ONNX file is dropped from the cache so that
        it is fetched again; ``digest`` False: for a refiner loaded already from checked bytes),
        then with credentials the signature and (``listed``) the registry's listing. Raises
        UntrustedAdapter."""
        onnx_sha = adapter.meta.get("onnx_sha256")
        if digest and self.config.refiner != "torch" and isinstance(onnx_sha, str):
            if adapter.onnx is None or hashlib.sha256(adapter.onnx).hexdigest() != onnx_sha:
                self.cache.drop_onnx(onnx_sha)
                raise UntrustedAdapter("onnx_digest", f"adapter v{adapter.version}: the ONNX is missing or does not "
                                                      f"match its signed sha256 {onnx_sha[:12]}")
        if self.trust is None:
            return
        signature = adapter.meta.get("signature")
        if listed:
            self.trust.check(self.session, adapter.version, adapter.sha256, signature, onnx_sha)
        else:
            self.trust.check_signature(adapter.version, adapter.sha256, signature, onnx_sha)

    # ------------------------------------------------------------------ lifecycle
    def load_cached(self) -> None:
        """Start on the cached adapter if it is the registry's champion, or if the champion
        cannot be resolved (no orchestrator answers): the robot works while the cloud is away."""
        cached = self.cache.load()
        if cached is None:
            return
        why, champion = "champion", None
        try:
            champion = resolve(self.session, self.robot_id, "champion", timeout_s=self.config.champion_resolve_s, retries=1,
                               cancel=self.stop_event)
        except AdapterFetchError as e:  # unreachable, or no champion: the cache is all there is
            why = f"champion unresolved ({e.code})"
        if champion is not None and champion != (cached.version, cached.sha256):
            self.timeline.record("cached_adapter_stale", version=cached.version, champion=champion[0])
            log.info("agent %s: cached adapter v%s is not the champion (v%s): not loaded", self.robot_id, cached.version,
                     champion[0], extra={"event": "cached_adapter_stale", "version": cached.version})
            return
        try:
            self._check(cached, listed=False)  # re-verified at every start (adapter_trust.py)
            self._offered_last = Installed(cached.version, cached.sha256, self.load_refiner(cached.data, cached.onnx),
                                           cached.meta.get("onnx_sha256"))
            self.slot.offer(self._offered_last)
            self.timeline.record("cached_adapter", version=cached.version, why=why)
            log.info("agent %s: loaded cached adapter v%s (%s)", self.robot_id, cached.version, why,
                     extra={"event": "cached_adapter", "version": cached.version})
        except UntrustedAdapter as e:
            self._fetch_failed(f"cached adapter refused: {e}")
            self.timeline.record("adapter_refused", ref="cache", reason=e.code)
            log.warning("cached adapter refused: %s", e)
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
            ann = wire.decode(sample.payload.to_bytes(), (wire.ChampionAnnouncement, wire.AliasMoved))
        except wire.WireError as e:
            log.warning("bad champion announcement: %s", e)
            return
        alias = getattr(ann, "alias", "champion")
        self.timeline.record("champion_announced" if alias == "champion" else "alias_announced", version=ann.version,
                             **({} if isinstance(ann, wire.ChampionAnnouncement) else {"alias": alias, "action": ann.action}))
        if ann.robot_id == self.robot_id and alias == "champion":
            self._fetch_q.put(("champion", ann.version))

    def follow_job(self, job_id: int) -> None:
        """Wait (in ``run``) for this onboarding job: for an adapter other than the current one,
        or for the job to end without a new champion."""
        with self._lock:
            self._baseline_version = self.slot.version
            self._job_id = job_id

    def wait_over(self, current: Installed | None) -> bool:
        """Whether the frame loop, running ``current``, has waited enough: the followed job
        ended without a new champion, or ``current`` is not the adapter of its start."""
        if self.job_done.is_set():
            return True
        if current is None:
            return False
        with self._lock:
            base = self._baseline_version
        return base is None or current.version != base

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
            _ref, announced = item
            if announced is not None and announced == self.slot.version:
                continue  # announced what already runs (a worker's announcement and the alias move's)
            try:
                self._install_champion()
            except UntrustedAdapter as e:  # not signed for us by the fleet, revoked, or not in the registry
                self._fetch_failed(f"refused: {e}")
                self.timeline.record("adapter_refused", ref="champion", reason=e.code)
                log.warning("adapter refused: %s", e)
            except AdapterFetchError as e:
                if e.code != "not_found":  # no champion yet: the robot keeps what it runs
                    self._fetch_failed(str(e))
                    log.warning("adapter fetch failed: %s", e)
            except Exception as e:
                self._fetch_failed(f"{type(e).__name__}: {e}")
                log.warning("adapter load failed: %s", e)

    def _install_champion(self) -> None:
        """Resolve the champion; when it is not what runs, fetch it with its ONNX, check, load,
        cache and offer it. Raises AdapterFetchError / UntrustedAdapter / the loader's errors."""
        t = time.monotonic()
        head = fetch_head(self.session, self.robot_id, "champion", cancel=self.stop_event)  # one byte: who it is
        if head.version == self.slot.version:
            return
        kept = next((k for k in (self._previous, self._offered_last)
                     if k is not None and (k.version, k.sha256) == (head.version, head.sha256)), None)
        if kept is not None:  # loaded already (a rollback, or back again), from bytes checked then
            # the same trust checks as for a fetch, on what the registry says now, then the swap;
            # its bytes are fetched for the disk cache after it (_fetch_checked verifies them)
            meta = {"metrics": head.metrics or {}, "signature": head.signature, "onnx_sha256": kept.onnx_sha256}
            self._check(CachedAdapter(head.version, head.sha256, b"", meta), listed=True, digest=False)
            self._offer(kept, t, time.monotonic(), time.monotonic(), head.total_size, 0)
            if not self.cache.restore(head.version, head.sha256, meta):  # its files kept on disk, else fetched again
                self.cache.store(self._fetch_checked(head))
            return
        adapter = self._fetch_checked(head)
        fetched = time.monotonic()
        refiner = self.load_refiner(adapter.data, adapter.onnx)
        installed = Installed(adapter.version, adapter.sha256, refiner, adapter.meta.get("onnx_sha256"))
        offered = self._offer(installed, t, fetched, time.monotonic(), len(adapter.data), len(adapter.onnx or b""))
        # the last good adapter survives a restart; written after the offer, so the swap does not
        # wait for the disk (a crash in between leaves the one before, and a restart asks for the champion)
        self.cache.store(adapter)
        if offered:  # logged once cached: a process killed after this line restarts on this adapter
            log.info("agent %s: adapter v%s fetched and verified, cached (%.1f MiB, %.2fs to the swap)", self.robot_id,
                     adapter.version, len(adapter.data) / 2**20, time.monotonic() - t,
                     extra={"event": "adapter_ready", "version": adapter.version})

    def _offer(self, installed: Installed, t: float, fetched: float, loaded: float, size: int, onnx_size: int) -> bool:
        self._previous, self._offered_last = self._offered_last, installed
        offered = self.slot.offer(installed)
        if offered:
            self.timeline.record("adapter_ready", version=installed.version, fetch_s=round(fetched - t, 3),
                                 load_s=round(loaded - fetched, 3), bytes=size, onnx_bytes=onnx_size)
        return offered

    def _fetch_checked(self, head: Any) -> CachedAdapter:
        """Version ``head.version``'s adapter and ONNX, fetched at once (two queryables), and
        checked (``_check``). Raises AdapterFetchError / UntrustedAdapter."""
        with ThreadPoolExecutor(1, thread_name_prefix="onnx-fetch") as pool:
            # one try: the orchestrator that serves the adapter serves its ONNX too
            onnx_future = pool.submit(fetch_onnx, self.session, self.robot_id, head.version, chunk_size=FETCH_CHUNK,
                                      retries=1, cancel=self.stop_event, digest_only=self.config.refiner == "torch")
            adapter = fetch_adapter(self.session, self.robot_id, "champion", chunk_size=FETCH_CHUNK, cancel=self.stop_event,
                                    version=head.version)
            unreachable = None
            try:
                onnx = onnx_future.result()
            except AdapterFetchError as e:  # signed, the signature decides: it names the ONNX of a version that has one
                if e.code != "unreachable" or self.trust is None:
                    raise
                onnx, unreachable = None, e
        if adapter.sha256 != head.sha256:
            raise AdapterFetchError("conflict", f"adapter v{head.version} changed during the fetch")
        adapter.meta["onnx_sha256"] = None if onnx is None else onnx[0]
        adapter.onnx = None if onnx is None or not onnx[1] else onnx[1]
        try:
            self._check(adapter, listed=True)
        except UntrustedAdapter as e:
            if unreachable is None:
                raise
            raise UntrustedAdapter(e.code, f"{e.message} (its ONNX could not be fetched: {unreachable})") from None
        return adapter
