"""A TaskNet caller that floods a responder, and the responder's memory, for the flood fault
test (tests/faults/test_faults.py) and its benchmark (benchmarks/bench_responder_flood.py).

The flooder asks on its own caller key as fast as the responder answers: ``outstanding``
queries out at once, a new one as soon as one ends, bounded in time and in count.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from perception_common.transport import keys, wire

__all__ = ["FloodCounts", "Flooder", "small_frame_request", "large_png_request", "rss_mb", "reset_peak"]


@dataclass
class FloodCounts:
    sent: int = 0
    answered: int = 0
    busy: int = 0
    other: dict[str, int] = field(default_factory=dict)  # other error codes, and "none" for no reply
    seconds: float = 0.0

    def as_dict(self) -> dict:
        return {"sent": self.sent, "answered": self.answered, "busy": self.busy, "other": dict(self.other),
                "seconds": round(self.seconds, 2), "per_s": round(self.sent / self.seconds, 1) if self.seconds else 0.0}


class Flooder:
    """Floods responder ``responder_id`` as caller ``caller`` with the encoded ``request``."""

    def __init__(self, session: Any, responder_id: str, caller: str, request: bytes, outstanding: int = 32,
                 timeout_s: float = 10.0) -> None:
        self.session, self.request, self.timeout_s = session, request, timeout_s
        self.key = keys.tasknet_proposals(responder_id, caller)
        self.outstanding = outstanding
        self._slots = threading.Semaphore(outstanding)
        self._lock = threading.Lock()
        self.counts = FloodCounts()

    def _on_reply(self, reply: Any) -> None:
        with self._lock:
            if reply.ok is not None:
                self.counts.answered += 1
                return
            try:
                code = wire.decode(reply.err.payload.to_bytes(), wire.ErrorReply).code
            except wire.WireError:
                code = "timeout"
            if code == "busy":
                self.counts.busy += 1
            else:
                self.counts.other[code] = self.counts.other.get(code, 0) + 1

    def run(self, duration_s: float, max_queries: int) -> FloodCounts:
        """Flood for ``duration_s`` or ``max_queries``, whichever ends first, then wait (bounded)
        for the queries still out."""
        import zenoh

        t0 = time.monotonic()
        end = t0 + duration_s
        while time.monotonic() < end and self.counts.sent < max_queries:
            if not self._slots.acquire(timeout=0.1):
                continue
            self.session.get(self.key, zenoh.handlers.Callback(self._on_reply, self._slots.release), payload=self.request,
                             timeout=self.timeout_s)
            self.counts.sent += 1
        self.counts.seconds = time.monotonic() - t0
        for _ in range(self.outstanding):  # every query out has ended (each ends by its timeout)
            self._slots.acquire(timeout=self.timeout_s + 5)
        return self.counts


def small_frame_request(image: np.ndarray, k: int = 30) -> bytes:
    """A robot's ordinary query: a 320x240 JPEG frame."""
    data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    return wire.encode(wire.ProposalsRequest(image=data, k=k, request_id="flood-small", client_id=None))


def large_png_request(image: np.ndarray, side: int = 4096, k: int = 1000) -> bytes:
    """The largest query the caps accept: ``image`` blown up to side x side pixels as a PNG
    (flat regions compress, so it stays under the 8 MiB byte cap), k = 1000."""
    big = cv2.resize(image, (side, side), interpolation=cv2.INTER_NEAREST)
    data = cv2.imencode(".png", big, [cv2.IMWRITE_PNG_COMPRESSION, 9])[1].tobytes()
    return wire.encode(wire.ProposalsRequest(image=data, k=k, request_id="flood-large", client_id=None))


def rss_mb(pid: int, field_name: str = "VmRSS") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field_name + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field_name} for process {pid}")


def reset_peak(pid: int) -> None:
    Path(f"/proc/{pid}/clear_refs").write_text("5")  # VmHWM := VmRSS (Linux >= 4.0)
