"""The services' Prometheus metrics (prometheus-client) and the HTTP endpoint that serves them.

One process is one service, so the metrics carry no service label: the scrape target says
which service it is. Families (every service fills those that concern it):

| metric | kind | labels | filled by |
|---|---|---|---|
| fleet_wire_frames_total | counter | direction (encoded, decoded), message | every wire frame (perception_common/transport/wire/) once the endpoint runs |
| fleet_wire_bytes_total | counter | direction | the same frames' bytes |
| fleet_wire_errors_total | counter | code | frames that failed to decode |
| fleet_request_seconds | histogram | operation | responder (proposals), orchestrator (onboard, jobs, adapter_fetch, adapter_versions), agent (frame) |
| fleet_error_replies_total | counter | operation, code | error replies sent (responder: proposals; orchestrator: onboard, jobs, adapter_fetch), TaskNet failures seen (agent: proposals) |
| fleet_queue_depth | gauge | queue | responder (tasknet_requests), orchestrator (open_uploads; queued_jobs among the 200 newest jobs) |
| fleet_queued_bytes | gauge | queue | responder (tasknet_requests): encoded bytes waiting |
| fleet_admission_refusals_total | counter | operation, reason | responder (proposals): requests refused busy by its per-caller share or its bounds (cloud_tasknet/admission.py) |
| fleet_frames_total | counter | mode (adapted, tasknet, none) | agent: camera frames processed |
| fleet_jobs_total | counter | outcome (queued, succeeded, failed, requeued, lease_lost) | orchestrator (queued), workers |
| fleet_job_seconds | histogram | | workers: claim to completion |
| fleet_gate_outcomes_total | counter | outcome (champion, kept) | workers |
| fleet_recording_frames_total | counter | outcome (recorded, dropped, evicted) | agent: frames of its recording (robot_agent/recorder.py) |
| fleet_recording_bytes | gauge | | agent: bytes its recording holds on disk |
| fleet_drift_score | gauge | | agent: drift of the TaskNet's proposals from its onboarding pool (robot_agent/drift.py; NaN until known) |

plus prometheus-client's process metrics (CPU, RSS, open files). The endpoint binds to
127.0.0.1 unless told otherwise; port 0 means no endpoint.

Metrics cost nothing unless served: prometheus-client (about 9 MB of RSS in an agent, with the
HTTP and TLS modules it loads) is imported, and the families created, only when
``serve_metrics`` starts an endpoint; until then every family below hands out no-op children.
"""
from __future__ import annotations

import contextlib
import socket
import threading
from typing import Any
from wsgiref.simple_server import WSGIRequestHandler, make_server

__all__ = ["LATENCY_BUCKETS", "JOB_BUCKETS", "WIRE_FRAMES", "WIRE_BYTES", "WIRE_ERRORS", "REQUEST_SECONDS",
           "ERROR_REPLIES", "QUEUE_DEPTH", "QUEUED_BYTES", "ADMISSION_REFUSALS", "FRAMES", "JOBS", "JOB_SECONDS", "GATE_OUTCOMES",
           "RECORDING_FRAMES", "RECORDING_BYTES", "DRIFT_SCORE", "FAMILIES",
           "count_frame", "enable", "watch_queue", "MetricsEndpoint", "serve_metrics"]

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
JOB_BUCKETS = (1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0)


class _NoOp:
    """What a family hands out while metrics are not served."""

    def inc(self, amount: float = 1.0) -> None:
        pass

    def observe(self, value: float) -> None:
        pass

    def set(self, value: float) -> None:
        pass

    def set_function(self, fn: Any) -> None:
        pass

    def time(self) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext()


_NOOP = _NoOp()


class _Family:
    """A metric family that exists in prometheus-client only once ``enable()`` ran."""

    def __init__(self, kind: str, name: str, doc: str, labels: tuple[str, ...] = (), buckets: tuple | None = None) -> None:
        self.kind, self.name, self.doc, self.label_names, self.buckets = kind, name, doc, labels, buckets
        self.real: Any = None

    def create(self) -> None:
        import prometheus_client

        cls = {"counter": prometheus_client.Counter, "gauge": prometheus_client.Gauge,
               "histogram": prometheus_client.Histogram}[self.kind]
        extra = {"buckets": self.buckets} if self.buckets else {}
        self.real = cls(self.name, self.doc, list(self.label_names), **extra)

    def labels(self, *values: str) -> Any:
        return _NOOP if self.real is None else self.real.labels(*values)

    def _target(self) -> Any:
        return _NOOP if self.real is None else self.real

    def inc(self, amount: float = 1.0) -> None:
        self._target().inc(amount)

    def observe(self, value: float) -> None:
        self._target().observe(value)

    def time(self) -> contextlib.AbstractContextManager:
        return self._target().time()

    def set_function(self, fn: Any) -> None:
        """An unlabelled gauge reads ``fn()`` at every scrape."""
        self._target().set_function(fn)


WIRE_FRAMES = _Family("counter", "fleet_wire_frames_total", "Wire frames encoded or decoded", ("direction", "message"))
WIRE_BYTES = _Family("counter", "fleet_wire_bytes_total", "Bytes of the wire frames encoded or decoded", ("direction",))
WIRE_ERRORS = _Family("counter", "fleet_wire_errors_total", "Frames that failed to decode, by error code", ("code",))
REQUEST_SECONDS = _Family("histogram", "fleet_request_seconds", "Time to answer a request or process a frame",
                          ("operation",), LATENCY_BUCKETS)
ERROR_REPLIES = _Family("counter", "fleet_error_replies_total", "Error replies sent, or TaskNet failures seen by an agent",
                        ("operation", "code"))
QUEUE_DEPTH = _Family("gauge", "fleet_queue_depth", "Items waiting in a service's queue", ("queue",))
QUEUED_BYTES = _Family("gauge", "fleet_queued_bytes", "Encoded bytes waiting in a service's queue", ("queue",))
ADMISSION_REFUSALS = _Family("counter", "fleet_admission_refusals_total",
                             "Requests refused busy by a caller's share or the queue's bounds", ("operation", "reason"))
FRAMES = _Family("counter", "fleet_frames_total", "Camera frames processed by an agent, by detection mode", ("mode",))
JOBS = _Family("counter", "fleet_jobs_total", "Adaptation jobs by outcome", ("outcome",))
JOB_SECONDS = _Family("histogram", "fleet_job_seconds", "Adaptation job duration, claim to completion", (), JOB_BUCKETS)
GATE_OUTCOMES = _Family("counter", "fleet_gate_outcomes_total", "Gate decisions on new adapter versions", ("outcome",))
RECORDING_FRAMES = _Family("counter", "fleet_recording_frames_total",
                           "Frames of an agent's recording: recorded, dropped (writer busy), evicted (caps)", ("outcome",))
RECORDING_BYTES = _Family("gauge", "fleet_recording_bytes", "Bytes an agent's recording holds on disk")
DRIFT_SCORE = _Family("gauge", "fleet_drift_score",
                      "Drift of an agent's TaskNet proposals from its onboarding pool (largest PSI; NaN until known)")
FAMILIES = (WIRE_FRAMES, WIRE_BYTES, WIRE_ERRORS, REQUEST_SECONDS, ERROR_REPLIES, QUEUE_DEPTH, QUEUED_BYTES,
            ADMISSION_REFUSALS, FRAMES, JOBS, JOB_SECONDS, GATE_OUTCOMES, RECORDING_FRAMES, RECORDING_BYTES, DRIFT_SCORE)

_lock = threading.Lock()


def count_frame(direction: str, message: str, size: int, error_code: str | None) -> None:
    """The wire module's frame observer (perception_common/transport/wire/framing.py: FRAME_OBSERVERS)."""
    if error_code is not None:
        WIRE_ERRORS.labels(error_code).inc()
        return
    WIRE_FRAMES.labels(direction, message).inc()
    WIRE_BYTES.labels(direction).inc(size)


def enable() -> None:
    """Create the families in prometheus-client's default registry and count every wire frame
    this process encodes or decodes (idempotent)."""
    from perception_common.transport import wire

    with _lock:
        for family in FAMILIES:
            if family.real is None:
                family.create()
        if count_frame not in wire.FRAME_OBSERVERS:
            wire.FRAME_OBSERVERS.append(count_frame)


def watch_queue(queue: str, size_fn: Any, bytes_fn: Any = None) -> None:
    """``fleet_queue_depth{queue}`` reads ``size_fn()`` at every scrape (once metrics are served),
    and ``fleet_queued_bytes{queue}`` ``bytes_fn()`` when given."""
    QUEUE_DEPTH.labels(queue).set_function(lambda: float(size_fn()))
    if bytes_fn is not None:
        QUEUED_BYTES.labels(queue).set_function(lambda: float(bytes_fn()))


class MetricsEndpoint:
    """A running ``/metrics`` HTTP server; ``close()`` stops it.

    Connections are served by a fixed pool of ``threads``; one that arrives while every thread
    is busy is closed at once (a scraper retries at its next interval), and a connection that
    sends nothing is dropped after ``timeout_s``, so idle or half-open connections hold neither
    threads nor sockets for long (prometheus-client's own server starts a thread per connection)."""

    def __init__(self, host: str, port: int, threads: int = 4, timeout_s: float = 5.0) -> None:
        # lazy: loads prometheus_client, which importing this module does not.
        from concurrent.futures import ThreadPoolExecutor
        from wsgiref.simple_server import WSGIServer

        from prometheus_client import REGISTRY, make_wsgi_app

        pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="metrics-conn")
        slots = threading.BoundedSemaphore(threads)

        class Server(WSGIServer):
            address_family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
            # socketserver's listen backlog is 5: under a burst of connects, the rest (a scraper's
            # among them) wait out SYN retransmits of a second or more; accepting is cheap here,
            # since a connection beyond the pool is closed at once
            request_queue_size = 128

            def process_request(self, request: Any, client_address: Any) -> None:
                if not slots.acquire(blocking=False):
                    self.shutdown_request(request)
                    return
                pool.submit(self._serve_one, request, client_address)

            def _serve_one(self, request: Any, client_address: Any) -> None:
                try:
                    self.finish_request(request, client_address)
                except Exception:
                    self.handle_error(request, client_address)
                finally:
                    self.shutdown_request(request)
                    slots.release()

            def handle_error(self, request: Any, client_address: Any) -> None:
                pass  # a client that timed out or hung up: nothing to report, nothing to keep

        class QuietHandler(WSGIRequestHandler):
            timeout = timeout_s  # socketserver sets it on each connection

            def log_message(self, format: str, *args: Any) -> None:
                pass

        self._pool = pool
        # the serve loop polls for close() every 50 ms instead of socketserver's 0.5 s (a
        # service's stop waited up to that long)
        self._server = make_server(host, port, make_wsgi_app(REGISTRY), Server, handler_class=QuietHandler)
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="metrics-endpoint", daemon=True)
        self._thread.start()
        self.host, self.port = host, int(self._server.server_address[1])

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/metrics"

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)
        self._pool.shutdown(wait=False, cancel_futures=True)


def serve_metrics(port: int, host: str = "127.0.0.1") -> MetricsEndpoint | None:
    """Enable the metrics and serve them on ``host:port``; None (and nothing enabled) when
    ``port`` is 0."""
    if not port:
        return None
    if not 1 <= int(port) <= 65535:
        raise ValueError(f"metrics port {port} outside 1..65535 (0 = no endpoint)")
    enable()
    return MetricsEndpoint(host, int(port))
