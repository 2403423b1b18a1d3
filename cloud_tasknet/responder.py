"""The TaskNet responder: a Zenoh queryable that answers ProposalsRequest frames with the
model's k most confident raw proposals (`fleet tasknet serve`, `python -m cloud_tasknet`).

Data flow::

    zenoh callback thread      fair queue            `workers` dispatcher threads
    query -> read payload ---> one queue per caller -> take what is queued (up to max_batch, the
             caller over its      round-robin          callers in turn), and under concurrency wait
             share, or queue                           batch_window_ms for more
             full? reply busy                          validate each (errors answered now)
                                                       decode and run at most max_batch_pixels per
                                                       batched model.propose_topk(images, k_max)
                                                       reply each query with its own top-k

Why this shape (docs/zenoh.md):
- Callbacks of one queryable run one at a time (#one-callback-at-a-time), so the callback only enqueues;
  computing happens in a pool of dispatcher threads (torch releases the GIL).
- A full queue must not stall the connection (#full-queue-stalls): overload is answered at once with an
  ErrorReply ``busy`` so the client can retry another responder.
- One key per responder plus a liveliness token (#one-key-per-responder): clients choose and retry. The
  token is declared only once the queryable and the workers are ready (#declarations-propagate).
- Micro-batching: concurrent queries that arrive within a few ms share one model call, which
  raises aggregate throughput (benchmarks/bench_responder_throughput.py).
- Fair share per caller (cloud_tasknet/admission.py): the caller is the id in the query's key,
  which the router's access control binds to the caller's certificate when secured
  (perception_common/transport/keys.py: ``tasknet_caller``). A flooding caller gets ``busy``
  beyond its share; the others keep being served by the next batch, in a model call of their
  own before the flood's requests in it (``model_calls``). Memory stays bounded: the
  waiting requests by count and bytes, the decoded images by ``max_batch_pixels``, and the heap's
  free pages go back to the OS once the whole queue is idle after a large intake (not while a
  flood's batch is under way on another dispatcher).

Errors always travel as a wire ``ErrorReply`` in ``query.reply_err``; a successful answer is a
``ProposalsReply`` in ``query.reply``. Nothing a client sends can stop the responder.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from cloud_tasknet.admission import CLOSED, CallerShare, FairQueue, FloodLog
from cloud_tasknet.inference import ProposalModel
from perception_common.config import add_config_flags, check_types, config_from_args, require, require_valid, setting
from perception_common.images import ImageError, ImageLimits, check_image, decode_image
from perception_common.lifecycle import Service
from perception_common.runtime import metrics
from perception_common.runtime.malloc import release_free_memory, tune_malloc
from perception_common.runtime.service_cli import add_service_flags, service_runtime
from perception_common.runtime.signals import stop_on_signals
from perception_common.transport import keys, wire
from perception_common.transport.zenoh_config import open_client
from perception_common.upload_caps import DEFAULT_MAX_IMAGE_BYTES, DEFAULT_MAX_IMAGE_PIXELS
from perception_common.weights_path import resolve_weights

__all__ = ["ResponderConfig", "ProposalModelLike", "MIN_IMAGE_SIDE", "ANONYMOUS", "TRIM_AFTER_BYTES", "TRIM_IDLE_S", "RESPONDER_ARENAS", "ResponderStats", "Responder", "model_calls",
           "load_model", "serve", "register_serve", "main"]

log = logging.getLogger("cloud_tasknet.responder")


@dataclass
class ResponderConfig:
    """Settings of one responder: every field is a flag of `fleet tasknet serve` and a key of its
    ``--config`` file (perception_common/config.py); checked when built."""

    responder_id: str = setting("tasknet-0", "responder id in the key space (A-Z a-z 0-9 _ -)")
    router: str | None = setting(None, "Zenoh router endpoint(s), comma-separated: failover order; none = $FLEET_ROUTER or tcp/127.0.0.1:7447",
                                  repeatable=True)
    weights: str = setting("weights/tasknet_general.safetensors", "TaskNet safetensors ('random:SEED' = untrained, for benchmarks)")
    workers: int = setting(2, "dispatcher threads, each running its own batched model calls")
    max_batch: int = setting(8, "most requests in one model call (1 = no micro-batching)")
    batch_window_ms: float = setting(2.0, "wait to fill a batch, used only while requests arrive concurrently")
    max_k: int = setting(1000, "k above this gets bad_k")
    # the orchestrator's per-image caps are the same defaults (perception_common/upload_caps.py): a worker
    # sends each uploaded file as it is, so an accepted upload is never refused here
    max_image_bytes: int = setting(DEFAULT_MAX_IMAGE_BYTES, "encoded image bytes above this get too_large")
    max_image_pixels: int = setting(DEFAULT_MAX_IMAGE_PIXELS, "images whose header announces more get bad_image, before decoding (perception_common.images)")
    queue_size: int = setting(64, "waiting requests above this get busy")
    max_queued_bytes: int = setting(64 * 1024 * 1024, "encoded bytes waiting above this get busy")
    caller_share: float = setting(0.25, "most of queue_size and max_queued_bytes one caller may hold; over it that caller gets busy, the others keep the rest")
    max_batch_pixels: int = setting(4 * 1024 * 1024, "decoded pixels in one model call at most (a larger image is a call of its own)")
    busy_retry_after_s: float = setting(0.5, "retry-after told with a queue-full busy (the client skips this responder that long)")
    max_queue_wait_ms: float = setting(10_000.0, "a request queued longer gets busy (its client has given up)")
    torch_threads: int | None = setting(None, "torch.set_num_threads; none leaves torch's default")
    connect_timeout_ms: int = setting(10_000, "how long to wait for the router at start")
    credentials: str = setting("", 'identity folder (fleet credentials issue responder ID): mutual TLS; "" = plain TCP (tests only)')

    def __post_init__(self) -> None:
        check_types(self)
        require_valid(self, "responder_id", lambda v: keys.check_id(v, "responder id"))
        for name in ("workers", "max_batch", "max_k", "max_image_bytes", "max_image_pixels", "queue_size",
                     "max_queued_bytes", "max_batch_pixels"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")
        for name in ("batch_window_ms", "busy_retry_after_s", "connect_timeout_ms"):
            require(self, name, getattr(self, name) >= 0, "must be >= 0")
        require(self, "max_queue_wait_ms", self.max_queue_wait_ms > 0, "must be > 0")
        require(self, "caller_share", 0 < self.caller_share <= 1, "must lie in (0, 1]")
        require(self, "torch_threads", self.torch_threads is None or self.torch_threads >= 1, "must be >= 1 or none")


class ProposalModelLike(Protocol):
    model_id: str
    model_version: str

    def propose(self, images: list[np.ndarray]) -> list[np.ndarray]: ...


class _BadInput(wire.CodedError):
    """A request the responder refuses (bad frame, k, image or size); answered, never raised."""


@dataclass
class _Job:
    query: Any
    payload: bytes
    received: float
    caller: str = ""
    request: wire.ProposalsRequest | None = None
    pixels: int = 0  # as the image's header announces them
    image: np.ndarray | None = None


MIN_IMAGE_SIDE = 8  # the TaskNet's own minimum (cloud_tasknet.inference.check_image)
ANONYMOUS = "(anonymous)"  # the one share of the queries whose key names no caller (plain mode only)
TRIM_AFTER_BYTES = 32 * 1024 * 1024  # requests and decoded images handled since the last malloc_trim
TRIM_IDLE_S = 0.25  # the queue idle this long, a dispatcher trims (a robot at 2 fps leaves gaps of ~0.4 s)
RESPONDER_ARENAS = 1  # one malloc arena, so that malloc_trim can return what a flood left (perception_common/runtime/malloc.py)


class ResponderStats:
    """Counters of one responder (read them for health and benchmarks)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.served = 0
        self.errors: dict[str, int] = {}
        self.batches = 0
        self.batched_requests = 0
        self.refused: dict[str, int] = {}  # busy by admission, per reason (cloud_tasknet/admission.py)

    def count_error(self, code: str) -> None:
        metrics.ERROR_REPLIES.labels("proposals", code).inc()
        with self._lock:
            self.errors[code] = self.errors.get(code, 0) + 1

    def count_refusal(self, reason: str) -> None:
        with self._lock:
            self.refused[reason] = self.refused.get(reason, 0) + 1

    def count_batch(self, size: int) -> None:
        with self._lock:
            self.batches += 1
            self.batched_requests += size
            self.served += size

    @property
    def mean_batch(self) -> float:
        return self.batched_requests / self.batches if self.batches else 0.0

    def as_dict(self) -> dict:
        with self._lock:
            return {"served": self.served, "errors": dict(self.errors), "batches": self.batches, "mean_batch": self.mean_batch,
                    "refused": dict(self.refused)}


class Responder(Service):
    """Serves one model on ``keys.tasknet_proposals(config.responder_id)`` over an open session.

    ``start()`` declares the queryable, starts the dispatchers, then the liveliness token;
    ``stop()`` withdraws the token, stops accepting, answers what is still queued with
    ``busy`` and joins the threads. The session stays the caller's to close."""

    def __init__(self, session: Any, model: ProposalModelLike, config: ResponderConfig) -> None:
        self.session = session
        self.model = model
        self.config = config
        self.key = keys.tasknet_proposals(config.responder_id)
        self.stats = ResponderStats()
        share = config.caller_share
        self._queue = FairQueue(CallerShare(config.queue_size, config.max_queued_bytes, max(1, int(config.queue_size * share)),
                                            max(1, int(config.max_queued_bytes * share)), max(1, math.ceil(config.workers * share))))
        self._floods = FloodLog(log, f"responder {config.responder_id}")
        self._batch_share = max(1, math.ceil(config.max_batch * share))  # one caller's most in one batch
        self._handled_lock = threading.Lock()
        self._handled_bytes = 0  # since the last malloc_trim
        self._threads: list[threading.Thread] = []
        self._queryable = None
        self._token = None
        self._accepting = False
        self._last_batch = 1  # size of the latest batch formed (drives the batching window)

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> Responder:
        import zenoh

        self._accepting = True
        for i in range(self.config.workers):
            t = threading.Thread(target=self._dispatch_loop, name=f"tasknet-dispatch-{i}", daemon=True)
            t.start()
            self._threads.append(t)
        self._queryable = self.session.declare_queryable(keys.tasknet_proposals_queryable(self.config.responder_id),
                                                         zenoh.handlers.Callback(self._on_query), complete=True)
        self._token = self.session.liveliness().declare_token(keys.tasknet_presence(self.config.responder_id))
        metrics.watch_queue("tasknet_requests", self._queue.qsize, self._queue.queued_bytes)
        log.info("responder %s ready on %s (%d workers, batch <= %d)", self.config.responder_id, self.key, self.config.workers, self.config.max_batch)
        return self

    def stop(self) -> None:
        self._accepting = False
        for entity in (self._token, self._queryable):
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception as e:  # the session may already be closed
                    log.debug("undeclare failed: %s", e)
        self._token = self._queryable = None
        # What is still queued gets a clear answer now (not a timeout); a callback racing the
        # undeclare is refused by the closed queue; the batches being computed finish and are answered.
        for job in self._queue.close():
            self._reply_error(job, "busy", "responder shutting down; try another responder")
        for t in self._threads:
            t.join(timeout=30)
        self._threads.clear()

    # -- zenoh side ------------------------------------------------------------------------
    def _on_query(self, query: Any) -> None:
        """Runs on Zenoh's callback thread: enqueue only, never compute (docs/zenoh.md#one-callback-at-a-time)."""
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            job = _Job(query, payload, time.perf_counter(), keys.tasknet_caller(str(query.key_expr)) or ANONYMOUS)
            if not self._accepting:
                self._reply_error(job, "busy", "responder shutting down; try another responder")
                return
            if len(payload) > _max_frame_bytes(self.config):  # refused before it takes any room
                self._reply_error(job, "too_large", f"request of {len(payload)} bytes exceeds this responder's cap of "
                                                    f"{self.config.max_image_bytes} image bytes")
                return
            refused = self._queue.offer(job.caller, job, len(payload))
            if refused == "closed":
                self._reply_error(job, "busy", "responder shutting down; try another responder")
            elif refused is not None:
                self._refuse(job, refused)
        except Exception:  # never let one query break the callback thread
            log.exception("query intake failed")

    def _refuse(self, job: _Job, reason: str) -> None:
        """Busy with retry-after for a caller over its share, or for a full queue; counted and logged (rate-limited)."""
        s = self._queue.share
        if reason == "caller_requests":
            why = f"caller {job.caller} has its share of {s.caller_requests} requests waiting"
        elif reason == "caller_bytes":
            why = f"caller {job.caller} has its share of {s.caller_bytes} bytes waiting"
        else:  # queue_full, queue_bytes
            why = f"queue full ({self._queue.qsize()} requests, {self._queue.queued_bytes()} bytes waiting)"
        self.stats.count_refusal(reason)
        self._floods.refused(job.caller, reason, why)
        self._reply_error(job, "busy", f"responder {self.config.responder_id}: {why}", retry_after_s=self.config.busy_retry_after_s)

    def _reply_error(self, job: _Job, code: str, message: str, retry_after_s: float | None = None) -> None:
        self.stats.count_error(code)
        # a refused frame's id too, when its header can still be read (docs/wire-format.md, section 8)
        request_id = job.request.request_id if job.request is not None else wire.readable_request_id(job.payload)
        try:
            job.query.reply_err(wire.encode(wire.CodedError(code, message, retry_after_s=retry_after_s).to_reply(request_id)))
        except Exception as e:
            log.warning("could not send error reply: %s", e)
        finally:
            _drop(job.query)

    # -- dispatchers -----------------------------------------------------------------------
    def _dispatch_loop(self) -> None:
        while True:
            callers: set[str] = set()
            first = self._queue.take(callers, timeout=TRIM_IDLE_S)
            if first is None:  # nothing for a while: the moment to give memory back, not mid-flood
                self._trim_if_due()
                first = self._queue.take(callers)
            if first is CLOSED:
                return
            batch = [first]
            stop_after = self._fill_batch(batch, callers)
            try:
                self._serve_batch(batch)
            except Exception as e:  # a bug or model failure: answer, keep serving
                log.exception("batch of %d failed", len(batch))
                for job in batch:
                    if job.query is not None:
                        self._reply_error(job, "internal", f"{type(e).__name__}: {e}")
            self._queue.finished(callers)
            self._count_handled(batch)
            del batch, first
            if stop_after:
                return

    def _count_handled(self, batch: list[_Job]) -> None:
        n = sum(len(job.payload) + job.pixels * 3 for job in batch)
        with self._handled_lock:
            self._handled_bytes += n

    def _trim_if_due(self) -> None:
        """After a large intake, once the queue has been idle a while, hand the heap's free pages
        back to the OS: the entry point keeps freed memory in the process (tune_malloc), so
        without this a flood of large images would leave the responder at its peak RSS. (A trim
        holds the allocator while it runs: never during a flood.)"""
        with self._handled_lock:
            if self._handled_bytes < TRIM_AFTER_BYTES:
                return
            # idle here is not idle everywhere: during a flood the other dispatchers hold its
            # batches (its share of them) and this one waits; a trim then held the allocator
            # while another robot's request was due (benchmarks/bench_responder_flood.py)
            if not self._queue.idle():
                return
            self._handled_bytes = 0
        release_free_memory()

    def _fill_batch(self, batch: list, callers: set[str]) -> bool:
        """Drain up to max_batch - 1 more jobs. True if a stop sentinel was met (the dispatcher
        finishes this batch, then exits).

        Jobs already queued are always taken, the callers in turn, each caller at most its
        share of the batch (a flood's batches stay small, so another robot's request waits
        little for the one under way). Waiting up to batch_window_ms for more happens
        only when the previous batch held several requests (evidence of concurrent clients):
        a lone client pays no batching delay, concurrent ones fill batches."""
        window = self.config.batch_window_ms / 1000.0 if self._last_batch > 1 else 0.0
        deadline = time.perf_counter() + window
        per_caller: dict[str, int] = {batch[0].caller: 1}
        full: set[str] = set() if self._batch_share > 1 else {batch[0].caller}
        while len(batch) < self.config.max_batch:
            remaining = deadline - time.perf_counter()
            job = self._queue.take(callers, timeout=max(0.0, remaining), skip=full)
            if job is None:
                break
            if job is CLOSED:
                self._last_batch = len(batch)
                return True
            batch.append(job)
            per_caller[job.caller] = n = per_caller.get(job.caller, 0) + 1
            if n >= self._batch_share:
                full.add(job.caller)
        self._last_batch = len(batch)
        return False

    def _serve_batch(self, batch: list[_Job]) -> None:
        """Validate the batch's requests, then decode and run them in model calls of at most
        max_batch_pixels (a larger image alone), each call's images freed once answered."""
        fresh: list[_Job] = []
        now = time.perf_counter()
        for job in batch:
            if (now - job.received) * 1000.0 > self.config.max_queue_wait_ms:
                self._reply_error(job, "busy", f"request waited over {self.config.max_queue_wait_ms:.0f} ms in the queue")
                job.query = None
            else:
                fresh.append(job)
        for call in model_calls(self._passing(fresh, _parse), self._queue.callers(), self.config.max_batch_pixels):
            self._decode_and_run(call)

    def _passing(self, jobs: list[_Job], check: Callable[[_Job, ResponderConfig], None]) -> list[_Job]:
        """The ``jobs`` that ``check`` passes; each one it refuses (_BadInput) is answered with its error."""
        passed: list[_Job] = []
        for job in jobs:
            try:
                check(job, self.config)
                passed.append(job)
            except _BadInput as e:
                self._reply_error(job, e.code, str(e))
                job.query = None
        return passed

    def _decode_and_run(self, jobs: list[_Job]) -> None:
        try:
            self._run_ready(self._passing(jobs, _decode))
        finally:
            for job in jobs:
                job.image = None

    def _run_ready(self, ready: list[_Job]) -> None:
        if not ready:
            return
        t0 = time.perf_counter()
        try:
            outputs = self._run_model(ready)
        except Exception as e:
            if len(ready) == 1:
                log.exception("request failed")
                self._reply_error(ready[0], "internal", f"{type(e).__name__}: {e}")
                ready[0].query = None
                return
            # One bad input must not fail its batch-mates: answer each on its own.
            log.warning("batch of %d failed (%s); retrying one by one", len(ready), e)
            for job in ready:
                try:
                    t1 = time.perf_counter()
                    self._serve_batch_outputs([job], self._run_model([job]), t1)
                except Exception as e1:
                    log.exception("request failed")
                    self._reply_error(job, "internal", f"{type(e1).__name__}: {e1}")
                    job.query = None
            return
        self._serve_batch_outputs(ready, outputs, t0)

    def _run_model(self, ready: list[_Job]) -> list[np.ndarray]:
        k_max = max(job.request.k for job in ready)  # type: ignore[union-attr]
        images = [job.image for job in ready]
        if hasattr(self.model, "propose_topk"):
            outputs = self.model.propose_topk(images, k_max)
        else:
            outputs = [p[:k_max] for p in self.model.propose(images)]
        if len(outputs) != len(ready):
            raise RuntimeError(f"model returned {len(outputs)} outputs for {len(ready)} images")
        return outputs

    def _serve_batch_outputs(self, ready: list[_Job], outputs: list[np.ndarray], t0: float) -> None:
        inference_ms = (time.perf_counter() - t0) * 1000.0
        self.stats.count_batch(len(ready))
        for job, props in zip(ready, outputs):
            req = job.request
            assert req is not None and job.image is not None
            props = np.ascontiguousarray(np.asarray(props, dtype=np.float32)[: req.k])
            h, w = job.image.shape[:2]
            reply = wire.ProposalsReply(
                proposals=props.reshape(-1, 7),
                request_id=req.request_id,
                model_id=str(self.model.model_id),
                model_version=str(self.model.model_version),
                image_width=int(w),
                image_height=int(h),
                inference_ms=inference_ms,
                responder_id=self.config.responder_id,
                batch_size=len(ready),
                server_ms=(time.perf_counter() - job.received) * 1000.0,
            )
            metrics.REQUEST_SECONDS.labels("proposals").observe(reply.server_ms / 1000.0)
            try:
                # the query's own key: the caller's under this responder (or the bare one)
                job.query.reply(job.query.key_expr, wire.encode(reply))
            except Exception as e:
                log.warning("reply to %s failed: %s", req.request_id, e)
            finally:
                _drop(job.query)
                job.query = None


def model_calls(jobs: list, waiting: dict[str, int], max_pixels: int) -> list[list]:
    """A batch's model calls, in order: first the requests of light callers (one request in
    this batch and none ``waiting``: a robot asking once per frame), then the others' (a
    flood, a worker's job), never both in one call, each call within ``max_pixels`` (a larger
    image alone). A light request that joined a flood's batch so waits for one small call, not
    for the flood's images (a frame deadline missed under a flood, benchmarks/bench_responder_flood.py)."""
    counts: dict[str, int] = {}
    for job in jobs:
        counts[job.caller] = counts.get(job.caller, 0) + 1
    light = [counts[j.caller] == 1 and not waiting.get(j.caller) for j in jobs]
    calls: list[list] = []
    for group in ([j for j, x in zip(jobs, light) if x], [j for j, x in zip(jobs, light) if not x]):
        call: list = []
        for job in group:
            if call and sum(j.pixels for j in call) + job.pixels > max_pixels:
                calls.append(call)
                call = []
            call.append(job)
        if call:
            calls.append(call)
    return calls


def _parse(job: _Job, cfg: ResponderConfig) -> None:
    """Frame -> validated request and the pixels its image's header announces (nothing
    decoded yet), or _BadInput with a clear message."""
    if len(job.payload) > _max_frame_bytes(cfg):
        raise _BadInput("too_large", f"request of {len(job.payload)} bytes exceeds this responder's cap of {cfg.max_image_bytes} image bytes")
    try:
        req = wire.decode(job.payload, expect=wire.ProposalsRequest)
    except wire.WireError as e:
        raise _BadInput(e.code, f"bad request frame: {e}") from None
    job.request = req
    if not 1 <= req.k <= cfg.max_k:
        raise _BadInput("bad_k", f"k must be in [1, {cfg.max_k}], got {req.k}")
    if len(req.image) > cfg.max_image_bytes:
        raise _BadInput("too_large", f"image of {len(req.image)} bytes exceeds this responder's cap of {cfg.max_image_bytes}")
    try:
        _fmt, width, height = check_image(req.image, ImageLimits(cfg.max_image_bytes, cfg.max_image_pixels))
    except ImageError as e:
        raise _BadInput(e.code, f"request image: {e}") from None
    if min(width, height) < MIN_IMAGE_SIDE:
        raise _BadInput("bad_image", f"image of {width}x{height} pixels is smaller than {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE}")
    job.pixels = width * height


def _decode(job: _Job, cfg: ResponderConfig) -> None:
    """The request's image, decoded, or _BadInput with a clear message."""
    assert job.request is not None
    # The one safe decoder: byte cap, format and pixel cap from the header before decoding.
    try:
        image = decode_image(job.request.image, ImageLimits(cfg.max_image_bytes, cfg.max_image_pixels))
    except ImageError as e:
        raise _BadInput(e.code, f"request image: {e}") from None
    job.image = image


def _max_frame_bytes(cfg: ResponderConfig) -> int:
    return cfg.max_image_bytes + wire.MAX_HEADER_BYTES + 16


def _drop(query: Any) -> None:
    try:
        query.drop()
    except Exception:
        pass


# --------------------------------------------------------------------------------------------
# Process entry points
# --------------------------------------------------------------------------------------------
def load_model(weights: str) -> ProposalModelLike:
    """The TaskNet to serve. ``weights`` is a safetensors path, or ``random:<seed>`` for a
    randomly initialised model (benchmarks and tests only: its proposals are meaningless)."""
    if weights.startswith("random"):
        import torch

        from cloud_tasknet.model import TaskNet

        seed = int(weights.split(":", 1)[1]) if ":" in weights else 0
        with torch.random.fork_rng(devices=[]):  # the seed is this model's, not the process's
            torch.manual_seed(seed)
            net = TaskNet()
        return ProposalModel(net, model_id="tasknet-random-init", model_version=f"seed-{seed}")
    return ProposalModel.from_weights(weights)


def serve(config: ResponderConfig, stop: threading.Event | None = None, model: ProposalModelLike | None = None) -> int:
    """Run a responder until ``stop`` is set or SIGINT/SIGTERM (main thread only). Exit code."""
    stop = stop or threading.Event()

    tune_malloc(arenas=RESPONDER_ARENAS)
    if config.torch_threads:
        import torch

        torch.set_num_threads(int(config.torch_threads))
    with stop_on_signals(stop):
        # Connect first: no router fails in milliseconds, before paying for the model.
        with open_client(config.router, config.connect_timeout_ms, config.credentials or None) as session:
            if model is None:
                model = load_model(config.weights)
            with Responder(session, model, config) as responder:
                log.info("tasknet responder %s serving %s %s on %s", config.responder_id, model.model_id, model.model_version,
                         responder.key, extra={"event": "ready", "key": responder.key})
                while not stop.wait(0.5):
                    pass
                log.info("tasknet responder %s stopping: %s", config.responder_id, responder.stats.as_dict(),
                         extra={"event": "stopping", "stats": responder.stats.as_dict()})
    return 0


def register_serve(parser: argparse.ArgumentParser) -> None:
    """Arguments of `fleet tasknet serve` (also `python -m cloud_tasknet`): every ResponderConfig
    field, and the service flags."""
    add_config_flags(parser, ResponderConfig)
    add_service_flags(parser)
    parser.set_defaults(func=_serve_command)


def _serve_command(args: argparse.Namespace) -> int:
    tune_malloc(arenas=RESPONDER_ARENAS)  # before the service's first thread (serve() repeats it)
    try:
        config = config_from_args(ResponderConfig, args)
    except (OSError, ValueError) as e:  # ConfigError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not config.weights.startswith("random") and not resolve_weights(config.weights).is_file():
        print(f"error: TaskNet weights not found: {config.weights} (train them with `fleet tasknet train`)", file=sys.stderr)
        return 3
    try:
        with service_runtime(args, "tasknet", config.responder_id):
            return serve(config)
    except Exception as e:  # e.g. no router: ZError "Unable to connect"
        print(f"error: responder failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cloud_tasknet", description="Serve TaskNet proposals over Zenoh.")
    register_serve(parser)
    args = parser.parse_args(argv)
    return args.func(args)
