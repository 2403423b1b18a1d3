"""perception_common.transport.request: how one reply is read and which outcomes are retried
(fake replies and a fake session stand in for Zenoh's; the real path runs in the onboarding,
adapter-fetch and responder tests)."""
from __future__ import annotations

import logging
import threading
from types import SimpleNamespace

import pytest

from perception_common.transport import request as request_module
from perception_common.transport import wire
from perception_common.transport.request import answer, read_reply, request


def _ok(msg):
    return SimpleNamespace(ok=SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: wire.encode(msg))), err=None)


def _err(data: bytes):
    return SimpleNamespace(ok=None, err=SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data)))


ACK = wire.UploadAck("u1", 0, 3)


def test_read_reply_tells_the_outcomes_apart():
    assert read_reply(_ok(ACK), wire.UploadAck) == ACK
    for reply, code in [(_err(wire.encode(wire.ErrorReply("busy", "full"))), "busy"),
                        (_ok(wire.UploadError("checksum", "sha256 differs")), "checksum"),
                        (_err(b"Timeout"), "timeout"),
                        (_ok(ACK), "bad_reply")]:  # a message of a type not expected here
        with pytest.raises(wire.CodedError) as e:
            read_reply(reply, wire.OnboardAccepted if code == "bad_reply" else wire.UploadAck)
        assert e.value.code == code


class _Session:
    def __init__(self, answers):
        self.answers, self.calls = list(answers), 0

    def get(self, key, payload, timeout):
        self.calls += 1
        return self.answers.pop(0)


def test_request_retries_transient_outcomes_and_refuses_at_once():
    s = _Session([[], [_err(b"Timeout")], [_ok(ACK)]])
    assert request(s, "k", wire.OnboardCommit("r1", "u1"), wire.UploadAck, timeout_s=1, attempts=3, backoff_s=0) == ACK
    assert s.calls == 3
    s = _Session([[_ok(wire.UploadError("checksum", "no"))], [_ok(ACK)]])
    with pytest.raises(wire.CodedError) as e:
        request(s, "k", wire.OnboardCommit("r1", "u1"), wire.UploadAck, timeout_s=1, attempts=3)
    assert e.value.code == "checksum" and s.calls == 1
    s = _Session([[_err(wire.encode(wire.ErrorReply("busy", "full")))], []])
    with pytest.raises(wire.CodedError) as e:
        request(s, "k", wire.OnboardCommit("r1", "u1"), wire.UploadAck, timeout_s=1, attempts=2,
                retry_codes=("busy",), backoff_s=0, unreachable="nobody there")
    assert (e.value.code, e.value.message, s.calls) == ("unreachable", "nobody there", 2)


def test_backoff_only_between_tries_never_after_the_last(monkeypatch):
    slept = []
    monkeypatch.setattr(request_module.time, "sleep", slept.append)
    s = _Session([[], [], []])
    with pytest.raises(wire.CodedError) as e:
        request(s, "k", wire.OnboardCommit("r1", "u1"), wire.UploadAck, timeout_s=1, attempts=3, backoff_s=0.5)
    assert e.value.code == "unreachable" and s.calls == 3
    assert slept == [0.5, 1.0]  # before the 2nd and the 3rd try; a caller hears "unreachable" at once
    slept.clear()
    with pytest.raises(wire.CodedError):
        request(_Session([[]]), "k", wire.OnboardCommit("r1", "u1"), wire.UploadAck, timeout_s=1, backoff_s=0.5)
    assert slept == []


def test_a_cancelled_request_starts_no_further_try():
    stop = threading.Event()

    class _StopsAfterFirst(_Session):
        def get(self, key, payload, timeout):
            stop.set()  # the service is told to stop while its first try is out
            return super().get(key, payload, timeout)

    s = _StopsAfterFirst([[], [_ok(ACK)], [_ok(ACK)]])
    with pytest.raises(wire.CodedError) as e:
        # a backoff of an hour: the call returns only because the wait ends on the event
        request(s, "k", wire.OnboardCommit("r1", "u1"), wire.UploadAck, timeout_s=1, attempts=3, backoff_s=3600,
                cancel=stop)
    assert e.value.code == "unreachable" and s.calls == 1


class _Query:
    """Stands in for a Zenoh query: records the reply and whether the query was ended."""

    key_expr = "k"

    def __init__(self, payload: bytes = b""):
        self.payload = SimpleNamespace(to_bytes=lambda: payload)
        self.ok = self.err = None
        self.ended = False

    def reply(self, key, data):
        self.ok = data

    def reply_err(self, data):
        self.err = data

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.ended = True


class _Missing(LookupError):
    """Stands in for the registry's NotFound: a refusal its server names in ``known``."""


def test_answer_replies_once_and_maps_errors_to_codes():
    q = _Query(b"ping")
    answer(q, lambda payload: ACK if payload == b"ping" else None, logging.getLogger("test"), "echo")
    assert wire.decode(q.ok) == ACK and q.err is None and q.ended
    for exc, code in [(wire.CodedError("busy", "full"), "busy"), (wire.WireError("bad frame"), "bad_request"),
                      (_Missing("no robot r9"), "not_found"), (RuntimeError("boom"), "internal")]:
        q = _Query()

        def fail(payload, exc=exc):
            raise exc

        answer(q, fail, logging.getLogger("test"), "failing handler", known={_Missing: "not_found"})
        reply = wire.decode(q.err, wire.ErrorReply)
        assert q.ok is None and q.ended and reply.code == code and reply.message


@pytest.mark.parametrize("exc", [KeyError("robot_id"), LookupError("stray"), ValueError("a bug's value")])
def test_answer_takes_an_unexpected_builtin_error_for_a_fault_and_logs_it(exc, caplog):
    """A KeyError from a bug is not the client's ``not_found`` (nor a ValueError its
    ``bad_request``): it is answered ``internal`` and logged with its traceback."""
    q = _Query()

    def fail(payload):
        raise exc

    with caplog.at_level(logging.ERROR, logger="test"):
        answer(q, fail, logging.getLogger("test"), "buggy handler")
    reply = wire.decode(q.err, wire.ErrorReply)
    assert reply.code == "internal" and q.ended
    [record] = [r for r in caplog.records if r.name == "test"]
    assert "buggy handler failed" in record.getMessage() and record.exc_info and record.exc_info[1] is exc
