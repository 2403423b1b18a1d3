"""One Zenoh request, the same way on every side: send a wire message to a key, read one reply,
retry only what is worth retrying; and its server side, ``answer``: one query, one reply.

A query ends in one of four ways (docs/zenoh.md#empty-vs-timeout): a reply of the expected
type; a server's refusal (an ``ErrorReply`` or ``UploadError``, raised as its code); no reply at
all (no queryable on the key, or it just left); or an error reply that is not ours (Zenoh's
own, e.g. its timeout). ``read_reply`` tells them apart for one reply; ``request`` sends,
retries the transient outcomes a bounded number of times and raises ``error_type``.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from perception_common.transport import wire

__all__ = ["TRANSIENT_CODES", "read_reply", "first_reply", "request", "query_payload", "answer"]

# Outcomes that another attempt may change: nothing answered, Zenoh's own error (a timeout),
# an undecodable reply.
TRANSIENT_CODES = frozenset({"no_reply", "timeout", "bad_reply"})
_REFUSALS = (wire.ErrorReply, wire.UploadError)


def read_reply(reply: Any, expect: type | tuple[type, ...]) -> Any:
    """One Zenoh reply -> the decoded message of an ``expect`` type. Raises ``wire.CodedError``:
    the server's code for a refusal, ``bad_reply`` for a reply that does not decode, ``timeout``
    / ``no_reply`` for an error reply that is not a wire message (Zenoh's own)."""
    expect = expect if isinstance(expect, tuple) else (expect,)
    if reply.ok is not None:
        try:
            msg = wire.decode(reply.ok.payload.to_bytes(), expect=(*expect, *_REFUSALS))
        except wire.WireError as e:
            # Any malformed reply (wrong type, NaN or out-of-range proposals, bad shapes: the
            # decoder raises WireError for all of them) is the server's failure: retryable.
            raise wire.CodedError("bad_reply", f"malformed reply: {e}") from None
    else:
        payload = reply.err.payload.to_bytes()
        try:
            msg = wire.decode(payload, expect=_REFUSALS)
        except wire.WireError:
            text = payload[:200].decode("utf-8", "replace")
            raise wire.CodedError("timeout" if "timeout" in text.lower() else "no_reply", text) from None
    if isinstance(msg, _REFUSALS):
        raise wire.CodedError(msg.code, msg.message, retry_after_s=msg.retry_after_s)
    return msg


def first_reply(replies: Iterable[Any], expect: type | tuple[type, ...]) -> Any:
    """The first of ``replies`` through ``read_reply``; ``no_reply`` when there is none."""
    reply = next(iter(replies), None)
    if reply is None:
        raise wire.CodedError("no_reply", "no queryable answered")
    return read_reply(reply, expect)


def request(session: Any, key: str, msg: Any, expect: type | tuple[type, ...], *, timeout_s: float,
            attempts: int = 1, retry_codes: Iterable[str] = (), backoff_s: float = 0.2,
            error_type: type[wire.CodedError] = wire.CodedError, unreachable: str = "",
            cancel: threading.Event | None = None) -> Any:
    """Send ``msg`` to ``key`` -> the reply of an ``expect`` type. Up to ``attempts`` tries for
    the transient outcomes and ``retry_codes``; after no reply at all it waits ``backoff_s`` x
    the attempt number. A refusal raises ``error_type(code, message)`` at once; when every try
    failed, ``error_type("unreachable", ...)`` with ``unreachable`` (or the last failure), with no
    wait after the last try. Once ``cancel`` is set no further try starts (a stopping service
    does not wait out retries)."""
    payload = wire.encode(msg)
    retry = TRANSIENT_CODES | frozenset(retry_codes)
    last = "no reply"
    tries = max(1, attempts)
    for attempt in range(tries):
        if attempt and cancel is not None and cancel.is_set():
            break
        try:
            return first_reply(list(session.get(key, payload=payload, timeout=timeout_s)), expect)
        except wire.CodedError as e:
            if e.code not in retry:
                refused = error_type(e.code, e.message)
                refused.retry_after_s = e.retry_after_s  # a busy server's hint travels with its code
                raise refused from None
            if e.code == "no_reply":
                last = unreachable or f"no reply on {key}"
                if attempt + 1 == tries:
                    break  # no try follows: nothing to wait for
                if cancel is None:
                    time.sleep(backoff_s * (attempt + 1))
                else:
                    cancel.wait(backoff_s * (attempt + 1))
            else:
                last = f"{e.code}: {e.message}"
    raise error_type("unreachable", last)


def query_payload(query: Any) -> bytes:
    p = query.payload
    return b"" if p is None else p.to_bytes()


def answer(query: Any, handle: Callable[[bytes], Any], log: logging.Logger, what: str, *,
           send_err: Callable[[Any, wire.ErrorReply], None] | None = None,
           internal_message: str | None = None,
           known: Mapping[type[BaseException], str] | None = None) -> None:
    """Serve one query: ``handle(payload)`` -> the reply message. Errors become an
    ``ErrorReply``: a ``wire.CodedError`` its own code, an exception of a type in ``known`` the
    code it maps to (e.g. the registry's ``NotFound``: ``not_found``; the first matching entry
    wins), anything else ``internal``, logged with its traceback as ``what`` (the reply says
    ``internal_message`` when given, so no server detail leaves). Nothing is guessed from a
    built-in type: a ``KeyError`` or ``ValueError`` from a bug is a server fault, not the
    client's. The reply is sent by ``send_err(query, reply)`` when given (a server counting its
    error replies). The query ends as soon as it is answered: a reference kept elsewhere (a
    logged traceback) would otherwise hold the client until its timeout."""
    with query:
        try:
            query.reply(query.key_expr, wire.encode(handle(query_payload(query))))
            return
        except wire.CodedError as e:
            reply = e.to_reply()
        except Exception as e:
            code = next((c for t, c in (known or {}).items() if isinstance(e, t)), None)
            if code is not None:
                reply = wire.CodedError(code, str(e)).to_reply()
            else:
                log.exception("%s failed", what)
                reply = wire.ErrorReply("internal", internal_message or f"{type(e).__name__}: {e}"[:4000])
        if send_err is not None:
            send_err(query, reply)
        else:
            query.reply_err(wire.encode(reply))
