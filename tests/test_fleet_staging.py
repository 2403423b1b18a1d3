"""Orchestrator start-up removes the staging data an orchestrator that died mid-upload left
behind (uploads half received, a commit half unpacked), and keeps every accepted upload."""
from __future__ import annotations

import numpy as np

from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from fleet.services.registry_access import open_registry
from fleet.services.staging import clean_staging
from fleet.services.uploads import UploadStore
from perception_common.samples import Sample, read_coco
from perception_common.transport.bundle import iter_chunks
from robot_agent.onboarding import samples_bundle


def _samples(n=5):
    rng = np.random.default_rng(3)
    return [Sample(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), np.array([[4, 4, 30, 40]], np.float32),
                   np.array([i % 2]), f"s{i}") for i in range(n)]


def _send(uploads: UploadStore, robot: str, chunks: int | None = None) -> str:
    manifest, stream = samples_bundle(_samples(), chunk_size=4096)
    uid = uploads.begin(robot, manifest)
    for i, data in iter_chunks(stream, manifest.chunk_size):
        if chunks is not None and i >= chunks:
            break
        uploads.chunk(robot, uid, i, data)
    return uid


def test_startup_removes_stale_staging_and_keeps_accepted_uploads(tmp_path, migrated_registry):
    root = tmp_path / "up"
    dead = UploadStore(root, 2**24, min_samples=4)  # the orchestrator that will "die"
    accepted = dead.commit("r1", _send(dead, "r1"))
    _send(dead, "r2", chunks=3)  # half received when it died
    half_committed = root / ".staging" / _send(dead, "r3")
    (half_committed / "files" / "images").mkdir(parents=True)  # a commit it was unpacking
    (half_committed / "files" / "images" / "000000.png").write_bytes(b"\x89PNG" + b"x" * 5000)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("not staging data")
    (root / ".staging" / "link").symlink_to(outside, target_is_directory=True)
    assert len(list((root / ".staging").iterdir())) == 3
    # ...no close(): the process was killed

    cfg = OrchestratorConfig(registry_url=migrated_registry(tmp_path / "reg.db"), artifact_root=str(tmp_path / "art"),
                             upload_root=str(root), min_samples=4)
    store = open_registry(cfg.registry_url, cfg.artifact_root)
    orch = Orchestrator(cfg, session=None, store=store)
    try:
        assert list((root / ".staging").iterdir()) == []
        assert len(read_coco(accepted.folder)) == 5  # the accepted upload is intact
        assert (outside / "keep.txt").read_text() == "not staging data"  # the symlink was not followed
        # and the new orchestrator's uploads work as before
        new = orch.uploads.commit("r2", _send(orch.uploads, "r2"))
        assert len(read_coco(new.folder)) == 5
    finally:
        orch.stop()
        store.close()


def test_clean_staging_reports_what_it_removed(tmp_path):
    root = tmp_path / "up"
    assert clean_staging(root).entries == 0  # no upload root yet: nothing to do
    (root / ".staging" / "abc" / "files").mkdir(parents=True)
    (root / ".staging" / "abc" / "stream").write_bytes(b"x" * 1000)
    (root / ".staging" / "abc" / "files" / "a.png").write_bytes(b"y" * 24)
    (root / "r1" / "u1").mkdir(parents=True)
    (root / "r1" / "u1" / "annotations.json").write_text("{}")
    got = clean_staging(root)
    assert (got.entries, got.files, got.bytes) == (1, 2, 1024)
    assert (root / ".staging").is_dir() and (root / "r1" / "u1" / "annotations.json").is_file()
