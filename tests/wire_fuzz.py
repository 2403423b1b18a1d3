"""A seeded fuzzer of the wire decoder, shared by tests/test_wire_fuzz.py (the default suite)
and benchmarks/bench_wire_fuzz.py (200,000 frames).

For each registered message type it starts from a valid example frame and applies one random
mutation: structure-aware ones on the header (a field replaced by a hostile value: a list, a
huge or negative number, 1e999, NaN written as text, a long string; a field removed or added;
``_dtype`` / ``_shape`` replaced, including shapes whose int64 product wraps around), float
arrays holding NaN/inf, and raw byte flips, truncations and insertions. Lengths in the prefix
are rewritten to match for the structured mutations, so they reach the field checks.

The property: ``wire.decode`` raises ``WireError`` or returns a message that ``wire.encode``
accepts again (so nothing invalid gets through: no NaN, no field out of its range), and that an
independent reading of docs/wire-format.md's ranges (``out_of_range``: by field name, so a field
added later is covered too) finds nothing out of range in it.
"""
from __future__ import annotations

import dataclasses
import json
import random
import struct
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from perception_common.transport import wire

SHA = "ab" * 32
HOSTILE = [None, True, False, 0, -1, -(2**63) - 1, 2**63, 2**64 + 5, 10**400, -10**400, 1.5, -1e-9, 1e308, -1e308,
           "", "x" * 5000, "\u0000", "champion", [], [1, "a"], [[[[[]]]]], {}, {"a": float("nan")}, {"_": [1e308]}]
RAW_VALUES = ["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1" + "0" * 400, "[" * 50 + "]" * 50, "01", "1.", "+1"]
DTYPES = ["float32", "float64", "float16", "uint8", "int64", "int32", "bool", "object", "<f4", ">f4", "U10", "V8",
          ["float32"], {"a": 1}, 7, None, ""]
SHAPES = [[], [0], [0, 7], [-1, 7], [2**62, 7], [2**63, 2], [2**61, 8], [7, 2**61], [1] * 9, [1.0, 7], [True, 7],
          "3,7", None, [10**400, 7], [2**32, 2**32], [0, 2**40]]


def examples() -> list:
    """One valid message of every registered type."""
    rng = np.random.default_rng(0)
    props = rng.random((6, 7), dtype=np.float32)
    return [
        wire.ErrorReply("busy", "queue full", "r1"),
        wire.ProposalsRequest(b"\xff\xd8\xff" + bytes(64), 30, "req-1", "robot-1"),
        wire.ProposalsReply(props, "req-1", "tasknet", "1", 320, 240, 12.5, "tasknet-0", 2, 14.0),
        wire.OnboardBegin("r1", {"files": [{"name": "a.json", "size": 3, "sha256": SHA}], "chunk_size": 1024,
                                 "format": "coco", "sha256": SHA}, "house1"),
        wire.OnboardChunk("r1", "u1", 0, b"abc"),
        wire.OnboardCommit("r1", "u1"),
        wire.OnboardAbort("r1", "u1"),
        wire.UploadAck("u1", 1, 3),
        wire.UploadError("bad_samples", "images[0].file_name ...", "u1"),
        wire.OnboardAccepted("r1", "u1", 4, 12),
        wire.JobStatusQuery("r1", 3),
        wire.JobStatus("r1", 3, "running", 0.5, "training", "w1", 2, "champion", {"adapted": {"map": 0.5}}, None, 1.0),
        wire.JobList("r1", [{"robot_id": "r1", "job_id": 3, "state": "queued"}]),
        wire.ChampionAnnouncement("r1", 2, SHA, 1000, {"map": 0.4}, 1.0, "c2lnbmF0dXJl"),
        wire.AdapterFetchRequest("r1", "champion", 0, 4096, 2),
        wire.AdapterChunk("r1", 2, SHA, 5000, 1, 2, 4096, None, b"x" * 904),
        wire.AdapterVersionsQuery("r1"),
        wire.AdapterVersionList("r1", [{"version": 2, "sha256": SHA}]),
        wire.AliasMoved("r1", "champion", "rollback", 5, 1, 2, SHA, "c2lnbmF0dXJl", "rollback", 1.0),
        wire.Detections("r1", 7, "cam0:7", "adapted", 320, 240, 30.0, 2, 1.0,
                        np.array([[1, 2, 30, 40, 0.9, 1]], np.float32)),
        wire.Health("r1", "running", 100, 4.0, 2, 0, 300.0, {"adapted_frames": 3}, 1.0),
    ]


def _frame(type_id: int, head: bytes, body: bytes) -> bytes:
    return struct.pack(">4sHHI", wire.MAGIC, wire.FORMAT_VERSION, type_id, len(head)) + head + struct.pack(">I", len(body)) + body


def _split(frame: bytes) -> tuple[int, dict, bytes]:
    _, _, type_id, head_len = struct.unpack_from(">4sHHI", frame)
    head = json.loads(frame[12:12 + head_len])
    return type_id, head, frame[16 + head_len:]


def _dumps(header: dict) -> bytes:
    return json.dumps(header, separators=(",", ":"), allow_nan=True).encode()


def mutate(rng: random.Random, frame: bytes, parts: tuple[int, dict, bytes] | None = None) -> bytes:
    """One random mutation of a valid frame (``parts``: its ``_split``, to skip re-parsing)."""
    type_id, header, body = parts or _split(frame)
    header = dict(header)
    kind = rng.randrange(10)
    keys = list(header)
    if kind <= 2 and keys:  # a field replaced by a hostile value
        header[rng.choice(keys)] = rng.choice(HOSTILE)
        return _frame(type_id, _dumps(header), body)
    if kind == 3 and keys:  # a field replaced by raw JSON text (NaN, 1e999, deep nesting...)
        key = rng.choice(keys)
        header[key] = "@RAW@"
        head = _dumps(header).replace(b'"@RAW@"', rng.choice(RAW_VALUES).encode())
        return _frame(type_id, head, body)
    if kind == 4:  # a field removed, or an unknown one added
        if keys and rng.random() < 0.5:
            del header[rng.choice(keys)]
        else:
            header[rng.choice(["extra", "_dtype", "_shape", "__class__", ""])] = rng.choice(HOSTILE)
        return _frame(type_id, _dumps(header), body)
    if kind == 5 and "_dtype" in header:  # array metadata
        if rng.random() < 0.5:
            header["_dtype"] = rng.choice(DTYPES)
        else:
            header["_shape"] = rng.choice(SHAPES)
        return _frame(type_id, _dumps(header), body)
    if kind == 6 and "_dtype" in header and header["_dtype"] == "float32" and body:  # NaN / inf / huge values
        arr = np.frombuffer(body, "<f4").copy()
        arr[rng.randrange(arr.size)] = rng.choice([np.nan, np.inf, -np.inf, 1e30, -1e30, -1.0, 3.0, 1e-45])
        return _frame(type_id, _dumps(header), arr.tobytes())
    if kind == 7:  # numeric fields pushed to their edges
        nums = [k for k, v in header.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if nums:
            header[rng.choice(nums)] = rng.choice([-1, -0.5, 0, 1, 2**31, 2**53 + 1, 10**18, 1e300, -1e300])
            return _frame(type_id, _dumps(header), body)
    out = bytearray(frame)  # raw bytes: flip, truncate, insert, prefix lengths
    op = rng.randrange(4)
    if op == 0:
        for _ in range(rng.randint(1, 4)):
            out[rng.randrange(len(out))] = rng.randrange(256)
    elif op == 1:
        del out[rng.randrange(len(out)):]
    elif op == 2:
        at = rng.randrange(len(out) + 1)
        out[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
    else:
        head_len = struct.unpack_from(">I", frame, 8)[0]
        at = rng.choice([8, 12 + head_len])  # the header or the body length
        out[at:at + 4] = struct.pack(">I", rng.choice([0, 1, 2**31, 2**32 - 1, len(out)]))
    return bytes(out)


MAX_INT = 2**53 - 1  # docs/wire-format.md section 4.1: every integer in a header
# Lower bounds by field name (section 6): ids and versions count from 1, indices, sizes and
# counts from 0. Names, not types, so that a field another change adds is judged too.
FROM_ONE = ("job_id", "version", "adapter_version", "batch_size", "chunk_size")
FROM_ZERO = ("index", "received", "n_chunks", "total_size", "size", "n_samples", "frame_index", "frames",
             "tasknet_failures", "width", "height")


def out_of_range(msg) -> list[str]:
    """What in a decoded message lies outside the spec's ranges, read independently of the
    wire module: any integer (nested ones too) beyond +-(2**53 - 1); an id, version, index,
    size or count below its lower bound."""
    bad = []

    def walk(where: str, value) -> None:
        if isinstance(value, bool):
            return
        if isinstance(value, int) and not -MAX_INT <= value <= MAX_INT:
            bad.append(f"{where}={value}")
        elif isinstance(value, dict):
            for k, v in value.items():
                walk(f"{where}.{k}", v)
        elif isinstance(value, list):
            for v in value:
                walk(where, v)

    for f in dataclasses.fields(msg):
        value = getattr(msg, f.name)
        walk(f.name, value)
        if isinstance(value, int) and not isinstance(value, bool):
            if (f.name in FROM_ONE and value < 1) or (f.name in FROM_ZERO and value < 0):
                bad.append(f"{f.name}={value}")
    for i, job in enumerate(getattr(msg, "jobs", None) or []):  # nested JobStatus objects
        for name in ("job_id", "version"):
            if isinstance(job, dict) and isinstance(job.get(name), int) and job[name] < 1:
                bad.append(f"jobs[{i}].{name}={job[name]}")
    return bad


@dataclass
class FuzzStats:
    frames: int = 0
    wire_errors: int = 0
    safety_net: int = 0  # WireErrors from decode's catch-all, not from a specific check
    accepted: int = 0
    other: Counter = field(default_factory=Counter)  # "TypeError in ProposalsReply" -> count
    invalid_accepted: Counter = field(default_factory=Counter)  # decoded but not re-encodable
    out_of_range: Counter = field(default_factory=Counter)  # decoded with a value out_of_range finds
    examples: list = field(default_factory=list)  # a few failing frames (hex) to reproduce


def run(frames_per_type: int, seed: int = 0) -> dict[str, FuzzStats]:
    """Fuzz every message type -> stats per type name."""
    rng = random.Random(seed)
    out: dict[str, FuzzStats] = {}
    for msg in examples():
        name = type(msg).__name__
        st = out.setdefault(name, FuzzStats())
        frame = wire.encode(msg)
        parts = _split(frame)
        for _ in range(frames_per_type):
            bad = mutate(rng, frame, parts)
            st.frames += 1
            try:
                back = wire.decode(bad)
            except wire.WireError as e:
                st.wire_errors += 1
                st.safety_net += "malformed message (" in str(e)
                continue
            except Exception as e:
                st.other[f"{type(e).__name__}"] += 1
                if len(st.examples) < 3:
                    st.examples.append(bad.hex())
                continue
            st.accepted += 1
            for what in out_of_range(back):
                st.out_of_range[f"{name}.{what.split('=')[0]}"] += 1
            try:
                wire.encode(back)
            except Exception as e:
                st.invalid_accepted[f"{type(e).__name__}: {str(e)[:60]}"] += 1
                if len(st.examples) < 3:
                    st.examples.append(bad.hex())
    return out
