"""One engine, and one schema upgrade, per database URL per process.

With its artifacts in the database (``artifact_root`` "registry"), a process opens three stores
on one URL: the adapter store, the artifact store and the signature store. Each takes a lease on
the process's engine for that URL (``lease``): the first lease creates the engine (its one
connection pool) and, when asked to migrate, upgrades the schema once; later leases share both;
releasing the last lease disposes the engine (every pooled connection closed). So services that
close their stores on stop close their connections, and a test suite that opens many SQLite
files keeps no engine past the stores that used it. A URL leased again after that gets a new
engine and checks the schema again (someone may have migrated it meanwhile).

- Threads: leases are taken and released under a lock, and the engine itself is thread-safe;
  a URL's first migration runs under that URL's own lock, so other URLs do not wait for it.
- Fork: a child must not use connections its parent opened (SQLAlchemy's guidance for
  ``os.fork()``: ``Engine.dispose(close=False)`` in the child). After a fork the child drops the
  inherited pools without closing the parent's connections and keeps the engines, which then
  open connections of their own.

Keys are URLs as ``db.normalize_url`` spells them: two spellings of one SQLite file (relative
and absolute) are two engines.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field

from sqlalchemy import Engine

from adapter_registry import db

__all__ = ["EngineLease", "lease", "shared_urls"]

DEFAULT_SQLITE_SYNCHRONOUS = "FULL"


@dataclass
class _Shared:
    engine: Engine
    sqlite_synchronous: str
    leases: int = 0
    migrated: bool = False
    migration_lock: threading.Lock = field(default_factory=threading.Lock)


_lock = threading.Lock()
_shared: dict[str, _Shared] = {}


class EngineLease:
    """One holder's share of a URL's engine; ``release()`` (idempotent) gives it back."""

    def __init__(self, url: str, engine: Engine):
        self.url = url
        self.engine = engine
        self._released = False

    def release(self) -> None:
        with _lock:
            if self._released:
                return
            self._released = True
            entry = _shared.get(self.url)
            if entry is None or entry.engine is not self.engine:
                return  # defensive: only the last lease of an engine removes its entry
            entry.leases -= 1
            if entry.leases > 0:
                return
            del _shared[self.url]
        entry.engine.dispose()


def lease(url: str, *, migrate: bool = True, sqlite_synchronous: str | None = None) -> EngineLease:
    """A lease on the process's engine for ``url``, its schema upgraded to the newest migration
    if ``migrate`` (once per engine). ``sqlite_synchronous``: the SQLite ``synchronous`` mode of
    a new engine (None: FULL); asking an existing engine for another mode is an error."""
    url = db.normalize_url(url)
    wanted = (sqlite_synchronous or DEFAULT_SQLITE_SYNCHRONOUS).upper()
    with _lock:
        entry = _shared.get(url)
        if entry is None:
            entry = _Shared(db.make_engine(url, synchronous=wanted), wanted)
            _shared[url] = entry
        elif (sqlite_synchronous is not None and entry.engine.dialect.name == "sqlite"
              and entry.sqlite_synchronous != wanted):
            raise ValueError(f"the registry database is already open in this process with SQLite synchronous="
                             f"{entry.sqlite_synchronous}, not {wanted}")
        entry.leases += 1
        held = EngineLease(url, entry.engine)
    if migrate and not entry.migrated:
        try:
            with entry.migration_lock:
                if not entry.migrated:
                    db.upgrade(entry.engine)
                    entry.migrated = True
        except BaseException:
            held.release()
            raise
    return held


def shared_urls() -> list[str]:
    """The URLs with a leased engine in this process."""
    with _lock:
        return sorted(_shared)


def _after_fork_in_child() -> None:
    global _lock
    # Another thread of the parent may have held the lock at the fork: the child's copy would
    # stay locked forever.
    _lock = threading.Lock()
    for entry in _shared.values():
        entry.migration_lock = threading.Lock()
        entry.engine.dispose(close=False)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)
