"""The onboarding upload protocol without Zenoh: manifest checks, chunks, commit, refusals."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fleet.services.uploads import UploadRefused, UploadStore
from perception_common.sample_formats import write_voc, write_yolo
from perception_common.samples import Sample, read_coco
from perception_common.transport.bundle import (
    BundleError,
    Manifest,
    bundle_from_files,
    bundle_from_folder,
    iter_chunks,
    safe_name,
)
from robot_agent.onboarding import folder_bundle, samples_bundle


def _samples(n=6, size=(48, 64)):
    rng = np.random.default_rng(1)
    return [Sample(rng.integers(0, 255, (*size, 3), dtype=np.uint8), np.array([[4, 4, 30, 40]], np.float32),
                   np.array([i % 2]), f"s{i}") for i in range(n)]


def _send(store, robot, manifest, stream):
    uid = store.begin(robot, Manifest.from_json(manifest.to_json()))
    for i, data in iter_chunks(stream, manifest.chunk_size):
        store.chunk(robot, uid, i, data)
    return uid


def test_chunked_upload_is_stored_as_coco(tmp_path):
    store = UploadStore(tmp_path / "up", max_upload_bytes=10 << 20, min_samples=4)
    samples = _samples()
    m, stream = samples_bundle(samples, chunk_size=4096, meta={"environment": "e1"})
    assert m.n_chunks > 3  # really chunked
    uid = _send(store, "r1", m, stream)
    acc = store.commit("r1", uid)
    assert acc.n_samples == 6 and acc.meta == {"environment": "e1"}
    assert acc.folder == tmp_path / "up" / "r1" / uid
    back = read_coco(acc.folder)
    assert [s.labels.tolist() for s in back] == [s.labels.tolist() for s in samples]
    assert np.array_equal(back[2].image, samples[2].image)
    assert list((tmp_path / "up" / ".staging").iterdir()) == []  # staging cleaned


@pytest.mark.parametrize("fmt", ["voc", "yolo"])
def test_raw_voc_and_yolo_are_converted_by_the_orchestrator(tmp_path, fmt):
    folder = tmp_path / "src"
    (write_voc if fmt == "voc" else write_yolo)(_samples(5), folder)
    m, stream = folder_bundle(folder, convert=False, chunk_size=8192)
    assert m.format == fmt
    store = UploadStore(tmp_path / "up", 10 << 20, 5)
    acc = store.commit("r2", _send(store, "r2", m, stream))
    assert (acc.folder / "annotations.json").is_file() and len(read_coco(acc.folder)) == 5


def test_robot_side_conversion_sends_coco(tmp_path):
    write_voc(_samples(5), tmp_path / "src")
    m, _ = folder_bundle(tmp_path / "src", convert=True)
    assert m.format == "coco" and m.files[0].name == "annotations.json"


def _refusal(tmp_path, samples=None, tamper=None, min_samples=4, limit=10 << 20, chunks=None):
    store = UploadStore(tmp_path / "up", limit, min_samples)
    m, stream = samples_bundle(samples or _samples(), chunk_size=4096)
    if tamper:
        stream = tamper(stream)
    with pytest.raises(UploadRefused) as e:
        uid = store.begin("r1", m)
        for i, data in iter_chunks(stream, m.chunk_size):
            if chunks is None or i in chunks:
                store.chunk("r1", uid, i, data)
        store.commit("r1", uid)
    assert not (tmp_path / "up" / "r1").exists()  # nothing stored
    assert list((tmp_path / "up" / ".staging").iterdir()) == []
    return e.value


def test_refusals_leave_nothing(tmp_path):
    assert _refusal(tmp_path, limit=1000).code == "too_large"
    assert "exceeds the limit" in str(_refusal(tmp_path, limit=1000))
    assert _refusal(tmp_path, min_samples=50).code == "too_few_samples"
    flip = lambda s: s[:-10] + bytes(b ^ 0xFF for b in s[-10:])  # noqa: E731
    assert _refusal(tmp_path, tamper=flip).code == "checksum"
    assert _refusal(tmp_path, chunks={0, 1}).code == "incomplete"
    out = _samples()
    out[3].boxes = np.array([[10, 10, 500, 40]], np.float32)
    e = _refusal(tmp_path, samples=out)
    assert e.code == "bad_samples" and "outside" in str(e) and "000003" in str(e)
    nodoor = [Sample(s.image, np.zeros((0, 4)), np.zeros(0)) for s in _samples()]
    assert _refusal(tmp_path, samples=nodoor).code == "no_doors"


def test_corrupt_image_and_unknown_class_are_refused(tmp_path):
    files = {"annotations.json": json.dumps({"images": [{"id": 1, "file_name": "a.png"}],
                                             "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5]}],
                                             "categories": [{"id": 1, "name": "closed"}]}).encode(),
             "a.png": b"\x89PNG garbage"}
    store = UploadStore(tmp_path / "up", 1 << 20, 1)
    m, stream = bundle_from_files(files, "coco")
    e = pytest.raises(UploadRefused, store.commit, "r", _send(store, "r", m, stream)).value
    assert e.code == "bad_samples" and "not a decodable" in str(e)
    files["annotations.json"] = files["annotations.json"].replace(b'"closed"', b'"window"')
    m, stream = bundle_from_files(files, "coco")
    e = pytest.raises(UploadRefused, store.commit, "r", _send(store, "r", m, stream)).value
    assert "unknown class 'window'" in str(e)


def test_bad_manifests_and_chunks(tmp_path):
    store = UploadStore(tmp_path / "up", 1 << 20, 1)
    m, stream = bundle_from_files({"a.txt": b"abc"}, "coco")
    for bad in ("../x", "/etc/passwd", "a/../../b", ""):
        with pytest.raises(BundleError):
            safe_name(bad)
    evil = Manifest.from_json(m.to_json().replace('"a.txt"', '"../a.txt"'))
    assert pytest.raises(UploadRefused, store.begin, "r", evil).value.code == "bad_manifest"
    with pytest.raises(BundleError, match="does not match"):
        Manifest.from_json(m.to_json().replace('"total_size": 3', '"total_size": 4'))
    assert pytest.raises(UploadRefused, store.begin, "bad/id", m).value.code == "bad_robot"
    uid = store.begin("r", m)
    assert pytest.raises(UploadRefused, store.chunk, "r", uid, 0, b"abcd").value.code == "bad_chunk"
    assert pytest.raises(UploadRefused, store.chunk, "r", uid, 5, b"a").value.code == "bad_chunk"
    assert pytest.raises(UploadRefused, store.chunk, "other", uid, 0, b"abc").value.code == "unknown_upload"
    store.chunk("r", uid, 0, b"abc")
    store.chunk("r", uid, 0, b"abc")  # a retried chunk is harmless


def test_bundle_from_folder_round_trip(tmp_path):
    (tmp_path / "d" / "sub").mkdir(parents=True)
    (tmp_path / "d" / "sub" / "x.bin").write_bytes(b"x" * 5000)
    (tmp_path / "d" / "y.txt").write_bytes(b"")
    m, stream = bundle_from_folder(tmp_path / "d", "coco", chunk_size=1024)
    assert [f.name for f in m.files] == ["sub/x.bin", "y.txt"] and m.n_chunks == 5
    assert b"".join(c for _, c in iter_chunks(stream, 1024)) == stream
