"""Announcing alias moves that no worker announced: `fleet registry rollback` (and `promote`)
move an alias in the registry's database only (adapter_registry/cli.py), so the orchestrator
reads the registry's append-only alias history every ``poll_s`` and publishes one
``AliasMoved`` on keys.adapter_champion(robot) per new entry, whoever made it. A robot that
hears it fetches its champion again (robot_agent/adapter_updater.py), so a rollback reaches the
robots within about ``poll_s`` plus a fetch.

A promotion by a worker is announced twice (the worker's ChampionAnnouncement at once, this
AliasMoved a poll later); the robot fetches the alias either way and installs only a version
it does not run. At start the history so far is skipped: robots catch up on their champion by
themselves when they (re)join.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from perception_common.transport import keys, wire

__all__ = ["PAGE", "AliasAnnouncer"]

log = logging.getLogger("fleet.services.alias_announcer")
PAGE = 200  # history entries read per query


class AliasAnnouncer:
    """Polls ``store.alias_events_after`` and publishes each new move with ``publish(key, frame)``."""

    def __init__(self, store: Any, signatures: Any, publish: Callable[[str, bytes], None], poll_s: float):
        self.store = store
        self.signatures = signatures
        self.publish = publish
        self.poll_s = poll_s
        self.announced = 0
        self._last_id = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> AliasAnnouncer:
        self._last_id = self._latest_id()
        self._thread = threading.Thread(target=self._run, name="alias-announcer", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _latest_id(self) -> int:
        last = 0
        while True:
            events = self.store.alias_events_after(last, PAGE)
            if not events:
                return last
            last = events[-1].id

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            try:
                self.poll_once()
            except Exception as e:  # registry briefly locked or down: the next poll catches up
                log.warning("alias poll failed: %s", e)

    def poll_once(self) -> int:
        """Announce the moves since the last poll; -> how many."""
        n = 0
        while True:
            events = self.store.alias_events_after(self._last_id, PAGE)
            for event in events:
                self._announce(event)
                self._last_id = event.id
                n += 1
            if len(events) < PAGE:
                return n

    def _announce(self, event: Any) -> None:
        sha = signature = None
        if event.to_version is not None:
            try:
                ver = self.store.get_version(event.robot_id, event.to_version)
                sha = ver.artifact_sha256
                signature = self.signatures.get(event.robot_id, event.to_version, sha)
            except LookupError:  # the version was deleted since (gc): announced without its digest
                pass
        try:
            msg = wire.AliasMoved(event.robot_id, event.alias, event.action, int(event.id), event.to_version,
                                  event.from_version, sha, signature, (event.reason or "")[:4096], time.time())
            self.publish(keys.adapter_champion(event.robot_id), wire.encode(msg))
            self.announced += 1
            log.info("alias %s of %s: %s v%s -> v%s announced", event.alias, event.robot_id, event.action,
                     event.from_version, event.to_version, extra={"event": "alias_announced", "robot_id": event.robot_id})
        except Exception as e:  # a robot id the key space refuses, a closing session
            log.warning("alias move %s of %s not announced: %s", event.id, event.robot_id, e)
