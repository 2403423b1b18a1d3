"""The registry as the services open it: the orchestrator, the worker, the demo and
`fleet credentials sign` each open it from their registry URL and ``artifact_root`` setting."""
from __future__ import annotations

from typing import Any


def open_registry(url: str, artifact_root: str) -> Any:
    # lazy: loads SQLAlchemy, which importing this module does not
    from adapter_registry import open_store

    return open_store(url, artifact_root)


def open_signatures(artifact_root: str, registry_url: str) -> Any:
    # lazy: loads SQLAlchemy, which importing this module does not
    from adapter_registry.opening import open_signature_store

    return open_signature_store(artifact_root, registry_url)
