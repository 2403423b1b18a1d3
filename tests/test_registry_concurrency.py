"""Several processes at once (multiprocessing 'spawn'), on SQLite and PostgreSQL: version
numbering under concurrent writers that also race through the first migration and the
robot's creation, and atomic job claiming by two workers."""
from __future__ import annotations

import multiprocessing as mp
import os
import sqlite3
import threading
from concurrent.futures import ProcessPoolExecutor
from multiprocessing.managers import SyncManager
from types import SimpleNamespace

import pytest

from adapter_registry.opening import open_store
from perception_common.runtime.child_processes import die_with_parent

try:
    from registry_fixtures import register, registry_url
    from registry_procs import claim_proc, register_proc, tiny_safetensors, warm
except ImportError:  # tests/ imported as a package
    from tests.registry_fixtures import register, registry_url  # noqa: F401
    from tests.registry_procs import claim_proc, register_proc, tiny_safetensors, warm

WRITERS, PER_WRITER = 3, 5


@pytest.fixture(scope="module")
def pool():
    """Spawned worker processes shared by this module's tests (and a manager for the barriers
    that start them together): starting Python and importing SQLAlchemy is the slow part of a
    child, so it is paid once, not per test."""
    ctx = mp.get_context("spawn")
    # every child goes with this process if the run is killed (perception_common/runtime/child_processes.py)
    parent = (os.getpid(),)
    manager = SyncManager(ctx=ctx)
    manager.start(die_with_parent, parent)
    with manager, ProcessPoolExecutor(max_workers=WRITERS, mp_context=ctx, initializer=die_with_parent, initargs=parent) as ex:
        ready = manager.Barrier(WRITERS)
        pids = {f.result(timeout=120) for f in [ex.submit(warm, ready) for _ in range(WRITERS)]}
        assert len(pids) == WRITERS
        yield SimpleNamespace(executor=ex, manager=manager)


def _together(pool, fn, args_list):
    """Run ``fn(*args, start)`` for each args at once: every task waits at ``start`` (a barrier
    of all of them) before it begins."""
    start = pool.manager.Barrier(len(args_list))
    futures = [pool.executor.submit(fn, *args, start) for args in args_list]
    return [f.result(timeout=120) for f in futures]


def test_concurrent_writers_get_distinct_increasing_version_numbers(pool, registry_url, tmp_path):
    # The database is empty: the writers also race to create the schema and the robot.
    art = str(tmp_path / "artifacts")
    results = _together(pool, register_proc, [(registry_url, art, "shared-robot", PER_WRITER, 100 * w)
                                              for w in range(WRITERS)])
    assert len({pid for pid, _ in results}) >= 2  # really several processes
    got = [numbers for _, numbers in results]
    numbers = [n for per_writer in got for n in per_writer]
    assert sorted(numbers) == list(range(1, WRITERS * PER_WRITER + 1))  # no duplicates, no gaps
    assert all(seq == sorted(seq) for seq in got)  # increasing within each writer

    with open_store(registry_url, art) as s:
        page = s.list_versions("shared-robot", page_size=100)
        assert page.total == WRITERS * PER_WRITER
        assert s.get_robot("shared-robot").last_version == WRITERS * PER_WRITER
        for v in page.items:
            assert s.read_artifact(v) == tiny_safetensors(v.config["seed"])  # every blob intact and its own


def test_two_workers_never_claim_the_same_job(pool, registry_url, tmp_path):
    art = str(tmp_path / "artifacts")
    with open_store(registry_url, art) as s:
        s.ensure_robot("r1")
        ids = [s.jobs.enqueue("r1", {"i": i}).id for i in range(24)]
    results = _together(pool, claim_proc, [(registry_url, art, "worker-a"), (registry_url, art, "worker-b")])
    done = [(worker, jobs) for _, worker, jobs in results]
    ran = [j for _, per_worker in done for j in per_worker]
    assert sorted(ran) == sorted(ids)  # every job ran exactly once
    with open_store(registry_url, art) as s:
        jobs = s.jobs.list("r1", page_size=100).items
        assert {j.state for j in jobs} == {"succeeded"} and {j.attempts for j in jobs} == {1}
        for worker, mine in done:
            assert all(s.jobs.get(j).result == {"worker": worker} for j in mine)


def test_concurrent_alias_moves_keep_a_gapless_history(registry_url, tmp_path):
    """Threads promoting concurrently: every history entry's from_version is the previous
    entry's to_version (the robot row lock serializes alias moves)."""
    with open_store(registry_url, str(tmp_path / "artifacts")) as s:
        s.ensure_robot("r1")
        for seed in range(1, 7):
            register(s, "r1", seed)
        errors: list[BaseException] = []

        def promote(offset: int) -> None:
            try:
                for k in range(10):
                    s.set_alias("r1", "champion", 1 + (offset + k) % 6, f"t{offset}")
            except BaseException as exc:
                errors.append(exc)

        threads = [threading.Thread(target=promote, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors, errors
        hist = s.alias_history("r1", "champion")
        assert hist[0].from_version is None
        assert all(b.from_version == a.to_version for a, b in zip(hist, hist[1:]))
        assert s.get_alias("r1").version == hist[-1].to_version


def test_sqlite_writer_waits_for_a_held_lock_instead_of_failing(tmp_path):
    """Another process's long write transaction makes a registration wait (busy timeout,
    BEGIN IMMEDIATE), never fail with 'database is locked'."""
    path = tmp_path / "r.db"
    with open_store(f"sqlite:///{path}", tmp_path / "artifacts") as s:
        with s.engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 10_000
        s.ensure_robot("r1")
        register(s, "r1", 1)
        blocker = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        blocker.execute("BEGIN IMMEDIATE")
        blocker.execute("UPDATE robots SET environment = 'held' WHERE id = 'r1'")
        order = []

        def commit() -> None:
            order.append("other writer commits")
            blocker.execute("COMMIT")

        release = threading.Timer(0.2, commit)
        release.start()
        v = register(s, "r1", 2)  # blocks until the other writer commits
        order.append("registered")
        release.join()
        blocker.close()
        assert v.version == 2 and order == ["other writer commits", "registered"]
        assert s.resolve("r1/1").version == 1  # readers were never blocked either


def test_lease_expires_on_the_real_clock(registry_url, tmp_path):
    """The default (wall) clock, not FakeClock: a 1 us lease has run out by the next claim."""
    with open_store(registry_url, tmp_path / "artifacts") as s:
        s.ensure_robot("r1")
        job = s.jobs.enqueue("r1", {})
        assert s.jobs.claim("w1", lease_seconds=1e-6).id == job.id
        again = s.jobs.claim("w2", lease_seconds=30)
        assert (again.id, again.worker_id, again.attempts) == (job.id, "w2", 2)
