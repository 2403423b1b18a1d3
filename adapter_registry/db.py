"""Engines and schema migration.

SQLite: WAL journal (readers never block the one writer), a busy timeout (a writer waits for
the lock instead of failing), foreign keys on, and write transactions opened with
``BEGIN IMMEDIATE`` so the write lock is taken up front: a deferred transaction that reads and
then writes can hit SQLITE_BUSY *without* waiting (its snapshot went stale), which is the
'database is locked' error other registries surface. Read transactions stay deferred.

PostgreSQL: ``postgresql://`` URLs use psycopg 3; writers rely on row locks.
"""
from __future__ import annotations

import os
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, inspect, text
from sqlalchemy.engine import make_url

from perception_common.private_files import private_dir, private_file

__all__ = ["normalize_url", "sqlite_path", "make_engine", "write_engine", "current_revision", "upgrade",
           "downgrade", "database_size_bytes", "MIGRATIONS_DIR", "HEAD_REVISION",
           "SQLITE_BUSY_TIMEOUT_S"]

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
HEAD_REVISION = "0005"
SQLITE_BUSY_TIMEOUT_S = 30.0
# Any 64-bit constant: the advisory lock that serializes concurrent migrations on PostgreSQL.
_PG_MIGRATION_LOCK = 0x666C656574726567


def normalize_url(url: str) -> str:
    """``postgresql://`` and ``postgres://`` mean psycopg 3 (the driver this project ships)."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix):]
    return url


def sqlite_path(url: str) -> Path | None:
    """The database file of a SQLite URL, None for other backends or in-memory databases."""
    u = make_url(normalize_url(url))
    if u.get_backend_name() != "sqlite" or not u.database or u.database == ":memory:":
        return None
    return Path(u.database)


def make_engine(url: str, *, synchronous: str = "FULL", echo: bool = False) -> Engine:
    """An engine with the registry's connection settings. Write transactions must be opened on
    ``engine.execution_options(sqlite_begin="IMMEDIATE")`` (see module docstring)."""
    url = normalize_url(url)
    u = make_url(url)
    if u.get_backend_name() == "sqlite":
        path = sqlite_path(url)
        if path is None:
            raise ValueError("in-memory SQLite is not supported: the registry is shared between processes")
        # SQLite creates the WAL and SHM files with the database file's mode (its unix VFS), so
        # a database made 0600 first keeps all three private, whatever the umask.
        private_file(private_dir(path.parent, own_existing=False) / path.name)
        engine = create_engine(url, echo=echo, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_S})
        _install_sqlite_hooks(engine, synchronous)
        return engine
    if u.get_backend_name() == "postgresql":
        # No pre-ping (one more round trip per checkout); reads retry once on a dead connection.
        return create_engine(url, echo=echo)
    raise ValueError(f"unsupported registry database {u.get_backend_name()!r}: use sqlite:/// or postgresql://")


def _install_sqlite_hooks(engine: Engine, synchronous: str) -> None:
    if synchronous.upper() not in ("OFF", "NORMAL", "FULL", "EXTRA"):
        raise ValueError(f"bad SQLite synchronous mode {synchronous!r}")

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        # Let SQLAlchemy's "begin" hook below emit BEGIN itself (pysqlite's own implicit
        # transaction handling would send a deferred BEGIN at the wrong moment).
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout = {int(SQLITE_BUSY_TIMEOUT_S * 1000)}")
        cur.execute("PRAGMA journal_mode = WAL")
        cur.execute(f"PRAGMA synchronous = {synchronous.upper()}")
        cur.execute("PRAGMA foreign_keys = ON")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn):
        mode = conn.get_execution_options().get("sqlite_begin", "DEFERRED")
        conn.exec_driver_sql(f"BEGIN {mode}")


def write_engine(engine: Engine) -> Engine:
    """The same engine (same pool) whose transactions take the write lock immediately."""
    return engine.execution_options(sqlite_begin="IMMEDIATE") if engine.dialect.name == "sqlite" else engine


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        if not inspect(conn).has_table("alembic_version"):
            return None
        return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()


def _alembic_config(connection=None):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.attributes["connection"] = connection
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Migrate the schema to ``revision`` (default: the newest). Safe to call from many
    processes at once: upgraders serialize on the database's write lock and the later ones
    find nothing left to do."""
    if revision in ("head", HEAD_REVISION) and current_revision(engine) == HEAD_REVISION:
        return  # fast path: every open of the store comes here
    from alembic import command

    with write_engine(engine).begin() as conn:
        if engine.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK})
        command.upgrade(_alembic_config(conn), revision)


def downgrade(engine: Engine, revision: str) -> None:
    from alembic import command

    with write_engine(engine).begin() as conn:
        if engine.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK})
        command.downgrade(_alembic_config(conn), revision)


def database_size_bytes(engine: Engine) -> int:
    """Bytes on disk: the SQLite file plus its WAL, or pg_database_size on PostgreSQL."""
    if engine.dialect.name == "sqlite":
        path = sqlite_path(str(engine.url))
        assert path is not None
        return sum(os.path.getsize(p) for p in (path, Path(f"{path}-wal")) if p.exists())
    with engine.connect() as conn:
        return int(conn.execute(text("SELECT pg_database_size(current_database())")).scalar_one())
