"""TaskNet busy path: a responder whose queue is full answers ``busy`` with a retry-after; the
client skips that responder for that long, and with ``busy_wait_s`` waits it out and asks again
(bounded), so a request is served once the responder has room instead of failing."""
from __future__ import annotations

import threading

import numpy as np
import pytest
from conditions import wait_for as _wait_for
from tasknet_fakes import GatedModel, gated_responder

from cloud_tasknet.client import TaskNetClient, TaskNetError
from cloud_tasknet.responder import ResponderConfig


@pytest.fixture
def gated(open_session):
    cfg = ResponderConfig(responder_id="busy0", workers=1, max_batch=1, queue_size=1, busy_retry_after_s=0.2)
    with gated_responder(open_session(), cfg) as model_and_responder:
        yield model_and_responder


def _image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (64, 80, 3), dtype=np.uint8)


def _propose_in_threads(client: TaskNetClient, model: GatedModel, n: int) -> tuple[list, list[threading.Thread]]:
    """``n`` proposals from threads: the first one alone until the model holds it, then the
    rest at once (so the responder's queue state is known: 1 in the model, the rest queued or
    refused), without a fixed wait."""
    results: list = []
    lock = threading.Lock()

    def one(i: int) -> None:
        try:
            out = client.propose(_image(i), 3)[0]
        except TaskNetError as e:
            out = e
        with lock:
            results.append(out)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    threads[0].start()
    assert model.entered.wait(10), "the first request never reached the model"
    for t in threads[1:]:
        t.start()
    return results, threads


def test_busy_reply_carries_retry_after(gated, open_session):
    model, responder = gated
    client = TaskNetClient(open_session(), timeout_s=10, busy_wait_s=0.0)
    try:
        client.wait_for_responders(1, timeout_s=5)
        results, threads = _propose_in_threads(client, model, 4)  # 1 in the model, 1 queued, 2 refused
        assert _wait_for(lambda: sum(isinstance(r, TaskNetError) for r in results) >= 2)
        refused = [r for r in results if isinstance(r, TaskNetError)]
        assert all(e.code == "busy" and e.retry_after_s == 0.2 for e in refused), refused
        model.gate.set()
        for t in threads:
            t.join(20)
        assert sum(isinstance(r, np.ndarray) for r in results) == 2
    finally:
        client.close()


def test_client_waits_out_busy_and_is_served(gated, open_session):
    model, responder = gated
    client = TaskNetClient(open_session(), timeout_s=10, busy_wait_s=30.0)
    try:
        client.wait_for_responders(1, timeout_s=5)
        results, threads = _propose_in_threads(client, model, 4)
        # the two refused keep asking every retry-after while the model is held
        assert _wait_for(lambda: responder.stats.errors.get("busy", 0) >= 4)
        assert results == []
        model.gate.set()
        for t in threads:
            t.join(30)
        assert len(results) == 4 and all(isinstance(r, np.ndarray) and r.shape == (3, 7) for r in results), results
    finally:
        client.close()
