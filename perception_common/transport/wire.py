"""The fleet's versioned wire format: every request, reply and error that crosses Zenoh.

Every package encodes and decodes its messages here, so one version number and one strict
decoder guard every link.

Frame layout (all integers big-endian)::

    offset  size  field
    0       4     MAGIC  b"DFW\\x00"
    4       2     format version (FORMAT_VERSION)
    6       2     message type id (see the registry below)
    8       4     header length H (bytes, <= MAX_HEADER_BYTES)
    12      H     header: UTF-8 JSON object (the message's scalar fields)
    12+H    4     body length B (bytes, <= MAX_BODY_BYTES)
    16+H    B     body: raw bytes (an encoded image, a chunk, a numpy array's buffer) or empty

Decoding is strict: a wrong magic, an unknown version or type, a length that runs past the end,
trailing bytes, a header that is not a JSON object, a missing/unknown/mistyped field, a
non-finite number anywhere in the header (NaN, Infinity, or a literal such as 1e999 that
overflows), a float field holding an integer too large for a float, an array whose dtype/shape
does not match its body, a float array holding NaN or inf, and a field outside its message's
range (each message's ``validate``: negative counts, sizes, indices...) all raise ``WireError``
with a message that says what was wrong. ``decode`` raises nothing but ``WireError``, whatever
the bytes (``tests/test_wire_fuzz.py`` checks it on mutated frames of every message type).
``WireError.code`` is the ``ErrorReply`` code a server should answer with.

Adding a message type (see the marked section at the end of the file)::

    @message(TYPE_ID)              # a new, never reused id in your section's range
    @dataclass
    class MyThing:
        BODY = "data"              # optional: the one field carried in the body
        robot_id: str
        data: bytes = b""          # bytes body; an np.ndarray field gets dtype/shape in the header
        note: str | None = None

        def validate(self) -> None:   # optional: semantic checks, raise WireError
            ...

Field types allowed: ``str``, ``int``, ``float``, ``bool``, ``dict``, ``list``, their
``X | None`` forms, and for the body field ``bytes`` or ``np.ndarray``. Changing the meaning
or layout of an existing message means bumping FORMAT_VERSION; the prefix and ErrorReply stay
as they are in every version, so a peer can always read why it was refused (the written spec,
docs/wire-format.md, section 9).
"""
from __future__ import annotations

import dataclasses
import json
import math
import struct
import types
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar, Union

import numpy as np

from perception_common.transport.zenoh_config import MAX_MESSAGE_SIZE

MAGIC = b"DFW\x00"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = frozenset({FORMAT_VERSION})
MAX_HEADER_BYTES = 64 * 1024
# A frame must fit in one Zenoh message (larger ones vanish silently, docs/zenoh.md#size-limit).
MAX_FRAME_BYTES = MAX_MESSAGE_SIZE
MAX_BODY_BYTES = MAX_FRAME_BYTES - 16 - MAX_HEADER_BYTES

_PREFIX = struct.Struct(">4sHHI")  # magic, version, type, header length
_U32 = struct.Struct(">I")
# Little-endian dtypes only, so a frame means the same on every host.
ALLOWED_DTYPES = frozenset({"uint8", "int32", "int64", "float16", "float32", "float64"})

# ErrorReply codes (what a client may branch on).
ERROR_CODES = frozenset(
    {
        "bad_request",  # the frame or a field is malformed
        "bad_image",  # the image bytes do not decode, or the image is too large in pixels
        "bad_k",  # k outside [1, max_k]
        "too_large",  # a payload over the server's cap
        "unsupported_version",  # the frame's format version is not one the server speaks
        "unknown_type",  # a message type the server does not handle on this key
        "busy",  # the server's queue is full or it is shutting down: try another
        "internal",  # the server failed; the request may succeed elsewhere
        "not_found",  # unknown robot, job, adapter version...
        "conflict",  # the request conflicts with the server's state (e.g. an upload in progress)
    }
)


# Called as f(direction "encoded" | "decoded", message type name, frame bytes, error code or
# None) for every frame; perception_common/runtime/metrics.py counts them this way.
FRAME_OBSERVERS: list = []


class CodedError(Exception):
    """The one error type with a code: every error that crosses the wire (or came from it)
    carries a short stable ``code`` for programs and a ``message`` for people. ``to_reply``
    is the one mapping to the wire's ``ErrorReply`` (a code the wire does not know is sent as
    ``internal``). ``text`` is what ``str()`` shows (default: the message). ``retry_after_s``:
    with ``busy``, the server's hint of when to ask again (None: no hint)."""

    def __init__(self, code: str, message: str, text: str | None = None,
                 retry_after_s: float | None = None) -> None:
        super().__init__(message if text is None else text)
        self.code = code
        self.message = message
        self.retry_after_s = retry_after_s

    def to_reply(self, request_id: str | None = None) -> "ErrorReply":
        code = self.code if self.code in ERROR_CODES else "internal"
        return ErrorReply(code=code, message=self.message[:4000], request_id=request_id,
                          retry_after_s=self.retry_after_s)


class WireError(CodedError, ValueError):
    """A frame or message that does not follow the wire format. ``code`` is the ErrorReply code
    a server answers with (``bad_request``, ``unsupported_version``, ``too_large``...)."""

    def __init__(self, message: str, code: str = "bad_request") -> None:
        super().__init__(code, message)


# --------------------------------------------------------------------------------------------
# Registry and generic framing
# --------------------------------------------------------------------------------------------
_BY_ID: dict[int, type] = {}
_BY_CLASS: dict[type, int] = {}
M = TypeVar("M")


def message(type_id: int):
    """Class decorator registering a dataclass as wire message ``type_id`` (1..65535)."""

    def register(cls: type[M]) -> type[M]:
        if not dataclasses.is_dataclass(cls):
            raise TypeError(f"{cls.__name__}: wire messages must be dataclasses")
        if not 1 <= type_id <= 0xFFFF:
            raise ValueError(f"type id {type_id} outside 1..65535")
        if type_id in _BY_ID and _BY_ID[type_id] is not cls:
            raise ValueError(f"type id {type_id} already used by {_BY_ID[type_id].__name__}")
        hints = typing.get_type_hints(cls)
        fields = {}
        for f in dataclasses.fields(cls):
            fields[f.name] = _field_kind(cls, f.name, hints[f.name])
        body = getattr(cls, "BODY", None)
        if body is not None and fields.get(body) not in ("bytes", "ndarray"):
            raise TypeError(f"{cls.__name__}.BODY={body!r} must name a bytes or np.ndarray field")
        for name, kind in fields.items():
            if kind in ("bytes", "ndarray") and name != body:
                raise TypeError(f"{cls.__name__}.{name}: only the BODY field may be bytes/ndarray")
        cls._wire_fields = fields  # type: ignore[attr-defined]
        cls._wire_type = type_id  # type: ignore[attr-defined]
        _BY_ID[type_id] = cls
        _BY_CLASS[cls] = type_id
        return cls

    return register


def _field_kind(cls: type, name: str, hint: Any) -> tuple | str:
    """A field's annotation -> 'bytes' | 'ndarray' | (python types accepted, optional)."""
    if hint is bytes:
        return "bytes"
    if hint is np.ndarray:
        return "ndarray"
    optional = False
    args = (hint,)
    if typing.get_origin(hint) in (Union, types.UnionType):
        args = tuple(a for a in typing.get_args(hint) if a is not type(None))
        optional = len(args) < len(typing.get_args(hint))
    accepted = []
    for a in args:
        a = typing.get_origin(a) or a
        if a not in (str, int, float, bool, dict, list):
            raise TypeError(f"{cls.__name__}.{name}: unsupported wire field type {hint!r}")
        accepted.append(a)
    return (tuple(accepted), optional)


def registered_types() -> dict[int, type]:
    return dict(_BY_ID)


def _check_value(cls: type, name: str, kind: tuple, value: Any) -> Any:
    accepted, optional = kind
    if value is None:
        if optional:
            return None
        raise WireError(f"{cls.__name__}.{name} is required (got null)")
    # bool is a subclass of int: do not let True pass as an int, nor 1 as a bool.
    if isinstance(value, bool):
        if bool in accepted:
            return value
    elif isinstance(value, int) and int in accepted:
        return value
    elif isinstance(value, (int, float)) and float in accepted:
        try:
            as_float = float(value)
        except OverflowError:  # an int such as 10**400
            as_float = math.inf
        if not math.isfinite(as_float):
            raise WireError(f"{cls.__name__}.{name} must be finite, got {_short(value)}")
        return as_float
    elif isinstance(value, str) and str in accepted:
        return value
    elif isinstance(value, dict) and dict in accepted:
        return value
    elif isinstance(value, list) and list in accepted:
        return value
    names = "/".join(t.__name__ for t in accepted) + (" or null" if optional else "")
    raise WireError(f"{cls.__name__}.{name} must be {names}, got {type(value).__name__} {_short(value)}")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _reject_constant(name: str) -> Any:
    raise WireError(f"header holds non-finite number {name}")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):  # e.g. 1e999, which json would read as inf
        raise WireError(f"header holds non-finite number {text[:40]}")
    return value


def _check_range(cls_name: str, name: str, value: float | int | None, lo: float | None = None,
                 hi: float | None = None) -> None:
    """WireError unless lo <= value <= hi (a None value, an optional field left out, passes)."""
    if value is None:
        return
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        span = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        raise WireError(f"{cls_name}.{name} = {_short(value)} outside {span}")


def _check_sha256(cls_name: str, name: str, value: str) -> None:
    if len(value) != 64 or any(c not in "0123456789abcdef" for c in value):
        raise WireError(f"{cls_name}.{name} must be 64 lowercase hex digits")


def encode(msg: Any) -> bytes:
    """A registered message -> one frame (bytes). Raises WireError if the message is invalid
    or the frame would exceed MAX_FRAME_BYTES."""
    cls = type(msg)
    type_id = _BY_CLASS.get(cls)
    if type_id is None:
        raise TypeError(f"{cls.__name__} is not a registered wire message")
    fields: dict = cls._wire_fields  # type: ignore[attr-defined]
    body_name = getattr(cls, "BODY", None)
    header: dict[str, Any] = {}
    body = b""
    for name, kind in fields.items():
        value = getattr(msg, name)
        if name == body_name:
            if kind == "bytes":
                if not isinstance(value, (bytes, bytearray, memoryview)):
                    raise WireError(f"{cls.__name__}.{name} must be bytes, got {type(value).__name__}")
                body = bytes(value)
            else:
                arr = np.asarray(value)
                if arr.dtype.name not in ALLOWED_DTYPES:
                    raise WireError(f"{cls.__name__}.{name}: dtype {arr.dtype} not in {sorted(ALLOWED_DTYPES)}")
                if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                    raise WireError(f"{cls.__name__}.{name}: array holds NaN or inf")
                arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
                header["_dtype"] = arr.dtype.name
                header["_shape"] = list(arr.shape)
                body = arr.tobytes()
        else:
            header[name] = _check_value(cls, name, kind, value)
    _validate(msg)
    try:
        head = json.dumps(header, separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode("utf-8")
    except ValueError as e:  # NaN/inf inside a dict or list field
        raise WireError(f"{cls.__name__}: header not encodable as strict JSON: {e}") from None
    if len(head) > MAX_HEADER_BYTES:
        raise WireError(f"{cls.__name__}: header of {len(head)} bytes exceeds {MAX_HEADER_BYTES}", "too_large")
    if len(body) > MAX_BODY_BYTES:
        raise WireError(f"{cls.__name__}: body of {len(body)} bytes exceeds {MAX_BODY_BYTES}", "too_large")
    frame = b"".join((_PREFIX.pack(MAGIC, FORMAT_VERSION, type_id, len(head)), head, _U32.pack(len(body)), body))
    for observe in FRAME_OBSERVERS:
        observe("encoded", cls.__name__, len(frame), None)
    return frame


def decode(data: bytes | bytearray | memoryview, expect: type | tuple[type, ...] | None = None) -> Any:
    """One frame -> its message object. ``expect``: the class(es) the caller accepts (anything
    else is a WireError with code ``unknown_type``). Raises WireError on any malformation."""
    if not FRAME_OBSERVERS:
        return _decode(data, expect)
    try:
        msg = _decode(data, expect)
    except WireError as e:
        for observe in FRAME_OBSERVERS:
            observe("decoded", "", len(data), e.code)
        raise
    for observe in FRAME_OBSERVERS:
        observe("decoded", type(msg).__name__, len(data), None)
    return msg


def _decode(data: bytes | bytearray | memoryview, expect: type | tuple[type, ...] | None) -> Any:
    data = bytes(data)
    n = len(data)
    if n > MAX_FRAME_BYTES:
        raise WireError(f"frame of {n} bytes exceeds {MAX_FRAME_BYTES}", "too_large")
    if n < _PREFIX.size:
        raise WireError(f"truncated frame: {n} bytes, the fixed prefix alone is {_PREFIX.size}")
    magic, version, type_id, head_len = _PREFIX.unpack_from(data, 0)
    if magic != MAGIC:
        raise WireError(f"not a fleet wire frame (magic {magic!r}, expected {MAGIC!r})")
    if version not in SUPPORTED_VERSIONS:
        raise WireError(
            f"unsupported wire format version {version}; this side speaks {sorted(SUPPORTED_VERSIONS)}",
            "unsupported_version",
        )
    cls = _BY_ID.get(type_id)
    if cls is None:
        raise WireError(f"unknown message type id {type_id}", "unknown_type")
    if expect is not None and not issubclass(cls, expect):
        wanted = "/".join(c.__name__ for c in (expect if isinstance(expect, tuple) else (expect,)))
        raise WireError(f"expected {wanted}, got {cls.__name__}", "unknown_type")
    if head_len > MAX_HEADER_BYTES:
        raise WireError(f"{cls.__name__}: header length {head_len} exceeds {MAX_HEADER_BYTES}", "too_large")
    pos = _PREFIX.size
    if pos + head_len + _U32.size > n:
        raise WireError(f"truncated {cls.__name__} frame: header of {head_len} bytes runs past the end ({n} bytes)")
    head = data[pos : pos + head_len]
    pos += head_len
    (body_len,) = _U32.unpack_from(data, pos)
    pos += _U32.size
    if body_len > MAX_BODY_BYTES:
        raise WireError(f"{cls.__name__}: body length {body_len} exceeds {MAX_BODY_BYTES}", "too_large")
    if pos + body_len < n:
        raise WireError(f"{cls.__name__} frame has {n - pos - body_len} trailing bytes after the body")
    if pos + body_len > n:
        raise WireError(f"truncated {cls.__name__} frame: body of {body_len} bytes, only {n - pos} present")
    body = data[pos:]
    try:
        header = json.loads(head.decode("utf-8"), parse_constant=_reject_constant, parse_float=_finite_float)
    except WireError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise WireError(f"{cls.__name__}: header is not UTF-8 JSON ({e})") from None
    if not isinstance(header, dict):
        raise WireError(f"{cls.__name__}: header must be a JSON object, got {type(header).__name__}")
    try:
        return _from_parts(cls, header, body)
    except WireError:
        raise
    except Exception as e:  # noqa: BLE001 - a safety net: decode raises WireError only
        raise WireError(f"{cls.__name__}: malformed message ({type(e).__name__})") from None


def _from_parts(cls: type, header: dict, body: bytes) -> Any:
    fields: dict = cls._wire_fields  # type: ignore[attr-defined]
    body_name = getattr(cls, "BODY", None)
    values: dict[str, Any] = {}
    if body_name is None and body:
        raise WireError(f"{cls.__name__} carries no body, got {len(body)} bytes")
    if body_name is not None and fields[body_name] == "ndarray":
        dtype_name = header.pop("_dtype", None)
        shape = header.pop("_shape", None)
        if not isinstance(dtype_name, str) or dtype_name not in ALLOWED_DTYPES:
            raise WireError(f"{cls.__name__}: array dtype {_short(dtype_name)} not in {sorted(ALLOWED_DTYPES)}")
        if (
            not isinstance(shape, list)
            or len(shape) > 8
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_BODY_BYTES for s in shape)
        ):
            raise WireError(f"{cls.__name__}: array shape {_short(shape)} must be a list of at most 8 ints in [0, {MAX_BODY_BYTES}]")
        dtype = np.dtype(dtype_name).newbyteorder("<")
        expected = math.prod(shape) * dtype.itemsize  # Python ints: no int64 wrap-around
        if expected != len(body):
            raise WireError(f"{cls.__name__}: array {dtype_name}{_short(shape)} needs {expected} bytes, body has {len(body)}")
        # Native-order copy: writable and independent of the frame buffer.
        arr = np.frombuffer(body, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise WireError(f"{cls.__name__}.{body_name}: array holds NaN or inf")
        values[body_name] = arr
    elif body_name is not None:
        values[body_name] = body
    unknown = sorted(set(header) - set(fields))
    if unknown:
        raise WireError(f"{cls.__name__}: unknown field(s) {', '.join(map(_short, unknown))}")
    for f in dataclasses.fields(cls):
        if f.name == body_name:
            continue
        if f.name in header:
            values[f.name] = _check_value(cls, f.name, fields[f.name], header[f.name])
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:  # type: ignore[misc]
            raise WireError(f"{cls.__name__}: missing field {f.name!r}")
    try:
        msg = cls(**values)
    except (TypeError, ValueError) as e:
        raise WireError(f"{cls.__name__}: {e}") from None
    _validate(msg)
    return msg


def _validate(msg: Any) -> None:
    check = getattr(msg, "validate", None)
    if check is not None:
        check()


def _check_text(cls_name: str, name: str, value: str | None, max_len: int = 256) -> None:
    if value is not None and len(value) > max_len:
        raise WireError(f"{cls_name}.{name} longer than {max_len} characters")


# --------------------------------------------------------------------------------------------
# Shared replies (type ids 1-9)
# --------------------------------------------------------------------------------------------
@message(1)
@dataclass
class ErrorReply:
    """Any server's answer to a request it cannot serve. ``code`` is one of ERROR_CODES.
    ``retry_after_s``: with ``busy``, how long the client should wait before asking this server
    again (None: no hint)."""

    code: str
    message: str
    request_id: str | None = None
    retry_after_s: float | None = None

    def validate(self) -> None:
        if self.code not in ERROR_CODES:
            raise WireError(f"ErrorReply.code {self.code!r} not in {sorted(ERROR_CODES)}")
        _check_text("ErrorReply", "message", self.message, 4096)
        _check_text("ErrorReply", "request_id", self.request_id, 128)
        _check_retry_after("ErrorReply", self.retry_after_s)


MAX_RETRY_AFTER_S = 600.0


def _check_retry_after(cls_name: str, value: float | None) -> None:
    if value is not None and not 0.0 <= value <= MAX_RETRY_AFTER_S:
        raise WireError(f"{cls_name}.retry_after_s must be within [0, {MAX_RETRY_AFTER_S:.0f}] s, got {value!r}")


# --------------------------------------------------------------------------------------------
# TaskNet proposals (type ids 10-19): robot/fleet -> cloud_tasknet responder
# --------------------------------------------------------------------------------------------
@message(10)
@dataclass
class ProposalsRequest:
    """Ask a TaskNet responder for the ``k`` most confident proposals on one image.

    body ``image``: encoded JPEG or PNG bytes of a BGR image."""

    BODY: ClassVar[str] = "image"
    image: bytes
    k: int
    request_id: str
    client_id: str | None = None

    def validate(self) -> None:
        # The range of k is the responder's policy (its max_k, answered with bad_k); here only
        # the type and sign are checked.
        _check_text("ProposalsRequest", "request_id", self.request_id, 128)
        _check_text("ProposalsRequest", "client_id", self.client_id, 128)


MAX_IMAGE_SIDE = 1 << 16  # pixels: no image side on the wire is larger


def proposal_rows_problem(p: np.ndarray) -> str | None:
    """What is wrong with proposal rows float [n, 7] ``[cx, cy, w, h, conf, p_closed, p_open]``,
    or None. Boxes are normalised by the image size (a TaskNet clips them to the image, so
    [0, 1]; a little slack is allowed); conf and the class probabilities are in [0, 1]."""
    if not isinstance(p, np.ndarray) or p.ndim != 2 or p.shape[1] != 7 or p.dtype.kind != "f":
        return f"expected float [n, 7] rows, got {getattr(p, 'dtype', type(p).__name__)} {getattr(p, 'shape', '')}"
    if not np.isfinite(p).all():
        return "NaN or inf values"
    if len(p) == 0:
        return None
    if (p[:, 0:2] < -1).any() or (p[:, 0:2] > 2).any():
        return "box centres outside [-1, 2] (normalised)"
    if (p[:, 2:4] < 0).any() or (p[:, 2:4] > 2).any():
        return "box sizes outside [0, 2] (normalised)"
    if (p[:, 4:7] < 0).any() or (p[:, 4:7] > 1 + 1e-3).any():
        return "confidence or class probabilities outside [0, 1]"
    return None


@message(11)
@dataclass
class ProposalsReply:
    """The responder's answer: ``proposals`` float32 [n, 7] rows ``[cx, cy, w, h, conf,
    p_closed, p_open]`` (boxes normalised by image width/height, sorted by conf descending),
    n = min(k, proposals the model produced)."""

    BODY: ClassVar[str] = "proposals"
    proposals: np.ndarray
    request_id: str
    model_id: str
    model_version: str
    image_width: int
    image_height: int
    inference_ms: float
    responder_id: str
    batch_size: int = 1  # how many requests shared the model call that answered this one
    server_ms: float = 0.0  # intake to reply in the responder: queue wait + decode + model + encode

    def validate(self) -> None:
        p = self.proposals
        if not isinstance(p, np.ndarray) or p.dtype != np.float32 or p.ndim != 2 or p.shape[1] != 7:
            raise WireError(f"ProposalsReply.proposals must be float32 [n, 7], got {getattr(p, 'dtype', type(p))} {getattr(p, 'shape', '')}")
        if self.image_width <= 0 or self.image_height <= 0:
            raise WireError(f"ProposalsReply image size must be positive, got {self.image_width}x{self.image_height}")
        _check_range("ProposalsReply", "image_width", self.image_width, 1, MAX_IMAGE_SIDE)
        _check_range("ProposalsReply", "image_height", self.image_height, 1, MAX_IMAGE_SIDE)
        _check_range("ProposalsReply", "inference_ms", self.inference_ms, 0)
        _check_range("ProposalsReply", "server_ms", self.server_ms, 0)
        _check_range("ProposalsReply", "batch_size", self.batch_size, 1, 1 << 16)
        problem = proposal_rows_problem(p)
        if problem:
            raise WireError(f"ProposalsReply.proposals: {problem}")


# --------------------------------------------------------------------------------------------
# FLEET MESSAGES (type ids 100-999): onboarding uploads, job status, adapter announcements and
# chunks, detections, health. Add them below with @message(<id>) + @dataclass, following the
# pattern in the module docstring; never reuse or renumber an id.
# --------------------------------------------------------------------------------------------

# ---- onboarding uploads (100-119): robot -> orchestrator on keys.onboard(robot) ----------
UPLOAD_ERROR_CODES = frozenset(
    {
        "bad_request",  # a malformed frame or field
        "bad_robot",  # the robot id is not a valid id
        "bad_manifest",  # file list, names, sizes or sha256 entries are malformed
        "bad_format",  # sample format not coco / voc / yolo
        "too_large",  # the upload exceeds the orchestrator's size limit
        "busy",  # too many uploads in progress
        "unknown_upload",  # no such upload in progress (expired, committed or never begun)
        "bad_chunk",  # chunk index or length does not fit the manifest
        "incomplete",  # commit before every chunk arrived
        "checksum",  # a sha256 does not match the manifest
        "bad_samples",  # an image does not decode, a box lies outside, a class is unknown...
        "too_few_samples",  # fewer samples than the orchestrator requires
        "no_doors",  # no sample has any door box
        "internal",  # the orchestrator failed; nothing was registered
    }
)


@message(100)
@dataclass
class OnboardBegin:
    """Open an upload. ``manifest``: ``perception_common.transport.bundle.Manifest.to_json()`` as an object
    (files with name/size/sha256, chunk_size, format, sha256 of the stream, meta)."""

    robot_id: str
    manifest: dict
    environment: str | None = None

    def validate(self) -> None:
        _check_text("OnboardBegin", "robot_id", self.robot_id, 64)
        _check_text("OnboardBegin", "environment", self.environment, 128)


@message(101)
@dataclass
class OnboardChunk:
    """Chunk ``index`` of upload ``upload_id``: bytes [index * chunk_size, ...) of the stream."""

    BODY: ClassVar[str] = "data"
    robot_id: str
    upload_id: str
    index: int
    data: bytes = b""

    def validate(self) -> None:
        if self.index < 0:
            raise WireError(f"OnboardChunk.index must be >= 0, got {self.index}")
        _check_text("OnboardChunk", "upload_id", self.upload_id, 64)


@message(102)
@dataclass
class OnboardCommit:
    """Every chunk sent: check, store, register and enqueue (answered by OnboardAccepted)."""

    robot_id: str
    upload_id: str


@message(103)
@dataclass
class OnboardAbort:
    robot_id: str
    upload_id: str


@message(104)
@dataclass
class UploadAck:
    """Answer to OnboardBegin (received = 0) and to each OnboardChunk."""

    upload_id: str
    received: int
    n_chunks: int

    def validate(self) -> None:
        _check_range("UploadAck", "n_chunks", self.n_chunks, 0)
        _check_range("UploadAck", "received", self.received, 0, self.n_chunks)


@message(105)
@dataclass
class UploadError:
    """An upload refused. ``code`` is one of UPLOAD_ERROR_CODES; ``message`` says what to fix.
    ``retry_after_s``: with ``busy``, when to try again (the client waits that long, then retries)."""

    code: str
    message: str
    upload_id: str | None = None
    retry_after_s: float | None = None

    def validate(self) -> None:
        if self.code not in UPLOAD_ERROR_CODES:
            raise WireError(f"UploadError.code {self.code!r} not in {sorted(UPLOAD_ERROR_CODES)}")
        _check_text("UploadError", "message", self.message, 4096)
        _check_retry_after("UploadError", self.retry_after_s)


@message(106)
@dataclass
class OnboardAccepted:
    """The upload is stored and an adaptation job is queued."""

    robot_id: str
    upload_id: str
    job_id: int
    n_samples: int

    def validate(self) -> None:
        _check_range("OnboardAccepted", "job_id", self.job_id, 1)
        _check_range("OnboardAccepted", "n_samples", self.n_samples, 0)


# ---- jobs (120-129): status and progress on keys.job_status(robot), queries on keys.jobs ----
JOB_STATES = frozenset({"queued", "running", "succeeded", "failed", "cancelled"})


@message(120)
@dataclass
class JobStatusQuery:
    """Ask for a robot's jobs (``job_id`` None: all of them, newest first)."""

    robot_id: str
    job_id: int | None = None

    def validate(self) -> None:
        _check_range("JobStatusQuery", "job_id", self.job_id, 1)


@message(121)
@dataclass
class JobStatus:
    """A job's state and progress (0..1). ``outcome`` after the gate: 'champion' (the alias
    moved) or 'kept' (registered, alias unchanged); ``metrics`` {'tasknet': {...}, 'adapted':
    {...}} on the held-out share."""

    robot_id: str
    job_id: int
    state: str
    progress: float = 0.0
    message: str = ""
    worker_id: str | None = None
    version: int | None = None
    outcome: str | None = None
    metrics: dict | None = None
    error: str | None = None
    stamp: float = 0.0

    def validate(self) -> None:
        if self.state not in JOB_STATES:
            raise WireError(f"JobStatus.state {self.state!r} not in {sorted(JOB_STATES)}")
        _check_range("JobStatus", "job_id", self.job_id, 1)
        _check_range("JobStatus", "progress", self.progress, 0.0, 1.0)
        _check_range("JobStatus", "version", self.version, 1)
        _check_range("JobStatus", "stamp", self.stamp, 0.0)
        _check_text("JobStatus", "message", self.message, 4096)
        _check_text("JobStatus", "error", self.error, 8192)


@message(122)
@dataclass
class JobList:
    """Answer to JobStatusQuery: ``jobs`` a list of JobStatus-shaped objects, newest first."""

    robot_id: str
    jobs: list


# ---- adapters (130-139): champion announcements and chunked fetch --------------------------
@message(130)
@dataclass
class ChampionAnnouncement:
    """Published on keys.adapter_champion(robot) when the gate moves the champion alias.
    ``signature``: the fleet's Ed25519 signature of (robot, version, sha256), base64
    (perception_common/transport/adapter_signature.py); None on a fleet without a signing key."""

    robot_id: str
    version: int
    sha256: str
    size: int
    metrics: dict | None = None
    stamp: float = 0.0
    signature: str | None = None

    def validate(self) -> None:
        _check_range("ChampionAnnouncement", "version", self.version, 1)
        _check_range("ChampionAnnouncement", "size", self.size, 0)
        _check_range("ChampionAnnouncement", "stamp", self.stamp, 0.0)
        _check_sha256("ChampionAnnouncement", "sha256", self.sha256)


@message(131)
@dataclass
class AdapterFetchRequest:
    """Ask for chunk ``index`` of an adapter. ``ref``: 'champion' (alias) or a version number
    as text; ``version`` pins the version resolved by chunk 0, so later chunks cannot come
    from a newer adapter that appeared mid-fetch."""

    robot_id: str
    ref: str = "champion"
    index: int = 0
    chunk_size: int = 1 << 20
    version: int | None = None

    def validate(self) -> None:
        if self.index < 0 or not 1 <= self.chunk_size <= 4 << 20:
            raise WireError(f"AdapterFetchRequest: index {self.index} / chunk_size {self.chunk_size} out of range")
        _check_range("AdapterFetchRequest", "version", self.version, 1)


@message(132)
@dataclass
class AdapterChunk:
    """Chunk ``index`` of ``n_chunks`` of adapter ``version`` (safetensors bytes, sha256 of the
    whole file given so the robot can verify after the last chunk). ``signature`` (chunk 0):
    the fleet's signature of (robot, version, sha256), as in ChampionAnnouncement."""

    BODY: ClassVar[str] = "data"
    robot_id: str
    version: int
    sha256: str
    total_size: int
    index: int
    n_chunks: int
    chunk_size: int
    metrics: dict | None = None
    data: bytes = b""
    signature: str | None = None

    def validate(self) -> None:
        _check_range("AdapterChunk", "version", self.version, 1)
        _check_sha256("AdapterChunk", "sha256", self.sha256)
        _check_range("AdapterChunk", "chunk_size", self.chunk_size, 1, 4 << 20)
        _check_range("AdapterChunk", "total_size", self.total_size, 0)
        _check_range("AdapterChunk", "n_chunks", self.n_chunks, 1)
        _check_range("AdapterChunk", "index", self.index, 0, self.n_chunks - 1)
        if len(self.data) > self.chunk_size:
            raise WireError(f"AdapterChunk: {len(self.data)} data bytes exceed chunk_size {self.chunk_size}")


@message(133)
@dataclass
class AdapterVersionsQuery:
    """Ask the registry (through the orchestrator, keys.adapter_versions(robot)) which adapter
    versions it lists for the robot."""

    robot_id: str


@message(134)
@dataclass
class AdapterVersionList:
    """Answer to AdapterVersionsQuery: ``versions`` [{"version": int, "sha256": str}], newest
    first (at most the registry's newest page)."""

    robot_id: str
    versions: list

    def validate(self) -> None:
        for v in self.versions:
            if not (isinstance(v, dict) and isinstance(v.get("version"), int) and isinstance(v.get("sha256"), str)):
                raise WireError("AdapterVersionList.versions must hold {version: int, sha256: str} objects")


# ---- robot outputs (140-149) --------------------------------------------------------------
@message(140)
@dataclass
class Detections:
    """One frame's detections on keys.detections(robot): ``boxes`` float32 [n, 6] rows
    ``[x0, y0, x1, y1, score, label]`` in pixels; ``mode`` 'adapted' (R2SNet + NMS) or
    'tasknet' (TaskNet + NMS baseline) or 'none' (no TaskNet answer for this frame).
    ``tasknet_error``: with mode 'none', why there was no TaskNet answer ('no_responder' during
    a responder outage, 'timeout', 'busy'...); None when TaskNet answered."""

    BODY: ClassVar[str] = "boxes"
    robot_id: str
    frame_index: int
    source_id: str
    mode: str
    width: int
    height: int
    latency_ms: float
    adapter_version: int | None = None
    stamp: float = 0.0
    boxes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 6), np.float32))
    tasknet_error: str | None = None

    def validate(self) -> None:
        _check_text("Detections", "tasknet_error", self.tasknet_error, 64)
        b = self.boxes
        if not isinstance(b, np.ndarray) or b.dtype != np.float32 or b.ndim != 2 or b.shape[1] != 6:
            raise WireError(f"Detections.boxes must be float32 [n, 6], got {getattr(b, 'dtype', type(b))} {getattr(b, 'shape', '')}")
        if self.mode not in ("adapted", "tasknet", "none"):
            raise WireError(f"Detections.mode {self.mode!r} not adapted/tasknet/none")
        _check_range("Detections", "frame_index", self.frame_index, 0)
        _check_range("Detections", "width", self.width, 0, MAX_IMAGE_SIDE)
        _check_range("Detections", "height", self.height, 0, MAX_IMAGE_SIDE)
        _check_range("Detections", "latency_ms", self.latency_ms, 0.0)
        _check_range("Detections", "adapter_version", self.adapter_version, 1)
        _check_range("Detections", "stamp", self.stamp, 0.0)
        _check_text("Detections", "source_id", self.source_id, 256)


@message(141)
@dataclass
class Health:
    """Agent health on keys.health(robot), about once a second."""

    robot_id: str
    state: str  # starting | running | stopped
    frames: int
    fps: float
    adapter_version: int | None = None
    tasknet_failures: int = 0
    rss_mb: float = 0.0
    detail: dict | None = None
    stamp: float = 0.0

    def validate(self) -> None:
        for name in ("frames", "fps", "tasknet_failures", "rss_mb", "stamp"):
            _check_range("Health", name, getattr(self, name), 0)
        _check_range("Health", "adapter_version", self.adapter_version, 1)
