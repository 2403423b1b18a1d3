"""Named counts that several threads bump: the orchestrator's queryable callbacks each run on a
thread of their own and its commits on a pool (fleet/services/orchestrator.py), and ``+=`` on a
shared dict is a read, an add and a write that two threads can interleave (losing a count)."""
from __future__ import annotations

import threading

__all__ = ["Counters"]


class Counters:
    def __init__(self, *names: str):
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(names, 0)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += int(n)

    def __getitem__(self, name: str) -> int:
        with self._lock:
            return self._counts[name]

    def snapshot(self) -> dict[str, int]:
        """Every count, read at one moment."""
        with self._lock:
            return dict(self._counts)

    def __repr__(self) -> str:
        return f"Counters({self.snapshot()})"
