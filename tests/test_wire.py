"""perception_common.transport.wire: round trips and strict decoding."""
from __future__ import annotations

import json
import random
import struct
from dataclasses import dataclass

import numpy as np
import pytest

from perception_common.transport import wire


def _reply(n: int = 5) -> wire.ProposalsReply:
    rng = np.random.default_rng(n)
    return wire.ProposalsReply(
        proposals=rng.random((n, 7), dtype=np.float32),
        request_id="abc123",
        model_id="tasknet-general",
        model_version="3",
        image_width=320,
        image_height=240,
        inference_ms=12.5,
        responder_id="tasknet-0",
        batch_size=3,
    )


def _messages() -> list:
    return [
        wire.ProposalsRequest(image=bytes(range(256)) * 10, k=100, request_id="r1", client_id="robot-7"),
        wire.ProposalsRequest(image=b"\xff\xd8", k=1, request_id="r2"),
        _reply(5),
        _reply(0),
        wire.ErrorReply(code="bad_image", message="not a decodable JPEG/PNG image (3 bytes)", request_id="r1"),
        wire.ErrorReply(code="busy", message="queue full"),
    ]


def _assert_same(a, b) -> None:
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
        else:
            assert x == y, name


@pytest.mark.parametrize("msg", _messages(), ids=lambda m: type(m).__name__)
def test_round_trip(msg) -> None:
    frame = wire.encode(msg)
    assert frame[:4] == wire.MAGIC
    back = wire.decode(frame)
    _assert_same(msg, back)
    assert wire.encode(back) == frame


def test_every_registered_type_is_covered() -> None:
    covered = {type(m) for m in _messages()}
    tasknet = {c for t, c in wire.registered_types().items() if t < 100}
    assert tasknet <= covered


def test_decoded_array_is_writable_float32() -> None:
    back = wire.decode(wire.encode(_reply(4)))
    assert back.proposals.dtype == np.float32 and back.proposals.flags.writeable
    back.proposals[0, 0] = 1.0


def test_expect_rejects_other_types() -> None:
    frame = wire.encode(wire.ErrorReply(code="busy", message="x"))
    assert isinstance(wire.decode(frame, expect=(wire.ProposalsReply, wire.ErrorReply)), wire.ErrorReply)
    with pytest.raises(wire.WireError, match="expected ProposalsReply") as e:
        wire.decode(frame, expect=wire.ProposalsReply)
    assert e.value.code == "unknown_type"


def _frame(version=wire.FORMAT_VERSION, type_id=10, header=None, body=b"", magic=wire.MAGIC, head_bytes=None) -> bytes:
    head = head_bytes if head_bytes is not None else json.dumps(header if header is not None else {"k": 3, "request_id": "r"}).encode()
    return struct.pack(">4sHHI", magic, version, type_id, len(head)) + head + struct.pack(">I", len(body)) + body


def test_hand_built_frame_decodes() -> None:
    msg = wire.decode(_frame(body=b"img"))
    assert msg == wire.ProposalsRequest(image=b"img", k=3, request_id="r")


@pytest.mark.parametrize(
    "frame, code, match",
    [
        (_frame(magic=b"XXXX"), "bad_request", "magic"),
        (_frame(version=2), "unsupported_version", "unsupported wire format version 2"),
        (_frame(version=0), "unsupported_version", "version 0"),
        (_frame(type_id=999), "unknown_type", "unknown message type id 999"),
        (_frame(body=b"img") + b"\x00", "bad_request", "trailing"),
        (_frame(head_bytes=b"[1,2]"), "bad_request", "JSON object"),
        (_frame(head_bytes=b"{not json"), "bad_request", "not UTF-8 JSON"),
        (_frame(head_bytes=b"\xff\xfe"), "bad_request", "not UTF-8 JSON"),
        (_frame(head_bytes=b'{"k": NaN, "request_id": "r"}'), "bad_request", "non-finite"),
        (_frame(header={"k": "3", "request_id": "r"}), "bad_request", "k must be int"),
        (_frame(header={"k": 3.0, "request_id": "r"}), "bad_request", "k must be int"),
        (_frame(header={"k": True, "request_id": "r"}), "bad_request", "k must be int"),
        (_frame(header={"request_id": "r"}), "bad_request", "missing field 'k'"),
        (_frame(header={"k": 3, "request_id": "r", "extra": 1}), "bad_request", "unknown field"),
        (_frame(header={"k": 3, "request_id": None}), "bad_request", "required"),
        (_frame(header={"k": 3, "request_id": "r" * 500}), "bad_request", "longer than"),
        (_frame(type_id=1, header={"code": "nope", "message": "m"}), "bad_request", "ErrorReply.code"),
        (_frame(type_id=1, header={"code": "busy", "message": "m"}, body=b"x"), "bad_request", "carries no body"),
        (b"DFW", "bad_request", "truncated"),
        (b"", "bad_request", "truncated"),
    ],
)
def test_malformed_frames(frame: bytes, code: str, match: str) -> None:
    with pytest.raises(wire.WireError, match=match) as e:
        wire.decode(frame)
    assert e.value.code == code


def _reply_header(**over) -> dict:
    h = {"_dtype": "float32", "_shape": [2, 7], "request_id": "r", "model_id": "m", "model_version": "1",
         "image_width": 320, "image_height": 240, "inference_ms": 1.0, "responder_id": "x"}
    h.update(over)
    return h


@pytest.mark.parametrize(
    "header, body, match",
    [
        (_reply_header(), b"\x00" * 55, "needs 56 bytes"),
        (_reply_header(_shape=[2, 6]), b"\x00" * 48, "float32 \\[n, 7\\]"),
        (_reply_header(_dtype="float64"), b"\x00" * 112, "float32 \\[n, 7\\]"),
        (_reply_header(_dtype="object"), b"\x00" * 56, "dtype"),
        (_reply_header(_shape=[-1, 7]), b"\x00" * 56, "shape"),
        (_reply_header(_shape="2,7"), b"\x00" * 56, "shape"),
        (_reply_header(image_width=0), b"\x00" * 56, "image size"),
        (_reply_header(inference_ms="fast"), b"\x00" * 56, "inference_ms must be float"),
    ],
)
def test_bad_arrays_and_fields(header: dict, body: bytes, match: str) -> None:
    with pytest.raises(wire.WireError, match=match):
        wire.decode(_frame(type_id=11, header=header, body=body))


def test_every_truncation_fails() -> None:
    for msg in _messages():
        frame = wire.encode(msg)
        for cut in range(len(frame)):
            with pytest.raises(wire.WireError):
                wire.decode(frame[:cut])


def test_random_bytes_never_crash() -> None:
    rng = random.Random(1234)
    frames = [wire.encode(m) for m in _messages()]
    for i in range(3000):
        if i % 2:
            data = bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 200)))
            if i % 4 == 1:
                data = wire.MAGIC + struct.pack(">H", 1) + data  # get past the magic check
        else:  # flip a few bytes of a valid frame
            data = bytearray(rng.choice(frames))
            for _ in range(rng.randrange(1, 4)):
                data[rng.randrange(len(data))] = rng.getrandbits(8)
            data = bytes(data)
        try:
            wire.decode(data)
        except wire.WireError:
            pass  # the only exception decode may raise


def test_oversized_lengths_rejected_without_allocating() -> None:
    head = struct.pack(">4sHHI", wire.MAGIC, 1, 10, wire.MAX_HEADER_BYTES + 1)
    with pytest.raises(wire.WireError, match="header length") as e:
        wire.decode(head + b"{}" + b"\x00" * 4)
    assert e.value.code == "too_large"
    big_body = _frame()[:-4] + struct.pack(">I", 0xFFFFFFFF)
    with pytest.raises(wire.WireError, match="body length") as e:
        wire.decode(big_body)
    assert e.value.code == "too_large"
    with pytest.raises(wire.WireError) as e:
        wire.encode(wire.ProposalsRequest(image=b"\x00" * (wire.MAX_BODY_BYTES + 1), k=1, request_id="r"))
    assert e.value.code == "too_large"
    with pytest.raises(wire.WireError, match="exceeds") as e:
        wire.decode(b"\x00" * (wire.MAX_FRAME_BYTES + 1))
    assert e.value.code == "too_large"


def test_encode_refuses_invalid_messages() -> None:
    with pytest.raises(wire.WireError, match="ErrorReply.code"):
        wire.encode(wire.ErrorReply(code="whatever", message="m"))
    with pytest.raises(wire.WireError, match="k must be int"):
        wire.encode(wire.ProposalsRequest(image=b"x", k="3", request_id="r"))  # type: ignore[arg-type]
    bad = _reply(2)
    bad.proposals = bad.proposals.astype(np.float64)
    with pytest.raises(wire.WireError, match="float32"):
        wire.encode(bad)
    bad = _reply(2)
    bad.inference_ms = float("nan")
    with pytest.raises(wire.WireError, match="finite"):
        wire.encode(bad)
    with pytest.raises(TypeError, match="not a registered"):
        wire.encode(object())


def test_registry_pattern_for_new_messages() -> None:
    """The extension pattern in the module docstring works (ids in a test-only range)."""

    @wire.message(65000)
    @dataclass
    class Chunk:
        BODY = "data"
        robot_id: str
        index: int
        data: bytes = b""
        note: str | None = None
        extra: dict | None = None

    @wire.message(65001)
    @dataclass
    class Grid:
        BODY = "values"
        values: np.ndarray
        scale: float = 1.0

    c = Chunk(robot_id="r1", index=3, data=b"abc", extra={"sha256": "00"})
    assert wire.decode(wire.encode(c)) == c
    g = wire.decode(wire.encode(Grid(values=np.arange(12, dtype=np.int64).reshape(3, 4), scale=2)))
    assert g.values.dtype == np.int64 and g.values.shape == (3, 4) and g.scale == 2.0
    with pytest.raises(ValueError, match="already used"):

        @wire.message(65000)
        @dataclass
        class Clash:
            x: int

    with pytest.raises(TypeError, match="only the BODY field"):

        @wire.message(65002)
        @dataclass
        class TwoBodies:
            a: bytes
            b: bytes
