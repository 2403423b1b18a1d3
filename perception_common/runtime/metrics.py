"""The services' Prometheus metrics (prometheus-client) and the HTTP endpoint that serves them.

One process is one service, so the metrics carry no service label: the scrape target says
which service it is. Families (every service fills those that concern it):

| metric | kind | labels | filled by |
|---|---|---|---|
| fleet_wire_frames_total | counter | direction (encoded, decoded), message | every wire frame (perception_common/transport/wire.py) once the endpoint runs |
| fleet_wire_bytes_total | counter | direction | the same frames' bytes |
| fleet_wire_errors_total | counter | code | frames that failed to decode |
| fleet_request_seconds | histogram | operation | responder (proposals), orchestrator (onboard, jobs, adapter_fetch, adapter_versions), agent (frame) |
| fleet_error_replies_total | counter | operation, code | error replies sent (responder: proposals; orchestrator: onboard, jobs, adapter_fetch), TaskNet failures seen (agent: proposals) |
| fleet_queue_depth | gauge | queue | responder (tasknet_requests), orchestrator (open_uploads; queued_jobs among the 200 newest jobs) |
| fleet_frames_total | counter | mode (adapted, tasknet, none) | agent: camera frames processed |
| fleet_jobs_total | counter | outcome (queued, succeeded, failed, requeued, lease_lost) | orchestrator (queued), workers |
| fleet_job_seconds | histogram | | workers: claim to completion |
| fleet_gate_outcomes_total | counter | outcome (champion, kept) | workers |

plus prometheus-client's process metrics (CPU, RSS, open files). The endpoint binds to
127.0.0.1 unless told otherwise; port 0 means no endpoint.
"""
from __future__ import annotations

import threading
from typing import Any

from prometheus_client import REGISTRY, Counter, Gauge, Histogram, start_http_server

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
JOB_BUCKETS = (1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0)

WIRE_FRAMES = Counter("fleet_wire_frames_total", "Wire frames encoded or decoded", ["direction", "message"])
WIRE_BYTES = Counter("fleet_wire_bytes_total", "Bytes of the wire frames encoded or decoded", ["direction"])
WIRE_ERRORS = Counter("fleet_wire_errors_total", "Frames that failed to decode, by error code", ["code"])
REQUEST_SECONDS = Histogram("fleet_request_seconds", "Time to answer a request or process a frame", ["operation"],
                            buckets=LATENCY_BUCKETS)
ERROR_REPLIES = Counter("fleet_error_replies_total", "Error replies sent, or TaskNet failures seen by an agent",
                        ["operation", "code"])
QUEUE_DEPTH = Gauge("fleet_queue_depth", "Items waiting in a service's queue", ["queue"])
FRAMES = Counter("fleet_frames_total", "Camera frames processed by an agent, by detection mode", ["mode"])
JOBS = Counter("fleet_jobs_total", "Adaptation jobs by outcome", ["outcome"])
JOB_SECONDS = Histogram("fleet_job_seconds", "Adaptation job duration, claim to completion", buckets=JOB_BUCKETS)
GATE_OUTCOMES = Counter("fleet_gate_outcomes_total", "Gate decisions on new adapter versions", ["outcome"])

_lock = threading.Lock()
_wire_counting = False


def _count_frame(direction: str, message: str, size: int, error_code: str | None) -> None:
    if error_code is not None:
        WIRE_ERRORS.labels(error_code).inc()
        return
    WIRE_FRAMES.labels(direction, message).inc()
    WIRE_BYTES.labels(direction).inc(size)


def count_wire_frames() -> None:
    """Count every frame this process encodes or decodes (idempotent)."""
    global _wire_counting
    from perception_common.transport import wire

    with _lock:
        if not _wire_counting:
            wire.FRAME_OBSERVERS.append(_count_frame)
            _wire_counting = True


def watch_queue(queue: str, size_fn: Any) -> None:
    """``fleet_queue_depth{queue}`` reads ``size_fn()`` at every scrape."""
    QUEUE_DEPTH.labels(queue).set_function(lambda: float(size_fn()))


class MetricsEndpoint:
    """A running ``/metrics`` HTTP server; ``close()`` stops it."""

    def __init__(self, host: str, port: int) -> None:
        self._server, self._thread = start_http_server(port, addr=host, registry=REGISTRY)
        self.host, self.port = host, int(self._server.server_address[1])

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/metrics"

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)


def serve_metrics(port: int, host: str = "127.0.0.1") -> MetricsEndpoint | None:
    """Start the endpoint on ``host:port`` and count wire frames; None when ``port`` is 0."""
    if not port:
        return None
    if not 1 <= int(port) <= 65535:
        raise ValueError(f"metrics port {port} outside 1..65535 (0 = no endpoint)")
    count_wire_frames()
    return MetricsEndpoint(host, int(port))
