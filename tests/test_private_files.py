"""Finding (issue #21): the registry database and its WAL, upload staging, the agent's caches and
signatures were 0644, ``identities/`` 0755 (0777 under umask 000). Everything the fleet keeps
about a robot is 0600 / 0700 whatever the umask (perception_common/private_files.py); each test
here runs under umask 000, the worst one."""
from __future__ import annotations

import hashlib
import os
import stat

import pytest
from registry_fixtures import make_artifact

from adapter_registry.opening import open_store
from adapter_registry.signatures import LocalSignatureStore
from fleet.security import credentials as creds
from fleet.services.uploads import UploadStore
from perception_common.private_files import open_private, private_dir, private_file, write_private
from perception_common.transport.bundle import bundle_from_files
from robot_agent.adapter_cache import AdapterCache, CachedAdapter


@pytest.fixture
def umask_000():
    old = os.umask(0)
    yield
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


def _all_private(root) -> list[str]:
    """Everything under ``root`` (itself included) that is not 0700 (folders) / 0600 (files)."""
    wrong = []
    for dirpath, _dirs, files in os.walk(root):
        if _mode(dirpath) != 0o700:
            wrong.append(f"{dirpath} {oct(_mode(dirpath))}")
        wrong += [f"{dirpath}/{f} {oct(_mode(os.path.join(dirpath, f)))}" for f in files
                  if _mode(os.path.join(dirpath, f)) != 0o600]
    return wrong


def test_the_helpers_ignore_the_umask(tmp_path, umask_000):
    folder = private_dir(tmp_path / "a" / "b" / "c")
    write_private(folder / "x.bin", b"1")
    private_file(folder / "y.db")
    with open_private(folder / "z.log", "ab") as f:
        f.write(b"z")
    assert _all_private(tmp_path / "a") == []
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o755)
    private_dir(shared, own_existing=False)  # a folder the caller only puts files in: left as it is
    private_dir(shared / "sub")
    assert _mode(shared) == 0o755 and _mode(shared / "sub") == 0o700


def test_registry_database_wal_shm_and_artifacts_are_private(tmp_path, umask_000):
    store = open_store(f"sqlite:///{tmp_path / 'reg' / 'registry.db'}", tmp_path / "art")
    try:
        store.ensure_robot("r1", environment="e1")
        store.register_version("r1", make_artifact(1), metrics={}, config={})
        names = {p.name for p in (tmp_path / "reg").iterdir()}
        assert {"registry.db", "registry.db-wal", "registry.db-shm"} <= names
        assert _all_private(tmp_path / "reg") == []
        assert _all_private(tmp_path / "art") == []
    finally:
        store.close()


def test_signatures_are_private(tmp_path, umask_000):
    LocalSignatureStore(tmp_path / "art").put("r1", 1, "0" * 64, "sig")
    assert _all_private(tmp_path / "art" / "signatures") == []


def test_identities_are_private(tmp_path, umask_000):
    root = tmp_path / "creds"
    creds.init_fleet(root)
    creds.issue(root, "robot", "r1")
    creds.issue(root, "worker", "w1")
    assert _mode(root / "identities") == 0o700
    assert _all_private(root) == []


def test_the_agent_cache_is_private(tmp_path, umask_000):
    data = b"adapter" * 100
    AdapterCache(tmp_path / "agents" / "r1").store(CachedAdapter(1, hashlib.sha256(data).hexdigest(), data))
    assert _all_private(tmp_path / "agents") == []


def test_upload_staging_is_private(tmp_path, umask_000):
    import json

    import cv2
    import numpy as np

    png = cv2.imencode(".png", np.full((40, 48, 3), 90, np.uint8))[1].tobytes()
    doc = {"images": [{"id": 1, "file_name": "a.png"}], "annotations": [{"id": 1, "image_id": 1, "category_id": 1,
                                                                        "bbox": [2, 2, 20, 30]}],
           "categories": [{"id": 1, "name": "closed"}, {"id": 2, "name": "open"}]}
    store = UploadStore(tmp_path / "up", 64 << 20, 1)
    m, stream = bundle_from_files({"annotations.json": json.dumps(doc).encode(), "a.png": png}, "coco")
    uid = store.begin("r1", m)
    store.chunk("r1", uid, 0, stream)
    assert _all_private(tmp_path / "up") == []  # the staging folder and the stream while receiving
    acc = store.commit("r1", uid)
    assert _all_private(tmp_path / "up") == []  # the accepted folder, its images and annotations
    assert (acc.folder / "images" / "000000.png").read_bytes() == png
