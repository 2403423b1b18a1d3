"""A Zenoh router in a plain Python process (no zenohd binary exists on these machines).

Every other fleet process is a Zenoh client of this router (two peers behind a router with
gossip off exchange nothing: docs/zenoh.md#router-and-clients). `fleet router` runs ``run_router`` until SIGINT or
SIGTERM; tests and the demo may call ``open_router`` in-process.
"""
from __future__ import annotations

import logging
import threading
from typing import Any

from perception_common.runtime.signals import stop_on_signals
from perception_common.transport.zenoh_config import parse_endpoints, router_config

__all__ = ["open_router", "run_router"]

log = logging.getLogger("perception_common.transport.router")


def open_router(listen_endpoint: str | list[str] | None = None, credentials: str | None = None,
                access_control: dict | None = None, connect: list[str] | None = None,
                lease_ms: int | None = None) -> Any:
    """An open Zenoh session in router mode listening on ``listen_endpoint`` (one, several
    comma-separated, or a list; default $FLEET_ROUTER or tcp/127.0.0.1:7447) and keeping a link
    to every router in ``connect`` (the mesh: a building router connects to the cloud's).
    ``credentials``: the router's identity folder (mutual TLS on tls/ or quic/ endpoints);
    ``access_control``: Zenoh's rules (fleet/security/access_control.py); ``lease_ms``: see
    zenoh_config.router_config_json. The caller must close it."""
    import zenoh

    # router_config: multicast scouting and gossip off, explicit endpoints (the loopback rule)
    return zenoh.open(router_config(listen_endpoint, credentials, access_control, connect, lease_ms))


def run_router(listen_endpoint: str | list[str] | None = None, stop: threading.Event | None = None,
               ready: threading.Event | None = None, credentials: str | None = None,
               access_control: dict | None = None, connect: list[str] | None = None,
               lease_ms: int | None = None) -> int:
    """Route until ``stop`` is set or the process gets SIGINT/SIGTERM (signal handlers are
    installed only from the main thread). Returns the exit code (0)."""
    stop = stop or threading.Event()
    endpoints = parse_endpoints(listen_endpoint)
    with stop_on_signals(stop):
        session = open_router(endpoints, credentials, access_control, connect, lease_ms)
        try:
            rules = "" if access_control is None else f", access control: {len(access_control.get('subjects', []))} identities"
            mesh = f", connecting to {', '.join(parse_endpoints(connect))}" if connect else ""
            log.info("zenoh router listening on %s%s (zid %s%s)", ", ".join(endpoints), mesh, session.zid(), rules,
                     extra={"event": "ready", "endpoint": endpoints[0]})
            if ready is not None:
                ready.set()
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
        log.info("zenoh router stopped", extra={"event": "stopped"})
    return 0
