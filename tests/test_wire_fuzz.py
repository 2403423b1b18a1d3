"""Seeded fuzzing of the wire decoder: every malformed frame raises WireError, from a specific
check rather than decode's safety net, and every frame that decodes is a valid message (it
encodes again: no NaN, no field out of range). The default suite fuzzes 1,000 mutated frames per
message type (under a second); the 10,000 per type run is marked slow and run by `.ci/run`
(`-m slow tests/test_wire_fuzz.py`); benchmarks/bench_wire_fuzz.py runs 200,000 with another seed."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import wire_fuzz

from perception_common.transport import wire


@pytest.mark.parametrize("frames_per_type", [1_000, pytest.param(10_000, marks=pytest.mark.slow)])
def test_fuzzed_frames_raise_wire_error_only(frames_per_type: int) -> None:
    stats = wire_fuzz.run(frames_per_type=frames_per_type, seed=0)
    shipped = {c.__name__ for c in wire.registered_types().values() if (c.__module__ + ".").startswith(wire.__name__ + ".")}
    assert set(stats) == shipped  # every message type of the wire module is fuzzed
    for name, st in stats.items():
        assert st.frames >= frames_per_type
        assert not st.other, f"{name}: non-WireError exceptions {dict(st.other)}, e.g. {st.examples[:1]}"
        assert not st.invalid_accepted, f"{name}: invalid messages accepted {dict(st.invalid_accepted)}"
        assert not st.out_of_range, f"{name}: decoded with values out of range {dict(st.out_of_range)}"
        assert st.safety_net == 0, f"{name}: {st.safety_net} frames reached decode's catch-all"
        assert st.wire_errors > st.frames // 2 and st.accepted > 0  # the mutations bite, and some are benign


def test_the_reported_frames_are_wire_errors() -> None:
    def frame(type_id: int, head: str, body: bytes = b"") -> bytes:
        h = head.encode()
        return struct.pack(">4sHHI", wire.MAGIC, 1, type_id, len(h)) + h + struct.pack(">I", len(body)) + body

    _, ok, body = wire_fuzz._split(wire.encode(wire_fuzz.examples()[2]))  # a valid ProposalsReply
    cases = {
        "dtype list": dict(ok, _dtype=["float32"]),
        "wrapping shape": dict(ok, _shape=[2**62, 7]),
        "huge shape": dict(ok, _shape=[10**400, 7]),
        "float 10**400": dict(ok, inference_ms=10**400),
        "negative batch": dict(ok, batch_size=-1),
    }
    for _name, head in cases.items():
        with pytest.raises(wire.WireError, match="ProposalsReply"):
            wire.decode(frame(11, json.dumps(head), body))
    with pytest.raises(wire.WireError, match="non-finite"):
        wire.decode(frame(11, json.dumps(dict(ok, inference_ms="@")).replace('"@"', "1e999"), body))
    nan_body = np.frombuffer(body, np.float32).copy()
    nan_body[3] = np.nan
    with pytest.raises(wire.WireError, match="NaN or inf"):
        wire.decode(frame(11, json.dumps(ok), nan_body.tobytes()))
