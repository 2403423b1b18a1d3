"""One engine and one schema upgrade per database URL per process (adapter_registry/engines.py):
the registry's store, its database artifact store and its signature store share them; the last
close disposes the engine; every SQLite file gets its own engine, gone with its stores; threads
opening one URL at once share one engine; a forked child opens connections of its own."""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from adapter_registry import db, engines
from adapter_registry.db_artifacts import DatabaseArtifactStore
from adapter_registry.db_signatures import DatabaseSignatureStore
from adapter_registry.opening import open_signature_store, open_store

try:
    from registry_fixtures import register, registry_url
except ImportError:  # tests/ imported as a package
    from tests.registry_fixtures import register, registry_url  # noqa: F401


@pytest.fixture
def counted(monkeypatch):
    """Every engine created and every schema upgrade run, by URL."""
    calls: dict[str, list[str]] = {"engines": [], "upgrades": []}
    make_engine, upgrade = db.make_engine, db.upgrade

    def counting_make_engine(url, **kwargs):
        calls["engines"].append(url)
        return make_engine(url, **kwargs)

    def counting_upgrade(engine, revision="head"):
        calls["upgrades"].append(str(engine.url))
        return upgrade(engine, revision)

    monkeypatch.setattr(db, "make_engine", counting_make_engine)
    monkeypatch.setattr(db, "upgrade", counting_upgrade)
    return calls


def _shared(url: str) -> bool:
    return db.normalize_url(url) in engines.shared_urls()


def test_store_blobs_and_signatures_share_one_engine_and_one_upgrade(registry_url, counted):
    store = open_store(registry_url, "registry")
    signatures = open_signature_store("registry", registry_url)
    try:
        assert isinstance(store.artifacts, DatabaseArtifactStore) and isinstance(signatures, DatabaseSignatureStore)
        assert store.engine is store.artifacts.engine is signatures.engine
        assert len(counted["engines"]) == 1 and len(counted["upgrades"]) == 1
        store.ensure_robot("r1")
        v = register(store, "r1", 1)
        signatures.put("r1", v.version, v.artifact_sha256, "sig-1")
        assert signatures.get("r1", v.version, v.artifact_sha256) == "sig-1" and store.read_artifact(v)[:8]
    finally:
        signatures.close()
        store.close()
    assert not _shared(registry_url)


def test_the_last_close_disposes_the_engine(registry_url):
    store = open_store(registry_url, "registry")
    signatures = open_signature_store("registry", registry_url)
    store.ensure_robot("r1")  # a connection used, back in the pool
    pool = store.engine.pool
    assert pool.checkedin() >= 1
    store.close()
    assert _shared(registry_url) and pool.checkedin() >= 1  # the signature store still holds the engine
    assert signatures.get("r1", 1, "a" * 64) is None
    signatures.close()
    assert not _shared(registry_url) and pool.checkedin() == 0
    path = db.sqlite_path(registry_url)
    if path is not None:  # SQLite removes the WAL file when the last connection to the database closes
        assert path.exists() and not Path(f"{path}-wal").exists()


def test_closing_twice_gives_back_one_lease(registry_url):
    a, b = DatabaseArtifactStore(registry_url), DatabaseArtifactStore(registry_url)
    a.close()
    a.close()
    assert _shared(registry_url) and not b.exists("0" * 64)  # b's lease is still there
    b.close()
    assert not _shared(registry_url)


def test_each_sqlite_file_gets_its_own_engine_gone_with_its_stores(tmp_path, counted):
    urls = [f"sqlite:///{tmp_path}/registry-{i}.db" for i in range(4)]
    stores = [open_store(u, "registry") for u in urls]
    assert len({id(s.engine) for s in stores}) == 4 and len(counted["upgrades"]) == 4
    for s in stores:
        s.close()
    assert not any(_shared(u) for u in urls)
    # Leased again after its last release, a URL gets a new engine and its schema checked again
    # (it may have been migrated meanwhile, as tests/test_registry_migrations.py does).
    open_store(urls[0], "registry").close()
    assert len(counted["engines"]) == 5 and len(counted["upgrades"]) == 5


def test_threads_opening_one_url_at_once_share_one_engine_and_one_upgrade(registry_url, counted):
    with ThreadPoolExecutor(max_workers=8) as pool:
        stores = list(pool.map(lambda _: DatabaseArtifactStore(registry_url), range(8)))
    try:
        assert len({id(s.engine) for s in stores}) == 1
        assert len(counted["engines"]) == 1 and len(counted["upgrades"]) == 1
    finally:
        for s in stores:
            s.close()
    assert not _shared(registry_url)


def test_one_engine_one_sqlite_mode(tmp_path):
    url = f"sqlite:///{tmp_path}/registry.db"
    with open_store(url, "registry", sqlite_synchronous="NORMAL") as s:
        assert s.engine is s.artifacts.engine
        with s.engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL
        blobs_url = f"sqlite:///{tmp_path}/blobs.db"  # artifacts in a database of their own
        with pytest.raises(ValueError, match="synchronous=NORMAL, not FULL"):
            open_store(url, blobs_url, sqlite_synchronous="FULL")
        assert _shared(url) and not _shared(blobs_url)  # the refused open gave its artifact store's lease back
    assert not _shared(url)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_forked_child_opens_connections_of_its_own(tmp_path):
    store = open_store(f"sqlite:///{tmp_path}/registry.db", "registry")
    try:
        store.ensure_robot("r1")
        parent_pool = store.engine.pool
        assert parent_pool.checkedin() >= 1
        pid = os.fork()
        if pid == 0:  # the child: report by exit code only, never return into pytest
            code = 1
            try:
                fresh = store.engine.pool is not parent_pool and store.engine.pool.checkedin() == 0
                code = 0 if fresh and store.get_robot("r1").id == "r1" else 2
            finally:
                os._exit(code)
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 0
        assert store.engine.pool is parent_pool and store.get_robot("r1").id == "r1"  # the parent's pool is intact
    finally:
        store.close()
