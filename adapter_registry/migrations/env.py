"""Alembic environment. The registry runs migrations programmatically
(``adapter_registry.db.upgrade``), handing over an open connection whose transaction it already
began (BEGIN IMMEDIATE on SQLite, an advisory lock on PostgreSQL) so concurrent upgraders
serialize. Running ``alembic`` from the command line with ``-x url=...`` also works."""
from __future__ import annotations

from alembic import context
from sqlalchemy import create_engine

from adapter_registry.models import Base

config = context.config
target_metadata = Base.metadata


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
        with context.begin_transaction():
            context.run_migrations()
        return
    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option("sqlalchemy.url")
    if not url:
        raise SystemExit("no database URL: pass -x url=... or run through adapter_registry.db.upgrade")
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            context.configure(connection=conn, target_metadata=target_metadata, render_as_batch=True)
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    raise SystemExit("offline (SQL script) mode is not supported; run migrations against a database")
run_migrations_online()
