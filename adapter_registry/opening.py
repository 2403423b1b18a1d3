"""Opening the registry from settings: the registry URL and an ``artifact_root`` become an
adapter store with its artifact store, and the signature store that goes with them.

The openers live here, not beside the stores they open, so the stores never import their own
factory (``db_artifacts`` imports ``artifacts``; this module imports both).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from adapter_registry import DEFAULT_URL, db
from adapter_registry.artifacts import ArtifactStore, LocalArtifactStore
from adapter_registry.db_artifacts import DatabaseArtifactStore
from adapter_registry.db_signatures import DatabaseSignatureStore
from adapter_registry.signatures import LocalSignatureStore
from adapter_registry.sqlalchemy_store import SqlAlchemyAdapterStore

__all__ = ["open_store", "open_artifact_store", "open_signature_store", "default_url",
           "default_artifact_root", "is_database_spec", "database_url", "REGISTRY_DATABASE"]

# ``artifact_root`` values that name a database instead of a folder (open_artifact_store).
REGISTRY_DATABASE = "registry"
_DATABASE_PREFIXES = ("sqlite:///", "postgresql://", "postgres://", "postgresql+psycopg://")


def is_database_spec(spec: str | os.PathLike[str]) -> bool:
    """Whether an ``artifact_root`` setting names a database ("registry" or a URL)."""
    return isinstance(spec, str) and (spec == REGISTRY_DATABASE or spec.startswith(_DATABASE_PREFIXES))


def database_url(spec: str, registry_url: str) -> str:
    """The database URL an ``artifact_root`` database setting names ("registry": the registry's)."""
    return registry_url if spec == REGISTRY_DATABASE else spec


def open_artifact_store(spec: str | os.PathLike[str], registry_url: str, *,
                        sqlite_synchronous: str | None = None) -> ArtifactStore:
    """The artifact store an ``artifact_root`` setting names: ``"registry"`` (blobs in the
    registry database itself), a database URL (``sqlite:///...``, ``postgresql://...``), or a
    folder (``LocalArtifactStore``; shared only by processes that see that folder).
    ``sqlite_synchronous``: as the registry's (adapter_registry/engines.py)."""
    if is_database_spec(spec):
        return DatabaseArtifactStore(database_url(str(spec), registry_url), sqlite_synchronous=sqlite_synchronous)
    return LocalArtifactStore(spec)


def open_signature_store(artifact_root: str | Path, registry_url: str = "") -> LocalSignatureStore | DatabaseSignatureStore:
    """The signature store that goes with the artifact store ``artifact_root`` names."""
    if is_database_spec(artifact_root):
        return DatabaseSignatureStore(database_url(str(artifact_root), registry_url))
    return LocalSignatureStore(artifact_root)


def default_url() -> str:
    return os.environ.get("FLEET_REGISTRY_URL") or DEFAULT_URL


def default_artifact_root(url: str) -> Path:
    env = os.environ.get("FLEET_ARTIFACT_ROOT")
    if env:
        return Path(env)
    path = db.sqlite_path(url)
    return path.parent / "artifacts" if path is not None else Path("fleet-data/artifacts")


def open_store(url: str | None = None, artifact_root: str | os.PathLike[str] | None = None, *,
               artifact_store: ArtifactStore | None = None, **kwargs: Any) -> SqlAlchemyAdapterStore:
    """Open (creating or upgrading the schema to the newest migration) the registry at ``url``
    (default: $FLEET_REGISTRY_URL, else ``DEFAULT_URL``, sqlite:///fleet-data/registry.db) with
    artifacts under ``artifact_root`` (default: $FLEET_ARTIFACT_ROOT, else ``artifacts/`` beside a SQLite file,
    else fleet-data/artifacts)."""
    url = db.normalize_url(url or default_url())
    if artifact_store is not None:
        return SqlAlchemyAdapterStore(url, artifact_store, **kwargs)
    # a folder, or "registry" / a database URL (adapter_registry/db_artifacts.py)
    # the same SQLite mode: with the blobs in the registry database both stores share one engine
    artifacts = open_artifact_store(artifact_root if artifact_root is not None else default_artifact_root(url), url,
                                    sqlite_synchronous=kwargs.get("sqlite_synchronous"))
    try:
        return SqlAlchemyAdapterStore(url, artifacts, **kwargs)
    except BaseException:
        artifacts.close()  # its lease on the engine, when the blobs are in the database
        raise
