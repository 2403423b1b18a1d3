"""The TaskNet responder's waiting requests, shared out per caller (cloud_tasknet/responder.py).

One queue per caller identity (the caller named in the proposals key,
perception_common/transport/keys.py: ``tasknet_caller``), taken round-robin; one caller fills at most its share of a batch and of the batches under way (with
two dispatchers: one), so a request of a robot that asks once per frame is served by the next
(small) batch, or by a dispatcher the flood does not hold, however many requests a flooding
caller has waiting. What one caller may hold is bounded (``CallerShare``: requests and encoded
bytes); over it the caller gets ``busy``, the others do not. The whole queue is bounded too,
except that a caller with nothing waiting is still admitted up to twice the bounds, so that
several floods together cannot refuse a well-behaved robot while memory stays bounded.

Refusals are counted per reason (``fleet_admission_refusals_total``) and logged per caller at
most once per ``FloodLog.interval_s``, with how many were refused since the last line.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any

from perception_common.runtime import metrics

__all__ = ["CLOSED", "CallerShare", "FairQueue", "FloodLog"]

CLOSED = object()  # what ``take`` returns once the queue is closed and nothing is left for it


@dataclass(frozen=True)
class CallerShare:
    """Bounds of the waiting requests: ``capacity`` requests and ``max_bytes`` encoded bytes in
    all; one caller at most ``caller_requests`` and ``caller_bytes`` of them."""

    capacity: int
    max_bytes: int
    caller_requests: int
    caller_bytes: int
    caller_batches: int = 1 << 30  # batches under way at once that may hold one caller's requests


class FloodLog:
    """Logs a caller's refusals at most once per ``interval_s`` per caller (a flood logs a line
    every few seconds, not one per request); remembers at most ``max_callers`` callers."""

    def __init__(self, log: logging.Logger, what: str, interval_s: float = 10.0, max_callers: int = 1024) -> None:
        self.log, self.what, self.interval_s, self.max_callers = log, what, interval_s, max_callers
        self._lock = threading.Lock()
        self._callers: OrderedDict[str, list] = OrderedDict()  # caller -> [last line's time, refused since]

    def refused(self, caller: str, reason: str, detail: str) -> None:
        metrics.ADMISSION_REFUSALS.labels(self.what, reason).inc()
        now = time.monotonic()
        with self._lock:
            entry = self._callers.get(caller)
            if entry is None:
                entry = self._callers[caller] = [now - self.interval_s, 0]
                while len(self._callers) > self.max_callers:
                    self._callers.popitem(last=False)
            self._callers.move_to_end(caller)
            entry[1] += 1
            if now - entry[0] < self.interval_s:
                return
            count, entry[0], entry[1] = entry[1], now, 0
        self.log.warning("%s: caller %s refused busy (%s): %s; %d refused since the last line", self.what, caller, reason,
                         detail, count, extra={"event": "flood", "caller": caller, "reason": reason, "refused": count})


class FairQueue:
    """Thread-safe. ``offer`` (the Zenoh callback) admits or refuses; ``take`` (the dispatchers)
    returns the next item, round-robin over the callers with something waiting."""

    def __init__(self, share: CallerShare) -> None:
        self.share = share
        self._cond = threading.Condition()
        self._queues: OrderedDict[str, deque] = OrderedDict()  # callers in round-robin order
        self._bytes: dict[str, int] = {}
        self._count = 0
        self._total_bytes = 0
        self._closed = False
        self._under_way: dict[str, int] = {}  # caller -> batches being computed that hold its requests

    def offer(self, caller: str, item: Any, size: int) -> str | None:
        """Queue ``item`` (``size`` encoded bytes) for ``caller``: None, or why it was refused
        (``closed``, ``caller_requests``, ``caller_bytes``, ``queue_full``, ``queue_bytes``)."""
        s = self.share
        with self._cond:
            if self._closed:
                return "closed"
            mine = self._queues.get(caller)
            held, held_bytes = (0, 0) if mine is None else (len(mine), self._bytes[caller])
            if held + 1 > s.caller_requests:
                return "caller_requests"
            if held and held_bytes + size > s.caller_bytes:
                return "caller_bytes"
            # a caller with nothing waiting may go over the shared bounds, up to twice them
            scale = 2 if held == 0 else 1
            if self._count + 1 > scale * s.capacity:
                return "queue_full"
            if self._total_bytes + size > scale * s.max_bytes:
                return "queue_bytes"
            if mine is None:
                mine = self._queues[caller] = deque()
                self._bytes[caller] = 0
            mine.append((item, size))
            self._bytes[caller] += size
            self._count += 1
            self._total_bytes += size
            # all: a taker that may not take this caller's item (its batch has their share) must
            # not swallow the wake-up another one needs
            self._cond.notify_all()
            return None

    def take(self, batch: set[str], timeout: float | None = None, skip: frozenset[str] | set[str] = frozenset()) -> Any:
        """The next item for the batch being formed, whose callers are ``batch`` (the caller
        taken from is added): from a caller not in ``skip`` (e.g. those that have their share of
        this batch) and, if new to the batch, not already in ``caller_batches`` other batches
        under way. None after ``timeout`` s (0: do not wait) with no such item; ``CLOSED`` once
        closed and empty. ``finished(batch)`` once the batch is answered."""
        cap = self.share.caller_batches

        def eligible() -> str | None:
            return next((c for c in self._queues if c not in skip and (c in batch or self._under_way.get(c, 0) < cap)), None)

        with self._cond:
            if not self._cond.wait_for(lambda: self._closed or eligible() is not None, timeout=timeout):
                return None
            if not self._count:
                return CLOSED
            caller = eligible()
            if caller is None:
                return None
            if caller not in batch:
                batch.add(caller)
                self._under_way[caller] = self._under_way.get(caller, 0) + 1
            return self._pop(caller)[1]

    def finished(self, batch: set[str]) -> None:
        """The batch of these callers is answered: their requests may join other batches again."""
        with self._cond:
            for caller in batch:
                n = self._under_way.pop(caller, 0) - 1
                if n > 0:
                    self._under_way[caller] = n
            self._cond.notify_all()

    def _pop(self, caller: str | None = None) -> tuple[str, Any]:
        caller = next(iter(self._queues)) if caller is None else caller
        mine = self._queues[caller]
        item, size = mine.popleft()
        self._count -= 1
        self._total_bytes -= size
        self._bytes[caller] -= size
        if mine:
            self._queues.move_to_end(caller)  # the next caller's turn
        else:
            del self._queues[caller], self._bytes[caller]
        return caller, item

    def close(self) -> list:
        """Refuse every later offer, wake the takers; -> the items still waiting (to be answered)."""
        with self._cond:
            self._closed = True
            left = []
            while self._count:
                left.append(self._pop()[1])
            self._cond.notify_all()
            return left

    def idle(self) -> bool:
        """Nothing waiting and no batch under way."""
        with self._cond:
            return not self._count and not self._under_way

    def qsize(self) -> int:
        with self._cond:
            return self._count

    def queued_bytes(self) -> int:
        with self._cond:
            return self._total_bytes

    def callers(self) -> dict[str, int]:
        """Requests waiting per caller."""
        with self._cond:
            return {c: len(q) for c, q in self._queues.items()}
