"""Bounded cost per upload (issue #21, "memory amplification" and "uploads that can never be
processed"): the decoded pixels and samples of an upload are capped with every reference to a
file counted, images are stored as uploaded (once), the worker keeps working copies decoded one
at a time and sends the TaskNet the uploaded file, and the caps are one set of numbers from the
orchestrator to the responder (perception_common/upload_caps.py)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from cloud_tasknet.responder import ResponderConfig
from fleet.services.orchestrator import OrchestratorConfig
from fleet.services.upload_blobs import WorkingUpload, store_upload, working_copy
from fleet.services.uploads import UploadRefused, UploadStore
from perception_common import upload_caps
from perception_common.images import ImageLimits
from perception_common.samples import Sample
from perception_common.transport.bundle import bundle_from_files, iter_chunks
from perception_common.upload_caps import WORKING_MAX_SIDE


def _coco(names: list[str], box=(4, 4, 200, 300)) -> bytes:
    return json.dumps({
        "images": [{"id": i + 1, "file_name": n} for i, n in enumerate(names)],
        "annotations": [{"id": i + 1, "image_id": i + 1, "category_id": 1, "bbox": list(box)} for i in range(len(names))],
        "categories": [{"id": 1, "name": "closed"}, {"id": 2, "name": "open"}]}).encode()


def _flat_png(w: int, h: int) -> bytes:
    return cv2.imencode(".png", np.full((h, w, 3), 77, np.uint8))[1].tobytes()


def _upload(store: UploadStore, files: dict):
    m, stream = bundle_from_files(files, "coco", chunk_size=1 << 16)
    uid = store.begin("r1", m)
    for i, data in iter_chunks(stream, m.chunk_size):
        store.chunk("r1", uid, i, data)
    return store.commit("r1", uid)


def test_repeated_references_to_one_file_count_against_the_pixel_cap(tmp_path):
    """One small PNG of 1000 x 1000 named by 30 COCO entries is 30 M pixels to decode, not 1 M."""
    png = _flat_png(1000, 1000)
    assert len(png) < 20_000
    store = UploadStore(tmp_path / "up", 64 << 20, 1, max_pixels=10 * 10**6)
    with pytest.raises(UploadRefused) as e:
        _upload(store, {"annotations.json": _coco(["a.png"] * 30), "a.png": png})
    assert e.value.code == "too_large" and "pixels" in str(e.value) and "each reference" in str(e.value)
    acc = _upload(store, {"annotations.json": _coco(["a.png"] * 10), "a.png": png})  # exactly at the cap
    assert acc.n_samples == 10
    assert sorted(p.name for p in (acc.folder / "images").iterdir()) == ["000000.png"]  # stored once


def test_the_sample_count_is_capped(tmp_path):
    store = UploadStore(tmp_path / "up", 64 << 20, 1, max_samples=5)
    with pytest.raises(UploadRefused) as e:
        _upload(store, {"annotations.json": _coco(["a.png"] * 6, box=(1, 1, 10, 10)), "a.png": _flat_png(32, 32)})
    assert e.value.code == "too_large" and "more than 5 samples" in str(e.value)


def test_the_caps_are_one_set_of_numbers():
    """An upload the orchestrator accepts has every image within the responder's caps."""
    caps, orch, resp = upload_caps, OrchestratorConfig(), ResponderConfig()
    assert int(orch.max_image_mb * 2**20) == resp.max_image_bytes == caps.DEFAULT_MAX_IMAGE_BYTES == ImageLimits().max_bytes
    assert orch.max_image_pixels == resp.max_image_pixels == caps.DEFAULT_MAX_IMAGE_PIXELS == ImageLimits().max_pixels
    assert int(orch.max_upload_mb * 2**20) == caps.DEFAULT_MAX_UPLOAD_BYTES
    assert orch.max_upload_pixels == caps.DEFAULT_MAX_UPLOAD_PIXELS and orch.max_upload_samples == caps.DEFAULT_MAX_UPLOAD_SAMPLES


def test_the_worker_keeps_working_copies_and_sends_the_uploaded_files(tmp_path, migrated_registry):
    """Finding: a 4096 x 4096 JPEG passed the upload caps, then the worker re-encoded its decoded
    copy to 13.7 MB, over the responder's 8 MiB cap, and every attempt of the job failed. The
    worker now sends the TaskNet the stored file (the uploaded bytes) and keeps a small copy."""
    from adapter_registry.opening import open_store

    rng = np.random.default_rng(0)
    big = cv2.GaussianBlur(rng.integers(0, 255, (1200, 1600, 3), dtype=np.uint8), (0, 0), 2)
    jpg = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    small = _flat_png(320, 320)
    acc = _upload(UploadStore(tmp_path / "up", 64 << 20, 1),
                  {"annotations.json": _coco(["big.jpg", "small.png", "big.jpg"]), "big.jpg": jpg, "small.png": small})
    store = open_store(migrated_registry(tmp_path / "reg.db"), tmp_path / "art")
    try:
        payload = store_upload(store.artifacts, acc.folder).payload()
        with WorkingUpload(store.artifacts, payload) as upload:
            a, b, c = upload.samples
            assert a.image.shape == c.image.shape == (240, WORKING_MAX_SIDE, 3) and b.image.shape == (320, 320, 3)
            assert np.allclose(a.boxes, [[4 * 0.2, 4 * 0.2, 204 * 0.2, 304 * 0.2]], atol=0.01)  # scaled with the image
            assert upload.encoded(a.image) == upload.encoded(c.image) == jpg  # as uploaded: no re-encode
            assert upload.encoded(b.image) == small
            other = np.zeros((8, 8, 3), np.uint8)
            assert upload.encoded(other) is other
    finally:
        store.close()


def test_a_working_copy_keeps_small_images_as_they_are():
    s = Sample(np.zeros((240, 320, 3), np.uint8), [[1, 2, 30, 40]], [0])
    assert working_copy(s) is s
    t = working_copy(Sample(np.zeros((1000, 500, 3), np.uint8), [[100, 200, 300, 1000]], [1]), max_side=100)
    assert t.image.shape == (100, 50, 3) and np.allclose(t.boxes, [[10, 20, 30, 100]])


def test_a_header_announcing_more_than_the_image_cap_is_refused_before_decoding(tmp_path):
    store = UploadStore(tmp_path / "up", 64 << 20, 1, image_limits=ImageLimits(max_pixels=1000 * 999))
    with pytest.raises(UploadRefused) as e:
        _upload(store, {"annotations.json": _coco(["a.png"]), "a.png": _flat_png(1000, 1000)})
    assert e.value.code == "bad_samples" and "exceeds the cap" in str(e.value)


class _RecordingTaskNet:
    def __init__(self) -> None:
        self.sent: list = []

    def wait_for_responders(self, n, timeout_s):
        pass

    def propose(self, image, k):
        self.sent.append(image)
        return np.zeros((0, 7), np.float32), None

    def close(self):
        pass


def test_the_worker_sends_the_tasknet_each_uploaded_file(tmp_path, migrated_registry, zenoh_session):
    """The finding's failing step: the job's TaskNet requests carry the uploaded bytes."""
    import threading

    from fleet.services.registry_access import open_registry
    from fleet.services.worker import Worker, WorkerConfig

    jpg = cv2.imencode(".jpg", np.full((600, 800, 3), 120, np.uint8))[1].tobytes()
    small = _flat_png(320, 320)
    acc = _upload(UploadStore(tmp_path / "up", 64 << 20, 1),
                  {"annotations.json": _coco(["a.jpg", "b.png", "a.jpg"]), "a.jpg": jpg, "b.png": small})
    store = open_registry(migrated_registry(tmp_path / "reg.db"), str(tmp_path / "art"))
    try:
        store.ensure_robot("r1")
        store.jobs.enqueue("r1", store_upload(store.artifacts, acc.folder).payload(), max_attempts=1)

        def adapt(samples, proposals_fn, cfg, progress, cancel, split=None):
            proposals_fn([s.image for s in samples])
            raise ValueError("stop here: the requests are what this test is about")

        tasknet = _RecordingTaskNet()
        worker = Worker(WorkerConfig(worker_id="w1", poll_s=0.1, max_jobs=1), zenoh_session, store=store,
                        tasknet=tasknet, adapt_fn=adapt)
        worker.run(threading.Event())
        worker.close()
        assert sorted(tasknet.sent) == sorted([jpg, small, jpg])  # 4 requests in flight: any order
    finally:
        store.close()
