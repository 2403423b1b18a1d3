"""A TaskNet client written from docs/wire-format.md alone, the way a third party would.

TEST-ONLY. It deliberately imports nothing of the project: only ``zenoh``, ``struct`` and
``json``. tests/test_wire_spec.py runs it against the project's responder, plain and in a
secured fleet (mutual TLS with a robot identity), and checks its decoder against every test
vector and refusal; if the spec and the code drift apart, that test fails. Section numbers
below are the spec's.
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


MAX_INT = 2**53 - 1  # §4.1
KNOWN_TYPES = {1, 10, 11, 100, 101, 102, 103, 104, 105, 106, 120, 121, 122, 130, 131, 132, 133, 134, 135, 140, 141}  # §5


class SpecError(ValueError):
    """A frame that does not follow the spec; ``code`` is what a server answers (§8)."""

    def __init__(self, message: str, code: str = "bad_request"):
        super().__init__(message)
        self.code = code


def client_config_json(endpoint: str, identity: str | None = None) -> str:
    """§1: client mode, one explicit endpoint, no scouting, the 16 MiB message cap; with an
    identity folder (§1.1), mutual TLS with its ca.pem, cert.pem and key.pem."""
    config = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False},
                      "link": {"rx": {"max_message_size": MAX_FRAME_BYTES}}},
    }
    if identity is not None:
        config["transport"]["link"]["tls"] = {
            "root_ca_certificate": f"{identity}/ca.pem", "enable_mtls": True,
            "connect_certificate": f"{identity}/cert.pem", "connect_private_key": f"{identity}/key.pem",
            "verify_name_on_connect": True}
    return json.dumps(config)


def open_session(endpoint: str, identity: str | None = None):
    return zenoh.open(zenoh.Config.from_json5(client_config_json(endpoint, identity)))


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
    try:
        header = json.loads(head.decode("utf-8"), object_pairs_hook=_unique_keys,
                            parse_constant=_no_constant, parse_float=_finite)
    except UnicodeDecodeError:
        raise SpecError("header is not UTF-8") from None
    except ValueError as e:
        raise SpecError(f"header is not JSON: {e}") from None
    if not isinstance(header, dict):
        raise SpecError("header is not a JSON object")
    _check_values(header)
    return version, type_id, header, data[start:]


def _unique_keys(pairs):  # §4.1: no key twice, at any depth
    keys = [k for k, _ in pairs]
    if len(set(keys)) != len(keys):
        raise SpecError("a key appears twice")
    return dict(pairs)


def _no_constant(name):
    raise SpecError(f"non-finite number {name}")


def _finite(text):
    value = float(text)
    if value in (float("inf"), float("-inf")):
        raise SpecError(f"non-finite number {text}")
    return value


def _check_values(value) -> None:
    """§4.1 at every depth: integers within +-(2**53 - 1), strings of Unicode text."""
    if isinstance(value, bool):
        return
    if isinstance(value, int) and not -MAX_INT <= value <= MAX_INT:
        raise SpecError(f"integer {value} out of range")
    if isinstance(value, str) and any(0xD800 <= ord(c) <= 0xDFFF for c in value):
        raise SpecError("a lone surrogate")
    if isinstance(value, dict):
        for k, v in value.items():
            _check_values(k)
            _check_values(v)
    if isinstance(value, list):
        for v in value:
            _check_values(v)


# §6, what the client checks of each message: field -> (types, required, null ok, lowest value);
# Z integers, F numbers (a float field takes an integer too), S strings, D objects, L arrays.
# The body field is named by BODIES; "array" bodies have the dtype and columns given there.
Z, F, S, D, L = (int,), (int, float), (str,), (dict,), (list,)
MESSAGES = {
    1: {"code": (S, 1, 0, None), "message": (S, 1, 0, None), "request_id": (S, 0, 1, None), "retry_after_s": (F, 0, 1, 0)},
    10: {"k": (Z, 1, 0, None), "request_id": (S, 1, 0, None), "client_id": (S, 0, 1, None)},
    11: {"request_id": (S, 1, 0, None), "model_id": (S, 1, 0, None), "model_version": (S, 1, 0, None),
         "image_width": (Z, 1, 0, 1), "image_height": (Z, 1, 0, 1), "inference_ms": (F, 1, 0, 0),
         "responder_id": (S, 1, 0, None), "batch_size": (Z, 0, 0, 1), "server_ms": (F, 0, 0, 0)},
    100: {"robot_id": (S, 1, 0, None), "manifest": (D, 1, 0, None), "environment": (S, 0, 1, None)},
    101: {"robot_id": (S, 1, 0, None), "upload_id": (S, 1, 0, None), "index": (Z, 1, 0, 0)},
    102: {"robot_id": (S, 1, 0, None), "upload_id": (S, 1, 0, None)},
    103: {"robot_id": (S, 1, 0, None), "upload_id": (S, 1, 0, None)},
    104: {"upload_id": (S, 1, 0, None), "received": (Z, 1, 0, 0), "n_chunks": (Z, 1, 0, 0)},
    105: {"code": (S, 1, 0, None), "message": (S, 1, 0, None), "upload_id": (S, 0, 1, None), "retry_after_s": (F, 0, 1, 0)},
    106: {"robot_id": (S, 1, 0, None), "upload_id": (S, 1, 0, None), "job_id": (Z, 1, 0, 1), "n_samples": (Z, 1, 0, 0)},
    120: {"robot_id": (S, 1, 0, None), "job_id": (Z, 0, 1, 1)},
    121: {"robot_id": (S, 1, 0, None), "job_id": (Z, 1, 0, 1), "state": (S, 1, 0, None), "progress": (F, 0, 0, 0),
          "message": (S, 0, 0, None), "worker_id": (S, 0, 1, None), "version": (Z, 0, 1, 1), "outcome": (S, 0, 1, None),
          "metrics": (D, 0, 1, None), "error": (S, 0, 1, None), "stamp": (F, 0, 0, 0)},
    122: {"robot_id": (S, 1, 0, None), "jobs": (L, 1, 0, None)},
    130: {"robot_id": (S, 1, 0, None), "version": (Z, 1, 0, 1), "sha256": (S, 1, 0, None), "size": (Z, 1, 0, 0),
          "metrics": (D, 0, 1, None), "stamp": (F, 0, 0, 0), "signature": (S, 0, 1, None)},
    131: {"robot_id": (S, 1, 0, None), "ref": (S, 0, 0, None), "index": (Z, 0, 0, 0), "chunk_size": (Z, 0, 0, 1),
          "version": (Z, 0, 1, 1)},
    132: {"robot_id": (S, 1, 0, None), "version": (Z, 1, 0, 1), "sha256": (S, 1, 0, None), "total_size": (Z, 1, 0, 0),
          "index": (Z, 1, 0, 0), "n_chunks": (Z, 1, 0, 1), "chunk_size": (Z, 1, 0, 1), "metrics": (D, 0, 1, None),
          "signature": (S, 0, 1, None)},
    133: {"robot_id": (S, 1, 0, None)},
    134: {"robot_id": (S, 1, 0, None), "versions": (L, 1, 0, None)},
    135: {"robot_id": (S, 1, 0, None), "alias": (S, 1, 0, None), "action": (S, 1, 0, None), "event_id": (Z, 1, 0, 1),
          "version": (Z, 0, 1, 1), "previous": (Z, 0, 1, 1), "sha256": (S, 0, 1, None), "signature": (S, 0, 1, None),
          "reason": (S, 0, 0, None), "stamp": (F, 0, 0, 0)},
    140: {"robot_id": (S, 1, 0, None), "frame_index": (Z, 1, 0, 0), "source_id": (S, 1, 0, None), "mode": (S, 1, 0, None),
          "width": (Z, 1, 0, 0), "height": (Z, 1, 0, 0), "latency_ms": (F, 1, 0, 0), "adapter_version": (Z, 0, 1, 1),
          "stamp": (F, 0, 0, 0), "tasknet_error": (S, 0, 1, None)},
    141: {"robot_id": (S, 1, 0, None), "state": (S, 1, 0, None), "frames": (Z, 1, 0, 0), "fps": (F, 1, 0, 0),
          "adapter_version": (Z, 0, 1, 1), "tasknet_failures": (Z, 0, 0, 0), "rss_mb": (F, 0, 0, 0),
          "detail": (D, 0, 1, None), "stamp": (F, 0, 0, 0)},
}
BODIES = {10: "bytes", 11: ("array", "float32", 7), 101: "bytes", 132: "bytes", 140: ("array", "float32", 6)}


def check_fields(type_id: int, fields: dict, where: str = "header") -> None:
    """§4.1 and §6 for one message's fields (a header, less an array body's keys)."""
    spec = MESSAGES[type_id]
    unknown = set(fields) - set(spec)
    if unknown:
        raise SpecError(f"{where}: unknown keys {sorted(unknown)}")
    for name, (types, required, null_ok, lowest) in spec.items():
        if name not in fields:
            if required:
                raise SpecError(f"{where}: {name} missing")
            continue
        value = fields[name]
        if value is None:
            if not null_ok:
                raise SpecError(f"{where}: {name} is null")
            continue
        if isinstance(value, bool) or not isinstance(value, types):
            raise SpecError(f"{where}: {name} has the wrong type")
        if lowest is not None and value < lowest:
            raise SpecError(f"{where}: {name} = {value} below {lowest}")
    if type_id == 122:  # §6 JobList: JobStatus objects of the list's robot
        for i, job in enumerate(fields["jobs"]):
            if not isinstance(job, dict):
                raise SpecError(f"jobs[{i}] is not an object")
            check_fields(121, job, f"jobs[{i}]")
            if job["robot_id"] != fields["robot_id"]:
                raise SpecError(f"jobs[{i}] is another robot's")
    if type_id == 134:
        for v in fields["versions"]:
            if not isinstance(v, dict) or set(v) != {"version", "sha256"} or not isinstance(v["version"], int) or v["version"] < 1:
                raise SpecError("versions holds a bad entry")
    if type_id == 135 and fields["action"] not in ("set", "rollback", "delete"):  # §6 AliasMoved
        raise SpecError("action is not set, rollback or delete")


def decode_message(data: bytes) -> tuple[int, dict, object]:
    """A whole frame, checked as §3, §4, §5, §6 and §9 say -> (type id, fields, body): the body
    is bytes, or (shape, flat values) for an array. SpecError, with the code a server would
    answer, otherwise."""
    version, type_id, header, body = decode_frame(data)
    if version != FORMAT_VERSION:
        raise SpecError(f"format version {version}", "unsupported_version")
    if type_id not in KNOWN_TYPES:
        raise SpecError(f"type id {type_id}", "unknown_type")
    kind = BODIES.get(type_id)
    fields = dict(header)
    if isinstance(kind, tuple):
        if fields.get("_dtype") != kind[1]:
            raise SpecError(f"array dtype {fields.get('_dtype')!r}, expected {kind[1]}")
        shape, values = decode_array(fields, body)
        if len(shape) != 2 or shape[1] != kind[2]:
            raise SpecError(f"array shape {shape}, expected [n, {kind[2]}]")
        del fields["_dtype"], fields["_shape"]
        body_value: object = (shape, values)
    else:
        if kind is None and body:
            raise SpecError("a body where the message has none")
        body_value = body
    check_fields(type_id, fields)
    return type_id, fields, body_value


def decode_array(header: dict, body: bytes) -> tuple[list[int], list]:
    """§4.2: an array body (float32 or uint8 here) -> (shape, flat row-major values)."""
    codes = {"float32": "f", "float64": "d", "uint8": "B", "int32": "i", "int64": "q"}
    dtype, shape = header["_dtype"], header["_shape"]
    if dtype not in codes or not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise SpecError(f"array {dtype!r}{shape!r} not one the client reads")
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
