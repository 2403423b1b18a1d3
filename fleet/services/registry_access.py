"""The registry as the services open it: the orchestrator, the worker, the demo and
`fleet credentials sign` each open it from their registry URL and ``artifact_root`` setting.
Both openers load SQLAlchemy only when called; on one database URL the stores they open share
one engine (adapter_registry/engines.py), which the last ``close()`` disposes."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from adapter_registry import DEFAULT_URL
from perception_common.config import setting
from perception_common.transport.zenoh_config import DEFAULT_ROUTER_ENDPOINT

if TYPE_CHECKING:
    from adapter_registry.store import AdapterStore
    from fleet.security.signatures import SignatureStore

__all__ = ["RegistryServiceConfig", "open_registry", "open_signatures"]


@dataclass
class RegistryServiceConfig:
    """What the orchestrator's and the worker's settings start with: the router they join and
    the registry they open."""
    router: str = setting(DEFAULT_ROUTER_ENDPOINT, "Zenoh router endpoint(s), comma-separated: failover order", repeatable=True)
    registry_url: str = setting(DEFAULT_URL, "registry database URL (sqlite:///PATH or postgresql://...)")
    artifact_root: str = setting("fleet-data/artifacts", 'a folder, or "registry" / a database URL: blobs in the database (no shared folder)')


def open_registry(url: str, artifact_root: str) -> AdapterStore:
    """The adapter store at ``url`` with the artifact store ``artifact_root`` names."""
    from adapter_registry.opening import open_store

    return open_store(url, artifact_root)


def open_signatures(artifact_root: str, registry_url: str) -> SignatureStore:
    """The signature store that goes with that artifact store (a folder or the database)."""
    from adapter_registry.opening import open_signature_store

    return open_signature_store(artifact_root, registry_url)
