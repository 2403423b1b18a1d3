"""Fetching a robot's adapter from the orchestrator: chunked requests on
``keys.adapter_fetch(robot)`` through the one request helper, the bytes verified against the
announced sha256 (the fleet signature is checked by the agent's trust, robot_agent/adapter_trust.py);
and the version's ONNX the same way on ``keys.adapter_onnx(robot)`` (``fetch_onnx``: exported
and stored by the worker; its digest is in the version's signature)."""
from __future__ import annotations

import hashlib
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from perception_common.transport import keys, wire
from perception_common.transport.request import request
from robot_agent.adapter_cache import CachedAdapter

__all__ = ["CHUNKS_IN_FLIGHT", "AdapterFetchError", "fetch_adapter", "fetch_head", "fetch_onnx", "resolve"]

CHUNKS_IN_FLIGHT = 2  # chunk requests of one file out at once


class AdapterFetchError(wire.CodedError, RuntimeError):
    """An adapter that could not be fetched or verified (the orchestrator's code, or
    ``checksum`` / ``conflict`` / ``unreachable`` here)."""

    def __init__(self, code: str, message: str):
        super().__init__(code, message, f"{code}: {message}")


def fetch_adapter(session: Any, robot_id: str, ref: str = "champion", chunk_size: int = 1 << 20,
                  timeout_s: float = 10.0, retries: int = 3, cancel: threading.Event | None = None,
                  version: int | None = None) -> CachedAdapter:
    """Fetch an adapter from the orchestrator in chunks and verify its sha256; no retry starts
    once ``cancel`` is set; ``version``: exactly that version (``ref`` then only names it in
    messages). Raises AdapterFetchError ('not_found', 'unreachable', 'checksum', ...)."""
    first, data = _fetch_chunks(session, keys.adapter_fetch(robot_id), robot_id, ref if version is None else str(version),
                                chunk_size, timeout_s, retries, cancel, pinned=version)
    return CachedAdapter(first.version, first.sha256, data, {"metrics": first.metrics or {}, "signature": first.signature})


def fetch_head(session: Any, robot_id: str, ref: str = "champion", timeout_s: float = 10.0, retries: int = 3,
               cancel: threading.Event | None = None) -> wire.AdapterChunk:
    """Chunk 0 of what ``ref`` names now, one byte long: its version, sha256, size and signature.
    Raises AdapterFetchError ('not_found' when there is no such alias yet)."""
    first = _ask(session, keys.adapter_fetch(robot_id), robot_id, ref, 0, 1, None, timeout_s, retries, cancel)
    if first.robot_id != robot_id:
        raise AdapterFetchError("conflict", f"asked for {ref!r} of {robot_id!r}, got {first.robot_id!r}'s")
    return first


def resolve(session: Any, robot_id: str, ref: str = "champion", timeout_s: float = 10.0, retries: int = 3,
            cancel: threading.Event | None = None) -> tuple[int, str]:
    """(version, sha256) that ``ref`` names now (``fetch_head``)."""
    first = fetch_head(session, robot_id, ref, timeout_s, retries, cancel)
    return first.version, first.sha256


def fetch_onnx(session: Any, robot_id: str, version: int, chunk_size: int = 1 << 20, timeout_s: float = 10.0,
               retries: int = 3, cancel: threading.Event | None = None, digest_only: bool = False) -> tuple[str, bytes] | None:
    """(sha256, bytes) of version ``version``'s ONNX, verified against that sha256; None when the
    version has none (the orchestrator's 'not_found'). ``digest_only``: ask for one byte of it,
    for the digest alone (b"" then; the torch path still needs it to check the signature).
    Raises AdapterFetchError."""
    try:
        if digest_only:
            first = _ask(session, keys.adapter_onnx(robot_id), robot_id, str(version), 0, 1, version, timeout_s, retries, cancel)
            return first.sha256, b""
        first, data = _fetch_chunks(session, keys.adapter_onnx(robot_id), robot_id, str(version), chunk_size, timeout_s,
                                    retries, cancel, pinned=version)
    except AdapterFetchError as e:
        if e.code == "not_found":
            return None
        raise
    return first.sha256, data


def _ask(session: Any, key: str, robot_id: str, ref: str, index: int, chunk_size: int, version: int | None,
         timeout_s: float, retries: int, cancel: threading.Event | None) -> wire.AdapterChunk:
    return request(session, key, wire.AdapterFetchRequest(robot_id, ref, index, chunk_size, version),
                   wire.AdapterChunk, timeout_s=timeout_s, attempts=retries, retry_codes=("busy", "internal"),
                   error_type=AdapterFetchError, unreachable=f"no orchestrator answers on {key}", cancel=cancel)


def _fetch_chunks(session: Any, key: str, robot_id: str, ref: str, chunk_size: int, timeout_s: float, retries: int,
                  cancel: threading.Event | None, pinned: int | None = None) -> tuple[wire.AdapterChunk, bytes]:
    """(chunk 0, the whole file verified against chunk 0's sha256)."""

    def ask(index: int, version: int | None) -> wire.AdapterChunk:
        return _ask(session, key, robot_id, ref, index, chunk_size, version, timeout_s, retries, cancel)

    first = ask(0, pinned)
    if first.robot_id != robot_id or (pinned is not None and first.version != pinned):
        raise AdapterFetchError("conflict", f"asked for {ref!r} of {robot_id!r}, got v{first.version} of {first.robot_id!r}")
    parts = [first.data]
    if first.n_chunks > 1:
        # a few chunks in flight: one travels while the orchestrator reads the next (its
        # callbacks run one at a time, so more would only queue there)
        with ThreadPoolExecutor(CHUNKS_IN_FLIGHT, thread_name_prefix="adapter-chunks") as pool:
            for c in pool.map(lambda i: ask(i, first.version), range(1, first.n_chunks)):
                if c.version != first.version or c.sha256 != first.sha256:
                    raise AdapterFetchError("conflict", "adapter changed during the fetch")
                parts.append(c.data)
    data = b"".join(parts)
    if len(data) != first.total_size or hashlib.sha256(data).hexdigest() != first.sha256:
        raise AdapterFetchError("checksum", f"adapter v{first.version}: fetched bytes do not match sha256 {first.sha256[:12]}")
    return first, data
