"""Upload slots per identity (issue #21, "one robot blocks everyone's onboarding": it held all 16
slots, one chunk every few minutes keeping each alive). A robot holds at most its share of open
uploads and of staging disk, and an upload ends at its maximum duration however often chunks
arrive (fleet/services/upload_slots.py). Time is a test clock, never the wall clock."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import wait_for_token

from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from fleet.services.upload_slots import SlotPolicy, UploadSlots
from fleet.services.uploads import UploadRefused, UploadStore
from perception_common.samples import Sample
from perception_common.transport import keys, wire
from perception_common.transport.bundle import bundle_from_files
from robot_agent.onboarding import OnboardingClient, samples_bundle


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def _manifest(size: int = 100):
    return bundle_from_files({"annotations.json": b"{" + b" " * (size - 2) + b"}"}, "coco")


def _store(tmp_path, clock=None, **policy) -> UploadStore:
    slots = UploadSlots(SlotPolicy(**{"max_open": 16, **policy}), clock or Clock())
    return UploadStore(tmp_path / "up", 64 << 20, 1, slots=slots)


def test_one_robot_cannot_take_every_slot(tmp_path):
    store = _store(tmp_path, per_robot=2)
    m, _ = _manifest()
    for _ in range(2):
        store.begin("greedy", m)
    with pytest.raises(UploadRefused) as e:
        store.begin("greedy", m)
    assert e.value.code == "busy" and "already has 2 upload(s)" in str(e.value)
    for i in range(14):  # every other slot is still there for the others
        store.begin(f"r{i}", m)
    assert store.open_count == 16


def test_keep_alive_chunks_do_not_extend_an_upload(tmp_path):
    clock = Clock()
    store = _store(tmp_path, clock, idle_timeout_s=300.0, max_duration_s=1800.0)
    m, stream = _manifest()
    uid = store.begin("slow", m)
    for _ in range(7):  # a chunk every 4 minutes: never idle...
        clock.now += 240.0
        store.chunk("slow", uid, 0, stream)
    clock.now += 240.0  # ...but 32 minutes after it began
    with pytest.raises(UploadRefused) as e:
        store.chunk("slow", uid, 0, stream)
    assert e.value.code == "expired" and "maximum duration" in str(e.value)
    assert store.open_count == 0 and list((tmp_path / "up" / ".staging").iterdir()) == []
    assert store.begin("slow", m)  # its slot is free again


def test_an_idle_upload_expires_and_frees_its_slot(tmp_path):
    clock = Clock()
    store = _store(tmp_path, clock, per_robot=1, idle_timeout_s=300.0)
    m, _ = _manifest()
    store.begin("r1", m)
    clock.now += 301.0
    store.begin("r1", m)  # the idle one was dropped at this begin
    assert store.open_count == 1


def test_a_robot_over_its_disk_quota_gets_a_coded_refusal(tmp_path):
    store = _store(tmp_path, robot_quota_bytes=250)
    m, _ = _manifest(100)
    store.begin("r1", m)
    store.begin("r1", _manifest(150)[0])
    store.abort("r1", next(iter(store._open)))
    with pytest.raises(UploadRefused) as e:
        store.begin("r1", _manifest(200)[0])
    assert e.value.code == "over_quota" and "quota is" in str(e.value)
    assert store.begin("r2", _manifest(200)[0])  # another robot's quota is its own
    assert wire.decode(wire.encode(wire.UploadError(e.value.code, str(e.value)))).code == "over_quota"


def test_a_slot_policy_rejects_nonsense():
    for bad in ({"per_robot": 0}, {"per_robot": 17}, {"max_duration_s": 0}, {"robot_quota_bytes": 0}):
        with pytest.raises(ValueError):
            SlotPolicy(**{"max_open": 16, **bad})


def _samples(n=4, seed=0):
    rng = np.random.default_rng(seed)
    return [Sample(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), np.array([[4, 4, 30, 40]], np.float32),
                   np.array([i % 2]), f"s{i}") for i in range(n)]


def test_over_zenoh_a_robot_holding_its_uploads_open_blocks_no_one(tmp_path, open_session, migrated_registry):
    """With the default per-robot share, a robot that opens uploads and never commits them is
    refused once it holds its share, and another robot still onboards."""
    cfg = OrchestratorConfig(registry_url=migrated_registry(tmp_path / "reg.db"), artifact_root=str(tmp_path / "art"),
                             upload_root=str(tmp_path / "up"), min_samples=4, max_open_uploads=3)
    o = Orchestrator(cfg, open_session()).start()
    try:
        client = open_session()
        wait_for_token(client, keys.ORCHESTRATOR_PRESENCE)
        manifest, _ = samples_bundle(_samples(), chunk_size=8192)
        begin = wire.encode(wire.OnboardBegin("greedy", json.loads(manifest.to_json())))
        answers = []
        for _ in range(3):
            [r] = list(client.get(keys.onboard("greedy"), payload=begin, timeout=5))
            answers.append(wire.decode((r.ok or r.err).payload.to_bytes()))
        assert [type(a).__name__ for a in answers] == ["UploadAck", "UploadAck", "UploadError"]
        assert answers[2].code == "busy"
        res = OnboardingClient(client, "polite", busy_retries=0).upload_samples(_samples())
        assert res.n_samples == 4
    finally:
        o.stop()


def test_the_disk_quota_counts_what_a_robot_has_stored(tmp_path, open_session, migrated_registry):
    """Committed uploads stay on disk (the artifact store keeps what its jobs and datasets list):
    a robot whose stored uploads fill its quota is refused, however few it has in progress."""
    from fleet.services.registry_access import open_registry
    from robot_agent.onboarding import OnboardingError

    manifest, _ = samples_bundle(_samples(), chunk_size=8192)
    cfg = OrchestratorConfig(registry_url=migrated_registry(tmp_path / "reg.db"), artifact_root=str(tmp_path / "art"),
                             upload_root=str(tmp_path / "up"), min_samples=4,
                             robot_quota_mb=2.5 * manifest.total_size / 2**20)
    o = Orchestrator(cfg, open_session()).start()
    try:
        client = open_session()
        wait_for_token(client, keys.ORCHESTRATOR_PRESENCE)
        hoarder = OnboardingClient(client, "hoarder", busy_retries=0)
        for seed in range(2):  # one at a time: never more than one upload in progress
            assert hoarder.upload_samples(_samples(seed=seed)).n_samples == 4
        with pytest.raises(OnboardingError) as e:
            hoarder.upload_samples(_samples(seed=2))
        assert e.value.code == "over_quota" and "MiB of stored uploads" in str(e.value)
        assert OnboardingClient(client, "other", busy_retries=0).upload_samples(_samples()).n_samples == 4
    finally:
        o.stop()
    with open_registry(cfg.registry_url, cfg.artifact_root) as store:
        jobs = store.jobs.list(robot_id="hoarder").items
        assert len(jobs) == 2 and all(j.payload["bytes"] > 0 for j in jobs)
        from fleet.services.robot_storage import StoredUploads
        from fleet.services.upload_blobs import upload_bytes

        # the payload's figure is the manifest's, so uploads recorded before it are counted the same
        assert {j.payload["bytes"] for j in jobs} == {upload_bytes(store.artifacts, j.payload["upload_sha256"]) for j in jobs}
        stored = StoredUploads(store).bytes_of("hoarder")
        assert stored == sum(j.payload["bytes"] for j in jobs)
        store.jobs.enqueue("hoarder", jobs[0].payload)  # the same upload again: stored once, counted once
        assert StoredUploads(store).bytes_of("hoarder") == stored
        assert StoredUploads(store).bytes_of("nobody") == 0
