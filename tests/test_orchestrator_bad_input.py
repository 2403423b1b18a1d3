"""Malformed onboarding and job requests over real Zenoh: each gets a clear error code, never
``internal`` with a raw exception, and nothing is registered."""
from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest
from test_fleet_orchestrator import orch  # noqa: F401 - the orchestrator fixture

from perception_common.transport import keys, wire
from perception_common.transport.bundle import bundle_from_files
from robot_agent.onboarding import OnboardingClient, OnboardingError


def _ask(client, key: str, payload: bytes):
    [r] = list(client.get(key, payload=payload, timeout=10))
    return wire.decode((r.ok if r.ok is not None else r.err).payload.to_bytes())


def _raw_begin(robot: str, manifest_json: str) -> bytes:
    head = f'{{"robot_id":"{robot}","manifest":{manifest_json}}}'.encode()
    return struct.pack(">4sHHI", wire.MAGIC, 1, 100, len(head)) + head + struct.pack(">I", 0)


def test_malformed_manifests_are_not_internal(orch):  # noqa: F811
    o, client, tmp = orch
    m, _ = bundle_from_files({"a.txt": b"abc"}, "coco")
    good = json.loads(m.to_json())
    cases = {
        json.dumps(dict(good, chunk_size=0)): "bad_manifest",
        json.dumps(dict(good, chunk_size=0, n_chunks=1)): "bad_manifest",
        json.dumps(dict(good, files=[{"name": "a.txt", "size": "3", "sha256": "0" * 64}])): "bad_manifest",
        json.dumps(dict(good, files="a.txt")): "bad_manifest",
        json.dumps(good).replace('"size": 3', '"size": 1e999'): "bad_request",  # overflows to inf
        # beyond the wire's integers (docs/wire-format.md 4.1, at every depth): the frame is refused
        json.dumps(good).replace('"size": 3', f'"size": {10**400}'): "bad_request",
        json.dumps(good).replace('"size": 3', f'"size": {2**53 - 1}'): "bad_manifest",  # total_size no longer matches
    }
    for manifest, code in cases.items():
        err = _ask(client, keys.onboard("r1"), _raw_begin("r1", manifest))
        assert isinstance(err, wire.UploadError) and err.code == code, (manifest, err)
        assert "Error:" not in err.message  # no raw exception text
    assert o.store.list_robots().total == 0


def test_wrong_coco_types_and_non_utf8_labels_are_bad_samples(orch):  # noqa: F811
    o, client, tmp = orch
    png = cv2.imencode(".png", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
    doc = {"images": [{"id": i, "file_name": f"{i}.png"} for i in range(4)],
           "annotations": [{"id": 1, "image_id": 0, "category_id": 1, "bbox": {"x": 1}}],
           "categories": [{"id": 1, "name": "closed"}]}
    files = {"annotations.json": json.dumps(doc).encode(), **{f"{i}.png": png for i in range(4)}}
    with pytest.raises(OnboardingError) as e:
        OnboardingClient(client, "r1").upload_bundle(*bundle_from_files(files, "coco"))
    assert e.value.code == "bad_samples" and "annotations[0].bbox" in e.value.message
    files = {**{f"images/{i}.png": png for i in range(4)}, "labels/0.txt": b"\xff\xfe 0 0.5 0.5 0.1 0.1"}
    with pytest.raises(OnboardingError) as e:
        OnboardingClient(client, "r1").upload_bundle(*bundle_from_files(files, "yolo"))
    assert e.value.code == "bad_samples" and "labels/0.txt: not UTF-8" in e.value.message
    assert str(tmp) not in e.value.message
    assert o.store.list_robots().total == 0 and o.store.jobs.list().total == 0


def test_job_query_for_an_unknown_robot_is_not_found(orch):  # noqa: F811
    o, client, tmp = orch
    err = _ask(client, keys.jobs("ghost"), wire.encode(wire.JobStatusQuery("ghost")))
    assert isinstance(err, wire.ErrorReply) and err.code == "not_found" and "ghost" in err.message
