"""A service that is started and stopped (the TaskNet responder, the orchestrator, the robot
agent): ``with service:`` starts it and stops it on the way out, whatever happens inside."""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Self

__all__ = ["Service"]


class Service(ABC):
    """``start()`` returns the service itself, so ``with Service(...) as s:`` holds a started one."""

    @abstractmethod
    def start(self) -> Self: ...

    @abstractmethod
    def stop(self) -> None: ...

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
