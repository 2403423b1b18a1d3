"""Exactly one version per adaptation job, on SQLite and PostgreSQL: registering again with the
same job id (a rerun after the worker died between registering and completing) returns the
version already registered; concurrent registrations of one job from several threads, each with
its own store, still leave one version; a database at revision 0002 with data upgrades."""
from __future__ import annotations

import threading

import pytest
from sqlalchemy import inspect

from adapter_registry import db, errors
from adapter_registry.opening import open_store

try:
    from registry_fixtures import clock, insert_old_version, make_artifact, make_metrics, register, registry_url, store
except ImportError:  # tests/ imported as a package
    from tests.registry_fixtures import (  # noqa: F401
        clock,
        insert_old_version,
        make_artifact,
        make_metrics,
        register,
        registry_url,
        store,
    )


def test_registering_a_job_twice_returns_its_first_version(store):
    store.ensure_robot("r1")
    job = store.jobs.enqueue("r1", {"upload": "/nowhere"})
    assert store.version_for_job(job.id) is None
    first = register(store, "r1", 1, job_id=job.id)
    store.set_alias("r1", "champion", first.version)
    again = register(store, "r1", 2, adapted_map=0.9, job_id=job.id)  # other bytes, other metrics
    assert (again.version, again.artifact_sha256, again.metrics) == (first.version, first.artifact_sha256, first.metrics)
    assert again.job_id == job.id and again.aliases == ("champion",)
    assert store.list_versions("r1").total == 1
    assert store.get_robot("r1").last_version == 1  # the counter did not move either
    found = store.version_for_job(job.id)
    assert found.version == first.version and found.job_id == job.id and found.aliases == ("champion",)
    assert store.resolve("r1/1").job_id == job.id
    assert register(store, "r1", 3).job_id is None  # versions registered by hand have no job
    assert register(store, "r1", 4).version == 3


def test_a_job_id_belongs_to_one_robot(store):
    for r in ("r1", "r2"):
        store.ensure_robot(r)
    register(store, "r1", 1, job_id=7)
    with pytest.raises(errors.InvalidInput, match="robot 'r1'"):
        register(store, "r2", 2, job_id=7)
    assert store.list_versions("r2").total == 0
    for bad in (0, -1, True, "7"):
        with pytest.raises(errors.InvalidInput):
            register(store, "r1", 3, job_id=bad)


def test_concurrent_registrations_of_one_job_leave_one_version(registry_url, tmp_path):
    n = 6
    stores = [open_store(registry_url, tmp_path / "artifacts") for _ in range(n)]
    try:
        stores[0].ensure_robot("r1")
        barrier = threading.Barrier(n)
        got: list = [None] * n

        def attempt(i: int) -> None:
            barrier.wait(timeout=30)
            got[i] = stores[i].register_version("r1", make_artifact(i), metrics=make_metrics(0.5, 0.7), job_id=42).version

        threads = [threading.Thread(target=attempt, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert got == [got[0]] * n and got[0] is not None
        assert stores[0].list_versions("r1").total == 1
    finally:
        for s in stores:
            s.close()


def test_database_at_0002_upgrades_and_keeps_its_versions(registry_url, tmp_path):
    engine = db.make_engine(registry_url)
    try:
        db.upgrade(engine, "0002")
        insert_old_version(engine, "old", "0" * 64)
        with open_store(registry_url, tmp_path / "artifacts") as s:
            assert db.current_revision(s.engine) == db.HEAD_REVISION
            assert s.resolve("old/1").job_id is None
            assert register(s, "old", 5, job_id=3).version == 2
            assert register(s, "old", 6, job_id=3).version == 2
        assert "ix_adapter_versions_job_id" in {i["name"] for i in inspect(engine).get_indexes("adapter_versions")}
        db.downgrade(engine, "0002")
        assert "job_id" not in {c["name"] for c in inspect(engine).get_columns("adapter_versions")}
    finally:
        engine.dispose()
