"""Noticing that the cloud is back in view, so a robot can catch up on what it missed.

A champion announcement is a plain publication: a robot whose building lost its link to the
cloud (or whose orchestrator restarted) misses the ones made meanwhile, and its own session to
the building router never dropped, so nothing else tells it. The orchestrator's liveliness
token (keys.ORCHESTRATOR_PRESENCE) does: when the link goes, the robot's router drops the
tokens it had learnt over it (the robot sees a DELETE); when the link is back, the token is
declared to it again (a PUT). On every PUT the agent asks for its champion once
(robot_agent/adapter_updater.py), which costs nothing when it already has it. The robot's role may watch
this token (fleet/security/access_control.py).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

from perception_common.transport import keys

__all__ = ["CloudRejoin"]


class CloudRejoin:
    """Calls ``on_rejoin()`` (on Zenoh's callback thread: keep it short) each time the
    orchestrator's presence appears, i.e. after it was gone or had not been seen yet."""

    def __init__(self, session: Any, on_rejoin: Callable[[], None]):
        self._on_rejoin = on_rejoin
        self.rejoins = 0
        self._sub = session.liveliness().declare_subscriber(keys.ORCHESTRATOR_PRESENCE, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self.rejoins += 1
            self._on_rejoin()

    def undeclare(self) -> None:
        self._sub.undeclare()
