"""Last good adapter on disk and the between-frames hot swap."""
from __future__ import annotations

import hashlib
import threading

import cv2
import numpy as np
import pytest

from perception_common.samples import Sample
from robot_agent.adapter_cache import AdapterCache, AdapterSlot, CachedAdapter, Installed
from robot_agent.sources import FolderSource, SampleStream


def _adapter(v, data=None):
    data = data or f"adapter {v}".encode() * 100
    return CachedAdapter(v, hashlib.sha256(data).hexdigest(), data, {"metrics": {"v": v}})


def test_cache_keeps_last_good_and_rejects_corruption(tmp_path):
    cache = AdapterCache(tmp_path / "r1")
    assert cache.load() is None
    cache.store(_adapter(1))
    cache.store(_adapter(0))
    cache.store(_adapter(2))
    got = cache.load()
    assert got.version == 2 and got.meta == {"metrics": {"v": 2}}
    # the one before stays (a rollback switches back to it), older ones are removed
    assert sorted(p.name[:10] for p in (tmp_path / "r1").glob("adapter-v*.safetensors")) == ["adapter-v0", "adapter-v2"]
    with pytest.raises(ValueError):
        cache.store(CachedAdapter(3, "0" * 64, b"x"))
    assert cache.load().version == 2  # a refused store changes nothing
    f = next((tmp_path / "r1").glob("adapter-v2*.safetensors"))
    f.write_bytes(b"corrupted")
    assert cache.load() is None  # a corrupt cache is not trusted


def test_a_rollback_restores_the_adapter_before_from_its_files(tmp_path):
    cache = AdapterCache(tmp_path / "r1")
    one, two = _adapter(1), _adapter(2)
    cache.store(one)
    cache.store(two)
    assert cache.restore(1, one.sha256, {"metrics": {"v": 1}, "signature": "s1"})
    got = cache.load()
    assert (got.version, got.data, got.meta["signature"]) == (1, one.data, "s1")
    assert not cache.restore(7, "7" * 64, {})  # never stored: nothing changes
    f = next((tmp_path / "r1").glob("adapter-v2*.safetensors"))
    f.write_bytes(b"corrupted")
    assert not cache.restore(2, two.sha256, {}) and cache.load().version == 1


def test_slot_swaps_only_between_frames():
    slot = AdapterSlot()
    assert slot.for_frame() is None
    a1 = Installed(1, "a", "refiner1")
    assert slot.offer(a1)
    assert slot.version == 1
    assert slot.for_frame() is a1 and slot.swaps == 1
    assert not slot.offer(Installed(1, "b", "older"))  # not newer: ignored
    a3 = Installed(3, "c", "refiner3")
    slot.offer(a3)
    assert slot.for_frame() is a3


def test_concurrent_offers_never_lose_a_frame():
    """A frame loop and a fetcher thread: every frame gets an adapter (or None before the
    first), versions only grow, and the last offered one ends in force."""
    slot = AdapterSlot()
    seen = []
    done = threading.Event()

    def fetcher():
        for v in range(1, 200):
            slot.offer(Installed(v, str(v), v))
        done.set()

    t = threading.Thread(target=fetcher)
    t.start()
    while not done.is_set() or len(seen) < 10:
        a = slot.for_frame()
        seen.append(None if a is None else a.version)
    t.join()
    seen.append(slot.for_frame().version)
    versions = [v for v in seen if v is not None]
    assert versions == sorted(versions) and versions[-1] == 199


def test_sources(tmp_path):
    img = np.full((20, 30, 3), 7, np.uint8)
    for name in ("b.png", "a.png"):
        cv2.imwrite(str(tmp_path / name), img)
    (tmp_path / "c.png").write_bytes(b"broken")
    frames = list(FolderSource(tmp_path))
    assert [f.source_id for f in frames] == ["a.png", "b.png"] and frames[0].image.shape == (20, 30, 3)
    stream = SampleStream(lambda i: Sample(np.full((10, 10, 3), i, np.uint8), np.zeros((0, 4)), np.zeros(0)),
                          limit=3, start=5)
    fr = list(stream)
    assert [f.image[0, 0, 0] for f in fr] == [5, 6, 7] and fr[0].truth is not None
