"""A TaskNet client written from docs/wire-format.md alone, the way a third party would.

TEST-ONLY. It deliberately imports nothing of the project: only ``zenoh``, ``struct`` and
``json``. tests/test_wire_spec.py runs it against the project's responder; if the spec and
the code drift apart, that test fails. Section numbers below are the spec's.
"""
from __future__ import annotations

import json
import struct

import zenoh

MAGIC = b"DFW\x00"  # §3
FORMAT_VERSION = 1  # §9
PREFIX = struct.Struct(">4sHHI")  # §3: magic, version, type id, header length (big-endian)
BODY_LENGTH = struct.Struct(">I")
MAX_FRAME_BYTES = 16777216  # §7
MAX_HEADER_BYTES = 65536
ERROR_REPLY, PROPOSALS_REQUEST, PROPOSALS_REPLY, JOB_STATUS_QUERY, JOB_LIST = 1, 10, 11, 120, 122  # §5
PRESENCE_PATTERN = "fleet/presence/tasknet/*"  # §2


class SpecError(ValueError):
    """A frame that does not follow the spec."""


def client_config_json(endpoint: str) -> str:
    """§1: client mode, one explicit endpoint, no scouting, the 16 MiB message cap."""
    return json.dumps({
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False},
                      "link": {"rx": {"max_message_size": MAX_FRAME_BYTES}}},
    })


def open_session(endpoint: str):
    return zenoh.open(zenoh.Config.from_json5(client_config_json(endpoint)))


def encode_frame(type_id: int, header: dict, body: bytes = b"", version: int = FORMAT_VERSION) -> bytes:
    """§3 + §4.1: prefix, compact UTF-8 JSON header, body length, body."""
    head = json.dumps(header, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")
    return PREFIX.pack(MAGIC, version, type_id, len(head)) + head + BODY_LENGTH.pack(len(body)) + body


def decode_frame(data: bytes) -> tuple[int, int, dict, bytes]:
    """One frame -> (version, type id, header object, body). Layout checks of §3 only."""
    if len(data) < PREFIX.size + BODY_LENGTH.size:
        raise SpecError(f"truncated frame of {len(data)} bytes")
    magic, version, type_id, head_len = PREFIX.unpack_from(data, 0)
    if magic != MAGIC:
        raise SpecError(f"bad magic {magic!r}")
    if head_len > MAX_HEADER_BYTES or PREFIX.size + head_len + BODY_LENGTH.size > len(data):
        raise SpecError(f"bad header length {head_len}")
    head = data[PREFIX.size:PREFIX.size + head_len]
    (body_len,) = BODY_LENGTH.unpack_from(data, PREFIX.size + head_len)
    start = PREFIX.size + head_len + BODY_LENGTH.size
    if start + body_len != len(data):
        raise SpecError(f"body length {body_len} does not end the frame ({len(data) - start} bytes follow)")
    header = json.loads(head.decode("utf-8"))
    if not isinstance(header, dict):
        raise SpecError("header is not a JSON object")
    return version, type_id, header, data[start:]


def decode_array(header: dict, body: bytes) -> tuple[list[int], list]:
    """§4.2: an array body (float32 or uint8 here) -> (shape, flat row-major values)."""
    codes = {"float32": "f", "float64": "d", "uint8": "B", "int32": "i", "int64": "q"}
    dtype, shape = header["_dtype"], header["_shape"]
    code = codes[dtype]
    count = 1
    for s in shape:
        count *= s
    if count * struct.calcsize("<" + code) != len(body):
        raise SpecError(f"array {dtype}{shape} does not fit a body of {len(body)} bytes")
    return shape, list(struct.unpack(f"<{count}{code}", body))  # little-endian whatever the host


def proposals_request(image: bytes, k: int, request_id: str, client_id: str | None = None,
                      version: int = FORMAT_VERSION) -> bytes:
    """§6 ProposalsRequest, fields in the table's order (bit-exact with the reference encoder)."""
    return encode_frame(PROPOSALS_REQUEST, {"k": k, "request_id": request_id, "client_id": client_id}, image, version)


def discover_responders(session, timeout_s: float = 5.0) -> list[str]:
    """§2: the last segment of every live presence token."""
    replies = session.liveliness().get(PRESENCE_PATTERN, timeout=timeout_s)
    return sorted(str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None)


def query(session, key: str, frame: bytes, timeout_s: float = 10.0) -> tuple[str, int, dict, bytes]:
    """One query (§2, §8) -> (how, type id, header, body); ``how`` is "ok" or "err" for a frame
    in an ok or error reply, "timeout" for Zenoh's own error (type id 0), "no_reply" when no
    queryable answered (type id 0)."""
    replies = list(session.get(key, payload=frame, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE))
    if not replies:
        return "no_reply", 0, {}, b""
    reply = replies[0]
    if reply.ok is not None:
        _version, type_id, header, body = decode_frame(reply.ok.payload.to_bytes())
        return "ok", type_id, header, body
    payload = reply.err.payload.to_bytes()
    try:
        _version, type_id, header, body = decode_frame(payload)
    except (SpecError, ValueError):  # not a frame: Zenoh's own error (case 3)
        return "timeout", 0, {"message": payload[:200].decode("utf-8", "replace")}, b""
    return "err", type_id, header, body


def ask(session, responder_id: str, frame: bytes, timeout_s: float = 10.0) -> dict:
    """One query on the responder's key (§2). -> a dict:
    ``{"ok": True, "header": ..., "proposals": [[7 floats], ...]}`` for a ProposalsReply,
    ``{"ok": False, "code": ..., "message": ..., "retry_after_s": ..., "request_id": ...}`` for
    an ErrorReply, or ``{"ok": False, "code": "timeout" | "no_reply"}`` (§8, cases 3 and 4)."""
    how, type_id, header, body = query(session, f"fleet/tasknet/{responder_id}/proposals", frame, timeout_s)
    if how in ("no_reply", "timeout"):
        return {"ok": False, "code": how, "message": header.get("message", "no queryable answered")}
    if how == "ok":
        if type_id != PROPOSALS_REPLY:
            raise SpecError(f"ok reply of type {type_id}, expected {PROPOSALS_REPLY}")
        shape, values = decode_array(header, body)
        if header["_dtype"] != "float32" or len(shape) != 2 or shape[1] != 7:
            raise SpecError(f"proposals must be float32 [n, 7], got {header['_dtype']}{shape}")
        rows = [values[i * 7:(i + 1) * 7] for i in range(shape[0])]
        return {"ok": True, "header": header, "proposals": rows}
    if type_id != ERROR_REPLY:
        raise SpecError(f"error reply of type {type_id}, expected {ERROR_REPLY}")
    return {"ok": False, "code": header["code"], "message": header["message"],
            "request_id": header.get("request_id"), "retry_after_s": header.get("retry_after_s")}
