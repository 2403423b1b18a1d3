"""The orchestrator's counters (fleet/services/counters.py): bumped from many threads at once,
no count is lost."""
from __future__ import annotations

import sys
import threading

import pytest

from fleet.services.counters import Counters


@pytest.fixture
def frequent_thread_switches():
    # Switch threads as often as the interpreter allows, so an unlocked read-add-write of a
    # shared count gets interleaved (and loses counts) within a few thousand adds.
    before = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    yield
    sys.setswitchinterval(before)


def test_adds_from_many_threads_are_all_counted(frequent_thread_switches):
    counters = Counters("chunks", "adapter_chunks")
    n_threads, n_adds = 8, 20_000
    start = threading.Barrier(n_threads)

    def bump() -> None:
        start.wait()
        for _ in range(n_adds):
            counters.add("chunks")
            counters.add("adapter_chunks", 2)

    threads = [threading.Thread(target=bump) for _ in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counters.snapshot() == {"chunks": n_threads * n_adds, "adapter_chunks": 2 * n_threads * n_adds}
    assert counters["chunks"] == n_threads * n_adds


def test_unknown_counter_is_an_error():
    with pytest.raises(KeyError):
        Counters("chunks").add("chunk")
