"""The agent's timeline: start, cached adapter, champion announced, adapter ready / installed,
onboarded, evaluating... each with its time in seconds since the agent was built. The summary
carries it (robot_agent/agent_report.py) and the demo reads its timings from it
(fleet/demo/run.py).

Bounded for an agent that runs for months: the last ``MAX_EVENTS`` events, and the first event
of each name (what the demo's timings read: the first start, onboarding, install), so
``events()`` stays in time order and holds every name ever seen; ``dropped`` counts the rest.

Events come from the frame loop's thread, the adapter-fetch thread and Zenoh's callback
threads at once, hence the lock; ``events()`` is a copy, safe to serialise while they go on.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

__all__ = ["MAX_EVENTS", "Timeline"]

MAX_EVENTS = 1000


class Timeline:
    def __init__(self, max_events: int = MAX_EVENTS) -> None:
        self.t0 = time.monotonic()
        self._events: deque[tuple[int, dict]] = deque(maxlen=max_events)
        self._first: dict[str, tuple[int, dict]] = {}  # the first event of each name, kept when the deque drops it
        self._n = 0
        self._lock = threading.Lock()

    def record(self, name: str, **extra: Any) -> None:
        event = {"event": name, "t": round(time.monotonic() - self.t0, 3), **extra}
        with self._lock:
            self._n += 1
            self._events.append((self._n, event))
            self._first.setdefault(name, (self._n, event))

    @property
    def dropped(self) -> int:
        """Events recorded but no longer kept."""
        with self._lock:
            kept = {n for n, _ in self._events} | {n for n, _ in self._first.values()}
            return self._n - len(kept)

    def events(self) -> list[dict]:
        with self._lock:
            kept = dict(self._events)
            kept.update(self._first.values())
        return [kept[n] for n in sorted(kept)]
