"""Stop a long-running service cleanly on SIGINT / SIGTERM.

Every service (router, responder, orchestrator, worker, agent) runs until a ``threading.Event``
is set; this turns the two signals into that event, and restores the previous handlers after.
Handlers can only be installed from the main thread; elsewhere (tests running a service in a
thread) the caller's event is the only way to stop it."""
from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

__all__ = ["stop_on_signals"]


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[threading.Event]:
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
