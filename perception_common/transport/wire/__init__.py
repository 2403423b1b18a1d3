"""The fleet's versioned wire format: every request, reply and error that crosses Zenoh.

Every package encodes and decodes its messages here, so one version number and one strict
decoder guard every link.

Frame layout (all integers big-endian)::

    offset  size  field
    0       4     MAGIC  b"DFW\\x00"
    4       2     format version (FORMAT_VERSION)
    6       2     message type id (see the registry, framing.py)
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

Adding a message type (see the marked section at the end of messages.py)::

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
# One wire module to every caller: framing.py holds the constants, errors, registry, encode/decode
# and ErrorReply (type id 1); messages.py the other message types (registered in this order).
from perception_common.transport.wire.framing import (
    ALLOWED_DTYPES,
    ERROR_CODES,
    FORMAT_VERSION,
    FRAME_OBSERVERS,
    MAGIC,
    MAX_BODY_BYTES,
    MAX_FRAME_BYTES,
    MAX_HEADER_BYTES,
    MAX_RETRY_AFTER_S,
    MAX_WIRE_INT,
    SUPPORTED_VERSIONS,
    CodedError,
    ErrorReply,
    M,
    WireError,
    decode,
    decode_fields,
    encode,
    message,
    readable_request_id,
    registered_types,
)
from perception_common.transport.wire.messages import (
    ALIAS_ACTIONS,
    JOB_STATES,
    MAX_IMAGE_SIDE,
    UPLOAD_ERROR_CODES,
    AdapterChunk,
    AdapterFetchRequest,
    AdapterVersionList,
    AdapterVersionsQuery,
    AliasMoved,
    ChampionAnnouncement,
    Detections,
    Health,
    JobList,
    JobStatus,
    JobStatusQuery,
    OnboardAbort,
    OnboardAccepted,
    OnboardBegin,
    OnboardChunk,
    OnboardCommit,
    ProposalsReply,
    ProposalsRequest,
    UploadAck,
    UploadError,
    proposal_rows_problem,
)

__all__ = [
    "ALLOWED_DTYPES", "ERROR_CODES", "FORMAT_VERSION", "FRAME_OBSERVERS", "MAGIC", "MAX_BODY_BYTES",
    "MAX_FRAME_BYTES", "MAX_HEADER_BYTES", "MAX_RETRY_AFTER_S", "MAX_WIRE_INT", "SUPPORTED_VERSIONS", "CodedError",
    "ErrorReply", "M", "WireError", "decode", "decode_fields", "encode", "message", "readable_request_id",
    "registered_types",
    "ALIAS_ACTIONS", "AliasMoved", "JOB_STATES", "MAX_IMAGE_SIDE", "UPLOAD_ERROR_CODES", "AdapterChunk", "AdapterFetchRequest",
    "AdapterVersionList", "AdapterVersionsQuery", "ChampionAnnouncement", "Detections", "Health",
    "JobList", "JobStatus", "JobStatusQuery", "OnboardAbort", "OnboardAccepted", "OnboardBegin",
    "OnboardChunk", "OnboardCommit", "ProposalsReply", "ProposalsRequest", "UploadAck",
    "UploadError", "proposal_rows_problem",
]
