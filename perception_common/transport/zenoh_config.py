"""Zenoh configurations that obey the project's network rule: no traffic leaves loopback.

Every config this project builds comes from here. Zenoh's defaults (multicast scouting,
gossip, listening on all interfaces, shared memory) are switched off explicitly; endpoints are
explicit ``tcp/127.0.0.1:<port>``, or ``tls/127.0.0.1:<port>`` when the process has credentials
(an identity folder, ``perception_common.transport.security``: mutual TLS, and the router's
access_control from fleet/security/access_control.py). A deployment may point
``router_endpoint`` at another host through its own configuration; the defaults and the tests
stay on loopback.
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
    if not endpoint.startswith(("tcp/", "tls/", "unixsock-stream/")):
        raise ValueError(f"zenoh endpoint must be explicit tcp/<host>:<port>, tls/<host>:<port> or unixsock-stream/<path>, got {endpoint!r}")


def _identity(credentials: str | None, endpoint: str):
    from perception_common.transport.security import check_endpoint_security, load_identity

    identity = load_identity(credentials) if credentials else None
    check_endpoint_security(endpoint, identity)
    return identity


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


def client_config_json(router_endpoint: str | None = None, connect_timeout_ms: int = 10_000,
                       credentials: str | None = None) -> str:
    """JSON5 text of a client config that connects to one router and listens nowhere.
    ``credentials``: an identity folder (mutual TLS; the endpoint must then be tls/)."""
    endpoint = router_endpoint or router_endpoint_from_env()
    _check_endpoint(endpoint)
    identity = _identity(credentials, endpoint)
    cfg = _base("client")
    cfg["connect"] = {"endpoints": [endpoint], "timeout_ms": connect_timeout_ms}
    cfg["listen"] = {"endpoints": []}
    if identity is not None:
        from perception_common.transport.security import client_tls

        cfg["transport"]["link"]["tls"] = client_tls(identity)
    return json.dumps(cfg)


def router_config_json(listen_endpoint: str | None = None, credentials: str | None = None,
                       access_control: dict | None = None) -> str:
    """JSON5 text of a router config listening on one explicit endpoint. ``credentials``: the
    router's identity folder (mutual TLS); ``access_control``: Zenoh's access_control section
    (fleet/security/access_control.py builds it from the issued identities)."""
    endpoint = listen_endpoint or router_endpoint_from_env()
    _check_endpoint(endpoint)
    identity = _identity(credentials, endpoint)
    cfg = _base("router")
    cfg["listen"] = {"endpoints": [endpoint]}
    cfg["connect"] = {"endpoints": []}
    if identity is not None:
        from perception_common.transport.security import router_tls

        cfg["transport"]["link"]["tls"] = router_tls(identity)
    if access_control is not None:
        cfg["access_control"] = access_control
    return json.dumps(cfg)


def client_config(router_endpoint: str | None = None, connect_timeout_ms: int = 10_000, credentials: str | None = None):
    import zenoh

    return zenoh.Config.from_json5(client_config_json(router_endpoint, connect_timeout_ms, credentials))


def router_config(listen_endpoint: str | None = None, credentials: str | None = None, access_control: dict | None = None):
    import zenoh

    return zenoh.Config.from_json5(router_config_json(listen_endpoint, credentials, access_control))


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
