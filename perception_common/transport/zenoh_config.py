"""Zenoh configurations that obey the project's network rule: no traffic leaves loopback.

Every config this project builds comes from here. Zenoh's defaults (multicast scouting,
gossip, listening on all interfaces, shared memory) are switched off explicitly; endpoints are
explicit ``tcp/127.0.0.1:<port>``, or ``tls/127.0.0.1:<port>`` (or ``quic/``) when the process
has credentials (an identity folder, ``perception_common.transport.security``: mutual TLS, and
the router's access_control from fleet/security/access_control.py). A deployment may point
``router_endpoint`` at other hosts through its own configuration; the defaults and the tests
stay on loopback.

Several endpoints (a list, or one string of comma-separated endpoints): a client opens one link
to the first one that answers and fails over to another listed one when its router goes away;
a router listens on all of its ``listen`` endpoints and keeps a link to each ``connect``
endpoint (another router: the mesh). docs/deployment.md has the Zenoh behaviour behind this.
Why each setting: docs/zenoh.md (#loopback-only, #shared-memory, #size-limit).
"""
from __future__ import annotations

import json
import os
import socket
import time

from perception_common.transport.security import check_endpoint_security, client_tls, load_identity, router_tls

__all__ = ["DEFAULT_ROUTER_PORT", "DEFAULT_ROUTER_ENDPOINT", "MAX_MESSAGE_SIZE", "ROUTER_RETRY",
           "PROTOCOLS", "router_endpoint_from_env", "parse_endpoints", "client_config_json",
           "router_config_json", "client_config", "open_client", "router_config", "free_loopback_port"]

DEFAULT_ROUTER_PORT = 7447
DEFAULT_ROUTER_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}"
# Messages over the cap are dropped silently by Zenoh (docs/zenoh.md#size-limit): set it explicitly, the same
# on every side, and chunk anything that could exceed it (artifacts, sample uploads).
MAX_MESSAGE_SIZE = 16 * 1024 * 1024


# A router re-dials a lost router link at these intervals (Zenoh's default grows to 4 s): a
# building's robots get the cloud back within about a second of the link's return.
ROUTER_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2.0}
PROTOCOLS = ("tcp/", "tls/", "quic/", "unixsock-stream/")


def router_endpoint_from_env() -> str:
    return os.environ.get("FLEET_ROUTER", DEFAULT_ROUTER_ENDPOINT)


def parse_endpoints(spec: str | list[str] | tuple[str, ...] | None) -> list[str]:
    """``"tcp/a:7447,tcp/b:7447"`` or a list of such strings -> the endpoints, in order, each
    checked, duplicates dropped. None or empty -> $FLEET_ROUTER (itself may list several)."""
    items = [spec] if isinstance(spec, str) else list(spec or [])
    out: list[str] = []
    for item in items or [router_endpoint_from_env()]:
        for endpoint in str(item).split(","):
            endpoint = endpoint.strip()
            if endpoint and endpoint not in out:
                _check_endpoint(endpoint)
                out.append(endpoint)
    if not out:
        raise ValueError("no zenoh endpoint given")
    return out


def _check_endpoint(endpoint: str) -> None:
    if not endpoint.startswith(PROTOCOLS):
        raise ValueError("zenoh endpoint must be explicit tcp/<host>:<port>, tls/<host>:<port>, quic/<host>:<port> "
                         f"or unixsock-stream/<path>, got {endpoint!r}")


def _identity(credentials: str | None, endpoints: list[str]):
    identity = load_identity(credentials) if credentials else None
    for endpoint in endpoints:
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


def client_config_json(router_endpoint: str | list[str] | None = None, connect_timeout_ms: int = 10_000,
                       credentials: str | None = None) -> str:
    """JSON5 text of a client config that connects to one router and listens nowhere.
    ``router_endpoint``: one endpoint, a comma-separated string or a list (failover order).
    ``credentials``: an identity folder (mutual TLS; the endpoints must then be tls/ or quic/)."""
    endpoints = parse_endpoints(router_endpoint)
    identity = _identity(credentials, endpoints)
    cfg = _base("client")
    cfg["connect"] = {"endpoints": endpoints, "timeout_ms": connect_timeout_ms}
    if len(endpoints) > 1:
        # Zenoh retries the *first* endpoint until timeout_ms when retries are on and never tries
        # the next one; with no retry each endpoint is tried once, in order (open_client waits).
        cfg["connect"]["retry"] = {"period_init_ms": 0}
    cfg["listen"] = {"endpoints": []}
    if identity is not None:
        cfg["transport"]["link"]["tls"] = client_tls(identity)
    return json.dumps(cfg)


def router_config_json(listen_endpoint: str | list[str] | None = None, credentials: str | None = None,
                       access_control: dict | None = None, connect: list[str] | None = None,
                       lease_ms: int | None = None) -> str:
    """JSON5 text of a router config listening on explicit endpoints (one, comma-separated or a
    list). ``connect``: other routers' endpoints to keep a link to (re-dialled while down,
    ``ROUTER_RETRY``). ``credentials``: the router's identity folder (mutual TLS, on both its
    listening and its connecting side); ``access_control``: Zenoh's access_control section
    (fleet/security/access_control.py builds it from the issued identities). ``lease_ms``: how
    long a link may stay silent before it is closed (Zenoh's default: 10 s; a mesh router wants
    less: docs/deployment.md has what was measured when a link dies)."""
    listen = parse_endpoints(listen_endpoint)
    peers = parse_endpoints(connect) if connect else []
    identity = _identity(credentials, listen + peers)
    cfg = _base("router")
    cfg["listen"] = {"endpoints": listen}
    cfg["connect"] = {"endpoints": peers}
    if peers:
        cfg["connect"]["retry"] = dict(ROUTER_RETRY)
    if lease_ms is not None:
        if not 1000 <= int(lease_ms) <= 600_000:
            raise ValueError(f"lease_ms must be within 1000..600000, got {lease_ms}")
        cfg["transport"]["link"]["tx"] = {"lease": int(lease_ms)}
    if identity is not None:
        cfg["transport"]["link"]["tls"] = router_tls(identity, connects=bool(peers))
    if access_control is not None:
        cfg["access_control"] = access_control
    return json.dumps(cfg)


def client_config(router_endpoint: str | list[str] | None = None, connect_timeout_ms: int = 10_000,
                  credentials: str | None = None):
    import zenoh

    return zenoh.Config.from_json5(client_config_json(router_endpoint, connect_timeout_ms, credentials))


def open_client(router_endpoint: str | list[str] | None = None, connect_timeout_ms: int = 10_000,
                credentials: str | None = None, retry_s: float = 0.25):
    """An open client session (the caller closes it). With one endpoint Zenoh itself waits up to
    ``connect_timeout_ms`` for the router; with several, each is tried once in order per
    attempt, and attempts repeat every ``retry_s`` until ``connect_timeout_ms`` has passed."""
    import zenoh

    config_json = client_config_json(router_endpoint, connect_timeout_ms, credentials)
    if len(parse_endpoints(router_endpoint)) == 1:
        return zenoh.open(zenoh.Config.from_json5(config_json))
    deadline = time.monotonic() + max(0, connect_timeout_ms) / 1000.0
    while True:
        try:
            return zenoh.open(zenoh.Config.from_json5(config_json))
        except zenoh.ZError:
            if time.monotonic() + retry_s > deadline:
                raise
            time.sleep(retry_s)


def router_config(listen_endpoint: str | list[str] | None = None, credentials: str | None = None,
                  access_control: dict | None = None, connect: list[str] | None = None, lease_ms: int | None = None):
    import zenoh

    return zenoh.Config.from_json5(router_config_json(listen_endpoint, credentials, access_control, connect, lease_ms))


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
