"""Alembic migrations on SQLite and PostgreSQL: an empty database goes to head; a database
created (with data) by the previous migration is upgraded and keeps working; downgrade works;
the ORM models describe exactly what the migrations build."""
from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text

from adapter_registry import db
from adapter_registry.models import Base
from adapter_registry.opening import open_store

try:
    from registry_fixtures import insert_old_version, register, registry_url
except ImportError:  # tests/ imported as a package
    from tests.registry_fixtures import insert_old_version, register, registry_url  # noqa: F401

TABLES = {"robots", "base_models", "adapter_versions", "aliases", "alias_history", "jobs", "alembic_version"}


@pytest.fixture
def engine(registry_url):
    e = db.make_engine(registry_url)
    yield e
    e.dispose()


def test_empty_database_migrates_to_head(engine):
    assert db.current_revision(engine) is None
    db.upgrade(engine)
    assert db.current_revision(engine) == db.HEAD_REVISION
    assert TABLES <= set(inspect(engine).get_table_names())
    db.upgrade(engine)  # idempotent
    assert db.current_revision(engine) == db.HEAD_REVISION


def test_models_match_the_migrations(engine):
    db.upgrade(engine)
    with engine.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diffs == []


def test_database_from_previous_migration_is_upgraded_with_its_data(engine, registry_url, tmp_path):
    db.upgrade(engine, "0001")
    assert db.current_revision(engine) == "0001"
    assert "last_version" not in {c["name"] for c in inspect(engine).get_columns("robots")}
    # Rows as revision 0001's code wrote them (version numbers from MAX + 1, no counter).
    now = "2025-06-01 12:00:00"
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO robots (id, environment, tags, created) VALUES "
                          "('old-robot', 'lab', '{}', :t), ('idle-robot', NULL, '{}', :t)"), {"t": now})
        for n in (1, 2, 3):
            conn.execute(text("INSERT INTO adapter_versions (robot_id, version, config, metrics, artifact_sha256, "
                              "artifact_size, artifact_uri, created) VALUES ('old-robot', :n, '{}', :m, :sha, 10, "
                              "'file:///gone', :t)"), {"n": n, "m": '{"adapted": {"map": 0.5}}', "sha": f"{n:064d}",
                                                      "t": now})
        conn.execute(text("INSERT INTO aliases (robot_id, name, version, updated) VALUES ('old-robot', 'champion', 3, :t)"),
                     {"t": now})
        conn.execute(text("INSERT INTO jobs (robot_id, state, payload, attempts, max_attempts, progress, created, "
                          "updated) VALUES ('old-robot', 'queued', '{}', 0, 3, 0.0, :t, :t)"), {"t": now})

    with open_store(registry_url, tmp_path / "artifacts") as s:  # opening upgrades to head
        assert db.current_revision(s.engine) == db.HEAD_REVISION
        assert s.get_robot("old-robot").last_version == 3  # backfilled from the stored versions
        assert s.get_robot("idle-robot").last_version == 0
        assert s.resolve("old-robot").version == 3
        assert s.resolve("old-robot/1").metrics == {"adapted": {"map": 0.5}}
        assert register(s, "old-robot", 7).version == 4
        assert s.jobs.claim("w1").robot_id == "old-robot"
    assert "ix_jobs_state_lease_expiry" in {i["name"] for i in inspect(engine).get_indexes("jobs")}


def test_downgrade_and_upgrade_again(engine, registry_url, tmp_path):
    with open_store(registry_url, tmp_path / "artifacts") as s:
        s.ensure_robot("r1")
        register(s, "r1", 1)
    db.downgrade(engine, "0001")
    assert db.current_revision(engine) == "0001"
    with engine.connect() as conn:
        assert conn.execute(text("SELECT version FROM adapter_versions")).scalar() == 1  # data survived
    db.upgrade(engine)
    with open_store(registry_url, tmp_path / "artifacts") as s:
        assert register(s, "r1", 2).version == 2
    db.downgrade(engine, "base")
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}


def test_database_at_0004_gains_dataset_lineage(engine, registry_url, tmp_path):
    db.upgrade(engine, "0004")
    assert "datasets" not in set(inspect(engine).get_table_names())
    insert_old_version(engine, "old-robot", "1" * 64, environment="lab", created="2026-12-01 12:00:00")  # as 0004's code wrote it
    with open_store(registry_url, tmp_path / "artifacts") as s:
        assert db.current_revision(s.engine) == db.HEAD_REVISION
        assert s.datasets.of_robot("old-robot") == []  # the versions before lineage have none
        assert s.datasets.of_version("old-robot", 1) == []
        d = s.datasets.record("old-robot", "c" * 64, n_images=4, boxes_per_class={"closed": 4}, heldout=[2], blobs=[])
        s.datasets.link_version("old-robot", 1, [d.id])
        assert s.datasets.of_version("old-robot", 1) == [d]
    db.downgrade(engine, "0004")
    assert not {"datasets", "version_datasets"} & set(inspect(engine).get_table_names())
