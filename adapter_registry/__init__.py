"""Versioned per-robot adapters: SQLAlchemy store (SQLite by default, PostgreSQL at scale),
content-addressed artifact store, aliases with history, adaptation jobs with leases.

Open a registry with ``adapter_registry.opening.open_store``. Self-contained: imports no other
package of this project, and importing the package itself loads nothing (no SQLAlchemy)."""

__all__ = ["DEFAULT_URL"]

# The registry every command opens unless told otherwise (`fleet registry` reads
# $FLEET_REGISTRY_URL first); `fleet orchestrator` and `fleet worker` default to it too.
DEFAULT_URL = "sqlite:///fleet-data/registry.db"
