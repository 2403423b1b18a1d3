"""The TaskNet responder's fair share per caller (cloud_tasknet/admission.py): a caller that
floods gets ``busy`` beyond its share while another caller is still admitted and served; the
decoded images of one model call stay within ``max_batch_pixels``; the heap is trimmed once idle
after a large intake; floods are logged at a bounded rate. The queue itself is tested alone;
the rest over a real router on loopback with a model held at a gate, so the queue's state is
known without timing."""
from __future__ import annotations

import logging
import threading

import numpy as np
import pytest
from conftest import wait_until
from tasknet_fakes import FakeModel, gated_responder, jpeg, request, synthetic_frame

from cloud_tasknet import responder as responder_module
from cloud_tasknet.admission import CLOSED, CallerShare, FairQueue, FloodLog
from cloud_tasknet.client import TaskNetClient, TaskNetError
from cloud_tasknet.responder import Responder, ResponderConfig
from perception_common.transport import keys, wire


# -- the queue alone ----------------------------------------------------------------------------
def test_callers_are_taken_in_turn_whatever_one_of_them_has_waiting():
    q = FairQueue(CallerShare(capacity=100, max_bytes=10_000, caller_requests=50, caller_bytes=5_000))
    for i in range(5):
        assert q.offer("flood", f"f{i}", 10) is None
    assert q.offer("calm", "c0", 10) is None
    assert [q.take(set(), 0) for _ in range(4)] == ["f0", "c0", "f1", "f2"]
    assert q.qsize() == 2 and q.queued_bytes() == 20 and q.callers() == {"flood": 2}


def test_a_batch_skips_the_callers_that_have_their_share_of_it():
    q = FairQueue(CallerShare(capacity=100, max_bytes=10_000, caller_requests=50, caller_bytes=5_000))
    for i in range(3):
        q.offer("flood", f"f{i}", 10)
    assert q.take(set(), 0, skip={"flood"}) is None
    q.offer("calm", "c0", 10)
    assert q.take(set(), 0, skip={"flood"}) == "c0" and q.take(set(), 0) == "f0"


def test_a_caller_joins_no_more_batches_under_way_than_its_share():
    q = FairQueue(CallerShare(capacity=100, max_bytes=10_000, caller_requests=50, caller_bytes=5_000, caller_batches=1))
    for i in range(4):
        q.offer("flood", f"f{i}", 10)
    first: set[str] = set()
    assert q.take(first, 0) == "f0" and q.take(first, 0) == "f1"  # the same batch may take more
    second: set[str] = set()
    assert q.take(second, 0) is None  # another dispatcher's batch may not, while the first is under way
    q.offer("calm", "c0", 10)
    assert q.take(second, 0) == "c0"
    q.finished(first)
    assert q.take(second, 0) == "f2"


def test_a_caller_over_its_share_is_refused_and_the_others_are_not():
    q = FairQueue(CallerShare(capacity=8, max_bytes=1_000, caller_requests=2, caller_bytes=300))
    assert [q.offer("flood", i, 100) for i in range(4)] == [None, None, "caller_requests", "caller_requests"]
    assert q.offer("big", 0, 200) is None and q.offer("big", 1, 200) == "caller_bytes"
    assert q.offer("calm", 0, 100) is None


def test_a_caller_with_nothing_waiting_is_admitted_up_to_twice_the_shared_bounds():
    q = FairQueue(CallerShare(capacity=4, max_bytes=1_000, caller_requests=4, caller_bytes=1_000))
    assert all(q.offer("a", i, 10) is None for i in range(4))
    assert q.offer("a", 4, 10) == "caller_requests"
    assert [q.offer(f"r{i}", 0, 10) for i in range(5)] == [None, None, None, None, "queue_full"]
    q2 = FairQueue(CallerShare(capacity=10, max_bytes=100, caller_requests=10, caller_bytes=100))
    assert q2.offer("a", 0, 100) is None and q2.offer("b", 0, 100) is None and q2.offer("c", 0, 1) == "queue_bytes"


def test_closing_hands_back_what_waits_and_refuses_later_offers():
    q = FairQueue(CallerShare(capacity=4, max_bytes=100, caller_requests=4, caller_bytes=100))
    q.offer("a", "x", 1)
    assert q.close() == ["x"] and q.take(set(), 0) is CLOSED and q.offer("a", "y", 1) == "closed"


def test_a_flood_is_logged_once_per_interval_with_its_count(caplog):
    flood = FloodLog(logging.getLogger("test.flood"), "responder t", interval_s=3600)
    with caplog.at_level(logging.WARNING, logger="test.flood"):
        for _ in range(100):
            flood.refused("flood", "caller_requests", "its share")
        flood.refused("other", "queue_full", "full")
    lines = [r.getMessage() for r in caplog.records if r.name == "test.flood"]
    assert len(lines) == 2 and "caller flood" in lines[0] and "caller other" in lines[1], lines


# -- over a router --------------------------------------------------------------------------------
@pytest.fixture
def gated(open_session):
    cfg = ResponderConfig(responder_id="fair0", workers=1, max_batch=4, queue_size=16, busy_retry_after_s=0.3)
    with gated_responder(open_session(), cfg) as model_and_responder:
        yield model_and_responder


def _outcome(replies):
    r = next(iter(replies))
    return wire.decode(r.ok.payload.to_bytes() if r.ok is not None else r.err.payload.to_bytes(),
                       expect=(wire.ProposalsReply, wire.ErrorReply))


def test_a_flooding_caller_gets_busy_and_another_robot_is_still_served(gated, open_session, caplog):
    """One caller has 31 queries out at once (the model holding the first): past its share it
    is answered busy with a retry-after; a second robot asking then is admitted and served. With
    one queue for all, the flood filled it and the second robot was refused too."""
    model, responder = gated
    flooder = open_session()
    key = keys.tasknet_proposals("fair0", "flood")
    frame = request(jpeg(synthetic_frame(1)), k=3)
    pending = [flooder.get(key, payload=frame, timeout=30)]
    assert model.entered.wait(10), "the first request never reached the model"
    with caplog.at_level(logging.WARNING, logger="cloud_tasknet.responder"):
        pending += [flooder.get(key, payload=frame, timeout=30) for _ in range(30)]
        # every one of the 30 is either waiting or refused: the responder has seen them all
        wait_until(lambda: responder.stats.errors.get("busy", 0) + responder._queue.qsize() == 30, 20, "the flood's intake")
    calm = TaskNetClient(open_session(), timeout_s=20.0, client_id="calm", busy_wait_s=0.0)
    try:
        calm.wait_for_responders(1, 5)
        answer: list = []
        t = threading.Thread(target=lambda: answer.append(_propose(calm)))
        t.start()
        wait_until(lambda: responder.stats.errors.get("busy", 0) + responder._queue.qsize() == 31 or answer, 20,
                   "the second robot's request at the responder")
        model.gate.set()
        t.join(30)
    finally:
        calm.close()
    outcomes = [_outcome(p) for p in pending]
    busy = [o for o in outcomes if isinstance(o, wire.ErrorReply)]
    assert isinstance(answer[0], np.ndarray) and answer[0].shape == (3, 7), answer
    assert busy and all(o.code == "busy" and o.retry_after_s == 0.3 and "flood" in o.message for o in busy)
    assert len(busy) == responder.stats.refused["caller_requests"] == 31 - 1 - 4  # 1 in the model, its share of 4 waiting
    flood_lines = [r for r in caplog.records if "caller flood refused busy" in r.getMessage()]
    assert 1 <= len(flood_lines) < len(busy)


def _propose(client: TaskNetClient):
    try:
        return client.propose(synthetic_frame(2), 3)[0]
    except TaskNetError as e:
        return e


def test_one_model_call_decodes_at_most_max_batch_pixels(open_session):
    model = FakeModel(n=3, gate=threading.Event())
    side = (160, 120)  # 19200 pixels a frame
    cfg = ResponderConfig(responder_id="pix0", workers=1, max_batch=8, max_batch_pixels=2 * side[0] * side[1])
    responder = Responder(open_session(), model, cfg).start()
    try:
        s = open_session()
        key = keys.tasknet_proposals("pix0", "cam")
        frames = [request(jpeg(synthetic_frame(i, *side)), k=3) for i in range(7)]
        pending = [s.get(key, payload=frames[0], timeout=30)]
        wait_until(lambda: model.batches, 10, "the first model call")
        pending += [s.get(key, payload=f, timeout=30) for f in frames[1:]]
        wait_until(lambda: responder._queue.qsize() == 6, 10, "six requests waiting")
        model.gate.set()
        assert all(isinstance(_outcome(p), wire.ProposalsReply) for p in pending)
    finally:
        model.gate.set()
        responder.stop()
    assert model.batches == [1, 2, 2, 2]


def test_the_heap_is_trimmed_once_idle_after_a_large_intake(open_session, monkeypatch):
    calls: list[int] = []
    monkeypatch.setattr(responder_module, "release_free_memory", lambda: calls.append(1))
    monkeypatch.setattr(responder_module, "TRIM_AFTER_BYTES", 3 * 320 * 240 * 3)  # three frames' pixels
    responder = Responder(open_session(), FakeModel(n=3), ResponderConfig(responder_id="trim0", workers=1)).start()
    client = TaskNetClient(open_session(), timeout_s=10.0, client_id="cam")
    try:
        client.wait_for_responders(1, 5)
        client.propose(synthetic_frame(0), 3)
        assert calls == []  # under the threshold: nothing to give back
        for i in range(3):
            client.propose(synthetic_frame(i), 3)
        wait_until(lambda: calls, 10, "a trim once the queue was idle")
    finally:
        client.close()
        responder.stop()


def test_a_light_request_in_a_floods_batch_runs_in_a_call_of_its_own_first(open_session):
    """A robot's one request that joins a batch with a flood's requests is answered by a model
    call of its own, before theirs: not after, or in one call with, the flood's images."""
    model = FakeModel(n=3, gate=threading.Event())
    cfg = ResponderConfig(responder_id="light0", workers=1, max_batch=4, caller_share=0.5, queue_size=16)
    responder = Responder(open_session(), model, cfg).start()
    try:
        s = open_session()
        flood, calm = keys.tasknet_proposals("light0", "flood"), keys.tasknet_proposals("light0", "calm")
        frame = request(jpeg(synthetic_frame(1)), k=3)
        pending = [s.get(flood, payload=frame, timeout=30)]
        wait_until(lambda: model.batches, 10, "the first model call")
        pending += [s.get(flood, payload=frame, timeout=30) for _ in range(4)]
        wait_until(lambda: responder._queue.qsize() == 4, 10, "four flood requests waiting")
        mine = s.get(calm, payload=request(jpeg(synthetic_frame(2)), k=3), timeout=30)
        wait_until(lambda: responder._queue.qsize() == 5, 10, "the calm request waiting")
        model.gate.set()
        answer = _outcome(mine)
        assert all(isinstance(_outcome(p), wire.ProposalsReply) for p in pending)
    finally:
        model.gate.set()
        responder.stop()
    # the second batch: the flood's next two (its share of 4) and the calm request, in two calls
    assert isinstance(answer, wire.ProposalsReply) and answer.batch_size == 1
    assert model.batches[:3] == [1, 1, 2]


def test_a_dispatcher_idle_beside_a_flood_does_not_trim_the_heap(open_session, monkeypatch):
    """With two dispatchers a flood holds one (its share of the batches under way); the other
    waits, and must not trim then (a trim holds the allocator)."""
    calls: list[bool] = []
    monkeypatch.setattr(responder_module, "TRIM_AFTER_BYTES", 1)
    model = FakeModel(n=3, gate=threading.Event())
    cfg = ResponderConfig(responder_id="trim1", workers=2, max_batch=2, caller_share=0.5, queue_size=16)
    responder = Responder(open_session(), model, cfg)
    monkeypatch.setattr(responder_module, "release_free_memory", lambda: calls.append(model.gate.is_set()))
    responder.start()
    responder._handled_bytes = 1 << 30  # a large intake before the flood: a trim is due
    try:
        s = open_session()
        key = keys.tasknet_proposals("trim1", "flood")
        frame = request(jpeg(synthetic_frame(1)), k=3)
        pending = [s.get(key, payload=frame, timeout=30) for _ in range(3)]
        wait_until(lambda: model.batches and responder._queue.qsize() == 2, 10, "a flood batch under way, two waiting")
        held = threading.Event()
        threading.Timer(4 * responder_module.TRIM_IDLE_S, held.set).start()  # the other dispatcher's idle turns
        held.wait()
        model.gate.set()
        assert all(isinstance(_outcome(p), wire.ProposalsReply) for p in pending)
        wait_until(lambda: calls, 10, "a trim once everything was idle")
    finally:
        model.gate.set()
        responder.stop()
    assert all(calls), "trimmed while a flood's batch was under way"
