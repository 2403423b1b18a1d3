"""Zenoh configurations that obey the project's network rule: no traffic leaves loopback.

Every config this project builds comes from here. Zenoh's defaults (multicast scouting,
gossip, listening on all interfaces, shared memory) are switched off explicitly; endpoints are
explicit ``tcp/127.0.0.1:<port>``. A deployment may point ``router_endpoint`` at another host
through its own configuration; the defaults and the tests stay on loopback.
Why each setting: docs/zenoh.md (#loopback-only, #shared-memory, #size-limit).
"""
from __future__ import annotations

import json
import os
import socket

DEFAULT_ROUTER_PORT = 7447
DEFAULT_ROUTER_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}"
# Messages over the cap are dropped silently by Zenoh (docs/zenoh.md#size-limit): set it explicitly, the same
# on every side, and chunk anything that could exceed it (artifacts, sample uploads).
MAX_MESSAGE_SIZE = 16 * 1024 * 1024


def router_endpoint_from_env() -> str:
    return os.environ.get("FLEET_ROUTER", DEFAULT_ROUTER_ENDPOINT)


def _check_endpoint(endpoint: str) -> None:
    if not endpoint.startswith(("tcp/", "unixsock-stream/")):
        raise ValueError(f"zenoh endpoint must be explicit tcp/<host>:<port> or unixsock-stream/<path>, got {endpoint!r}")


def _base(mode: str) -> dict:
    return {
        "mode": mode,
        "scouting": {
            "multicast": {"enabled": False},
            "gossip": {"enabled": False},
            "delay": 0,
        },
        "transport": {
            "shared_memory": {"enabled": False},
            "link": {"rx": {"max_message_size": MAX_MESSAGE_SIZE}},
        },
    }


def client_config_json(router_endpoint: str | None = None, connect_timeout_ms: int = 10_000) -> str:
    """JSON5 text of a client config that connects to one router and listens nowhere."""
    endpoint = router_endpoint or router_endpoint_from_env()
    _check_endpoint(endpoint)
    cfg = _base("client")
    cfg["connect"] = {"endpoints": [endpoint], "timeout_ms": connect_timeout_ms}
    cfg["listen"] = {"endpoints": []}
    return json.dumps(cfg)


def router_config_json(listen_endpoint: str | None = None) -> str:
    """JSON5 text of a router config listening on one explicit endpoint."""
    endpoint = listen_endpoint or router_endpoint_from_env()
    _check_endpoint(endpoint)
    cfg = _base("router")
    cfg["listen"] = {"endpoints": [endpoint]}
    cfg["connect"] = {"endpoints": []}
    return json.dumps(cfg)


def client_config(router_endpoint: str | None = None, connect_timeout_ms: int = 10_000):
    import zenoh

    return zenoh.Config.from_json5(client_config_json(router_endpoint, connect_timeout_ms))


def router_config(listen_endpoint: str | None = None):
    import zenoh

    return zenoh.Config.from_json5(router_config_json(listen_endpoint))


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
