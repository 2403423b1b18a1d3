"""Rogue TaskNet replies (NaN proposals, wrong shapes, garbage): the client retries another
responder, the agent's frame loop goes on (baseline or no detections for that frame, logged),
and a worker's onboarding job survives one bad reply."""
from __future__ import annotations

import json
import struct
import time
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh
from test_responder import FakeModel, serve, synthetic_frame  # noqa: F401 - serve is a fixture

from cloud_tasknet.client import TaskNetClient, TaskNetError
from fleet.services.worker import Worker
from perception_common.transport import keys, wire
from robot_agent.adapter_cache import Installed
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.sources import Frame, FrameSource


def _reply_frame(request_id: str, head_patch: dict | None = None, rows: np.ndarray | None = None) -> bytes:
    """A ProposalsReply frame built by hand (so it may hold what encode refuses)."""
    rows = np.full((3, 7), 0.5, np.float32) if rows is None else rows
    head = {"_dtype": str(rows.dtype), "_shape": list(rows.shape), "request_id": request_id, "model_id": "m",
            "model_version": "1", "image_width": 320, "image_height": 240, "inference_ms": 1.0,
            "responder_id": "a-rogue", **(head_patch or {})}
    h = json.dumps(head).encode()
    body = rows.astype(rows.dtype.newbyteorder("<")).tobytes()
    return struct.pack(">4sHHI", wire.MAGIC, 1, 11, len(h)) + h + struct.pack(">I", len(body)) + body


NAN_ROWS = np.full((3, 7), np.nan, np.float32)
BAD_REPLIES = [
    lambda rid: _reply_frame(rid, rows=NAN_ROWS),
    lambda rid: _reply_frame(rid, rows=np.full((3, 6), 0.5, np.float32)),  # wrong shape
    lambda rid: _reply_frame(rid, {"_dtype": ["float32"]}),
    lambda rid: _reply_frame(rid, {"_shape": [2**62, 7]}),
    lambda rid: _reply_frame(rid, rows=np.full((3, 7), 7.0, np.float32)),  # conf 7: out of range
    lambda rid: _reply_frame(rid, {"inference_ms": 10**400}),
    lambda rid: b"\x00garbage" * 9,
]


class Rogue:
    """A 'responder' on real Zenoh that announces itself and answers every query badly."""

    def __init__(self, session, rid: str = "a-rogue", replies=BAD_REPLIES):
        self.asked, self.replies = 0, replies
        self.qa = session.declare_queryable(keys.tasknet_proposals_queryable(rid), zenoh.handlers.Callback(self._on_query),
                                            complete=True)
        self.token = session.liveliness().declare_token(keys.tasknet_presence(rid))

    def _on_query(self, q) -> None:
        try:
            req = wire.decode(q.payload.to_bytes(), wire.ProposalsRequest)
            q.reply(q.key_expr, self.replies[self.asked % len(self.replies)](req.request_id))
            self.asked += 1
        finally:
            q.drop()

    def close(self) -> None:
        self.token.undeclare()
        self.qa.undeclare()


def test_client_retries_another_responder_on_any_malformed_reply(serve, open_session):  # noqa: F811
    rogue = Rogue(open_session())
    serve(FakeModel(), "b-good")
    c = TaskNetClient(open_session(), timeout_s=3.0, cooldown_s=0.0)
    try:
        # each presence token is declared after its queryable: seen, its queries get there
        assert c.wait_for_responders(2, 5) == ["a-rogue", "b-good"]
        for i in range(2 * len(BAD_REPLIES)):
            props, meta = c.propose(synthetic_frame(i), k=5)
            assert meta.responder_id == "b-good" and props.shape == (5, 7)
        assert rogue.asked == len(BAD_REPLIES)  # every kind of bad reply was met, and retried
    finally:
        c.close()
        rogue.close()


class _Frames(FrameSource):
    def __init__(self, n: int):
        self.n = n

    def __iter__(self):
        for i in range(self.n):
            yield Frame(i, synthetic_frame(i), f"test:{i}", None, time.time())


def _agent(tmp_path, session, tasknet) -> Agent:
    cfg = AgentConfig(robot_id="r1", cache_dir=str(tmp_path / "cache"), publish_detections=False, precision="float32")
    return Agent(cfg, session, _Frames(len(BAD_REPLIES) + 1), tasknet=tasknet)


def test_agent_survives_a_rogue_responder(tmp_path, open_session):
    """Only a rogue responder: every frame gets mode 'none', the loop goes on."""
    rogue = Rogue(open_session())
    client = TaskNetClient(open_session(), timeout_s=3.0)
    try:
        client.wait_for_responders(1, 5)  # the rogue's token follows its queryable
        agent = _agent(tmp_path, open_session(), client)
        modes = [agent.process(f).mode for f in agent.frame_loop.source]
        assert modes == ["none"] * len(modes) and agent.report.tasknet_failures == len(modes)
    finally:
        client.close()
        rogue.close()


class _InProcessTaskNet:
    """Returns these answers in turn (bypassing the wire, as a TaskNet object in-process would)."""

    def __init__(self, answers):
        self.answers, self.i = answers, 0

    def propose(self, image, k, deadline_s=None):
        a = self.answers[self.i % len(self.answers)]
        self.i += 1
        if isinstance(a, Exception):
            raise a
        return a, None


GOOD = np.tile(np.array([[0.5, 0.5, 0.2, 0.5, 0.9, 0.8, 0.1]], np.float32), (4, 1))


class _Refiner:
    """An adapter that raises on frame 1, answers NaN on frame 2, and is fine otherwise."""

    def __init__(self):
        self.n = 0

    def detect(self, image, proposals):
        self.n += 1
        if self.n == 2:
            raise RuntimeError("adapter exploded")
        boxes = np.array([[10, 10, 50, 90]], np.float32)
        scores = np.array([np.nan if self.n == 3 else 0.9], np.float32)
        return boxes, scores, np.array([0])


def test_agent_falls_back_per_frame_on_garbage_and_failing_adapters(tmp_path, zenoh_session, caplog):
    answers = [GOOD, NAN_ROWS, np.zeros((3, 6), np.float32), [["a", "b"]], None, TaskNetError("bad_reply", "x"), GOOD,
               GOOD, GOOD, GOOD]
    agent = _agent(tmp_path, zenoh_session, _InProcessTaskNet(answers))
    agent.frame_loop.source = _Frames(len(answers))
    agent.adapters.slot.offer(Installed(1, "ab" * 32, _Refiner()))
    modes = [agent.process(f).mode for f in agent.frame_loop.source]
    # frame 0 adapted; 1-5 unusable TaskNet answers; 6 adapter raised, 7 adapter NaN -> baseline
    assert modes == ["adapted", "none", "none", "none", "none", "none", "tasknet", "tasknet", "adapted", "adapted"]
    assert agent.report.tasknet_failures == 5 and agent.report.refine_failures == 2 and agent.report.frames == len(answers)
    assert "adapter v1 failed" in caplog.text and "no TaskNet answer (bad_reply)" in caplog.text


def test_worker_job_survives_one_bad_reply():
    stub = SimpleNamespace(tasknet=_InProcessTaskNet([NAN_ROWS, TaskNetError("bad_reply", "x"), GOOD]))
    assert np.array_equal(Worker._propose(stub, synthetic_frame(0), 5), GOOD)
    stub = SimpleNamespace(tasknet=_InProcessTaskNet([NAN_ROWS]))
    with pytest.raises(ValueError, match="NaN"):  # a responder that is always wrong still fails the job
        Worker._propose(stub, synthetic_frame(0), 5)
    stub = SimpleNamespace(tasknet=_InProcessTaskNet([TaskNetError("bad_image", "x"), GOOD]))
    with pytest.raises(TaskNetError):  # input errors are not retried
        Worker._propose(stub, synthetic_frame(0), 5)
