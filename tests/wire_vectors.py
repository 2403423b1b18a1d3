"""The wire format's test vectors (docs/wire-vectors.json), and how they were made.

Each vector is one frame as hex plus the message it holds, written as plain JSON so that a
reader in another language can check a decoder against it without Python:

    {"name": ..., "message": "ProposalsReply", "type_id": 11, "fields": {...}, "hex": "44465700..."}

``fields`` holds every field of the message: JSON scalars as they are, a ``bytes`` body as
``{"hex": "..."}``, an array body as ``{"dtype": "float32", "shape": [n, 7], "values": [...]}``
(row-major; every value is exactly representable in float32, so comparisons are exact).

tests/test_wire_spec.py decodes each hex frame with the project's wire module, compares it
field by field with ``fields``, and re-encodes it bit for bit. Beside them, ``refusals``: frames
a decoder must refuse, each with the error code a server answers (``{"name", "hex", "code",
"why"}``), one for each rule of the spec that a valid-looking frame can break. The JSON file is
the fixed reference: vectors are added, never changed, except with a new format version (``python
tests/wire_vectors.py`` rewrites it), and never to make a failing test pass.
"""
from __future__ import annotations

import dataclasses
import json
import struct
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
        # floats that Python's shortest form writes with an exponent, top-level and nested (section 4.1)
        ("job-status-exponents", wire.JobStatus(robot_id="r1", job_id=8, state="running", progress=1.5e-05,
                                                message="fitting", worker_id="w1",
                                                metrics={"adapted": {"loss": 2.5e-07, "pixels": 1e16, "tiny": -1e-05}},
                                                stamp=1765778400.25)),
        # nested message objects: JobStatus objects in a JobList, in JobStatus's field order
        ("job-list-nested", wire.JobList(robot_id="r1", jobs=[_job(9, "running", 0.25, None), _job(7, "succeeded", 1.0, 2)])),
        # an error reply that echoes the request_id of a refused frame whose header was readable (section 8)
        ("error-echoes-request-id", wire.ErrorReply(code="bad_request",
                                                    message="bad request frame: ProposalsRequest: unknown field(s) 'extra'",
                                                    request_id="req-0004")),
    ]


def _job(job_id: int, state: str, progress: float, version: int | None) -> dict:
    status = wire.JobStatus(robot_id="r1", job_id=job_id, state=state, progress=progress, worker_id="w1", version=version,
                            outcome=None if version is None else "champion",
                            metrics=None if version is None else {"adapted": {"map": 61.5}}, stamp=1765778400.5)
    return dataclasses.asdict(status)


def _frame(type_id: int, head: bytes, body: bytes = b"", version: int = 1) -> bytes:
    return struct.pack(">4sHHI", b"DFW\x00", version, type_id, len(head)) + head + struct.pack(">I", len(body)) + body


def _refusals() -> list[tuple[str, bytes, str, str]]:
    """(name, frame, code, why): frames a decoder refuses, one per rule of the spec."""
    f32_rows = struct.pack("<7f", 0.5, 0.5, 0.25, 0.25, 0.9, 0.8, 0.1)
    reply = ('{"request_id":"q","model_id":"m","model_version":"1","image_width":8,"image_height":8,'
             '"inference_ms":1.0,"responder_id":"t","batch_size":1,"server_ms":0.0')
    return [
        ("float64-proposals", _frame(11, (reply + ',"_dtype":"float64","_shape":[1,7]}').encode(), struct.pack("<7d", *struct.unpack("<7f", f32_rows))),
         "bad_request", "ProposalsReply.proposals is float32 only: another allowed dtype is refused"),
        ("six-column-proposals", _frame(11, (reply + ',"_dtype":"float32","_shape":[1,6]}').encode(), f32_rows[:24]),
         "bad_request", "ProposalsReply.proposals has exactly 7 columns"),
        ("duplicate-key", _frame(120, b'{"robot_id":"r1","job_id":1,"job_id":2}'), "bad_request",
         "a key appears twice in an object"),
        ("invalid-utf8", _frame(120, b'{"robot_id":"r\xff1","job_id":1}'), "bad_request", "the header is not UTF-8"),
        ("lone-surrogate", _frame(120, b'{"robot_id":"r\\ud800","job_id":1}'), "bad_request",
         "a \\u escape of a lone surrogate is not Unicode text"),
        ("integer-too-large", _frame(120, b'{"robot_id":"r1","job_id":9007199254740992}'), "bad_request",
         "an integer beyond 2**53 - 1"),
        ("nested-integer-too-large", _frame(141, b'{"robot_id":"r1","state":"running","frames":1,"fps":1.0,'
                                                 b'"detail":{"n":-9007199254740992}}'), "bad_request",
         "the integer rule holds at every depth"),
        ("index-negative", _frame(101, b'{"robot_id":"r1","upload_id":"u","index":-1}'), "bad_request", "an index below 0"),
        ("version-zero", _frame(134, b'{"robot_id":"r1","versions":[{"version":0,"sha256":"' + b"ab" * 32 + b'"}]}'),
         "bad_request", "versions count from 1, nested ones too"),
        ("nested-job-missing-field", _frame(122, b'{"robot_id":"r1","jobs":[{"robot_id":"r1","state":"queued"}]}'),
         "bad_request", "a nested JobStatus lacks its required job_id"),
        ("nested-job-unknown-key", _frame(122, b'{"robot_id":"r1","jobs":[{"robot_id":"r1","job_id":1,"state":"queued",'
                                               b'"extra":1}]}'), "bad_request", "a nested JobStatus has an unknown key"),
        ("nested-job-of-another-robot", _frame(122, b'{"robot_id":"r1","jobs":[{"robot_id":"r2","job_id":1,"state":"queued"}]}'),
         "bad_request", "a JobList holds only its own robot's jobs"),
        ("bytes-body-described", _frame(101, b'{"robot_id":"r1","upload_id":"u","index":0,"_dtype":"uint8","_shape":[4]}', b"test"),
         "bad_request", "a bytes body has no header key"),
        ("float-for-int", _frame(120, b'{"robot_id":"r1","job_id":1.0}'), "bad_request", "an int field does not take 1.0"),
        ("trailing-bytes", _frame(133, b'{"robot_id":"r1"}') + b"\x00", "bad_request", "bytes after the body"),
        ("version-2", _frame(133, b'{"robot_id":"r1"}', version=2), "unsupported_version", "a format version not spoken"),
        ("unknown-type", _frame(999, b"{}"), "unknown_type", "a type id nobody registered"),
    ]


def build_refusals() -> list[dict]:
    return [{"name": name, "hex": frame.hex(), "code": code, "why": why} for name, frame, code, why in _refusals()]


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


def load_refusals() -> list[dict]:
    return json.loads(VECTORS_PATH.read_text())["refusals"]


def main() -> int:
    doc = {"format_version": wire.FORMAT_VERSION, "spec": "docs/wire-format.md", "vectors": build_vectors(),
           "refusals": build_refusals()}
    VECTORS_PATH.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {len(doc['vectors'])} vectors and {len(doc['refusals'])} refusals to {VECTORS_PATH.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
