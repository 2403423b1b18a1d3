"""The agent's timeline: start, cached adapter, champion announced, adapter ready / installed,
onboarded, evaluating... each with its time in seconds since the agent was built. The summary
carries it (robot_agent/agent_report.py) and the demo reads its timings from it
(fleet/demo/run.py).

Events come from the frame loop's thread, the adapter-fetch thread and Zenoh's callback
threads at once, hence the lock; ``events()`` is a copy, safe to serialise while they go on.
"""
from __future__ import annotations

import threading
import time
from typing import Any

__all__ = ["Timeline"]


class Timeline:
    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self._events: list[dict] = []
        self._lock = threading.Lock()

    def record(self, name: str, **extra: Any) -> None:
        event = {"event": name, "t": round(time.monotonic() - self.t0, 3), **extra}
        with self._lock:
            self._events.append(event)

    def events(self) -> list[dict]:
        with self._lock:
            return list(self._events)
