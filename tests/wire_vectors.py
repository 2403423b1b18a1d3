"""The wire format's test vectors (docs/wire-vectors.json), and how they were made.

Each vector is one frame as hex plus the message it holds, written as plain JSON so that a
reader in another language can check a decoder against it without Python:

    {"name": ..., "message": "ProposalsReply", "type_id": 11, "fields": {...}, "hex": "44465700..."}

``fields`` holds every field of the message: JSON scalars as they are, a ``bytes`` body as
``{"hex": "..."}``, an array body as ``{"dtype": "float32", "shape": [n, 7], "values": [...]}``
(row-major; every value is exactly representable in float32, so comparisons are exact).

tests/test_wire_spec.py decodes each hex frame with the project's wire module, compares it
field by field with ``fields``, and re-encodes it bit for bit. The JSON file is the fixed
reference: regenerate it (``python tests/wire_vectors.py``) only when the format version is
bumped, never to make a failing test pass.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from perception_common.transport import wire

ROOT = Path(__file__).resolve().parents[1]
VECTORS_PATH = ROOT / "docs" / "wire-vectors.json"
SHA = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"  # sha256(b"test")


def _messages() -> list[tuple[str, object]]:
    proposals = np.array([[0.5, 0.5, 0.25, 0.75, 0.875, 0.125, 0.75],
                          [0.25, 0.5, 0.125, 0.5, 0.5, 0.5, 0.25]], np.float32)
    boxes = np.array([[16.0, 8.0, 96.0, 232.0, 0.90625, 1.0]], np.float32)
    png_magic = b"\x89PNG\r\n\x1a\n"  # the frame carries the image's bytes as they are
    return [
        ("proposals-request", wire.ProposalsRequest(image=png_magic, k=100, request_id="req-0001", client_id="robot-7")),
        ("proposals-request-minimal", wire.ProposalsRequest(image=b"\xff\xd8\xff\xe0", k=1, request_id="r")),
        ("proposals-reply", wire.ProposalsReply(proposals=proposals, request_id="req-0001", model_id="tasknet",
                                                model_version="3f2a9c1b7d0e", image_width=320, image_height=240,
                                                inference_ms=12.5, responder_id="tasknet-0", batch_size=2, server_ms=14.25)),
        ("proposals-reply-empty", wire.ProposalsReply(proposals=np.zeros((0, 7), np.float32), request_id="req-0002",
                                                      model_id="tasknet", model_version="3f2a9c1b7d0e", image_width=8,
                                                      image_height=8, inference_ms=1.0, responder_id="tasknet-0")),
        ("error-busy", wire.ErrorReply(code="busy", message="responder tasknet-0 queue full (64 waiting)",
                                       request_id="req-0001", retry_after_s=0.5)),
        ("error-bad-k", wire.ErrorReply(code="bad_k", message="k must be in [1, 1000], got 0", request_id="req-0003")),
        ("upload-error-busy", wire.UploadError(code="busy", message="16 uploads in progress", retry_after_s=1.0)),
        ("onboard-begin", wire.OnboardBegin(robot_id="r1", manifest={
            "files": [{"name": "annotations.json", "size": 4, "sha256": SHA}], "chunk_size": 1048576,
            "format": "coco", "sha256": SHA, "meta": {}, "total_size": 4, "n_chunks": 1}, environment="house1")),
        ("onboard-chunk", wire.OnboardChunk(robot_id="r1", upload_id="u-5f3c", index=0, data=b"test")),
        ("onboard-commit", wire.OnboardCommit(robot_id="r1", upload_id="u-5f3c")),
        ("onboard-abort", wire.OnboardAbort(robot_id="r1", upload_id="u-5f3c")),
        ("upload-ack", wire.UploadAck(upload_id="u-5f3c", received=1, n_chunks=1)),
        ("onboard-accepted", wire.OnboardAccepted(robot_id="r1", upload_id="u-5f3c", job_id=7, n_samples=40)),
        ("job-status-query", wire.JobStatusQuery(robot_id="r1", job_id=7)),
        ("job-status", wire.JobStatus(robot_id="r1", job_id=7, state="succeeded", progress=1.0, message="gate passed",
                                      worker_id="w1", version=2, outcome="champion",
                                      metrics={"adapted": {"map": 61.5}, "tasknet": {"map": 48.25}}, stamp=1765778400.0)),
        ("job-list", wire.JobList(robot_id="r1", jobs=[{"robot_id": "r1", "job_id": 7, "state": "queued", "progress": 0.0}])),
        ("champion-announcement", wire.ChampionAnnouncement(robot_id="r1", version=2, sha256=SHA, size=4,
                                                            stamp=1765778400.0, signature="c2lnbmF0dXJl")),
        ("adapter-fetch-request", wire.AdapterFetchRequest(robot_id="r1", ref="champion", index=0, chunk_size=1048576)),
        ("adapter-chunk", wire.AdapterChunk(robot_id="r1", version=2, sha256=SHA, total_size=4, index=0, n_chunks=1,
                                            chunk_size=1048576, data=b"test", signature="c2lnbmF0dXJl")),
        ("adapter-versions-query", wire.AdapterVersionsQuery(robot_id="r1")),
        ("adapter-version-list", wire.AdapterVersionList(robot_id="r1", versions=[{"version": 2, "sha256": SHA}])),
        ("alias-moved-rollback", wire.AliasMoved(robot_id="r1", alias="champion", action="rollback", event_id=5, version=1,
                                                 previous=2, sha256=SHA, signature="c2lnbmF0dXJl",
                                                 reason="false positives in the corridor", stamp=1765778400.0)),
        ("detections", wire.Detections(robot_id="r1", frame_index=42, source_id="sim:house1", mode="adapted", width=320,
                                       height=240, latency_ms=21.5, adapter_version=2, stamp=1765778400.5, boxes=boxes)),
        ("health", wire.Health(robot_id="r1", state="running", frames=1200, fps=9.75, adapter_version=2, rss_mb=512.5,
                               stamp=1765778401.0)),
    ]


def describe(msg: object) -> dict:
    """A message's fields as plain JSON (bytes -> {"hex"}, arrays -> {"dtype", "shape", "values"})."""
    out = {}
    for f in dataclasses.fields(msg):  # type: ignore[arg-type]
        value = getattr(msg, f.name)
        if isinstance(value, (bytes, bytearray)):
            value = {"hex": bytes(value).hex()}
        elif isinstance(value, np.ndarray):
            value = {"dtype": value.dtype.name, "shape": list(value.shape), "values": value.reshape(-1).tolist()}
        out[f.name] = value
    return out


def build_vectors() -> list[dict]:
    vectors = []
    for name, msg in _messages():
        frame = wire.encode(msg)
        vectors.append({"name": name, "message": type(msg).__name__, "type_id": type(msg)._wire_type,
                        "fields": describe(msg), "hex": frame.hex()})
    return vectors


def load_vectors() -> list[dict]:
    return json.loads(VECTORS_PATH.read_text())["vectors"]


def main() -> int:
    doc = {"format_version": wire.FORMAT_VERSION, "spec": "docs/wire-format.md", "vectors": build_vectors()}
    VECTORS_PATH.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {len(doc['vectors'])} vectors to {VECTORS_PATH.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
