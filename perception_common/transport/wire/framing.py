"""The wire package's framing (docstring and layout: perception_common/transport/wire/__init__.py):
constants, CodedError/WireError, the type registry and ``message`` decorator, encode/decode, the
field checks, the frame observers and the shared ErrorReply (type id 1). Import it through the
package: ``from perception_common.transport import wire``."""
from __future__ import annotations

import dataclasses
import json
import math
import re
import struct
import types
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar, Union

import numpy as np

from perception_common.transport.zenoh_config import MAX_MESSAGE_SIZE

__all__ = ["MAGIC", "FORMAT_VERSION", "SUPPORTED_VERSIONS", "MAX_HEADER_BYTES", "MAX_FRAME_BYTES",
           "MAX_BODY_BYTES", "MAX_WIRE_INT", "ALLOWED_DTYPES", "ERROR_CODES", "FRAME_OBSERVERS", "CodedError",
           "WireError", "M", "message", "registered_types", "encode", "decode", "decode_fields",
           "readable_request_id", "Refusal", "ErrorReply", "MAX_RETRY_AFTER_S"]

MAGIC = b"DFW\x00"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = frozenset({FORMAT_VERSION})
MAX_HEADER_BYTES = 64 * 1024
# A frame must fit in one Zenoh message (larger ones vanish silently, docs/zenoh.md#size-limit).
MAX_FRAME_BYTES = MAX_MESSAGE_SIZE
MAX_BODY_BYTES = MAX_FRAME_BYTES - 16 - MAX_HEADER_BYTES
# Every integer in a header, nested ones included, lies within +-(2**53 - 1): the integers a
# double holds exactly, so a JSON reader in any language gets the same number. Ids, indices,
# sizes and versions have their own lower bounds on top (messages.py).
MAX_WIRE_INT = 2**53 - 1
_SURROGATE = re.compile("[\ud800-\udfff]")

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

    def to_reply(self, request_id: str | None = None) -> ErrorReply:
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
        if not -MAX_WIRE_INT <= value <= MAX_WIRE_INT:
            raise WireError(f"{cls.__name__}.{name} = {_short(value)} outside the wire's integers +-(2**53 - 1)")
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


def _check_json(value: Any, where: str, depth: int = 0) -> None:
    """WireError unless ``value`` (a header, or a dict / list field) holds only what the wire
    allows at any depth: integers within +-MAX_WIRE_INT, finite floats, strings without lone
    surrogates (they have no UTF-8 form; JSON can smuggle them in as \\ud800 escapes)."""
    if depth > 64:
        raise WireError(f"{where}: nested deeper than 64 levels")
    if isinstance(value, bool) or value is None:
        return
    if isinstance(value, int):
        if not -MAX_WIRE_INT <= value <= MAX_WIRE_INT:
            raise WireError(f"{where}: integer {_short(value)} outside the wire's integers +-(2**53 - 1)")
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise WireError(f"{where}: non-finite number {value!r}")
    elif isinstance(value, str):
        if _SURROGATE.search(value):
            raise WireError(f"{where}: string holds a lone surrogate (not Unicode text)")
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_json(k, where, depth + 1)
            _check_json(v, f"{where}.{k}" if len(where) < 200 else where, depth + 1)
    elif isinstance(value, list):
        for v in value:
            _check_json(v, where, depth + 1)


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict:
    """A JSON object that names no key twice (json would keep the last one silently)."""
    seen: set[str] = set()
    for key, _ in pairs:
        if key in seen:
            raise WireError(f"header repeats the key {_short(key)}")
        seen.add(key)
    return dict(pairs)


def _check_ranges(msg: Any, **bounds: float | tuple) -> None:
    """WireError unless each named field of ``msg`` is within its bounds: a number is the lowest
    allowed value, a pair (lo, hi) both ends (None: unbounded). A None value (an optional field
    left out) passes."""
    for name, bound in bounds.items():
        lo, hi = bound if isinstance(bound, tuple) else (bound, None)
        value = getattr(msg, name)
        if value is None:
            continue
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            span = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
            raise WireError(f"{type(msg).__name__}.{name} = {_short(value)} outside {span}")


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
    fields: dict = cls._wire_fields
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
    _check_json(header, cls.__name__)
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
        header = json.loads(head.decode("utf-8"), parse_constant=_reject_constant, parse_float=_finite_float,
                            object_pairs_hook=_no_duplicate_keys)
    except WireError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise WireError(f"{cls.__name__}: header is not UTF-8 JSON ({e})") from None
    if not isinstance(header, dict):
        raise WireError(f"{cls.__name__}: header must be a JSON object, got {type(header).__name__}")
    _check_json(header, cls.__name__)
    try:
        return _from_parts(cls, header, body)
    except WireError:
        raise
    except Exception as e:
        raise WireError(f"{cls.__name__}: malformed message ({type(e).__name__})") from None


def decode_fields(cls: type, fields: Any, where: str) -> Any:
    """A message object nested in another's header (e.g. JobList.jobs[i], a JobStatus) ->
    ``cls``, checked as if it had come in its own frame; WireError naming ``where``."""
    if getattr(cls, "BODY", None) is not None:
        raise TypeError(f"{cls.__name__} has a body: it cannot be nested in a header")
    if not isinstance(fields, dict):
        raise WireError(f"{where} must be a {cls.__name__} object, got {type(fields).__name__}")
    try:
        return _from_parts(cls, dict(fields), b"")
    except WireError as e:
        raise WireError(f"{where}: {e}") from None
    except Exception as e:
        raise WireError(f"{where}: not a {cls.__name__} ({type(e).__name__})") from None


def readable_request_id(data: bytes | bytearray | memoryview) -> str | None:
    """The ``request_id`` in the header of a frame that was refused, when it can still be read
    (the prefix and a JSON object header parse, and the id is a string of at most 128
    characters), so that the error reply names the request; else None. The prefix and the
    header's place are the same in every format version (docs/wire-format.md, section 9)."""
    data = bytes(data[: MAX_HEADER_BYTES + _PREFIX.size])
    if len(data) < _PREFIX.size:
        return None
    magic, _version, _type_id, head_len = _PREFIX.unpack_from(data, 0)
    if magic != MAGIC or head_len > MAX_HEADER_BYTES or _PREFIX.size + head_len > len(data):
        return None
    try:
        header = json.loads(data[_PREFIX.size:_PREFIX.size + head_len].decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    rid = header.get("request_id") if isinstance(header, dict) else None
    if isinstance(rid, str) and len(rid) <= 128 and not _SURROGATE.search(rid):
        return rid
    return None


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
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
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


def _check_texts(msg: Any, **max_lens: int) -> None:
    """WireError if a named text field of ``msg`` is longer than its limit (None passes)."""
    for name, max_len in max_lens.items():
        value = getattr(msg, name)
        if value is not None and len(value) > max_len:
            raise WireError(f"{type(msg).__name__}.{name} longer than {max_len} characters")


# --------------------------------------------------------------------------------------------
# Shared replies (type ids 1-9)
# --------------------------------------------------------------------------------------------
@dataclass
class Refusal:
    """A server's refusal of a request (ErrorReply, UploadError): ``code``, one of the refusal's
    ``CODES``, for programs, ``message`` for people. Each refusal declares after these the id
    of what it refuses, then ``retry_after_s``: a header keeps its fields' order, so those two
    cannot stand here, ahead of the id."""

    CODES: ClassVar[frozenset] = frozenset()
    code: str
    message: str

    def validate(self) -> None:
        _check_refusal(self, self.CODES)


@message(1)
@dataclass
class ErrorReply(Refusal):
    """Any server's answer to a request it cannot serve. ``code`` is one of ERROR_CODES.
    ``retry_after_s``: with ``busy``, how long the client should wait before asking this server
    again (None: no hint)."""

    CODES: ClassVar[frozenset] = ERROR_CODES
    request_id: str | None = None
    retry_after_s: float | None = None

    def validate(self) -> None:
        super().validate()
        _check_texts(self, request_id=128)


MAX_RETRY_AFTER_S = 600.0


def _check_refusal(msg: Any, codes: frozenset) -> None:
    """A Refusal's checks: ``code`` one of ``codes``, ``message`` at most 4096 characters,
    ``retry_after_s`` within [0, MAX_RETRY_AFTER_S] or None."""
    name = type(msg).__name__
    if msg.code not in codes:
        raise WireError(f"{name}.code {msg.code!r} not in {sorted(codes)}")
    _check_texts(msg, message=4096)
    if msg.retry_after_s is not None and not 0.0 <= msg.retry_after_s <= MAX_RETRY_AFTER_S:
        raise WireError(f"{name}.retry_after_s must be within [0, {MAX_RETRY_AFTER_S:.0f}] s, got {msg.retry_after_s!r}")
