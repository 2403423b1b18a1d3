"""Hostile uploads and dataset folders: path traversal, existence oracles, server paths in
messages, decompression bombs and oversized images, malformed manifests and COCO fields."""
from __future__ import annotations

import json
import weakref

import cv2
import numpy as np
import pytest
from image_bombs import header_bomb

import perception_common.samples as samples_mod
from fleet.services.uploads import UploadRefused, UploadStore, read_accepted
from perception_common.images import ImageLimits
from perception_common.sample_formats import read_voc, write_voc
from perception_common.samples import Sample, SampleError, read_coco
from perception_common.transport import wire
from perception_common.transport.bundle import BundleError, BundleFile, Manifest, bundle_from_files, iter_chunks


def _png(seed: int = 0, w: int = 64, h: int = 48) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


def _coco(names: list[str], box=(4, 4, 20, 30)) -> bytes:
    return json.dumps({
        "images": [{"id": i + 1, "file_name": n} for i, n in enumerate(names)],
        "annotations": [{"id": i + 1, "image_id": i + 1, "category_id": 1, "bbox": list(box)} for i in range(len(names))],
        "categories": [{"id": 1, "name": "closed"}, {"id": 2, "name": "open"}]}).encode()


def _commit(tmp_path, files: dict, fmt: str = "coco", min_samples: int = 1, **kw) -> UploadRefused:
    store = UploadStore(tmp_path / "up", 64 << 20, min_samples, **kw)
    m, stream = bundle_from_files(files, fmt, chunk_size=1 << 16)
    uid = store.begin("r1", Manifest.from_json(m.to_json()))
    for i, data in iter_chunks(stream, m.chunk_size):
        store.chunk("r1", uid, i, data)
    with pytest.raises(UploadRefused) as e:
        store.commit("r1", uid)
    assert not (tmp_path / "up" / "r1").exists() and list((tmp_path / "up" / ".staging").iterdir()) == []
    assert str(tmp_path) not in str(e.value)  # never a server path
    return e.value


def test_coco_file_names_cannot_leave_the_upload(tmp_path):
    secret = tmp_path / "secret.png"
    secret.write_bytes(_png(1))
    messages = []
    for name in (str(secret), "../../secret.png", "../../../../../../etc/passwd", "images/../../x.png",
                 "C:\\Windows\\x.png", "../../no-such-file.png", str(tmp_path / "no-such-file.png")):
        e = _commit(tmp_path, {"annotations.json": _coco(["a.png", name]), "a.png": _png()})
        assert e.code == "bad_samples" and "images[1].file_name" in str(e), str(e)
        messages.append(str(e))
    # one answer whatever the name, whether the named server file exists or not: no oracle
    assert len(set(messages)) == 1, messages


def test_voc_filename_cannot_leave_the_upload(tmp_path):
    (tmp_path / "secret.png").write_bytes(_png(1))
    xml = (b"<annotation><filename>../../secret.png</filename><object><name>open</name><bndbox><xmin>1</xmin>"
           b"<ymin>1</ymin><xmax>9</xmax><ymax>9</ymax></bndbox></object></annotation>")
    e = _commit(tmp_path, {"Annotations/a.xml": xml, "JPEGImages/a.png": _png()}, fmt="voc")
    assert e.code == "bad_samples" and "Annotations/a.xml: <filename>" in str(e) and "'..' are refused" in str(e)


def test_links_out_of_a_local_dataset_are_refused(tmp_path):
    write_voc(_one_sample(), tmp_path / "ds")
    outside = tmp_path / "outside.png"
    outside.write_bytes(_png(2))
    img = next((tmp_path / "ds" / "JPEGImages").glob("*.png"))
    img.unlink()
    img.symlink_to(outside)
    with pytest.raises(SampleError, match="leads outside the dataset folder") as e:
        read_voc(tmp_path / "ds")
    assert str(tmp_path) not in str(e.value)


def _one_sample():
    return [Sample(cv2.imdecode(np.frombuffer(_png(3), np.uint8), cv2.IMREAD_COLOR), [[2, 2, 20, 20]], [1], "s0")]


def test_errors_name_files_relative_to_the_dataset(tmp_path):
    e = _commit(tmp_path, {"annotations.json": _coco(["images/a.png", "images/missing.png"]), "images/a.png": _png()})
    assert str(e).startswith("images/missing.png: cannot read the image")  # inside the upload: named
    with pytest.raises(SampleError) as local:
        read_coco(tmp_path / "nowhere")
    assert str(tmp_path) not in str(local.value)


@pytest.mark.parametrize("fmt", ["PNG", "JPEG", "WEBP", "BMP", "TIFF"])
def test_pixel_bombs_in_uploads_are_refused_before_decoding(tmp_path, fmt, monkeypatch):
    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: decoded.append(1) or real(*a))
    ext = {"JPEG": "jpg", "WEBP": "webp", "TIFF": "tif"}.get(fmt, fmt.lower())
    e = _commit(tmp_path, {"annotations.json": _coco(["a.png", f"b.{ext}"]), "a.png": _png(),
                           f"b.{ext}": header_bomb(fmt, 6000, 5000)})
    assert e.code == "bad_samples" and f"b.{ext}" in str(e) and "6000x5000 pixels exceeds the cap" in str(e)
    assert len(decoded) == 1  # only a.png was decoded


def test_oversized_image_is_refused_at_begin(tmp_path):
    store = UploadStore(tmp_path / "up", 512 << 20, 1, image_limits=ImageLimits(max_bytes=8 << 20))
    big = Manifest([BundleFile("annotations.json", 100, "a" * 64), BundleFile("images/big.jpg", 50 << 20, "b" * 64)],
                   sha256="c" * 64)
    e = pytest.raises(UploadRefused, store.begin, "r1", big).value
    assert e.code == "too_large" and "images/big.jpg of 50.0 MiB exceeds the cap of 8.0 MiB per image" in str(e)
    assert list((tmp_path / "up" / ".staging").iterdir()) == []  # nothing staged, nothing to send
    huge_json = Manifest([BundleFile("annotations.json", 40 << 20, "a" * 64)], sha256="c" * 64)
    assert pytest.raises(UploadRefused, store.begin, "r1", huge_json).value.code == "too_large"


@pytest.mark.parametrize("patch, field", [
    ({"chunk_size": 0}, "chunk_size"),
    ({"chunk_size": "1024"}, "chunk_size"),
    ({"files": [{"name": "a", "size": 1e999, "sha256": "0" * 64}]}, "files[0].size"),
    ({"files": [{"name": "a", "size": -4, "sha256": "0" * 64}]}, "files[0].size"),
    ({"files": [{"name": 7, "size": 1, "sha256": "0" * 64}]}, "files[0].name"),
    ({"files": ["a.png"]}, "files[0]"),
    ({"files": {"a": 1}}, "'files' list"),
    ({"meta": "x"}, "'meta'"),
])
def test_malformed_manifests_name_the_field(patch, field):
    m, _ = bundle_from_files({"a.txt": b"abc"}, "coco")
    d = json.loads(m.to_json())
    d.pop("total_size"), d.pop("n_chunks")
    d.update(patch)
    with pytest.raises(BundleError) as e:
        Manifest.from_json(json.dumps(d))
    assert field in str(e.value)


@pytest.mark.parametrize("doc, field", [
    ({"images": [{"id": [1], "file_name": "a.png"}]}, "images[0].id"),
    ({"images": [{"id": 1, "file_name": 5}]}, "images[0].file_name"),
    ({"images": [{"id": 1, "file_name": "a.png"}], "annotations": {"x": 1}}, "'annotations' must be a list"),
    ({"images": [{"id": 1, "file_name": "a.png"}], "annotations": [{"image_id": 1, "category_id": 1, "bbox": "1 2 3 4"}]}, "annotations[0].bbox"),
    ({"images": [{"id": 1, "file_name": "a.png"}], "annotations": [{"image_id": 1, "category_id": 1, "bbox": [1, 2, 3, 1e999]}]}, "annotations[0].bbox[3]"),
    ({"images": [{"id": 1, "file_name": "a.png"}], "annotations": [{"image_id": 1, "category_id": 1, "bbox": [1, True, 3, 4]}]}, "annotations[0].bbox[1]"),
    ({"images": [{"id": 1, "file_name": "a.png"}], "annotations": [{"image_id": [1], "category_id": 1, "bbox": [1, 2, 3, 4]}]}, "annotations[0].image_id"),
    ({"images": [{"id": 1, "file_name": "a.png"}], "annotations": [{"image_id": 1, "category_id": "1", "bbox": [1, 2, 3, 4]}]}, "annotations[0].category_id"),
    ({"images": [{"id": 1, "file_name": "a.png"}], "categories": [["closed"]]}, "categories[0]"),
    ({"images": [{"id": 1, "file_name": "a.png"}], "categories": {"1": "closed"}}, "'categories' must be a list"),
    ({"images": [{"id": 1, "file_name": "a.png"}, {"id": 1, "file_name": "b.png"}]}, "images[1].id"),
])
def test_coco_fields_of_the_wrong_type_are_bad_samples(tmp_path, doc, field):
    e = _commit(tmp_path, {"annotations.json": json.dumps(doc).encode(), "a.png": _png(), "b.png": _png(1)})
    assert e.code == "bad_samples" and str(e).startswith("annotations.json: ") and field in str(e), str(e)


def test_non_utf8_yolo_label_is_a_bad_sample_file(tmp_path):
    files = {"images/a.png": _png(), "labels/a.txt": b"0 0.5 0.5 0.2 0.2\n\xff\xfe\x00bad\n"}
    e = _commit(tmp_path, files, fmt="yolo")
    assert e.code == "bad_samples" and "labels/a.txt: not UTF-8 text" in str(e)


def test_accepted_upload_is_streamed_one_sample_at_a_time(tmp_path, monkeypatch):
    """The commit never holds all decoded images: each is written before the next is read."""
    decoded, alive_at_add = [], []
    real_decode, real_add = samples_mod.decode_image, samples_mod.CocoWriter.add_file

    def decode(*a, **k):
        img = real_decode(*a, **k)
        decoded.append(weakref.ref(img))
        return img

    def add(self, s, name):
        alive_at_add.append(sum(r() is not None for r in decoded))
        return real_add(self, s, name)

    monkeypatch.setattr(samples_mod, "decode_image", decode)
    monkeypatch.setattr(samples_mod.CocoWriter, "add_file", add)
    names = [f"images/{i}.png" for i in range(6)]
    files = {"annotations.json": _coco(names), **{n: _png(i) for i, n in enumerate(names)}}
    store = UploadStore(tmp_path / "up", 64 << 20, 1)
    m, stream = bundle_from_files(files, "coco")
    uid = store.begin("r1", m)
    store.chunk("r1", uid, 0, stream)
    acc = store.commit("r1", uid)
    assert len(decoded) == 6 and max(alive_at_add) == 1
    assert acc.n_samples == 6 and len(read_coco(acc.folder)) == 6


def test_an_accepted_image_is_stored_as_uploaded_within_the_upload_caps(tmp_path):
    """Finding (issue #21): a 4.5 MB JPEG was stored as a 50 MB PNG, over the responder's cap.
    The stored file is the uploaded one, byte for byte, so it still fits the caps it passed."""
    noise = np.random.default_rng(0).integers(0, 255, (300, 400, 3), dtype=np.uint8)
    jpg = cv2.imencode(".jpg", noise, [cv2.IMWRITE_JPEG_QUALITY, 40])[1].tobytes()
    cap = 2 * len(jpg)
    store = UploadStore(tmp_path / "up", 64 << 20, 1, image_limits=ImageLimits(max_bytes=cap))
    m, stream = bundle_from_files({"annotations.json": _coco(["a.jpg"]), "a.jpg": jpg}, "coco")
    uid = store.begin("r1", m)
    store.chunk("r1", uid, 0, stream)
    acc = store.commit("r1", uid)
    assert (acc.folder / "images" / "000000.jpg").read_bytes() == jpg
    [s] = read_coco(acc.folder, limits=ImageLimits(max_bytes=cap))  # the upload's caps (the responder's) still hold
    assert s.image.shape == (300, 400, 3)
    [s] = read_accepted(acc.folder)  # the worker's way
    assert s.image.shape == (300, 400, 3)


def test_refusal_messages_fit_the_wire():
    e = UploadRefused("bad_samples", "x" * 9000)
    assert len(str(e)) == UploadRefused.MAX_MESSAGE
    assert wire.decode(wire.encode(wire.UploadError(e.code, str(e)))).code == "bad_samples"
