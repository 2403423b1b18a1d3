"""Versioned per-robot adapters: SQLAlchemy store (SQLite by default, PostgreSQL at scale),
content-addressed artifact store, aliases with history, adaptation jobs with leases.

Self-contained: imports no other package of this project."""

__all__ = ["open_store", "SqlAlchemyAdapterStore"]


def __getattr__(name: str):  # noqa: ANN202 - lazy, so `import adapter_registry.cli` stays light
    # lazy: the store loads SQLAlchemy, which importing the package does not
    if name == "open_store":
        from adapter_registry import opening

        return opening.open_store
    if name == "SqlAlchemyAdapterStore":
        from adapter_registry import sqlalchemy_store

        return sqlalchemy_store.SqlAlchemyAdapterStore
    raise AttributeError(f"module 'adapter_registry' has no attribute {name!r}")
