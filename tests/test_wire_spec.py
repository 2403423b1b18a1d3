"""docs/wire-format.md is the truth a second-language author works from: its test vectors
(docs/wire-vectors.json) decode with the project's wire module field by field and re-encode
bit for bit, and a client written from the spec alone (tests/spec_client.py) talks to the
project's real TaskNet responder."""
from __future__ import annotations

import ast
import dataclasses
import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
import spec_client
from conditions import wait_for
from test_responder import FakeModel, serve, simulated_frame  # noqa: F401 - serve is a fixture
from wire_vectors import build_refusals, build_vectors, load_refusals, load_vectors

from cloud_tasknet.client import TaskNetClient
from cloud_tasknet.responder import Responder, ResponderConfig, load_model
from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from perception_common.transport import wire

VECTORS = load_vectors()
REFUSALS = load_refusals()
ROOT = Path(__file__).resolve().parents[1]


def _expected(field: dict | object):
    """A vector's JSON field -> the value the wire module decodes it to."""
    if isinstance(field, dict) and set(field) == {"hex"}:
        return bytes.fromhex(field["hex"])
    if isinstance(field, dict) and set(field) == {"dtype", "shape", "values"}:
        return np.array(field["values"], dtype=field["dtype"]).reshape(field["shape"])
    return field


@pytest.mark.parametrize("vector", VECTORS, ids=lambda v: v["name"])
def test_vector_decodes_field_by_field_and_reencodes_bit_for_bit(vector) -> None:
    frame = bytes.fromhex(vector["hex"])
    msg = wire.decode(frame)
    assert type(msg).__name__ == vector["message"] and type(msg)._wire_type == vector["type_id"]
    assert {f.name for f in dataclasses.fields(msg)} == set(vector["fields"])
    for name, field in vector["fields"].items():
        got, want = getattr(msg, name), _expected(field)
        if isinstance(want, np.ndarray):
            assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want), name
        else:
            assert got == want and type(got) is type(want), name
    assert wire.encode(msg) == frame


@pytest.mark.parametrize("vector", VECTORS, ids=lambda v: v["name"])
def test_vector_follows_the_documented_layout(vector) -> None:
    """§3 byte by byte, read with struct as the doc says (not with the wire module)."""
    frame = bytes.fromhex(vector["hex"])
    magic, version, type_id, head_len = struct.unpack_from(">4sHHI", frame, 0)
    assert (magic, version, type_id) == (b"DFW\x00", 1, vector["type_id"])
    header = json.loads(frame[12:12 + head_len].decode("utf-8"))
    (body_len,) = struct.unpack_from(">I", frame, 12 + head_len)
    assert 16 + head_len + body_len == len(frame)
    body = frame[16 + head_len:]
    for name, field in vector["fields"].items():
        if isinstance(field, dict) and set(field) == {"hex"}:
            assert body.hex() == field["hex"] and name not in header
        elif isinstance(field, dict) and "dtype" in field:
            assert (header["_dtype"], header["_shape"]) == (field["dtype"], field["shape"])
            assert body == np.array(field["values"], "<f4" if field["dtype"] == "float32" else field["dtype"]).tobytes()
        else:
            assert header[name] == field
    # the spec client's own decoder agrees
    assert spec_client.decode_frame(frame)[2] == header


def test_vectors_cover_every_message_type_and_match_the_generator() -> None:
    shipped = {c.__name__ for c in wire.registered_types().values() if (c.__module__ + ".").startswith(wire.__name__ + ".")}
    assert {v["message"] for v in VECTORS} == shipped
    # the stored file is what the generator makes from today's wire module (a changed encoder
    # shows up here as well as in the bit-for-bit test above)
    assert build_vectors() == VECTORS
    assert build_refusals() == REFUSALS


@pytest.mark.parametrize("vector", VECTORS, ids=lambda v: v["name"])
def test_spec_client_decodes_every_vector(vector) -> None:
    """The client's own decoder (§3-§6, written from the page) reads every vector's fields."""
    type_id, fields, body = spec_client.decode_message(bytes.fromhex(vector["hex"]))
    assert type_id == vector["type_id"]
    for name, want in vector["fields"].items():
        if isinstance(want, dict) and set(want) == {"hex"}:
            assert body == bytes.fromhex(want["hex"]), name
        elif isinstance(want, dict) and set(want) == {"dtype", "shape", "values"}:
            assert body == (want["shape"], want["values"]), name
        elif name in fields:
            assert fields[name] == want and type(fields[name]) is type(want), name
        else:  # an optional field left out takes its §6 default; the reference encoder writes all of them
            pytest.fail(f"{name} missing from the header")


@pytest.mark.parametrize("refusal", REFUSALS, ids=lambda r: r["name"])
def test_refusals_are_refused_by_both_decoders_with_the_same_code(refusal) -> None:
    frame = bytes.fromhex(refusal["hex"])
    with pytest.raises(wire.WireError) as ours:
        wire.decode(frame)
    with pytest.raises(spec_client.SpecError) as theirs:
        spec_client.decode_message(frame)
    assert ours.value.code == theirs.value.code == refusal["code"], refusal["why"]


def test_spec_documents_every_type_id_and_error_code() -> None:
    text = (ROOT / "docs" / "wire-format.md").read_text()
    for type_id, cls in wire.registered_types().items():
        if (cls.__module__ + ".").startswith(wire.__name__ + "."):
            assert f"| {type_id} | `{cls.__name__}` |" in text, cls.__name__  # §5
            assert f"### {type_id} {cls.__name__}" in text or f", {type_id} {cls.__name__}" in text, cls.__name__  # §6
    for code in wire.ERROR_CODES | wire.UPLOAD_ERROR_CODES:
        assert f"`{code}`" in text, code
    assert f"{wire.MAX_FRAME_BYTES}" in text and f"{wire.MAX_HEADER_BYTES}" in text and f"{wire.MAX_BODY_BYTES}" in text


def test_spec_client_imports_nothing_of_the_project() -> None:
    tree = ast.parse((ROOT / "tests" / "spec_client.py").read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add((node.module or "").split(".")[0])
    assert imported <= {"zenoh", "struct", "json", "__future__"}, imported


# -- the spec client against the project's responder ---------------------------------------
@pytest.fixture(scope="module")
def real_model():
    trained = ROOT / "weights" / "tasknet_general.safetensors"
    return load_model(str(trained) if trained.is_file() else "random:0")


@pytest.fixture
def spec_session(router_endpoint):
    session = spec_client.open_session(router_endpoint)
    yield session
    session.close()


def _jpeg(seed: int) -> bytes:
    return cv2.imencode(".jpg", simulated_frame(seed), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def test_spec_client_gets_proposals_from_the_real_responder(serve, spec_session, real_model) -> None:  # noqa: F811

    _responder, session = serve(real_model, "spec-0")
    assert wait_for(lambda: "spec-0" in spec_client.discover_responders(spec_session, 1.0), 15.0)
    image = _jpeg(3)
    frame = spec_client.proposals_request(image, 25, "spec-req-1", "spec-client")
    # the spec's encoding is the reference encoder's, bit for bit
    assert frame == wire.encode(wire.ProposalsRequest(image=image, k=25, request_id="spec-req-1", client_id="spec-client"))
    answer = spec_client.ask(spec_session, "spec-0", frame)
    assert answer["ok"], answer
    rows, header = answer["proposals"], answer["header"]
    assert 1 <= len(rows) <= 25 and all(len(r) == 7 for r in rows)
    assert header["request_id"] == "spec-req-1" and header["responder_id"] == "spec-0"
    assert (header["image_width"], header["image_height"]) == (320, 240)
    confs = [r[4] for r in rows]
    assert confs == sorted(confs, reverse=True)
    # the project's own client gets the same proposals for the same bytes
    client = TaskNetClient(session, timeout_s=10.0)
    try:
        client.wait_for_responders(1, 5)
        props, _meta = client.propose(image, k=25)
    finally:
        client.close()
    assert np.allclose(np.array(rows, np.float32), props, atol=1e-5)


def test_spec_client_decodes_error_replies(serve, spec_session) -> None:  # noqa: F811

    serve(FakeModel(), "spec-1", max_k=50)
    image = _jpeg(1)
    cases = [
        (spec_client.proposals_request(image, 0, "k0"), "bad_k", "k0"),
        (spec_client.proposals_request(image, 51, "k51"), "bad_k", "k51"),
        (spec_client.proposals_request(b"not an image", 5, "junk"), "bad_image", "junk"),
        # a refused frame whose header is still readable: the error reply names its request (§8)
        (spec_client.proposals_request(image, 5, "v2", version=2), "unsupported_version", "v2"),
        (spec_client.encode_frame(999, {}), "unknown_type", None),
        (spec_client.encode_frame(spec_client.PROPOSALS_REQUEST, {"k": 5, "request_id": "x", "extra": 1}, image),
         "bad_request", "x"),
        (spec_client.encode_frame(spec_client.PROPOSALS_REQUEST, {"k": 2**53, "request_id": "huge"}, image), "bad_request", "huge"),
        (spec_client.encode_frame(spec_client.PROPOSALS_REQUEST, {"k": 5, "request_id": ["x"]}, image), "bad_request", None),
    ]
    for frame, code, request_id in cases:
        answer = None
        for _ in range(20):  # the queryable may take a moment to reach the router
            answer = spec_client.ask(spec_session, "spec-1", frame)
            if answer["code"] != "no_reply":
                break
        assert answer is not None and not answer["ok"] and answer["code"] == code, answer
        assert answer["message"] and answer["request_id"] == request_id
        assert answer["retry_after_s"] is None


def test_spec_client_reads_retry_after_from_a_busy_vector() -> None:
    """A busy ErrorReply's retry_after_s, as the spec client decodes it (the live busy path is
    exercised in tests/test_responder.py: test_overload_answers_busy)."""
    vector = next(v for v in VECTORS if v["name"] == "error-busy")
    _version, type_id, header, body = spec_client.decode_frame(bytes.fromhex(vector["hex"]))
    assert type_id == spec_client.ERROR_REPLY and body == b""
    assert header["code"] == "busy" and header["retry_after_s"] == 0.5


def test_spec_client_queries_the_orchestrator(tmp_path, open_session, spec_session, migrated_registry) -> None:
    """Beyond TaskNet: a job query on fleet/robot/<robot>/jobs (§6 JobStatusQuery) gets
    ErrorReply not_found for a robot the registry does not know, then a JobList."""
    cfg = OrchestratorConfig(registry_url=migrated_registry(tmp_path / "reg.db"), artifact_root=str(tmp_path / "art"),
                             upload_root=str(tmp_path / "up"))
    orch = Orchestrator(cfg, open_session()).start()
    try:
        frame = spec_client.encode_frame(spec_client.JOB_STATUS_QUERY, {"robot_id": "spec-bot", "job_id": None})
        assert frame == wire.encode(wire.JobStatusQuery("spec-bot"))
        answer = ("no_reply",)
        for _ in range(50):  # until the queryable has reached the router
            answer = spec_client.query(spec_session, "fleet/robot/spec-bot/jobs", frame, 5.0)
            if answer[0] != "no_reply":
                break
        how, type_id, header, _body = answer
        assert (how, type_id, header["code"]) == ("err", spec_client.ERROR_REPLY, "not_found"), answer
        orch.store.ensure_robot("spec-bot")
        job = orch.store.jobs.enqueue("spec-bot", {"upload": "nowhere"})
        how, type_id, header, body = spec_client.query(spec_session, "fleet/robot/spec-bot/jobs", frame, 5.0)
        assert (how, type_id, body) == ("ok", spec_client.JOB_LIST, b"")
        assert header["robot_id"] == "spec-bot"
        assert [(j["job_id"], j["state"]) for j in header["jobs"]] == [(job.id, "queued")]
    finally:
        orch.stop()


# -- the spec client in a secured fleet (§1.1), as a robot -----------------------------------
def test_spec_client_works_in_a_secured_fleet(secure_fleet, secure_session) -> None:
    """With a robot identity folder and the TLS settings of §1.1 only: it finds the responder,
    gets proposals and a bad_k that names its request, and a query its role may not make gets
    no reply at all, exactly like a key nobody serves (§8, case 4)."""
    responder = Responder(secure_session("responder", "oracle-0"), FakeModel(), ResponderConfig(responder_id="oracle-0")).start()
    session = spec_client.open_session(secure_fleet.endpoint, secure_fleet.identity("robot", "x"))
    observer = spec_client.open_session(secure_fleet.endpoint, secure_fleet.identity("observer", "probe"))
    try:
        assert wait_for(lambda: "oracle-0" in spec_client.discover_responders(session, 1.0), 15.0)
        answer = spec_client.ask(session, "oracle-0", spec_client.proposals_request(_jpeg(2), 5, "tls-1", "x"))
        assert answer["ok"] and answer["header"]["request_id"] == "tls-1" and 1 <= len(answer["proposals"]) <= 5
        refused = spec_client.ask(session, "oracle-0", spec_client.proposals_request(_jpeg(2), 0, "tls-2"))
        assert (refused["code"], refused["request_id"]) == ("bad_k", "tls-2")
        # an observer may not query a responder: the router drops its query, and it sees what a
        # query of a key nobody serves sees
        frame = spec_client.proposals_request(_jpeg(2), 5, "tls-3")
        denied = spec_client.query(observer, "fleet/tasknet/oracle-0/proposals", frame, 2.0)
        nobody = spec_client.query(session, "fleet/tasknet/nobody/proposals", frame, 2.0)
        assert denied == nobody == ("no_reply", 0, {}, b"")
        assert spec_client.ask(session, "oracle-0", frame)["ok"]  # the same frame, from a robot
    finally:
        session.close()
        observer.close()
        responder.stop()
