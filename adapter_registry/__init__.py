"""Versioned per-robot adapters: SQLAlchemy store (SQLite by default, PostgreSQL at scale),
content-addressed artifact store, aliases with history, adaptation jobs with leases.

Self-contained: imports no other package of this project."""

__all__ = ["open_store", "SqlAlchemyAdapterStore"]
# The registry every command opens unless told otherwise (`fleet registry` reads
# $FLEET_REGISTRY_URL first); `fleet orchestrator` and `fleet worker` default to it too.
DEFAULT_URL = "sqlite:///fleet-data/registry.db"


def __getattr__(name: str):  # noqa: ANN202 - lazy, so `import adapter_registry.cli` stays light
    if name in __all__:
        # lazy: adapter_registry imports this module (an import cycle)
        from adapter_registry import sqlalchemy_store

        return getattr(sqlalchemy_store, name)
    raise AttributeError(f"module 'adapter_registry' has no attribute {name!r}")
