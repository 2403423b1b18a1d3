"""TaskNet responder + client over a real Zenoh router on loopback.

Unit tests use a small fake model (tests/tasknet_fakes.py: its proposals encode the image's
mean colour, so a reply mixed up with another request's is detected); the end-to-end tests at
the end serve the real ``cloud_tasknet.inference.ProposalModel``.
"""
from __future__ import annotations

import argparse
import signal
import struct
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import wait_for_token, wait_until
from image_bombs import FORMATS, header_bomb
from tasknet_fakes import FakeModel, ask_raw, jpeg, request, simulated_frame, synthetic_frame

from cloud_tasknet.client import NoResponderError, TaskNetClient, TaskNetError
from cloud_tasknet.responder import Responder, ResponderConfig, load_model, register_serve
from fleet.cli import router
from perception_common.config import config_from_args
from perception_common.transport import keys, wire
from perception_common.transport.zenoh_config import free_loopback_port


# -- helpers ---------------------------------------------------------------------------------
@pytest.fixture
def serve(open_session):
    """Factory: start a Responder with its own session -> (responder, session), once its
    presence token is visible through the router. Stopped after."""
    started = []

    probe = open_session()

    def start(model, responder_id: str = "r0", **cfg):
        session = open_session()
        responder = Responder(session, model, ResponderConfig(responder_id=responder_id, **cfg)).start()
        started.append(responder)
        # the token is declared after the queryable: once another session sees it, queries reach it
        wait_for_token(probe, keys.tasknet_presence(responder_id))
        return responder, session

    yield start
    for r in started:
        r.stop()


@pytest.fixture
def client(open_session):
    c = TaskNetClient(open_session(), timeout_s=3.0, client_id="test-robot")
    yield c
    c.close()


# -- proposals over Zenoh --------------------------------------------------------------------
def test_proposals_over_router(serve, client) -> None:
    model = FakeModel(n=50)
    serve(model, "r0")
    assert client.wait_for_responders(1, timeout_s=5) == ["r0"]
    for seed in range(4):
        img = simulated_frame(seed)
        props, meta = client.propose(img, k=20)
        assert props.dtype == np.float32 and props.shape == (20, 7)
        decoded = cv2.imdecode(np.frombuffer(client.encode_image(img), np.uint8), cv2.IMREAD_COLOR)
        assert np.allclose(props[0, :3], decoded.reshape(-1, 3).mean(0) / 255.0, atol=1e-4)
        assert np.all(np.diff(props[:, 4]) <= 0), "sorted by conf descending"
        assert (meta.responder_id, meta.model_id, meta.model_version) == ("r0", "fake-tasknet", "0")
        assert (meta.image_width, meta.image_height) == (img.shape[1], img.shape[0])
        assert meta.attempts == 1 and meta.round_trip_ms > 0
    # encoded bytes are sent as they are; k above the model's proposals gives all of them
    props, _ = client.propose(jpeg(simulated_frame(9)), k=500)
    assert props.shape == (50, 7)


def test_png_frames_are_lossless(serve, open_session) -> None:
    serve(FakeModel(), "r0")
    c = TaskNetClient(open_session(), timeout_s=3.0, image_format="png")
    try:
        img = synthetic_frame(5)
        props, _ = c.propose(img, k=2)
        assert np.allclose(props[0, :3], img.reshape(-1, 3).mean(0) / 255.0, atol=1e-6)
    finally:
        c.close()


def test_propose_many_keeps_order_and_batches(serve, client) -> None:
    model = FakeModel(delay_s=0.02)
    serve(model, "r0", workers=1, max_batch=8)
    client.wait_for_responders(1, 5)
    frames = [synthetic_frame(200 + i) for i in range(12)]
    results = client.propose_many(frames, k=3, parallel=6)
    assert len(results) == 12
    for img, (props, _) in zip(frames, results):
        dec = cv2.imdecode(np.frombuffer(client.encode_image(img), np.uint8), cv2.IMREAD_COLOR)
        assert np.allclose(props[0, :3], dec.reshape(-1, 3).mean(0) / 255.0, atol=1e-4)
    assert max(model.batches) > 1
    assert client.propose_many([], k=3) == []


def test_no_responder(open_session) -> None:
    c = TaskNetClient(open_session(), timeout_s=1.0, discovery_wait_s=0.2)
    try:
        with pytest.raises(NoResponderError):
            c.propose(synthetic_frame(0), k=5)
        with pytest.raises(ValueError, match="k must be"):
            c.propose(synthetic_frame(0), k=0)
        with pytest.raises(TaskNetError, match="exceeds") as e:
            c.propose(b"\x00" * (wire.MAX_BODY_BYTES + 1), k=5)
        assert e.value.code == "too_large"
        with pytest.raises(ValueError, match="BGR uint8"):
            c.propose(np.zeros((10, 10, 3), np.float32), k=5)
    finally:
        c.close()


def _png_with_header_size(w: int, h: int) -> bytes:
    """A real PNG whose IHDR then claims w x h (a decompression-bomb header)."""
    data = bytearray(cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes())
    data[16:24] = struct.pack(">II", w, h)
    return bytes(data)


def test_bad_requests_get_error_replies_and_responder_survives(serve, zenoh_session) -> None:
    serve(FakeModel(), "r0", max_k=100, max_image_bytes=200_000, max_image_pixels=1000 * 1000)
    good = request(jpeg(synthetic_frame(1)), k=5)
    rng = np.random.default_rng(0)
    noise_png = cv2.imencode(".png", rng.integers(0, 256, (400, 400, 3), dtype=np.uint8))[1].tobytes()
    assert len(noise_png) > 200_000
    head = b'{"k":NaN,"request_id":"nan"}'
    nan_header = struct.pack(">4sHHI", wire.MAGIC, 1, 10, len(head)) + head + struct.pack(">I", 3) + b"img"
    cases = [
        (b"", "bad_request"),
        (bytes(rng.integers(0, 256, 300, dtype=np.uint8)), "bad_request"),
        (good[:-10], "bad_request"),
        (good[:20], "bad_request"),
        (good + b"junk", "bad_request"),
        (b"XXXX" + good[4:], "bad_request"),
        (good[:4] + struct.pack(">H", 7) + good[6:], "unsupported_version"),
        (wire.encode(wire.ErrorReply(code="busy", message="wrong type")), "unknown_type"),
        (nan_header, "bad_request"),
        (request(jpeg(synthetic_frame(1)), k=0), "bad_k"),
        (request(jpeg(synthetic_frame(1)), k=-3), "bad_k"),
        (request(jpeg(synthetic_frame(1)), k=2**53 - 1), "bad_k"),  # the largest wire integer (docs/wire-format.md 4.1)
        (request(jpeg(synthetic_frame(1)), k=101), "bad_k"),
        (request(b"definitely not an image"), "bad_image"),
        (request(jpeg(synthetic_frame(1))[:200]), "bad_image"),
        (request(b""), "bad_image"),
        (request(_png_with_header_size(50_000, 50_000)), "bad_image"),
        (request(noise_png), "too_large"),
    ]
    for payload, code in cases:
        reply = ask_raw(zenoh_session, "r0", payload)
        assert isinstance(reply, wire.ErrorReply), f"{code}: got {reply}"
        assert reply.code == code, f"expected {code}, got {reply.code}: {reply.message}"
        assert reply.message
        ok = ask_raw(zenoh_session, "r0", good)
        assert isinstance(ok, wire.ProposalsReply) and ok.proposals.shape == (5, 7)


def test_bombs_of_every_format_are_refused_before_decoding(serve, zenoh_session, monkeypatch) -> None:
    decoded = []
    real_imdecode = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: decoded.append(1) or real_imdecode(*a))
    serve(FakeModel(), "r0", max_image_bytes=200_000, max_image_pixels=1000 * 1000)
    for fmt in FORMATS:
        reply = ask_raw(zenoh_session, "r0", request(header_bomb(fmt, 1200, 1000)))
        assert isinstance(reply, wire.ErrorReply) and reply.code == "bad_image", (fmt, reply)
        assert "1200x1000 pixels exceeds the cap of 1000000" in reply.message, reply.message
    assert decoded == []  # refused from the header alone
    assert isinstance(ask_raw(zenoh_session, "r0", request(jpeg(synthetic_frame(1)))), wire.ProposalsReply)
    assert decoded == [1]


def test_model_failure_is_internal_error(serve, open_session) -> None:
    model = FakeModel(fail=True)
    serve(model, "r0")
    session = open_session()
    reply = ask_raw(session, "r0", request(jpeg(synthetic_frame(0))))
    assert isinstance(reply, wire.ErrorReply) and reply.code == "internal" and "model exploded" in reply.message
    model.fail = False
    assert isinstance(ask_raw(session, "r0", request(jpeg(synthetic_frame(0)))), wire.ProposalsReply)


class PoisonModel(FakeModel):
    """Fails any call that includes a 13-pixel-high image."""

    def propose(self, images):
        if any(img.shape[0] == 13 for img in images):
            self.batches.append(len(images))
            raise ValueError("poison image")
        return super().propose(images)


def test_poison_image_does_not_fail_batch_mates(serve, open_session) -> None:
    model = PoisonModel(delay_s=0.03)
    serve(model, "r0", workers=1, max_batch=8, batch_window_ms=30)
    session = open_session()
    frames = [synthetic_frame(i, h=13 if i == 2 else 240) for i in range(5)]
    results: dict[int, object] = {}
    threads = [threading.Thread(target=lambda i=i: results.__setitem__(i, ask_raw(session, "r0", request(jpeg(frames[i])), 10))) for i in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(15)
    assert isinstance(results[2], wire.ErrorReply) and results[2].code == "internal" and "poison" in results[2].message
    assert all(isinstance(results[i], wire.ProposalsReply) for i in (0, 1, 3, 4)), results
    assert max(model.batches) > 1, "the poison image should have shared a batch"


def test_tiny_image_is_bad_image(serve, zenoh_session) -> None:
    serve(FakeModel(), "r0")
    reply = ask_raw(zenoh_session, "r0", request(jpeg(np.zeros((4, 50, 3), np.uint8))))
    assert isinstance(reply, wire.ErrorReply) and reply.code == "bad_image" and "smaller" in reply.message


def test_overload_answers_busy(serve, open_session) -> None:
    gate = threading.Event()
    serve(FakeModel(gate=gate), "r0", workers=1, max_batch=1, queue_size=2)
    session = open_session()
    results: list = []
    lock = threading.Lock()

    def one(i: int) -> None:
        r = ask_raw(session, "r0", request(jpeg(synthetic_frame(i))), timeout=10)
        with lock:
            results.append(r)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    wait_until(lambda: sum(isinstance(r, wire.ErrorReply) for r in results) >= 5, what="5 busy replies")
    gate.set()
    for t in threads:
        t.join(15)
    codes = [r.code if isinstance(r, wire.ErrorReply) else "ok" for r in results]
    # at most 1 in the model + 2 queued are served, the rest are told at once that it is busy
    # (one more may be refused if it arrives before the dispatcher took the first job)
    assert len(codes) == 8 and set(codes) == {"ok", "busy"} and 2 <= codes.count("ok") <= 3, codes


def test_micro_batching_keeps_replies_apart(serve, open_session) -> None:
    model = FakeModel(delay_s=0.05)
    serve(model, "r0", workers=1, max_batch=8, batch_window_ms=20)
    clients = [TaskNetClient(open_session(), timeout_s=10) for _ in range(6)]
    out: dict[int, tuple] = {}

    def one(i: int) -> None:
        img = synthetic_frame(100 + i)
        props, meta = clients[i].propose(img, k=3)
        dec = cv2.imdecode(np.frombuffer(clients[i].encode_image(img), np.uint8), cv2.IMREAD_COLOR)
        out[i] = (props, meta, dec.reshape(-1, 3).mean(0) / 255.0)

    try:
        for c in clients:
            c.wait_for_responders(1, 5)
        for _ in range(2):
            threads = [threading.Thread(target=one, args=(i,)) for i in range(6)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(20)
            assert len(out) == 6
            for props, _meta, mean in out.values():
                assert np.allclose(props[0, :3], mean, atol=1e-4), "a reply carried another request's proposals"
            out.clear()
    finally:
        for c in clients:
            c.close()
    assert max(model.batches) > 1, f"no batch formed: {model.batches}"
    assert sum(model.batches) == 12


def test_client_retries_other_responder(serve, open_session) -> None:
    gate = threading.Event()  # set only at the end: until then r-frozen stops answering
    serve(FakeModel(gate=gate), "r-frozen", workers=1)
    serve(FakeModel(), "r-ok")
    c = TaskNetClient(open_session(), timeout_s=0.5, cooldown_s=30)
    try:
        assert c.wait_for_responders(2, 5) == ["r-frozen", "r-ok"]
        answered = [c.propose(synthetic_frame(i), k=4)[1] for i in range(4)]
        assert all(m.responder_id == "r-ok" for m in answered)
        # r-frozen was tried once, timed out, and is now cooling down: the rest go straight to r-ok
        assert sorted(m.attempts for m in answered) == [1, 1, 1, 2]
    finally:
        gate.set()
        c.close()


def test_killed_responder_disappears(serve, open_session) -> None:
    _, session_a = serve(FakeModel(), "r-a")
    serve(FakeModel(), "r-b")
    c = TaskNetClient(open_session(), timeout_s=1.0)
    try:
        assert c.wait_for_responders(2, 5) == ["r-a", "r-b"]
        session_a.close()  # as abrupt as it gets in-process: no graceful stop
        wait_until(lambda: c.responders() == ["r-b"], what="r-a gone")
        metas = [c.propose(synthetic_frame(i), k=2)[1] for i in range(3)]
        assert all(m.responder_id == "r-b" and m.attempts == 1 for m in metas)
    finally:
        c.close()


def test_client_pinned_to_responders(serve, open_session) -> None:
    serve(FakeModel(), "r-a")
    serve(FakeModel(), "r-b")
    c = TaskNetClient(open_session(), timeout_s=2.0, responder_ids=["r-b"])
    try:
        assert c.wait_for_responders(1, 5) == ["r-b"]
        wait_for_token(c.session, keys.tasknet_presence("r-a"))  # r-a is visible, yet not chosen
        assert c.responders() == ["r-b"]
        assert {c.propose(synthetic_frame(i), k=2)[1].responder_id for i in range(3)} == {"r-b"}
    finally:
        c.close()


def test_input_errors_are_not_retried(serve, open_session) -> None:
    a, b = FakeModel(), FakeModel()
    serve(a, "r-a")
    serve(b, "r-b")
    c = TaskNetClient(open_session(), timeout_s=2.0)
    try:
        c.wait_for_responders(2, 5)
        with pytest.raises(TaskNetError) as e:
            c.propose(b"not an image", k=3)
        assert e.value.code == "bad_image" and e.value.responder_id in ("r-a", "r-b")
        with pytest.raises(TaskNetError) as e:
            c.propose(synthetic_frame(0), k=10_000)
        assert e.value.code == "bad_k"
        assert a.batches == [] and b.batches == []
    finally:
        c.close()


def test_stop_withdraws_presence_and_answers_busy(serve, open_session) -> None:
    gate = threading.Event()
    model = FakeModel(gate=gate)
    responder, _ = serve(model, "r0", workers=1, max_batch=1)
    session = open_session()
    c = TaskNetClient(session, timeout_s=5.0)
    try:
        c.wait_for_responders(1, 5)
        results = []
        threads = [threading.Thread(target=lambda i=i: results.append(ask_raw(session, "r0", request(jpeg(synthetic_frame(i))), 10))) for i in range(3)]
        for t in threads:
            t.start()
        # one query in the (gated) model, the other two queued
        wait_until(lambda: len(model.batches) == 1 and responder._queue.qsize() == 2, what="3 queries in")
        stopper = threading.Thread(target=responder.stop)
        stopper.start()
        wait_until(lambda: len(results) == 2, what="the queued queries answered busy")
        gate.set()
        stopper.join(10)
        for t in threads:
            t.join(10)
        codes = sorted(r.code if isinstance(r, wire.ErrorReply) else "ok" for r in results)
        assert len(codes) == 3 and "ok" in codes and set(codes) <= {"ok", "busy"}, codes
        wait_until(lambda: c.responders() == [], what="presence withdrawn")
    finally:
        c.close()


# -- the real TaskNet ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real_model():
    """The real ProposalModel: trained weights when present, else random init (same code path)."""
    trained = Path(__file__).resolve().parents[1] / "weights" / "tasknet_general.safetensors"
    return load_model(str(trained) if trained.is_file() else "random:0")


def test_real_model_end_to_end(serve, client, real_model) -> None:
    serve(real_model, "real", max_batch=4)
    client.wait_for_responders(1, 5)
    frames = [simulated_frame(s) for s in range(3)]
    for img in frames:
        props, meta = client.propose(img, k=25)
        decoded = cv2.imdecode(np.frombuffer(client.encode_image(img), np.uint8), cv2.IMREAD_COLOR)
        local = real_model.propose_topk([decoded], 25)[0]
        assert props.shape == local.shape == (25, 7) and props.dtype == np.float32
        assert np.allclose(props, local, atol=1e-4), "remote proposals differ from in-process ones"
        assert np.all(np.diff(props[:, 4]) <= 1e-6)
        assert meta.model_id == str(real_model.model_id) and meta.model_version == str(real_model.model_version)


@pytest.mark.integration  # a router and two responder processes (~8 CPU-s)
def test_serve_cli_processes(supervisor, open_session) -> None:
    """`fleet router` and `python -m cloud_tasknet` as real processes: SIGKILL one responder,
    the client fails over to the other; SIGTERM the other, it exits 0 and withdraws itself."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = supervisor.start("router", ["router", "--listen", endpoint])
    # started at once: a responder spends its first second importing torch, and then connects
    # (retrying until the router listens)
    procs = {rid: supervisor.start(rid, ["--router", endpoint, "--weights", "random:0", "--torch-threads", "1",
                                         "--responder-id", rid], module="cloud_tasknet") for rid in ("sub-a", "sub-b")}
    supervisor.wait_for_line(router, "listening", 20)
    c = TaskNetClient(open_session(endpoint), timeout_s=5.0)
    try:
        assert c.wait_for_responders(2, 90) == ["sub-a", "sub-b"]
        seen = {c.propose(synthetic_frame(i), k=10)[1].responder_id for i in range(4)}
        assert seen == {"sub-a", "sub-b"}, "round-robin over both responders"
        procs["sub-a"].proc.send_signal(signal.SIGKILL)
        procs["sub-a"].proc.wait(10)
        wait_until(lambda: c.responders() == ["sub-b"], what="sub-a gone")
        assert all(c.propose(synthetic_frame(i), k=10)[1].responder_id == "sub-b" for i in range(3))
        assert supervisor.stop(procs["sub-b"], timeout_s=20) == 0, procs["sub-b"].tail()
        assert "stopping" in supervisor.output(procs["sub-b"])
        wait_until(lambda: c.responders() == [], what="sub-b gone")
        c.discovery_wait_s = 0.1
        with pytest.raises(NoResponderError):
            c.propose(synthetic_frame(0), k=10)
        assert supervisor.stop(router, timeout_s=10) == 0
    finally:
        c.close()


# -- configuration and command line ----------------------------------------------------------
def _parse(argv):
    p = argparse.ArgumentParser()
    register_serve(p)
    return p.parse_args(argv)


def test_config_file_and_flags(tmp_path) -> None:
    cfg_file = tmp_path / "responder.toml"
    cfg_file.write_text('responder_id = "from-file"\nworkers = 3\nmax_batch = 4\n')
    args = _parse(["--config", str(cfg_file), "--workers", "5", "--max-k", "50"])
    cfg = config_from_args(ResponderConfig, args)
    assert (cfg.responder_id, cfg.workers, cfg.max_batch, cfg.max_k) == ("from-file", 5, 4, 50)
    assert cfg.weights == ResponderConfig().weights


def test_the_flags_once_missing_set_their_fields() -> None:
    """max_image_pixels, busy_retry_after_s and max_queue_wait_ms had no flag when the flags
    were written by hand."""
    args = _parse(["--max-image-pixels", "640000", "--busy-retry-after-s", "0.25", "--max-queue-wait-ms", "1500"])
    cfg = config_from_args(ResponderConfig, args)
    assert (cfg.max_image_pixels, cfg.busy_retry_after_s, cfg.max_queue_wait_ms) == (640000, 0.25, 1500.0)
    defaults = ResponderConfig()
    assert (defaults.max_image_pixels, defaults.busy_retry_after_s, defaults.max_queue_wait_ms) != (640000, 0.25, 1500.0)


@pytest.mark.parametrize(
    "argv, rc, message",
    [
        (["--weights", "/nonexistent.safetensors"], 3, "weights not found"),
        (["--weights", "random:0", "--responder-id", "bad/id"], 2, "invalid responder id"),
        (["--weights", "random:0", "--workers", "0"], 2, "workers must be >= 1"),
        (["--config", "/nonexistent.toml"], 2, "No such file"),
    ],
)
def test_serve_command_refuses_bad_settings(argv, rc, message, capsys) -> None:
    args = _parse(argv)
    assert args.func(args) == rc
    assert message in capsys.readouterr().err


def test_serve_command_without_router(capsys) -> None:
    args = _parse(["--weights", "random:0", "--router", f"tcp/127.0.0.1:{free_loopback_port()}", "--connect-timeout-ms", "0"])
    assert args.func(args) == 1
    assert "responder failed" in capsys.readouterr().err


def test_router_command_refuses_non_loopback_style_endpoint(capsys) -> None:
    p = argparse.ArgumentParser()
    router.register(p)
    args = p.parse_args(["--listen", "udp/0.0.0.0:7447"])
    assert args.func(args) == 2
    assert "explicit tcp" in capsys.readouterr().err
