"""Fetching a robot's adapter from the orchestrator: chunked requests on
``keys.adapter_fetch(robot)`` through the one request helper, the bytes verified against the
announced sha256 (the fleet signature is checked by the agent's trust, robot_agent/adapter_trust.py)."""
from __future__ import annotations

import hashlib
import threading
from typing import Any

from perception_common.transport import keys, wire
from perception_common.transport.request import request
from robot_agent.adapter_cache import CachedAdapter

__all__ = ["AdapterFetchError", "fetch_adapter"]


class AdapterFetchError(wire.CodedError, RuntimeError):
    """An adapter that could not be fetched or verified (the orchestrator's code, or
    ``checksum`` / ``conflict`` / ``unreachable`` here)."""

    def __init__(self, code: str, message: str):
        super().__init__(code, message, f"{code}: {message}")


def fetch_adapter(session: Any, robot_id: str, ref: str = "champion", chunk_size: int = 1 << 20,
                  timeout_s: float = 10.0, retries: int = 3, cancel: threading.Event | None = None) -> CachedAdapter:
    """Fetch an adapter from the orchestrator in chunks and verify its sha256; no retry starts
    once ``cancel`` is set. Raises AdapterFetchError ('not_found', 'unreachable', 'checksum', ...)."""
    key = keys.adapter_fetch(robot_id)

    def ask(index: int, version: int | None) -> wire.AdapterChunk:
        return request(session, key, wire.AdapterFetchRequest(robot_id, ref, index, chunk_size, version),
                       wire.AdapterChunk, timeout_s=timeout_s, attempts=retries, retry_codes=("busy", "internal"),
                       error_type=AdapterFetchError, unreachable=f"no orchestrator answers on {key}", cancel=cancel)

    first = ask(0, None)
    parts = [first.data]
    for i in range(1, first.n_chunks):
        c = ask(i, first.version)
        if c.version != first.version or c.sha256 != first.sha256:
            raise AdapterFetchError("conflict", "adapter changed during the fetch")
        parts.append(c.data)
    data = b"".join(parts)
    if len(data) != first.total_size or hashlib.sha256(data).hexdigest() != first.sha256:
        raise AdapterFetchError("checksum", f"adapter v{first.version}: fetched bytes do not match sha256 {first.sha256[:12]}")
    return CachedAdapter(first.version, first.sha256, data, {"metrics": first.metrics or {}, "signature": first.signature})
