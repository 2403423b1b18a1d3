"""Fixtures and helpers of the adapter-registry tests (imported by tests/test_registry*.py).

Every registry test runs on SQLite (a file in tmp_path) and on PostgreSQL. The PostgreSQL
variant needs FLEET_TEST_POSTGRES_URL (``.ci/run`` starts a local server and sets it; by hand:
``export FLEET_TEST_POSTGRES_URL=$(.ci/postgres.sh start)``) and is skipped otherwise. Each
PostgreSQL test gets its own schema (via the connection's search_path), dropped afterwards.
Bodies of spawned processes live in tests/registry_procs.py (light imports).
"""
from __future__ import annotations

import os
import uuid
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from safetensors.numpy import save
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from adapter_registry.db import normalize_url, sqlite_path
from adapter_registry.opening import open_store

PG_ENV = "FLEET_TEST_POSTGRES_URL"
BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]


def _pg_schema_url(base: str, schema: str) -> str:
    u = make_url(normalize_url(base)).update_query_dict({"options": f"-csearch_path={schema}"})
    return u.render_as_string(hide_password=False)


@pytest.fixture(params=BACKENDS)
def registry_url(request, tmp_path):
    """A URL of an empty registry database: SQLite file or a fresh PostgreSQL schema."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path}/registry.db"
        return
    base = os.environ.get(PG_ENV)
    if not base:
        pytest.skip(f"{PG_ENV} not set (run .ci/run, or export {PG_ENV}=$(.ci/postgres.sh start))")
    schema = f"t_{uuid.uuid4().hex[:16]}"
    admin = create_engine(normalize_url(base))
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    try:
        yield _pg_schema_url(base, schema)
    finally:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        admin.dispose()


class FakeClock:
    """A settable clock for lease tests (no sleeping)."""

    def __init__(self) -> None:
        self.now = datetime(2026, 1, 1, tzinfo=UTC)

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += timedelta(seconds=seconds)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def store(registry_url, tmp_path, clock, migrated_registry):
    path = sqlite_path(registry_url)
    if path is not None:  # the schema from the session's migrated copy (conftest)
        migrated_registry(path)
    s = open_store(registry_url, tmp_path / "artifacts", clock=clock)
    try:
        yield s
    finally:
        s.close()


def make_artifact(seed: int, n: int = 16) -> bytes:
    """A small, real safetensors file whose bytes depend on ``seed``."""
    rng = np.random.default_rng(seed)
    return save({"head.weight": rng.standard_normal((n, 4)).astype(np.float32),
                 "head.bias": np.full((4,), seed, np.float32)}, metadata={"seed": str(seed)})


def make_metrics(tasknet_map: float, adapted_map: float) -> dict:
    def entry(m: float) -> dict:
        return {"map": m, "map_full": m * 0.9, "tp": 10, "fp": 2, "bfd": 1}

    return {"tasknet": entry(tasknet_map), "adapted": entry(adapted_map)}


def register(store, robot_id: str, seed: int, adapted_map: float = 0.7, **kw):
    return store.register_version(robot_id, make_artifact(seed), metrics=make_metrics(0.5, adapted_map),
                                  config={"lr": 0.001, "epochs": seed}, dataset_fingerprint=f"fp-{seed}", **kw)


def insert_old_version(engine, robot_id: str, sha256: str, environment: str | None = None,
                       created: str = "2026-06-01 12:00:00") -> None:
    """A robot with version 1, as the code of an old schema revision wrote them (SQL on the
    columns every revision has): the rows that a migration test upgrades."""
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO robots (id, environment, tags, created, last_version) VALUES (:id, :env, '{}', :t, 1)"),
                     {"id": robot_id, "env": environment, "t": created})
        conn.execute(text("INSERT INTO adapter_versions (robot_id, version, config, metrics, artifact_sha256, artifact_size, "
                          "artifact_uri, created) VALUES (:id, 1, '{}', '{}', :sha, 10, 'file:///gone', :t)"),
                     {"id": robot_id, "sha": sha256, "t": created})
