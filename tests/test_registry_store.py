"""Adapter registry store API on SQLite and PostgreSQL: robots, versions, aliases and their
history, rollback, gc, diff, artifacts (corruption detected on read), jobs with leases."""
from __future__ import annotations

import hashlib

import pytest
from sqlalchemy import delete, text
from sqlalchemy.exc import IntegrityError

from adapter_registry import errors
from adapter_registry.artifacts import LocalArtifactStore
from adapter_registry.models import AdapterVersionRow

try:
    from registry_fixtures import clock, make_artifact, make_metrics, register, registry_url, store
except ImportError:  # tests/ imported as a package
    from tests.registry_fixtures import clock, make_artifact, make_metrics, register, registry_url, store  # noqa: F401


# -- robots and base models ------------------------------------------------------------------------
def test_robots_are_created_updated_and_paged(store):
    for i in range(7):
        store.ensure_robot(f"robot-{i:02d}", "lab" if i % 2 else "office", {"site": "A"})
    r = store.ensure_robot("robot-03", tags={"site": "B"})
    assert (r.environment, r.tags, r.last_version) == ("lab", {"site": "B"}, 0)
    p1, p3 = store.list_robots(page=1, page_size=3), store.list_robots(page=3, page_size=3)
    assert [x.id for x in p1.items] == ["robot-00", "robot-01", "robot-02"]
    assert [x.id for x in p3.items] == ["robot-06"] and (p3.total, p3.pages) == (7, 3)
    assert [x.id for x in store.list_robots(environment="lab").items] == ["robot-01", "robot-03", "robot-05"]
    with pytest.raises(errors.UnknownRobot):
        store.get_robot("nope")
    for bad in ("", "a/b", "a@b", "x" * 129):
        with pytest.raises(errors.InvalidInput):
            store.ensure_robot(bad)
    with pytest.raises(errors.InvalidInput):
        store.list_robots(page=0)
    with pytest.raises(errors.InvalidInput):
        store.list_robots(page_size=5000)


def test_base_models_are_unique_and_checksums_immutable(store):
    a = store.ensure_base_model("tasknet", "tasknet-builtin", "3", "a" * 64)
    assert store.ensure_base_model("tasknet", "tasknet-builtin", "3").id == a.id
    assert store.ensure_base_model("tasknet", "tasknet-builtin", "3", "a" * 64).id == a.id
    with pytest.raises(errors.ChecksumMismatch):
        store.ensure_base_model("tasknet", "tasknet-builtin", "3", "b" * 64)
    with pytest.raises(errors.InvalidInput):
        store.ensure_base_model("resnet", "x", "1")
    assert store.ensure_base_model("r2snet", "r2snet-pre", "3").id != a.id


# -- versions ----------------------------------------------------------------------------------------
def test_register_numbers_versions_per_robot_and_keeps_lineage(store):
    store.ensure_robot("r1", "lab")
    store.ensure_robot("r2", "lab")
    tn = store.ensure_base_model("tasknet", "tasknet-builtin", "1", "c" * 64)
    r2 = store.ensure_base_model("r2snet", "r2snet-pre", "1")
    v1 = register(store, "r1", 1, tasknet_id=tn.id, r2snet_id=r2.id)
    v2 = register(store, "r1", 2, tasknet_id=tn.id, r2snet_id=r2.id, parent_version=1)
    w1 = register(store, "r2", 3)
    assert (v1.version, v2.version, w1.version) == (1, 2, 1)
    got = store.get_version("r1", 2)
    assert got.parent_version == 1 and got.tasknet.sha256 == "c" * 64 and got.r2snet.name == "r2snet-pre"
    assert got.metrics == make_metrics(0.5, 0.7) and got.config == {"lr": 0.001, "epochs": 2}
    assert got.dataset_fingerprint == "fp-2" and got.artifact_size == len(make_artifact(2))
    assert store.read_artifact(got) == make_artifact(2) == store.read_artifact("r1/2")
    assert store.get_robot("r1").last_version == 2
    page = store.list_versions("r1", page=1, page_size=1)
    assert [v.version for v in page.items] == [2] and page.total == 2
    with pytest.raises(errors.InvalidInput):
        store.register_version("r1", make_artifact(9), metrics={}, tasknet_id=r2.id)  # kind mismatch


def test_bad_registrations_store_nothing(store, tmp_path):
    store.ensure_robot("r1")
    register(store, "r1", 1)
    with pytest.raises(errors.UnknownRobot):
        register(store, "ghost", 2)
    with pytest.raises(errors.UnknownVersion):
        register(store, "r1", 3, parent_version=7)
    with pytest.raises(errors.UnknownBaseModel):
        register(store, "r1", 4, tasknet_id=999)
    with pytest.raises(errors.InvalidArtifact):
        store.register_version("r1", b"definitely not safetensors", metrics={})
    with pytest.raises(errors.InvalidArtifact):
        store.register_version("r1", make_artifact(5)[:-10], metrics={})  # truncated
    with pytest.raises(errors.InvalidInput):
        store.register_version("r1", make_artifact(6), metrics={"adapted": {"map": float("nan")}})
    with pytest.raises(errors.InvalidInput):
        store.register_version("r1", tmp_path / "missing.safetensors", metrics={})
    # Nothing half-written: still one version, and the failed transactions did not burn numbers.
    assert store.list_versions("r1").total == 1
    assert register(store, "r1", 7).version == 2


def test_register_from_file_path(store, tmp_path):
    store.ensure_robot("r1")
    path = tmp_path / "adapter.safetensors"
    path.write_bytes(make_artifact(11))
    v = store.register_version("r1", path, metrics=make_metrics(0.4, 0.6))
    assert store.read_artifact(v) == make_artifact(11)


def test_resolve_reference_forms_and_not_found_errors(store):
    store.ensure_robot("r1")
    for seed in (1, 2, 3):
        register(store, "r1", seed)
    store.set_alias("r1", "champion", 2)
    store.set_alias("r1", "staging", 3)
    assert store.resolve("r1").version == 2
    assert store.resolve("r1@champion").aliases == ("champion",)
    assert store.resolve("r1@staging").version == 3
    assert store.resolve("r1/1").version == 1
    with pytest.raises(errors.UnknownRobot):
        store.resolve("r9/1")
    with pytest.raises(errors.UnknownVersion):
        store.resolve("r1/4")
    with pytest.raises(errors.UnknownAlias):
        store.resolve("r1@canary")
    for bad in ("r1/0", "r1/x", "r1@Bad", "", "r1/"):
        with pytest.raises(errors.InvalidInput):
            store.resolve(bad)
    store.ensure_robot("fresh")
    with pytest.raises(errors.UnknownAlias):
        store.resolve("fresh")


# -- aliases, history, rollback --------------------------------------------------------------------
def test_alias_moves_are_recorded_in_append_only_history(store, clock):
    store.ensure_robot("r1")
    for seed in (1, 2, 3):
        register(store, "r1", seed)
    store.set_alias("r1", "champion", 1, "first adapter")
    clock.advance(10)
    store.set_alias("r1", "champion", 2, "better held-out mAP")
    store.set_alias("r1", "champion", 2, "promoted twice")  # no-op: no second entry
    store.set_alias("r1", "canary", 3, "try it on one robot")
    clock.advance(10)
    store.delete_alias("r1", "canary", "canary done")
    hist = store.alias_history("r1", "champion")
    assert [(e.from_version, e.to_version, e.action, e.reason) for e in hist] == [
        (None, 1, "set", "first adapter"), (1, 2, "set", "better held-out mAP")]
    assert hist[1].created > hist[0].created
    assert [(e.alias, e.action) for e in store.alias_history("r1")] == [
        ("champion", "set"), ("champion", "set"), ("canary", "set"), ("canary", "delete")]
    assert store.list_aliases("r1") == {"champion": 2}
    with pytest.raises(errors.UnknownVersion):
        store.set_alias("r1", "champion", 9)
    with pytest.raises(errors.UnknownAlias):
        store.delete_alias("r1", "canary")
    with pytest.raises(errors.InvalidInput):
        store.set_alias("r1", "Champion!", 1)


def test_rollback_walks_back_through_previous_champions(store):
    store.ensure_robot("r1")
    for seed in (1, 2, 3, 4):
        register(store, "r1", seed)
    with pytest.raises(errors.UnknownAlias):
        store.rollback("r1")
    store.set_alias("r1", "champion", 1)
    with pytest.raises(errors.NothingToRollback):
        store.rollback("r1")
    store.set_alias("r1", "champion", 2)
    store.set_alias("r1", "champion", 3)
    e = store.rollback("r1", reason="false positives")
    assert (e.from_version, e.to_version, e.action, e.reason) == (3, 2, "rollback", "false positives")
    assert store.resolve("r1").version == 2
    assert store.rollback("r1").to_version == 1  # a second rollback goes further back, not to 3
    with pytest.raises(errors.NothingToRollback):
        store.rollback("r1")
    store.set_alias("r1", "champion", 4)
    assert store.rollback("r1").to_version == 1
    actions = [(x.from_version, x.to_version, x.action) for x in store.alias_history("r1", "champion")]
    assert actions == [(None, 1, "set"), (1, 2, "set"), (2, 3, "set"), (3, 2, "rollback"), (2, 1, "rollback"),
                       (1, 4, "set"), (4, 1, "rollback")]


# -- gc ------------------------------------------------------------------------------------------------
def test_gc_never_deletes_aliased_versions_or_rollback_targets(store):
    store.ensure_robot("r1")
    store.ensure_robot("r2")
    for seed in range(1, 11):
        register(store, "r1", seed)
    for seed in range(21, 24):
        register(store, "r2", seed)
    store.set_alias("r1", "champion", 2)
    store.set_alias("r1", "champion", 3)  # 2 becomes the rollback target
    store.set_alias("r1", "staging", 5)
    dry = store.gc(keep_last=2, dry_run=True)
    assert dry.deleted_versions == ["r1/1", "r1/4", "r1/6", "r1/7", "r1/8", "r2/1"] and dry.kept_aliased == 3
    assert store.list_versions("r1").total == 10  # dry run deleted nothing
    report = store.gc(keep_last=2, artifact_grace_s=0)
    assert report.deleted_versions == dry.deleted_versions
    assert report.deleted_artifacts == 6
    assert report.freed_bytes == sum(len(make_artifact(s)) for s in (1, 4, 6, 7, 8, 21))
    remaining = sorted(v.version for v in store.list_versions("r1").items)
    assert remaining == [2, 3, 5, 9, 10]
    assert store.list_versions("r2").total == 3 - 1
    assert store.rollback("r1").to_version == 2  # still possible after gc
    with pytest.raises(errors.UnknownVersion):
        store.get_version("r1", 1)
    with pytest.raises(errors.ArtifactMissingError):
        store.artifacts.get(hashlib.sha256(make_artifact(1)).hexdigest())
    assert store.read_artifact("r1/9") == make_artifact(9)
    # Version numbers are never reused after gc.
    assert register(store, "r1", 99).version == 11
    with pytest.raises(errors.InvalidInput):
        store.gc(keep_last=0)


def test_database_itself_refuses_to_delete_an_aliased_version(store):
    store.ensure_robot("r1")
    register(store, "r1", 1)
    store.set_alias("r1", "champion", 1)
    if store.engine.dialect.name == "sqlite":
        with store.engine.connect() as conn:
            assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
    with pytest.raises(IntegrityError):
        with store.engine.begin() as conn:
            conn.execute(delete(AdapterVersionRow).where(AdapterVersionRow.robot_id == "r1"))
    assert store.resolve("r1").version == 1


def test_gc_keeps_a_blob_shared_by_a_surviving_version(store):
    store.ensure_robot("r1")
    same = make_artifact(5)
    for _ in range(3):
        store.register_version("r1", same, metrics=make_metrics(0.5, 0.6))
    report = store.gc(keep_last=1, artifact_grace_s=0)
    assert len(report.deleted_versions) == 2 and report.deleted_artifacts == 0
    assert store.read_artifact("r1/3") == same


def test_diff_reports_metric_deltas_and_config_changes(store):
    store.ensure_robot("r1")
    store.register_version("r1", make_artifact(1), metrics=make_metrics(0.5, 0.6), config={"lr": 0.01, "k": 5})
    store.register_version("r1", make_artifact(2), metrics=make_metrics(0.5, 0.75), config={"lr": 0.001, "k": 5})
    d = store.diff("r1/1", "r1/2")
    by = {m.name: m for m in d.metrics}
    assert by["adapted.map"].delta == pytest.approx(0.15) and by["tasknet.map"].delta == 0
    assert d.config_changes == {"lr": (0.01, 0.001)} and not d.same_artifact and d.same_base_models
    with pytest.raises(errors.UnknownVersion):
        store.diff("r1/1", "r1/3")


# -- artifacts -------------------------------------------------------------------------------------------
def test_corrupt_artifact_is_detected_on_read(store):
    store.ensure_robot("r1")
    v = register(store, "r1", 1)
    path = store.artifacts.path(v.artifact_sha256)
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF  # one flipped bit in the last tensor
    path.write_bytes(bytes(data))
    with pytest.raises(errors.ArtifactCorruptError, match="corrupt"):
        store.read_artifact(v)
    path.write_bytes(bytes(data[:-5]))  # truncated
    with pytest.raises(errors.ArtifactCorruptError):
        store.read_artifact("r1/1")
    path.unlink()
    with pytest.raises(errors.ArtifactMissingError):
        store.read_artifact("r1/1")
    # Registering the same bytes again repairs the blob (content addressing).
    assert register(store, "r1", 1).artifact_sha256 == v.artifact_sha256
    assert store.read_artifact("r1/1") == make_artifact(1)


def test_interrupted_artifact_write_leaves_nothing(tmp_path, monkeypatch):
    s = LocalArtifactStore(tmp_path / "a")

    def crash(*_a, **_k):
        raise OSError("disk full")

    monkeypatch.setattr("adapter_registry.artifacts.os.replace", crash)
    with pytest.raises(OSError):
        s.put(make_artifact(4))
    assert list(s.iter_blobs()) == [] and list((tmp_path / "a" / "tmp").iterdir()) == []


def test_local_artifact_store_writes_atomically(tmp_path):
    s = LocalArtifactStore(tmp_path / "a")
    info = s.put(make_artifact(3))
    assert s.get(info.sha256) == make_artifact(3) and s.exists(info.sha256)
    assert s.put(make_artifact(3)) == info  # idempotent
    assert list((tmp_path / "a" / "tmp").iterdir()) == []  # no temporary file left behind
    assert [d for d, _, _ in s.iter_blobs()] == [info.sha256]
    assert s.delete(info.sha256) == len(make_artifact(3)) and s.delete(info.sha256) == 0
    with pytest.raises(errors.InvalidInput):
        s.get("../../etc/passwd")


# -- jobs ----------------------------------------------------------------------------------------------------
def test_job_lifecycle_claim_heartbeat_complete(store, clock):
    store.ensure_robot("r1")
    with pytest.raises(errors.UnknownRobot):
        store.jobs.enqueue("ghost", {})
    j1 = store.jobs.enqueue("r1", {"samples": 40})
    j2 = store.jobs.enqueue("r1", {"samples": 80})
    assert (j1.state, j1.attempts, j1.progress) == ("queued", 0, 0.0)
    c = store.jobs.claim("w1", lease_seconds=30)
    assert (c.id, c.state, c.worker_id, c.attempts) == (j1.id, "running", "w1", 1)
    assert store.jobs.claim("w2").id == j2.id
    assert store.jobs.claim("w3") is None
    clock.advance(5)
    hb = store.jobs.heartbeat(j1.id, "w1", progress=0.4, message="epoch 4/10", lease_seconds=30)
    assert (hb.progress, hb.message) == (0.4, "epoch 4/10")
    assert (hb.lease_expiry - c.lease_expiry).total_seconds() == pytest.approx(5)
    with pytest.raises(errors.LeaseLost):
        store.jobs.heartbeat(j1.id, "w2", progress=0.5)
    with pytest.raises(errors.InvalidInput):
        store.jobs.heartbeat(j1.id, "w1", progress=float("nan"))
    assert store.jobs.heartbeat(j1.id, "w1", progress=1.0000001).progress == 1.0  # clamped, lease still extended
    done = store.jobs.complete(j1.id, "w1", {"version": 1})
    assert (done.state, done.result, done.progress, done.finished is not None) == ("succeeded", {"version": 1}, 1.0, True)
    with pytest.raises(errors.LeaseLost):
        store.jobs.complete(j1.id, "w1", {"version": 1})
    failed = store.jobs.fail(j2.id, "w2", "CUDA out of memory")
    assert (failed.state, failed.error) == ("failed", "CUDA out of memory")
    assert [j.id for j in store.jobs.list("r1").items] == [j2.id, j1.id]
    assert store.jobs.list(state="succeeded").total == 1
    with pytest.raises(errors.UnknownJob):
        store.jobs.get(12345)


def test_expired_lease_is_retried_by_another_worker_until_max_attempts(store, clock):
    store.ensure_robot("r1")
    job = store.jobs.enqueue("r1", {}, max_attempts=2)
    a = store.jobs.claim("worker-a", lease_seconds=10)
    assert store.jobs.claim("worker-b", lease_seconds=10) is None  # lease still valid
    clock.advance(5)
    store.jobs.heartbeat(job.id, "worker-a", progress=0.2, lease_seconds=10)  # extends the lease to t=15
    clock.advance(9)
    assert store.jobs.claim("worker-b", lease_seconds=10) is None
    clock.advance(2)  # worker-a died: its lease ran out at t=15
    b = store.jobs.claim("worker-b", lease_seconds=10)
    assert (b.id, b.worker_id, b.attempts) == (a.id, "worker-b", 2)
    with pytest.raises(errors.LeaseLost):
        store.jobs.heartbeat(job.id, "worker-a", progress=0.3)  # the dead worker came back: too late
    with pytest.raises(errors.LeaseLost):
        store.jobs.complete(job.id, "worker-a", {})
    clock.advance(11)  # worker-b died too, and that was the last attempt
    assert store.jobs.claim("worker-c") is None
    final = store.jobs.get(job.id)
    assert final.state == "failed" and "lease expired" in final.error and final.attempts == 2


def test_fail_with_retry_requeues_while_attempts_remain(store):
    store.ensure_robot("r1")
    job = store.jobs.enqueue("r1", {}, max_attempts=2)
    store.jobs.claim("w1")
    again = store.jobs.fail(job.id, "w1", "TaskNet unreachable", retry=True)
    assert (again.state, again.worker_id, again.error) == ("queued", None, "TaskNet unreachable")
    assert store.jobs.claim("w2").attempts == 2
    assert store.jobs.fail(job.id, "w2", "TaskNet unreachable", retry=True).state == "failed"


def test_cancel_stops_the_worker(store):
    store.ensure_robot("r1")
    queued = store.jobs.enqueue("r1", {})
    running = store.jobs.enqueue("r1", {})
    assert store.jobs.cancel(queued.id, "robot retired").state == "cancelled"
    claimed = store.jobs.claim("w1")
    assert claimed.id == running.id  # a cancelled job is never claimed
    store.jobs.cancel(running.id)
    with pytest.raises(errors.JobCancelled):
        store.jobs.heartbeat(running.id, "w1", progress=0.9)
    with pytest.raises(errors.JobCancelled):
        store.jobs.complete(running.id, "w1", {})
    assert store.jobs.cancel(running.id).state == "cancelled"  # idempotent
    done = store.jobs.enqueue("r1", {})
    store.jobs.claim("w1")
    store.jobs.complete(done.id, "w1", {})
    with pytest.raises(errors.JobStateError):
        store.jobs.cancel(done.id)
