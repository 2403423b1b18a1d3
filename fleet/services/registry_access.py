"""The registry as the services open it: the orchestrator, the worker, the demo and
`fleet credentials sign` each open it from their registry URL and ``artifact_root`` setting.
Both openers load SQLAlchemy only when called; on one database URL the stores they open share
one engine (adapter_registry/engines.py), which the last ``close()`` disposes."""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from adapter_registry.store import AdapterStore
    from fleet.security.signatures import SignatureStore

__all__ = ["open_registry", "open_signatures"]


def open_registry(url: str, artifact_root: str) -> AdapterStore:
    """The adapter store at ``url`` with the artifact store ``artifact_root`` names."""
    from adapter_registry.opening import open_store

    return open_store(url, artifact_root)


def open_signatures(artifact_root: str, registry_url: str) -> SignatureStore:
    """The signature store that goes with that artifact store (a folder or the database)."""
    from adapter_registry.opening import open_signature_store

    return open_signature_store(artifact_root, registry_url)
