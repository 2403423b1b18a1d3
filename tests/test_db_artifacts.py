"""The database artifact store (adapter_registry/db_artifacts.py) on SQLite and PostgreSQL:
content-addressed, sha256-checked on every read, a damaged row repaired by a put of the right
bytes; the registry on it ("registry" as artifact_root); signatures beside it; accepted uploads
stored file by file and read back by a worker that has no folder of the orchestrator's."""
from __future__ import annotations

import hashlib
import json
import shutil
import threading

import numpy as np
import pytest
from sqlalchemy import inspect, text
from test_fleet_worker import GOOD, _fake_adapt, _FakeTaskNet, fake_loader

from adapter_registry import db, engines
from adapter_registry.db_artifacts import DatabaseArtifactStore
from adapter_registry.db_signatures import DatabaseSignatureStore
from adapter_registry.errors import ArtifactCorruptError, ArtifactMissingError, InvalidInput
from adapter_registry.opening import open_signature_store, open_store
from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from fleet.services.registry_access import open_registry
from fleet.services.upload_blobs import UploadBlobError, read_upload, store_upload
from fleet.services.worker import Worker, WorkerConfig
from perception_common.samples import Sample, write_coco

try:
    from registry_fixtures import make_artifact, register, registry_url
except ImportError:  # tests/ imported as a package
    from tests.registry_fixtures import make_artifact, register, registry_url  # noqa: F401


@pytest.fixture
def blobs(registry_url):
    s = DatabaseArtifactStore(registry_url)
    yield s
    s.close()


def test_put_get_exists_delete_iter(blobs):
    data = make_artifact(1)
    info = blobs.put(data)
    assert info.sha256 == hashlib.sha256(data).hexdigest() and info.size == len(data)
    assert info.uri == f"db:sha256:{info.sha256}"
    assert blobs.put(data) == info  # idempotent
    assert blobs.get(info.sha256) == data and blobs.exists(info.sha256)
    [(digest, size, age)] = list(blobs.iter_blobs())
    assert (digest, size) == (info.sha256, len(data)) and 0 <= age < 3600
    assert blobs.delete(info.sha256) == len(data) and blobs.delete(info.sha256) == 0
    with pytest.raises(ArtifactMissingError):
        blobs.get(info.sha256)
    with pytest.raises(InvalidInput):
        blobs.get("../../etc/passwd")


def test_a_damaged_row_is_detected_and_repaired(blobs):
    data = make_artifact(2)
    info = blobs.put(data)
    with blobs.engine.begin() as conn:
        conn.execute(text("UPDATE artifact_blobs SET data = :d WHERE sha256 = :s"), {"d": data[:-1] + b"!", "s": info.sha256})
    with pytest.raises(ArtifactCorruptError, match="hashes to"):
        blobs.get(info.sha256)
    blobs.put(data)
    assert blobs.get(info.sha256) == data


def test_registry_with_artifacts_in_its_own_database(registry_url, tmp_path):
    with open_store(registry_url, "registry") as s:
        assert isinstance(s.artifacts, DatabaseArtifactStore)
        s.ensure_robot("r1")
        v = register(s, "r1", 3)
        assert v.artifact_uri.startswith("db:sha256:") and s.read_artifact(v) == make_artifact(3)
        assert not any(tmp_path.rglob("*.safetensors"))  # nothing on disk
        # a job's listed blobs survive gc; an unlisted, old one does not
        kept, dropped = s.artifacts.put(b"sample bytes"), s.artifacts.put(b"orphan")
        s.jobs.enqueue("r1", {"upload_sha256": kept.sha256, "blobs": [kept.sha256]})
        report = s.gc(keep_last=1, artifact_grace_s=0.0)
        assert s.artifacts.exists(kept.sha256) and not s.artifacts.exists(dropped.sha256)
        assert report.deleted_artifacts == 1 and s.artifacts.exists(v.artifact_sha256)
    sig = open_signature_store("registry", registry_url)
    assert isinstance(sig, DatabaseSignatureStore)
    sig.put("r1", 1, "a" * 64, "sig-1")
    sig.put("r1", 1, "a" * 64, "sig-1b")  # re-signing replaces
    assert sig.get("r1", 1, "a" * 64) == "sig-1b" and sig.get("r1", 1, "b" * 64) is None and sig.get("r1", 2, "a" * 64) is None
    sig.close()


def _samples(n=5):
    rng = np.random.default_rng(0)
    return [Sample(rng.integers(0, 255, (40, 48, 3), dtype=np.uint8), np.array([[2, 2, 20, 30]], np.float32),
                   np.array([i % 2]), image_id=f"{i:06d}") for i in range(n)]


def test_accepted_upload_round_trip_and_bad_manifests(blobs, tmp_path):
    folder = tmp_path / "accepted"
    write_coco(_samples(), folder)
    stored = store_upload(blobs, folder)
    assert stored.n_files == 6 and stored.blobs[0] == stored.manifest_sha256 and len(stored.blobs) == 7
    back = read_upload(blobs, stored.payload())
    assert len(back) == 5 and np.array_equal(back[3].image, _samples()[3].image)
    assert [int(s.labels[0]) for s in back] == [0, 1, 0, 1, 0]
    for bad in ({"format": "accepted-upload-v1", "files": [{"name": "../../etc/x", "sha256": "0" * 64, "size": 1}]},
                {"format": "accepted-upload-v1", "files": [{"name": "/abs", "sha256": "0" * 64, "size": 1}]},
                {"format": "other", "files": []}):
        with pytest.raises(UploadBlobError):
            read_upload(blobs, {"upload_sha256": blobs.put(json.dumps(bad).encode()).sha256})
    with pytest.raises(UploadBlobError, match="upload_sha256"):
        read_upload(blobs, {"upload": str(folder)})  # a folder is never read
    with pytest.raises(ArtifactMissingError):
        read_upload(blobs, {"upload_sha256": "1" * 64})


def test_worker_on_another_host_adapts_from_the_store_alone(registry_url, tmp_path, zenoh_session):
    """Orchestrator side and worker side share only the database URL: the orchestrator's
    folder is gone before the worker runs, the worker's artifact_root is "registry"."""
    with open_registry(registry_url, "registry") as cloud:
        folder = tmp_path / "orchestrator-host" / "up"
        write_coco(_samples(), folder)
        cloud.ensure_robot("r1")
        job = cloud.jobs.enqueue("r1", {**store_upload(cloud.artifacts, folder).payload(), "adaptation": {"epochs": 1}})
    shutil.rmtree(tmp_path / "orchestrator-host")
    cfg = WorkerConfig(worker_id="w-remote", registry_url=registry_url, artifact_root="registry", lease_seconds=5.0,
                       heartbeat_s=0.2, poll_s=0.1, max_jobs=1)
    store = open_registry(registry_url, "registry")
    try:
        w = Worker(cfg, zenoh_session, store=store, tasknet=_FakeTaskNet(), adapt_fn=_fake_adapt(GOOD), refiner_loader=fake_loader)
        w.run(threading.Event())
        w.close()
        done = store.jobs.get(job.id)
        assert done.state == "succeeded", done.error
        assert done.result["n_samples"] == 5
        champ = store.get_alias("r1", "champion")
        assert store.read_artifact(champ)[:8] and champ.artifact_uri.startswith("db:sha256:")
    finally:
        store.close()
    assert not any(tmp_path.rglob("*.safetensors"))


def test_migration_0004_up_and_down_keeps_the_registry(registry_url, tmp_path):
    with open_store(registry_url, "registry") as s:
        s.ensure_robot("r1")
        register(s, "r1", 4)
    engine = db.make_engine(registry_url)
    try:
        assert {"artifact_blobs", "artifact_signatures"} <= set(inspect(engine).get_table_names())
        db.downgrade(engine, "0003")
        assert not {"artifact_blobs", "artifact_signatures"} & set(inspect(engine).get_table_names())
        with engine.connect() as conn:
            assert conn.execute(text("SELECT version FROM adapter_versions")).scalar() == 1  # the version row stays
        db.upgrade(engine)
        assert db.current_revision(engine) == db.HEAD_REVISION
    finally:
        engine.dispose()


def test_services_share_one_engine_and_close_it_when_they_stop(registry_url, tmp_path, zenoh_session):
    """The orchestrator and a worker in one process, artifacts in the registry database: one
    engine for the store, the blobs and the signatures of both; gone once both have stopped."""
    url = db.normalize_url(registry_url)
    orch = Orchestrator(OrchestratorConfig(registry_url=registry_url, artifact_root="registry",
                                           upload_root=str(tmp_path / "up")), session=None)
    worker = Worker(WorkerConfig(worker_id="w-engine", registry_url=registry_url, artifact_root="registry"),
                    zenoh_session, tasknet=_FakeTaskNet())
    try:
        assert orch.store.engine is orch.store.artifacts.engine is orch.signatures.engine is worker.signatures.engine
        assert worker.store.engine is orch.store.engine
    finally:
        orch.stop()
        assert url in engines.shared_urls()  # the worker still holds it
        worker.close()
    assert url not in engines.shared_urls()
